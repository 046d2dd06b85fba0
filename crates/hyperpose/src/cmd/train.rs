//! `hyperpose train`.

use hyperpose_workflows::train::{stop_on_signals, train, TrainRequest};

/// Train a model: `--config FILE --data PATH --out RUN_DIR`, or `--resume RUN_DIR`. The flags
/// are the library's request, defined once in `hyperpose_workflows::train`.
pub type Args = TrainRequest;

/// Trains, prints the profile and the last loss; an interrupted run exits with 128 + the
/// signal, the shell's convention for "ended by signal N", so scripts see it unfinished.
pub fn run(request: Args) -> anyhow::Result<()> {
    stop_on_signals()?;
    let outcome = train(&request)?;
    for line in &outcome.profile {
        eprintln!("{line}");
    }
    let (summary, dir) = (&outcome.summary, outcome.dir.display());
    if let Some(sig) = outcome.interrupted_by {
        eprintln!(
            "interrupted: stopped at step {} with a checkpoint in {dir}; continue with `hyperpose train --resume {dir}`",
            summary.step
        );
        std::process::exit(128 + sig);
    }
    let last = summary.losses.last().copied().unwrap_or(f64::NAN);
    eprintln!("done: {} iterations, last loss {last:.4}, {:.1} s", summary.step, summary.seconds);
    Ok(())
}
