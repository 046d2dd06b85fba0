//! `hyperpose eval`: score a trained run on a SYMSOL split (or on held-out synthetic
//! renders) with the metrics of the paper — log likelihood, spread, Acc@15/30, median error
//! — per shape, as JSON and as a Markdown table in the paper's layout.

use anyhow::{anyhow, bail, Context, Result};
use candle_core::Tensor;
use hyperpose_data::render::synthetic_example;
use hyperpose_data::symsol::parse_shapes;
use hyperpose_data::{open_examples, DataSource, Example, Shape};
use hyperpose_metrics::{
    AnnotationSet, DensityModel, EvalOptions, GridEvaluator, LikelihoodMode, RefineOptions, Report, ReportBuilder,
};
use hyperpose_model::density::PreparedImage;
use hyperpose_model::{Model, ModelError, TrainConfig};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use serde::Serialize;
use so3_grid::{HopfGrid, MAX_LEVEL};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Offset between the training seed and the seed of held-out synthetic renders, so that
/// evaluation images are never training images.
pub const HELD_OUT_SEED_OFFSET: u64 = 0x4845_4C44_4F55_5421;

/// Which split of a dataset.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum SplitArg {
    /// The training split.
    Train,
    /// The test split.
    Test,
}

impl From<SplitArg> for hyperpose_data::Split {
    fn from(s: SplitArg) -> Self {
        match s {
            SplitArg::Train => hyperpose_data::Split::Train,
            SplitArg::Test => hyperpose_data::Split::Test,
        }
    }
}

/// How the log likelihood is taken at the annotations.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum LikelihoodArg {
    /// The model's density at each annotated rotation itself.
    Exact,
    /// The density of the nearest grid point (IPDF; compare with published tables).
    NearestGrid,
}

impl From<LikelihoodArg> for LikelihoodMode {
    fn from(l: LikelihoodArg) -> Self {
        match l {
            LikelihoodArg::Exact => LikelihoodMode::Exact,
            LikelihoodArg::NearestGrid => LikelihoodMode::NearestGrid,
        }
    }
}

/// Evaluate a trained run: log likelihood, spread, Acc@15, Acc@30 and median error per shape.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Run folder written by `hyperpose train` (config, state.json, weights.safetensors).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// SYMSOL dataset (TFDS folder, raw folder or zip). Without it: held-out synthetic renders.
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Dataset split.
    #[arg(long, value_enum, default_value_t = SplitArg::Test)]
    pub split: SplitArg,
    /// Evaluation grid level, 0 to 6 (5: 2 359 296 rotations, the SYMSOL protocol).
    #[arg(long, default_value_t = 5)]
    pub grid_level: u32,
    /// Shapes to evaluate (`symsol1`, `symsol2`, `all` or names such as `cube,cone`);
    /// default: the shapes the run was trained on.
    #[arg(long)]
    pub shapes: Option<String>,
    /// Evaluate at most this many images (in dataset order).
    #[arg(long)]
    pub limit: Option<usize>,
    /// Held-out synthetic renders per shape when no --data is given.
    #[arg(long, default_value_t = 20)]
    pub synthetic_per_shape: usize,
    /// Log likelihood at the annotations themselves or at their nearest grid points.
    #[arg(long, value_enum, default_value_t = LikelihoodArg::Exact)]
    pub likelihood: LikelihoodArg,
    /// Refine the grid argmax by gradient ascent on the logit (IPDF: 100 steps of 1e-4).
    #[arg(long)]
    pub refine: bool,
    /// Draw the first N evaluated images with their densities and annotations into DIR
    /// (`DIR/0000-cube.png`, …): `--plots DIR N`.
    #[arg(long, num_args = 2, value_names = ["DIR", "N"])]
    pub plots: Vec<String>,
    /// Output JSON file (written atomically at the end).
    #[arg(long)]
    pub out: PathBuf,
    /// No progress bar and no table.
    #[arg(long, short)]
    pub quiet: bool,
}

/// What `--out` receives: the report plus how it was made.
#[derive(Serialize)]
struct EvalOutput<'a> {
    #[serde(flatten)]
    report: &'a Report,
    grid_level: u32,
    checkpoint: String,
    data: String,
    split: &'static str,
    likelihood: LikelihoodMode,
    refine: bool,
    images: usize,
    seconds: f64,
}

/// The candle model as a [`DensityModel`] whose input is one prepared image (its feature
/// vector and generated MLP, see [`CandleDensity::prepare`]).
pub struct CandleDensity<'a>(pub &'a Model);

impl CandleDensity<'_> {
    /// Prepares one image's features `[1, F]` for the many queries of an evaluation (the
    /// hypernetwork's MLP is generated once, not per call).
    pub fn prepare(&self, features: &Tensor) -> Result<PreparedImage> {
        Ok(self.0.prepare(features)?)
    }
}

impl DensityModel for CandleDensity<'_> {
    type Input = PreparedImage;
    type Error = ModelError;

    fn logits(&self, image: &PreparedImage, rotations: &[[f32; 9]]) -> Result<Vec<f32>, ModelError> {
        self.0.prepared_logits_at(image, rotations)
    }

    fn grid_logits(
        &self,
        image: &PreparedImage,
        grid: &HopfGrid,
        rotations: &[[f32; 9]],
    ) -> Result<Vec<f32>, ModelError> {
        self.0.prepared_logits_on_grid(image, grid, rotations)
    }
}

/// Checks a run folder before loading it, for messages that say what is missing.
pub fn load_checkpoint(dir: &Path) -> Result<(Model, TrainConfig)> {
    if !dir.is_dir() {
        bail!("checkpoint {} is not a folder (pass the run folder of `hyperpose train`)", dir.display());
    }
    for file in ["state.json", "weights.safetensors"] {
        if !dir.join(file).is_file() {
            bail!("checkpoint folder {} has no {file}: is it a finished `hyperpose train` run?", dir.display());
        }
    }
    Model::load(dir).with_context(|| format!("cannot load the checkpoint {}", dir.display()))
}

/// `--plots DIR N`: the folder (created) and how many images to draw.
fn parse_plots(values: &[String]) -> Result<Option<(PathBuf, usize)>> {
    match values {
        [] => Ok(None),
        [dir, n] => {
            let n: usize = n.parse().with_context(|| format!("--plots DIR N: N must be a whole number, got `{n}`"))?;
            let dir = PathBuf::from(dir);
            std::fs::create_dir_all(&dir)
                .with_context(|| format!("cannot create the plot folder {}", dir.display()))?;
            Ok(Some((dir, n)))
        }
        _ => bail!("--plots takes a folder and a count: --plots DIR N"),
    }
}

/// Checks a grid level.
pub fn check_grid_level(level: u32) -> Result<()> {
    if level > MAX_LEVEL {
        bail!("grid level {level} is out of range: use --grid-level 0 to {MAX_LEVEL}");
    }
    Ok(())
}

/// The feature vector of one image, resized as the training loader does (triangle filter
/// to `size`×`size`, RGB scaled to [0, 1]).
pub fn image_features(model: &Model, image: &image::RgbImage, size: usize) -> Result<Tensor> {
    if image.width() == 0 || image.height() == 0 {
        bail!("image is empty ({}×{})", image.width(), image.height());
    }
    let s = size as u32;
    let resized;
    let img = if image.width() == s && image.height() == s {
        image
    } else {
        resized = image::imageops::resize(image, s, s, image::imageops::FilterType::Triangle);
        &resized
    };
    let mut buf = vec![0f32; 3 * size * size];
    hyperpose_data::loader::write_planar(img, &mut buf);
    let t = model.images_tensor(&buf, 1, size, size)?;
    Ok(model.features(&t)?)
}

/// Writes `bytes` to `path` through a sibling temporary file (fsynced, then renamed).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    hyperpose_model::checkpoint::atomic_write(path, bytes).with_context(|| format!("cannot write {}", path.display()))
}

/// Fails early (before a long evaluation) if `path` cannot be written.
pub fn check_output_path(path: &Path) -> Result<()> {
    if path.is_dir() {
        bail!("output {} is a folder; give a file name", path.display());
    }
    let parent = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    if !parent.is_dir() {
        bail!("cannot write {}: folder {} does not exist", path.display(), parent.display());
    }
    Ok(())
}

/// Runs the evaluation and writes the report.
pub fn run(args: Args) -> Result<()> {
    check_grid_level(args.grid_level)?;
    check_output_path(&args.out)?;
    let (model, cfg) = load_checkpoint(&args.checkpoint)?;
    let shapes: Vec<Shape> = match &args.shapes {
        Some(spec) => parse_shapes(spec)?,
        None => parse_shapes(&cfg.shapes.join(","))?,
    };
    if shapes.is_empty() {
        bail!("no shapes to evaluate");
    }
    let size = cfg.image_size;
    let start = Instant::now();

    let (examples, total, data_desc): (Box<dyn Iterator<Item = Result<Example>> + Send>, Option<usize>, String) =
        match &args.data {
            Some(path) => {
                let source =
                    DataSource::Symsol { path: path.clone(), split: args.split.into(), shapes: shapes.clone() };
                let it =
                    open_examples(&source).with_context(|| format!("cannot open the dataset {}", path.display()))?;
                let total = args.limit.or_else(|| estimated_len(path, args.split.into(), shapes.len()));
                (Box::new(it.map(|r| r.map_err(anyhow::Error::from))), total, path.display().to_string())
            }
            None => {
                let seed = cfg.seed.wrapping_add(HELD_OUT_SEED_OFFSET);
                let n = shapes.len() * args.synthetic_per_shape;
                let n = args.limit.map_or(n, |l| l.min(n));
                let shapes = shapes.clone();
                let it = (0..n).map(move |i| {
                    let shape = shapes[i % shapes.len()];
                    Ok(synthetic_example(shape, seed, (i / shapes.len()) as u64, size as u32))
                });
                (Box::new(it), Some(n), format!("synthetic (held-out seed {seed})"))
            }
        };

    let grid = HopfGrid::new(args.grid_level)?;
    let options = EvalOptions { likelihood: args.likelihood.into(), refine: args.refine.then(RefineOptions::default) };
    let evaluator = GridEvaluator::new(grid, options);
    let density = CandleDensity(&model);

    let plots = parse_plots(&args.plots)?;
    let bar = progress_bar(total, args.quiet);
    // indicatif draws nothing off a terminal: logs get a plain line every tenth of the way.
    let plain = !args.quiet && !std::io::IsTerminal::is_terminal(&std::io::stderr());
    let plain_every = total.map_or(10, |n| (n / 10).max(1));
    let mut builder = ReportBuilder::new();
    for (i, example) in examples.enumerate() {
        if args.limit.is_some_and(|l| i >= l) {
            break;
        }
        let ex = example.with_context(|| format!("cannot read example {i}"))?;
        let what = || format!("example {i} ({})", ex.shape.name());
        let features = density.prepare(&image_features(&model, &ex.image, size).with_context(what)?)?;
        let annotations = AnnotationSet::new(ex.equivalent.clone()).map_err(anyhow::Error::from).with_context(what)?;
        let (m, grid_density) = evaluator
            .evaluate_with_density(&density, &features, &annotations)
            .map_err(|e| anyhow!("{e}"))
            .with_context(what)?;
        builder.add(ex.shape.name(), m);
        if let Some((dir, n)) = &plots {
            if i < *n {
                let path = dir.join(format!("{i:04}-{}.png", ex.shape.name()));
                super::plot::save_density_plot(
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
    let out = EvalOutput {
        report: &report,
        grid_level: args.grid_level,
        checkpoint: args.checkpoint.display().to_string(),
        data: data_desc,
        split: hyperpose_data::Split::from(args.split).name(),
        likelihood: options.likelihood,
        refine: args.refine,
        images: builder.len(),
        seconds: start.elapsed().as_secs_f64(),
    };
    let mut json = serde_json::to_vec_pretty(&out)?;
    json.push(b'\n');
    write_atomic(&args.out, &json)?;
    if !args.quiet {
        print!("{}", report.markdown());
        println!(
            "\n{} images, grid level {} ({} rotations), log likelihood: {}; {:.1} s; wrote {}",
            builder.len(),
            args.grid_level,
            evaluator.grid().len(),
            options.likelihood,
            out.seconds,
            args.out.display()
        );
    }
    Ok(())
}

/// Images of `shapes` shapes in a TFDS split, from `dataset_info.json` (SYMSOL has the same
/// number of each of its 8 shapes); only sizes the progress bar.
fn estimated_len(path: &Path, split: hyperpose_data::Split, shapes: usize) -> Option<usize> {
    let dir = hyperpose_data::symsol::find_tfds_dir(path)?;
    let all = hyperpose_data::symsol::TfdsDir::open(&dir).ok()?.declared_len(split)? as usize;
    Some((all * shapes).div_ceil(Shape::ALL.len()))
}

/// A bar with ETA when the count is known, a counter with rate otherwise; hidden when quiet.
pub fn progress_bar(total: Option<usize>, quiet: bool) -> ProgressBar {
    let bar = match total {
        Some(n) => ProgressBar::new(n as u64).with_style(
            ProgressStyle::with_template("{bar:40} {pos}/{len} images [{elapsed_precise} < {eta_precise}, {per_sec}]")
                .expect("valid template"),
        ),
        None => ProgressBar::new_spinner().with_style(
            ProgressStyle::with_template("{spinner} {pos} images [{elapsed_precise}, {per_sec}]")
                .expect("valid template"),
        ),
    };
    if quiet {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    }
    bar
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use hyperpose_model::train::Trainer;
    use hyperpose_model::{HeadConfig, ModelConfig};

    /// A fresh scratch folder.
    pub(crate) fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("hyperpose-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    /// An untrained but complete run folder (small model, 32×32 images).
    pub(crate) fn tiny_run(dir: &Path) -> PathBuf {
        let cfg = TrainConfig {
            image_size: 32,
            shapes: vec!["cube".into(), "cone".into()],
            model: ModelConfig { head: HeadConfig::Hyper { hidden: 16 }, ..ModelConfig::default() },
            ..TrainConfig::default()
        };
        let run = dir.join("run");
        std::fs::create_dir_all(&run).unwrap();
        Trainer::new(cfg).unwrap().checkpoint(&run).unwrap();
        run
    }

    fn args(checkpoint: PathBuf, out: PathBuf) -> Args {
        Args {
            checkpoint,
            data: None,
            split: SplitArg::Test,
            grid_level: 1,
            shapes: None,
            limit: None,
            synthetic_per_shape: 2,
            likelihood: LikelihoodArg::Exact,
            refine: false,
            plots: Vec::new(),
            out,
            quiet: true,
        }
    }

    #[test]
    fn evaluates_a_run_on_held_out_renders() {
        let dir = scratch("eval");
        let run_dir = tiny_run(&dir);
        let out = dir.join("eval.json");
        run(args(run_dir.clone(), out.clone())).unwrap();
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
        let a = Args {
            likelihood: LikelihoodArg::NearestGrid,
            refine: true,
            limit: Some(1),
            ..args(run_dir, out2.clone())
        };
        run(a).unwrap();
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
        let msg = format!("{:#}", run(args(empty.clone(), out.clone())).unwrap_err());
        assert!(msg.contains("weights.safetensors") && msg.contains("empty"), "{msg}");
        // Grid level out of range.
        let msg = format!("{:#}", run(Args { grid_level: 9, ..args(empty.clone(), out.clone()) }).unwrap_err());
        assert!(msg.contains("--grid-level 0 to 6"), "{msg}");
        // Output folder missing.
        let msg = format!("{:#}", run(args(empty.clone(), dir.join("no/such/out.json"))).unwrap_err());
        assert!(msg.contains("does not exist"), "{msg}");
        // A dataset path that is not a dataset.
        let run_dir = tiny_run(&dir);
        let a = Args { data: Some(dir.join("missing-dataset")), ..args(run_dir, out.clone()) };
        let msg = format!("{:#}", run(a).unwrap_err());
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
