//! `hyperpose predict`: the distribution over rotations of single images — its mode, the
//! top-K separated modes, the entropy, an estimate of the number of symmetric modes and,
//! optionally, the log density over the whole grid as a NumPy array.

use crate::common::{check_grid_level, check_output_path, image_features, load_checkpoint_on, CandleDensity};
use anyhow::{anyhow, bail, Context, Result};
use hyperpose_data::pascal3d::load_image;
use hyperpose_metrics::{
    estimate_mode_count, top_modes, DensityModel, EvalOptions, GridEvaluator, Mode, ModeCountOptions, RefineOptions,
};
use npyz::WriterBuilder;
use serde::Serialize;
use so3_grid::{to_row_major, to_row_major_f32, HopfGrid, Rotation3, UnitQuaternion};
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// Predict the distribution over rotations of one or more images.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Run folder written by `hyperpose train`.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Image files (PNG or JPEG, any size: resized as in training).
    #[arg(required = true)]
    pub images: Vec<PathBuf>,
    /// Grid level, 0 to 6 (5: 2 359 296 rotations).
    #[arg(long, default_value_t = 5)]
    pub grid_level: u32,
    /// Number of separated modes to list.
    #[arg(long, default_value_t = 5)]
    pub top_k: usize,
    /// Modes closer than this many degrees are one mode.
    #[arg(long, default_value_t = 30.0)]
    pub min_separation_deg: f64,
    /// Refine the mode by gradient ascent on the logit (IPDF: 100 steps of 1e-4).
    #[arg(long)]
    pub refine: bool,
    /// Write the log density over the grid as float32 .npy `[N]`, in the index order of
    /// `hyperpose grid` (one image only).
    #[arg(long)]
    pub density_out: Option<PathBuf>,
    /// Draw the distribution beside the image (IPDF's Mollweide/Hopf plot) to this
    /// `.png` or `.svg` file (one image only).
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// One JSON object per image on stdout instead of text.
    #[arg(long)]
    pub json: bool,
    /// Device for the model: cpu or cuda (a `cuda` build).
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Crop each image to this object box first, exactly as training crops boxed datasets
    /// (Pascal3D+, folder, BOP): the box enlarged by 1.1667 about its centre, clipped to the
    /// image, resized to the model's input size. `X0,Y0,X1,Y1` in pixel edges (`0,0,W,H` is the
    /// whole image; a Pascal3D+ annotation's 1-based `[x1 y1 x2 y2]` is `x1-1,y1-1,x2,y2`).
    #[arg(long, value_name = "X0,Y0,X1,Y1", value_parser = parse_bbox, allow_hyphen_values = true)]
    pub bbox: Option<[f64; 4]>,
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

#[derive(Serialize)]
struct ModeOut {
    rotation: [[f64; 3]; 3],
    quaternion_wxyz: [f64; 4],
    log_density: f64,
}

impl ModeOut {
    fn new(r: &Rotation3<f64>, log_density: f64) -> ModeOut {
        let m = to_row_major(r);
        let q = UnitQuaternion::from_rotation_matrix(r);
        // One of ±q: the one with w ≥ 0, for a stable printout.
        let s = if q.w < 0.0 { -1.0 } else { 1.0 };
        ModeOut {
            rotation: [[m[0], m[1], m[2]], [m[3], m[4], m[5]], [m[6], m[7], m[8]]],
            quaternion_wxyz: [s * q.w, s * q.i, s * q.j, s * q.k],
            log_density,
        }
    }
}

#[derive(Serialize)]
struct Prediction {
    image: String,
    grid_level: u32,
    mode: ModeOut,
    top_modes: Vec<ModeOut>,
    /// Differential entropy in nats (uniform: ln π² ≈ 2.29).
    entropy: f64,
    /// Separated modes within 10 % of the highest density (capped; see docs/metrics.md).
    num_modes: usize,
    num_modes_capped: bool,
}

/// Runs the prediction.
pub fn run(args: Args) -> Result<()> {
    check_grid_level(args.grid_level)?;
    if !(args.min_separation_deg.is_finite() && args.min_separation_deg >= 0.0) {
        bail!("--min-separation-deg must be a non-negative number of degrees");
    }
    if let Some(out) = &args.density_out {
        if args.images.len() != 1 {
            bail!("--density-out takes exactly one image ({} given)", args.images.len());
        }
        check_output_path(out)?;
    }
    if let Some(out) = &args.plot {
        if args.images.len() != 1 {
            bail!(
                "--plot takes exactly one image ({} given): use `hyperpose plot distribution` per image",
                args.images.len()
            );
        }
        check_output_path(out)?;
        hyperpose_viz::Format::from_path(out)?;
    }
    // Decode everything first: a bad file fails before any work.
    let images =
        args.images.iter().map(|p| load_image(p).context("cannot read an image")).collect::<Result<Vec<_>>>()?;
    let (model, cfg) = load_checkpoint_on(&args.checkpoint, &args.device)?;
    let images = match args.bbox {
        None => images,
        Some(b) => args
            .images
            .iter()
            .zip(images)
            .map(|(path, img)| {
                hyperpose_data::objects::check_bbox(b, img.width(), img.height())
                    .map_err(|e| anyhow!("--bbox for {}: {e}", path.display()))?;
                Ok(hyperpose_data::objects::fit_image(&img, Some(b), cfg.image_size as u32))
            })
            .collect::<Result<Vec<_>>>()?,
    };
    let options = EvalOptions { refine: args.refine.then(RefineOptions::default), ..EvalOptions::default() };
    let evaluator = GridEvaluator::new(HopfGrid::new(args.grid_level)?, options);
    let density_model = CandleDensity(&model);
    let count_opts = ModeCountOptions { min_separation: args.min_separation_deg.to_radians(), ..Default::default() };
    for (path, image) in args.images.iter().zip(&images) {
        let what = || format!("image {}", path.display());
        let features = density_model.prepare(&image_features(&model, image, cfg.image_size).with_context(what)?)?;
        let density = evaluator.density(&density_model, &features).map_err(|e| anyhow!("{e}")).with_context(what)?;
        let mode = evaluator.estimate(&density_model, &features, &density).map_err(|e| anyhow!("{e}"))?;
        let mode_logit = density_model.logits(&features, &[to_row_major_f32(&mode)])?[0];
        let grid = evaluator.grid();
        let modes: Vec<Mode> =
            top_modes(grid, &density, args.top_k, args.min_separation_deg.to_radians(), f64::INFINITY)?;
        let num_modes = estimate_mode_count(grid, &density, &count_opts)?;
        let p = Prediction {
            image: path.display().to_string(),
            grid_level: args.grid_level,
            mode: ModeOut::new(&mode, density.log_density_of_logit(mode_logit as f64)),
            top_modes: modes.iter().map(|m| ModeOut::new(&m.rotation, m.log_density)).collect(),
            entropy: density.entropy(),
            num_modes,
            num_modes_capped: num_modes >= count_opts.max_modes,
        };
        if let Some(out) = &args.density_out {
            write_density(out, &density.log_densities_f32())?;
        }
        if let Some(out) = &args.plot {
            crate::plot::save_density_plot(out, grid, density.logits(), &[], Some(image))?;
        }
        if args.json {
            println!("{}", serde_json::to_string(&p)?);
        } else {
            print_text(&p);
        }
    }
    Ok(())
}

fn print_text(p: &Prediction) {
    let r = &p.mode.rotation;
    println!("{} (grid level {}):", p.image, p.grid_level);
    println!(
        "  mode: quaternion (w, x, y, z) = ({:.4}, {:.4}, {:.4}, {:.4}), log density {:.2}",
        p.mode.quaternion_wxyz[0],
        p.mode.quaternion_wxyz[1],
        p.mode.quaternion_wxyz[2],
        p.mode.quaternion_wxyz[3],
        p.mode.log_density
    );
    for row in r {
        println!("        [{:8.4} {:8.4} {:8.4}]", row[0], row[1], row[2]);
    }
    println!("  entropy {:.3} nats (uniform: 2.289)", p.entropy);
    println!("  symmetric modes: {}{}", p.num_modes, if p.num_modes_capped { "+ (continuous or flat)" } else { "" });
    for (i, m) in p.top_modes.iter().enumerate() {
        let q = m.quaternion_wxyz;
        println!(
            "  #{:<2} log density {:7.2}  quaternion ({:.4}, {:.4}, {:.4}, {:.4})",
            i + 1,
            m.log_density,
            q[0],
            q[1],
            q[2],
            q[3]
        );
    }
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
    use crate::eval::tests::{scratch, tiny_run};

    fn args(checkpoint: PathBuf, images: Vec<PathBuf>) -> Args {
        Args {
            checkpoint,
            images,
            bbox: None,
            device: "cpu".into(),
            grid_level: 1,
            top_k: 3,
            min_separation_deg: 30.0,
            refine: false,
            density_out: None,
            plot: None,
            json: true,
        }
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
        run(Args { density_out: Some(npy.clone()), refine: true, ..args(run_dir.clone(), vec![png.clone()]) }).unwrap();
        let bytes = std::fs::read(&npy).unwrap();
        let file = npyz::NpyFile::new(&bytes[..]).unwrap();
        assert_eq!(file.shape(), &[576]);
        let values: Vec<f32> = file.into_vec().unwrap();
        // A density: Σ exp(log p) · π²/N = 1.
        let total: f64 = values.iter().map(|&l| (l as f64).exp() * std::f64::consts::PI.powi(2) / 576.0).sum();
        assert!((total - 1.0).abs() < 1e-3, "{total}");
        // Several images in text mode.
        run(Args { json: false, ..args(run_dir, vec![png.clone(), png]) }).unwrap();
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
        let msg = format!("{:#}", run(Args { grid_level: 7, ..args(run_dir.clone(), vec![bad.clone()]) }).unwrap_err());
        assert!(msg.contains("--grid-level 0 to 6"), "{msg}");
        let npy = dir.join("d.npy");
        let a = Args { density_out: Some(npy.clone()), ..args(run_dir.clone(), vec![bad.clone(), bad.clone()]) };
        let msg = format!("{:#}", run(a).unwrap_err());
        assert!(msg.contains("exactly one image"), "{msg}");
        let a = Args { density_out: Some(npy.clone()), ..args(run_dir, vec![bad]) };
        assert!(run(a).is_err());
        assert!(!npy.exists(), "nothing half-written");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
