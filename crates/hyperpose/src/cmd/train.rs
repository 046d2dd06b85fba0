//! `hyperpose train`.

use hyperpose_workflows::train::{stop_on_signals, train, TrainRequest};
use std::path::PathBuf;

/// Train a model: `--config FILE --data PATH --out RUN_DIR`, or `--resume RUN_DIR`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// TOML configuration (see configs/); flags below override it. Default: built-in defaults.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Dataset: a SYMSOL TFDS/raw folder or zip, a Pascal3D+ root, a folder with
    /// annotations.jsonl (your own objects) or a BOP dataset; say which with --data-format.
    /// Default: synthetic SYMSOL rendered on the fly.
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// What --data holds: symsol, pascal3d, folder or bop. [default: the config's; else folder
    /// when --data holds annotations.jsonl, otherwise symsol]
    #[arg(long)]
    pub data_format: Option<String>,
    /// Pascal3D+ classes to train on: `all` or names such as `car,chair`. [default: the
    /// config's, else all twelve]
    #[arg(long)]
    pub classes: Option<String>,
    /// Folder or BOP objects to train on: names (folder) or ids such as `1,5` (BOP).
    /// [default: the config's, else all]
    #[arg(long)]
    pub objects: Option<String>,
    /// BOP: the split folder to train on (train_pbr, train_real, …). [default: the config's,
    /// else the first of train_pbr, train_real, train, train_primesense]
    #[arg(long)]
    pub split: Option<String>,
    /// BOP: keep object instances with at least this visible fraction. [default: the
    /// config's, else 0.1]
    #[arg(long, value_name = "FRACTION")]
    pub min_visib: Option<f64>,
    /// Run folder to create (config, metrics.jsonl, checkpoints).
    #[arg(long, conflicts_with = "resume")]
    pub out: Option<PathBuf>,
    /// Continue the run in this folder from its last checkpoint (its saved config is used;
    /// --iterations may extend it).
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// Training iterations. [default: the config's, else 20000]
    #[arg(long)]
    pub iterations: Option<u64>,
    /// Images per batch. [default: the config's, else 16]
    #[arg(long)]
    pub batch_size: Option<usize>,
    /// Square image size in pixels. [default: the config's, else 64]
    #[arg(long)]
    pub image_size: Option<usize>,
    /// Queries per image. [default: the config's, else 4096]
    #[arg(long)]
    pub queries: Option<usize>,
    /// Peak learning rate. [default: the config's, else 1e-4]
    #[arg(long)]
    pub lr: Option<f64>,
    /// Master seed. [default: the config's, else 0]
    #[arg(long)]
    pub seed: Option<u64>,
    /// Checkpoint every K iterations (0: only at the end). [default: the config's, else 1000]
    #[arg(long)]
    pub checkpoint_every: Option<u64>,
    /// Backbone: resnet18, resnet34, resnet50 or resnet101. [default: the config's, else resnet18]
    #[arg(long)]
    pub backbone: Option<String>,
    /// Head: hyper or ipdf (default sizes). [default: the config's, else hyper]
    #[arg(long)]
    pub head: Option<String>,
    /// Pretrained torchvision/timm ResNet weights (.safetensors) for the backbone.
    #[arg(long)]
    pub backbone_weights: Option<PathBuf>,
    /// Turn each training image about the camera axis and its label with it: none,
    /// quarter-turns (0°, 90°, 180° or 270°: pixels move, none is resampled), uniform (any
    /// angle, bilinear) or uniform:D (at most D degrees either way). SYMSOL data only.
    /// [default: the config's, else none]
    #[arg(long, value_name = "MODE")]
    pub in_plane_rotation: Option<String>,
    /// Mirror half of the training images and their labels, before any turn: none, light
    /// (across the built-in renderer's light direction on screen: an exact render of the
    /// mirrored label, shading included) or line:D (across the line at D degrees from the
    /// image's x axis). SYMSOL data only. [default: the config's, else none]
    #[arg(long, value_name = "MODE")]
    pub mirror: Option<String>,
    /// Device: cpu or cuda (needs a build with `--features cuda`). [default: the config's, else cpu]
    #[arg(long)]
    pub device: Option<String>,
    /// No progress bar or progress lines.
    #[arg(long)]
    pub quiet: bool,
    /// Replace a run that --out already holds (its config, metrics and checkpoint are deleted).
    #[arg(long, conflicts_with = "resume")]
    pub force: bool,
    /// Time the parts of every iteration (data wait, queries, forward, backward, gradient
    /// norm, Adam, checkpoints, and the fused ops inside them) and print one JSON line per
    /// region at the end: `{"region", "seconds", "calls", "seconds_per_step", "share"}`.
    #[arg(long)]
    pub profile: bool,
}

/// Trains, prints the profile and the last loss; an interrupted run exits with 128 + the
/// signal, the shell's convention for "ended by signal N", so scripts see it unfinished.
pub fn run(a: Args) -> anyhow::Result<()> {
    let request = TrainRequest {
        config: a.config,
        data: a.data,
        data_format: a.data_format,
        classes: a.classes,
        objects: a.objects,
        split: a.split,
        min_visib: a.min_visib,
        out: a.out,
        resume: a.resume,
        iterations: a.iterations,
        batch_size: a.batch_size,
        image_size: a.image_size,
        queries: a.queries,
        lr: a.lr,
        seed: a.seed,
        checkpoint_every: a.checkpoint_every,
        backbone: a.backbone,
        head: a.head,
        backbone_weights: a.backbone_weights,
        in_plane_rotation: a.in_plane_rotation,
        mirror: a.mirror,
        device: a.device,
        quiet: a.quiet,
        force: a.force,
        profile: a.profile,
    };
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
