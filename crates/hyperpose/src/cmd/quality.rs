//! `hyperpose bench quality`.

use anyhow::Result;
use hyperpose_workflows::quality::{parse_heads, run_benchmark, QualityConfig, QualityRequest};

/// Run the SYMSOL-lite benchmark (docs/results.md): render, train each head for the same
/// wall-clock budget, evaluate, and write JSON, a Markdown table and plots into `--out`.
/// The flags are the library's request (`hyperpose_workflows::quality::QualityRequest`), but
/// for `--heads`, which the request holds parsed.
#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    #[command(flatten)]
    pub request: QualityRequest,
    /// Heads to compare, one after the other with the same budget: `hyper`, `ipdf` or both.
    #[arg(long, default_value = "hyper,ipdf")]
    pub heads: String,
}

/// Runs the benchmark and prints one line per head.
pub fn run(a: Args) -> Result<()> {
    let request = QualityRequest { heads: parse_heads(&a.heads)?, ..a.request };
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
