//! `hyperpose bench quality`.

use anyhow::Result;
use hyperpose_workflows::quality::{parse_heads, run_benchmark, EmbeddingChoice, QualityConfig, QualityRequest, Suite};
use std::path::PathBuf;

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
    pub embedding: Option<EmbeddingChoice>,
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
    /// Evaluate on a validation split instead of the test split: as many renders per shape as
    /// the test split, from --validation-seed, cached beside the training data. Choose
    /// settings with it; report the test split once per final configuration.
    #[arg(long)]
    pub validation: bool,
    /// Seed of the validation renders (must differ from --train-seed and --test-seed).
    #[arg(long, default_value_t = 2)]
    pub validation_seed: u64,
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

/// Runs the benchmark and prints one line per head.
pub fn run(a: Args) -> Result<()> {
    let request = QualityRequest {
        suite: a.suite,
        heads: parse_heads(&a.heads)?,
        embedding: a.embedding,
        config: a.config,
        minutes: a.minutes,
        iterations: a.iterations,
        train_per_shape: a.train_per_shape,
        test_per_shape: a.test_per_shape,
        train_seed: a.train_seed,
        test_seed: a.test_seed,
        validation: a.validation,
        validation_seed: a.validation_seed,
        seed: a.seed,
        image_size: a.image_size,
        grid_level: a.grid_level,
        data_dir: a.data_dir,
        out: a.out,
        force: a.force,
        smoke: a.smoke,
        quiet: a.quiet,
        profile: a.profile,
    };
    let cfg = QualityConfig::new(&request)?;
    let o = run_benchmark(&cfg)?;
    println!("bench quality finished in {:.1} min: {} and {}", o.minutes, o.json.display(), o.markdown.display());
    for head in cfg.heads.iter().map(|h| h.name()) {
        let sec = &o.doc[head];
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
