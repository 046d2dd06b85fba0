//! `hyperpose eval`: score a trained run on a SYMSOL split (or on held-out synthetic
//! renders) with the metrics of the paper — log likelihood, spread, Acc@15/30, median error
//! — per shape, as JSON and as a Markdown table in the paper's layout.

use anyhow::{anyhow, bail, Context, Result};
use hyperpose_data::render::synthetic_example;
use hyperpose_data::symsol::parse_shapes;
use hyperpose_data::{open_samples, Sample, Shape};
use hyperpose_metrics::{
    AnnotationSet, EvalOptions, GridEvaluator, LikelihoodMode, RefineOptions, Report, ReportBuilder,
};
use hyperpose_model::DataFormat;
use serde::Serialize;
use so3_grid::HopfGrid;
use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::common::{
    check_grid_level, check_output_path, data_format, data_source, load_predictor, parse_objects, progress_bar,
    Selection,
};
use hyperpose_model::predict::ModelDensity;
use hyperpose_model::turned_views::{self, TurnedViewsDensity};

/// Offset between the training seed and the seed of held-out synthetic renders, so that
/// evaluation images are never training images.
pub const HELD_OUT_SEED_OFFSET: u64 = 0x4845_4C44_4F55_5421;

/// How the log likelihood is taken at the annotations.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum Likelihood {
    /// The model's density at each annotated rotation itself.
    #[default]
    Exact,
    /// The density of the nearest grid point (IPDF; compare with published tables).
    NearestGrid,
}

impl From<Likelihood> for LikelihoodMode {
    fn from(l: Likelihood) -> Self {
        match l {
            Likelihood::Exact => LikelihoodMode::Exact,
            Likelihood::NearestGrid => LikelihoodMode::NearestGrid,
        }
    }
}

/// What to evaluate and how: `hyperpose eval`'s options ([`EvalRequest::new`] gives its
/// defaults).
#[derive(Debug, Clone)]
#[cfg_attr(feature = "clap", derive(clap::Args))]
pub struct EvalRequest {
    /// Run folder written by `hyperpose train` (config, state.json, weights.safetensors).
    #[cfg_attr(feature = "clap", arg(long))]
    pub checkpoint: PathBuf,
    /// Dataset: SYMSOL (TFDS folder, raw folder or zip), a Pascal3D+ root, a folder with
    /// annotations.jsonl, or a BOP dataset (say which with --data-format). Without it:
    /// held-out synthetic renders.
    #[cfg_attr(feature = "clap", arg(long))]
    pub data: Option<PathBuf>,
    /// What --data holds: symsol, pascal3d, folder or bop. [default: folder when --data holds
    /// annotations.jsonl, else the run's data_format]
    #[cfg_attr(feature = "clap", arg(long))]
    pub data_format: Option<String>,
    /// Dataset split: train or test; for BOP also a split folder's name (test_primesense, …).
    /// Pascal3D+'s test split is the common protocol's: VOC2012 val, easy objects only.
    #[cfg_attr(feature = "clap", arg(long, default_value = "test"))]
    pub split: String,
    /// Pascal3D+ classes: `all` or names such as `car,chair`. [default: the run's, else all]
    #[cfg_attr(feature = "clap", arg(long))]
    pub classes: Option<String>,
    /// Folder or BOP objects: names (folder) or ids such as `1,5` (BOP). [default: the run's,
    /// else all]
    #[cfg_attr(feature = "clap", arg(long))]
    pub objects: Option<String>,
    /// BOP: keep object instances with at least this visible fraction. [default: the run's,
    /// else 0.1]
    #[cfg_attr(feature = "clap", arg(long, value_name = "FRACTION"))]
    pub min_visib: Option<f64>,
    /// Evaluation grid level, 0 to 6 (5: 2 359 296 rotations, the SYMSOL protocol).
    #[cfg_attr(feature = "clap", arg(long, default_value_t = 5))]
    pub grid_level: u32,
    /// Shapes to evaluate (`symsol1`, `symsol2`, `all` or names such as `cube,cone`);
    /// default: the shapes the run was trained on.
    #[cfg_attr(feature = "clap", arg(long))]
    pub shapes: Option<String>,
    /// Evaluate at most this many images (in dataset order).
    #[cfg_attr(feature = "clap", arg(long))]
    pub limit: Option<usize>,
    /// Held-out synthetic renders per shape when no --data is given.
    #[cfg_attr(feature = "clap", arg(long, default_value_t = 20))]
    pub synthetic_per_shape: usize,
    /// Log likelihood at the annotations themselves or at their nearest grid points.
    #[cfg_attr(feature = "clap", arg(long, value_enum, default_value_t = Likelihood::Exact))]
    pub likelihood: Likelihood,
    /// Refine the grid argmax by gradient ascent on the logit (IPDF: 100 steps of 1e-4).
    #[cfg_attr(feature = "clap", arg(long))]
    pub refine: bool,
    /// Score each image's density averaged over this many views of it turned about the
    /// camera axis, within the turns the run was trained with (4: ±15° and ±45° for
    /// `uniform:60`); evens out the heights of a symmetric solid's modes, each view costing 4-5
    /// plain ones. 1: the image as it is, the paper's protocol.
    #[cfg_attr(feature = "clap", arg(long, value_name = "N", default_value_t = 1))]
    pub turned_views: usize,
    /// Draw the first N images with their densities into this folder (created).
    #[cfg_attr(feature = "clap", arg(skip))]
    pub plots: Option<(PathBuf, usize)>,
    /// Device for the model: cpu or cuda (a `cuda` build; the grid's logsumexp and the
    /// metrics stay on the CPU).
    #[cfg_attr(feature = "clap", arg(long, default_value = "cpu"))]
    pub device: String,
    /// Output JSON file (written atomically at the end).
    #[cfg_attr(feature = "clap", arg(long))]
    pub out: PathBuf,
    /// No progress bar and no table.
    #[cfg_attr(feature = "clap", arg(long, short))]
    pub quiet: bool,
}

impl EvalRequest {
    /// `hyperpose eval --checkpoint CHECKPOINT --out OUT`'s defaults: the test split of
    /// 20 held-out synthetic renders per shape, level 5, exact likelihood, on the CPU.
    pub fn new(checkpoint: impl Into<PathBuf>, out: impl Into<PathBuf>) -> EvalRequest {
        EvalRequest {
            checkpoint: checkpoint.into(),
            data: None,
            data_format: None,
            split: "test".into(),
            classes: None,
            objects: None,
            min_visib: None,
            grid_level: 5,
            shapes: None,
            limit: None,
            synthetic_per_shape: 20,
            likelihood: Likelihood::Exact,
            refine: false,
            turned_views: 1,
            plots: None,
            device: "cpu".into(),
            out: out.into(),
            quiet: false,
        }
    }
}

/// What [`evaluate`] measured (and wrote to the request's `out`).
#[derive(Debug, Clone)]
pub struct Evaluation {
    /// Per-class and mean metrics.
    pub report: Report,
    /// The JSON document written: the report plus how it was made.
    pub json: serde_json::Value,
    /// Images evaluated.
    pub images: usize,
    /// Rotations of the grid.
    pub grid_size: usize,
    /// Wall-clock seconds.
    pub seconds: f64,
    /// The turns, in degrees, of the views whose densities were averaged (`--turned-views`);
    /// `None` for the image alone.
    pub turned_views_deg: Option<Vec<f64>>,
}

/// What the JSON report holds: the report plus how it was made.
#[derive(Serialize)]
struct EvalOutput<'a> {
    #[serde(flatten)]
    report: &'a Report,
    grid_level: u32,
    checkpoint: String,
    data: String,
    split: String,
    likelihood: LikelihoodMode,
    refine: bool,
    /// The turns of the averaged views, degrees; absent for the image alone.
    #[serde(skip_serializing_if = "Option::is_none")]
    turned_views_deg: Option<Vec<f64>>,
    images: usize,
    seconds: f64,
}

/// Evaluates a run as `hyperpose eval` does and writes the JSON report atomically.
pub fn evaluate(args: &EvalRequest) -> Result<Evaluation> {
    check_grid_level(args.grid_level)?;
    check_output_path(&args.out)?;
    let predictor = load_predictor(&args.checkpoint, &args.device)?;
    let cfg = predictor.config().clone();
    let shapes: Vec<Shape> = match &args.shapes {
        Some(spec) => parse_shapes(spec)?,
        None => parse_shapes(&cfg.shapes.join(","))?,
    };
    if shapes.is_empty() {
        bail!("no shapes to evaluate");
    }
    let size = cfg.image_size;
    let view_angles = turned_views::view_angles(&cfg, args.turned_views).with_context(|| {
        format!("--turned-views {} with the run in {}", args.turned_views, args.checkpoint.display())
    })?;
    let start = Instant::now();

    let (samples, total, data_desc): (Box<dyn Iterator<Item = Result<Sample>> + Send>, Option<usize>, String) =
        match &args.data {
            Some(path) => {
                let format = data_format(args.data_format.as_deref(), path, cfg.data_format)?;
                let classes = match &args.classes {
                    Some(c) => hyperpose_data::pascal3d::parse_classes(c)?,
                    None if !cfg.classes.is_empty() => cfg.classes.clone(),
                    None => hyperpose_data::pascal3d::CLASSES.iter().map(|c| c.to_string()).collect(),
                };
                // The run's own selection when it trained on this kind of data.
                let same_kind = format == cfg.data_format;
                let objects = match &args.objects {
                    Some(o) => parse_objects(o)?,
                    None if same_kind => cfg.objects.clone(),
                    None => Vec::new(),
                };
                let min_visib_fract = args.min_visib.unwrap_or(if same_kind {
                    cfg.min_visib_fract
                } else {
                    hyperpose_model::config::DEFAULT_MIN_VISIB_FRACT
                });
                let sel = Selection { split: &args.split, shapes: shapes.clone(), classes, objects, min_visib_fract };
                let source = data_source(path, format, &sel)?;
                // Every data error names its file already.
                let (it, n) = open_samples(&source, Some(size as u32))?;
                let total = args
                    .limit
                    .map_or(n, |l| Some(n.map_or(l, |n| n.min(l))))
                    .or_else(|| args.split.parse().ok().and_then(|split| estimated_len(path, split, shapes.len())));
                let desc = match format {
                    DataFormat::Symsol => path.display().to_string(),
                    f => format!("{} ({})", path.display(), f.name()),
                };
                (Box::new(it.map(|r| r.map_err(anyhow::Error::from))), total, desc)
            }
            None => {
                if args.data_format.is_some() {
                    bail!("--data-format needs --data");
                }
                let seed = cfg.seed.wrapping_add(HELD_OUT_SEED_OFFSET);
                let n = shapes.len() * args.synthetic_per_shape;
                let n = args.limit.map_or(n, |l| l.min(n));
                let shapes = shapes.clone();
                let it = (0..n).map(move |i| {
                    let shape = shapes[i % shapes.len()];
                    let ex = synthetic_example(shape, seed, (i / shapes.len()) as u64, size as u32);
                    Ok(Sample {
                        class: shape.name().to_string(),
                        image: ex.image,
                        rotation: ex.rotation,
                        equivalent: ex.equivalent,
                        image_path: None,
                        bbox: None,
                    })
                });
                (Box::new(it), Some(n), format!("synthetic (held-out seed {seed})"))
            }
        };

    let grid = HopfGrid::new(args.grid_level)?;
    let options = EvalOptions { likelihood: args.likelihood.into(), refine: args.refine.then(RefineOptions::default) };
    let evaluator = GridEvaluator::new(grid, options);
    let density = ModelDensity(predictor.model());
    let views_density = TurnedViewsDensity(predictor.model());

    if let Some((dir, _)) = &args.plots {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create the plot folder {}", dir.display()))?;
    }
    let bar = progress_bar(total, args.quiet);
    // indicatif draws nothing off a terminal: logs get a plain line every tenth of the way.
    let plain = !args.quiet && !std::io::IsTerminal::is_terminal(&std::io::stderr());
    let plain_every = total.map_or(10, |n| (n / 10).max(1));
    let mut builder = ReportBuilder::new();
    for (i, example) in samples.enumerate() {
        if args.limit.is_some_and(|l| i >= l) {
            break;
        }
        let ex = example.with_context(|| format!("cannot read example {i}"))?;
        let what = || format!("example {i} ({})", ex.class);
        let annotations = AnnotationSet::new(ex.equivalent.clone()).map_err(anyhow::Error::from).with_context(what)?;
        let (m, grid_density) = if args.turned_views == 1 {
            let features = predictor.prepare(&ex.image).with_context(what)?;
            evaluator.evaluate_with_density(&density, &features, &annotations).map_err(|e| anyhow!("{e}"))
        } else {
            let views = TurnedViewsDensity::prepare(&predictor, &ex.image, &view_angles, evaluator.grid())
                .with_context(what)?;
            evaluator.evaluate_with_density(&views_density, &views, &annotations).map_err(|e| anyhow!("{e}"))
        }
        .with_context(what)?;
        builder.add(&ex.class, m);
        if let Some((dir, n)) = &args.plots {
            if i < *n {
                let path = dir.join(format!("{i:04}-{}.png", ex.class));
                crate::plot::save_density_plot(
                    &path,
                    evaluator.grid(),
                    grid_density.logits(),
                    &ex.equivalent,
                    Some(&ex.image),
                )?;
            }
        }
        // The total is an estimate (shapes assumed equally frequent): never show a count past it.
        let total = total.map(|n| n.max(i + 1));
        if let Some(n) = total.filter(|&n| n as u64 > bar.length().unwrap_or(u64::MAX)) {
            bar.set_length(n as u64);
        }
        bar.inc(1);
        if plain && (i + 1) % plain_every == 0 {
            let secs = start.elapsed().as_secs_f64();
            let rate = (i + 1) as f64 / secs.max(1e-9);
            match total {
                Some(n) => eprintln!(
                    "evaluated {}/{n} images, {rate:.2} images/s, ETA {:.0} s",
                    i + 1,
                    n.saturating_sub(i + 1) as f64 / rate
                ),
                None => eprintln!("evaluated {} images, {rate:.2} images/s", i + 1),
            }
        }
    }
    bar.finish_and_clear();
    if builder.is_empty() {
        bail!("no images were evaluated (empty dataset, --limit 0 or no example of the chosen shapes)");
    }
    let report = builder.finish()?;
    let seconds = start.elapsed().as_secs_f64();
    let turned_views_deg = (args.turned_views > 1).then_some(view_angles);
    let out = EvalOutput {
        report: &report,
        grid_level: args.grid_level,
        checkpoint: args.checkpoint.display().to_string(),
        data: data_desc,
        split: args.split.clone(),
        likelihood: options.likelihood,
        refine: args.refine,
        turned_views_deg: turned_views_deg.clone(),
        images: builder.len(),
        seconds,
    };
    let json = serde_json::to_value(&out)?;
    let mut bytes = serde_json::to_vec_pretty(&json)?;
    bytes.push(b'\n');
    hyperpose_io::write_atomic(&args.out, &bytes)?;
    Ok(Evaluation { images: builder.len(), grid_size: evaluator.grid().len(), seconds, json, report, turned_views_deg })
}

/// Images of `shapes` shapes in a TFDS split, from `dataset_info.json` (SYMSOL has the same
/// number of each of its 8 shapes); only sizes the progress bar.
fn estimated_len(path: &Path, split: hyperpose_data::Split, shapes: usize) -> Option<usize> {
    let dir = hyperpose_data::symsol::find_tfds_dir(path)?;
    let all = hyperpose_data::symsol::TfdsDir::open(&dir).ok()?.declared_len(split)? as usize;
    Some((all * shapes).div_ceil(Shape::ALL.len()))
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use hyperpose_model::{HeadConfig, ModelConfig, TrainConfig};
    use hyperpose_train::train::Trainer;

    /// A fresh scratch folder.
    pub(crate) fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("hyperpose-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    /// An untrained but complete run folder `dir/name` of `cfg` with a small model at 32×32.
    fn tiny_run_of(dir: &Path, name: &str, cfg: TrainConfig) -> PathBuf {
        let model = ModelConfig { head: HeadConfig::Hyper { hidden: 16 }, ..ModelConfig::default() };
        let run = dir.join(name);
        std::fs::create_dir_all(&run).unwrap();
        Trainer::new(TrainConfig { image_size: 32, model, ..cfg }).unwrap().checkpoint(&run).unwrap();
        run
    }

    /// An untrained but complete run folder (small model, 32×32 images).
    pub(crate) fn tiny_run(dir: &Path) -> PathBuf {
        let shapes = vec!["cube".into(), "cone".into()];
        tiny_run_of(dir, "run", TrainConfig { shapes, ..TrainConfig::default() })
    }

    #[test]
    fn turned_views_average_within_the_runs_turns() {
        let dir = scratch("eval-turned");
        // A run trained without turns refuses them, naming why.
        let plain_run = tiny_run(&dir);
        let e = evaluate(&EvalRequest { turned_views: 4, ..args(plain_run, dir.join("no.json")) }).unwrap_err();
        assert!(format!("{e:#}").contains("without in-plane turns"), "{e:#}");
        assert!(!dir.join("no.json").exists());
        // One trained with turns of up to ±60° takes views at ±30°.
        let run = tiny_turned_run(&dir);
        let (one, two) = (dir.join("one.json"), dir.join("two.json"));
        evaluate(&args(run.clone(), one.clone())).unwrap();
        evaluate(&EvalRequest { turned_views: 2, ..args(run, two.clone()) }).unwrap();
        let read = |p: &Path| -> serde_json::Value { serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap() };
        let (v1, v2) = (read(&one), read(&two));
        assert!(v1.get("turned_views_deg").is_none(), "{v1}");
        assert_eq!(v2["turned_views_deg"], serde_json::json!([-30.0, 30.0]));
        let ll = |v: &serde_json::Value| v["mean"]["log_likelihood"].as_f64().unwrap();
        assert!(ll(&v2).is_finite() && (ll(&v1) - ll(&v2)).abs() > 1e-6, "{} {}", ll(&v1), ll(&v2));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// [`tiny_run`] of a run trained with in-plane turns of up to ±60° (`turned-run`).
    pub(crate) fn tiny_turned_run(dir: &Path) -> PathBuf {
        let turns = hyperpose_data::augment::InPlaneRotation::Uniform { max_deg: 60.0 };
        let cfg = TrainConfig { shapes: vec!["cube".into()], in_plane_rotation: turns, ..TrainConfig::default() };
        tiny_run_of(dir, "turned-run", cfg)
    }

    fn args(checkpoint: PathBuf, out: PathBuf) -> EvalRequest {
        EvalRequest { grid_level: 1, synthetic_per_shape: 2, quiet: true, ..EvalRequest::new(checkpoint, out) }
    }

    #[test]
    fn evaluates_a_run_on_held_out_renders() {
        let dir = scratch("eval");
        let run_dir = tiny_run(&dir);
        let out = dir.join("eval.json");
        evaluate(&args(run_dir.clone(), out.clone())).unwrap();
        let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
        assert_eq!(v["grid_level"], 1);
        assert_eq!(v["images"], 4);
        for class in ["cube", "cone"] {
            let c = &v["per_class"][class];
            assert_eq!(c["count"], 2, "{v}");
            let ll = c["log_likelihood"].as_f64().unwrap();
            // An untrained model is close to uniform (−2.29) and far below the L1 ceiling.
            assert!(ll > -6.0 && ll < 4.0, "{ll}");
            assert!(c["spread_deg"].as_f64().unwrap() > 0.0);
        }
        assert_eq!(v["mean"]["count"], 4);
        assert!(v["checkpoint"].as_str().unwrap().contains("run"));
        assert!(v["data"].as_str().unwrap().starts_with("synthetic"));
        // The nearest-grid mode and refinement run too, with --limit.
        let out2 = dir.join("eval2.json");
        let a = EvalRequest {
            likelihood: Likelihood::NearestGrid,
            refine: true,
            limit: Some(1),
            ..args(run_dir, out2.clone())
        };
        evaluate(&a).unwrap();
        let v2: serde_json::Value = serde_json::from_slice(&std::fs::read(&out2).unwrap()).unwrap();
        assert_eq!(v2["images"], 1);
        assert_eq!(v2["likelihood"], "nearest-grid");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn bad_inputs_are_clear_errors_and_write_nothing() {
        let dir = scratch("eval-bad");
        let out = dir.join("eval.json");
        // A folder without weights.
        let empty = dir.join("empty");
        std::fs::create_dir_all(&empty).unwrap();
        std::fs::write(empty.join("state.json"), "{}").unwrap();
        let msg = format!("{:#}", evaluate(&args(empty.clone(), out.clone())).unwrap_err());
        assert!(msg.contains("weights.safetensors") && msg.contains("empty"), "{msg}");
        // Grid level out of range.
        let msg =
            format!("{:#}", evaluate(&EvalRequest { grid_level: 9, ..args(empty.clone(), out.clone()) }).unwrap_err());
        assert!(msg.contains("--grid-level 0 to 6"), "{msg}");
        // Output folder missing.
        let msg = format!("{:#}", evaluate(&args(empty.clone(), dir.join("no/such/out.json"))).unwrap_err());
        assert!(msg.contains("does not exist"), "{msg}");
        // A dataset path that is not a dataset.
        let run_dir = tiny_run(&dir);
        let a = EvalRequest { data: Some(dir.join("missing-dataset")), ..args(run_dir, out.clone()) };
        let msg = format!("{:#}", evaluate(&a).unwrap_err());
        assert!(msg.contains("missing-dataset"), "{msg}");
        assert!(!out.exists(), "nothing half-written");
        let leftovers: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
            .collect();
        assert!(leftovers.is_empty());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
