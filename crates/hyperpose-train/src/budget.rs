//! Training to a wall-clock budget: plan the number of iterations from a few timed steps so
//! that the learning-rate schedule (warm-up, then cosine decay) ends at the budget, and stop
//! at the budget anyway if the machine turns out slower than planned.
//!
//! Used by `hyperpose demo` and `hyperpose bench quality`, whose results are quoted "at
//! N minutes": the schedule must end where the clock does, or a short run would be judged
//! in the middle of its decay.
//!
//! The timing probe runs full training steps of the *exact* configuration (backbone, head,
//! embedding, image size, batch, queries) on fixed synthetic images, so it measures the
//! model, not the data. Data loading, logging and checkpoints are not in the probe; a small
//! margin ([`PLAN_MARGIN`]) covers them, and [`train_within`] watches the real clock.

use std::path::Path;
use std::time::Instant;

use hyperpose_data::Batch;

use crate::bench::median;
use crate::train::{start_run, TrainOptions, Trainer};
use hyperpose_model::checkpoint::RunLock;
use hyperpose_model::config::TrainConfig;
use hyperpose_model::error::{ModelError, Result};

/// Fraction added to the probed step time when planning: the probe leaves out data
/// loading, metrics lines and checkpoints (a few per cent of a step at 64×64 on 2 cores).
pub const PLAN_MARGIN: f64 = 0.05;

/// Fewest iterations a plan asks for, so that warm-up and decay both exist.
pub const MIN_PLANNED_ITERATIONS: u64 = 10;

/// Chunks the run is cut into when the configuration checkpoints only at the end; the
/// budget is checked between chunks.
const DEFAULT_CHUNKS: u64 = 10;

/// Seconds of `runs` training steps of `cfg`'s model (after one untimed warm-up step), on
/// fixed pseudo-random images and uniform random labels.
pub fn time_train_steps(cfg: &TrainConfig, runs: usize) -> Result<Vec<f64>> {
    hyperpose_kernels::alloc::tune_allocator();
    // The probe must not start a schedule that ends at once: iterations only sizes lr_at.
    let probe_cfg = TrainConfig { iterations: cfg.iterations.max(1_000_000), eval_every: 0, ..cfg.clone() };
    let mut trainer = Trainer::new(probe_cfg)?;
    let (b, s) = (cfg.batch_size, cfg.image_size);
    let n = b * 3 * s * s;
    let images: Vec<f32> = (0..n).map(|i| ((i as u64 * 2_654_435_761) % 1000) as f32 / 1000.0).collect();
    let rotations = so3_grid::uniform_rotations(1, b).iter().map(so3_grid::to_row_major_f32).collect();
    let batch = Batch { images, batch_size: b, height: s, width: s, rotations, labels: vec![0; b] };
    trainer.train_step(&batch)?;
    let mut times = Vec::with_capacity(runs.max(1));
    for _ in 0..runs.max(1) {
        let start = Instant::now();
        trainer.train_step(&batch)?;
        times.push(start.elapsed().as_secs_f64());
    }
    Ok(times)
}

/// Iterations that fit `budget_s` seconds at `step_s` seconds each plus `margin` (a
/// fraction), at least [`MIN_PLANNED_ITERATIONS`].
pub fn iterations_for_budget(budget_s: f64, step_s: f64, margin: f64) -> u64 {
    if !(budget_s.is_finite() && step_s.is_finite() && step_s > 0.0 && budget_s > 0.0) {
        return MIN_PLANNED_ITERATIONS;
    }
    ((budget_s / (step_s * (1.0 + margin.max(0.0)))).floor() as u64).max(MIN_PLANNED_ITERATIONS)
}

/// A planned run.
#[derive(Debug, Clone, PartialEq)]
pub struct BudgetPlan {
    /// Iterations the schedule is planned for.
    pub iterations: u64,
    /// Median probed seconds per step.
    pub seconds_per_step: f64,
    /// The wall-clock budget in seconds.
    pub budget_seconds: f64,
    /// Every probed step, in seconds.
    pub probe_seconds: Vec<f64>,
}

/// Times `probe_steps` steps of `cfg` and plans the iterations of a `budget_seconds` run.
pub fn plan(cfg: &TrainConfig, budget_seconds: f64, probe_steps: usize) -> Result<BudgetPlan> {
    if !(budget_seconds.is_finite() && budget_seconds > 0.0) {
        return Err(ModelError::Invalid(format!("the training budget must be positive, got {budget_seconds} s")));
    }
    let probe_seconds = time_train_steps(cfg, probe_steps)?;
    let seconds_per_step = median(&probe_seconds);
    Ok(BudgetPlan {
        iterations: iterations_for_budget(budget_seconds, seconds_per_step, PLAN_MARGIN),
        seconds_per_step,
        budget_seconds,
        probe_seconds,
    })
}

/// What [`train_within`] did.
#[derive(Debug, Clone, PartialEq)]
pub struct BudgetSummary {
    /// Iterations completed.
    pub steps: u64,
    /// Iterations the schedule was first planned for (`cfg.iterations`).
    pub planned: u64,
    /// Iterations the schedule was last planned for: `planned`, or what re-planning from
    /// the measured rate made of it.
    pub scheduled: u64,
    /// Wall-clock seconds of the training loop (data loading and checkpoints included).
    pub seconds: f64,
    /// The budget ran out before `scheduled` iterations (the machine was slower than the
    /// probe said); the learning rate then never finished its decay.
    pub stopped_at_budget: bool,
    /// Loss of every iteration, in order.
    pub losses: Vec<f64>,
}

impl BudgetSummary {
    /// Mean wall-clock seconds per completed iteration.
    pub fn seconds_per_step(&self) -> f64 {
        self.seconds / self.steps.max(1) as f64
    }
}

/// Iterations of the next chunk: up to `chunk`, no further than `end`, and no more than
/// fit in the time left at the rate seen so far (`None` before any step is done).
pub fn next_chunk(done: u64, end: u64, chunk: u64, left_s: f64, seconds_per_step: Option<f64>) -> u64 {
    let mut n = chunk.max(1).min(end.saturating_sub(done));
    if let Some(rate) = seconds_per_step.filter(|r| *r > 0.0) {
        let fit = (left_s.max(0.0) / rate).floor();
        n = n.min(if fit >= u64::MAX as f64 { u64::MAX } else { fit as u64 });
    }
    n
}

/// Starts a new run in `run_dir` (like [`crate::train::train`]) and trains `cfg.iterations`
/// iterations, or fewer if `budget_seconds` runs out first.
///
/// The run is cut into chunks of `cfg.checkpoint_every` iterations (a tenth of the run when
/// that is 0); after each chunk the clock is read and the next chunk shortened to what fits
/// at the rate measured so far, so the run stops within about one step of the budget. With
/// `replan_cap` (for a length that was planned from the budget, not fixed by the user) the
/// length itself is re-planned from the measured rate, up to the cap, so that the cosine
/// schedule ends at the budget instead of being cut off mid-decay. Every
/// chunk ends with a checkpoint (and a metrics line), so the folder is a complete run.
pub fn train_within(
    cfg: TrainConfig,
    run_dir: &Path,
    budget_seconds: Option<f64>,
    replan_cap: Option<u64>,
    opts: &TrainOptions,
) -> Result<BudgetSummary> {
    if let Some(b) = budget_seconds.filter(|b| !(b.is_finite() && *b > 0.0)) {
        return Err(ModelError::Invalid(format!("the training budget must be positive, got {b} s")));
    }
    // The same start as `train`: the folder's lock, then every check before anything is written.
    let lock = RunLock::acquire(run_dir)?;
    let planned = cfg.iterations;
    let chunk = if cfg.checkpoint_every > 0 { cfg.checkpoint_every } else { (planned / DEFAULT_CHUNKS).max(1) };
    let mut trainer = start_run(cfg, &lock)?;
    let start = Instant::now();
    let mut losses = Vec::new();
    let mut stopped_at_budget = false;
    let mut end = planned;
    while trainer.step() < end {
        let done = trainer.step();
        let elapsed = start.elapsed().as_secs_f64();
        let rate = (done > 0).then(|| elapsed / done as f64);
        let left = budget_seconds.map_or(f64::INFINITY, |b| b - elapsed);
        // A probe of a few steps misjudges the steady rate (data loading, checkpoints, other
        // load): re-plan the length so that the cosine schedule still ends at the budget
        // instead of being cut off mid-decay. Small deviations are left alone.
        if let (Some(r), Some(_), Some(cap)) = (rate, budget_seconds, replan_cap) {
            let fit = (done + (left.max(0.0) / r).floor() as u64).min(cap);
            if fit > done && (fit as f64 - end as f64).abs() > 0.02 * end as f64 {
                trainer.replan_iterations(fit)?;
                if opts.progress {
                    eprintln!("[budget] {r:.3} s/step measured: schedule re-planned from {end} to {fit} iterations");
                }
                end = fit;
            }
        }
        let n = next_chunk(done, end, chunk, left, rate);
        if n == 0 {
            stopped_at_budget = true;
            break;
        }
        let summary = trainer.run(lock.dir(), &TrainOptions { stop_after: Some(done + n), ..opts.clone() })?;
        losses.extend(summary.losses);
        if summary.interrupted {
            break;
        }
    }
    Ok(BudgetSummary {
        steps: trainer.step(),
        planned,
        scheduled: end,
        seconds: start.elapsed().as_secs_f64(),
        stopped_at_budget,
        losses,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use hyperpose_model::checkpoint::STATE_FILE;
    use hyperpose_model::{HeadConfig, ModelConfig};

    #[test]
    fn plans_fill_the_budget_with_a_margin() {
        // 1200 s at 0.31 s/step with 5 % margin: floor(1200 / 0.3255) = 3686.
        assert_eq!(iterations_for_budget(1200.0, 0.31, 0.05), 3686);
        assert_eq!(iterations_for_budget(1200.0, 0.31, 0.0), 3870);
        // Never fewer than the minimum, and nonsense inputs do not panic.
        assert_eq!(iterations_for_budget(1.0, 10.0, 0.05), MIN_PLANNED_ITERATIONS);
        assert_eq!(iterations_for_budget(f64::NAN, 1.0, 0.05), MIN_PLANNED_ITERATIONS);
        assert_eq!(iterations_for_budget(10.0, 0.0, 0.05), MIN_PLANNED_ITERATIONS);
    }

    #[test]
    fn chunks_shrink_to_the_time_left() {
        // Before any step: the full chunk, capped by the end.
        assert_eq!(next_chunk(0, 100, 10, 5.0, None), 10);
        assert_eq!(next_chunk(95, 100, 10, 1e9, Some(1.0)), 5);
        // 3.5 s left at 1 s/step: 3 steps; no time left: stop.
        assert_eq!(next_chunk(20, 100, 10, 3.5, Some(1.0)), 3);
        assert_eq!(next_chunk(20, 100, 10, -1.0, Some(1.0)), 0);
        assert_eq!(next_chunk(100, 100, 10, 1e9, Some(1.0)), 0);
        // Unlimited budget.
        assert_eq!(next_chunk(20, 100, 10, f64::INFINITY, Some(1.0)), 10);
    }

    fn tiny(iterations: u64) -> TrainConfig {
        TrainConfig {
            iterations,
            batch_size: 2,
            queries: 16,
            image_size: 32,
            shapes: vec!["cube".into()],
            checkpoint_every: 2,
            workers: 0,
            model: ModelConfig { head: HeadConfig::Hyper { hidden: 8 }, ..ModelConfig::default() },
            ..TrainConfig::default()
        }
    }

    #[test]
    fn runs_to_the_plan_or_stops_at_the_budget() {
        let dir = std::env::temp_dir().join(format!("hyperpose-budget-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        // No budget: every planned iteration, in chunks of checkpoint_every.
        let full = train_within(tiny(5), &dir.join("full"), None, None, &TrainOptions::default()).unwrap();
        assert_eq!((full.steps, full.planned, full.scheduled, full.stopped_at_budget), (5, 5, 5, false));
        assert_eq!(full.losses.len(), 5);
        assert!(dir.join("full").join(STATE_FILE).is_file());
        // A budget far too small for the plan: the first chunk runs, then the clock stops it.
        let cut = train_within(tiny(1000), &dir.join("cut"), Some(1e-3), None, &TrainOptions::default()).unwrap();
        assert!(cut.stopped_at_budget, "{cut:?}");
        assert_eq!(cut.steps, 2, "only the first chunk fits");
        assert_eq!((cut.planned, cut.scheduled), (1000, 1000), "no re-planning without a cap");
        // The folder is a checkpoint at the step reached.
        let state: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.join("cut").join(STATE_FILE)).unwrap()).unwrap();
        assert_eq!(state["step"], 2);
        // A second run into the same folder is refused.
        let again = train_within(tiny(5), &dir.join("full"), None, None, &TrainOptions::default()).unwrap_err();
        assert!(again.to_string().contains("already holds a run"), "{again}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn probe_times_the_configured_model() {
        let cfg = tiny(10);
        let times = time_train_steps(&cfg, 2).unwrap();
        assert_eq!(times.len(), 2);
        assert!(times.iter().all(|t| t.is_finite() && *t > 0.0));
        let p = plan(&cfg, 3600.0, 1).unwrap();
        assert!(p.iterations >= MIN_PLANNED_ITERATIONS);
        assert_eq!(p.iterations, iterations_for_budget(3600.0, p.seconds_per_step, PLAN_MARGIN));
        assert!(plan(&cfg, 0.0, 1).is_err());
    }
}
