//! `hyperpose predict`: the distribution over rotations of single images — its mode, the
//! top-K separated modes, the entropy, an estimate of the number of symmetric modes and,
//! optionally, the log density over the whole grid as a NumPy array. The numbers are
//! [`hyperpose_model::predict::Predictor::predict`]'s; this adds files in and out.
//!
//! ```
//! use hyperpose_model::{HeadConfig, ModelConfig, TrainConfig};
//! use hyperpose_train::Trainer;
//! use hyperpose_workflows::predict::{predict, text, PredictRequest};
//!
//! let dir = tempfile::tempdir()?;
//! let cfg = TrainConfig {
//!     image_size: 32,
//!     model: ModelConfig { head: HeadConfig::Hyper { hidden: 8 }, ..ModelConfig::default() },
//!     ..TrainConfig::default()
//! };
//! Trainer::new(cfg)?.checkpoint(dir.path())?; // an untrained run folder
//! let photo = dir.path().join("photo.png");
//! image::RgbImage::from_pixel(48, 40, image::Rgb([90, 160, 20])).save(&photo)?;
//!
//! // `hyperpose predict --checkpoint DIR photo.png --grid-level 1 --density-out d.npy`.
//! let request = PredictRequest {
//!     grid_level: 1,
//!     density_out: Some(dir.path().join("d.npy")),
//!     ..PredictRequest::new(dir.path(), vec![photo])
//! };
//! let mut lines = Vec::new();
//! predict(&request, |p| {
//!     lines.push(text(p));
//!     Ok(())
//! })?;
//! assert!(lines[0].contains("entropy"));
//! assert!(dir.path().join("d.npy").is_file());
//! # Ok::<(), anyhow::Error>(())
//! ```

use crate::common::{check_grid_level, check_output_path, load_predictor};
use anyhow::{anyhow, bail, Context, Result};
use hyperpose_data::pascal3d::load_image;
use hyperpose_model::predict::{PredictOptions, Prediction, SparsePrediction};
use npyz::WriterBuilder;
use serde::Serialize;
use so3_grid::{to_row_major, HopfGrid, Rotation3, UnitQuaternion};
use std::fmt::Write as _;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// What to predict: `hyperpose predict`'s options ([`PredictRequest::new`] gives its
/// defaults).
#[derive(Debug, Clone)]
pub struct PredictRequest {
    /// Run folder written by `hyperpose train`.
    pub checkpoint: PathBuf,
    /// Image files (PNG or JPEG, any size).
    pub images: Vec<PathBuf>,
    /// Grid level, 0 to 6.
    pub grid_level: u32,
    /// What to report beyond the density (modes, separation, refinement).
    pub options: PredictOptions,
    /// Write the log density over the grid as float32 .npy `[N]` here (one image only).
    pub density_out: Option<PathBuf>,
    /// Draw the distribution beside the image to this `.png` or `.svg` (one image only).
    pub plot: Option<PathBuf>,
    /// `cpu` or `cuda`.
    pub device: String,
    /// Crop every image to this object box first (`[x0, y0, x1, y1]`, pixel edges), as
    /// training crops boxed datasets.
    pub bbox: Option<[f64; 4]>,
    /// Rotations to draw from each image's density (0: none), listed in the report as
    /// quaternions.
    pub samples: usize,
    /// Write the samples as float64 .npy `[samples, 3, 3]` (row-major matrices) here (one image
    /// only).
    pub samples_out: Option<PathBuf>,
    /// Seed of the samples.
    pub seed: u64,
    /// Go coarse to fine down to this level (5 to 7) for the modes and samples instead of
    /// scoring the whole grid of `grid_level` ([`hyperpose_metrics::coarse_to_fine`]).
    pub fast_level: Option<u32>,
    /// Average the density over this many views turned about the camera axis
    /// ([`hyperpose_model::turned_views`]); 1: the image alone.
    pub turned_views: usize,
}

impl PredictRequest {
    /// `hyperpose predict --checkpoint CHECKPOINT IMAGES…`'s defaults: level 5, five modes
    /// 30° apart, no refinement, on the CPU.
    pub fn new(checkpoint: impl Into<PathBuf>, images: Vec<PathBuf>) -> PredictRequest {
        PredictRequest {
            checkpoint: checkpoint.into(),
            images,
            grid_level: 5,
            options: PredictOptions::default(),
            density_out: None,
            plot: None,
            device: "cpu".into(),
            bbox: None,
            samples: 0,
            samples_out: None,
            seed: 0,
            fast_level: None,
            turned_views: 1,
        }
    }
}

/// `X0,Y0,X1,Y1` as four numbers.
pub fn parse_bbox(s: &str) -> Result<[f64; 4], String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    let values: Vec<f64> = parts.iter().filter_map(|p| p.parse::<f64>().ok()).collect();
    match values.as_slice() {
        [a, b, c, d] if parts.len() == 4 => Ok([*a, *b, *c, *d]),
        _ => Err(format!("expected four numbers X0,Y0,X1,Y1 (pixel edges), got '{s}'")),
    }
}

/// A rotation as `predict --json` prints it.
#[derive(Debug, Clone, Serialize)]
pub struct ModeOut {
    /// Row-major rotation matrix.
    pub rotation: [[f64; 3]; 3],
    /// The unit quaternion (w, x, y, z) with w ≥ 0.
    pub quaternion_wxyz: [f64; 4],
    /// Log density (volume π²) there.
    pub log_density: f64,
}

impl ModeOut {
    /// `r` with its log density.
    pub fn new(r: &Rotation3<f64>, log_density: f64) -> ModeOut {
        let m = to_row_major(r);
        ModeOut {
            rotation: [[m[0], m[1], m[2]], [m[3], m[4], m[5]], [m[6], m[7], m[8]]],
            quaternion_wxyz: quaternion_wxyz(r),
            log_density,
        }
    }
}

/// One image's line of `predict --json`.
#[derive(Debug, Clone, Serialize)]
pub struct ImagePrediction {
    /// The image file.
    pub image: String,
    /// The grid level.
    pub grid_level: u32,
    /// The single estimate (refined when asked).
    pub mode: ModeOut,
    /// The top separated modes.
    pub top_modes: Vec<ModeOut>,
    /// Differential entropy in nats (uniform: ln π² ≈ 2.29).
    pub entropy: f64,
    /// Separated modes within 10 % of the highest density (capped; see docs/metrics.md).
    pub num_modes: usize,
    /// The count hit its cap (continuous symmetry or flat density).
    pub num_modes_capped: bool,
    /// Rotations drawn from the density, as unit quaternions (w, x, y, z) with w ≥ 0.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub samples_wxyz: Option<Vec<[f64; 4]>>,
    /// Rotations the model scored coarse to fine (`--fast-level`; the full grid scores all of
    /// its own).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub evaluations: Option<usize>,
    /// The turns, in degrees, of the views whose densities were averaged (`--turned-views`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub turned_views_deg: Option<Vec<f64>>,
}

/// `r` as a unit quaternion (w, x, y, z) with w ≥ 0.
pub fn quaternion_wxyz(r: &Rotation3<f64>) -> [f64; 4] {
    let q = UnitQuaternion::from_rotation_matrix(r);
    // One of ±q: the one with w ≥ 0, for a stable printout.
    let s = if q.w < 0.0 { -1.0 } else { 1.0 };
    [s * q.w, s * q.i, s * q.j, s * q.k]
}

impl ImagePrediction {
    /// The report of `prediction` for the image at `path`.
    pub fn new(path: &Path, grid_level: u32, p: &Prediction) -> ImagePrediction {
        let modes = (&p.mode, p.mode_log_density, &p.top_modes[..]);
        ImagePrediction::of(path, grid_level, modes, p.entropy, (p.num_modes, p.num_modes_capped), None)
    }

    /// The report of a coarse-to-fine `prediction` down to its density's level.
    pub fn from_sparse(path: &Path, p: &SparsePrediction) -> ImagePrediction {
        let modes = (&p.mode, p.mode_log_density, &p.top_modes[..]);
        let count = (p.num_modes, p.num_modes_capped);
        ImagePrediction::of(path, p.density.level(), modes, p.entropy, count, Some(p.density.evaluations()))
    }

    /// The fields both kinds of prediction share: the mode with its log density and the top
    /// modes, the entropy, the mode count and whether it was capped.
    fn of(
        path: &Path,
        grid_level: u32,
        (mode, mode_log_density, top): (&Rotation3<f64>, f64, &[hyperpose_metrics::Mode]),
        entropy: f64,
        (num_modes, num_modes_capped): (usize, bool),
        evaluations: Option<usize>,
    ) -> ImagePrediction {
        ImagePrediction {
            image: path.display().to_string(),
            grid_level,
            mode: ModeOut::new(mode, mode_log_density),
            top_modes: top.iter().map(|m| ModeOut::new(&m.rotation, m.log_density)).collect(),
            entropy,
            num_modes,
            num_modes_capped,
            samples_wxyz: None,
            evaluations,
            turned_views_deg: None,
        }
    }
}

/// Predicts every image of `req` as `hyperpose predict` does, calling `each` with each
/// image's report as soon as it is ready (and writing `density_out` and `plot`). Every image
/// is decoded, and every option checked, before the model loads.
pub fn predict(req: &PredictRequest, mut each: impl FnMut(&ImagePrediction) -> Result<()>) -> Result<()> {
    check_grid_level(req.grid_level)?;
    let sep = req.options.min_separation_deg;
    if !(sep.is_finite() && sep >= 0.0) {
        bail!("--min-separation-deg must be a non-negative number of degrees, got {sep}");
    }
    if let Some(out) = &req.density_out {
        if req.images.len() != 1 {
            bail!("--density-out takes exactly one image ({} given)", req.images.len());
        }
        check_output_path(out)?;
    }
    if let Some(out) = &req.plot {
        if req.images.len() != 1 {
            bail!(
                "--plot takes exactly one image ({} given): use `hyperpose plot distribution` per image",
                req.images.len()
            );
        }
        check_output_path(out)?;
        hyperpose_viz::Format::from_path(out)?;
    }
    if let Some(out) = &req.samples_out {
        if req.images.len() != 1 {
            bail!("--samples-out takes exactly one image ({} given)", req.images.len());
        }
        if req.samples == 0 {
            bail!("--samples-out needs --samples N (the number of rotations to draw)");
        }
        check_output_path(out)?;
    }
    let c2f = match req.fast_level {
        None => None,
        Some(level) => {
            if !(3..=hyperpose_metrics::MAX_FINE_LEVEL).contains(&level) {
                bail!("--fast-level {level}: coarse to fine goes from level 2 down to a level from 3 to 7");
            }
            if req.density_out.is_some() || req.plot.is_some() {
                bail!(
                    "--density-out and --plot need the full grid (--grid-level); --fast-level scores only part of it"
                );
            }
            if req.turned_views != 1 {
                bail!("--turned-views needs the full grid (--grid-level); --fast-level scores one view coarse to fine");
            }
            Some(hyperpose_metrics::CoarseToFine { level, ..hyperpose_metrics::CoarseToFine::default() })
        }
    };
    let images =
        req.images.iter().map(|p| load_image(p).context("cannot read an image")).collect::<Result<Vec<_>>>()?;
    if let Some(b) = req.bbox {
        for (path, img) in req.images.iter().zip(&images) {
            hyperpose_data::objects::check_bbox(b, img.width(), img.height())
                .map_err(|e| anyhow!("--bbox for {}: {e}", path.display()))?;
        }
    }
    let predictor = load_predictor(&req.checkpoint, &req.device)?;
    let angles = hyperpose_model::turned_views::view_angles(predictor.config(), req.turned_views)
        .with_context(|| format!("--turned-views {} with the run in {}", req.turned_views, req.checkpoint.display()))?;
    let grid = HopfGrid::new(req.grid_level)?;
    for (path, image) in req.images.iter().zip(&images) {
        let what = || format!("image {}", path.display());
        // Without a box the model resizes the whole image, as training resizes SYMSOL.
        let cropped = req.bbox.map(|b| predictor.preprocess(image, Some(b)));
        let image = cropped.as_ref().unwrap_or(image);
        let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(req.seed);
        let (mut report, samples) = match &c2f {
            Some(c2f) => {
                let p = predictor.predict_coarse_to_fine(image, c2f, &req.options).with_context(what)?;
                (ImagePrediction::from_sparse(path, &p), p.density.sample(req.samples, &mut rng))
            }
            None => {
                let p = if req.turned_views == 1 {
                    predictor.predict(image, &grid, &req.options)
                } else {
                    hyperpose_model::turned_views::predict(&predictor, image, &grid, &angles, &req.options)
                }
                .with_context(what)?;
                if let Some(out) = &req.density_out {
                    write_density(out, &p.density.log_densities_f32())?;
                }
                if let Some(out) = &req.plot {
                    crate::plot::save_density_plot(out, &grid, p.density.logits(), &[], Some(image))?;
                }
                let samples = if req.samples > 0 {
                    hyperpose_metrics::sample_grid(&grid, &p.density, req.samples, &mut rng)?
                } else {
                    Vec::new()
                };
                let mut report = ImagePrediction::new(path, req.grid_level, &p);
                report.turned_views_deg = (req.turned_views > 1).then(|| angles.clone());
                (report, samples)
            }
        };
        if req.samples > 0 {
            report.samples_wxyz = Some(samples.iter().map(quaternion_wxyz).collect());
        }
        if let Some(out) = &req.samples_out {
            let rows: Vec<f64> = samples.iter().flat_map(to_row_major).collect();
            crate::grid::write_npy(out, samples.len(), &rows, "the samples")?;
        }
        each(&report)?;
    }
    Ok(())
}

/// The text `hyperpose predict` prints for one image.
pub fn text(p: &ImagePrediction) -> String {
    let mut s = String::new();
    let r = &p.mode.rotation;
    let _ = writeln!(s, "{} (grid level {}):", p.image, p.grid_level);
    let q = p.mode.quaternion_wxyz;
    let _ = writeln!(
        s,
        "  mode: quaternion (w, x, y, z) = ({:.4}, {:.4}, {:.4}, {:.4}), log density {:.2}",
        q[0], q[1], q[2], q[3], p.mode.log_density
    );
    for row in r {
        let _ = writeln!(s, "        [{:8.4} {:8.4} {:8.4}]", row[0], row[1], row[2]);
    }
    let _ = writeln!(s, "  entropy {:.3} nats (uniform: 2.289)", p.entropy);
    if let Some(n) = p.evaluations {
        let _ = writeln!(s, "  coarse to fine: {n} rotations scored");
    }
    let capped = if p.num_modes_capped { "+ (continuous or flat)" } else { "" };
    let _ = writeln!(s, "  symmetric modes: {}{capped}", p.num_modes);
    for (i, m) in p.top_modes.iter().enumerate() {
        let q = m.quaternion_wxyz;
        let _ = writeln!(
            s,
            "  #{:<2} log density {:7.2}  quaternion ({:.4}, {:.4}, {:.4}, {:.4})",
            i + 1,
            m.log_density,
            q[0],
            q[1],
            q[2],
            q[3]
        );
    }
    if let Some(samples) = &p.samples_wxyz {
        let _ = writeln!(s, "  {} samples, the first:", samples.len());
        for q in samples.iter().take(3) {
            let _ = writeln!(s, "      quaternion ({:.4}, {:.4}, {:.4}, {:.4})", q[0], q[1], q[2], q[3]);
        }
    }
    s
}

/// Writes `[N]` float32 to `path` through a temporary file and a rename.
fn write_density(path: &Path, values: &[f32]) -> Result<()> {
    let name = path.file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "density.npy".into());
    let tmp = path.with_file_name(format!(".{name}.{}.tmp", std::process::id()));
    let result = (|| -> Result<()> {
        let file = std::fs::File::create(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
        let mut out = BufWriter::with_capacity(1 << 20, file);
        let mut writer =
            npyz::WriteOptions::new().default_dtype().shape(&[values.len() as u64]).writer(&mut out).begin_nd()?;
        writer.extend(values.iter().copied())?;
        writer.finish()?;
        let file = out.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        Ok(())
    })();
    if let Err(e) = result {
        let _ = std::fs::remove_file(&tmp);
        return Err(e.context(format!("cannot write the density to {}", path.display())));
    }
    std::fs::rename(&tmp, path).with_context(|| format!("cannot move {} to {}", tmp.display(), path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::tests::{scratch, tiny_run, tiny_turned_run};

    fn args(checkpoint: PathBuf, images: Vec<PathBuf>) -> PredictRequest {
        let options = PredictOptions { top_k: 3, ..PredictOptions::default() };
        PredictRequest { grid_level: 1, options, ..PredictRequest::new(checkpoint, images) }
    }

    fn run(req: PredictRequest) -> Result<Vec<ImagePrediction>> {
        let mut out = Vec::new();
        predict(&req, |p| {
            assert!(text(p).contains("symmetric modes"));
            out.push(p.clone());
            Ok(())
        })?;
        Ok(out)
    }

    #[test]
    fn predicts_any_image_size_and_writes_the_density() {
        let dir = scratch("predict");
        let run_dir = tiny_run(&dir);
        // 40×24: neither the training size nor square.
        let img = image::RgbImage::from_fn(40, 24, |x, y| image::Rgb([(x * 6) as u8, (y * 10) as u8, 128]));
        let png = dir.join("in.png");
        img.save(&png).unwrap();
        let npy = dir.join("density.npy");
        let refined = PredictOptions { refine: Some(Default::default()), top_k: 3, ..PredictOptions::default() };
        let a = PredictRequest {
            density_out: Some(npy.clone()),
            options: refined,
            ..args(run_dir.clone(), vec![png.clone()])
        };
        let p = run(a).unwrap();
        assert_eq!(p.len(), 1);
        assert_eq!(p[0].top_modes.len(), 3);
        // Gradient ascent from the grid argmax never ends below it.
        assert!(p[0].mode.log_density >= p[0].top_modes[0].log_density - 1e-6, "{p:?}");
        let bytes = std::fs::read(&npy).unwrap();
        let file = npyz::NpyFile::new(&bytes[..]).unwrap();
        assert_eq!(file.shape(), &[576]);
        let values: Vec<f32> = file.into_vec().unwrap();
        // A density: Σ exp(log p) · π²/N = 1.
        let total: f64 = values.iter().map(|&l| (l as f64).exp() * std::f64::consts::PI.powi(2) / 576.0).sum();
        assert!((total - 1.0).abs() < 1e-3, "{total}");
        // Several images in text mode.
        assert_eq!(run(args(run_dir, vec![png.clone(), png])).unwrap().len(), 2);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn samples_are_listed_and_written_and_coarse_to_fine_reports_its_cost() {
        let dir = scratch("predict-samples");
        let run_dir = tiny_run(&dir);
        let png = dir.join("in.png");
        image::RgbImage::from_fn(32, 32, |x, y| image::Rgb([(x * 8) as u8, (y * 8) as u8, 60])).save(&png).unwrap();
        let npy = dir.join("samples.npy");
        let a = PredictRequest {
            samples: 7,
            samples_out: Some(npy.clone()),
            seed: 3,
            ..args(run_dir.clone(), vec![png.clone()])
        };
        let p = run(a.clone()).unwrap();
        let listed = p[0].samples_wxyz.as_ref().unwrap();
        assert_eq!(listed.len(), 7);
        let bytes = std::fs::read(&npy).unwrap();
        let file = npyz::NpyFile::new(&bytes[..]).unwrap();
        assert_eq!(file.shape(), &[7, 3, 3]);
        let rows: Vec<f64> = file.into_vec().unwrap();
        // The file's matrices are the listed quaternions, and proper rotations.
        for (q, m) in listed.iter().zip(rows.chunks_exact(9)) {
            let r = so3_grid::Rotation3::from_matrix_unchecked(so3_grid::Matrix3::from_row_slice(m));
            assert!((quaternion_wxyz(&r).iter().zip(q).map(|(a, b)| (a - b).abs()).sum::<f64>()) < 1e-9);
            assert!((r.matrix().determinant() - 1.0).abs() < 1e-9);
        }
        // The same seed, the same samples; another seed, others.
        assert_eq!(run(a.clone()).unwrap()[0].samples_wxyz, p[0].samples_wxyz);
        assert_ne!(run(PredictRequest { seed: 4, ..a }).unwrap()[0].samples_wxyz, p[0].samples_wxyz);
        let fast = PredictRequest { fast_level: Some(4), samples: 5, ..args(run_dir.clone(), vec![png.clone()]) };
        let f = run(fast).unwrap();
        assert_eq!(f[0].grid_level, 4);
        assert!(f[0].evaluations.unwrap() < 294_912 && f[0].samples_wxyz.as_ref().unwrap().len() == 5, "{f:?}");
        assert!(text(&f[0]).contains("coarse to fine"));
        for (req, want) in [
            (PredictRequest { fast_level: Some(8), ..args(run_dir.clone(), vec![png.clone()]) }, "from 3 to 7"),
            (
                PredictRequest {
                    fast_level: Some(5),
                    density_out: Some(dir.join("d.npy")),
                    ..args(run_dir.clone(), vec![png.clone()])
                },
                "need the full grid",
            ),
            (PredictRequest { samples_out: Some(dir.join("s.npy")), ..args(run_dir, vec![png]) }, "needs --samples"),
        ] {
            let msg = format!("{:#}", run(req).unwrap_err());
            assert!(msg.contains(want), "{msg}");
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn turned_views_average_the_density_of_a_run_trained_with_turns() {
        let dir = scratch("predict-turned");
        let png = dir.join("img.png");
        image::RgbImage::from_fn(40, 40, |x, y| image::Rgb([(x * 6) as u8, (y * 6) as u8, 90])).save(&png).unwrap();
        // The tiny run trained without turns: refused, saying why.
        let plain = tiny_run(&dir);
        let msg =
            format!("{:#}", run(PredictRequest { turned_views: 3, ..args(plain, vec![png.clone()]) }).unwrap_err());
        assert!(msg.contains("without in-plane turns"), "{msg}");
        let run_dir = tiny_turned_run(&dir);
        let one = run(args(run_dir.clone(), vec![png.clone()])).unwrap().remove(0);
        let npy = dir.join("d.npy");
        let three = run(PredictRequest {
            turned_views: 3,
            density_out: Some(npy.clone()),
            ..args(run_dir.clone(), vec![png.clone()])
        })
        .unwrap()
        .remove(0);
        assert_eq!(one.turned_views_deg, None);
        assert_eq!(three.turned_views_deg, Some(vec![-40.0, 0.0, 40.0]));
        assert!((one.entropy - three.entropy).abs() > 1e-6, "{} {}", one.entropy, three.entropy);
        assert!(npy.exists());
        let msg = format!(
            "{:#}",
            run(PredictRequest { turned_views: 3, fast_level: Some(5), ..args(run_dir, vec![png]) }).unwrap_err()
        );
        assert!(msg.contains("--turned-views needs the full grid"), "{msg}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn bad_inputs_are_clear_errors() {
        let dir = scratch("predict-bad");
        let run_dir = tiny_run(&dir);
        let bad = dir.join("not-an-image.png");
        std::fs::write(&bad, b"this is not a PNG").unwrap();
        let msg = format!("{:#}", run(args(run_dir.clone(), vec![bad.clone()])).unwrap_err());
        assert!(msg.contains("not-an-image.png"), "{msg}");
        let msg = format!(
            "{:#}",
            run(PredictRequest { grid_level: 7, ..args(run_dir.clone(), vec![bad.clone()]) }).unwrap_err()
        );
        assert!(msg.contains("--grid-level 0 to 6"), "{msg}");
        let npy = dir.join("d.npy");
        let a =
            PredictRequest { density_out: Some(npy.clone()), ..args(run_dir.clone(), vec![bad.clone(), bad.clone()]) };
        let msg = format!("{:#}", run(a).unwrap_err());
        assert!(msg.contains("exactly one image"), "{msg}");
        let a = PredictRequest { density_out: Some(npy.clone()), ..args(run_dir, vec![bad]) };
        assert!(run(a).is_err());
        assert!(!npy.exists(), "nothing half-written");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
