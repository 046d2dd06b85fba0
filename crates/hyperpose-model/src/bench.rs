//! Timings of the model's grid densities behind `hyperpose bench density` (measurements, not
//! tests); the training step's are `hyperpose_train::bench`'s.

use std::time::Instant;

use candle_core::Device;
use so3_grid::HopfGrid;

use crate::config::ModelConfig;
use crate::error::{ModelError, Result};
use crate::Model;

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

/// Seconds per call of [`crate::predict::Predictor::log_density`] for the run in `run_dir` on
/// one random image of the run's size, preprocessing included, the grid built once (as the
/// Python package caches it): the Rust side of the binding's overhead.
pub fn predictor_density(run_dir: &std::path::Path, level: u32, runs: usize, device: &Device) -> Result<Vec<f64>> {
    use rand::{Rng, SeedableRng};
    let grid = HopfGrid::new(level).map_err(|e| ModelError::Invalid(e.to_string()))?;
    let predictor = crate::predict::Predictor::load(run_dir, device)?;
    let side = predictor.image_size() as u32;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let image = image::RgbImage::from_fn(side, side, |_, _| image::Rgb([rng.random(), rng.random(), rng.random()]));
    let mut times = Vec::with_capacity(runs);
    for _ in 0..runs.max(1) + 1 {
        let s = Instant::now();
        let crop = predictor.preprocess(&image, None);
        std::hint::black_box(predictor.log_density(&crop, &grid)?);
        times.push(s.elapsed().as_secs_f64());
    }
    // The first call warms the allocator and the kernels' buffers, as Python's first call does.
    times.remove(0);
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
