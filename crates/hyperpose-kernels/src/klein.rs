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
        out.par_chunks_mut(q).zip(mask.par_chunks_mut(q * h)).enumerate().for_each(|(b, (o, m))| {
            let w1p = self.w1_in_class_order(&w1[b * e * h..(b + 1) * e * h]);
            let r = &rest[b * (2 * h + 1)..(b + 1) * (2 * h + 1)];
            let (b1, w2, b2) = (&r[..h], &r[h..2 * h], r[2 * h]);
            let emb = &emb[b * g * e..(b + 1) * g * e];
            o.par_chunks_mut(qc).zip(m.par_chunks_mut(qc * h)).enumerate().for_each_init(
                || (vec![zero; GROUPS_PER_CHUNK * e], vec![zero; GROUP * GROUPS_PER_CHUNK * h], vec![zero; GROUP * h]),
                |(xp, parts, pre), (c, (o, m))| {
                    let n = o.len() / GROUP;
                    let g0 = c * GROUPS_PER_CHUNK;
                    self.emb_in_class_order(&emb[g0 * e..(g0 + n) * e], &mut xp[..n * e]);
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
        // A [(E+1)×H]: rows in class order, then the bias row.
        let partial: Vec<Vec<T>> = (0..nb * tasks)
            .into_par_iter()
            .map_init(
                || (vec![zero; GROUPS_PER_CHUNK * e], vec![zero; GROUP * stride]),
                |(xp, parts), t| {
                    let (b, task) = (t / tasks, t % tasks);
                    let mut a = vec![zero; (e + 1) * h];
                    let mut first = true;
                    for c in task * per_task..((task + 1) * per_task).min(nchunks) {
                        let g0 = c * GROUPS_PER_CHUNK;
                        let n = GROUPS_PER_CHUNK.min(ng - g0);
                        self.emb_in_class_order(&emb[(b * ng + g0) * e..(b * ng + g0 + n) * e], &mut xp[..n * e]);
                        let qi = b * q + GROUP * g0;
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
