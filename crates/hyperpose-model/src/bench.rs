//! Benchmarks behind `hyperpose bench` (measurements, not tests).

use std::time::Instant;

use candle_core::Device;
use hyperpose_data::Batch;
use so3_grid::HopfGrid;

use crate::adam::{Adam, AdamConfig};
use crate::config::{Kernels, ModelConfig, TrainConfig};
use crate::error::{ModelError, Result};
use crate::head::HeadConfig;
use crate::model::Model;
use crate::ops::profile;
use crate::resnet::BackboneKind;
use crate::train::Trainer;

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
    /// Channels of the backbone's first stage ([`crate::resnet::TORCHVISION_WIDTH`] for
    /// torchvision's ResNet; `ModelConfig::backbone_width`).
    pub width: usize,
    /// Image side.
    pub size: usize,
    /// Batch size.
    pub batch: usize,
    /// Queries per image.
    pub queries: usize,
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
    crate::alloc::tune_allocator();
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
/// [`Model::loss`]), `phase.backward` (all of `loss.backward()`) and `phase.adam`. The op
/// regions come from the fused kernels' own [`profile::scope`] guards.
pub fn train_step_profile(b: &TrainStepBench, kernels: Kernels) -> Result<(Vec<f64>, Vec<RegionLine>)> {
    crate::alloc::tune_allocator();
    let cfg = bench_config(b, kernels);
    let device = crate::train::device_for(&cfg.device)?;
    let model = Model::new(&cfg.model, &device, cfg.seed)?;
    let mut adam = Adam::new(model.params().trainable(), AdamConfig::default())?;
    let batch = bench_batch(b);
    let mut step = |i: u64| -> Result<f64> {
        let s = Instant::now();
        let queries = profile::time("phase.queries", || {
            let mut v = Vec::with_capacity(batch.batch_size * cfg.queries);
            for (k, gt) in batch.rotations.iter().enumerate() {
                v.extend(crate::train::make_queries(cfg.seed, i, k, cfg.queries, gt, None));
            }
            v
        });
        let images = model.images_tensor(&batch.images, batch.batch_size, batch.height, batch.width)?;
        let loss = model.loss(&images, &queries)?;
        std::hint::black_box(loss.to_scalar::<f32>()?);
        let grads = profile::time("phase.backward", || loss.backward())?;
        profile::time("phase.adam", || adam.step(&grads, cfg.lr_at(i)))?;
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

/// Seconds to compute one image's log density over the grid of `level` (positional
/// embedding, 72 dims, hidden 256, ResNet-18 features; features computed outside the timing,
/// grid rotations inside).
pub fn density(level: u32, runs: usize, device: &Device) -> Result<Vec<f64>> {
    let grid = HopfGrid::new(level).map_err(|e| ModelError::Invalid(e.to_string()))?;
    let model = Model::new(&ModelConfig::default(), device, 0)?;
    let image = candle_core::Tensor::rand(0f32, 1f32, (1, 3, 64, 64), device)?;
    let f = model.features(&image)?;
    let mut times = Vec::with_capacity(runs);
    for _ in 0..runs.max(1) {
        let s = Instant::now();
        let rot = grid.rotations_row_major_f32();
        let l = model.logits_on_grid(&f, &grid, &rot)?;
        let lse = crate::density::logsumexp(&l[0]);
        std::hint::black_box(lse);
        times.push(s.elapsed().as_secs_f64());
    }
    Ok(times)
}

/// Seconds of the parts of [`density`] (grid rotations, embedding alone, embedding + MLP) on
/// the CPU, to see where the time goes.
pub fn density_parts(level: u32) -> Result<[f64; 4]> {
    use rayon::prelude::*;
    let grid = HopfGrid::new(level).map_err(|e| ModelError::Invalid(e.to_string()))?;
    let model = Model::new(&ModelConfig::default(), &Device::Cpu, 0)?;
    let s = Instant::now();
    let rot = grid.rotations_row_major_f32();
    let t_rot = s.elapsed().as_secs_f64();
    let emb = model.embedding_snapshot()?;
    let d = emb.dim();
    let s = Instant::now();
    let total: f32 = rot
        .par_chunks(256)
        .map_init(
            || vec![0f32; 256 * d],
            |buf, c| {
                emb.embed_chunk(c, &mut buf[..c.len() * d]);
                buf[0]
            },
        )
        .sum();
    std::hint::black_box(total);
    let t_emb = s.elapsed().as_secs_f64();
    let image = candle_core::Tensor::rand(0f32, 1f32, (1, 3, 64, 64), &Device::Cpu)?;
    let f = model.features(&image)?;
    let s = Instant::now();
    std::hint::black_box(model.logits_on_grid(&f, &grid, &rot)?);
    let t_all = s.elapsed().as_secs_f64();
    // Single-thread GFLOP/s of the first layer on one cache-resident chunk.
    let mlp = model
        .generated_mlps(&f)?
        .and_then(|m| m.into_iter().next())
        .ok_or_else(|| ModelError::Invalid("no MLP".into()))?;
    let mut buf = vec![0f32; 256 * d];
    emb.embed_chunk(&rot[..256], &mut buf);
    let (mut hid, mut out) = (vec![0f32; 256 * mlp.hidden()], vec![0f32; 256]);
    let reps = 2000;
    let s = Instant::now();
    for _ in 0..reps {
        mlp.logits_embedded(&buf, &mut hid, &mut out);
    }
    let gflops = (reps * 256 * d * mlp.hidden() * 2) as f64 / s.elapsed().as_secs_f64() / 1e9;
    Ok([t_rot, t_emb, t_all, gflops])
}
