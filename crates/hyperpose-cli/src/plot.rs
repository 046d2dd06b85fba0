//! `hyperpose plot`: figures as PNG or SVG — IPDF's distribution plot (of a model's
//! prediction, or of a saved log density), the Hopf grid itself, and training curves.

use crate::common::{check_grid_level, image_features, load_checkpoint};
use anyhow::{bail, Context, Result};
use hyperpose_data::pascal3d::load_image;
use hyperpose_viz::Figure as _;
use hyperpose_viz::{read_metrics, CurvesOptions, CurvesPlot, DistributionPlot, Format, PlotOptions};
use so3_grid::{check_rotation, HopfGrid, Matrix3, Rotation3};
use std::path::{Path, PathBuf};

/// Draw figures: distributions over rotations (IPDF's Mollweide plot), the grid, training curves.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Which figure.
    #[command(subcommand)]
    pub command: PlotCommand,
}

/// The figures `hyperpose plot` draws.
#[derive(clap::Subcommand, Debug)]
pub enum PlotCommand {
    /// The Hopf grid itself: every rotation of a level with the same probability.
    Grid(GridArgs),
    /// Training loss, learning rate and evaluation log likelihood of a run.
    Curves(CurvesArgs),
    /// A model's predicted distribution for one image, beside the image.
    Distribution(DistributionArgs),
    /// A log density saved by `hyperpose predict --density-out` (no model needed).
    Density(DensityArgs),
}

/// Options every map plot shares.
#[derive(clap::Args, Debug)]
pub struct MapOptions {
    /// Output file, `.png` or `.svg`.
    #[arg(long)]
    pub out: PathBuf,
    /// Pixels per inch (the figure is 8×4 inches, 10.5×4 with an image).
    #[arg(long, default_value_t = 100.0)]
    pub dpi: f32,
    /// Title above the map.
    #[arg(long)]
    pub title: Option<String>,
    /// Draw rotations whose probability mass exceeds this (default: 0.01 / grid size).
    #[arg(long)]
    pub threshold: Option<f64>,
    /// Leave out the degree labels of the graticule.
    #[arg(long)]
    pub no_labels: bool,
}

impl MapOptions {
    fn plot_options(&self) -> Result<PlotOptions> {
        Format::from_path(&self.out)?;
        if !(self.dpi.is_finite() && (10.0..=1200.0).contains(&self.dpi)) {
            bail!("--dpi must be between 10 and 1200, got {}", self.dpi);
        }
        if let Some(t) = self.threshold {
            if !(t.is_finite() && t >= 0.0) {
                bail!("--threshold must be a probability ≥ 0, got {t}");
            }
        }
        Ok(PlotOptions {
            dpi: self.dpi,
            title: self.title.clone(),
            threshold: self.threshold,
            labels: !self.no_labels,
            ..PlotOptions::default()
        })
    }
}

/// `hyperpose plot grid`.
#[derive(clap::Args, Debug)]
pub struct GridArgs {
    /// Grid level, 0 to 6 (72·8^level rotations; 1: 576, 2: 4 608).
    #[arg(long, default_value_t = 1)]
    pub level: u32,
    /// The map's look.
    #[command(flatten)]
    pub map: MapOptions,
}

/// `hyperpose plot curves`.
#[derive(clap::Args, Debug)]
pub struct CurvesArgs {
    /// Run folder of `hyperpose train` (or a metrics .jsonl file).
    pub run_dir: PathBuf,
    /// Output file, `.png` or `.svg` [default: RUN_DIR/curves.png].
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Pixels per inch (the figure is 12×3.6 inches).
    #[arg(long, default_value_t = 100.0)]
    pub dpi: f32,
}

/// `hyperpose plot distribution`.
#[derive(clap::Args, Debug)]
pub struct DistributionArgs {
    /// Run folder written by `hyperpose train`.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// The image (PNG or JPEG, any size: resized as in training).
    pub image: PathBuf,
    /// Ground-truth rotations, .npy float32/float64 `[M, 3, 3]` or `[3, 3]`, drawn as rings.
    #[arg(long)]
    pub truth: Option<PathBuf>,
    /// Grid level of the evaluated density, 0 to 6 (4: 294 912 rotations).
    #[arg(long, default_value_t = 4)]
    pub grid_level: u32,
    /// The map's look.
    #[command(flatten)]
    pub map: MapOptions,
}

/// `hyperpose plot density`.
#[derive(clap::Args, Debug)]
pub struct DensityArgs {
    /// Log density over the grid, .npy float `[N]` in grid index order (`predict --density-out`).
    #[arg(long)]
    pub density: PathBuf,
    /// Grid level the density is on (default: the level of size N).
    #[arg(long)]
    pub level: Option<u32>,
    /// The input image, shown on the left.
    #[arg(long)]
    pub image: Option<PathBuf>,
    /// Ground-truth rotations, .npy float32/float64 `[M, 3, 3]` or `[3, 3]`, drawn as rings.
    #[arg(long)]
    pub truth: Option<PathBuf>,
    /// The map's look.
    #[command(flatten)]
    pub map: MapOptions,
}

/// Runs a `hyperpose plot` subcommand.
pub fn run(args: Args) -> Result<()> {
    match args.command {
        PlotCommand::Grid(a) => grid(a),
        PlotCommand::Curves(a) => curves(a),
        PlotCommand::Distribution(a) => distribution(a),
        PlotCommand::Density(a) => density(a),
    }
}

fn grid(a: GridArgs) -> Result<()> {
    let mut options = a.map.plot_options()?;
    let grid = HopfGrid::new(a.level)?;
    options.title.get_or_insert_with(|| format!("HopfGrid level {} ({} rotations)", a.level, grid.len()));
    let p = vec![1.0 / grid.len() as f32; grid.len()];
    let plot = DistributionPlot::from_grid(&grid, &p, &[], None)?.with_options(options);
    plot.save(&a.map.out).with_context(|| format!("cannot write {}", a.map.out.display()))?;
    eprintln!("wrote {}", a.map.out.display());
    Ok(())
}

fn curves(a: CurvesArgs) -> Result<()> {
    let metrics_path = if a.run_dir.is_dir() { a.run_dir.join("metrics.jsonl") } else { a.run_dir.clone() };
    let out = a.out.clone().unwrap_or_else(|| {
        if a.run_dir.is_dir() {
            a.run_dir.join("curves.png")
        } else {
            a.run_dir.with_extension("png")
        }
    });
    Format::from_path(&out)?;
    if !(a.dpi.is_finite() && (10.0..=1200.0).contains(&a.dpi)) {
        bail!("--dpi must be between 10 and 1200, got {}", a.dpi);
    }
    if !metrics_path.is_file() {
        bail!("{} not found: pass a run folder of `hyperpose train` or a metrics .jsonl file", metrics_path.display());
    }
    let metrics = read_metrics(&metrics_path)?;
    if metrics.is_empty() {
        bail!("{} has no loss, lr or eval_log_likelihood yet", metrics_path.display());
    }
    let title = a.run_dir.file_name().map(|n| n.to_string_lossy().into_owned());
    let plot = CurvesPlot::new(metrics).with_options(CurvesOptions { dpi: a.dpi, title, ..CurvesOptions::default() });
    plot.save(&out).with_context(|| format!("cannot write {}", out.display()))?;
    eprintln!("wrote {}", out.display());
    Ok(())
}

fn distribution(a: DistributionArgs) -> Result<()> {
    check_grid_level(a.grid_level)?;
    let options = a.map.plot_options()?;
    let image = load_image(&a.image).with_context(|| format!("cannot read the image {}", a.image.display()))?;
    let truths = a.truth.as_deref().map(read_rotations).transpose()?.unwrap_or_default();
    let (model, cfg) = load_checkpoint(&a.checkpoint)?;
    let grid = HopfGrid::new(a.grid_level)?;
    let features =
        image_features(&model, &image, cfg.image_size).with_context(|| format!("image {}", a.image.display()))?;
    let rotations = grid.rotations_row_major_f32();
    let logits = model.logits_on_grid(&features, &grid, &rotations)?;
    let logits = logits.first().context("the model returned no density")?;
    // The masses are the softmax of the logits: the normaliser of the log density cancels.
    let masses = hyperpose_viz::log_density_to_masses(logits, grid.len())?;
    let plot = DistributionPlot::new(&rotations, &masses, &truths, Some(&image))?.with_options(options);
    plot.save(&a.map.out).with_context(|| format!("cannot write {}", a.map.out.display()))?;
    eprintln!("wrote {}", a.map.out.display());
    Ok(())
}

fn density(a: DensityArgs) -> Result<()> {
    let options = a.map.plot_options()?;
    let log_density = read_vector(&a.density)?;
    let n = log_density.len();
    let level = match a.level {
        Some(l) => {
            HopfGrid::new(l)?;
            l
        }
        None => HopfGrid::level_for_size(n).with_context(|| format!("{}: {n} values", a.density.display()))?,
    };
    if HopfGrid::size_of_level(level) != n {
        bail!(
            "{} holds {n} values but the level-{level} grid has {} rotations: pass the density of a whole grid (or the right --level)",
            a.density.display(),
            HopfGrid::size_of_level(level)
        );
    }
    let image = a
        .image
        .as_deref()
        .map(|p| load_image(p).with_context(|| format!("cannot read the image {}", p.display())))
        .transpose()?;
    let truths = a.truth.as_deref().map(read_rotations).transpose()?.unwrap_or_default();
    let grid = HopfGrid::new(level)?;
    let plot = DistributionPlot::from_grid_log_density(&grid, &log_density, &truths, image.as_ref())
        .with_context(|| format!("{}", a.density.display()))?
        .with_options(options);
    plot.save(&a.map.out).with_context(|| format!("cannot write {}", a.map.out.display()))?;
    eprintln!("wrote {}", a.map.out.display());
    Ok(())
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

/// Ground truths: `[M, 3, 3]` or `[3, 3]`, each checked to be a rotation.
fn read_rotations(path: &Path) -> Result<Vec<Rotation3<f64>>> {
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

    fn map(out: PathBuf) -> MapOptions {
        MapOptions { out, dpi: 40.0, title: None, threshold: None, no_labels: false }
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
        density(DensityArgs {
            density: dir.path().join("d.npy"),
            level: None,
            image: None,
            truth: Some(dir.path().join("t.npy")),
            map: map(out.clone()),
        })
        .unwrap();
        let svg = std::fs::read_to_string(&out).unwrap();
        assert_eq!(svg.matches(r#"class="truth""#).count(), 1);
        assert!(svg.matches(r#"class="point""#).count() >= 1);

        // A level that does not match the array's length is refused with both sizes named.
        let err = density(DensityArgs {
            density: dir.path().join("d.npy"),
            level: Some(2),
            image: None,
            truth: None,
            map: map(dir.path().join("x.png")),
        })
        .unwrap_err();
        assert!(format!("{err:#}").contains("576 values"), "{err:#}");

        // Not a rotation.
        write_npy(&dir.path().join("bad.npy"), &[1, 3, 3], &[2.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
        let err = read_rotations(&dir.path().join("bad.npy")).unwrap_err();
        assert!(format!("{err:#}").contains("matrix 0 is not a rotation"), "{err:#}");

        let out = dir.path().join("g.png");
        grid(GridArgs { level: 0, map: map(out.clone()) }).unwrap();
        assert_eq!(image::open(&out).unwrap().width(), 320);
        assert!(grid(GridArgs { level: 0, map: map(dir.path().join("g.gif")) }).is_err());
    }

    #[test]
    fn curves_default_to_the_run_folder() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("metrics.jsonl"), "{\"step\": 10, \"loss\": 5.0, \"lr\": 1e-4}\n").unwrap();
        curves(CurvesArgs { run_dir: dir.path().to_path_buf(), out: None, dpi: 30.0 }).unwrap();
        assert!(dir.path().join("curves.png").is_file());
        std::fs::write(dir.path().join("metrics.jsonl"), "{\"step\": 10}\nnot json\n").unwrap();
        let err = curves(CurvesArgs { run_dir: dir.path().to_path_buf(), out: None, dpi: 30.0 }).unwrap_err();
        assert!(format!("{err:#}").contains("metrics.jsonl:2:"), "{err:#}");
    }
}
