//! `hyperpose bench`: timings of a training step and of a grid density, as one JSON line;
//! `bench quality` runs the SYMSOL-lite benchmark ([`crate::quality`]).

use hyperpose_model::bench::{
    density, median, parity, predictor_density, train_step_kernels, train_step_profile, TrainStepBench,
};
use hyperpose_model::{BackboneKind, HeadConfig, Kernels};

/// Time a training step or a grid density; prints `{"median_s": …, …}`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// What to time.
    #[command(subcommand)]
    pub what: What,
}

/// The benchmarks.
#[derive(clap::Subcommand, Debug)]
pub enum What {
    /// One training step (forward, backward, Adam) on random images.
    TrainStep {
        /// Backbone (resnet18, resnet34, resnet50, resnet101).
        #[arg(long, default_value = "resnet18")]
        backbone: String,
        /// Channels of the backbone's first stage (64 is torchvision's ResNet; the model
        /// config's `backbone_width`).
        #[arg(long, default_value_t = hyperpose_model::resnet::TORCHVISION_WIDTH)]
        backbone_width: usize,
        /// Image side in pixels.
        #[arg(long, default_value_t = 64)]
        size: usize,
        /// Batch size.
        #[arg(long, default_value_t = 16)]
        batch: usize,
        /// Queries per image.
        #[arg(long, default_value_t = 4096)]
        queries: usize,
        /// Head: hyper or ipdf.
        #[arg(long, default_value = "hyper")]
        head: String,
        /// Timed steps (after one warm-up step).
        #[arg(long, default_value_t = 5)]
        runs: usize,
        /// Device: cpu or cuda.
        #[arg(long, default_value = "cpu")]
        device: String,
        /// Layer implementation: fused (HyperPose's CPU kernels) or candle (reference).
        #[arg(long, default_value = "fused")]
        kernels: String,
        /// Also print one JSON line per profiled region (ops and coarse phases) per step.
        #[arg(long)]
        profile: bool,
    },
    /// Log density of one image over a Hopf grid (default level 5: 2.36 M rotations).
    Density {
        /// Grid level (0–6).
        #[arg(long, default_value_t = 5)]
        level: u32,
        /// Timed runs.
        #[arg(long, default_value_t = 5)]
        runs: usize,
        /// Device: cpu or cuda.
        #[arg(long, default_value = "cpu")]
        device: String,
        /// Time a trained run instead of the default model, through the library's inference
        /// entry point (`Predictor`: preprocessing, features, the grid, normalisation), as
        /// the Python package's `Model.predict` runs it.
        #[arg(long)]
        checkpoint: Option<std::path::PathBuf>,
    },
    /// One training step and one grid density on two devices (or layer implementations) from
    /// the same weights, batch and queries: the loss, every gradient and the log density
    /// compared, as one JSON line (`loss_rel_diff`, `grad_rel_diff` with `worst_param`,
    /// `density_max_abs_diff`). `--device cuda` checks the GPU against the CPU; on a CPU-only
    /// build, `--device cpu --kernels candle` checks the fused CPU kernels.
    Parity {
        /// Backbone (resnet18, resnet34, resnet50, resnet101).
        #[arg(long, default_value = "resnet18")]
        backbone: String,
        /// Channels of the backbone's first stage.
        #[arg(long, default_value_t = hyperpose_model::resnet::TORCHVISION_WIDTH)]
        backbone_width: usize,
        /// Image side in pixels.
        #[arg(long, default_value_t = 64)]
        size: usize,
        /// Batch size.
        #[arg(long, default_value_t = 8)]
        batch: usize,
        /// Queries per image.
        #[arg(long, default_value_t = 1024)]
        queries: usize,
        /// Head: hyper or ipdf.
        #[arg(long, default_value = "hyper")]
        head: String,
        /// The device compared with the reference: cpu or cuda.
        #[arg(long, default_value = "cuda")]
        device: String,
        /// Its layer implementation: fused or candle (off the CPU, candle's ops run either way).
        #[arg(long, default_value = "candle")]
        kernels: String,
        /// The reference device.
        #[arg(long, default_value = "cpu")]
        reference_device: String,
        /// The reference's layer implementation.
        #[arg(long, default_value = "fused")]
        reference_kernels: String,
        /// Grid level of the density comparison (5: 2.36 M rotations).
        #[arg(long, default_value_t = 3)]
        level: u32,
    },
    /// The SYMSOL-lite benchmark (docs/results.md): HyperPosePDF against IPDF at an equal
    /// wall-clock budget; JSON, a Markdown table and side-by-side plots.
    Quality(crate::quality::Args),
}

fn parse_backbone(name: &str) -> anyhow::Result<BackboneKind> {
    BackboneKind::parse(name).ok_or_else(|| anyhow::anyhow!("--backbone {name}: expected resnet18/34/50/101"))
}

fn parse_head(name: &str) -> anyhow::Result<HeadConfig> {
    Ok(match name {
        "hyper" => HeadConfig::Hyper { hidden: 256 },
        "ipdf" => HeadConfig::Ipdf { width: 256, layers: 4 },
        other => anyhow::bail!("--head {other}: expected hyper or ipdf"),
    })
}

fn parse_kernels(name: &str) -> anyhow::Result<Kernels> {
    Ok(match name {
        "fused" => Kernels::Fused,
        "candle" => Kernels::Candle,
        other => anyhow::bail!("--kernels {other}: expected fused or candle"),
    })
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    let (times, extra) = match args.what {
        What::Quality(a) => return crate::quality::run(a),
        What::Parity {
            backbone,
            backbone_width,
            size,
            batch,
            queries,
            head,
            device,
            kernels,
            reference_device,
            reference_kernels,
            level,
        } => {
            let b = TrainStepBench {
                backbone: parse_backbone(&backbone)?,
                width: backbone_width,
                size,
                batch,
                queries,
                head: parse_head(&head)?,
                runs: 1,
                device: device.clone(),
            };
            crate::common::check_grid_level(level)?;
            let p = parity(
                &b,
                (&reference_device, parse_kernels(&reference_kernels)?),
                (&device, parse_kernels(&kernels)?),
                level,
            )?;
            let mut v = serde_json::to_value(&p)?;
            v["bench"] = "parity".into();
            v["backbone"] = backbone.into();
            v["size"] = size.into();
            v["batch"] = batch.into();
            v["queries"] = queries.into();
            v["head"] = head.into();
            println!("{v}");
            return Ok(());
        }
        What::TrainStep { backbone, backbone_width, size, batch, queries, head, runs, device, kernels, profile } => {
            let backbone = parse_backbone(&backbone)?;
            let head_cfg = parse_head(&head)?;
            let kernels_cfg = parse_kernels(&kernels)?;
            let b =
                TrainStepBench { backbone, width: backbone_width, size, batch, queries, head: head_cfg, runs, device };
            let t = if profile {
                let (t, lines) = train_step_profile(&b, kernels_cfg)?;
                for l in lines {
                    println!("{}", serde_json::to_string(&l)?);
                }
                t
            } else {
                train_step_kernels(&b, kernels_cfg)?
            };
            (
                t,
                serde_json::json!({"bench": "train-step", "backbone": format!("{backbone:?}").to_lowercase(), "backbone_width": backbone_width, "size": size, "batch": batch, "queries": queries, "head": head, "kernels": kernels, "profile": profile}),
            )
        }
        What::Density { level, runs, device, checkpoint } => {
            let dev = hyperpose_model::train::device_for(&device)?;
            match checkpoint {
                None => (density(level, runs, &dev)?, serde_json::json!({"bench": "density", "level": level})),
                Some(run) => (
                    predictor_density(&run, level, runs, &dev)?,
                    serde_json::json!({"bench": "density", "level": level, "checkpoint": run.display().to_string()}),
                ),
            }
        }
    };
    let mut out = extra;
    out["median_s"] = serde_json::json!(median(&times));
    out["runs_s"] = serde_json::json!(times);
    println!("{out}");
    Ok(())
}
