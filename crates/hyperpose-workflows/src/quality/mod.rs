//! `hyperpose bench quality`: the SYMSOL-lite benchmark of docs/results.md — HyperPosePDF
//! against Implicit-PDF at an equal wall-clock budget, from rendering the data to the JSON,
//! the Markdown table and side-by-side distribution plots.
//!
//! One command runs the whole protocol so that anyone can rerun it and get comparable
//! figures: the same renders (cached by their specification), the same backbone, batch and
//! queries for every head, a schedule planned to end at the budget
//! ([`hyperpose_train::budget`]), and the evaluation code of `hyperpose eval`.
//!
//! As a library: [`QualityConfig`] is the protocol as plain data and [`run_benchmark`] runs it;
//! the command only turns its flags into a [`QualityRequest`] ([`QualityConfig::new`]).
//!
//! ```no_run
//! use hyperpose_workflows::quality::{run_benchmark, Head, QualityConfig};
//! // The real benchmark's settings, written to runs/quality, HyperPosePDF only, 5 minutes.
//! let mut cfg = QualityConfig::smoke(std::path::Path::new("runs/quality"))?;
//! cfg.heads = vec![Head::Hyper];
//! cfg.budget_seconds = 300.0;
//! let outcome = run_benchmark(&cfg)?;
//! println!("{}", outcome.doc["hyper"]["mean"]["log_likelihood"]);
//! # Ok::<(), anyhow::Error>(())
//! ```

mod data;
mod report;

use anyhow::{bail, Context, Result};
use hyperpose_data::Shape;
use hyperpose_model::{EmbeddingConfig, HeadConfig, PositionalFormConfig, TrainConfig};
use hyperpose_train::budget::{plan, train_within, BudgetSummary};
use hyperpose_train::train::TrainOptions;
use serde_json::{json, Map, Value};
use so3_grid::HopfGrid;
use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::common::check_grid_level;
use crate::eval::{EvalRequest, Likelihood};
use data::{prepare_data, prepare_out};
use hyperpose_io::write_atomic;
use report::{machine, markdown, section, side_by_side, utc_now};

/// Which benchmark.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum Suite {
    /// SYMSOL I-lite: cone, cyl, tet, cube, icosa, one model for all five.
    Symsol1,
    /// SYMSOL II-lite: tetX, cylO, sphereX, one model per shape (as the paper trains them).
    Symsol2,
}

impl Suite {
    pub(crate) fn shapes(self) -> &'static [Shape] {
        match self {
            Suite::Symsol1 => &Shape::SYMSOL1,
            Suite::Symsol2 => &Shape::SYMSOL2,
        }
    }

    /// The suite's name in the JSON.
    pub fn name(self) -> &'static str {
        match self {
            Suite::Symsol1 => "symsol1",
            Suite::Symsol2 => "symsol2",
        }
    }

    /// Base name of the JSON and Markdown outputs.
    pub(crate) fn file_stem(self) -> &'static str {
        match self {
            Suite::Symsol1 => "symsol-lite",
            Suite::Symsol2 => "symsol2-lite",
        }
    }

    /// Shape order of the tables (the issue's order for SYMSOL I).
    pub(crate) fn table_order(self) -> &'static [&'static str] {
        match self {
            Suite::Symsol1 => &["cone", "cyl", "tet", "cube", "icosa"],
            Suite::Symsol2 => &["tetX", "cylO", "sphereX"],
        }
    }
}

/// The query embedding of the Table 3 comparison.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum EmbeddingChoice {
    /// The paper's positional encoding, 4 frequencies (72 dims).
    Positional,
    /// Gaussian Fourier features, σ = 2 (the paper's best), 36 rows (72 dims).
    Gaussian,
    /// A learnable SIREN sine layer, 72 features, ω₀ = 30, bias 1 (the paper's best).
    Siren,
    /// Real Wigner-D matrices of degrees 0–3 (84 dims).
    Wigner,
}

impl EmbeddingChoice {
    /// The embedding configuration (dimensions near the positional encoding's 72).
    pub fn config(self) -> EmbeddingConfig {
        match self {
            EmbeddingChoice::Positional => {
                EmbeddingConfig::Positional { frequencies: 4, form: PositionalFormConfig::Paper }
            }
            EmbeddingChoice::Gaussian => EmbeddingConfig::Gaussian { features: 36, sigma: 2.0, seed: 0 },
            EmbeddingChoice::Siren => EmbeddingConfig::Siren { features: 72, omega_0: 30.0, bias: 1.0 },
            EmbeddingChoice::Wigner => EmbeddingConfig::Wigner { max_degree: 3 },
        }
    }
}

/// A head of the comparison.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Head {
    /// HyperPosePDF: the backbone generates a 1-hidden-layer MLP (width 256).
    Hyper,
    /// Implicit-PDF: 4 × 256 (configs/symsol1-ipdf.toml's head).
    Ipdf,
}

impl Head {
    /// The head's name in the JSON, `--heads` and the run folders.
    pub fn name(self) -> &'static str {
        match self {
            Head::Hyper => "hyper",
            Head::Ipdf => "ipdf",
        }
    }
}

/// Parses `--heads` (`hyper`, `ipdf` or both, comma-separated).
pub fn parse_heads(spec: &str) -> Result<Vec<Head>> {
    let mut heads = Vec::new();
    for part in spec.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let h = match part {
            "hyper" | "hyperpose" => Head::Hyper,
            "ipdf" => Head::Ipdf,
            other => bail!("--heads: unknown head `{other}` (expected hyper, ipdf, or both: hyper,ipdf)"),
        };
        if !heads.contains(&h) {
            heads.push(h);
        }
    }
    if heads.is_empty() {
        bail!("--heads is empty: give hyper, ipdf or hyper,ipdf");
    }
    Ok(heads)
}

/// The benchmark's options before the protocol fills them in (`hyperpose bench quality`'s
/// flags; [`QualityRequest::default`] gives their defaults).
#[derive(Debug, Clone)]
#[cfg_attr(feature = "clap", derive(clap::Args))]
pub struct QualityRequest {
    /// Which benchmark: SYMSOL I-lite (one model for five solids) or SYMSOL II-lite (one
    /// model per marked solid).
    #[cfg_attr(feature = "clap", arg(long, value_enum, default_value_t = Suite::Symsol1))]
    pub suite: Suite,
    /// Heads to compare, one after the other with the same budget: `hyper`, `ipdf` or both.
    #[cfg_attr(feature = "clap", arg(skip))]
    pub heads: Vec<Head>,
    /// Query embedding for every head (default: the paper's positional encoding for
    /// HyperPosePDF, IPDF's own 3-frequency form for IPDF).
    #[cfg_attr(feature = "clap", arg(long, value_enum))]
    pub embedding: Option<EmbeddingChoice>,
    /// A training configuration (TOML) replacing the protocol's settings (learning rate,
    /// warm-up, queries, batch, backbone, embedding, head widths…); data, shapes, iterations
    /// and checkpointing stay the protocol's.
    #[cfg_attr(feature = "clap", arg(long))]
    pub config: Option<PathBuf>,
    /// Wall-clock training budget per model, in minutes; the schedule is planned to end there.
    #[cfg_attr(feature = "clap", arg(long, default_value_t = 20.0))]
    pub minutes: f64,
    /// Train exactly this many iterations per model (still stopped at the budget).
    #[cfg_attr(feature = "clap", arg(long))]
    pub iterations: Option<u64>,
    /// Training renders per shape.
    #[cfg_attr(feature = "clap", arg(long, default_value_t = 4000))]
    pub train_per_shape: usize,
    /// Test renders per shape (at least 50 for the published protocol).
    #[cfg_attr(feature = "clap", arg(long, default_value_t = 50))]
    pub test_per_shape: usize,
    /// Seed of the training renders.
    #[cfg_attr(feature = "clap", arg(long, default_value_t = 0))]
    pub train_seed: u64,
    /// Seed of the test renders (must differ from --train-seed).
    #[cfg_attr(feature = "clap", arg(long, default_value_t = 1))]
    pub test_seed: u64,
    /// Evaluate on a validation split instead of the test split: as many renders per shape as
    /// the test split, from --validation-seed, cached beside the training data. Choose
    /// settings with it; report the test split once per final configuration.
    #[cfg_attr(feature = "clap", arg(long))]
    pub validation: bool,
    /// Seed of the validation renders (must differ from --train-seed and --test-seed).
    #[cfg_attr(feature = "clap", arg(long, default_value_t = 2))]
    pub validation_seed: u64,
    /// Seed of the training runs (initialisation, data order, queries).
    #[cfg_attr(feature = "clap", arg(long, default_value_t = 0))]
    pub seed: u64,
    /// Image side in pixels (renders and training); default 64, or the --config's.
    #[cfg_attr(feature = "clap", arg(long))]
    pub image_size: Option<usize>,
    /// Evaluation grid level (5: the SYMSOL protocol's 2.36 M rotations).
    #[cfg_attr(feature = "clap", arg(long, default_value_t = 5))]
    pub grid_level: u32,
    /// Where the renders are cached (reused when their specification matches); default
    /// `data/<suite>-lite-…` named by the specification (`OUT/data` with --smoke).
    #[cfg_attr(feature = "clap", arg(long))]
    pub data_dir: Option<PathBuf>,
    /// Output folder: JSON, Markdown, plots/ and one run folder per model under runs/.
    #[cfg_attr(feature = "clap", arg(long, default_value = "runs/quality"))]
    pub out: PathBuf,
    /// Replace an existing output folder.
    #[cfg_attr(feature = "clap", arg(long))]
    pub force: bool,
    /// A check of the protocol, not a result: 20 iterations, 8 training and 2 test images
    /// per shape, 32×32, batch 4, 256 queries, level-2 grid.
    #[cfg_attr(feature = "clap", arg(long))]
    pub smoke: bool,
    /// Print only the final summary.
    #[cfg_attr(feature = "clap", arg(long, short))]
    pub quiet: bool,
    /// Time the parts of every training iteration and write them to each run folder's
    /// profile.jsonl (one line per region, as `hyperpose train --profile` prints).
    #[cfg_attr(feature = "clap", arg(long))]
    pub profile: bool,
}

impl Default for QualityRequest {
    /// The published protocol: SYMSOL I, both heads, 20 minutes, 4000 + 50 renders per shape
    /// at 64², seeds 0/1/0, level 5, into `runs/quality`.
    fn default() -> Self {
        QualityRequest {
            suite: Suite::Symsol1,
            heads: vec![Head::Hyper, Head::Ipdf],
            embedding: None,
            config: None,
            minutes: 20.0,
            iterations: None,
            train_per_shape: 4000,
            test_per_shape: 50,
            train_seed: 0,
            test_seed: 1,
            validation: false,
            validation_seed: 2,
            seed: 0,
            image_size: None,
            grid_level: 5,
            data_dir: None,
            out: PathBuf::from("runs/quality"),
            force: false,
            smoke: false,
            quiet: false,
            profile: false,
        }
    }
}

/// The whole benchmark as plain data: what a [`QualityRequest`] (`bench quality`'s flags) becomes after
/// defaults and `--smoke` are applied ([`QualityConfig::new`]), and what [`run_benchmark`] runs. Build
/// it from flags, or start from [`QualityConfig::smoke`] and change fields.
#[derive(Debug, Clone)]
pub struct QualityConfig {
    /// SYMSOL I (one model for five solids) or II (one model per marked solid).
    pub suite: Suite,
    /// The heads to train, one after the other, each with the full budget.
    pub heads: Vec<Head>,
    /// Training settings every run starts from (the protocol's, or a `--config` file's).
    pub base: TrainConfig,
    /// `base` came from a configuration file (its embedding and head width are kept).
    pub from_config: bool,
    /// The `--config` file, recorded in the JSON.
    pub config_file: Option<PathBuf>,
    /// The rotation embedding of every head, when set.
    pub embedding: Option<EmbeddingChoice>,
    /// Wall-clock training budget per model.
    pub budget_seconds: f64,
    /// A fixed iteration count instead of the plan (still stopped at the budget).
    pub iterations: Option<u64>,
    /// Upper bound on planned iterations (--smoke).
    pub max_iterations: Option<u64>,
    /// Budget checks (and checkpoints) per run.
    pub chunks: u64,
    /// A smoke run: tiny everything, numbers that mean nothing.
    pub smoke: bool,
    /// Write each run's step profile (`profile.jsonl`).
    pub profile: bool,
    /// Training renders per shape.
    pub train_per_shape: usize,
    /// Test renders per shape.
    pub test_per_shape: usize,
    /// Seed of the training renders.
    pub train_seed: u64,
    /// Seed of the test renders (differs from `train_seed`).
    pub test_seed: u64,
    /// Evaluation grid level.
    pub grid_level: u32,
    /// Grid level of the distribution plots.
    pub plot_level: u32,
    /// Where the renders are cached.
    pub data_dir: PathBuf,
    /// The split evaluated: the test split, or a validation split rendered from its own
    /// seed.
    pub eval_split: EvalSplit,
    /// The folder holding the evaluated split: `data_dir` for the test split, a cache of its
    /// own for the validation split.
    pub eval_dir: PathBuf,
    /// Training steps the planner times before each run.
    pub probe_steps: usize,
    /// The output folder.
    pub out: PathBuf,
    /// Replace an existing output folder of the benchmark (its render cache is kept).
    pub force: bool,
    /// No progress messages.
    pub quiet: bool,
}

/// Which renders a benchmark is scored on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EvalSplit {
    /// The test split (`test_seed`): report each final configuration on it once.
    Test,
    /// A validation split from its own seed: choose settings on it.
    Validation {
        /// Seed of the validation renders.
        seed: u64,
    },
}

impl EvalSplit {
    /// `test` or `validation`.
    pub fn name(self) -> &'static str {
        match self {
            EvalSplit::Test => "test",
            EvalSplit::Validation { .. } => "validation",
        }
    }
}

/// What [`run_benchmark`] wrote.
#[derive(Debug, Clone)]
pub struct QualityOutcome {
    /// The JSON document (also at `json`).
    pub doc: Value,
    /// `symsol-lite.json` (or `symsol2-lite.json`).
    pub json: PathBuf,
    /// The Markdown table and figures.
    pub markdown: PathBuf,
    /// Wall-clock minutes of the whole benchmark.
    pub minutes: f64,
}

/// Iterations of a --smoke run (the probe still plans, then this caps it).
const SMOKE_ITERATIONS: u64 = 20;

impl QualityConfig {
    /// The `--smoke` protocol of both heads writing to `out`: seconds of work, numbers that mean
    /// nothing, every step of the real benchmark.
    pub fn smoke(out: &Path) -> Result<QualityConfig> {
        QualityConfig::new(&QualityRequest { smoke: true, quiet: true, out: out.to_path_buf(), ..Default::default() })
    }

    /// Checks the request and fills in the protocol.
    pub fn new(request: &QualityRequest) -> Result<QualityConfig> {
        protocol(request)
    }
}

/// Checks the flags and fills in the protocol.
fn protocol(args: &QualityRequest) -> Result<QualityConfig> {
    if !(args.minutes.is_finite() && args.minutes > 0.0) {
        bail!("--minutes must be a positive number, got {}", args.minutes);
    }
    if args.iterations == Some(0) {
        bail!("--iterations must be at least 1");
    }
    if args.train_seed == args.test_seed {
        bail!("--test-seed must differ from --train-seed (both are {}): test images must be unseen", args.test_seed);
    }
    if args.validation && [args.train_seed, args.test_seed].contains(&args.validation_seed) {
        bail!(
            "--validation-seed must differ from --train-seed and --test-seed (it is {}): validation images \
             must be neither trained on nor the test images",
            args.validation_seed
        );
    }
    check_grid_level(args.grid_level)?;
    if args.heads.is_empty() {
        bail!("no heads to train: give hyper, ipdf or hyper,ipdf");
    }
    let mut heads = args.heads.clone();
    heads.dedup();
    let mut base = match &args.config {
        Some(p) => TrainConfig::from_file(p).with_context(|| format!("reading --config {}", p.display()))?,
        None => TrainConfig { warmup: 1000, lr: 1e-4, batch_size: 16, queries: 4096, ..TrainConfig::default() },
    };
    if let Some(s) = args.image_size {
        base.image_size = s;
    } else if args.config.is_none() {
        base.image_size = 64;
    }
    let (mut train_n, mut test_n, mut level, mut iterations, mut minutes) =
        (args.train_per_shape, args.test_per_shape, args.grid_level, args.iterations, args.minutes);
    if args.smoke {
        train_n = 8;
        test_n = 2;
        level = 2;
        iterations = iterations.map(|n| n.min(SMOKE_ITERATIONS));
        minutes = minutes.min(0.5);
        if args.image_size.is_none() {
            base.image_size = 32;
        }
        base.batch_size = 4;
        base.queries = 256;
    }
    if train_n == 0 || test_n == 0 {
        bail!("--train-per-shape and --test-per-shape must be at least 1");
    }
    base.seed = args.seed;
    base.data = None;
    base.data_format = hyperpose_model::DataFormat::Symsol;
    base.eval_every = 0;
    base.validate(Path::new(args.config.as_deref().unwrap_or(Path::new("<bench quality>"))))
        .context("the protocol's training settings")?;
    let data_dir = match &args.data_dir {
        Some(d) => d.clone(),
        None if args.smoke => args.out.join("data"),
        None => PathBuf::from("data").join(format!(
            "{}-lite-{}px-train{}s{}-test{}s{}",
            args.suite.name(),
            base.image_size,
            train_n,
            args.train_seed,
            test_n,
            args.test_seed
        )),
    };
    let (eval_split, eval_dir) = if args.validation {
        let dir = match &args.data_dir {
            Some(d) => {
                let name = d.file_name().map_or("data".into(), |n| n.to_string_lossy().into_owned());
                d.with_file_name(format!("{name}-validation"))
            }
            None if args.smoke => args.out.join("data-validation"),
            None => PathBuf::from("data").join(format!(
                "{}-lite-{}px-validation{}s{}",
                args.suite.name(),
                base.image_size,
                test_n,
                args.validation_seed
            )),
        };
        (EvalSplit::Validation { seed: args.validation_seed }, dir)
    } else {
        (EvalSplit::Test, data_dir.clone())
    };
    Ok(QualityConfig {
        suite: args.suite,
        heads,
        base,
        from_config: args.config.is_some(),
        config_file: args.config.clone(),
        out: args.out.clone(),
        force: args.force,
        quiet: args.quiet,
        embedding: args.embedding,
        budget_seconds: minutes * 60.0,
        iterations,
        max_iterations: args.smoke.then_some(SMOKE_ITERATIONS),
        // Each chunk ends with a checkpoint (~135 MB for ResNet-18 and Adam): few in a smoke run.
        chunks: if args.smoke { 2 } else { 10 },
        smoke: args.smoke,
        profile: args.profile,
        train_per_shape: train_n,
        test_per_shape: test_n,
        train_seed: args.train_seed,
        test_seed: args.test_seed,
        grid_level: level,
        // Plots read well at level 4 (295k points) and cost an eighth of level 5.
        plot_level: level.min(4),
        data_dir,
        eval_split,
        eval_dir,
        probe_steps: if args.smoke { 1 } else { 3 },
    })
}

/// The training configuration of one model.
pub(crate) fn run_config(p: &QualityConfig, head: Head, shapes: &[Shape], data: &Path) -> TrainConfig {
    let mut cfg = p.base.clone();
    match head {
        Head::Hyper => {
            if !matches!(cfg.model.head, HeadConfig::Hyper { .. }) || !p.from_config {
                cfg.model.head = HeadConfig::Hyper { hidden: 256 };
            }
            if !p.from_config {
                cfg.model.embedding = EmbeddingChoice::Positional.config();
            }
        }
        Head::Ipdf => {
            if !matches!(cfg.model.head, HeadConfig::Ipdf { .. }) || !p.from_config {
                cfg.model.head = HeadConfig::Ipdf { width: 256, layers: 4 };
            }
            if !p.from_config {
                // configs/symsol1-ipdf.toml: IPDF's own encoding, 3 frequencies.
                cfg.model.embedding = EmbeddingConfig::Positional { frequencies: 3, form: PositionalFormConfig::Ipdf };
            }
        }
    }
    if let Some(e) = p.embedding {
        cfg.model.embedding = e.config();
    }
    cfg.shapes = shapes.iter().map(|s| s.name().to_string()).collect();
    cfg.data = Some(data.to_path_buf());
    cfg
}

/// One trained and evaluated model.
pub(crate) struct RunResult {
    pub(crate) head: Head,
    pub(crate) shapes: Vec<Shape>,
    pub(crate) dir: PathBuf,
    /// Steps, plans, time and whether the budget cut the run.
    pub(crate) budget: BudgetSummary,
    pub(crate) probe_seconds_per_step: Option<f64>,
    pub(crate) eval: Value,
    pub(crate) plots: Vec<crate::plot::PlotFile>,
    /// The run's whole training configuration, recorded in the JSON.
    pub(crate) config: TrainConfig,
}

/// Trains, evaluates and plots one model.
fn run_one(
    p: &QualityConfig,
    head: Head,
    shapes: &[Shape],
    out: &Path,
    quiet: bool,
    say: &dyn Fn(String),
) -> Result<RunResult> {
    let label = match p.suite {
        Suite::Symsol1 => head.name().to_string(),
        Suite::Symsol2 => format!("{}-{}", head.name(), shapes[0].name()),
    };
    let dir = out.join("runs").join(&label);
    let mut cfg = run_config(p, head, shapes, &p.data_dir);
    let (iterations, probe) = match p.iterations {
        Some(n) => (n, None),
        None => {
            say(format!("[{label}] timing {} training steps to plan the schedule", p.probe_steps));
            let plan = plan(&cfg, p.budget_seconds, p.probe_steps).context("timing training steps")?;
            (p.max_iterations.map_or(plan.iterations, |m| plan.iterations.min(m)), Some(plan.seconds_per_step))
        }
    };
    cfg.iterations = iterations;
    cfg.checkpoint_every = (iterations / p.chunks).max(1);
    cfg.log_every = (iterations / 200).clamp(1, 10);
    say(format!(
        "[{label}] training {iterations} iterations{} within {:.1} min ({:?}, {}², batch {}, {} queries, head {:?}, embedding {:?})",
        probe.map(|s| format!(" at {s:.2} s/step")).unwrap_or_default(),
        p.budget_seconds / 60.0,
        cfg.model.backbone,
        cfg.image_size,
        cfg.batch_size,
        cfg.queries,
        cfg.model.head,
        cfg.model.embedding
    ));
    crate::train::record_invocation(&dir)?;
    hyperpose_kernels::profile::enable(p.profile);
    let _ = hyperpose_kernels::profile::take();
    let summary = train_within(
        cfg.clone(),
        &dir,
        Some(p.budget_seconds),
        // A planned length follows the measured rate (never past --smoke's cap); a fixed one stays.
        if p.iterations.is_some() { None } else { Some(p.max_iterations.unwrap_or(u64::MAX)) },
        &TrainOptions { progress: !quiet, ..TrainOptions::default() },
    )
    .with_context(|| format!("training {}", dir.display()))?;
    if p.profile {
        hyperpose_kernels::profile::enable(false);
        let text: String =
            crate::train::profile_lines(summary.steps, summary.seconds).iter().map(|l| format!("{l}\n")).collect();
        write_atomic(&dir.join("profile.jsonl"), text.as_bytes())?;
    }
    if summary.stopped_at_budget {
        say(format!(
            "[{label}] the budget ran out after {} of {} scheduled iterations (slower than the probe)",
            summary.steps, summary.scheduled
        ));
    }
    say(format!(
        "[{label}] trained {} iterations in {:.1} min ({:.3} s/step); evaluating on the level-{} grid ({} rotations)",
        summary.steps,
        summary.seconds / 60.0,
        summary.seconds_per_step(),
        p.grid_level,
        HopfGrid::size_of_level(p.grid_level)
    ));
    let eval_path = dir.join("eval.json");
    let eval = crate::eval::evaluate(&EvalRequest {
        data: Some(p.eval_dir.clone()),
        grid_level: p.grid_level,
        shapes: Some(shapes.iter().map(|s| s.name()).collect::<Vec<_>>().join(",")),
        // Exactly the test split; given, it also sizes eval's ETA (its estimate assumes the
        // real dataset's eight shapes).
        limit: Some(shapes.len() * p.test_per_shape),
        likelihood: Likelihood::Exact,
        // Its progress lines (with ETA) matter: a level-5 IPDF evaluation takes an hour.
        quiet,
        ..EvalRequest::new(&dir, &eval_path)
    })
    .with_context(|| format!("evaluating {}", dir.display()))?
    .json;
    say(format!("[{label}] drawing distributions"));
    let plots =
        crate::plot::draw_distributions(&dir, &p.eval_dir, p.plot_level, shapes, &out.join("plots").join(head.name()))?;
    Ok(RunResult {
        head,
        shapes: shapes.to_vec(),
        dir,
        budget: summary,
        probe_seconds_per_step: probe,
        eval,
        plots,
        config: cfg,
    })
}

/// Runs the benchmark `p` describes: renders (or reuses) the data, trains and evaluates each
/// head within its budget, and writes the JSON, the Markdown and the figures into `p.out`.
pub fn run_benchmark(p: &QualityConfig) -> Result<QualityOutcome> {
    prepare_out(&p.out, p.force, &[&p.data_dir, &p.eval_dir])?;
    let quiet = p.quiet;
    let say = move |msg: String| {
        if !quiet {
            eprintln!("{msg}");
        }
    };
    let started = Instant::now();
    let date = utc_now();
    let machine = machine();
    say(format!(
        "[quality] {} with heads {}, {:.1} min per model{}",
        p.suite.name(),
        p.heads.iter().map(|h| h.name()).collect::<Vec<_>>().join(", "),
        p.budget_seconds / 60.0,
        if p.smoke { " (smoke: not a result)" } else { "" }
    ));
    if !p.smoke && p.test_per_shape < 50 {
        say(format!(
            "[quality] warning: {} test images per shape is below the protocol's 50; the figures are noisier",
            p.test_per_shape
        ));
    }
    prepare_data(p, &say)?;

    let mut results: Vec<RunResult> = Vec::new();
    for &head in &p.heads {
        match p.suite {
            Suite::Symsol1 => results.push(run_one(p, head, p.suite.shapes(), &p.out, quiet, &say)?),
            Suite::Symsol2 => {
                for shape in p.suite.shapes() {
                    results.push(run_one(p, head, std::slice::from_ref(shape), &p.out, quiet, &say)?);
                }
            }
        }
    }

    let mut doc = Map::new();
    for &head in &p.heads {
        let runs: Vec<&RunResult> = results.iter().filter(|r| r.head == head).collect();
        doc.insert(head.name().into(), section(p, &runs, &p.out)?);
    }
    doc.insert("suite".into(), json!(p.suite.name()));
    doc.insert("smoke".into(), json!(p.smoke));
    doc.insert("machine".into(), json!(machine));
    doc.insert("date".into(), json!(date));
    doc.insert("command".into(), json!(std::env::args().collect::<Vec<_>>().join(" ")));
    doc.insert(
        "protocol".into(),
        json!({
            "train_per_shape": p.train_per_shape,
            "test_per_shape": p.test_per_shape,
            "train_seed": p.train_seed,
            "test_seed": p.test_seed,
            "eval_split": p.eval_split.name(),
            "validation_seed": match p.eval_split {
                EvalSplit::Validation { seed } => Some(seed),
                EvalSplit::Test => None,
            },
            "image_size": p.base.image_size,
            "backbone": p.base.model.backbone,
            "batch_size": p.base.batch_size,
            "queries": p.base.queries,
            "lr": p.base.lr,
            "warmup": p.base.warmup,
            "grid_level": p.grid_level,
            "likelihood": "exact",
            "budget_minutes": p.budget_seconds / 60.0,
            "data": p.data_dir.display().to_string(),
            "eval_data": p.eval_dir.display().to_string(),
            "config": p.config_file.as_ref().map(|c| c.display().to_string()),
        }),
    );
    let doc = Value::Object(doc);

    // Side-by-side figures: one per shape, the heads in the order run.
    let mut figures = Vec::new();
    for shape in p.suite.shapes() {
        let parts: Vec<PathBuf> = p
            .heads
            .iter()
            .filter_map(|&h| {
                results.iter().filter(|r| r.head == h).flat_map(|r| r.plots.iter()).find(|f| f.shape == shape.name())
            })
            .map(|f| f.path.clone())
            .collect();
        if parts.is_empty() {
            continue;
        }
        let path = p.out.join("plots").join(format!("{}.png", shape.name()));
        side_by_side(&parts, &path)?;
        figures.push((shape.name().to_string(), path));
    }

    let stem = p.suite.file_stem();
    let json_path = p.out.join(format!("{stem}.json"));
    let mut bytes = serde_json::to_vec_pretty(&doc)?;
    bytes.push(b'\n');
    write_atomic(&json_path, &bytes)?;
    let md_path = p.out.join(format!("{stem}.md"));
    write_atomic(&md_path, markdown(p, &doc, &figures, &p.out).as_bytes())?;

    Ok(QualityOutcome { doc, json: json_path, markdown: md_path, minutes: started.elapsed().as_secs_f64() / 60.0 })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_smoke_protocol_runs_as_a_library_call() {
        let dir = tempfile::tempdir().unwrap();
        let mut cfg = QualityConfig::smoke(&dir.path().join("out")).unwrap();
        assert!(cfg.smoke && cfg.quiet && cfg.grid_level == 2);
        cfg.heads = vec![Head::Hyper];
        let o = run_benchmark(&cfg).unwrap();
        assert!(o.json.is_file() && o.markdown.is_file());
        let written: Value = serde_json::from_slice(&std::fs::read(&o.json).unwrap()).unwrap();
        assert_eq!(written["hyper"]["steps"], o.doc["hyper"]["steps"]);
        assert_eq!(written["protocol"], o.doc["protocol"]);
        assert!(o.doc["hyper"]["mean"]["log_likelihood"].as_f64().unwrap().is_finite());
        assert!(o.doc.get("ipdf").is_none());
        assert_eq!(o.doc["smoke"], true);
    }

    #[test]
    fn heads_parse_and_reject_unknown_names() {
        assert_eq!(parse_heads("hyper,ipdf").unwrap(), vec![Head::Hyper, Head::Ipdf]);
        assert_eq!(parse_heads(" ipdf , ipdf ").unwrap(), vec![Head::Ipdf]);
        let e = parse_heads("hyper,mlp").unwrap_err().to_string();
        assert!(e.contains("`mlp`") && e.contains("--heads"), "{e}");
        assert!(parse_heads(",").is_err());
    }

    fn default_args() -> QualityRequest {
        QualityRequest { out: PathBuf::from("runs/q"), quiet: true, ..QualityRequest::default() }
    }

    #[test]
    fn embeddings_validate_and_heads_get_their_defaults() {
        for e in
            [EmbeddingChoice::Positional, EmbeddingChoice::Gaussian, EmbeddingChoice::Siren, EmbeddingChoice::Wigner]
        {
            e.config().validate().unwrap();
        }
        let args = default_args();
        let p = protocol(&args).unwrap();
        assert_eq!((p.base.image_size, p.base.batch_size, p.base.queries), (64, 16, 4096));
        let hyper = run_config(&p, Head::Hyper, &Shape::SYMSOL1, Path::new("d"));
        assert_eq!(hyper.model.head, HeadConfig::Hyper { hidden: 256 });
        let ipdf = run_config(&p, Head::Ipdf, &Shape::SYMSOL1, Path::new("d"));
        assert_eq!(ipdf.model.head, HeadConfig::Ipdf { width: 256, layers: 4 });
        assert_eq!(
            ipdf.model.embedding,
            EmbeddingConfig::Positional { frequencies: 3, form: PositionalFormConfig::Ipdf }
        );
        let g = protocol(&QualityRequest { embedding: Some(EmbeddingChoice::Gaussian), ..args.clone() }).unwrap();
        assert_eq!(
            run_config(&g, Head::Ipdf, &Shape::SYMSOL1, Path::new("d")).model.embedding,
            EmbeddingChoice::Gaussian.config()
        );
        // Same seeds for train and test are refused.
        let e = protocol(&QualityRequest { test_seed: 0, ..args.clone() }).unwrap_err().to_string();
        assert!(e.contains("--test-seed"), "{e}");
        let e = protocol(&QualityRequest { minutes: 0.0, ..args }).unwrap_err().to_string();
        assert!(e.contains("--minutes"), "{e}");
    }

    #[test]
    fn a_validation_run_scores_renders_of_its_own_seed() {
        let p = protocol(&QualityRequest { validation: true, ..default_args() }).unwrap();
        assert_eq!(p.eval_split, EvalSplit::Validation { seed: 2 });
        // Its own cache, named by its seed; training still reads the training renders.
        assert_ne!(p.eval_dir, p.data_dir);
        assert!(p.eval_dir.to_string_lossy().contains("validation50s2"), "{}", p.eval_dir.display());
        let test = protocol(&default_args()).unwrap();
        assert_eq!((test.eval_split, &test.eval_dir), (EvalSplit::Test, &test.data_dir));
        for seed in [0, 1] {
            let e = protocol(&QualityRequest { validation: true, validation_seed: seed, ..default_args() })
                .unwrap_err()
                .to_string();
            assert!(e.contains("--validation-seed"), "{e}");
        }
    }

    #[test]
    fn an_empty_head_list_is_refused() {
        let e = protocol(&QualityRequest { heads: Vec::new(), ..default_args() }).unwrap_err().to_string();
        assert!(e.contains("no heads"), "{e}");
    }
}
