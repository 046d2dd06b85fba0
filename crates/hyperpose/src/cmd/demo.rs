//! `hyperpose demo`.

use hyperpose_workflows::demo::{run_demo, DemoConfig};
use std::path::PathBuf;

/// Render, train, evaluate and plot in one command (no data, no network needed).
///
/// Everything lands in `--out`: the checkpoint (config.toml, weights.safetensors,
/// state.json, optimizer.safetensors), metrics.jsonl (training log), metrics.json
/// (evaluation), curves.png, plots/*.png and report.md, which links them all.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Training budget in minutes of wall-clock time; the learning-rate schedule is
    /// planned to end there (the number of iterations comes from a timed step).
    #[arg(long, default_value_t = 10.0)]
    pub minutes: f64,
    /// Train exactly this many iterations instead of planning them from --minutes.
    #[arg(long)]
    pub iterations: Option<u64>,
    /// Output folder.
    #[arg(long, default_value = "runs/demo")]
    pub out: PathBuf,
    /// A training configuration (TOML) to use instead of the tuned CPU recipe
    /// (configs/symsol1-lite-cpu.toml, built in); shapes, data and schedule stay the demo's.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Held-out test renders per shape (from a seed the training never uses).
    #[arg(long, default_value_t = 20)]
    pub test_per_shape: usize,
    /// Grid level of the evaluation (4: 294 912 rotations; 5 is the papers' 2.36 M grid).
    #[arg(long, default_value_t = 4)]
    pub grid_level: u32,
    /// Image side in pixels, for training and test renders.
    #[arg(long, default_value_t = 64)]
    pub image_size: usize,
    /// Random seed of the training run.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Replace an existing demo folder.
    #[arg(long)]
    pub force: bool,
    /// Print only the final summary.
    #[arg(long, short)]
    pub quiet: bool,
}

/// Runs the demo and lists what it wrote.
pub fn run(a: Args) -> anyhow::Result<()> {
    let config = DemoConfig {
        minutes: a.minutes,
        iterations: a.iterations,
        out: a.out,
        config: a.config,
        test_per_shape: a.test_per_shape,
        grid_level: a.grid_level,
        image_size: a.image_size,
        seed: a.seed,
        force: a.force,
        quiet: a.quiet,
    };
    let d = run_demo(&config)?;
    let out = &config.out;
    println!("HyperPose demo finished in {:.1} min. Everything is in {}:", d.minutes, out.display());
    println!("  report      {}", d.report.display());
    println!("  evaluation  {}", d.metrics_json.display());
    println!("  checkpoint  {} (config.toml, weights.safetensors, state.json)", out.display());
    println!("  training    {} and {}", out.join("metrics.jsonl").display(), out.join("curves.png").display());
    println!("  plots       {}", out.join("plots").display());
    println!("  test data   {}", d.data.display());
    if let Some(mean) = d.mean {
        println!(
            "mean log likelihood {:.2}, spread {:.1}° (uniform: −2.29; IPDF's full-scale SYMSOL I: 4.10)",
            mean["log_likelihood"].as_f64().unwrap_or(f64::NAN),
            mean["spread_deg"].as_f64().unwrap_or(f64::NAN)
        );
    }
    Ok(())
}
