//! Benchmarks behind `hyperpose bench` (measurements, not tests).

use std::time::Instant;

use candle_core::Device;
use hyperpose_data::Batch;
use so3_grid::HopfGrid;

use crate::adam::{Adam, AdamConfig};
use crate::train::Trainer;
use hyperpose_kernels::profile;
use hyperpose_model::config::{Kernels, ModelConfig, QueryMode, TrainConfig};
use hyperpose_model::error::{ModelError, Result};
use hyperpose_model::head::HeadConfig;
use hyperpose_model::resnet::BackboneKind;
use hyperpose_model::Model;

/// Median of a non-empty sample.
pub fn median(xs: &[f64]) -> f64 {
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Settings of the training-step benchmark.
#[derive(Debug, Clone)]
pub struct TrainStepBench {
    /// Backbone.
    pub backbone: BackboneKind,
    /// Channels of the backbone's first stage ([`hyperpose_model::resnet::TORCHVISION_WIDTH`] for
    /// torchvision's ResNet; `ModelConfig::backbone_width`).
    pub width: usize,
    /// Image side.
    pub size: usize,
    /// Batch size.
    pub batch: usize,
    /// Queries per image.
    pub queries: usize,
    /// How the queries are drawn (`random` or `klein`; `grid` is timed as `random`).
    pub query_mode: QueryMode,
    /// `hyper` or `ipdf`.
    pub head: HeadConfig,
    /// Timed steps (after one warm-up step).
    pub runs: usize,
    /// Device name.
    pub device: String,
}

/// Seconds per full training step (forward, backward, Adam) on random images.
pub fn train_step(b: &TrainStepBench) -> Result<Vec<f64>> {
    train_step_kernels(b, Kernels::default())
}

fn bench_config(b: &TrainStepBench, kernels: Kernels) -> TrainConfig {
    TrainConfig {
        model: ModelConfig {
            backbone: b.backbone,
            backbone_width: b.width,
            head: b.head.clone(),
            kernels,
            ..ModelConfig::default()
        },
        batch_size: b.batch,
        image_size: b.size,
        queries: b.queries,
        query_mode: if b.query_mode == QueryMode::Grid { QueryMode::Random } else { b.query_mode },
        iterations: 1_000_000,
        device: b.device.clone(),
        ..TrainConfig::default()
    }
}

fn bench_batch(b: &TrainStepBench) -> Batch {
    let n = b.batch * 3 * b.size * b.size;
    let images: Vec<f32> = (0..n).map(|i| ((i as u64 * 2_654_435_761) % 1000) as f32 / 1000.0).collect();
    let rotations = so3_grid::uniform_rotations(1, b.batch).iter().map(so3_grid::to_row_major_f32).collect();
    Batch { images, batch_size: b.batch, height: b.size, width: b.size, rotations, labels: vec![0; b.batch] }
}

/// [`train_step`] with a chosen implementation of the layers (to compare the fused CPU
/// kernels with candle's ops).
pub fn train_step_kernels(b: &TrainStepBench, kernels: Kernels) -> Result<Vec<f64>> {
    hyperpose_kernels::alloc::tune_allocator();
    let mut t = Trainer::new(bench_config(b, kernels))?;
    let batch = bench_batch(b);
    t.train_step(&batch)?;
    let mut times = Vec::with_capacity(b.runs);
    for _ in 0..b.runs.max(1) {
        let s = Instant::now();
        t.train_step(&batch)?;
        times.push(s.elapsed().as_secs_f64());
    }
    Ok(times)
}

/// One convolution shape of a ResNet-18 trunk timed in one layout ([`conv_layers`]).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ConvLine {
    /// Where it sits: `stem`, `layer1` (all of its convolutions), `layer2.0.conv1`, ….
    pub layer: String,
    /// How many convolutions of this shape the trunk runs.
    pub count: usize,
    /// Input `[B, Cin, H, W]`.
    pub input: [usize; 4],
    /// Weight `[Cout, Cin, K, K]`.
    pub weight: [usize; 4],
    /// Stride.
    pub stride: usize,
    /// Zero padding.
    pub padding: usize,
    /// The layout asked for (`ConvLayout`, in its `Debug` spelling).
    pub layout: String,
    /// The kernels that ran it ([`hyperpose_kernels::conv::kernel_for`]).
    pub kernel: &'static str,
    /// Median seconds of the forward pass.
    pub forward_s: f64,
    /// Median seconds of the backward pass: both gradients (the stem's input gets none, as
    /// in training), with candle's seeding of the output gradient by ones.
    pub backward_s: f64,
    /// Dense GFLOP of the forward pass, `2·B·Cout·Ho·Wo·Cin·K²` (the skipped padding taps
    /// of the small-plane kernels counted, as per-layer figures are quoted).
    pub gflop: f64,
}

/// A convolution of the trunk: where it sits, how many of its shape, input and weight dims,
/// stride and padding.
type ConvShape = (String, usize, [usize; 4], [usize; 4], usize, usize);

/// ResNet-18's distinct convolution shapes at `width` channels, `size`² input and batch `b`.
fn resnet18_convs(width: usize, size: usize, b: usize) -> Vec<ConvShape> {
    let half = |s: usize| (s + 2 - 3) / 2 + 1;
    // The stem (7×7 at stride 2, padding 3) halves the image, the max pool (3×3 at stride 2,
    // padding 1) halves it again.
    let mut s = half((size - 1) / 2 + 1);
    let mut v = vec![
        ("stem".to_string(), 1, [b, 3, size, size], [width, 3, 7, 7], 2, 3),
        ("layer1".to_string(), 4, [b, width, s, s], [width, width, 3, 3], 1, 1),
    ];
    let mut c = width;
    for l in 2..=4 {
        let (co, so) = (2 * c, half(s));
        v.push((format!("layer{l}.0.conv1"), 1, [b, c, s, s], [co, c, 3, 3], 2, 1));
        v.push((format!("layer{l}.0.downsample"), 1, [b, c, s, s], [co, c, 1, 1], 2, 0));
        v.push((format!("layer{l}"), 3, [b, co, so, so], [co, co, 3, 3], 1, 1));
        (c, s) = (co, so);
    }
    v
}

/// Each of ResNet-18's convolution shapes (`width` channels, `size`² f32 input, batch
/// `batch`) in each of `layouts`: the median of `runs` forward and backward passes after one
/// warm-up, on random values.
pub fn conv_layers(
    width: usize,
    size: usize,
    batch: usize,
    runs: usize,
    layouts: &[hyperpose_kernels::conv::ConvLayout],
) -> Result<Vec<ConvLine>> {
    use candle_core::{DType, Tensor, Var};
    use hyperpose_kernels::conv::{conv2d_with, kernel_for};
    if width == 0 || size < 32 || batch == 0 || runs == 0 {
        return Err(ModelError::Invalid(format!(
            "bench conv: needs a width, an image of 32 pixels or more, a batch and a run (got width {width}, size {size}, batch {batch}, runs {runs})"
        )));
    }
    let dev = Device::Cpu;
    let mut lines = Vec::new();
    for (layer, count, xd, wd, stride, padding) in resnet18_convs(width, size, batch) {
        let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, &xd, &dev)?)?;
        let w = Var::from_tensor(&Tensor::randn(0f32, 0.1, &wd, &dev)?)?;
        // The stem's input is the image, which takes no gradient.
        let grad_input = layer != "stem";
        let xt = if grad_input { x.as_tensor().clone() } else { x.as_tensor().detach() };
        let ho = (xd[2] + 2 * padding - wd[2]) / stride + 1;
        let gflop = 2.0 * (xd[0] * wd[0] * ho * ho * wd[1] * wd[2] * wd[3]) as f64 / 1e9;
        for &layout in layouts {
            let (mut fwd, mut bwd) = (Vec::new(), Vec::new());
            for run in 0..=runs {
                let t0 = Instant::now();
                let y = conv2d_with(&xt, w.as_tensor(), stride, padding, layout)?;
                let t1 = Instant::now();
                y.backward()?;
                if run > 0 {
                    fwd.push((t1 - t0).as_secs_f64());
                    bwd.push(t1.elapsed().as_secs_f64());
                }
            }
            lines.push(ConvLine {
                layer: layer.clone(),
                count,
                input: xd,
                weight: wd,
                stride,
                padding,
                layout: format!("{layout:?}"),
                kernel: kernel_for(&xd, &wd, stride, padding, layout, DType::F32, grad_input)?,
                forward_s: median(&fwd),
                backward_s: median(&bwd),
                gflop,
            });
        }
    }
    Ok(lines)
}

/// One region of a [`train_step_profile`], per step.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct RegionLine {
    /// Region: an op (`head.fwd`, `conv.bwd`, …) or a coarse phase (`phase.…`).
    pub region: &'static str,
    /// Seconds per step (inclusive of nested regions).
    pub seconds_per_step: f64,
    /// Times entered per step.
    pub calls_per_step: f64,
    /// `seconds_per_step` over the mean step time.
    pub share: f64,
}

/// Per-region profile of the training step of [`train_step`]: its step times and one line per
/// region, largest first.
///
/// The step is [`Trainer::train_step`]'s sequence written out here so that the phases it has
/// no hooks for can be timed: `phase.queries` (drawing the queries), `phase.embedding`,
/// `phase.trunk_forward`, `phase.head_forward`, `phase.loss` (timed inside
/// [`Model::loss`]), `phase.backward` (all of `loss.backward()`), `phase.grad_norm` and `phase.adam`. The op
/// regions come from the fused kernels' own [`profile::scope`] guards.
pub fn train_step_profile(b: &TrainStepBench, kernels: Kernels) -> Result<(Vec<f64>, Vec<RegionLine>)> {
    hyperpose_kernels::alloc::tune_allocator();
    let cfg = bench_config(b, kernels);
    let device = hyperpose_model::device::device_for(&cfg.device)?;
    let mut model = Model::new(&cfg.model, &device, cfg.seed)?;
    let deferred = model.defer_hyper_weight_grad();
    let mut adam = Adam::new(model.params().trainable(), AdamConfig::default())?;
    let batch = bench_batch(b);
    let mut step = |i: u64| -> Result<f64> {
        let s = Instant::now();
        let queries =
            profile::time("phase.queries", || hyperpose_model::queries::draw_queries(&cfg, i, &batch.rotations, None));
        let images = model.images_tensor(&batch.images, batch.batch_size, batch.height, batch.width)?;
        let loss =
            model.loss_klein_offsets(&images, &queries.rotations, queries.groups, 1.0, queries.offsets.as_deref())?;
        std::hint::black_box(loss.to_scalar::<f32>()?);
        drop(hyperpose_kernels::deferred_grad::take_deferred(&deferred));
        let grads = profile::time("phase.backward", || loss.backward())?;
        let deferred = hyperpose_kernels::deferred_grad::take_deferred(&deferred);
        let norm = profile::time("phase.grad_norm", || adam.grad_norm_with(&grads, &deferred))?;
        std::hint::black_box(norm);
        profile::time("phase.adam", || adam.step_with(&grads, &deferred, cfg.lr_at(i), 1.0))?;
        Ok(s.elapsed().as_secs_f64())
    };
    step(0)?;
    let was = profile::enabled();
    profile::enable(true);
    let _ = profile::take();
    let runs = b.runs.max(1);
    let mut times = Vec::with_capacity(runs);
    for i in 0..runs {
        match step(1 + i as u64) {
            Ok(t) => times.push(t),
            Err(e) => {
                profile::enable(was);
                return Err(e);
            }
        }
    }
    profile::enable(was);
    let mean = times.iter().sum::<f64>() / runs as f64;
    let n = runs as f64;
    let lines = profile::take()
        .into_iter()
        .map(|e| RegionLine {
            region: e.name,
            seconds_per_step: e.seconds / n,
            calls_per_step: e.calls as f64 / n,
            share: e.seconds / n / mean,
        })
        .collect();
    Ok((times, lines))
}

/// How one training step and one grid density compare between two devices or layer
/// implementations, from the same weights, batch and queries (`hyperpose bench parity`).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Parity {
    /// The reference: `cpu/fused`, `cpu/candle`, `cuda/candle`, …
    pub reference: String,
    /// What is compared with it.
    pub other: String,
    /// The reference's loss.
    pub loss_reference: f64,
    /// The other's loss.
    pub loss_other: f64,
    /// `|loss_other − loss_reference| / |loss_reference|`.
    pub loss_rel_diff: f64,
    /// Parameters with a gradient.
    pub params: usize,
    /// The largest, over parameters, of `max |g_other − g_ref| / max(max |g_ref|, 10⁻³·G)`, `G`
    /// the largest gradient entry of the whole model: each gradient is measured against its own
    /// scale, so that a small layer's error is not hidden by a large one's, except gradients
    /// that are zero in exact arithmetic (the output bias under a softmax), whose rounding noise
    /// is measured against the model's scale.
    pub grad_rel_diff: f64,
    /// The parameter where that largest difference is.
    pub worst_param: String,
    /// Grid level of the density check.
    pub density_level: u32,
    /// The largest `|log p_other − log p_ref|` over the grid, for the batch's first image
    /// (evaluation mode, after the step's forward).
    pub density_max_abs_diff: f64,
}

/// The benchmark model on `device` with `kernels`; with `from`, every parameter copied from it.
fn parity_side(
    b: &TrainStepBench,
    device: &str,
    kernels: Kernels,
    from: Option<&Model>,
) -> Result<(Model, TrainConfig)> {
    let cfg = TrainConfig { device: device.to_string(), ..bench_config(b, kernels) };
    let dev = hyperpose_model::device::device_for(device)?;
    let model = Model::new(&cfg.model, &dev, cfg.seed)?;
    if let Some(source) = from {
        for (name, p) in model.params().iter() {
            let src = source.params().get(name).ok_or_else(|| ModelError::Invalid(format!("no parameter {name}")))?;
            p.var.set(&src.var.as_tensor().to_device(&dev)?)?;
        }
    }
    Ok((model, cfg))
}

/// Loss, gradients (by parameter name, on the CPU) and the first image's log density on the
/// grid, for one step of `model` on `batch` with `queries`.
#[allow(clippy::type_complexity)]
fn parity_step(
    model: &Model,
    cfg: &TrainConfig,
    batch: &Batch,
    queries: &[[f32; 9]],
    grid: &HopfGrid,
) -> Result<(f64, std::collections::BTreeMap<String, Vec<f32>>, Vec<f32>)> {
    let images = model.images_tensor(&batch.images, batch.batch_size, batch.height, batch.width)?;
    let loss = model.loss_weighted(&images, queries, cfg.negative_weight())?;
    let value = loss.to_dtype(candle_core::DType::F64)?.to_device(&Device::Cpu)?.to_scalar::<f64>()?;
    let grads = loss.backward()?;
    let mut out = std::collections::BTreeMap::new();
    for (name, p) in model.params().iter() {
        if let Some(g) = grads.get(p.var.as_tensor()) {
            let g = g.to_device(&Device::Cpu)?.to_dtype(candle_core::DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
            out.insert(name.clone(), g);
        }
    }
    let first = images.narrow(0, 0, 1)?;
    let density = model.log_density_on_grid(&first, grid)?.swap_remove(0);
    Ok((value, out, density))
}

/// One training step of the benchmark model ([`TrainStepBench`]) on `reference` and on `other`
/// (each a device name and a layer implementation), from the same weights (made on the
/// reference, copied parameter by parameter), the same batch and the same queries; and the
/// level-`level` log density of the first image on both. A `cuda` side needs a `cuda` build and
/// a GPU; `cpu/fused` against `cpu/candle` checks HyperPose's fused CPU kernels.
pub fn parity(b: &TrainStepBench, reference: (&str, Kernels), other: (&str, Kernels), level: u32) -> Result<Parity> {
    let grid = HopfGrid::new(level).map_err(|e| ModelError::Invalid(e.to_string()))?;
    let name = |(d, k): (&str, Kernels)| format!("{d}/{}", if k == Kernels::Fused { "fused" } else { "candle" });
    let (m_ref, cfg) = parity_side(b, reference.0, reference.1, None)?;
    let (m_other, cfg_other) = parity_side(b, other.0, other.1, Some(&m_ref))?;
    let batch = bench_batch(b);
    let mut queries = Vec::with_capacity(batch.batch_size * cfg.queries);
    for (k, gt) in batch.rotations.iter().enumerate() {
        queries.extend(hyperpose_model::queries::make_queries(cfg.seed, 0, k, cfg.queries, gt, None));
    }
    let (l_ref, g_ref, d_ref) = parity_step(&m_ref, &cfg, &batch, &queries, &grid)?;
    let (l_oth, g_oth, d_oth) = parity_step(&m_other, &cfg_other, &batch, &queries, &grid)?;
    let (mut worst, mut worst_param) = (0.0f64, String::new());
    let max_abs = |g: &[f32]| g.iter().fold(0f64, |m, v| m.max(f64::from(v.abs())));
    let global = g_ref.values().map(|g| max_abs(g)).fold(0f64, f64::max);
    for (p, gr) in &g_ref {
        let go = g_oth.get(p).ok_or_else(|| ModelError::Invalid(format!("{p} has no gradient on {}", name(other))))?;
        let scale = max_abs(gr).max(PARITY_FLOOR * global).max(1e-30);
        let diff = gr.iter().zip(go).fold(0f64, |m, (a, b)| m.max(f64::from((a - b).abs())));
        let r = diff / scale;
        if worst_param.is_empty() || r > worst {
            (worst, worst_param) = (r, p.clone());
        }
    }
    let density_max_abs_diff = d_ref.iter().zip(&d_oth).fold(0f64, |m, (a, b)| m.max(f64::from((a - b).abs())));
    Ok(Parity {
        reference: name(reference),
        other: name(other),
        loss_reference: l_ref,
        loss_other: l_oth,
        loss_rel_diff: (l_oth - l_ref).abs() / l_ref.abs().max(1e-30),
        params: g_ref.len(),
        grad_rel_diff: worst,
        worst_param,
        density_level: level,
        density_max_abs_diff,
    })
}

/// [`Parity::grad_rel_diff`]'s floor, relative to the model's largest gradient entry.
const PARITY_FLOOR: f64 = 1e-3;

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> TrainStepBench {
        TrainStepBench {
            backbone: BackboneKind::Resnet18,
            width: 8,
            // Batch norm over 4 images of 2×2 in the last stage: at 1×1 over 2 images its
            // normalisation is ill-conditioned and f32 rounding alone moves gradients by 2 %.
            size: 64,
            batch: 4,
            queries: 16,
            query_mode: QueryMode::Random,
            head: HeadConfig::Hyper { hidden: 8 },
            runs: 1,
            device: "cpu".into(),
        }
    }

    #[test]
    fn fused_cpu_kernels_match_candle_on_a_step_and_a_density() {
        let p = parity(&tiny(), ("cpu", Kernels::Candle), ("cpu", Kernels::Fused), 1).unwrap();
        assert_eq!((p.reference.as_str(), p.other.as_str()), ("cpu/candle", "cpu/fused"));
        assert!(p.params > 10, "{p:?}");
        assert!(p.loss_rel_diff < 1e-5, "{p:?}");
        assert!(p.grad_rel_diff < 1e-3, "{p:?}");
        assert!(p.density_max_abs_diff < 1e-4, "{p:?}");
        assert!(!p.worst_param.is_empty());
        // The same side against itself agrees exactly; different weights would not.
        let same = parity(&tiny(), ("cpu", Kernels::Fused), ("cpu", Kernels::Fused), 0).unwrap();
        assert_eq!(same.loss_rel_diff, 0.0);
        assert_eq!(same.grad_rel_diff, 0.0);
        assert_eq!(same.density_max_abs_diff, 0.0);
    }

    #[test]
    fn a_cuda_side_without_a_gpu_is_an_error() {
        let e = parity(&tiny(), ("cpu", Kernels::Fused), ("cuda", Kernels::Candle), 0).unwrap_err().to_string();
        assert!(e.contains("CUDA"), "{e}");
    }
}
