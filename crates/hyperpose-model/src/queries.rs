//! The rotations a training step scores for each image: uniform random, the grid under a
//! random rotation, or Klein groups, always ending with the ground truth; optionally some of
//! them drawn near the ground truth ([`LocalQueries`]), with the weights that keep the loss an
//! estimate of `−log p(R_gt)`.
//!
//! Everything random is a pure function of `(seed, step, image)`, which is what makes a
//! resumed run compute exactly what the uninterrupted one does.

use nalgebra::{Matrix3, Rotation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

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
    make_queries_local(seed, step, b, q, gt, grid, None)
}

/// [`make_queries`] with the first `local.count` queries drawn near the ground truth
/// ([`LocalQueries::draw`]) instead; the others are those of [`make_queries`], unchanged.
pub fn make_queries_local(
    seed: u64,
    step: u64,
    b: usize,
    q: usize,
    gt: &[f32; 9],
    grid: Option<&[Rotation3<f64>]>,
    local: Option<&LocalQueries>,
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
    if let Some(local) = local {
        let mut near = local.rng(seed, step, b);
        for o in out.iter_mut().take(local.count.min(q - 1)) {
            *o = so3_grid::to_row_major_f32(&local.draw(&mut near, &r_gt));
        }
    }
    *out.last_mut().expect("non-empty") = *gt;
    out
}

/// Queries drawn near the ground truth ([`TrainConfig::local_queries`]): `R_gt·Exp(σω)` with
/// `ω` standard normal in the tangent space and `σ` one of `scales`, chosen uniformly.
///
/// Their density with respect to the measure of total volume π² (the one every density here
/// uses) is, at a rotation `θ` away from `R_gt`,
/// `g(θ) = mean_σ (2πσ²)^{−3/2} e^{−θ²/2σ²} · 2θ²/sin²(θ/2)`, the second factor the inverse
/// of the measure's volume element in exponential coordinates (8 at `θ = 0`). Tangent
/// vectors longer than π wrap round; at σ ≤ 45° they carry under 0.2 % of the mass, which the
/// density leaves out.
#[derive(Debug, Clone, PartialEq)]
pub struct LocalQueries {
    /// Rotations drawn near the ground truth per image (Klein groups' bases in
    /// [`QueryMode::Klein`]).
    pub count: usize,
    /// The scales `σ`, in radians.
    pub scales: Vec<f64>,
}

impl LocalQueries {
    /// The configuration's local queries, `None` when it has none.
    pub fn from_config(cfg: &TrainConfig) -> Option<Self> {
        (cfg.local_queries > 0 && cfg.query_mode != QueryMode::Grid).then(|| LocalQueries {
            count: cfg.local_queries,
            scales: cfg.local_scales_deg.iter().map(|d| d.to_radians()).collect(),
        })
    }

    /// The generator of image `b`'s local draws in iteration `step`: a stream of its own, so
    /// that the uniform queries are the same draws with and without local ones.
    fn rng(&self, seed: u64, step: u64, b: usize) -> ChaCha8Rng {
        ChaCha8Rng::seed_from_u64(splitmix(query_seed(seed, step, b) ^ 0x4C4F_4341_4C51))
    }

    /// One rotation near `r_gt`.
    pub fn draw<R: Rng + ?Sized>(&self, rng: &mut R, r_gt: &Rotation3<f64>) -> Rotation3<f64> {
        let sigma = self.scales[rng.random_range(0..self.scales.len())];
        let w: [f64; 3] = std::array::from_fn(|_| rng.sample::<f64, _>(StandardNormal) * sigma);
        r_gt * Rotation3::new(Vector3::from(w))
    }

    /// The proposal's density `g(θ)` at a rotation `θ` radians from the ground truth.
    pub fn density(&self, theta: f64) -> f64 {
        let half = 0.5 * theta;
        // 2θ²/sin²(θ/2) → 8 as θ → 0, where the quotient loses its digits.
        let inverse_volume = if half < 1e-6 { 8.0 } else { 2.0 * theta * theta / (half.sin() * half.sin()) };
        let gauss: f64 = self
            .scales
            .iter()
            .map(|s| (2.0 * std::f64::consts::PI * s * s).powf(-1.5) * (-theta * theta / (2.0 * s * s)).exp())
            .sum();
        gauss / self.scales.len() as f64 * inverse_volume
    }

    /// Beyond this angle from the ground truth the proposal's density is below 1e-9 of its
    /// uniform part's and is taken as 0 (seven of the largest scale).
    fn reach(&self) -> f64 {
        (7.0 * self.scales.iter().cloned().fold(0.0, f64::max)).min(std::f64::consts::PI)
    }

    /// The loss's offset of each of one image's `queries` (ground truth last), drawn with
    /// `self.count` local draws in `slots` (the Klein turns each local draw was also scored
    /// under: [`KLEIN`] in [`QueryMode::Klein`], the identity alone otherwise).
    ///
    /// Query `x`'s term of the normaliser is weighted by `1/D(x)`, `D(x) = U/π² + L·Σ_h g(θ(hx))`
    /// the expected number of queries per unit volume at `x`: `U` uniform queries (the ground
    /// truth counted among them, as IPDF's loss does), `L = count` draws from each turned
    /// proposal. The offset is `−ln(π² D(x)/Q)`: 0 for every query when all are uniform, so the
    /// loss is IPDF's then, and otherwise `−log softmax(f + offset)` of the ground truth is
    /// `−f(R_gt) + ln Σ_x e^{f(x)}/D(x)` up to the constant `ln(π² D(R_gt)/Q)`.
    pub fn offsets(&self, gt: &[f32; 9], queries: &[[f32; 9]], slots: &[[f64; 3]]) -> Vec<f32> {
        let q = queries.len();
        // The draws clamp their count the same way (groups before the ground truth, or
        // queries before it), so the weights describe what was drawn for any `count`.
        let count = self.count.min((q - 1) / slots.len());
        let uniform = (q - slots.len() * count) as f64 / PI2;
        let cos_reach = self.reach().cos();
        let g: [f64; 9] = gt.map(f64::from);
        queries
            .iter()
            .map(|x| {
                let x: [f64; 9] = x.map(f64::from);
                let near: f64 = slots
                    .iter()
                    .map(|h| {
                        // M = R_gtᵀ·diag(h)·x; its trace alone says whether x is within reach.
                        let m = |i: usize, j: usize| (0..3).map(|l| g[3 * l + i] * h[l] * x[3 * l + j]).sum::<f64>();
                        let cos = 0.5 * (m(0, 0) + m(1, 1) + m(2, 2) - 1.0);
                        if cos < cos_reach {
                            return 0.0;
                        }
                        let sin = 0.5
                            * ((m(2, 1) - m(1, 2)).powi(2) + (m(0, 2) - m(2, 0)).powi(2) + (m(1, 0) - m(0, 1)).powi(2))
                                .sqrt();
                        self.density(sin.atan2(cos))
                    })
                    .sum();
                let d = uniform + count as f64 * near;
                -(PI2 * d / q as f64).ln() as f32
            })
            .collect()
    }
}

const PI2: f64 = std::f64::consts::PI * std::f64::consts::PI;

/// One training step's queries ([`draw_queries`]).
#[derive(Debug, Clone)]
pub struct StepQueries {
    /// The rotations, image after image, each image's ground truth last.
    pub rotations: Vec<[f32; 9]>,
    /// The Klein groups each image's queries begin with ([`crate::Model::loss_klein`]).
    pub groups: usize,
    /// Each query's offset in the loss, image after image ([`LocalQueries::offsets`]); `None`
    /// when every query is uniform (the offsets would all be 0).
    pub offsets: Option<Vec<f32>>,
}

/// A step's queries for the images whose ground truths are `rotations`, as `cfg.query_mode`
/// and `cfg.local_queries` say (`grid` is the rotated grid of [`QueryMode::Grid`]).
pub fn draw_queries(
    cfg: &TrainConfig,
    step: u64,
    rotations: &[[f32; 9]],
    grid: Option<&[Rotation3<f64>]>,
) -> StepQueries {
    let q = grid.map_or(cfg.queries, <[_]>::len);
    let local = LocalQueries::from_config(cfg);
    let klein = cfg.query_mode == QueryMode::Klein;
    let mut queries = Vec::with_capacity(rotations.len() * q);
    let mut offsets = local.as_ref().map(|_| Vec::with_capacity(rotations.len() * q));
    for (b, gt) in rotations.iter().enumerate() {
        let image = if klein {
            make_klein_queries_local(cfg.seed, step, b, q, gt, local.as_ref())
        } else {
            make_queries_local(cfg.seed, step, b, q, gt, grid, local.as_ref())
        };
        if let (Some(local), Some(offsets)) = (&local, &mut offsets) {
            let slots: &[[f64; 3]] = if klein { &KLEIN } else { &KLEIN[..1] };
            offsets.extend(local.offsets(gt, &image, slots));
        }
        queries.extend(image);
    }
    let groups = if klein { klein_groups(q) } else { 0 };
    StepQueries { rotations: queries, groups, offsets }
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
    make_klein_queries_local(seed, step, b, q, gt, None)
}

/// [`make_klein_queries`] with the bases of the first `local.count` groups drawn near the
/// ground truth ([`LocalQueries::draw`]) instead; every other query is that of
/// [`make_klein_queries`], unchanged.
pub fn make_klein_queries_local(
    seed: u64,
    step: u64,
    b: usize,
    q: usize,
    gt: &[f32; 9],
    local: Option<&LocalQueries>,
) -> Vec<[f32; 9]> {
    let mut rng = ChaCha8Rng::seed_from_u64(query_seed(seed, step, b));
    let groups = klein_groups(q);
    let drawn: Vec<Rotation3<f64>> = (0..q - 3 * groups).map(|_| so3_grid::uniform_rotation(&mut rng)).collect();
    let r_gt = rotation_from_f32(gt);
    let t = drawn.last().expect("at least one query").inverse() * r_gt;
    let (count, mut near) = match local {
        Some(l) => (l.count.min(groups), Some(l.rng(seed, step, b))),
        None => (0, None),
    };
    let mut out = Vec::with_capacity(q);
    for (g, r) in drawn[..groups].iter().enumerate() {
        let base = match (local, near.as_mut()) {
            (Some(l), Some(rng)) if g < count => so3_grid::to_row_major_f32(&l.draw(rng, &r_gt)),
            _ => so3_grid::to_row_major_f32(&(r * t)),
        };
        out.extend(KLEIN.iter().map(|signs| klein_turn(&base, signs)));
    }
    out.extend(drawn[groups..].iter().map(|r| so3_grid::to_row_major_f32(&(r * t))));
    *out.last_mut().expect("non-empty") = *gt;
    out
}
