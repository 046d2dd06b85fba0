//! The training loop, its checkpoints and exact resume.
//!
//! A run folder holds `config.toml` (the effective configuration), `metrics.jsonl` (one JSON
//! object per logged step: `step`, `loss` — the mean since the previous line —, `lr`,
//! `seconds`) and the checkpoint files of [`hyperpose_model::checkpoint`].
//!
//! # Determinism
//!
//! Everything random in iteration `k` is a pure function of `(seed, k)`: batch `k` comes from
//! the data loader started at `start_batch = k`, and the queries of image `b` from a ChaCha8
//! generator seeded by a hash of `(seed, k, b)`. With weights, batch-norm statistics and Adam's
//! moments in the checkpoint, a resumed run computes exactly what the uninterrupted run does
//! (on the CPU; GPU kernels need not be deterministic), provided both flush subnormal floats
//! or both keep them.
//!
//! # Speed
//!
//! Call [`hyperpose_kernels::fpenv::flush_subnormals`] and [`hyperpose_kernels::alloc::tune_allocator`] once before
//! training, as the `hyperpose` binary does: a sharp model's gradients are full of subnormal
//! floats, which slow a CPU step down when kept (docs/performance.md, "Subnormal floats").
//!
//! # Faults
//!
//! - A non-finite loss or global gradient norm stops the run before the Adam update with an
//!   error naming the iteration; nothing is written after the last good checkpoint, and a
//!   checkpoint is never written with non-finite weights.
//! - [`stop_request`] (set by the CLI's SIGINT/SIGTERM handler) is read once per iteration:
//!   the run then checkpoints and returns with [`TrainSummary::interrupted`] set.
//! - A run folder is used by one process at a time ([`RunLock`]); [`train`] refuses a folder
//!   that already holds a run ([`train_over`] replaces it).

use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, LazyLock};
use std::time::Instant;

use candle_core::{Device, Tensor};
use hyperpose_data::{Batch, DataSource, Loader, LoaderConfig, Shape, Split};
use nalgebra::Rotation3;
use serde::{Deserialize, Serialize};
use so3_grid::HopfGrid;

use crate::adam::{Adam, AdamConfig};
use hyperpose_kernels::deferred_grad::take_deferred;
use hyperpose_kernels::profile;
use hyperpose_model::checkpoint::{
    remove_leftovers, write_checkpoint, CheckpointState, RunLock, CONFIG_FILE, METRICS_FILE, OPTIMIZER_FILE,
    STATE_FILE, WEIGHTS_FILE,
};
use hyperpose_model::config::{DataFormat, QueryMode, TrainConfig};
use hyperpose_model::device::device_for;
use hyperpose_model::error::{ModelError, Result};
use hyperpose_model::params::read_safetensors;
use hyperpose_model::queries::draw_queries;
use hyperpose_model::Model;

/// How a training call reports progress and when it stops.
#[derive(Debug, Clone, Default)]
pub struct TrainOptions {
    /// Show a progress bar (a terminal) or plain progress lines (otherwise) on stderr.
    pub progress: bool,
    /// Stop (with a checkpoint) once this many iterations are done in total, as if
    /// interrupted; `None` runs to `iterations`.
    pub stop_after: Option<u64>,
}

/// What a training call did.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainSummary {
    /// Iterations completed in total (including before a resume).
    pub step: u64,
    /// Loss of every iteration run by this call, in order.
    pub losses: Vec<f64>,
    /// Seconds spent in this call.
    pub seconds: f64,
    /// The run stopped early on a [`stop_request`] (with a checkpoint at `step`).
    pub interrupted: bool,
}

static STOP: LazyLock<Arc<AtomicUsize>> = LazyLock::new(|| Arc::new(AtomicUsize::new(0)));

/// The process-wide request to stop training: 0 runs on; any other value (the CLI stores the
/// signal number) makes a running [`Trainer::run`] checkpoint and return after the current
/// iteration. An `Arc` so that signal handlers (`signal-hook`) can hold it.
pub fn stop_request() -> Arc<AtomicUsize> {
    Arc::clone(&STOP)
}

/// One line of `metrics.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MetricsLine {
    /// Iterations completed.
    pub step: u64,
    /// Mean loss since the previous line.
    pub loss: f64,
    /// Learning rate of the last iteration.
    pub lr: f64,
    /// Training seconds since the start of the run.
    pub seconds: f64,
}

fn data_source(cfg: &TrainConfig) -> Result<DataSource> {
    let shapes = cfg
        .shapes
        .iter()
        .map(|s| Shape::from_name(s).ok_or_else(|| ModelError::Invalid(format!("unknown shape `{s}`"))))
        .collect::<Result<Vec<_>>>()?;
    Ok(match (&cfg.data, cfg.data_format) {
        (None, DataFormat::Symsol) => DataSource::Synthetic { shapes, seed: cfg.seed },
        (Some(path), DataFormat::Symsol) => DataSource::Symsol { path: path.clone(), split: Split::Train, shapes },
        (Some(path), DataFormat::Pascal3d) => DataSource::Pascal3d {
            path: path.clone(),
            split: Split::Train,
            classes: cfg.classes.clone(),
            synthetic: cfg.synthetic_data.clone(),
            real_fraction: cfg.real_fraction,
        },
        (Some(path), DataFormat::Folder) => {
            DataSource::Folder { path: path.clone(), split: Split::Train, objects: cfg.objects.clone() }
        }
        (Some(path), DataFormat::Bop) => DataSource::Bop {
            path: path.clone(),
            split: cfg.data_split.clone().unwrap_or_else(|| "train".into()),
            objects: cfg.objects.iter().map(|o| o.parse().expect("validated object ids")).collect(),
            min_visib_fract: cfg.min_visib_fract,
        },
        (None, f) => {
            return Err(ModelError::Invalid(format!(
                "data_format = \"{}\" needs the dataset path (--data PATH)",
                f.name()
            )))
        }
    })
}

/// [`TrainConfig::shape_repeats`] as the loader's per-label list (validated names).
fn label_repeats(cfg: &TrainConfig) -> Vec<u32> {
    let mut repeats = Vec::new();
    for (name, &r) in &cfg.shape_repeats {
        let label = usize::from(Shape::from_name(name).expect("validated shape name").label());
        if repeats.len() <= label {
            repeats.resize(label + 1, 1);
        }
        repeats[label] = r;
    }
    repeats
}

fn open_loader(cfg: &TrainConfig, start_batch: u64) -> Result<Loader> {
    let source = data_source(cfg)?;
    Loader::new(
        source,
        LoaderConfig {
            batch_size: cfg.batch_size,
            image_size: cfg.image_size,
            seed: cfg.seed,
            shuffle_buffer: cfg.shuffle_buffer,
            workers: cfg.workers,
            start_batch,
            label_repeats: label_repeats(cfg),
            in_plane_rotation: cfg.in_plane_rotation,
            mirror: cfg.mirror,
        },
    )
    .map_err(|e| ModelError::Data(e.to_string()))
}

/// A model and optimiser in the middle of a run.
pub struct Trainer {
    cfg: TrainConfig,
    model: Model,
    adam: Adam,
    step: u64,
    grid: Option<Vec<Rotation3<f64>>>,
    seconds: f64,
    /// Sum and count of the losses since the last metrics line.
    log_acc: (f64, u64),
    /// A loader opened before the run's files were written (so that bad data fails first),
    /// and the step it starts at; [`Trainer::run`] takes it when the step still matches.
    loader: Option<(u64, Loader)>,
    /// The hyper-layer's weight and the slot where its gradient is left as factors
    /// ([`Model::defer_hyper_weight_grad`]), taken after each backward pass.
    deferred: Option<(candle_core::TensorId, hyperpose_kernels::deferred_grad::DeferredGrad)>,
}

impl Trainer {
    /// A fresh run: the model initialised from `cfg.seed`, pretrained backbone weights loaded
    /// when configured.
    pub fn new(cfg: TrainConfig) -> Result<Self> {
        cfg.validate(Path::new("<config>"))?;
        let device = device_for(&cfg.device)?;
        let mut model = Model::new(&cfg.model, &device, cfg.seed)?;
        if let Some(w) = &cfg.backbone_weights {
            model.load_backbone_weights(w)?;
        }
        // The hyper-layer's 38 MB weight gradient, made inside Adam's update instead of written
        // out, read for its norm and read again (hyperpose_kernels::deferred_grad; docs/performance.md).
        let deferred = model.defer_hyper_weight_grad();
        let mut adam = Adam::new(model.params().trainable(), AdamConfig::default())?;
        adam.set_lr_scale("head.", cfg.head_lr_scale);
        let grid = match cfg.query_mode {
            QueryMode::Random | QueryMode::Klein => None,
            QueryMode::Grid => {
                Some(HopfGrid::from_size(cfg.queries).map_err(|e| ModelError::Invalid(e.to_string()))?.rotations())
            }
        };
        Ok(Trainer { cfg, model, adam, step: 0, grid, seconds: 0.0, log_acc: (0.0, 0), loader: None, deferred })
    }

    /// Restores the last checkpoint of a run folder.
    pub fn from_run(run_dir: &Path) -> Result<Self> {
        let state = CheckpointState::read(run_dir)?;
        let mut cfg = state.config.clone();
        // The weights come from the checkpoint; do not reload the pretrained file.
        cfg.backbone_weights = None;
        let mut t = Trainer::new(cfg)?;
        t.cfg.backbone_weights = state.config.backbone_weights.clone();
        t.model.load_weights(&run_dir.join(WEIGHTS_FILE))?;
        let opt_path = run_dir.join(OPTIMIZER_FILE);
        let moments = read_safetensors(&opt_path, &Device::Cpu)?;
        t.adam.load_state(&opt_path, &moments, state.adam_step)?;
        t.step = state.step;
        t.seconds = state.seconds;
        t.log_acc = (state.log_loss_sum, state.log_loss_count);
        Ok(t)
    }

    /// The model being trained.
    pub fn model(&self) -> &Model {
        &self.model
    }

    /// Changes the run's length (extending a finished run); the learning-rate schedule
    /// follows the new length, as if the run had been configured so.
    pub fn set_iterations(&mut self, iterations: u64) -> Result<()> {
        let cfg = TrainConfig { iterations, ..self.cfg.clone() };
        cfg.validate(Path::new("--iterations"))?;
        self.cfg = cfg;
        Ok(())
    }

    /// Changes the run's length to `iterations` from the current step with the learning rate
    /// continuous ([`TrainConfig::replanned`]): how the budget planner re-plans mid-run.
    pub fn replan_iterations(&mut self, iterations: u64) -> Result<()> {
        let cfg = self.cfg.replanned(self.step, iterations);
        cfg.validate(Path::new("--iterations"))?;
        self.cfg = cfg;
        Ok(())
    }

    /// The configuration.
    pub fn config(&self) -> &TrainConfig {
        &self.cfg
    }

    /// Iterations completed.
    pub fn step(&self) -> u64 {
        self.step
    }

    /// One iteration on `batch`; returns the loss (before the update).
    pub fn train_step(&mut self, batch: &Batch) -> Result<f64> {
        let queries = profile::time("step.queries", || {
            draw_queries(&self.cfg, self.step, &batch.rotations, self.grid.as_deref())
        });
        let images = self.model.images_tensor(&batch.images, batch.batch_size, batch.height, batch.width)?;
        let loss = profile::time("step.forward", || {
            self.model.loss_klein_offsets(
                &images,
                &queries.rotations,
                queries.groups,
                self.cfg.negative_weight(),
                queries.offsets.as_deref(),
            )
        })?;
        let value = loss.to_dtype(candle_core::DType::F64)?.to_scalar::<f64>()?;
        let iteration = self.step + 1;
        if !value.is_finite() {
            return Err(ModelError::Invalid(format!("the loss became {value} at step {iteration}")));
        }
        // Whatever a failed step left in the slot is not this step's gradient.
        drop(take_deferred(&self.deferred));
        let grads = profile::time("step.backward", || loss.backward())?;
        let deferred = take_deferred(&self.deferred);
        // One pass over the gradients serves both the fault check and clipping.
        let norm = profile::time("step.grad_norm", || self.adam.grad_norm_with(&grads, &deferred))?;
        if !norm.is_finite() {
            return Err(ModelError::Invalid(format!(
                "the gradient norm became {norm} at step {iteration} (loss {value:.6})"
            )));
        }
        let scale = match self.cfg.grad_clip {
            Some(c) if norm > c => c / norm,
            _ => 1.0,
        };
        let lr = self.cfg.lr_at(self.step);
        profile::time("step.adam", || self.adam.step_with(&grads, &deferred, lr, scale))?;
        self.step += 1;
        Ok(value)
    }

    /// Writes weights, optimiser state and `state.json` (the commit, see
    /// [`hyperpose_model::checkpoint`]) into `run_dir`. Refuses non-finite weights, so a checkpoint on
    /// disk is always usable.
    pub fn checkpoint(&self, run_dir: &Path) -> Result<()> {
        self.checkpoint_with(run_dir, 0.0, 0)
    }

    fn checkpoint_with(&self, run_dir: &Path, log_loss_sum: f64, log_loss_count: u64) -> Result<()> {
        for (name, p) in self.model.params().iter() {
            let t = p.var.as_tensor();
            // 0·x is 0 for finite x and NaN for NaN and ±∞; the sum of zeros is exactly 0.
            let probe = (t * 0.0)?.sum_all()?.to_dtype(candle_core::DType::F64)?.to_scalar::<f64>()?;
            if probe != 0.0 {
                return Err(ModelError::Invalid(format!(
                    "parameter `{name}` holds NaN or infinite values at step {}; not writing a checkpoint",
                    self.step
                )));
            }
        }
        let opt = self.adam.state_tensors()?;
        let save_weights = |path: &Path| self.model.save_weights(path);
        let save_moments = |path: &Path| {
            hyperpose_io::write_atomic_with(path, |tmp| {
                candle_core::safetensors::save(&opt, tmp)
                    .map_err(|e| ModelError::Safetensors { path: path.to_path_buf(), message: e.to_string() })
            })
        };
        let state = CheckpointState {
            version: 1,
            config: self.cfg.clone(),
            step: self.step,
            adam_step: self.adam.step_count(),
            rng_seed: self.cfg.seed,
            seconds: self.seconds,
            log_loss_sum,
            log_loss_count,
        };
        write_checkpoint(run_dir, &state, &[(WEIGHTS_FILE, &save_weights), (OPTIMIZER_FILE, &save_moments)])
    }

    /// Runs to the end (or `opts.stop_after`, or a [`stop_request`]), checkpointing every
    /// `checkpoint_every` iterations and at the end, appending to `metrics.jsonl`. A
    /// numerical fault returns an error naming the step and the last checkpoint, which stays
    /// as it was.
    pub fn run(&mut self, run_dir: &Path, opts: &TrainOptions) -> Result<TrainSummary> {
        let end = opts.stop_after.map_or(self.cfg.iterations, |s| s.min(self.cfg.iterations));
        let start = Instant::now();
        let seconds0 = self.seconds;
        let mut losses = Vec::new();
        let metrics_path = run_dir.join(METRICS_FILE);
        let mut metrics = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&metrics_path)
            .map_err(|e| ModelError::io(&metrics_path, e))?;
        let progress = Progress::new(opts.progress, self.step, self.cfg.iterations);
        let mut loader = match self.loader.take() {
            Some((step, loader)) if step == self.step => loader,
            _ => profile::time("run.open_loader", || open_loader(&self.cfg, self.step))?,
        };
        let eval_set = if self.cfg.eval_every > 0 { Some(EvalSet::new(&self.cfg)?) } else { None };
        let mut last_checkpoint = CheckpointState::read(run_dir).ok().map(|s| s.step);
        let mut interrupted = false;
        while self.step < end {
            let batch = profile::time("run.data_wait", || loader.next())
                .ok_or_else(|| ModelError::Data("the data loader stopped".into()))?
                .map_err(|e| ModelError::Data(e.to_string()))?;
            let lr = self.cfg.lr_at(self.step);
            // Numerical faults (reported as Invalid) say what is left on disk.
            let fault = |e: ModelError, last: Option<u64>| match e {
                ModelError::Invalid(m) => ModelError::Invalid(format!(
                    "{m}; training stopped. {}; a lower lr or grad_clip may help",
                    match last {
                        Some(k) => format!("The last good checkpoint (step {k}) in {} is kept", run_dir.display()),
                        None => format!("No checkpoint was written to {}", run_dir.display()),
                    }
                )),
                other => other,
            };
            let loss = profile::time("run.step", || self.train_step(&batch)).map_err(|e| fault(e, last_checkpoint))?;
            self.seconds = seconds0 + start.elapsed().as_secs_f64();
            losses.push(loss);
            self.log_acc.0 += loss;
            self.log_acc.1 += 1;
            if self.step % self.cfg.log_every == 0 || self.step == end {
                let (sum, n) = self.log_acc;
                let line = MetricsLine { step: self.step, loss: sum / n as f64, lr, seconds: self.seconds };
                let text = serde_json::to_string(&line).expect("metrics serialise");
                writeln!(metrics, "{text}").map_err(|e| ModelError::io(&metrics_path, e))?;
                progress.update(self.step, line.loss, losses.len() as f64 / start.elapsed().as_secs_f64());
                self.log_acc = (0.0, 0);
            }
            if let Some(set) = eval_set.as_ref().filter(|_| self.step % self.cfg.eval_every == 0 || self.step == end) {
                let ll = set.log_likelihood(&self.model)?;
                let text = serde_json::json!({ "step": self.step, "eval_log_likelihood": ll });
                writeln!(metrics, "{text}").map_err(|e| ModelError::io(&metrics_path, e))?;
            }
            let every = self.cfg.checkpoint_every;
            // Read once per iteration: a signal during the step or checkpoint waits for it.
            interrupted = STOP.load(Ordering::SeqCst) != 0 && self.step < end;
            if (every > 0 && self.step % every == 0) || self.step == end || interrupted {
                let _g = profile::scope("run.checkpoint");
                metrics.flush().map_err(|e| ModelError::io(&metrics_path, e))?;
                self.checkpoint_with(run_dir, self.log_acc.0, self.log_acc.1).map_err(|e| fault(e, last_checkpoint))?;
                last_checkpoint = Some(self.step);
            }
            if interrupted {
                break;
            }
        }
        progress.finish();
        Ok(TrainSummary { step: self.step, losses, seconds: start.elapsed().as_secs_f64(), interrupted })
    }
}

struct Progress {
    bar: Option<indicatif::ProgressBar>,
    plain: bool,
    total: u64,
}

impl Progress {
    fn new(enabled: bool, pos: u64, total: u64) -> Self {
        if !enabled {
            return Progress { bar: None, plain: false, total };
        }
        if std::io::stderr().is_terminal() {
            let bar = indicatif::ProgressBar::new(total);
            bar.set_style(
                indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} loss {msg} {per_sec} ETA {eta}")
                    .expect("valid template"),
            );
            bar.set_position(pos);
            Progress { bar: Some(bar), plain: false, total }
        } else {
            Progress { bar: None, plain: true, total }
        }
    }

    fn update(&self, step: u64, loss: f64, its: f64) {
        if let Some(bar) = &self.bar {
            bar.set_position(step);
            bar.set_message(format!("{loss:.4}"));
        } else if self.plain {
            let eta = (self.total - step) as f64 / its.max(1e-9);
            eprintln!("step {step}/{} loss {loss:.4} {its:.2} it/s ETA {eta:.0} s", self.total);
        }
    }

    fn finish(&self) {
        if let Some(bar) = &self.bar {
            bar.finish();
        }
    }
}

/// Held-out synthetic renders, evaluated during training for the training curves.
struct EvalSet {
    images: Tensor,
    annotations: Vec<Vec<so3_grid::Rotation3<f64>>>,
    grid: HopfGrid,
}

/// Seed offset of the in-training evaluation renders: never a training seed.
const EVAL_SEED: u64 = 0x4556_414C_5345_5421;

impl EvalSet {
    fn new(cfg: &TrainConfig) -> Result<EvalSet> {
        let shapes: Vec<Shape> = cfg.shapes.iter().filter_map(|s| Shape::from_name(s)).collect();
        if shapes.is_empty() {
            return Err(ModelError::Invalid(
                "eval_every needs SYMSOL shapes to render held-out images; set eval_every = 0".into(),
            ));
        }
        let size = cfg.image_size;
        let plane = size * size;
        let mut buf = Vec::new();
        let mut annotations = Vec::new();
        for &shape in &shapes {
            for i in 0..cfg.eval_images_per_shape {
                let ex = hyperpose_data::render::synthetic_example(shape, cfg.seed ^ EVAL_SEED, i as u64, size as u32);
                let start = buf.len();
                buf.resize(start + 3 * plane, 0f32);
                hyperpose_data::loader::write_planar(&ex.image, &mut buf[start..]);
                annotations.push(ex.equivalent);
            }
        }
        let device = device_for(&cfg.device)?;
        let images = Tensor::from_vec(buf, (annotations.len(), 3, size, size), &device)?;
        Ok(EvalSet {
            images,
            annotations,
            grid: HopfGrid::new(cfg.eval_grid_level).map_err(|e| ModelError::Invalid(e.to_string()))?,
        })
    }

    /// Mean over images of the mean log density at all annotations.
    fn log_likelihood(&self, model: &Model) -> Result<f64> {
        let out = model.log_density_on_grid_and_at(&self.images, &self.grid, &self.annotations)?;
        let per_image: Vec<f64> =
            out.iter().map(|(_, at)| at.iter().map(|&v| f64::from(v)).sum::<f64>() / at.len().max(1) as f64).collect();
        Ok(per_image.iter().sum::<f64>() / per_image.len().max(1) as f64)
    }
}

/// Starts a new run in `run_dir` (created if needed; it must not already hold a run — use
/// [`resume`], or [`train_over`] to replace it), holding the folder's [`RunLock`] throughout.
/// Writes the effective configuration first.
pub fn train(cfg: TrainConfig, run_dir: &Path, opts: &TrainOptions) -> Result<TrainSummary> {
    train_locked(cfg, &RunLock::acquire(run_dir)?, opts)
}

/// [`train`] in the folder of a lock the caller already holds.
pub fn train_locked(cfg: TrainConfig, lock: &RunLock, opts: &TrainOptions) -> Result<TrainSummary> {
    start_run(cfg, lock)?.run(lock.dir(), opts)
}

/// Everything [`train_locked`] does before the first iteration: checks the configuration,
/// the folder (no run in it yet) and the data path, builds the model (loading pretrained
/// weights), and only then writes the folder's config and an empty metrics log — so a run
/// that cannot start leaves nothing behind.
pub fn start_run(cfg: TrainConfig, lock: &RunLock) -> Result<Trainer> {
    let run_dir = lock.dir();
    cfg.validate(Path::new("<config>"))?;
    if let Some(found) = existing_run_file(run_dir) {
        return Err(ModelError::Invalid(format!(
            "{} already holds a run ({} exists); continue it with `--resume {}`, replace it with --force, \
             or pick another --out",
            run_dir.display(),
            found.display(),
            run_dir.display()
        )));
    }
    for path in [&cfg.data, &cfg.synthetic_data].into_iter().flatten() {
        if !path.exists() {
            return Err(ModelError::Data(format!("{}: no such file or folder", path.display())));
        }
    }
    let mut t = Trainer::new(cfg)?;
    // The dataset is indexed (every annotation checked) before anything is written, so a bad
    // dataset leaves no half-made run behind.
    t.loader = Some((t.step, open_loader(&t.cfg, t.step)?));
    remove_leftovers(run_dir)?;
    hyperpose_io::write_atomic(&run_dir.join(CONFIG_FILE), t.cfg.to_toml().as_bytes())?;
    hyperpose_io::write_atomic(&run_dir.join(METRICS_FILE), b"")?;
    Ok(t)
}

/// The first file of a run (config, metrics, checkpoint) present in `run_dir`, if any.
pub fn existing_run_file(run_dir: &Path) -> Option<PathBuf> {
    run_files(run_dir).into_iter().find(|p| p.exists())
}

/// Deletes the run in the lock's folder (its config, metrics and checkpoint files), for
/// `--force`; other files in the folder stay.
pub fn remove_run(lock: &RunLock) -> Result<()> {
    for path in run_files(lock.dir()) {
        match std::fs::remove_file(&path) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(ModelError::io(&path, e)),
        }
    }
    remove_leftovers(lock.dir())
}

/// [`train`], first deleting a run the folder holds ([`remove_run`]).
pub fn train_over(cfg: TrainConfig, run_dir: &Path, opts: &TrainOptions) -> Result<TrainSummary> {
    cfg.validate(Path::new("<config>"))?;
    let lock = RunLock::acquire(run_dir)?;
    remove_run(&lock)?;
    train_locked(cfg, &lock, opts)
}

/// Continues the run in `run_dir` from its last checkpoint, holding the folder's
/// [`RunLock`]. Metrics lines written after that checkpoint (by an interrupted process) are
/// dropped first, so the log ends up as an uninterrupted run's.
pub fn resume(run_dir: &Path, opts: &TrainOptions) -> Result<TrainSummary> {
    resume_locked(&RunLock::acquire(run_dir)?, opts)
}

/// [`resume`] in the folder of a lock the caller already holds.
pub fn resume_locked(lock: &RunLock, opts: &TrainOptions) -> Result<TrainSummary> {
    reopen_run(lock)?.run(lock.dir(), opts)
}

/// Everything [`resume_locked`] does before the first iteration: restores the checkpoint
/// (any damaged file is an error before anything is written), deletes leftovers of an
/// interrupted process and the metrics lines past the checkpoint.
pub fn reopen_run(lock: &RunLock) -> Result<Trainer> {
    let run_dir = lock.dir();
    let t = Trainer::from_run(run_dir)?;
    remove_leftovers(run_dir)?;
    let metrics = run_dir.join(METRICS_FILE);
    if let Ok(text) = std::fs::read_to_string(&metrics) {
        let kept: String = text
            .lines()
            .filter(|l| {
                // Training and evaluation lines alike, up to the checkpoint; a line cut off by
                // a kill does not parse and goes too.
                serde_json::from_str::<serde_json::Value>(l)
                    .ok()
                    .and_then(|v| v.get("step").and_then(|s| s.as_u64()))
                    .is_some_and(|step| step <= t.step())
            })
            .map(|l| format!("{l}\n"))
            .collect();
        hyperpose_io::write_atomic(&metrics, kept.as_bytes())?;
    }
    Ok(t)
}

/// Where a run folder's files are.
pub fn run_files(run_dir: &Path) -> [PathBuf; 5] {
    [CONFIG_FILE, METRICS_FILE, WEIGHTS_FILE, OPTIMIZER_FILE, STATE_FILE].map(|f| run_dir.join(f))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn in_plane_rotation_reaches_the_loader() {
        use hyperpose_data::augment::{roll_label, InPlaneRotation};
        let plain =
            TrainConfig { batch_size: 3, image_size: 32, shapes: vec!["cube".into()], ..TrainConfig::default() };
        let turned = TrainConfig { in_plane_rotation: InPlaneRotation::QuarterTurns, ..plain.clone() };
        let a = open_loader(&plain, 1).unwrap().next().unwrap().unwrap();
        let b = open_loader(&turned, 1).unwrap().next().unwrap().unwrap();
        let mut moved = 0;
        for i in 0..3 {
            let angle = InPlaneRotation::QuarterTurns.angle(plain.seed, 3 + i as u64);
            assert_eq!(b.rotations[i], roll_label(&a.rotations[i], angle));
            moved += usize::from(angle != 0.0);
        }
        assert_ne!(a.images, b.images);
        assert!(moved > 0);
    }

    #[test]
    fn shape_repeats_become_the_loaders_per_label_list() {
        assert!(label_repeats(&TrainConfig::default()).is_empty());
        let cfg = TrainConfig {
            shape_repeats: [("icosa".to_string(), 3), ("tet".to_string(), 2)].into(),
            ..TrainConfig::default()
        };
        let mut want = vec![1; usize::from(Shape::Icosa.label()) + 1];
        want[usize::from(Shape::Icosa.label())] = 3;
        want[usize::from(Shape::Tet.label())] = 2;
        assert_eq!(label_repeats(&cfg), want);
    }

    /// The trainer takes the hyper-layer's weight gradient from its slot (where the CPU has
    /// AVX2 and FMA) and steps as a trainer whose model writes it out: the same losses, and
    /// weights equal but for the rounding of the gradient's sums (gemm's order against the
    /// kernel's), after three steps with clipping on.
    #[test]
    fn deferred_weight_gradient_trains_as_the_dense_one() {
        use hyperpose_model::config::ModelConfig;
        use hyperpose_model::head::HeadConfig;
        let cfg = TrainConfig {
            model: ModelConfig { backbone_width: 8, head: HeadConfig::Hyper { hidden: 16 }, ..ModelConfig::default() },
            batch_size: 3,
            image_size: 32,
            queries: 64,
            query_mode: QueryMode::Klein,
            grad_clip: Some(0.5),
            iterations: 100,
            ..TrainConfig::default()
        };
        let mut deferred = Trainer::new(cfg.clone()).unwrap();
        assert_eq!(deferred.deferred.is_some(), hyperpose_kernels::deferred_grad::fused_adam_available());
        let mut dense = Trainer::new(cfg.clone()).unwrap();
        dense.model = Model::new(&cfg.model, &Device::Cpu, cfg.seed).unwrap();
        dense.adam = Adam::new(dense.model.params().trainable(), AdamConfig::default()).unwrap();
        dense.adam.set_lr_scale("head.", cfg.head_lr_scale);
        dense.deferred = None;
        let n = 3 * 3 * 32 * 32;
        let batch = Batch {
            images: (0..n).map(|i| ((i as u64 * 2_654_435_761) % 1000) as f32 / 1000.0).collect(),
            batch_size: 3,
            height: 32,
            width: 32,
            rotations: so3_grid::uniform_rotations(5, 3).iter().map(so3_grid::to_row_major_f32).collect(),
            labels: vec![0; 3],
        };
        for step in 0..3 {
            let (a, b) = (deferred.train_step(&batch).unwrap(), dense.train_step(&batch).unwrap());
            assert!((a - b).abs() <= 1e-5 * b.abs(), "step {step}: loss {a} against {b}");
        }
        let mut worst = 0f64;
        for (name, p) in dense.model.params().iter() {
            let q = &deferred.model.params().get(name).unwrap().var;
            let d = (p.var.as_tensor() - q.as_tensor()).unwrap().abs().unwrap().max_all().unwrap();
            worst = worst.max(d.to_dtype(candle_core::DType::F64).unwrap().to_scalar::<f64>().unwrap());
        }
        // Adam moves each weight by about lr per step; rounding differences stay far below it.
        assert!(worst < 1e-2 * cfg.lr, "weights apart by {worst}");
        let w1 = deferred.model.params().get("head.w1.weight").unwrap().var.as_tensor().clone();
        let start = Model::new(&cfg.model, &Device::Cpu, cfg.seed).unwrap();
        let moved = (&w1 - start.params().get("head.w1.weight").unwrap().var.as_tensor()).unwrap().abs().unwrap();
        let moved = moved.max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(moved > (0.5 * cfg.lr * cfg.head_lr_scale) as f32, "the hyper-layer did not train ({moved})");
    }
}
