//! `hyperpose bench quality`: the SYMSOL-lite benchmark of docs/results.md — HyperPosePDF
//! against Implicit-PDF at an equal wall-clock budget, from rendering the data to the JSON,
//! the Markdown table and side-by-side distribution plots.
//!
//! One command runs the whole protocol so that anyone can rerun it and get comparable
//! figures: the same renders (cached by their specification), the same backbone, batch and
//! queries for every head, a schedule planned to end at the budget
//! ([`hyperpose_model::budget`]), and the evaluation code of `hyperpose eval`.
//!
//! As a library: [`QualityConfig`] is the protocol as plain data and [`run_benchmark`] runs it;
//! the command only turns its flags into the config ([`QualityConfig::from_args`]).
//!
//! ```no_run
//! use hyperpose_cli::quality::{run_benchmark, HeadArg, QualityConfig};
//! // The real benchmark's settings, written to runs/quality, HyperPosePDF only, 5 minutes.
//! let mut cfg = QualityConfig::smoke(std::path::Path::new("runs/quality"))?;
//! cfg.heads = vec![HeadArg::Hyper];
//! cfg.budget_seconds = 300.0;
//! let outcome = run_benchmark(&cfg)?;
//! println!("{}", outcome.doc["hyper"]["mean"]["log_likelihood"]);
//! # Ok::<(), anyhow::Error>(())
//! ```

use anyhow::{bail, Context, Result};
use hyperpose_data::symsol::{write_tfds, WriteSpec, TEST_INDEX_OFFSET};
use hyperpose_data::{render::synthetic_example, Shape};
use hyperpose_model::budget::{plan, train_within, BudgetSummary};
use hyperpose_model::train::TrainOptions;
use hyperpose_model::{EmbeddingConfig, HeadConfig, PositionalFormConfig, TrainConfig};
use serde_json::{json, Map, Value};
use so3_grid::HopfGrid;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::common::{check_grid_level, write_atomic};
use crate::eval::LikelihoodArg;

/// Which benchmark.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Suite {
    /// SYMSOL I-lite: cone, cyl, tet, cube, icosa, one model for all five.
    Symsol1,
    /// SYMSOL II-lite: tetX, cylO, sphereX, one model per shape (as the paper trains them).
    Symsol2,
}

impl Suite {
    fn shapes(self) -> &'static [Shape] {
        match self {
            Suite::Symsol1 => &Shape::SYMSOL1,
            Suite::Symsol2 => &Shape::SYMSOL2,
        }
    }

    fn name(self) -> &'static str {
        match self {
            Suite::Symsol1 => "symsol1",
            Suite::Symsol2 => "symsol2",
        }
    }

    /// Base name of the JSON and Markdown outputs.
    fn file_stem(self) -> &'static str {
        match self {
            Suite::Symsol1 => "symsol-lite",
            Suite::Symsol2 => "symsol2-lite",
        }
    }

    /// Shape order of the tables (the issue's order for SYMSOL I).
    fn table_order(self) -> &'static [&'static str] {
        match self {
            Suite::Symsol1 => &["cone", "cyl", "tet", "cube", "icosa"],
            Suite::Symsol2 => &["tetX", "cylO", "sphereX"],
        }
    }
}

/// The query embedding of the Table 3 comparison.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum EmbeddingArg {
    /// The paper's positional encoding, 4 frequencies (72 dims).
    Positional,
    /// Gaussian Fourier features, σ = 2 (the paper's best), 36 rows (72 dims).
    Gaussian,
    /// A learnable SIREN sine layer, 72 features, ω₀ = 30, bias 1 (the paper's best).
    Siren,
    /// Real Wigner-D matrices of degrees 0–3 (84 dims).
    Wigner,
}

impl EmbeddingArg {
    /// The embedding configuration (dimensions near the positional encoding's 72).
    pub fn config(self) -> EmbeddingConfig {
        match self {
            EmbeddingArg::Positional => {
                EmbeddingConfig::Positional { frequencies: 4, form: PositionalFormConfig::Paper }
            }
            EmbeddingArg::Gaussian => EmbeddingConfig::Gaussian { features: 36, sigma: 2.0, seed: 0 },
            EmbeddingArg::Siren => EmbeddingConfig::Siren { features: 72, omega_0: 30.0, bias: 1.0 },
            EmbeddingArg::Wigner => EmbeddingConfig::Wigner { max_degree: 3 },
        }
    }
}

/// A head of the comparison.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HeadArg {
    /// HyperPosePDF: the backbone generates a 1-hidden-layer MLP (width 256).
    Hyper,
    /// Implicit-PDF: 4 × 256 (configs/symsol1-ipdf.toml's head).
    Ipdf,
}

impl HeadArg {
    fn name(self) -> &'static str {
        match self {
            HeadArg::Hyper => "hyper",
            HeadArg::Ipdf => "ipdf",
        }
    }
}

/// Parses `--heads` (`hyper`, `ipdf` or both, comma-separated).
pub fn parse_heads(spec: &str) -> Result<Vec<HeadArg>> {
    let mut heads = Vec::new();
    for part in spec.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let h = match part {
            "hyper" | "hyperpose" => HeadArg::Hyper,
            "ipdf" => HeadArg::Ipdf,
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

/// Run the SYMSOL-lite benchmark (docs/results.md): render, train each head for the same
/// wall-clock budget, evaluate, and write JSON, a Markdown table and plots into `--out`.
#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// Which benchmark: SYMSOL I-lite (one model for five solids) or SYMSOL II-lite (one
    /// model per marked solid).
    #[arg(long, value_enum, default_value_t = Suite::Symsol1)]
    pub suite: Suite,
    /// Heads to compare, one after the other with the same budget: `hyper`, `ipdf` or both.
    #[arg(long, default_value = "hyper,ipdf")]
    pub heads: String,
    /// Query embedding for every head (default: the paper's positional encoding for
    /// HyperPosePDF, IPDF's own 3-frequency form for IPDF).
    #[arg(long, value_enum)]
    pub embedding: Option<EmbeddingArg>,
    /// A training configuration (TOML) replacing the protocol's settings (learning rate,
    /// warm-up, queries, batch, backbone, embedding, head widths…); data, shapes, iterations
    /// and checkpointing stay the protocol's.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Wall-clock training budget per model, in minutes; the schedule is planned to end there.
    #[arg(long, default_value_t = 20.0)]
    pub minutes: f64,
    /// Train exactly this many iterations per model (still stopped at the budget).
    #[arg(long)]
    pub iterations: Option<u64>,
    /// Training renders per shape.
    #[arg(long, default_value_t = 4000)]
    pub train_per_shape: usize,
    /// Test renders per shape (at least 50 for the published protocol).
    #[arg(long, default_value_t = 50)]
    pub test_per_shape: usize,
    /// Seed of the training renders.
    #[arg(long, default_value_t = 0)]
    pub train_seed: u64,
    /// Seed of the test renders (must differ from --train-seed).
    #[arg(long, default_value_t = 1)]
    pub test_seed: u64,
    /// Seed of the training runs (initialisation, data order, queries).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Image side in pixels (renders and training); default 64, or the --config's.
    #[arg(long)]
    pub image_size: Option<usize>,
    /// Evaluation grid level (5: the SYMSOL protocol's 2.36 M rotations).
    #[arg(long, default_value_t = 5)]
    pub grid_level: u32,
    /// Where the renders are cached (reused when their specification matches); default
    /// `data/<suite>-lite-…` named by the specification (`OUT/data` with --smoke).
    #[arg(long)]
    pub data_dir: Option<PathBuf>,
    /// Output folder: JSON, Markdown, plots/ and one run folder per model under runs/.
    #[arg(long, default_value = "runs/quality")]
    pub out: PathBuf,
    /// Replace an existing output folder.
    #[arg(long)]
    pub force: bool,
    /// A check of the protocol, not a result: 20 iterations, 8 training and 2 test images
    /// per shape, 32×32, batch 4, 256 queries, level-2 grid.
    #[arg(long)]
    pub smoke: bool,
    /// Print only the final summary.
    #[arg(long, short)]
    pub quiet: bool,
    /// Time the parts of every training iteration and write them to each run folder's
    /// profile.jsonl (one line per region, as `hyperpose train --profile` prints).
    #[arg(long)]
    pub profile: bool,
}

/// The whole benchmark as plain data: what `bench quality`'s flags become after defaults and
/// `--smoke` are applied ([`QualityConfig::from_args`]), and what [`run_benchmark`] runs. Build
/// it from flags, or start from [`QualityConfig::smoke`] and change fields.
#[derive(Debug, Clone)]
pub struct QualityConfig {
    /// SYMSOL I (one model for five solids) or II (one model per marked solid).
    pub suite: Suite,
    /// The heads to train, one after the other, each with the full budget.
    pub heads: Vec<HeadArg>,
    /// Training settings every run starts from (the protocol's, or a `--config` file's).
    pub base: TrainConfig,
    /// `base` came from a configuration file (its embedding and head width are kept).
    pub from_config: bool,
    /// The `--config` file, recorded in the JSON.
    pub config_file: Option<PathBuf>,
    /// The rotation embedding of every head, when set.
    pub embedding: Option<EmbeddingArg>,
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
    /// Training steps the planner times before each run.
    pub probe_steps: usize,
    /// The output folder.
    pub out: PathBuf,
    /// Replace an existing output folder of the benchmark (its render cache is kept).
    pub force: bool,
    /// No progress messages.
    pub quiet: bool,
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
        #[derive(clap::Parser)]
        struct Flags {
            #[command(flatten)]
            args: Args,
        }
        let flags = <Flags as clap::Parser>::try_parse_from(["quality", "--smoke", "--quiet"])?;
        QualityConfig::from_args(&Args { out: out.to_path_buf(), ..flags.args })
    }

    /// Checks the flags and fills in the protocol.
    pub fn from_args(args: &Args) -> Result<QualityConfig> {
        protocol(args)
    }
}

/// Checks the flags and fills in the protocol.
fn protocol(args: &Args) -> Result<QualityConfig> {
    if !(args.minutes.is_finite() && args.minutes > 0.0) {
        bail!("--minutes must be a positive number, got {}", args.minutes);
    }
    if args.iterations == Some(0) {
        bail!("--iterations must be at least 1");
    }
    if args.train_seed == args.test_seed {
        bail!("--test-seed must differ from --train-seed (both are {}): test images must be unseen", args.test_seed);
    }
    check_grid_level(args.grid_level)?;
    let heads = parse_heads(&args.heads)?;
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
        probe_steps: if args.smoke { 1 } else { 3 },
    })
}

/// The training configuration of one model.
fn run_config(p: &QualityConfig, head: HeadArg, shapes: &[Shape], data: &Path) -> TrainConfig {
    let mut cfg = p.base.clone();
    match head {
        HeadArg::Hyper => {
            if !matches!(cfg.model.head, HeadConfig::Hyper { .. }) || !p.from_config {
                cfg.model.head = HeadConfig::Hyper { hidden: 256 };
            }
            if !p.from_config {
                cfg.model.embedding = EmbeddingArg::Positional.config();
            }
        }
        HeadArg::Ipdf => {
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

/// The machine, for the record: CPU model, cores, load average at the start.
fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string());
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let load = std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|t| t.split_whitespace().next().map(str::to_string))
        .map(|l| format!(", load {l} at start"))
        .unwrap_or_default();
    format!("{cpu}, {cores} cores{load}")
}

/// Now as `YYYY-MM-DDTHH:MM:SSZ`.
fn utc_now() -> String {
    let secs = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    utc_string(secs)
}

/// Unix seconds as `YYYY-MM-DDTHH:MM:SSZ` (proleptic Gregorian, H. Hinnant's algorithm).
fn utc_string(secs: u64) -> String {
    let days = (secs / 86_400) as i64;
    let rem = secs % 86_400;
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!("{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}Z", rem / 3600, rem / 60 % 60, rem % 60)
}

/// Name of the file that says which renders a data folder holds.
const DATA_SPEC_FILE: &str = "hyperpose-quality-data.json";

/// Renders the train and test splits into `dir` (TFDS layout) unless it already holds
/// exactly these renders.
fn prepare_data(p: &QualityConfig, say: &dyn Fn(String)) -> Result<()> {
    let shapes = p.suite.shapes();
    let spec = json!({
        "shapes": shapes.iter().map(|s| s.name()).collect::<Vec<_>>(),
        "train_per_shape": p.train_per_shape,
        "test_per_shape": p.test_per_shape,
        "size": p.base.image_size,
        "train_seed": p.train_seed,
        "test_seed": p.test_seed,
        "hyperpose_version": env!("CARGO_PKG_VERSION"),
    });
    let marker = p.data_dir.join(DATA_SPEC_FILE);
    let tfds = p.data_dir.join("symmetric_solids");
    if let Ok(bytes) = std::fs::read(&marker) {
        let old: Value = serde_json::from_slice(&bytes).unwrap_or(Value::Null);
        if old == spec && tfds.is_dir() {
            say(format!("[data] reusing the renders in {}", p.data_dir.display()));
            return Ok(());
        }
        bail!(
            "{} holds other renders ({}): remove it or pass another --data-dir",
            p.data_dir.display(),
            marker.display()
        );
    }
    if tfds.exists() {
        bail!(
            "{} holds a symmetric_solids folder that `bench quality` did not write (no {DATA_SPEC_FILE}): \
             remove it or pass another --data-dir",
            p.data_dir.display()
        );
    }
    say(format!(
        "[data] rendering {} training (seed {}) and {} test (seed {}) images per shape at {}² into {}",
        p.train_per_shape,
        p.train_seed,
        p.test_per_shape,
        p.test_seed,
        p.base.image_size,
        p.data_dir.display()
    ));
    let start = Instant::now();
    let (train_seed, test_seed) = (p.train_seed, p.test_seed);
    let write = WriteSpec {
        shapes: shapes.to_vec(),
        train_per_shape: p.train_per_shape,
        test_per_shape: p.test_per_shape,
        size: p.base.image_size as u32,
        seed: train_seed,
        progress: false,
    };
    // Test indices start at TEST_INDEX_OFFSET: those examples come from the test seed.
    write_tfds(&p.data_dir, &write, move |shape, _seed, index, size| {
        let seed = if index >= TEST_INDEX_OFFSET { test_seed } else { train_seed };
        synthetic_example(shape, seed, index, size)
    })
    .with_context(|| format!("rendering the benchmark data into {}", p.data_dir.display()))?;
    let mut bytes = serde_json::to_vec_pretty(&spec)?;
    bytes.push(b'\n');
    write_atomic(&marker, &bytes)?;
    say(format!("[data] rendered in {:.0} s", start.elapsed().as_secs_f64()));
    Ok(())
}

/// Refuses to mix a new benchmark into an old one unless `--force`.
fn prepare_out(out: &Path, force: bool, data_dir: &Path) -> Result<()> {
    if out.exists() {
        let entries: Vec<PathBuf> = std::fs::read_dir(out)
            .with_context(|| format!("cannot read {}", out.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .collect();
        if !entries.is_empty() && !force {
            bail!("{} already exists: pass --force to replace it, or --out another folder", out.display());
        }
        // --force replaces an earlier benchmark, never an unrelated folder given by mistake.
        let ours = ["runs", "plots", "symsol-lite.json", "symsol2-lite.json"].iter().any(|f| out.join(f).exists());
        let only_cache = entries.iter().all(|e| data_dir.starts_with(e));
        if !entries.is_empty() && !ours && !only_cache {
            bail!(
                "{} does not look like a `bench quality` output folder (no runs/, plots/ or results JSON): \
                 not removing it; pass another --out",
                out.display()
            );
        }
        // Replace the results but keep a render cache that lives inside the folder.
        for e in entries.iter().filter(|e| !data_dir.starts_with(e)) {
            let r = if e.is_dir() { std::fs::remove_dir_all(e) } else { std::fs::remove_file(e) };
            r.with_context(|| format!("cannot remove {}", e.display()))?;
        }
    }
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))
}

/// One trained and evaluated model.
struct RunResult {
    head: HeadArg,
    shapes: Vec<Shape>,
    dir: PathBuf,
    /// Steps, plans, time and whether the budget cut the run.
    budget: BudgetSummary,
    probe_seconds_per_step: Option<f64>,
    eval: Value,
    plots: Vec<crate::demo::PlotFile>,
    /// The run's whole training configuration, recorded in the JSON.
    config: TrainConfig,
}

/// Trains, evaluates and plots one model.
fn run_one(
    p: &QualityConfig,
    head: HeadArg,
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
    hyperpose_model::ops::profile::enable(p.profile);
    let _ = hyperpose_model::ops::profile::take();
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
        hyperpose_model::ops::profile::enable(false);
        let text: String =
            crate::train::profile_lines(summary.steps, summary.seconds).iter().map(|l| format!("{l}\n")).collect();
        crate::common::write_atomic(&dir.join("profile.jsonl"), text.as_bytes())?;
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
    crate::eval::run(crate::eval::Args {
        checkpoint: dir.clone(),
        data: Some(p.data_dir.clone()),
        data_format: None,
        split: "test".into(),
        classes: None,
        objects: None,
        min_visib: None,
        grid_level: p.grid_level,
        shapes: Some(shapes.iter().map(|s| s.name()).collect::<Vec<_>>().join(",")),
        // Exactly the test split; given, it also sizes eval's ETA (its estimate assumes the
        // real dataset's eight shapes).
        limit: Some(shapes.len() * p.test_per_shape),
        synthetic_per_shape: 0,
        likelihood: LikelihoodArg::Exact,
        refine: false,
        plots: Vec::new(),
        device: "cpu".into(),
        out: eval_path.clone(),
        // Its progress lines (with ETA) matter: a level-5 IPDF evaluation takes an hour.
        quiet,
    })
    .with_context(|| format!("evaluating {}", dir.display()))?;
    let eval: Value = serde_json::from_slice(
        &std::fs::read(&eval_path).with_context(|| format!("cannot read {}", eval_path.display()))?,
    )
    .with_context(|| format!("{} is not JSON", eval_path.display()))?;
    say(format!("[{label}] drawing distributions"));
    let plots =
        crate::demo::draw_distributions(&dir, &p.data_dir, p.plot_level, shapes, &out.join("plots").join(head.name()))?;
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

/// `{"log_likelihood", "spread_deg"}` of one shape from an eval.json.
fn shape_metrics(eval: &Value, shape: &str) -> Result<(f64, f64)> {
    let m =
        eval.get("per_class").and_then(|c| c.get(shape)).with_context(|| format!("no `{shape}` in the evaluation"))?;
    let f =
        |k: &str| m.get(k).and_then(Value::as_f64).with_context(|| format!("no {k} for `{shape}` in the evaluation"));
    Ok((f("log_likelihood")?, f("spread_deg")?))
}

/// One head's section of the JSON: per shape, the mean over shapes, and how it trained.
fn section(p: &QualityConfig, runs: &[&RunResult], out: &Path) -> Result<Value> {
    let mut s = Map::new();
    let (mut ll_sum, mut spread_sum, mut n) = (0.0, 0.0, 0usize);
    for r in runs {
        for shape in &r.shapes {
            let (ll, spread) = shape_metrics(&r.eval, shape.name())?;
            let mut entry = json!({ "log_likelihood": ll, "spread_deg": spread });
            if p.suite == Suite::Symsol2 {
                entry["steps"] = json!(r.budget.steps);
                entry["seconds_per_step"] = json!(r.budget.seconds_per_step());
            }
            s.insert(shape.name().to_string(), entry);
            ll_sum += ll;
            spread_sum += spread;
            n += 1;
        }
    }
    // Unweighted over shapes, the paper's "avg." (equal images per shape).
    s.insert(
        "mean".into(),
        json!({ "log_likelihood": ll_sum / n.max(1) as f64, "spread_deg": spread_sum / n.max(1) as f64 }),
    );
    let steps: u64 = runs.iter().map(|r| r.budget.steps).sum();
    let seconds: f64 = runs.iter().map(|r| r.budget.seconds).sum();
    s.insert("steps".into(), json!(steps));
    s.insert("planned_steps".into(), json!(runs.iter().map(|r| r.budget.planned).sum::<u64>()));
    s.insert("scheduled_steps".into(), json!(runs.iter().map(|r| r.budget.scheduled).sum::<u64>()));
    s.insert("stopped_at_budget".into(), json!(runs.iter().any(|r| r.budget.stopped_at_budget)));
    s.insert("seconds_per_step".into(), json!(seconds / steps.max(1) as f64));
    let probes: Vec<f64> = runs.iter().filter_map(|r| r.probe_seconds_per_step).collect();
    if !probes.is_empty() {
        s.insert("probe_seconds_per_step".into(), json!(probes.iter().sum::<f64>() / probes.len() as f64));
    }
    s.insert("minutes".into(), json!(seconds / 60.0 / runs.len().max(1) as f64));
    s.insert("budget_minutes".into(), json!(p.budget_seconds / 60.0));
    if let Some(r) = runs.first() {
        s.insert("head".into(), serde_json::to_value(&r.config.model.head)?);
        s.insert("embedding".into(), serde_json::to_value(&r.config.model.embedding)?);
        // Everything a rerun needs (rates, widths, repeats) even when --config named a file
        // that is gone; SYMSOL II's runs differ only in shape and length from the first.
        s.insert("train_config".into(), serde_json::to_value(&r.config)?);
    }
    let rel = |d: &Path| d.strip_prefix(out).unwrap_or(d).display().to_string();
    s.insert("runs".into(), json!(runs.iter().map(|r| rel(&r.dir)).collect::<Vec<_>>()));
    Ok(Value::Object(s))
}

/// Pastes PNGs side by side (top-aligned, white filler), for the model-against-model figure.
fn side_by_side(parts: &[PathBuf], out: &Path) -> Result<()> {
    let images = parts
        .iter()
        .map(|p| image::open(p).map(|i| i.to_rgb8()).with_context(|| format!("cannot read {}", p.display())))
        .collect::<Result<Vec<_>>>()?;
    // A grey rule between panels tells the models apart.
    const GAP: u32 = 6;
    let w: u32 = images.iter().map(|i| i.width()).sum::<u32>() + GAP * (images.len() as u32).saturating_sub(1);
    let h = images.iter().map(|i| i.height()).max().unwrap_or(1);
    let mut canvas = image::RgbImage::from_pixel(w.max(1), h, image::Rgb([255, 255, 255]));
    let mut x = 0;
    for (k, img) in images.iter().enumerate() {
        if k > 0 {
            for gx in x + GAP / 2 - 1..x + GAP / 2 + 1 {
                for y in 0..h {
                    canvas.put_pixel(gx, y, image::Rgb([160, 160, 160]));
                }
            }
            x += GAP;
        }
        image::imageops::replace(&mut canvas, img, i64::from(x), 0);
        x += img.width();
    }
    canvas.save(out).with_context(|| format!("cannot write {}", out.display()))
}

/// A row of the PyTorch reference of issue 9 (same protocol, 20 minutes, level-4 grid, this
/// machine): per shape in table order (cone, cyl, tet, cube, icosa).
struct ReferenceRow {
    name: &'static str,
    per_shape: [f64; 5],
    mean: f64,
    spread_deg: f64,
    steps: u64,
    seconds_per_step: f64,
}

const PYTORCH_REFERENCE: [ReferenceRow; 2] = [
    ReferenceRow {
        name: "PyTorch HyperPosePDF (20 min)",
        per_shape: [2.64, 1.88, 1.33, 1.49, -2.08],
        mean: 1.05,
        spread_deg: 18.0,
        steps: 3258,
        seconds_per_step: 0.31,
    },
    ReferenceRow {
        name: "PyTorch IPDF (20 min)",
        per_shape: [0.94, -0.40, -0.32, -0.20, -2.31],
        mean: -0.46,
        spread_deg: 41.0,
        steps: 1433,
        seconds_per_step: 0.84,
    },
];

/// The Markdown table (and figure list) of the results.
fn markdown(p: &QualityConfig, results: &Value, plots: &[(String, PathBuf)], out: &Path) -> String {
    let order = p.suite.table_order();
    let mut s = String::new();
    let _ = writeln!(s, "# {} — HyperPosePDF against IPDF at an equal budget\n", p.suite.file_stem());
    if p.smoke {
        let _ = writeln!(s, "**Smoke run** (`--smoke`): a check that the protocol runs, not a result.\n");
    }
    let _ = writeln!(
        s,
        "Machine: {}. Date: {}. Command: `{}`.\n",
        results["machine"].as_str().unwrap_or("?"),
        results["date"].as_str().unwrap_or("?"),
        results["command"].as_str().unwrap_or("?")
    );
    let _ = writeln!(
        s,
        "Log likelihood ↑ per shape (spread ↓ in degrees in the mean column), level-{} grid, {} test images per shape; budget {:.1} min per model.\n",
        p.grid_level,
        p.test_per_shape,
        p.budget_seconds / 60.0
    );
    let _ = write!(s, "| head |");
    for name in order {
        let _ = write!(s, " {name} |");
    }
    let steps = if p.suite == Suite::Symsol2 { "steps (all models)" } else { "steps" };
    let _ = writeln!(s, " avg LL | avg spread (°) | {steps} | s/step |");
    let _ = writeln!(s, "|---|{}---|---|---|---|", "---|".repeat(order.len()));
    for head in ["hyper", "ipdf"] {
        let Some(sec) = results.get(head) else { continue };
        let _ = write!(s, "| {head} |");
        for name in order {
            let ll = sec[*name]["log_likelihood"].as_f64().unwrap_or(f64::NAN);
            let _ = write!(s, " {ll:.2} |");
        }
        let cut = if sec["stopped_at_budget"].as_bool() == Some(true) { " (stopped at budget)" } else { "" };
        let _ = writeln!(
            s,
            " **{:.2}** | {:.1} | {}{cut} | {:.3} |",
            sec["mean"]["log_likelihood"].as_f64().unwrap_or(f64::NAN),
            sec["mean"]["spread_deg"].as_f64().unwrap_or(f64::NAN),
            sec["steps"].as_u64().unwrap_or(0),
            sec["seconds_per_step"].as_f64().unwrap_or(f64::NAN)
        );
    }
    if p.suite == Suite::Symsol1 {
        for r in &PYTORCH_REFERENCE {
            let _ = write!(s, "| {} |", r.name);
            for v in r.per_shape {
                let _ = write!(s, " {v:.2} |");
            }
            let _ = writeln!(s, " {:.2} | {:.0} | {} | {:.2} |", r.mean, r.spread_deg, r.steps, r.seconds_per_step);
        }
        let _ = writeln!(s, "\nThe PyTorch rows are issue 9's reference on the same machine (level-4 grid).");
    }
    let _ = write!(s, "\nSpread (°) ↓ per shape:\n\n| head |");
    for name in order {
        let _ = write!(s, " {name} |");
    }
    let _ = writeln!(s, " avg | minutes trained |\n|---|{}---|---|", "---|".repeat(order.len()));
    for head in ["hyper", "ipdf"] {
        let Some(sec) = results.get(head) else { continue };
        let _ = write!(s, "| {head} |");
        for name in order.iter().chain(["mean"].iter()) {
            let _ = write!(s, " {:.1} |", sec[*name]["spread_deg"].as_f64().unwrap_or(f64::NAN));
        }
        let _ = writeln!(s, " {:.1} |", sec["minutes"].as_f64().unwrap_or(f64::NAN));
    }
    if !plots.is_empty() {
        let heads: Vec<&str> = ["hyper", "ipdf"].into_iter().filter(|h| results.get(*h).is_some()).collect();
        let _ = writeln!(
            s,
            "\n## Distributions\n\nThe same test image of each shape, left to right: {} (level-{} grid).\n",
            heads.join(", "),
            p.plot_level
        );
        for (shape, path) in plots {
            let rel = path.strip_prefix(out).unwrap_or(path).display().to_string();
            let _ = writeln!(s, "### {shape}\n\n![{shape}]({rel})\n");
        }
    }
    s
}

/// Runs the benchmark `p` describes: renders (or reuses) the data, trains and evaluates each
/// head within its budget, and writes the JSON, the Markdown and the figures into `p.out`.
pub fn run_benchmark(p: &QualityConfig) -> Result<QualityOutcome> {
    prepare_out(&p.out, p.force, &p.data_dir)?;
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

/// `hyperpose bench quality`: the flags into a [`QualityConfig`], [`run_benchmark`], a summary.
pub fn run(args: Args) -> Result<()> {
    let cfg = QualityConfig::from_args(&args)?;
    let o = run_benchmark(&cfg)?;
    let (doc, json_path, md_path) = (&o.doc, &o.json, &o.markdown);
    println!("bench quality finished in {:.1} min: {} and {}", o.minutes, json_path.display(), md_path.display());
    for head in cfg.heads.iter().map(|h| h.name()) {
        let sec = &doc[head];
        println!(
            "  {:5}  avg LL {:.2}, spread {:.1}°, {} steps at {:.3} s/step{}",
            head,
            sec["mean"]["log_likelihood"].as_f64().unwrap_or(f64::NAN),
            sec["mean"]["spread_deg"].as_f64().unwrap_or(f64::NAN),
            sec["steps"].as_u64().unwrap_or(0),
            sec["seconds_per_step"].as_f64().unwrap_or(f64::NAN),
            if sec["stopped_at_budget"].as_bool() == Some(true) { " (stopped at the budget)" } else { "" }
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_smoke_protocol_runs_as_a_library_call() {
        let dir = tempfile::tempdir().unwrap();
        let mut cfg = QualityConfig::smoke(&dir.path().join("out")).unwrap();
        assert!(cfg.smoke && cfg.quiet && cfg.grid_level == 2);
        cfg.heads = vec![HeadArg::Hyper];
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
        assert_eq!(parse_heads("hyper,ipdf").unwrap(), vec![HeadArg::Hyper, HeadArg::Ipdf]);
        assert_eq!(parse_heads(" ipdf , ipdf ").unwrap(), vec![HeadArg::Ipdf]);
        let e = parse_heads("hyper,mlp").unwrap_err().to_string();
        assert!(e.contains("`mlp`") && e.contains("--heads"), "{e}");
        assert!(parse_heads(",").is_err());
    }

    #[test]
    fn utc_dates_are_civil() {
        assert_eq!(utc_string(0), "1970-01-01T00:00:00Z");
        // 2000-02-29 12:34:56 UTC (a leap day of a century leap year).
        assert_eq!(utc_string(951_827_696), "2000-02-29T12:34:56Z");
        assert_eq!(utc_string(1_797_206_400), "2026-12-14T00:00:00Z");
    }

    #[test]
    fn renders_are_cached_by_their_specification() {
        let dir = std::env::temp_dir().join(format!("hyperpose-quality-data-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut p = protocol(&Args { smoke: true, data_dir: Some(dir.clone()), ..default_args() }).unwrap();
        (p.train_per_shape, p.test_per_shape) = (1, 1);
        let said = std::sync::Mutex::new(Vec::new());
        let say = |m: String| said.lock().unwrap().push(m);
        prepare_data(&p, &say).unwrap();
        let shard = |split: &str| {
            std::fs::read_dir(dir.join("symmetric_solids/1.0.0"))
                .unwrap()
                .filter_map(|e| e.ok())
                .find(|e| e.file_name().to_string_lossy().contains(&format!("-{split}.tfrecord")))
                .map(|e| std::fs::metadata(e.path()).unwrap().modified().unwrap())
        };
        let before = shard("train").expect("a train shard");
        assert!(shard("test").is_some());
        // The same specification reuses the folder untouched.
        prepare_data(&p, &say).unwrap();
        assert_eq!(shard("train"), Some(before));
        assert!(said.lock().unwrap().iter().any(|m| m.contains("reusing")));
        // Another one is refused, naming the folder, and nothing is overwritten.
        p.test_seed = 7;
        let e = prepare_data(&p, &say).unwrap_err().to_string();
        assert!(e.contains("other renders") && e.contains(&dir.display().to_string()), "{e}");
        assert_eq!(shard("train"), Some(before));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn force_replaces_only_a_benchmark_folder_and_keeps_its_cache() {
        let dir = std::env::temp_dir().join(format!("hyperpose-quality-out-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(dir.join("data")).unwrap();
        std::fs::write(dir.join("notes.txt"), "mine").unwrap();
        // Not ours: refused even with --force, nothing removed.
        let e = prepare_out(&dir, true, &dir.join("data")).unwrap_err().to_string();
        assert!(e.contains("does not look like"), "{e}");
        assert!(dir.join("notes.txt").exists());
        // Ours: refused without --force, replaced with it, the render cache kept.
        std::fs::create_dir_all(dir.join("runs/hyper")).unwrap();
        assert!(prepare_out(&dir, false, &dir.join("data")).unwrap_err().to_string().contains("--force"));
        prepare_out(&dir, true, &dir.join("data")).unwrap();
        assert!(!dir.join("runs").exists() && !dir.join("notes.txt").exists());
        assert!(dir.join("data").is_dir());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    fn default_args() -> Args {
        Args {
            suite: Suite::Symsol1,
            heads: "hyper,ipdf".into(),
            embedding: None,
            config: None,
            minutes: 20.0,
            iterations: None,
            train_per_shape: 4000,
            test_per_shape: 50,
            train_seed: 0,
            test_seed: 1,
            seed: 0,
            image_size: None,
            grid_level: 5,
            data_dir: None,
            out: PathBuf::from("runs/q"),
            force: false,
            smoke: false,
            profile: false,
            quiet: true,
        }
    }

    #[test]
    fn embeddings_validate_and_heads_get_their_defaults() {
        for e in [EmbeddingArg::Positional, EmbeddingArg::Gaussian, EmbeddingArg::Siren, EmbeddingArg::Wigner] {
            e.config().validate().unwrap();
        }
        let args = default_args();
        let p = protocol(&args).unwrap();
        assert_eq!((p.base.image_size, p.base.batch_size, p.base.queries), (64, 16, 4096));
        let hyper = run_config(&p, HeadArg::Hyper, &Shape::SYMSOL1, Path::new("d"));
        assert_eq!(hyper.model.head, HeadConfig::Hyper { hidden: 256 });
        let ipdf = run_config(&p, HeadArg::Ipdf, &Shape::SYMSOL1, Path::new("d"));
        assert_eq!(ipdf.model.head, HeadConfig::Ipdf { width: 256, layers: 4 });
        assert_eq!(
            ipdf.model.embedding,
            EmbeddingConfig::Positional { frequencies: 3, form: PositionalFormConfig::Ipdf }
        );
        let g = protocol(&Args { embedding: Some(EmbeddingArg::Gaussian), ..args.clone() }).unwrap();
        assert_eq!(
            run_config(&g, HeadArg::Ipdf, &Shape::SYMSOL1, Path::new("d")).model.embedding,
            EmbeddingArg::Gaussian.config()
        );
        // Same seeds for train and test are refused.
        let e = protocol(&Args { test_seed: 0, ..args.clone() }).unwrap_err().to_string();
        assert!(e.contains("--test-seed"), "{e}");
        let e = protocol(&Args { minutes: 0.0, ..args }).unwrap_err().to_string();
        assert!(e.contains("--minutes"), "{e}");
    }
}
