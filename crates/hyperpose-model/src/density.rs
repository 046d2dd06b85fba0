//! Fast CPU evaluation of a generated MLP over many rotations.
//!
//! For one image the hypernetwork's MLP is `logit(r) = w2 · relu(γ(r) W1 + b1) + b2`.
//! Over the 2.36 M rotations of the level-5 grid that is ≈ 87 GFLOP in the first layer; the
//! rows are processed in chunks on rayon threads, each chunk embedding its rotations,
//! multiplying `[c×E]·[E×H]` with the `gemm` crate (AVX-512 kernels through its `x86-v4`
//! feature, single-threaded per chunk) into a cache-resident buffer and
//! reducing bias + ReLU + dot with `w2` immediately, so the `[N×H]` hidden layer (2.4 GB at
//! L5) is never materialised and memory stays at a few MB per thread.
//!
//! On the Hopf grid with a positional encoding, `orbit_logits` (used by the model's grid
//! entry points) also uses the grid's sign symmetries: one shared set of products serves 8
//! rotations, an eighth of the first layer's FLOPs.

use rayon::prelude::*;

use crate::embedding::CpuEmbedding;
use hyperpose_kernels::grid_mlp::{
    epilogue, gemm_row_major, orbit_epilogue, RowLogits, HALF_TURN_MEMBERS, KLEIN_MEMBERS, ROW_SIGN_PATTERNS,
};

/// One image's generated MLP, copied to the CPU.
#[derive(Debug, Clone)]
pub struct CpuMlp {
    /// `[E×H]` row-major.
    pub w1: Vec<f32>,
    /// `[H]`.
    pub b1: Vec<f32>,
    /// `[H]`.
    pub w2: Vec<f32>,
    /// Output bias.
    pub b2: f32,
}

impl CpuMlp {
    /// Hidden width.
    pub fn hidden(&self) -> usize {
        self.b1.len()
    }

    /// Logits of already embedded rows `emb [c×E]` into `out [c]`, using `hid [c×H]` as
    /// scratch.
    pub fn logits_embedded(&self, emb: &[f32], hid: &mut [f32], out: &mut [f32]) {
        let c = out.len();
        let e = emb.len() / c.max(1);
        let h = self.hidden();
        self.gemm_into(emb, &mut hid[..c * h], e);
        epilogue(&hid[..c * h], &self.b1, &self.w2, self.b2, out);
    }

    /// `hid [c×H] = emb [c×e] · w1 [e×H]`.
    fn gemm_into(&self, emb: &[f32], hid: &mut [f32], e: usize) {
        let h = self.hidden();
        let c = emb.len() / e.max(1);
        assert!(self.w1.len() == e * h && hid.len() >= c * h, "gemm shapes");
        gemm_row_major(c, h, e, emb, e, &self.w1, hid);
    }
}

/// One image prepared for repeated density queries (the grid, the annotations, the 100
/// steps of a refinement): with the hypernetwork head on the CPU its generated MLP is copied
/// out of candle once, instead of regenerating it (a `[F × 18 752]` product) on every call.
/// Made by `Model::prepare`.
#[derive(Debug, Clone)]
pub struct PreparedImage {
    /// The image's feature vector `[1, F]` (for the generic path).
    pub(crate) features: candle_core::Tensor,
    /// Its generated MLP, when the fast CPU path applies.
    pub(crate) mlp: Option<CpuMlp>,
}

impl PreparedImage {
    /// The feature vector `[1, F]`.
    pub fn features(&self) -> &candle_core::Tensor {
        &self.features
    }

    /// The generated MLP on the CPU (hypernetwork head on the CPU only).
    pub fn mlp(&self) -> Option<&CpuMlp> {
        self.mlp.as_ref()
    }
}

/// Rows per chunk: the hidden buffer (256 × 256 floats) stays in L2.
const CHUNK: usize = 256;

/// Logits of `rotations` (row-major) under `mlp`, in parallel over chunks.
pub(crate) fn mlp_logits(mlp: &CpuMlp, embedding: &CpuEmbedding<'_>, rotations: &[[f32; 9]]) -> Vec<f32> {
    let e = embedding.dim();
    let h = mlp.hidden();
    let mut out = vec![0f32; rotations.len()];
    out.par_chunks_mut(CHUNK).zip(rotations.par_chunks(CHUNK)).for_each_init(
        || (vec![0f32; CHUNK * e], vec![0f32; CHUNK * h]),
        |(emb, hid), (o, rots)| {
            let c = rots.len();
            embedding.embed_chunk(rots, &mut emb[..c * e]);
            mlp.logits_embedded(&emb[..c * e], &mut hid[..c * h], o);
        },
    );
    out
}

/// `ln Σ exp(x)` computed stably in f64.
pub fn logsumexp(x: &[f32]) -> f64 {
    let max = x.par_iter().copied().reduce(|| f32::NEG_INFINITY, f32::max) as f64;
    if !max.is_finite() {
        return max;
    }
    // Fixed chunks summed in order: the same bits whatever rayon's work splitting (max is
    // exact in any order, a float sum is not).
    let partial: Vec<f64> = x.par_chunks(1 << 14).map(|c| c.iter().map(|&v| (v as f64 - max).exp()).sum()).collect();
    max + partial.iter().sum::<f64>().ln()
}

/// Matrix entries (row-major index) in the first column of a rotation.
const COL0: [usize; 3] = [0, 3, 6];
/// The other six entries.
const REST: [usize; 6] = [1, 2, 4, 5, 7, 8];

/// Logits of every rotation of `grid` under `mlp` with a positional encoding (`freqs`,
/// `sin_first` as in [`crate::embedding::sin_cos_fast`]'s users), in grid index order.
///
/// Uses the grid's sign symmetries ([`orbit_logits`]) when the grid has them, else
/// [`mlp_logits_grid_pixels`].
pub(crate) fn mlp_logits_grid(
    mlp: &CpuMlp,
    freqs: &[f32],
    sin_first: bool,
    grid: &so3_grid::HopfGrid,
    rotations: &[[f32; 9]],
) -> Vec<f32> {
    match GridOrbits::new(grid, rotations) {
        Some(orbits) => orbit_logits(mlp, freqs, sin_first, &orbits, rotations),
        None => mlp_logits_grid_pixels(mlp, freqs, sin_first, grid, rotations),
    }
}

/// Logits of every rotation of `grid` under `mlp` with a positional encoding, one sphere
/// pixel at a time.
///
/// Uses the grid's structure: `R = Rx(azimuth)·Rz(polar)·Rx(tilt)`, so `R e₀` — the matrix's
/// first column — does not depend on the tilt (`Rx(t) e₀ = e₀`). For one sphere pixel, all
/// `6·2^L` tilts share the 24 embedding features of those three entries; their contribution
/// `γ₀·W1₀` is folded into the hidden bias once per pixel, and the gemm runs over the other 48
/// features only: a third fewer FLOPs than [`mlp_logits`].
pub(crate) fn mlp_logits_grid_pixels(
    mlp: &CpuMlp,
    freqs: &[f32],
    sin_first: bool,
    grid: &so3_grid::HopfGrid,
    rotations: &[[f32; 9]],
) -> Vec<f32> {
    let h = mlp.hidden();
    let m = freqs.len();
    let (npix, ntilt) = (grid.num_pixels(), grid.num_tilts());
    // Split W1's rows: the first-column features (24) and the rest (48), in the order in
    // which the per-pixel and per-row code below produces them.
    let (mut d0, mut d1) = (Vec::new(), Vec::new());
    for j in 0..m {
        for half in [0, 9] {
            d0.extend(COL0.iter().map(|&i| 18 * j + half + i));
            d1.extend(REST.iter().map(|&i| 18 * j + half + i));
        }
    }
    let rows_of =
        |idx: &[usize]| -> Vec<f32> { idx.iter().flat_map(|&d| mlp.w1[d * h..(d + 1) * h].iter().copied()).collect() };
    let (w1_0, w1_1) = (rows_of(&d0), rows_of(&d1));
    let rest_mlp = CpuMlp { w1: w1_1, b1: vec![0.0; h], w2: mlp.w2.clone(), b2: mlp.b2 };
    let e1 = d1.len();
    let mut by_pixel = vec![0f32; npix * ntilt];
    let ctx = PixelCtx { freqs, sin_first, b1: &mlp.b1, w1_0: &w1_0, rest: &rest_mlp, rotations, npix };
    by_pixel.par_chunks_mut(ntilt).enumerate().for_each_init(
        || PixelBufs {
            vals: vec![0f32; ntilt * 6],
            sin: vec![0f32; ntilt * 6],
            cos: vec![0f32; ntilt * 6],
            emb: vec![0f32; ntilt * e1],
            hid: vec![0f32; ntilt * h],
            bias: vec![0f32; h],
        },
        |bufs, (p, out)| ctx.pixel(p, bufs, out),
    );
    // Pixel-major → grid order (index = tilt·npix + pixel).
    let mut out = vec![0f32; npix * ntilt];
    out.par_chunks_mut(npix).enumerate().for_each(|(t, o)| {
        for (p, v) in o.iter_mut().enumerate() {
            *v = by_pixel[p * ntilt + t];
        }
    });
    out
}

struct PixelCtx<'a> {
    freqs: &'a [f32],
    sin_first: bool,
    b1: &'a [f32],
    w1_0: &'a [f32],
    rest: &'a CpuMlp,
    rotations: &'a [[f32; 9]],
    npix: usize,
}

struct PixelBufs {
    vals: Vec<f32>,
    sin: Vec<f32>,
    cos: Vec<f32>,
    emb: Vec<f32>,
    hid: Vec<f32>,
    bias: Vec<f32>,
}

impl PixelCtx<'_> {
    hyperpose_kernels::simd_versions! {
        /// [`PixelCtx::pixel_generic`], on AVX2 and FMA where the CPU has them.
        fn pixel(&self, p: usize, bufs: &mut PixelBufs, out: &mut [f32])
            = <PixelCtx<'_>>::pixel_generic for ["avx2,fma" if hyperpose_kernels::simd::avx2_fma]
    }

    /// All tilts of sphere pixel `p`: `out[t]` = logit of grid index `t·npix + p`.
    #[inline(always)]
    fn pixel_generic(&self, p: usize, bufs: &mut PixelBufs, out: &mut [f32]) {
        let h = self.b1.len();
        let ntilt = out.len();
        let e1 = 12 * self.freqs.len();
        // The first column's features (from tilt 0) folded into the hidden bias.
        let r0 = &self.rotations[p];
        bufs.bias.copy_from_slice(self.b1);
        let mut k = 0;
        for &f in self.freqs {
            let sc = COL0.map(|i| crate::embedding::sin_cos_fast(f * r0[i]));
            let (first, second) =
                if self.sin_first { (sc.map(|v| v.0), sc.map(|v| v.1)) } else { (sc.map(|v| v.1), sc.map(|v| v.0)) };
            for v in first.into_iter().chain(second) {
                let w = &self.w1_0[k * h..(k + 1) * h];
                bufs.bias.iter_mut().zip(w).for_each(|(b, w)| *b += v * w);
                k += 1;
            }
        }
        // The other six entries of every tilt, gathered into one flat array so that the
        // sin/cos loop vectorises.
        for t in 0..ntilt {
            let r = &self.rotations[t * self.npix + p];
            for (a, &i) in REST.iter().enumerate() {
                bufs.vals[t * 6 + a] = r[i];
            }
        }
        for (j, &f) in self.freqs.iter().enumerate() {
            for ((x, s), c) in bufs.vals.iter().zip(&mut bufs.sin).zip(&mut bufs.cos) {
                (*s, *c) = crate::embedding::sin_cos_fast(f * x);
            }
            let (a, b) = if self.sin_first { (&bufs.sin, &bufs.cos) } else { (&bufs.cos, &bufs.sin) };
            for (t, row) in bufs.emb.chunks_exact_mut(e1).enumerate() {
                row[12 * j..12 * j + 6].copy_from_slice(&a[6 * t..6 * t + 6]);
                row[12 * j + 6..12 * j + 12].copy_from_slice(&b[6 * t..6 * t + 6]);
            }
        }
        self.rest.gemm_into(&bufs.emb, &mut bufs.hid, e1);
        epilogue(&bufs.hid, &bufs.bias, &self.rest.w2, self.rest.b2, out);
    }
}

/// Seconds of the per-pixel grid kernel and of the sign-orbit kernel (interleaved runs, so
/// that both see the same machine load) for one random 72→256→1 MLP with the paper's
/// positional encoding on the grid of `level`, turned on the left by `turn` radians about the
/// camera axis (as a turned view's grid is; orbits of two unless the turn is a multiple of
/// 90°); grid rotations are made outside the timing.
/// For `cargo bench -p hyperpose-train --bench step_and_density` (`HYPERPOSE_BENCH=density-kernels`).
pub fn compare_grid_kernels(level: u32, runs: usize, turn: f64) -> Result<[Vec<f64>; 2], so3_grid::GridError> {
    use rand::{Rng, SeedableRng};
    let grid = so3_grid::HopfGrid::new(level)?;
    let rot: Vec<[f32; 9]> =
        grid.rotations_row_major_f32().iter().map(|r| hyperpose_data::augment::roll_label(r, turn)).collect();
    let freqs: Vec<f32> = (0..4).map(|j| std::f32::consts::PI * 2f32.powf(j as f32 / 4.0)).collect();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let mut v = |n: usize, s: f32| -> Vec<f32> { (0..n).map(|_| rng.random_range(-s..s)).collect() };
    let mlp = CpuMlp { w1: v(72 * 256, 0.2), b1: v(256, 0.5), w2: v(256, 0.1), b2: 0.0 };
    let mut times = [Vec::new(), Vec::new()];
    for _ in 0..runs.max(1) {
        let s = std::time::Instant::now();
        std::hint::black_box(mlp_logits_grid_pixels(&mlp, &freqs, false, &grid, &rot));
        times[0].push(s.elapsed().as_secs_f64());
        let s = std::time::Instant::now();
        std::hint::black_box(mlp_logits_grid(&mlp, &freqs, false, &grid, &rot));
        times[1].push(s.elapsed().as_secs_f64());
    }
    Ok(times)
}

/// Tolerance on rotation entries when matching grid rotations (f32 rounding is ≈ 1e-7).
const MATCH_TOL: f32 = 1e-5;

/// Sphere pixels related by row signs ([`ROW_SIGN_PATTERNS`]): four on the Hopf grid, whose
/// left multiplications by the identity, `diag(1, −1, −1) = Rx(π)` (azimuth + π) and
/// `diag(−1, 1, −1)`, `diag(−1, −1, 1)` (the reflections of the polar angle `θ → π − θ`, with
/// the azimuth negated, combined with half a turn of tilt) map it onto itself; two on a grid
/// turned on the left about the camera axis, which keeps only `diag(−1, −1, 1) = Rz(π)`.
#[derive(Debug, Clone, Copy)]
struct Orbit {
    /// The pixel whose rotations are embedded.
    rep: u32,
    /// `pixels[n]`: the pixel whose rotations are `ROW_SIGN_PATTERNS[members[n]] · R(rep, ·)`
    /// (the first [`GridOrbits::members`]' length of them are used).
    pixels: [u32; 4],
    /// Whether member `g`'s tilt `k` matches the representative's tilt `k + ntilt/2`, i.e.
    /// its last two columns carry an extra sign: `R(pixels[g], k) = S_g R(rep, k) diag(1, −1, −1)`.
    half: [bool; 4],
}

/// The grid's pixels grouped into sign orbits, see [`orbit_logits`].
#[derive(Debug)]
pub(crate) struct GridOrbits {
    npix: usize,
    ntilt: usize,
    /// The orbits' members, as indices into [`ROW_SIGN_PATTERNS`]: [`KLEIN_MEMBERS`] on the
    /// Hopf grid, [`HALF_TURN_MEMBERS`] on a grid turned about the camera axis.
    members: &'static [usize],
    orbits: Vec<Orbit>,
}

impl GridOrbits {
    /// Groups the pixels of `grid` (whose rotations, in index order, are `rotations`) into
    /// orbits of four, or of two where the rotations are the grid's turned on the left about
    /// the z axis, or `None` if the rotations have neither symmetry (then the caller uses the
    /// per-pixel kernel).
    pub(crate) fn new(grid: &so3_grid::HopfGrid, rotations: &[[f32; 9]]) -> Option<GridOrbits> {
        Self::with_members(grid, rotations, &KLEIN_MEMBERS)
            .or_else(|| Self::with_members(grid, rotations, &HALF_TURN_MEMBERS))
    }

    /// Orbits whose members' rows carry the sign patterns `members` against the representative's.
    fn with_members(
        grid: &so3_grid::HopfGrid,
        rotations: &[[f32; 9]],
        members: &'static [usize],
    ) -> Option<GridOrbits> {
        let (npix, ntilt) = (grid.num_pixels(), grid.num_tilts());
        if ntilt % 2 != 0 || rotations.len() != npix * ntilt {
            return None;
        }
        let h = ntilt / 2;
        let col0 = |p: usize| COL0.map(|i| rotations[p][i]);
        let rest = |idx: usize| REST.map(|i| rotations[idx][i]);
        // Pixel centres are ≥ 0.016 apart up to level 6, far more than a bin of 1/4096: a bin
        // holds at most one pixel, and a rounding that crosses a bin edge is caught by the
        // neighbour search.
        const BINS: f32 = 4096.0;
        let key = |c: [f32; 3]| c.map(|v| (v * BINS).round() as i32);
        let mut map = std::collections::HashMap::with_capacity(npix);
        for p in 0..npix {
            if map.insert(key(col0(p)), p).is_some() {
                return None;
            }
        }
        let find = |c: [f32; 3]| -> Option<usize> {
            let close = |q: usize| col0(q).iter().zip(&c).all(|(a, b)| (a - b).abs() < MATCH_TOL);
            let k = key(c);
            if let Some(&q) = map.get(&k).filter(|&&q| close(q)) {
                return Some(q);
            }
            for d in 0..27 {
                let n = [k[0] + d % 3 - 1, k[1] + (d / 3) % 3 - 1, k[2] + d / 9 - 1];
                if let Some(&q) = map.get(&n).filter(|&&q| close(q)) {
                    return Some(q);
                }
            }
            None
        };
        let checked_tilts = [0, 1, h - 1, h, ntilt - 1];
        let mut assigned = vec![false; npix];
        let mut orbits = Vec::with_capacity(npix / members.len() + 1);
        for p in 0..npix {
            if assigned[p] {
                continue;
            }
            let c = col0(p);
            let mut orbit = Orbit { rep: p as u32, pixels: [0; 4], half: [false; 4] };
            for (g, s) in members.iter().map(|&m| &ROW_SIGN_PATTERNS[m]).enumerate() {
                let q = find([s[0] * c[0], s[1] * c[1], s[2] * c[2]])?;
                let matches = |sign: f32| {
                    checked_tilts.iter().all(|&k| {
                        let (a, b) = (rest(k * npix + p), rest(k * npix + q));
                        (0..6).all(|e| (b[e] - sign * s[e / 2] * a[e]).abs() < MATCH_TOL)
                    })
                };
                orbit.half[g] = if matches(1.0) {
                    false
                } else if matches(-1.0) {
                    true
                } else {
                    return None;
                };
                orbit.pixels[g] = q as u32;
            }
            // Orbits must partition the pixels (parallel tasks write disjoint outputs).
            for g in 0..members.len() {
                let q = orbit.pixels[g] as usize;
                if assigned[q] && !orbit.pixels[..g].contains(&orbit.pixels[g]) {
                    return None;
                }
                assigned[q] = true;
            }
            orbits.push(orbit);
        }
        Some(GridOrbits { npix, ntilt, members, orbits })
    }
}

/// A raw output pointer shared by tasks that write disjoint indices.
#[derive(Clone, Copy)]
struct SharedOut(*mut f32);
// SAFETY: only used by `orbit_logits`, whose tasks write pairwise distinct indices.
unsafe impl Send for SharedOut {}
// SAFETY: as above.
unsafe impl Sync for SharedOut {}

impl SharedOut {
    /// # Safety
    /// `i` must be in bounds and written by no other thread.
    unsafe fn write(&self, i: usize, v: f32) {
        // SAFETY: guaranteed by the caller.
        unsafe { *self.0.add(i) = v }
    }
}

/// Logits of every grid rotation with a positional encoding, using the grid's sign
/// symmetries: an eighth of the first layer's FLOPs of [`mlp_logits`].
///
/// The last two columns of `R(pixel, tilt)` change sign under half a turn of tilt
/// (`Rx(t + π) = Rx(t)·diag(1, −1, −1)`), and whole rows change sign between the four pixels
/// of an orbit (`ROW_SIGN_PATTERNS`). Cosine features are even, so for the representative's first
/// `ntilt/2` tilts the pre-activations of all 8 related rotations are
/// `b1 + γ₀W₀ + C·W_c ± S₀W₀' ± S₁W₁' ± S₂W₂'` — the cosine features `C` (24) and the sine
/// features of the rows 0, 1, 2 of the last two columns (8 each) are shared, only the signs
/// and the first-column bias `γ₀W₀` (computed exactly per pixel) differ. So the four
/// products run once, as `[ntilt/2 × K]·[K × H]` gemms, for 8 outputs each. On a grid turned
/// about the camera axis, whose orbits have two members (`Rz(π)` alone), for 4 outputs each.
fn orbit_logits(mlp: &CpuMlp, freqs: &[f32], sin_first: bool, orbits: &GridOrbits, rotations: &[[f32; 9]]) -> Vec<f32> {
    let hd = mlp.hidden();
    let m = freqs.len();
    let (npix, ntilt) = (orbits.npix, orbits.ntilt);
    let half = ntilt / 2;
    let (cos_off, sin_off) = if sin_first { (9, 0) } else { (0, 9) };
    // Feature order per representative row: cosines of the six last-column entries per
    // frequency, then the sines of row 0's two entries per frequency, then row 1's, row 2's.
    let mut idx = Vec::with_capacity(12 * m);
    for j in 0..m {
        idx.extend(REST.iter().map(|&i| 18 * j + cos_off + i));
    }
    for row in 0..3 {
        for j in 0..m {
            idx.extend(REST[2 * row..2 * row + 2].iter().map(|&i| 18 * j + sin_off + i));
        }
    }
    let mut idx0 = Vec::with_capacity(6 * m);
    for j in 0..m {
        for &i in &COL0 {
            idx0.extend([18 * j + cos_off + i, 18 * j + sin_off + i]);
        }
    }
    let rows_of = |idx: &[usize]| -> Vec<f32> {
        idx.iter().flat_map(|&d| mlp.w1[d * hd..(d + 1) * hd].iter().copied()).collect()
    };
    let (w_rest, w_col0) = (rows_of(&idx), rows_of(&idx0));
    let e = 12 * m;
    let pairs = orbits.members == HALF_TURN_MEMBERS;
    let ctx = OrbitCtx {
        freqs,
        b1: &mlp.b1,
        w2: &mlp.w2,
        b2: mlp.b2,
        w_rest: &w_rest,
        w_col0: &w_col0,
        rotations,
        npix,
        pairs,
    };
    let mut out = vec![0f32; npix * ntilt];
    let ptr = SharedOut(out.as_mut_ptr());
    orbits.orbits.par_iter().for_each_init(
        || OrbitBufs {
            vals: vec![0f32; half * 6],
            sin: vec![0f32; half * 6],
            cos: vec![0f32; half * 6],
            feat: vec![0f32; half * e],
            prods: vec![0f32; 4 * half * hd],
            bias: vec![0f32; orbits.members.len() * hd],
            sums: vec![[[0f32; 2]; 4]; half],
        },
        |bufs, orbit| {
            ctx.orbit(orbit, bufs);
            for (k, s) in bufs.sums.iter().enumerate() {
                for (g, pair) in s.iter().enumerate().take(orbits.members.len()) {
                    for (neg, &v) in pair.iter().enumerate() {
                        let tilt = k + half * (neg ^ orbit.half[g] as usize);
                        let i = tilt * npix + orbit.pixels[g] as usize;
                        // SAFETY: `i < npix·ntilt = out.len()`; orbits partition the pixels
                        // (checked in `GridOrbits::new`), so no other task writes index `i`.
                        unsafe { ptr.write(i, v) };
                    }
                }
            }
        },
    );
    out
}

struct OrbitCtx<'a> {
    freqs: &'a [f32],
    b1: &'a [f32],
    w2: &'a [f32],
    b2: f32,
    w_rest: &'a [f32],
    w_col0: &'a [f32],
    rotations: &'a [[f32; 9]],
    npix: usize,
    /// Whether the orbits are [`HALF_TURN_MEMBERS`]' pairs (else [`KLEIN_MEMBERS`]' fours).
    pairs: bool,
}

struct OrbitBufs {
    vals: Vec<f32>,
    sin: Vec<f32>,
    cos: Vec<f32>,
    feat: Vec<f32>,
    prods: Vec<f32>,
    bias: Vec<f32>,
    /// Per representative row, two logits per member (only the first `members` are set).
    sums: Vec<RowLogits<4>>,
}

impl OrbitCtx<'_> {
    hyperpose_kernels::simd_versions! {
        /// Logits for the representative's tilts `0..ntilt/2` into `bufs.sums`.
        fn orbit(&self, orbit: &Orbit, bufs: &mut OrbitBufs)
            = <OrbitCtx<'_>>::orbit_generic for ["avx2,fma" if hyperpose_kernels::simd::avx2_fma]
    }

    #[inline(always)]
    fn orbit_generic(&self, orbit: &Orbit, bufs: &mut OrbitBufs) {
        let hd = self.b1.len();
        let m = self.freqs.len();
        let e = 12 * m;
        let half = bufs.vals.len() / 6;
        let p = orbit.rep as usize;
        // Each member's exact first-column bias.
        for (g, bias) in bufs.bias.chunks_exact_mut(hd).enumerate() {
            let r = &self.rotations[orbit.pixels[g] as usize];
            bias.copy_from_slice(self.b1);
            let mut k = 0;
            for &f in self.freqs {
                for &i in &COL0 {
                    let (s, c) = crate::embedding::sin_cos_fast(f * r[i]);
                    let wc = &self.w_col0[k * hd..(k + 1) * hd];
                    let ws = &self.w_col0[(k + 1) * hd..(k + 2) * hd];
                    for ((b, wc), ws) in bias.iter_mut().zip(wc).zip(ws) {
                        *b += c * wc + s * ws;
                    }
                    k += 2;
                }
            }
        }
        // The representative's last-column features.
        for t in 0..half {
            let r = &self.rotations[t * self.npix + p];
            for (a, &i) in REST.iter().enumerate() {
                bufs.vals[t * 6 + a] = r[i];
            }
        }
        for (j, &f) in self.freqs.iter().enumerate() {
            for ((x, s), c) in bufs.vals.iter().zip(&mut bufs.sin).zip(&mut bufs.cos) {
                (*s, *c) = crate::embedding::sin_cos_fast(f * x);
            }
            for (t, row) in bufs.feat.chunks_exact_mut(e).enumerate() {
                row[6 * j..6 * j + 6].copy_from_slice(&bufs.cos[6 * t..6 * t + 6]);
                for r in 0..3 {
                    let at = 6 * m + 2 * m * r + 2 * j;
                    row[at..at + 2].copy_from_slice(&bufs.sin[6 * t + 2 * r..6 * t + 2 * r + 2]);
                }
            }
        }
        // The four shared products: cosines (6m features) and each row's sines (2m).
        let groups = [(0, 6 * m), (6 * m, 2 * m), (8 * m, 2 * m), (10 * m, 2 * m)];
        for (g, &(start, k)) in groups.iter().enumerate() {
            gemm_row_major(
                half,
                hd,
                k,
                &bufs.feat[start..],
                e,
                &self.w_rest[start * hd..(start + k) * hd],
                &mut bufs.prods[g * half * hd..(g + 1) * half * hd],
            );
        }
        let (pc, rest) = bufs.prods.split_at(half * hd);
        let (p0, rest) = rest.split_at(half * hd);
        let (p1, p2) = rest.split_at(half * hd);
        for (t, sums) in bufs.sums.iter_mut().enumerate() {
            let r = t * hd..(t + 1) * hd;
            let prods = [&pc[r.clone()], &p0[r.clone()], &p1[r.clone()], &p2[r]];
            *sums = if self.pairs {
                let [a, b] = orbit_epilogue(prods, &bufs.bias, self.w2, self.b2, HALF_TURN_MEMBERS);
                [a, b, [0.0; 2], [0.0; 2]]
            } else {
                orbit_epilogue(prods, &bufs.bias, self.w2, self.b2, KLEIN_MEMBERS)
            };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn random_mlp(e: usize, h: usize, seed: u64) -> CpuMlp {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut v = |n: usize, s: f32| -> Vec<f32> { (0..n).map(|_| rng.random_range(-s..s)).collect() };
        CpuMlp { w1: v(e * h, 0.5), b1: v(h, 0.5), w2: v(h, 1.0), b2: 0.3 }
    }

    #[test]
    fn grid_orbits_partition_the_pixels_into_fours() {
        for level in 0..=4 {
            let grid = so3_grid::HopfGrid::new(level).unwrap();
            let rot = grid.rotations_row_major_f32();
            let o = GridOrbits::new(&grid, &rot).expect("the Hopf grid has the sign symmetries");
            let mut seen = vec![0u32; grid.num_pixels()];
            for orbit in &o.orbits {
                let mut px = orbit.pixels.to_vec();
                px.sort_unstable();
                px.dedup();
                px.iter().for_each(|&p| seen[p as usize] += 1);
                if level > 0 {
                    assert_eq!(px.len(), 4, "level {level}: orbit {orbit:?}");
                }
            }
            assert!(seen.iter().all(|&c| c == 1), "level {level}: pixels not partitioned");
        }
    }

    #[test]
    fn grid_orbits_reject_rotations_without_the_symmetry() {
        let grid = so3_grid::HopfGrid::new(1).unwrap();
        let mut rot = grid.rotations_row_major_f32();
        // Perturb one rotation of a tilt the check looks at.
        rot[grid.num_pixels() + 5][1] += 0.01;
        assert!(GridOrbits::new(&grid, &rot).is_none());
        assert!(GridOrbits::new(&grid, &rot[1..]).is_none());
    }

    /// The grid's rotations turned on the left by `angle` about the z axis (the camera axis).
    fn turned_grid(rot: &[[f32; 9]], angle: f64) -> Vec<[f32; 9]> {
        rot.iter().map(|r| hyperpose_data::augment::roll_label(r, angle)).collect()
    }

    #[test]
    fn a_turned_grid_keeps_its_half_turn_orbits_in_pairs() {
        for level in 1..=3 {
            let grid = so3_grid::HopfGrid::new(level).unwrap();
            let rot = turned_grid(&grid.rotations_row_major_f32(), 0.37);
            let o = GridOrbits::new(&grid, &rot).expect("a turned grid keeps Rz(π)'s orbits");
            assert_eq!(o.members, HALF_TURN_MEMBERS, "level {level}: only Rz(π) commutes with the turn");
            let mut seen = vec![0u32; grid.num_pixels()];
            for orbit in &o.orbits {
                assert_ne!(orbit.pixels[0], orbit.pixels[1], "level {level}: {orbit:?}");
                orbit.pixels[..2].iter().for_each(|&p| seen[p as usize] += 1);
            }
            assert!(seen.iter().all(|&c| c == 1), "level {level}: pixels not partitioned");
        }
        // The Hopf grid itself keeps its orbits of four.
        let grid = so3_grid::HopfGrid::new(2).unwrap();
        assert_eq!(GridOrbits::new(&grid, &grid.rotations_row_major_f32()).unwrap().members, KLEIN_MEMBERS);
    }

    #[test]
    fn orbit_kernel_matches_the_plain_kernels() {
        for (level, freqs, sin_first, h) in [
            (0, vec![1.0f32, 2.0], false, 16),
            (1, vec![3.1, 5.3, 0.7], true, 21),
            (3, vec![1.0, 2.0, 4.0, 8.0], false, 40),
        ] {
            let grid = so3_grid::HopfGrid::new(level).unwrap();
            let mlp = random_mlp(18 * freqs.len(), h, level as u64);
            let emb = crate::embedding::CpuEmbedding::Positional { freqs: freqs.clone(), sin_first };
            // The grid, and the grid turned about the camera axis (orbits of two).
            for turn in [0.0, -0.9] {
                let rot = turned_grid(&grid.rotations_row_major_f32(), turn);
                let plain = mlp_logits(&mlp, &emb, &rot);
                let pixels = mlp_logits_grid_pixels(&mlp, &freqs, sin_first, &grid, &rot);
                let orbits = GridOrbits::new(&grid, &rot).unwrap();
                let fast = orbit_logits(&mlp, &freqs, sin_first, &orbits, &rot);
                let (lo, hi) = plain.iter().fold((f32::MAX, f32::MIN), |(l, h), &v| (l.min(v), h.max(v)));
                assert!(hi - lo > 0.1, "level {level}: logits nearly constant, the comparison would be vacuous");
                for i in 0..plain.len() {
                    let tol = 1e-4 * (1.0 + plain[i].abs());
                    let at = format!("level {level}, turn {turn}, index {i}");
                    assert!((fast[i] - plain[i]).abs() < tol, "{at}: {} vs {}", fast[i], plain[i]);
                    assert!((pixels[i] - plain[i]).abs() < tol, "{at}: {} vs {}", pixels[i], plain[i]);
                }
            }
        }
    }
}
