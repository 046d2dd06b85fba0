//! The generated MLP on queries drawn in Klein groups: `h·R` for the four rotations
//! `h ∈ {I, diag(1,−1,−1), diag(−1,1,−1), diag(−1,−1,1)}`.
//!
//! `h·R` is `R` with two of its rows negated. A positional encoding's cosines are even, so
//! they are the same for the four queries, and its sines are odd, so each row's sines change
//! sign with that row. Splitting the first layer's product `x W1` by the features' class
//! (the cosines, the sines of row 0, of row 1, of row 2) gives four partial products
//! `P_c = x_c W1_c` per group, one per class and each over a quarter of the features, and the
//! four queries' pre-activations are their signed sums `P_0 + h_0 P_1 + h_1 P_2 + h_2 P_3`.
//! The first layer costs a quarter of its multiply-adds; bias, ReLU and the dot with `w2` stay
//! per query ([`super::mlp`]'s epilogue).
//!
//! The backward splits the same way: with `a_k = g_k M_k` (the logit's gradient times the ReLU
//! mask of the group's query `k`), the weight gradient's rows of class `c` are
//! `x_cᵀ (Σ_k s_ck a_k)` over the groups, `s_ck` the sign of class `c` under `h_k`: one product
//! per class over a quarter of the features, against [`super::mlp`]'s product over all of them
//! per query. The values equal [`super::mlp::generated_mlp_logits`] on the four queries
//! embedded one by one, up to rounding (`tests/ops_head.rs`).
//!
//! In f32 on a CPU with AVX2 and FMA (and H a multiple of 16) both passes run in registers
//! block by block of 16 hidden units instead of through `gemm` and written-out products:
//! the products have only 12 to 36 terms, too few for `gemm`'s packing to pay
//! (docs/performance.md, "The Klein head in registers").

use std::sync::Mutex;

use candle_core::{Result as CResult, Tensor, WithDType};
use rayon::prelude::*;

use super::gemm;
use super::mlp::{epilogue, gradients_from_a};
use super::storage::with_slice;

/// Queries per Klein group.
pub const GROUP: usize = 4;

/// The diagonals of the group's rotations, in the order of a group's queries: query `k` of a
/// group is `diag(KLEIN[k])·R`.
pub const KLEIN: [[f64; 3]; GROUP] = [[1.0, 1.0, 1.0], [1.0, -1.0, -1.0], [-1.0, 1.0, -1.0], [-1.0, -1.0, 1.0]];

/// `diag(signs)·r` for a row-major rotation `r`: its rows scaled by `signs` (one of [`KLEIN`]),
/// exact in f32, so the turned rotations of a group are exactly one group.
#[inline]
pub fn klein_turn(r: &[f32; 9], signs: &[f64; 3]) -> [f32; 9] {
    std::array::from_fn(|i| r[i] * signs[i / 3] as f32)
}

/// Groups per chunk: the four `[C×H]` partial products (4 × 64 × 512 f32, 512 KB) stay in
/// a 512 KB L2 or little beyond it; 32 groups re-packed the 512-wide operand of each small
/// product too often (docs/performance.md, "Klein-group queries").
const GROUPS_PER_CHUNK: usize = 64;

/// A feature's class under the Klein group: even (the same for the four queries), or odd in
/// one row of the rotation (its sign follows that row's).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FeatureClass {
    /// Unchanged when rows change sign (a cosine).
    Even,
    /// Negated with row 0, 1 or 2 of the rotation (a sine of that row's entries).
    OddInRow(u8),
}

impl FeatureClass {
    fn index(self) -> usize {
        match self {
            FeatureClass::Even => 0,
            FeatureClass::OddInRow(r) => 1 + r as usize,
        }
    }
}

/// Logits `[B, 4G]` of the generated MLPs `w1 [B, E, H]`, `rest = [b1 | w2 | b2]`
/// (`[B, 2H+1]`) on the Klein groups of the embedded rotations `emb [B, G, E]`: logit
/// `4g + k` is the query `diag(KLEIN[k])·R_g`, where `emb[b, g]` embeds `R_g` and `classes`
/// says how each of the `E` features changes under the group. f32 or f64 on the CPU;
/// gradients flow to `w1` and `rest` (the embedding is a constant).
pub fn klein_mlp_logits(w1: &Tensor, rest: &Tensor, emb: &Tensor, classes: &[FeatureClass]) -> CResult<Tensor> {
    let (b, e, h) = w1.dims3()?;
    let (rb, rn) = rest.dims2()?;
    let (eb, g, ee) = emb.dims3()?;
    if rb != b || rn != 2 * h + 1 || eb != b || ee != e || g == 0 || classes.len() != e {
        candle_core::bail!(
            "Klein generated MLP: shapes w1 {:?}, rest {:?}, emb {:?} and {} feature classes do not fit [B,E,H], [B,2H+1], [B,G,E], E",
            w1.dims(),
            rest.dims(),
            emb.dims(),
            classes.len()
        );
    }
    if emb.track_op() {
        candle_core::bail!(
            "Klein generated MLP: the embedding must be a constant (a learned one has no Klein classes)"
        );
    }
    if let Some(r) = classes.iter().find_map(|c| match c {
        FeatureClass::OddInRow(r) if *r > 2 => Some(*r),
        _ => None,
    }) {
        candle_core::bail!("Klein generated MLP: a rotation has rows 0 to 2, not {r}");
    }
    // Columns ordered by class, so that each class is one contiguous block of features.
    let mut perm: Vec<usize> = (0..e).collect();
    perm.sort_by_key(|&i| classes[i].index());
    let mut offsets = [0usize; 5];
    for c in classes {
        offsets[c.index() + 1] += 1;
    }
    for i in 0..4 {
        offsets[i + 1] += offsets[i];
    }
    let (w1, rest, emb) = (w1.contiguous()?, rest.contiguous()?, emb.contiguous()?);
    w1.apply_op3(&rest, &emb, KleinMlpOp { b, g, e, h, perm, offsets, mask: Mutex::new(None) })
}

/// The op: sizes, the class order of the features and the ReLU mask the forward leaves for
/// the backward.
struct KleinMlpOp {
    b: usize,
    g: usize,
    e: usize,
    h: usize,
    /// Feature `perm[i]` is the `i`-th in class order.
    perm: Vec<usize>,
    /// Class `c`'s features are `offsets[c]..offsets[c + 1]` in class order.
    offsets: [usize; 5],
    /// `[B, 4G, H]` bytes, 1 where the hidden pre-activation is positive.
    mask: Mutex<Option<Vec<u8>>>,
}

impl KleinMlpOp {
    /// One image's `w1` rows in class order.
    fn w1_in_class_order<T: WithDType>(&self, w1: &[T]) -> Vec<T> {
        let h = self.h;
        let mut out = Vec::with_capacity(self.e * h);
        for &i in &self.perm {
            out.extend_from_slice(&w1[i * h..(i + 1) * h]);
        }
        out
    }

    /// The embedded rows `emb [n×E]` with their features in class order, into `xp`.
    fn emb_in_class_order<T: WithDType>(&self, emb: &[T], xp: &mut [T]) {
        let e = self.e;
        for (dst, src) in xp.chunks_exact_mut(e).zip(emb.chunks_exact(e)) {
            for (d, &i) in dst.iter_mut().zip(&self.perm) {
                *d = src[i];
            }
        }
    }

    fn forward<T: WithDType>(&self, w1: &[T], rest: &[T], emb: &[T]) -> Vec<T> {
        let (g, e, h) = (self.g, self.e, self.h);
        let zero = T::from_f64(0.0);
        let q = GROUP * g;
        let mut out = vec![zero; self.b * q];
        let mut mask = vec![0u8; self.b * q * h];
        let qc = GROUP * GROUPS_PER_CHUNK;
        let fused = fused_path::<T>(h);
        out.par_chunks_mut(q).zip(mask.par_chunks_mut(q * h)).enumerate().for_each(|(b, (o, m))| {
            let w1p = self.w1_in_class_order(&w1[b * e * h..(b + 1) * e * h]);
            // The fused kernel reads W1 by blocks of hidden units: contiguous panels, as rows
            // H apart would fall into a few cache sets.
            #[cfg(target_arch = "x86_64")]
            let w1p = if fused { panels(&w1p, e, h) } else { w1p };
            let r = &rest[b * (2 * h + 1)..(b + 1) * (2 * h + 1)];
            let (b1, w2, b2) = (&r[..h], &r[h..2 * h], r[2 * h]);
            let emb = &emb[b * g * e..(b + 1) * g * e];
            // Scratch per rayon job, zeroed for each: the fused kernel needs only its dot sums
            // (8 KB), not the gemm path's 512 KB of products.
            let (parts_len, pre_len) =
                if fused { (GROUP * GROUPS_PER_CHUNK * 8, 0) } else { (GROUP * GROUPS_PER_CHUNK * h, GROUP * h) };
            o.par_chunks_mut(qc).zip(m.par_chunks_mut(qc * h)).enumerate().for_each_init(
                || (vec![zero; GROUPS_PER_CHUNK * e], vec![zero; parts_len], vec![zero; pre_len]),
                |(xp, parts, pre), (c, (o, m))| {
                    let n = o.len() / GROUP;
                    let g0 = c * GROUPS_PER_CHUNK;
                    self.emb_in_class_order(&emb[g0 * e..(g0 + n) * e], &mut xp[..n * e]);
                    #[cfg(target_arch = "x86_64")]
                    if fused {
                        // SAFETY: `fused` holds only where the CPU has AVX2 and FMA and H is a
                        // multiple of FUSED_BLOCK; the shapes are checked inside.
                        unsafe {
                            forward_chunk_avx2(
                                as_f32(&xp[..n * e]),
                                &self.offsets,
                                as_f32(&w1p),
                                [as_f32(b1), as_f32(w2)],
                                as_f32(std::slice::from_ref(&b2))[0],
                                as_f32_mut(o),
                                m,
                                as_f32_mut(&mut parts[..GROUP * n * 8]),
                            );
                        }
                        return;
                    }
                    let stride = GROUPS_PER_CHUNK * h;
                    for class in 0..GROUP {
                        let (lo, hi) = (self.offsets[class], self.offsets[class + 1]);
                        let part = &mut parts[class * stride..class * stride + n * h];
                        if lo == hi {
                            part.fill(zero);
                            continue;
                        }
                        // part [n×h] = xp[:, lo..hi] [n×k] · w1p[lo..hi] [k×h].
                        // SAFETY: xp holds n rows of e values (columns lo..hi < e), w1p e×h and
                        // part n×h, all row-major.
                        unsafe {
                            gemm::single(
                                n,
                                h,
                                hi - lo,
                                part.as_mut_ptr(),
                                h as isize,
                                xp.as_ptr().add(lo),
                                e as isize,
                                1,
                                w1p.as_ptr().add(lo * h),
                                h as isize,
                                1,
                                false,
                                T::from_f64(1.0),
                            )
                        };
                    }
                    for i in 0..n {
                        let row = |class: usize| &parts[class * stride + i * h..class * stride + (i + 1) * h];
                        combine(pre, [row(0), row(1), row(2), row(3)]);
                        epilogue(
                            pre,
                            b1,
                            w2,
                            b2,
                            &mut o[GROUP * i..GROUP * (i + 1)],
                            &mut m[GROUP * i * h..GROUP * (i + 1) * h],
                        );
                    }
                },
            );
        });
        *self.mask.lock().unwrap_or_else(|e| e.into_inner()) = Some(mask);
        out
    }

    /// Gradients of `w1` (`[B·E·H]`) and `rest` (`[B·(2H+1)]`) given the logits' gradient.
    fn backward<T: WithDType>(&self, w1: &[T], rest: &[T], emb: &[T], g: &[T], mask: &[u8]) -> (Vec<T>, Vec<T>) {
        let (nb, ng, e, h) = (self.b, self.g, self.e, self.h);
        let q = GROUP * ng;
        let zero = T::from_f64(0.0);
        let nchunks = ng.div_ceil(GROUPS_PER_CHUNK);
        // As in `mlp.rs`: enough tasks for every thread, each summing its chunks into its own
        // A, the tasks of an image added afterwards.
        let tasks = (2 * rayon::current_num_threads()).div_ceil(nb).clamp(1, nchunks);
        let per_task = nchunks.div_ceil(tasks);
        let stride = GROUPS_PER_CHUNK * h;
        let fused = fused_path::<T>(h);
        let parts_len = if fused { GROUPS_PER_CHUNK * GROUP * FUSED_BLOCK } else { GROUP * stride };
        // A [(E+1)×H]: rows in class order, then the bias row.
        let partial: Vec<Vec<T>> = (0..nb * tasks)
            .into_par_iter()
            .map_init(
                || (vec![zero; GROUPS_PER_CHUNK * e], vec![zero; parts_len]),
                |(xp, parts), t| {
                    let (b, task) = (t / tasks, t % tasks);
                    let mut a = vec![zero; (e + 1) * h];
                    let mut first = true;
                    for c in task * per_task..((task + 1) * per_task).min(nchunks) {
                        let g0 = c * GROUPS_PER_CHUNK;
                        let n = GROUPS_PER_CHUNK.min(ng - g0);
                        self.emb_in_class_order(&emb[(b * ng + g0) * e..(b * ng + g0 + n) * e], &mut xp[..n * e]);
                        let qi = b * q + GROUP * g0;
                        #[cfg(target_arch = "x86_64")]
                        if fused {
                            // SAFETY: `fused` holds only where the CPU has AVX2 and FMA and H is
                            // a multiple of FUSED_BLOCK; the shapes are checked inside.
                            unsafe {
                                backward_chunk_avx2(
                                    as_f32(&xp[..n * e]),
                                    &self.offsets,
                                    as_f32(&g[qi..qi + GROUP * n]),
                                    &mask[qi * h..(qi + GROUP * n) * h],
                                    as_f32_mut(&mut a),
                                    as_f32_mut(&mut parts[..n * GROUP * FUSED_BLOCK]),
                                );
                            }
                            continue;
                        }
                        split_gradients(
                            &g[qi..qi + GROUP * n],
                            &mask[qi * h..(qi + GROUP * n) * h],
                            h,
                            parts,
                            stride,
                            &mut a[e * h..],
                        );
                        for class in 0..GROUP {
                            let (lo, hi) = (self.offsets[class], self.offsets[class + 1]);
                            if lo == hi {
                                continue;
                            }
                            // A[lo..hi] [k×h] (+)= xp[:, lo..hi]ᵀ [k×n] · part [n×h].
                            // SAFETY: xp holds n rows of e values, part n×h and a (e+1)×h
                            // values, all row-major; rows lo..hi of a lie inside it.
                            unsafe {
                                gemm::single(
                                    hi - lo,
                                    h,
                                    n,
                                    a.as_mut_ptr().add(lo * h),
                                    h as isize,
                                    xp.as_ptr().add(lo),
                                    1,
                                    e as isize,
                                    parts.as_ptr().add(class * stride),
                                    h as isize,
                                    1,
                                    !first,
                                    T::from_f64(1.0),
                                )
                            };
                        }
                        first = false;
                    }
                    a
                },
            )
            .collect();
        gradients_from_a(&partial, tasks, w1, rest, g, (nb, q, e, h), &|i| self.perm[i])
    }
}

/// Hidden units per block of the register kernels: two 8-lane registers.
const FUSED_BLOCK: usize = 16;

/// Whether the register kernels run: x86-64, f32, a CPU with AVX2 and FMA, `h` a multiple of
/// [`FUSED_BLOCK`].
fn fused_path<T: WithDType>(h: usize) -> bool {
    cfg!(target_arch = "x86_64")
        && T::DTYPE == candle_core::DType::F32
        && h % FUSED_BLOCK == 0
        && crate::simd::avx2_fma()
}

/// `x` as the f32 slice it is where [`fused_path`] holds (asserted).
#[cfg(target_arch = "x86_64")]
fn as_f32<T: WithDType>(x: &[T]) -> &[f32] {
    assert_eq!(T::DTYPE, candle_core::DType::F32, "the register kernels are f32");
    // SAFETY: T is f32 (asserted), so the memory holds x.len() f32 values.
    unsafe { std::slice::from_raw_parts(x.as_ptr().cast::<f32>(), x.len()) }
}

/// [`as_f32`] for a mutable slice.
#[cfg(target_arch = "x86_64")]
fn as_f32_mut<T: WithDType>(x: &mut [T]) -> &mut [f32] {
    assert_eq!(T::DTYPE, candle_core::DType::F32, "the register kernels are f32");
    // SAFETY: T is f32 (asserted), so the memory holds x.len() f32 values.
    unsafe { std::slice::from_raw_parts_mut(x.as_mut_ptr().cast::<f32>(), x.len()) }
}

/// `w [E×H]` (row-major) as `H / FUSED_BLOCK` contiguous panels `[E×FUSED_BLOCK]`, the
/// layout [`forward_chunk_avx2`] reads.
#[cfg(target_arch = "x86_64")]
fn panels<T: Copy>(w: &[T], e: usize, h: usize) -> Vec<T> {
    let mut out = Vec::with_capacity(e * h);
    for jb in (0..h).step_by(FUSED_BLOCK) {
        for k in 0..e {
            out.extend_from_slice(&w[k * h + jb..k * h + jb + FUSED_BLOCK]);
        }
    }
    out
}

/// The mask bytes of each 8-bit pattern: byte `l` of entry `p` is bit `l` of `p`.
#[cfg(target_arch = "x86_64")]
const MASK_BYTES: [[u8; 8]; 256] = {
    let mut t = [[0u8; 8]; 256];
    let mut p = 0;
    while p < 256 {
        let mut l = 0;
        while l < 8 {
            t[p][l] = ((p >> l) & 1) as u8;
            l += 1;
        }
        p += 1;
    }
    t
};

/// The forward of one chunk of `n` groups in f32, in AVX2 registers: for each block of
/// [`FUSED_BLOCK`] hidden units and each group, the four classes' partial products, their
/// signed sums, bias, ReLU, mask and dot with `w2`, without the `[4×n×H]` products and
/// pre-activations that the `gemm` path writes and reads back (the products have 12 to 36
/// terms, too few for `gemm` to pay for its packing). `xp [n×E]` and `w1p [E×H]` are in class
/// order (`offsets`), `w1p` as [`panels`], `bw = [b1, w2]`, `out [4n]`, `mask [4n×H]`, `dots [4n×8]` scratch.
///
/// # Safety
/// The CPU must have AVX2 and FMA, and `H` (the length of `b1`) must be a multiple of
/// [`FUSED_BLOCK`]; the slices' lengths are checked.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn forward_chunk_avx2(
    xp: &[f32],
    offsets: &[usize; 5],
    w1p: &[f32],
    [b1, w2]: [&[f32]; 2],
    b2: f32,
    out: &mut [f32],
    mask: &mut [u8],
    dots: &mut [f32],
) {
    let (h, n, e) = (b1.len(), out.len() / GROUP, offsets[4]);
    assert!(
        h % FUSED_BLOCK == 0
            && w2.len() == h
            && out.len() == GROUP * n
            && xp.len() == n * e
            && w1p.len() == e * h
            && mask.len() == GROUP * n * h
            && dots.len() == GROUP * n * 8,
        "fused Klein forward shapes"
    );
    dots.fill(0.0);
    for jb in (0..h).step_by(FUSED_BLOCK) {
        let blk = FusedBlock { xp, e, offsets, panel: w1p.as_ptr().add(jb * e), b1, w2, jb };
        let mut i = 0;
        while i + FUSED_GROUPS <= n {
            fused_groups::<FUSED_GROUPS>(&blk, i, mask, dots);
            i += FUSED_GROUPS;
        }
        for i in i..n {
            fused_groups::<1>(&blk, i, mask, dots);
        }
    }
    for (o, d) in out.iter_mut().zip(dots.chunks_exact(8)) {
        *o = b2 + d.iter().sum::<f32>();
    }
}

/// The backward of one chunk of `n` groups in f32, in AVX2 registers, added to
/// `a [(E+1)×H]` (rows in class order, then the bias row): for each block of [`FUSED_BLOCK`]
/// hidden units, each group's per-class sums `Σ_k s_ck g_k M_k` (as `split_gradients`) into
/// `cv [n×4×FUSED_BLOCK]` scratch, then `A[k] += Σ_i xp[i, k] cv[i, class(k)]` with four
/// features' accumulators in registers, without the `[4×n×H]` sums that the `gemm` path
/// writes and reads back. `xp [n×E]` in class order (`offsets`), `g [4n]`, `mask [4n×H]`.
///
/// # Safety
/// The CPU must have AVX2 and FMA, and `H` (`a`'s length over `E + 1`) must be a multiple of
/// [`FUSED_BLOCK`]; the slices' lengths are checked.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn backward_chunk_avx2(xp: &[f32], offsets: &[usize; 5], g: &[f32], mask: &[u8], a: &mut [f32], cv: &mut [f32]) {
    use std::arch::x86_64::*;
    let (n, e) = (g.len() / GROUP, offsets[4]);
    let h = a.len() / (e + 1);
    assert!(
        h % FUSED_BLOCK == 0
            && a.len() == (e + 1) * h
            && g.len() == GROUP * n
            && xp.len() == n * e
            && mask.len() == GROUP * n * h
            && cv.len() == n * GROUP * FUSED_BLOCK,
        "fused Klein backward shapes"
    );
    let zero_i = _mm256_setzero_si256();
    for jb in (0..h).step_by(FUSED_BLOCK) {
        // Each group's four class sums, and the bias row (the even class summed).
        for i in 0..n {
            let gk: [__m256; GROUP] = std::array::from_fn(|k| _mm256_set1_ps(g[GROUP * i + k]));
            for half in 0..2 {
                let ak: [__m256; GROUP] = std::array::from_fn(|k| {
                    let at = (GROUP * i + k) * h + jb + 8 * half;
                    let bytes = u64::from_le_bytes(mask[at..at + 8].try_into().expect("8 mask bytes"));
                    let m = _mm256_cmpgt_epi32(_mm256_cvtepu8_epi32(_mm_cvtsi64_si128(bytes as i64)), zero_i);
                    _mm256_and_ps(_mm256_castsi256_ps(m), gk[k])
                });
                let (s01, d01) = (_mm256_add_ps(ak[0], ak[1]), _mm256_sub_ps(ak[0], ak[1]));
                let (s23, d23) = (_mm256_add_ps(ak[2], ak[3]), _mm256_sub_ps(ak[2], ak[3]));
                let sums = [
                    _mm256_add_ps(s01, s23),
                    _mm256_sub_ps(s01, s23),
                    _mm256_add_ps(d01, d23),
                    _mm256_sub_ps(d01, d23),
                ];
                for (class, v) in sums.into_iter().enumerate() {
                    _mm256_storeu_ps(cv.as_mut_ptr().add((GROUP * i + class) * FUSED_BLOCK + 8 * half), v);
                }
                let bias = a.as_mut_ptr().add(e * h + jb + 8 * half);
                _mm256_storeu_ps(bias, _mm256_add_ps(_mm256_loadu_ps(bias), sums[0]));
            }
        }
        for class in 0..GROUP {
            let (lo, hi) = (offsets[class], offsets[class + 1]);
            let mut k = lo;
            while k + FUSED_FEATURES <= hi {
                fused_features::<FUSED_FEATURES>(xp, e, n, cv, class, k, a, h, jb);
                k += FUSED_FEATURES;
            }
            for k in k..hi {
                fused_features::<1>(xp, e, n, cv, class, k, a, h, jb);
            }
        }
    }
}

/// Features of one class whose rows of A [`fused_features`] accumulates at once.
#[cfg(target_arch = "x86_64")]
const FUSED_FEATURES: usize = 4;

/// `A[k..k + NF, jb..jb + 16] += Σ_i xp[i, k..k + NF]ᵀ cv[i, class]` over the chunk's `n`
/// groups, the `NF × 2` accumulators in registers.
///
/// # Safety
/// As [`backward_chunk_avx2`], whose assertion bounds the indices (`k + NF ≤ E`).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
#[allow(clippy::too_many_arguments)]
unsafe fn fused_features<const NF: usize>(
    xp: &[f32],
    e: usize,
    n: usize,
    cv: &[f32],
    class: usize,
    k: usize,
    a: &mut [f32],
    h: usize,
    jb: usize,
) {
    use std::arch::x86_64::*;
    let zero = _mm256_setzero_ps();
    let mut acc = [[zero; 2]; NF];
    for i in 0..n {
        let c = cv.as_ptr().add((GROUP * i + class) * FUSED_BLOCK);
        let (c0, c1) = (_mm256_loadu_ps(c), _mm256_loadu_ps(c.add(8)));
        let x = xp.as_ptr().add(i * e + k);
        for (f, acc) in acc.iter_mut().enumerate() {
            let xv = _mm256_broadcast_ss(&*x.add(f));
            acc[0] = _mm256_fmadd_ps(xv, c0, acc[0]);
            acc[1] = _mm256_fmadd_ps(xv, c1, acc[1]);
        }
    }
    for (f, acc) in acc.iter().enumerate() {
        let row = a.as_mut_ptr().add((k + f) * h + jb);
        _mm256_storeu_ps(row, _mm256_add_ps(_mm256_loadu_ps(row), acc[0]));
        _mm256_storeu_ps(row.add(8), _mm256_add_ps(_mm256_loadu_ps(row.add(8)), acc[1]));
    }
}

/// Groups that share each load of a W1 panel's row in [`fused_groups`]: four, so that a
/// row's two loads serve eight multiply-adds.
#[cfg(target_arch = "x86_64")]
const FUSED_GROUPS: usize = 4;

/// What [`fused_groups`] reads of one block of hidden units `jb..jb + FUSED_BLOCK`.
#[cfg(target_arch = "x86_64")]
struct FusedBlock<'a> {
    xp: &'a [f32],
    e: usize,
    offsets: &'a [usize; 5],
    /// The block's W1 panel `[E×FUSED_BLOCK]`.
    panel: *const f32,
    b1: &'a [f32],
    w2: &'a [f32],
    jb: usize,
}

/// Groups `i..i + NG` on one block of hidden units: their four classes' products, one class
/// at a time so that `NG × 2` accumulators stay in registers, then the signed sums, bias, ReLU,
/// mask bytes and the dot with `w2` added to `dots`.
///
/// # Safety
/// As [`forward_chunk_avx2`], whose assertion bounds the indices (`i + NG ≤ n`).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn fused_groups<const NG: usize>(blk: &FusedBlock<'_>, i: usize, mask: &mut [u8], dots: &mut [f32]) {
    use std::arch::x86_64::*;
    let (h, e, jb) = (blk.b1.len(), blk.e, blk.jb);
    let zero = _mm256_setzero_ps();
    // SAFETY (of the loads and stores below): the caller's assertion bounds every index:
    // jb + 16 ≤ H, k < E, i + NG ≤ n.
    let ld = |p: *const f32| unsafe { _mm256_loadu_ps(p) };
    let x = blk.xp.as_ptr().add(i * e);
    let mut acc = [[[zero; 2]; GROUP]; NG];
    for class in 0..GROUP {
        let mut a = [[zero; 2]; NG];
        for k in blk.offsets[class]..blk.offsets[class + 1] {
            let row = blk.panel.add(k * FUSED_BLOCK);
            let (w0, w1) = (ld(row), ld(row.add(8)));
            for (g, a) in a.iter_mut().enumerate() {
                let xv = _mm256_broadcast_ss(&*x.add(g * e + k));
                a[0] = _mm256_fmadd_ps(xv, w0, a[0]);
                a[1] = _mm256_fmadd_ps(xv, w1, a[1]);
            }
        }
        for (acc, a) in acc.iter_mut().zip(a) {
            acc[class] = a;
        }
    }
    let bias = [ld(blk.b1.as_ptr().add(jb)), ld(blk.b1.as_ptr().add(jb + 8))];
    let w = [ld(blk.w2.as_ptr().add(jb)), ld(blk.w2.as_ptr().add(jb + 8))];
    for (g, acc) in acc.iter().enumerate() {
        let mut dot = [zero; GROUP];
        for half in 0..2 {
            // As `combine`: the signs of (row 0, row 1, row 2) under the four rotations,
            // (+,+,+), (+,−,−), (−,+,−), (−,−,+).
            let c = _mm256_add_ps(acc[0][half], bias[half]);
            let (r0, r1, r2) = (acc[1][half], acc[2][half], acc[3][half]);
            let (u, w_) = (_mm256_add_ps(c, r0), _mm256_sub_ps(c, r0));
            let (v, z) = (_mm256_add_ps(r1, r2), _mm256_sub_ps(r1, r2));
            let pre = [_mm256_add_ps(u, v), _mm256_sub_ps(u, v), _mm256_add_ps(w_, z), _mm256_sub_ps(w_, z)];
            for (q, (p, d)) in pre.into_iter().zip(dot.iter_mut()).enumerate() {
                let pos = _mm256_cmp_ps::<_CMP_GT_OQ>(p, zero);
                *d = _mm256_fmadd_ps(_mm256_and_ps(p, pos), w[half], *d);
                let at = (GROUP * (i + g) + q) * h + jb + 8 * half;
                mask[at..at + 8].copy_from_slice(&MASK_BYTES[_mm256_movemask_ps(pos) as usize]);
            }
        }
        for (q, d) in dot.into_iter().enumerate() {
            let p = dots.as_mut_ptr().add((GROUP * (i + g) + q) * 8);
            _mm256_storeu_ps(p, _mm256_add_ps(ld(p), d));
        }
    }
}

crate::simd_versions! {
    /// `pre [4×h]`: the group's four pre-activations from its partial products `p` (the even
    /// class, then the odd ones of rows 0, 1, 2).
    fn combine<T: WithDType>(pre: &mut [T], p: [&[T]; 4]) = combine_generic for ["avx2" if crate::simd::avx2]
}

#[inline(always)]
fn combine_generic<T: WithDType>(pre: &mut [T], [p0, p1, p2, p3]: [&[T]; 4]) {
    let h = p0.len();
    let (k01, k23) = pre.split_at_mut(2 * h);
    let (k0, k1) = k01.split_at_mut(h);
    let (k2, k3) = k23.split_at_mut(h);
    let outs = k0.iter_mut().zip(k1.iter_mut()).zip(k2.iter_mut().zip(k3.iter_mut()));
    let ins = p0.iter().zip(p1).zip(p2.iter().zip(p3));
    for (((k0, k1), (k2, k3)), ((&c, &r0), (&r1, &r2))) in outs.zip(ins) {
        let (u, v, w, z) = (c + r0, r1 + r2, c - r0, r1 - r2);
        // The signs of (row 0, row 1, row 2) under the four rotations:
        // (+,+,+), (+,−,−), (−,+,−), (−,−,+).
        *k0 = u + v;
        *k1 = u - v;
        *k2 = w + z;
        *k3 = w - z;
    }
}

crate::simd_versions! {
    /// For `n` groups (`g [4n]`, `mask [4n×h]`): `parts` (four blocks `stride` apart, each
    /// `[n×h]`) gets the per-class sums `Σ_k s_ck g_k M_k` of each group, and `bias_row` adds the
    /// even class's sum over the groups.
    fn split_gradients<T: WithDType>(g: &[T], mask: &[u8], h: usize, parts: &mut [T], stride: usize, bias_row: &mut [T])
        = split_gradients_generic for ["avx2" if crate::simd::avx2]
}

#[inline(always)]
fn split_gradients_generic<T: WithDType>(
    g: &[T],
    mask: &[u8],
    h: usize,
    parts: &mut [T],
    stride: usize,
    bias_row: &mut [T],
) {
    let zero = T::from_f64(0.0);
    let (p0, rest) = parts.split_at_mut(stride);
    let (p1, rest) = rest.split_at_mut(stride);
    let (p2, p3) = rest.split_at_mut(stride);
    for (i, (gk, m)) in g.chunks_exact(GROUP).zip(mask.chunks_exact(GROUP * h)).enumerate() {
        let (m01, m23) = m.split_at(2 * h);
        let (m0, m1) = m01.split_at(h);
        let (m2, m3) = m23.split_at(h);
        let r = i * h..(i + 1) * h;
        let (d0, d1, d2, d3) = (&mut p0[r.clone()], &mut p1[r.clone()], &mut p2[r.clone()], &mut p3[r]);
        let (g0, g1, g2, g3) = (gk[0], gk[1], gk[2], gk[3]);
        let outs = d0.iter_mut().zip(d1.iter_mut()).zip(d2.iter_mut().zip(d3.iter_mut()));
        let masks = m0.iter().zip(m1).zip(m2.iter().zip(m3));
        for ((((d0, d1), (d2, d3)), ((&a, &b), (&c, &d))), bias) in outs.zip(masks).zip(bias_row.iter_mut()) {
            let a0 = if a != 0 { g0 } else { zero };
            let a1 = if b != 0 { g1 } else { zero };
            let a2 = if c != 0 { g2 } else { zero };
            let a3 = if d != 0 { g3 } else { zero };
            let (s01, d01, s23, d23) = (a0 + a1, a0 - a1, a2 + a3, a2 - a3);
            *d0 = s01 + s23;
            *d1 = s01 - s23;
            *d2 = d01 + d23;
            *d3 = d01 - d23;
            // The bias row sums every query's a_k: the even class's sum.
            *bias += s01 + s23;
        }
    }
}

fused_op3!(KleinMlpOp {
    name: "klein-generated-mlp",
    label: "Klein generated MLP",
    regions: ("head.fwd", "head.bwd"),
    shape: |op| (op.b, GROUP * op.g),
});

impl KleinMlpOp {
    /// The backward pass that `CustomOp3::bwd` runs: the input tensors' gradients from the
    /// output's.
    fn tensor_backward(
        &self,
        w1: &Tensor,
        rest: &Tensor,
        emb: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> CResult<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let guard = self.mask.lock().unwrap_or_else(|e| e.into_inner());
        let mask = guard
            .as_deref()
            .ok_or_else(|| candle_core::Error::Msg("Klein generated MLP: backward before forward".into()))?;
        fn run<T: WithDType>(
            op: &KleinMlpOp,
            [w1, rest, emb, grad]: [&Tensor; 4],
            mask: &[u8],
        ) -> CResult<(Vec<T>, Vec<T>)> {
            with_slice::<T, _>(w1, "Klein op backward", |w1| {
                with_slice::<T, _>(rest, "Klein op backward", |rest| {
                    with_slice::<T, _>(emb, "Klein op backward", |emb| {
                        with_slice::<T, _>(grad, "Klein op backward", |g| Ok(op.backward(w1, rest, emb, g, mask)))
                    })
                })
            })
        }
        let dev = w1.device();
        let (dw1, drest) = match w1.dtype() {
            candle_core::DType::F32 => {
                let (a, b) = run::<f32>(self, [w1, rest, emb, grad], mask)?;
                (Tensor::from_vec(a, w1.shape(), dev)?, Tensor::from_vec(b, rest.shape(), dev)?)
            }
            candle_core::DType::F64 => {
                let (a, b) = run::<f64>(self, [w1, rest, emb, grad], mask)?;
                (Tensor::from_vec(a, w1.shape(), dev)?, Tensor::from_vec(b, rest.shape(), dev)?)
            }
            d => candle_core::bail!("Klein generated MLP: f32 or f64 only, got {d:?}"),
        };
        Ok((Some(dw1), Some(drest), None))
    }
}
