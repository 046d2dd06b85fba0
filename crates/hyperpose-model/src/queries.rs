//! The rotations a training step scores for each image: uniform random, the grid under a
//! random rotation, or Klein groups, always ending with the ground truth.
//!
//! Everything random is a pure function of `(seed, step, image)`, which is what makes a
//! resumed run compute exactly what the uninterrupted one does.

use nalgebra::{Matrix3, Rotation3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::config::{QueryMode, TrainConfig};
use hyperpose_kernels::klein::{klein_turn, GROUP, KLEIN};

fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Seed of the query generator of image `b` in iteration `step`.
pub fn query_seed(seed: u64, step: u64, b: usize) -> u64 {
    splitmix(splitmix(splitmix(seed ^ 0x5155_4552_5953) ^ step) ^ b as u64)
}

fn rotation_from_f32(m: &[f32; 9]) -> Rotation3<f64> {
    let m = Matrix3::from_row_slice(&m.map(|v| v as f64));
    // Labels are checked rotations in f32; re-orthonormalise so that products stay on SO(3).
    Rotation3::from_matrix_eps(&m, 1e-12, 20, Rotation3::identity())
}

/// The queries of one image: `q` rotations (uniform random, or the grid under a random
/// rotation), all right-multiplied by `Q_lastᵀ R_gt` so that the last one is the ground
/// truth (set to exactly `gt`).
pub fn make_queries(
    seed: u64,
    step: u64,
    b: usize,
    q: usize,
    gt: &[f32; 9],
    grid: Option<&[Rotation3<f64>]>,
) -> Vec<[f32; 9]> {
    let mut rng = ChaCha8Rng::seed_from_u64(query_seed(seed, step, b));
    let base: Vec<Rotation3<f64>> = match grid {
        None => (0..q).map(|_| so3_grid::uniform_rotation(&mut rng)).collect(),
        Some(g) => {
            let s = so3_grid::uniform_rotation(&mut rng);
            g.iter().map(|r| s * r).collect()
        }
    };
    let r_gt = rotation_from_f32(gt);
    let last = *base.last().expect("at least two queries");
    let t = last.inverse() * r_gt;
    let mut out: Vec<[f32; 9]> = base.iter().map(|r| so3_grid::to_row_major_f32(&(r * t))).collect();
    *out.last_mut().expect("non-empty") = *gt;
    out
}

/// A step's queries for the images whose ground truths are `rotations`, image after image, as
/// `cfg.query_mode` says (`grid` is the rotated grid of [`QueryMode::Grid`]), and the number
/// of Klein groups each image's queries begin with ([`crate::Model::loss_klein`]).
pub fn draw_queries(
    cfg: &TrainConfig,
    step: u64,
    rotations: &[[f32; 9]],
    grid: Option<&[Rotation3<f64>]>,
) -> (Vec<[f32; 9]>, usize) {
    let q = grid.map_or(cfg.queries, <[_]>::len);
    let mut queries = Vec::with_capacity(rotations.len() * q);
    for (b, gt) in rotations.iter().enumerate() {
        match cfg.query_mode {
            QueryMode::Klein => queries.extend(make_klein_queries(cfg.seed, step, b, q, gt)),
            _ => queries.extend(make_queries(cfg.seed, step, b, q, gt, grid)),
        }
    }
    let groups = if cfg.query_mode == QueryMode::Klein { klein_groups(q) } else { 0 };
    (queries, groups)
}

/// Klein groups among `q` queries in [`QueryMode::Klein`]: as many as fit before the ground
/// truth, which stands alone with zero to three more queries.
pub fn klein_groups(q: usize) -> usize {
    q.saturating_sub(1) / GROUP
}

/// The queries of one image in [`QueryMode::Klein`]: [`klein_groups`]`(q)` groups of four,
/// query `4g + k` being `diag(KLEIN[k])·R_g` for a uniform random `R_g`, then the remaining
/// uniform random queries, the last of them the ground truth (set to exactly `gt`). As in
/// [`make_queries`], every drawn rotation is right-multiplied by `Q_lastᵀ R_gt`, which keeps
/// them uniform and keeps the groups' structure (the rows are negated on the left).
pub fn make_klein_queries(seed: u64, step: u64, b: usize, q: usize, gt: &[f32; 9]) -> Vec<[f32; 9]> {
    let mut rng = ChaCha8Rng::seed_from_u64(query_seed(seed, step, b));
    let groups = klein_groups(q);
    let drawn: Vec<Rotation3<f64>> = (0..q - 3 * groups).map(|_| so3_grid::uniform_rotation(&mut rng)).collect();
    let r_gt = rotation_from_f32(gt);
    let t = drawn.last().expect("at least one query").inverse() * r_gt;
    let mut out = Vec::with_capacity(q);
    for r in &drawn[..groups] {
        let base = so3_grid::to_row_major_f32(&(r * t));
        out.extend(KLEIN.iter().map(|signs| klein_turn(&base, signs)));
    }
    out.extend(drawn[groups..].iter().map(|r| so3_grid::to_row_major_f32(&(r * t))));
    *out.last_mut().expect("non-empty") = *gt;
    out
}
