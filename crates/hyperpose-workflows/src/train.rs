//! `hyperpose train`: train a HyperPosePDF (or IPDF) model, or resume a run.

use std::path::PathBuf;

use std::sync::atomic::Ordering;

use anyhow::{bail, Context};
use hyperpose_model::checkpoint::RunLock;
use hyperpose_model::{DataFormat, TrainConfig};
use hyperpose_train::train::{
    existing_run_file, remove_run, reopen_run, start_run, stop_request, TrainOptions, TrainSummary,
};

/// A new run (`config`, flags, `out`) or the continuation of one (`resume`): `hyperpose
/// train`'s options, every override `None` by default.
#[derive(Debug, Clone, Default)]
#[cfg_attr(feature = "clap", derive(clap::Args))]
pub struct TrainRequest {
    /// TOML configuration (see configs/); flags below override it. Default: built-in defaults.
    #[cfg_attr(feature = "clap", arg(long))]
    pub config: Option<PathBuf>,
    /// Dataset: a SYMSOL TFDS/raw folder or zip, a Pascal3D+ root, a folder with
    /// annotations.jsonl (your own objects) or a BOP dataset; say which with --data-format.
    /// Default: synthetic SYMSOL rendered on the fly.
    #[cfg_attr(feature = "clap", arg(long))]
    pub data: Option<PathBuf>,
    /// What --data holds: symsol, pascal3d, folder or bop. [default: the config's; else folder
    /// when --data holds annotations.jsonl, otherwise symsol]
    #[cfg_attr(feature = "clap", arg(long))]
    pub data_format: Option<String>,
    /// Pascal3D+ classes to train on: `all` or names such as `car,chair`. [default: the
    /// config's, else all twelve]
    #[cfg_attr(feature = "clap", arg(long))]
    pub classes: Option<String>,
    /// Folder or BOP objects to train on: names (folder) or ids such as `1,5` (BOP).
    /// [default: the config's, else all]
    #[cfg_attr(feature = "clap", arg(long))]
    pub objects: Option<String>,
    /// BOP: the split folder to train on (train_pbr, train_real, …). [default: the config's,
    /// else the first of train_pbr, train_real, train, train_primesense]
    #[cfg_attr(feature = "clap", arg(long))]
    pub split: Option<String>,
    /// BOP: keep object instances with at least this visible fraction. [default: the
    /// config's, else 0.1]
    #[cfg_attr(feature = "clap", arg(long, value_name = "FRACTION"))]
    pub min_visib: Option<f64>,
    /// Run folder to create (config, metrics.jsonl, checkpoints).
    #[cfg_attr(feature = "clap", arg(long, conflicts_with = "resume"))]
    pub out: Option<PathBuf>,
    /// Continue the run in this folder from its last checkpoint (its saved config is used;
    /// --iterations may extend it).
    #[cfg_attr(feature = "clap", arg(long))]
    pub resume: Option<PathBuf>,
    /// Training iterations. [default: the config's, else 20000]
    #[cfg_attr(feature = "clap", arg(long))]
    pub iterations: Option<u64>,
    /// Images per batch. [default: the config's, else 16]
    #[cfg_attr(feature = "clap", arg(long))]
    pub batch_size: Option<usize>,
    /// Square image size in pixels. [default: the config's, else 64]
    #[cfg_attr(feature = "clap", arg(long))]
    pub image_size: Option<usize>,
    /// Queries per image. [default: the config's, else 4096]
    #[cfg_attr(feature = "clap", arg(long))]
    pub queries: Option<usize>,
    /// Peak learning rate. [default: the config's, else 1e-4]
    #[cfg_attr(feature = "clap", arg(long))]
    pub lr: Option<f64>,
    /// Master seed. [default: the config's, else 0]
    #[cfg_attr(feature = "clap", arg(long))]
    pub seed: Option<u64>,
    /// Checkpoint every K iterations (0: only at the end). [default: the config's, else 1000]
    #[cfg_attr(feature = "clap", arg(long))]
    pub checkpoint_every: Option<u64>,
    /// Backbone: resnet18, resnet34, resnet50 or resnet101. [default: the config's, else resnet18]
    #[cfg_attr(feature = "clap", arg(long))]
    pub backbone: Option<String>,
    /// Head: hyper or ipdf (default sizes). [default: the config's, else hyper]
    #[cfg_attr(feature = "clap", arg(long))]
    pub head: Option<String>,
    /// Pretrained torchvision/timm ResNet weights (.safetensors) for the backbone.
    #[cfg_attr(feature = "clap", arg(long))]
    pub backbone_weights: Option<PathBuf>,
    /// Turn each training image about the camera axis and its label with it: none,
    /// quarter-turns (0°, 90°, 180° or 270°: pixels move, none is resampled), uniform (any
    /// angle, bilinear) or uniform:D (at most D degrees either way). SYMSOL data only.
    /// [default: the config's, else none]
    #[cfg_attr(feature = "clap", arg(long, value_name = "MODE"))]
    pub in_plane_rotation: Option<String>,
    /// Mirror half of the training images and their labels, before any turn: none, light
    /// (across the built-in renderer's light direction on screen: an exact render of the
    /// mirrored label, shading included) or line:D (across the line at D degrees from the
    /// image's x axis). SYMSOL data only. [default: the config's, else none]
    #[cfg_attr(feature = "clap", arg(long, value_name = "MODE"))]
    pub mirror: Option<String>,
    /// Device: cpu or cuda (needs a build with `--features cuda`). [default: the config's, else cpu]
    #[cfg_attr(feature = "clap", arg(long))]
    pub device: Option<String>,
    /// No progress bar or progress lines.
    #[cfg_attr(feature = "clap", arg(long))]
    pub quiet: bool,
    /// Replace a run that --out already holds (its config, metrics and checkpoint are deleted).
    #[cfg_attr(feature = "clap", arg(long, conflicts_with = "resume"))]
    pub force: bool,
    /// Time the parts of every iteration (data wait, queries, forward, backward, gradient
    /// norm, Adam, checkpoints, and the fused ops inside them) and print one JSON line per
    /// region at the end: `{"region", "seconds", "calls", "seconds_per_step", "share"}`.
    #[cfg_attr(feature = "clap", arg(long))]
    pub profile: bool,
}

/// The recorded [`profile`](hyperpose_kernels::profile) regions of `steps` iterations
/// that took `seconds`, largest first, as JSON objects (and clears them).
pub fn profile_lines(steps: u64, seconds: f64) -> Vec<serde_json::Value> {
    let n = steps.max(1) as f64;
    hyperpose_kernels::profile::take()
        .into_iter()
        .map(|e| {
            serde_json::json!({
                "region": e.name,
                "seconds": e.seconds,
                "calls": e.calls,
                "seconds_per_step": e.seconds / n,
                "share": e.seconds / seconds.max(1e-12),
            })
        })
        .collect()
}

/// SIGINT and SIGTERM ask training to stop after the current iteration (with a checkpoint);
/// a second one exits at once, as an impatient user expects. For programs that own their
/// process, as the `hyperpose` command does.
pub fn stop_on_signals() -> anyhow::Result<()> {
    use signal_hook::consts::{SIGINT, SIGTERM};
    let seen = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let stop = stop_request();
    for sig in [SIGINT, SIGTERM] {
        // Registration order is the order the actions run in: exit if one came before.
        signal_hook::flag::register_conditional_shutdown(sig, 128 + sig, std::sync::Arc::clone(&seen))?;
        signal_hook::flag::register(sig, std::sync::Arc::clone(&seen))?;
        signal_hook::flag::register_usize(sig, std::sync::Arc::clone(&stop), sig as usize)?;
    }
    Ok(())
}

fn apply_flags(cfg: &mut TrainConfig, a: &TrainRequest) -> anyhow::Result<()> {
    if let Some(v) = a.iterations {
        cfg.iterations = v;
    }
    if let Some(v) = a.batch_size {
        cfg.batch_size = v;
    }
    if let Some(v) = a.image_size {
        cfg.image_size = v;
    }
    if let Some(v) = a.queries {
        cfg.queries = v;
    }
    if let Some(v) = a.lr {
        cfg.lr = v;
    }
    if let Some(v) = a.seed {
        cfg.seed = v;
    }
    if let Some(v) = a.checkpoint_every {
        cfg.checkpoint_every = v;
    }
    if let Some(b) = &a.backbone {
        cfg.model.backbone = crate::common::backbone_by_name(b)?;
    }
    if let Some(h) = &a.head {
        cfg.model.head = crate::common::head_by_name(h)?;
    }
    if let Some(w) = &a.backbone_weights {
        cfg.backbone_weights = Some(w.clone());
    }
    if let Some(m) = &a.in_plane_rotation {
        cfg.in_plane_rotation = hyperpose_data::augment::InPlaneRotation::from_name(m).with_context(|| {
            format!("--in-plane-rotation {m}: expected {}", hyperpose_data::augment::InPlaneRotation::NAMES)
        })?;
    }
    if let Some(m) = &a.mirror {
        cfg.mirror = hyperpose_data::augment::Mirror::from_name(m)
            .with_context(|| format!("--mirror {m}: expected {}", hyperpose_data::augment::Mirror::NAMES))?;
    }
    if let Some(d) = &a.device {
        cfg.device = d.clone();
    }
    if let Some(d) = &a.data {
        cfg.data = Some(d.clone());
    }
    match &a.data_format {
        Some(f) => {
            cfg.data_format = DataFormat::from_name(f)
                .with_context(|| format!("--data-format {f}: expected {}", DataFormat::NAMES))?;
        }
        // A folder of one's own objects is recognised by its annotation file.
        None if a.data.as_deref().is_some_and(hyperpose_data::folder::is_folder_dataset)
            && cfg.data_format == DataFormat::Symsol =>
        {
            cfg.data_format = DataFormat::Folder;
        }
        None => {}
    }
    if let Some(c) = &a.classes {
        cfg.classes = hyperpose_data::pascal3d::parse_classes(c).with_context(|| format!("--classes {c}"))?;
    }
    if let Some(o) = &a.objects {
        cfg.objects = crate::common::parse_objects(o)?;
    }
    if let Some(s) = &a.split {
        cfg.data_split = Some(s.clone());
    }
    if let Some(v) = a.min_visib {
        cfg.min_visib_fract = v;
    }
    Ok(())
}

/// How a [`train`] call ended.
#[derive(Debug)]
pub struct TrainOutcome {
    /// Steps, losses and time.
    pub summary: TrainSummary,
    /// The run folder.
    pub dir: PathBuf,
    /// With `profile`: one JSON object per timed region, largest first.
    pub profile: Vec<serde_json::Value>,
    /// The signal that stopped the run early (after a checkpoint), if one did.
    pub interrupted_by: Option<i32>,
}

/// Starts or resumes a run as `hyperpose train` does: checks everything before the folder is
/// touched, holds the run's lock, records the invocation in `run.json`, trains with
/// checkpoints.
pub fn train(args: &TrainRequest) -> anyhow::Result<TrainOutcome> {
    hyperpose_kernels::alloc::tune_allocator();
    let opts = TrainOptions { progress: !args.quiet, stop_after: None };
    hyperpose_kernels::profile::enable(args.profile);
    let (summary, dir) = if let Some(dir) = &args.resume {
        if args.config.is_some() || args.data.is_some() {
            bail!("--resume uses the run's saved configuration; drop --config/--data");
        }
        let state_path = dir.join(hyperpose_model::checkpoint::STATE_FILE);
        if !state_path.is_file() {
            bail!("{} holds no checkpoint ({} is missing): nothing to resume", dir.display(), state_path.display());
        }
        // Held before anything in the folder is touched.
        let lock = RunLock::acquire(dir)?;
        read_run_info(dir)?;
        // The whole checkpoint loads before anything is rewritten.
        let mut trainer = reopen_run(&lock)?;
        if let Some(it) = args.iterations {
            // Extending a finished run: rewrite the saved config's iteration count.
            trainer.set_iterations(it)?;
            let mut state = hyperpose_model::checkpoint::CheckpointState::read(dir)?;
            state.config.iterations = it;
            state.write(dir)?;
            let cfg_path = dir.join(hyperpose_model::checkpoint::CONFIG_FILE);
            hyperpose_io::write_atomic(&cfg_path, state.config.to_toml().as_bytes())?;
        }
        record_invocation(dir)?;
        (trainer.run(dir, &opts)?, dir)
    } else {
        let Some(out) = &args.out else { bail!("give --out RUN_DIR for a new run, or --resume RUN_DIR") };
        let mut cfg = match &args.config {
            Some(p) => TrainConfig::from_file(p)?,
            None => TrainConfig::default(),
        };
        apply_flags(&mut cfg, args)?;
        cfg.validate(std::path::Path::new("<command-line flags>"))?;
        let lock = RunLock::acquire(out)?;
        read_run_info(out)?;
        match existing_run_file(out) {
            Some(_) if args.force => remove_run(&lock)?,
            Some(found) => bail!(
                "{} already holds a run ({} exists): continue it with --resume {}, replace it with --force, \
                 or pick another --out",
                out.display(),
                found.display(),
                out.display()
            ),
            None => {}
        }
        let mut trainer = start_run(cfg, &lock)?;
        record_invocation(out)?;
        (trainer.run(out, &opts)?, out)
    };
    let profile = if args.profile { profile_lines(summary.losses.len() as u64, summary.seconds) } else { Vec::new() };
    let interrupted_by = summary.interrupted.then(|| stop_request().load(Ordering::SeqCst) as i32);
    Ok(TrainOutcome { summary, dir: dir.to_path_buf(), profile, interrupted_by })
}

/// Name of the file that makes a run folder self-describing: which HyperPose, which
/// command lines, when.
pub const RUN_INFO_FILE: &str = "run.json";

/// The folder's `run.json` (an empty record when there is none); an error naming it when it
/// does not parse, so that a command can fail before it changes anything.
fn read_run_info(run_dir: &std::path::Path) -> anyhow::Result<serde_json::Value> {
    let path = run_dir.join(RUN_INFO_FILE);
    Ok(match std::fs::read(&path) {
        Ok(bytes) => serde_json::from_slice::<serde_json::Value>(&bytes)
            .with_context(|| format!("{} is not valid JSON: move it away or fix it", path.display()))?,
        Err(_) => serde_json::json!({ "invocations": [] }),
    })
}

/// Appends this process's command line, the HyperPose and candle versions, the time and
/// whether subnormal floats were flushed (`HYPERPOSE_SUBNORMALS`) to `RUN_DIR/run.json`
/// (created with the folder), atomically.
pub fn record_invocation(run_dir: &std::path::Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(run_dir).with_context(|| format!("cannot create {}", run_dir.display()))?;
    let path = run_dir.join(RUN_INFO_FILE);
    let mut info = read_run_info(run_dir)?;
    let unix = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    let entry = serde_json::json!({
        "command_line": std::env::args().collect::<Vec<_>>(),
        "working_directory": std::env::current_dir().map(|d| d.display().to_string()).unwrap_or_default(),
        "hyperpose_version": env!("CARGO_PKG_VERSION"),
        "candle_version": "0.11",
        "os": std::env::consts::OS,
        "arch": std::env::consts::ARCH,
        "subnormals_flushed": hyperpose_kernels::fpenv::flushing(),
        "elementwise_threads": hyperpose_kernels::threads::elementwise_threads(),
        "kernels_simd": hyperpose_kernels::simd::describe(),
        "unix_time": unix,
    });
    match info.get_mut("invocations").and_then(|v| v.as_array_mut()) {
        Some(list) => list.push(entry),
        None => info = serde_json::json!({ "invocations": [entry] }),
    }
    let mut bytes = serde_json::to_vec_pretty(&info)?;
    bytes.push(b'\n');
    Ok(hyperpose_io::write_atomic(&path, &bytes)?)
}
