//! `hyperpose bench`: timings of a training step and of a grid density, and the parity of
//! two devices or kernel sets, each as JSON lines; `bench quality` runs the SYMSOL-lite
//! benchmark ([`crate::quality`]).

use anyhow::Result;
use hyperpose_model::bench::{density, predictor_density};
use hyperpose_model::{Kernels, QueryMode};
use hyperpose_train::bench::{median, parity, train_step_kernels, train_step_profile, TrainStepBench};
use serde_json::{json, Value};
use std::path::Path;

use crate::common::{backbone_by_name, check_grid_level, head_by_name};

/// The model and batch of a timed training step, by name as the flags give them.
#[derive(Debug, Clone)]
pub struct StepSpec {
    /// resnet18, resnet34, resnet50 or resnet101.
    pub backbone: String,
    /// Channels of the backbone's first stage (64: torchvision's ResNet).
    pub backbone_width: usize,
    /// Image side in pixels.
    pub size: usize,
    /// Images per batch.
    pub batch: usize,
    /// Queries per image.
    pub queries: usize,
    /// `hyper` or `ipdf`.
    pub head: String,
    /// The head's width (the generated MLP's hidden layer, or each of IPDF's dense layers);
    /// `None`: the paper's 256.
    pub hidden: Option<usize>,
    /// `cpu` or `cuda`.
    pub device: String,
    /// How a step draws its queries: `random` or `klein` (the training config's
    /// `query_mode`).
    pub query_mode: String,
}

impl StepSpec {
    fn bench(&self, runs: usize) -> Result<TrainStepBench> {
        let mut head = head_by_name(&self.head)?;
        if let Some(h) = self.hidden {
            anyhow::ensure!(h > 0, "--hidden 0: the head needs at least one unit");
            head = head.with_width(h);
        }
        Ok(TrainStepBench {
            backbone: backbone_by_name(&self.backbone)?,
            width: self.backbone_width,
            size: self.size,
            batch: self.batch,
            queries: self.queries,
            query_mode: match self.query_mode.as_str() {
                "random" => QueryMode::Random,
                "klein" => QueryMode::Klein,
                other => anyhow::bail!("--query-mode {other}: expected random or klein"),
            },
            head,
            runs,
            device: self.device.clone(),
        })
    }

    fn describe(&self, bench: &str) -> Value {
        let backbone = backbone_by_name(&self.backbone).map_or(self.backbone.clone(), |b| format!("{b:?}"));
        json!({
            "bench": bench,
            "backbone": backbone.to_lowercase(),
            "backbone_width": self.backbone_width,
            "size": self.size,
            "batch": self.batch,
            "queries": self.queries,
            "query_mode": self.query_mode,
            "head": self.head,
            "simd": hyperpose_kernels::simd::describe(),
        })
    }
}

/// Layer implementations by name: `fused` (HyperPose's CPU kernels) or `candle`.
pub fn kernels_by_name(name: &str) -> Result<Kernels> {
    Ok(match name {
        "fused" => Kernels::Fused,
        "candle" => Kernels::Candle,
        other => anyhow::bail!("--kernels {other}: expected fused or candle"),
    })
}

/// Each of ResNet-18's convolution shapes (`width` channels, `size`² input, batch `batch`)
/// timed in each of `layouts` (comma-separated: auto, batched, per-image, direct, lanes), one
/// line per shape and layout.
pub fn conv_lines(width: usize, size: usize, batch: usize, runs: usize, layouts: &str) -> Result<Vec<Value>> {
    use hyperpose_kernels::conv::ConvLayout;
    let layouts = layouts
        .split(',')
        .map(|l| {
            Ok(match l.trim() {
                "auto" => ConvLayout::Auto,
                "batched" => ConvLayout::Batched,
                "per-image" => ConvLayout::PerImage,
                "direct" => ConvLayout::Direct,
                "lanes" => ConvLayout::Lanes,
                other => anyhow::bail!(
                    "--layouts: unknown layout `{other}` (expected auto, batched, per-image, direct or lanes)"
                ),
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let mut lines = Vec::new();
    for c in hyperpose_train::bench::conv_layers(width, size, batch, runs, &layouts)? {
        let mut line = serde_json::to_value(&c)?;
        line["bench"] = json!("conv");
        line["gflops_forward"] = json!(c.gflop / c.forward_s);
        line["command"] = json!(std::env::args().collect::<Vec<_>>().join(" "));
        lines.push(line);
    }
    Ok(lines)
}

/// The spec's line with the timings (`median_s`, `runs_s`) added.
fn with_times(mut line: Value, times: &[f64]) -> Value {
    line["median_s"] = json!(median(times));
    line["runs_s"] = json!(times);
    line
}

/// `runs` training steps after a warm-up: with `profile`, one line per profiled region first;
/// last the timing line `{"bench": "train-step", …, "median_s", "runs_s"}`.
pub fn train_step_lines(spec: &StepSpec, runs: usize, kernels: &str, profile: bool) -> Result<Vec<Value>> {
    let b = spec.bench(runs)?;
    let k = kernels_by_name(kernels)?;
    let mut lines = Vec::new();
    let times = if profile {
        let (t, regions) = train_step_profile(&b, k)?;
        for r in regions {
            lines.push(serde_json::to_value(&r)?);
        }
        t
    } else {
        train_step_kernels(&b, k)?
    };
    let mut line = spec.describe("train-step");
    // The width of the model that was timed, not of the flag.
    line["hidden"] = json!(b.head.width());
    line["kernels"] = json!(kernels);
    line["profile"] = json!(profile);
    line["elementwise_threads"] = json!(hyperpose_kernels::threads::elementwise_threads());
    lines.push(with_times(line, &times));
    Ok(lines)
}

/// One training step and one level-`level` density on the spec's device with `kernels`,
/// against `reference` (device and kernels) from the same weights: loss, gradients and
/// density compared.
pub fn parity_line(spec: &StepSpec, kernels: &str, reference: (&str, &str), level: u32) -> Result<Value> {
    check_grid_level(level)?;
    let b = spec.bench(1)?;
    let p = parity(&b, (reference.0, kernels_by_name(reference.1)?), (&spec.device, kernels_by_name(kernels)?), level)?;
    let mut line = serde_json::to_value(&p)?;
    for (k, v) in spec.describe("parity").as_object().into_iter().flatten() {
        if k != "backbone_width" {
            line[k] = v.clone();
        }
    }
    Ok(line)
}

/// The log density of one image over the level-`level` grid, `runs` times: of the default
/// model, or of a trained run through [`hyperpose_model::predict::Predictor`].
pub fn density_line(level: u32, runs: usize, device: &str, checkpoint: Option<&Path>) -> Result<Value> {
    let dev = hyperpose_model::device::device_for(device)?;
    Ok(match checkpoint {
        None => with_times(json!({"bench": "density", "level": level}), &density(level, runs, &dev)?),
        Some(run) => with_times(
            json!({"bench": "density", "level": level, "checkpoint": run.display().to_string()}),
            &predictor_density(run, level, runs, &dev)?,
        ),
    })
}
