//! `hyperpose bench`: timings of a training step and of a grid density, as one JSON line;
//! `bench quality` runs the SYMSOL-lite benchmark ([`super::quality`]).

use hyperpose_model::bench::{density, median, train_step_kernels, train_step_profile, TrainStepBench};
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
    },
    /// The SYMSOL-lite benchmark (docs/results.md): HyperPosePDF against IPDF at an equal
    /// wall-clock budget; JSON, a Markdown table and side-by-side plots.
    Quality(super::quality::Args),
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    let (times, extra) = match args.what {
        What::Quality(a) => return super::quality::run(a),
        What::TrainStep { backbone, backbone_width, size, batch, queries, head, runs, device, kernels, profile } => {
            let backbone = BackboneKind::parse(&backbone)
                .ok_or_else(|| anyhow::anyhow!("--backbone {backbone}: expected resnet18/34/50/101"))?;
            let head_cfg = match head.as_str() {
                "hyper" => HeadConfig::Hyper { hidden: 256 },
                "ipdf" => HeadConfig::Ipdf { width: 256, layers: 4 },
                other => anyhow::bail!("--head {other}: expected hyper or ipdf"),
            };
            let kernels_cfg = match kernels.as_str() {
                "fused" => Kernels::Fused,
                "candle" => Kernels::Candle,
                other => anyhow::bail!("--kernels {other}: expected fused or candle"),
            };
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
        What::Density { level, runs, device } => {
            let dev = hyperpose_model::train::device_for(&device)?;
            let t = density(level, runs, &dev)?;
            (t, serde_json::json!({"bench": "density", "level": level}))
        }
    };
    let mut out = extra;
    out["median_s"] = serde_json::json!(median(&times));
    out["runs_s"] = serde_json::json!(times);
    println!("{out}");
    Ok(())
}
