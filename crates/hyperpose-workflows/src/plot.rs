//! `hyperpose plot`: figures as PNG or SVG — IPDF's distribution plot (of a model's
//! prediction, or of a saved log density), the Hopf grid itself, and training curves.
//!
//! ```
//! use hyperpose_workflows::plot::{plot_grid, MapStyle};
//! let dir = tempfile::tempdir()?;
//! let out = dir.path().join("grid.svg");
//! // `hyperpose plot grid --level 0 --dpi 40 --out grid.svg`
//! plot_grid(0, &MapStyle { dpi: 40.0, ..MapStyle::default() }, &out)?;
//! assert!(std::fs::read_to_string(&out)?.contains("<svg"));
//! # Ok::<(), anyhow::Error>(())
//! ```

use crate::common::{check_grid_level, load_predictor};
use anyhow::{bail, Context, Result};
use hyperpose_data::loader::{open_examples, DataSource};
use hyperpose_data::pascal3d::load_image;
use hyperpose_data::{Shape, Split};
use hyperpose_viz::Figure as _;
use hyperpose_viz::{read_metrics, CurvesOptions, CurvesPlot, DistributionPlot, Format, PlotOptions};
use so3_grid::{check_rotation, HopfGrid, Matrix3, Rotation3};
use std::path::{Path, PathBuf};

/// The look of a map plot (the options `hyperpose plot` shares between its figures).
#[derive(Debug, Clone, PartialEq)]
pub struct MapStyle {
    /// Pixels per inch (the figure is 8×4 inches, 10.5×4 with an image).
    pub dpi: f32,
    /// Title above the map.
    pub title: Option<String>,
    /// Draw rotations whose probability mass exceeds this (default: 0.01 / grid size).
    pub threshold: Option<f64>,
    /// Label the graticule in degrees.
    pub labels: bool,
}

impl Default for MapStyle {
    /// 100 dpi, labelled, no title, the default threshold.
    fn default() -> Self {
        MapStyle { dpi: 100.0, title: None, threshold: None, labels: true }
    }
}

impl MapStyle {
    /// The plot options for a figure saved at `out` (whose extension picks PNG or SVG).
    fn plot_options(&self, out: &Path) -> Result<PlotOptions> {
        Format::from_path(out)?;
        check_dpi(self.dpi)?;
        if let Some(t) = self.threshold {
            if !(t.is_finite() && t >= 0.0) {
                bail!("--threshold must be a probability ≥ 0, got {t}");
            }
        }
        Ok(PlotOptions {
            dpi: self.dpi,
            title: self.title.clone(),
            threshold: self.threshold,
            labels: self.labels,
            ..PlotOptions::default()
        })
    }
}

fn check_dpi(dpi: f32) -> Result<()> {
    if !(dpi.is_finite() && (10.0..=1200.0).contains(&dpi)) {
        bail!("--dpi must be between 10 and 1200, got {dpi}");
    }
    Ok(())
}

/// `hyperpose plot grid`: every rotation of the level-`level` grid with the same probability.
pub fn plot_grid(level: u32, style: &MapStyle, out: &Path) -> Result<()> {
    let mut options = style.plot_options(out)?;
    let grid = HopfGrid::new(level)?;
    options.title.get_or_insert_with(|| format!("HopfGrid level {level} ({} rotations)", grid.len()));
    let p = vec![1.0 / grid.len() as f32; grid.len()];
    let plot = DistributionPlot::from_grid(&grid, &p, &[], None)?.with_options(options);
    plot.save(out).with_context(|| format!("cannot write {}", out.display()))
}

/// `hyperpose plot curves`: the loss, learning rate and evaluation log likelihood of a run
/// folder (or of a metrics .jsonl file), written to `out` (default `RUN_DIR/curves.png`).
/// Returns the file written.
pub fn plot_curves(run_dir: &Path, out: Option<&Path>, dpi: f32) -> Result<PathBuf> {
    let metrics_path = if run_dir.is_dir() { run_dir.join("metrics.jsonl") } else { run_dir.to_path_buf() };
    let out = out.map(Path::to_path_buf).unwrap_or_else(|| {
        if run_dir.is_dir() {
            run_dir.join("curves.png")
        } else {
            run_dir.with_extension("png")
        }
    });
    Format::from_path(&out)?;
    check_dpi(dpi)?;
    if !metrics_path.is_file() {
        bail!("{} not found: pass a run folder of `hyperpose train` or a metrics .jsonl file", metrics_path.display());
    }
    let metrics = read_metrics(&metrics_path)?;
    if metrics.is_empty() {
        bail!("{} has no loss, lr or eval_log_likelihood yet", metrics_path.display());
    }
    let title = run_dir.file_name().map(|n| n.to_string_lossy().into_owned());
    let plot = CurvesPlot::new(metrics).with_options(CurvesOptions { dpi, title, ..CurvesOptions::default() });
    plot.save(&out).with_context(|| format!("cannot write {}", out.display()))?;
    Ok(out)
}

/// `hyperpose plot distribution`: the density a run predicts for `image` on the level
/// `grid_level` grid, beside the image, with the rotations of the `truth` .npy as rings.
pub fn plot_distribution(
    checkpoint: &Path,
    image: &Path,
    truth: Option<&Path>,
    grid_level: u32,
    style: &MapStyle,
    out: &Path,
) -> Result<()> {
    check_grid_level(grid_level)?;
    let options = style.plot_options(out)?;
    let picture = load_image(image).with_context(|| format!("cannot read the image {}", image.display()))?;
    let truths = truth.map(read_rotations).transpose()?.unwrap_or_default();
    let predictor = load_predictor(checkpoint, "cpu")?;
    let grid = HopfGrid::new(grid_level)?;
    let density = predictor.density(&picture, &grid).with_context(|| format!("image {}", image.display()))?;
    // The masses are the softmax of the logits: the normaliser of the log density cancels.
    let plot = DistributionPlot::from_grid_log_density(&grid, density.logits(), &truths, Some(&picture))?
        .with_options(options);
    plot.save(out).with_context(|| format!("cannot write {}", out.display()))
}

/// `hyperpose plot density`: a log density saved by `predict --density-out` (grid index
/// order; the level is the one of its length unless given), with no model.
pub fn plot_density(
    density: &Path,
    level: Option<u32>,
    image: Option<&Path>,
    truth: Option<&Path>,
    style: &MapStyle,
    out: &Path,
) -> Result<()> {
    let options = style.plot_options(out)?;
    let log_density = read_vector(density)?;
    let n = log_density.len();
    let level = match level {
        Some(l) => {
            HopfGrid::new(l)?;
            l
        }
        None => HopfGrid::level_for_size(n).with_context(|| format!("{}: {n} values", density.display()))?,
    };
    if HopfGrid::size_of_level(level) != n {
        bail!(
            "{} holds {n} values but the level-{level} grid has {} rotations: pass the density of a whole grid (or the right --level)",
            density.display(),
            HopfGrid::size_of_level(level)
        );
    }
    let image =
        image.map(|p| load_image(p).with_context(|| format!("cannot read the image {}", p.display()))).transpose()?;
    let truths = truth.map(read_rotations).transpose()?.unwrap_or_default();
    let grid = HopfGrid::new(level)?;
    let plot = DistributionPlot::from_grid_log_density(&grid, &log_density, &truths, image.as_ref())
        .with_context(|| format!("{}", density.display()))?
        .with_options(options);
    plot.save(out).with_context(|| format!("cannot write {}", out.display()))
}

/// Annotation sets longer than this are thinned for drawing: hundreds of rings (cone,
/// cylinder) would hide the density, and every 10th (10° apart) still traces the circles.
const MAX_DRAWN_TRUTHS: usize = 60;

/// Draws one image's density over `grid` (log densities or logits, any offset) beside the
/// image, with its annotated rotations as rings; used by `predict --plot`, `eval --plots`
/// and the demo.
pub fn save_density_plot(
    path: &Path,
    grid: &HopfGrid,
    log_density: &[f32],
    truths: &[Rotation3<f64>],
    image: Option<&image::RgbImage>,
) -> Result<()> {
    Format::from_path(path)?;
    let stride = if truths.len() > MAX_DRAWN_TRUTHS { 10 } else { 1 };
    let drawn: Vec<Rotation3<f64>> = truths.iter().step_by(stride).copied().collect();
    DistributionPlot::from_grid_log_density(grid, log_density, &drawn, image)?
        .save(path)
        .with_context(|| format!("cannot write {}", path.display()))
}

/// One plotted test image.
#[derive(Debug, Clone)]
pub struct PlotFile {
    /// Shape name.
    pub shape: &'static str,
    /// The PNG written.
    pub path: PathBuf,
}

/// Draws the first test image of every shape in `shapes` (in the order the data holds them)
/// with `run`'s density and the annotations, into `dir/{shape}.png`. The same data folder
/// gives the same images for every run, so plots of two models compare image by image.
pub fn draw_distributions(run: &Path, data: &Path, level: u32, shapes: &[Shape], dir: &Path) -> Result<Vec<PlotFile>> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let predictor = load_predictor(run, "cpu")?;
    let grid = HopfGrid::new(level)?;
    let source = DataSource::Symsol { path: data.to_path_buf(), split: Split::Test, shapes: shapes.to_vec() };
    let mut done = Vec::new();
    let mut files = Vec::new();
    for example in open_examples(&source)? {
        let example = example?;
        if done.contains(&example.shape) {
            continue;
        }
        done.push(example.shape);
        let density = predictor.density(&example.image, &grid)?;
        let path = dir.join(format!("{}.png", example.shape.name()));
        save_density_plot(&path, &grid, density.logits(), &example.equivalent, Some(&example.image))?;
        files.push(PlotFile { shape: example.shape.name(), path });
        if done.len() == shapes.len() {
            break;
        }
    }
    // Data order, not argument order, decided the loop; report in the order asked for.
    files.sort_by_key(|f| shapes.iter().position(|s| s.name() == f.shape));
    Ok(files)
}

/// A float32 or float64 .npy array as f64 values with its shape.
fn read_npy(path: &Path) -> Result<(Vec<u64>, Vec<f64>)> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let npy = npyz::NpyFile::new(&bytes[..]).with_context(|| format!("{}: not a .npy array", path.display()))?;
    if npy.order() != npyz::Order::C {
        bail!("{}: array is in Fortran order; expected C order", path.display());
    }
    let shape = npy.shape().to_vec();
    let dtype = npy.dtype().descr();
    let values = match npy.try_data::<f32>() {
        Ok(r) => r.map(|v| v.map(f64::from)).collect::<std::io::Result<Vec<f64>>>(),
        Err(npy) => match npy.try_data::<f64>() {
            Ok(r) => r.collect::<std::io::Result<Vec<f64>>>(),
            Err(_) => bail!("{}: dtype {dtype}, expected float32 or float64", path.display()),
        },
    }
    .with_context(|| format!("{}: truncated or corrupt array data", path.display()))?;
    Ok((shape, values))
}

/// Ground truths from a .npy file: `[M, 3, 3]` or `[3, 3]`, float32 or float64, each
/// checked to be a rotation.
pub fn read_rotations(path: &Path) -> Result<Vec<Rotation3<f64>>> {
    let (shape, values) = read_npy(path)?;
    let ok = matches!(shape.as_slice(), [3, 3]) || matches!(shape.as_slice(), [_, 3, 3]);
    if !ok {
        bail!("{}: shape {shape:?}, expected [M, 3, 3] or [3, 3]", path.display());
    }
    values
        .chunks_exact(9)
        .enumerate()
        .map(|(i, m)| {
            check_rotation(&Matrix3::from_row_slice(m), 1e-3)
                .map_err(|e| anyhow::anyhow!("{}: matrix {i} is not a rotation: {e}", path.display()))
        })
        .collect()
}

/// A one-dimensional float array as f32.
fn read_vector(path: &Path) -> Result<Vec<f32>> {
    let (shape, values) = read_npy(path)?;
    if shape.len() != 1 {
        bail!("{}: shape {shape:?}, expected a vector [N] of log densities", path.display());
    }
    Ok(values.into_iter().map(|v| v as f32).collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use npyz::WriterBuilder;

    fn write_npy(path: &Path, shape: &[u64], data: &[f32]) {
        let mut bytes = Vec::new();
        let mut w = npyz::WriteOptions::new().default_dtype().shape(shape).writer(&mut bytes).begin_nd().unwrap();
        w.extend(data.iter().copied()).unwrap();
        w.finish().unwrap();
        std::fs::write(path, bytes).unwrap();
    }

    fn map() -> MapStyle {
        MapStyle { dpi: 40.0, ..MapStyle::default() }
    }

    #[test]
    fn density_and_grid_plots_are_written() {
        let dir = tempfile::tempdir().unwrap();
        let n = 576;
        let mut logd = vec![-10.0f32; n];
        logd[5] = 4.0;
        write_npy(&dir.path().join("d.npy"), &[n as u64], &logd);
        let eye = [1.0f32, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
        write_npy(&dir.path().join("t.npy"), &[3, 3], &eye);
        let out = dir.path().join("d.svg");
        let truth = dir.path().join("t.npy");
        plot_density(&dir.path().join("d.npy"), None, None, Some(&truth), &map(), &out).unwrap();
        let svg = std::fs::read_to_string(&out).unwrap();
        assert_eq!(svg.matches(r#"class="truth""#).count(), 1);
        assert!(svg.matches(r#"class="point""#).count() >= 1);

        // A level that does not match the array's length is refused with both sizes named.
        let err = plot_density(&dir.path().join("d.npy"), Some(2), None, None, &map(), &dir.path().join("x.png"))
            .unwrap_err();
        assert!(format!("{err:#}").contains("576 values"), "{err:#}");

        // Not a rotation.
        write_npy(&dir.path().join("bad.npy"), &[1, 3, 3], &[2.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
        let err = read_rotations(&dir.path().join("bad.npy")).unwrap_err();
        assert!(format!("{err:#}").contains("matrix 0 is not a rotation"), "{err:#}");

        let out = dir.path().join("g.png");
        plot_grid(0, &map(), &out).unwrap();
        assert_eq!(image::open(&out).unwrap().width(), 320);
        assert!(plot_grid(0, &map(), &dir.path().join("g.gif")).is_err());
    }

    #[test]
    fn curves_default_to_the_run_folder() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("metrics.jsonl"), "{\"step\": 10, \"loss\": 5.0, \"lr\": 1e-4}\n").unwrap();
        let written = plot_curves(dir.path(), None, 30.0).unwrap();
        assert_eq!(written, dir.path().join("curves.png"));
        assert!(written.is_file());
        std::fs::write(dir.path().join("metrics.jsonl"), "{\"step\": 10}\nnot json\n").unwrap();
        let err = plot_curves(dir.path(), None, 30.0).unwrap_err();
        assert!(format!("{err:#}").contains("metrics.jsonl:2:"), "{err:#}");
    }
}
