//! The hypernetwork head's generated MLP as one fused op with a hand-written backward pass.
//!
//! For image `b` and embedded query `x_q` (a constant, `[E]`):
//! `logit_bq = w2_b · relu(x_q W1_b + b1_b) + b2_b`. With candle's ops a training step
//! materialises the `[B, Q, H]` hidden layer several times (pre-activation, ReLU, their
//! gradients: 67 MB each at B = 16, Q = 4096, H = 256), runs the elementwise passes on one
//! thread and spends a third of the backward on the embedding's gradient, which nobody uses.
//!
//! Here the forward runs in chunks of [`CHUNK`] queries on rayon threads: one `gemm`
//! `[C×E]·[E×H]` into a cache-resident buffer, then bias + ReLU + dot with `w2` in one pass
//! that also records the ReLU mask (one byte per hidden unit, 16 MB instead of the 67 MB of
//! activations). The backward needs no second product with `W1`: with `g_q` the gradient of
//! logit `q` and `M` the mask, every parameter gradient follows from one matrix
//! `A = [x ⊙ g, g]ᵀ M` (`[(E+1)×H]`, a single gemm of the forward's size):
//!
//! - `∂W1_ej = w2_j A_ej`, `∂b1_j = w2_j A_Ej` (as `∂z_qj = g_q w2_j M_qj`);
//! - `∂w2_j = Σ_q g_q relu(z_qj) = Σ_e W1_ej A_ej + b1_j A_Ej` (expanding `z_qj`);
//! - `∂b2 = Σ_q g_q`.
//!
//! A constant embedding (positional, Gaussian, Wigner-D) gets no gradient. A tracked one (the
//! learned SIREN layer) gets `∂x_q = (g_q w2 ⊙ M_q) W1ᵀ`, one more gemm of the forward's size
//! per chunk, so SIREN models train on this op too.

use std::sync::Mutex;

use candle_core::{Result as CResult, Tensor, WithDType};
use rayon::prelude::*;

use super::gemm::{self, SendPtr};
use super::storage::with_slice;
use crate::deferred_grad::{DeferredGrad, OuterGrad};

/// Queries per chunk: the `[C×H]` hidden buffer (256 × 256 floats, 256 KB) stays in L2.
pub const CHUNK: usize = 256;

/// Logits `[B, Q]` of the generated MLPs `w1 [B, E, H]`, `rest = [b1 | w2 | b2]`
/// (`[B, 2H+1]`) on embedded queries `emb [B, Q, E]`, f32 or f64 on the CPU. Gradients flow
/// to `w1` and `rest`, and to `emb` when it is tracked (a learned embedding).
pub fn generated_mlp_logits(w1: &Tensor, rest: &Tensor, emb: &Tensor) -> CResult<Tensor> {
    let (b, e, h) = w1.dims3()?;
    let (rb, rn) = rest.dims2()?;
    let (eb, q, ee) = emb.dims3()?;
    if rb != b || rn != 2 * h + 1 || eb != b || ee != e || q == 0 {
        candle_core::bail!(
            "fused generated MLP: shapes w1 {:?}, rest {:?}, emb {:?} do not fit [B,E,H], [B,2H+1], [B,Q,E]",
            w1.dims(),
            rest.dims(),
            emb.dims()
        );
    }
    let (w1, rest, emb) = (w1.contiguous()?, rest.contiguous()?, emb.contiguous()?);
    w1.apply_op3(&rest, &emb, GeneratedMlpOp { b, q, e, h, mask: Mutex::new(None) })
}

/// The op: sizes and the ReLU mask the forward leaves for the backward.
struct GeneratedMlpOp {
    b: usize,
    q: usize,
    e: usize,
    h: usize,
    /// `[B, Q, H]` bytes, 1 where the hidden pre-activation is positive.
    mask: Mutex<Option<Vec<u8>>>,
}

/// Independent partial sums per row (see `density.rs`: one accumulator would serialise the
/// row's additions on the adder's latency).
const LANES: usize = 16;

/// Bias + ReLU + dot of each row of `pre [c×H]` into `out [c]`, and the mask bytes.
#[inline(always)]
fn epilogue_generic<T: WithDType>(pre: &[T], b1: &[T], w2: &[T], b2: T, out: &mut [T], mask: &mut [u8]) {
    let h = b1.len();
    let zero = T::from_f64(0.0);
    let main = h - h % LANES;
    for ((row, o), m) in pre.chunks_exact(h).zip(out.iter_mut()).zip(mask.chunks_exact_mut(h)) {
        let mut acc = [zero; LANES];
        for (((x, b), w), mm) in row[..main]
            .chunks_exact(LANES)
            .zip(b1[..main].chunks_exact(LANES))
            .zip(w2[..main].chunks_exact(LANES))
            .zip(m[..main].chunks_exact_mut(LANES))
        {
            for l in 0..LANES {
                let z = x[l] + b[l];
                let pos = z > zero;
                mm[l] = pos as u8;
                acc[l] += if pos { z } else { zero } * w[l];
            }
        }
        let mut total = zero;
        for a in acc {
            total += a;
        }
        for j in main..h {
            let z = row[j] + b1[j];
            let pos = z > zero;
            m[j] = pos as u8;
            if pos {
                total += z * w2[j];
            }
        }
        *o = total + b2;
    }
}

crate::simd_versions! {
    /// Bias + ReLU + dot of each row of `pre` with the widest kernel the CPU has (also the Klein
    /// op's, `klein.rs`).
    pub(super) fn epilogue<T: WithDType>(pre: &[T], b1: &[T], w2: &[T], b2: T, out: &mut [T], mask: &mut [u8])
        = epilogue_generic for ["avx512f" if crate::simd::avx512f, "avx2,fma" if crate::simd::avx2_fma]
}

/// `dst = mask as T`, vectorisable.
#[inline(always)]
fn expand_mask<T: WithDType>(mask: &[u8], dst: &mut [T]) {
    let (zero, one) = (T::from_f64(0.0), T::from_f64(1.0));
    for (d, &m) in dst.iter_mut().zip(mask) {
        *d = if m != 0 { one } else { zero };
    }
}

impl GeneratedMlpOp {
    fn forward<T: WithDType>(&self, w1: &[T], rest: &[T], emb: &[T]) -> Vec<T> {
        let (q, e, h) = (self.q, self.e, self.h);
        let mut out = vec![T::from_f64(0.0); self.b * q];
        let mut mask = vec![0u8; self.b * q * h];
        out.par_chunks_mut(q).zip(mask.par_chunks_mut(q * h)).enumerate().for_each(|(b, (o, m))| {
            let w1 = &w1[b * e * h..(b + 1) * e * h];
            let r = &rest[b * (2 * h + 1)..(b + 1) * (2 * h + 1)];
            let (b1, w2, b2) = (&r[..h], &r[h..2 * h], r[2 * h]);
            let emb = &emb[b * q * e..(b + 1) * q * e];
            o.par_chunks_mut(CHUNK).zip(m.par_chunks_mut(CHUNK * h)).enumerate().for_each_init(
                || vec![T::from_f64(0.0); CHUNK * h],
                |pre, (c, (o, m))| {
                    let n = o.len();
                    let x = &emb[c * CHUNK * e..(c * CHUNK + n) * e];
                    // SAFETY: x is n×e, w1 is e×h and pre holds at least n×h, all row-major.
                    unsafe {
                        gemm::single(
                            n,
                            h,
                            e,
                            pre.as_mut_ptr(),
                            h as isize,
                            x.as_ptr(),
                            e as isize,
                            1,
                            w1.as_ptr(),
                            h as isize,
                            1,
                            false,
                            T::from_f64(1.0),
                        )
                    };
                    epilogue(&pre[..n * h], b1, w2, b2, o, m);
                },
            );
        });
        *self.mask.lock().unwrap_or_else(|e| e.into_inner()) = Some(mask);
        out
    }

    /// Gradients of `w1` (`[B·E·H]`) and `rest` (`[B·(2H+1)]`) given the logits' gradient.
    fn backward<T: WithDType>(&self, w1: &[T], rest: &[T], emb: &[T], g: &[T], mask: &[u8]) -> (Vec<T>, Vec<T>) {
        let (nb, q, e, h) = (self.b, self.q, self.e, self.h);
        let zero = T::from_f64(0.0);
        let nchunks = q.div_ceil(CHUNK);
        // Enough independent tasks for every thread even with few images; each sums its
        // chunks into its own A, and the groups of an image are added afterwards.
        let groups = (2 * rayon::current_num_threads()).div_ceil(nb).clamp(1, nchunks);
        let per_group = nchunks.div_ceil(groups);
        let ea = e + 1;
        let partial: Vec<Vec<T>> = (0..nb * groups)
            .into_par_iter()
            .map_init(
                || (vec![zero; CHUNK * ea], vec![zero; CHUNK * h]),
                |(xg, mf), t| {
                    let (b, grp) = (t / groups, t % groups);
                    let mut a = vec![zero; ea * h];
                    let mut first = true;
                    for c in grp * per_group..((grp + 1) * per_group).min(nchunks) {
                        let q0 = c * CHUNK;
                        let n = CHUNK.min(q - q0);
                        let gq = &g[b * q + q0..b * q + q0 + n];
                        let x = &emb[(b * q + q0) * e..(b * q + q0 + n) * e];
                        for ((row, xr), &gv) in xg.chunks_exact_mut(ea).zip(x.chunks_exact(e)).zip(gq) {
                            for (d, &v) in row[..e].iter_mut().zip(xr) {
                                *d = v * gv;
                            }
                            row[e] = gv;
                        }
                        let m = &mask[(b * q + q0) * h..(b * q + q0 + n) * h];
                        expand_mask(m, &mut mf[..n * h]);
                        // A [ea×h] (+)= xgᵀ [ea×n] · mf [n×h]; xgᵀ is xg read column-major.
                        // SAFETY: xg holds n×ea, mf n×h and a ea×h values, row-major.
                        unsafe {
                            gemm::single(
                                ea,
                                h,
                                n,
                                a.as_mut_ptr(),
                                h as isize,
                                xg.as_ptr(),
                                1,
                                ea as isize,
                                mf.as_ptr(),
                                h as isize,
                                1,
                                !first,
                                T::from_f64(1.0),
                            )
                        };
                        first = false;
                    }
                    a
                },
            )
            .collect();
        gradients_from_a(&partial, groups, w1, rest, g, (nb, q, e, h), &|i| i)
    }

    /// Gradient of a tracked embedding (`[B·Q·E]`): per chunk, `G = g ⊙ M ⊙ w2` (`[n×H]`) and
    /// `∂x = G · W1ᵀ`.
    fn backward_emb<T: WithDType>(&self, w1: &[T], rest: &[T], g: &[T], mask: &[u8]) -> Vec<T> {
        let (q, e, h) = (self.q, self.e, self.h);
        let zero = T::from_f64(0.0);
        let mut demb = vec![zero; self.b * q * e];
        demb.par_chunks_mut(q * e).enumerate().for_each(|(b, d)| {
            let w1 = &w1[b * e * h..(b + 1) * e * h];
            let w2 = &rest[b * (2 * h + 1) + h..b * (2 * h + 1) + 2 * h];
            d.par_chunks_mut(CHUNK * e).enumerate().for_each_init(
                || vec![zero; CHUNK * h],
                |gm, (c, d)| {
                    let q0 = c * CHUNK;
                    let n = d.len() / e;
                    let m = &mask[(b * q + q0) * h..(b * q + q0 + n) * h];
                    for ((row, mr), &gv) in gm.chunks_exact_mut(h).zip(m.chunks_exact(h)).zip(&g[b * q + q0..]) {
                        for ((o, &mv), &w) in row.iter_mut().zip(mr).zip(w2) {
                            *o = if mv != 0 { gv * w } else { zero };
                        }
                    }
                    // ∂x [n×e] = G [n×h] · W1ᵀ [h×e]; W1ᵀ is w1 read column-major.
                    // SAFETY: gm holds n×h, w1 e×h and d n×e values, row-major.
                    unsafe {
                        gemm::single(
                            n,
                            e,
                            h,
                            d.as_mut_ptr(),
                            e as isize,
                            gm.as_ptr(),
                            h as isize,
                            1,
                            w1.as_ptr(),
                            1,
                            h as isize,
                            false,
                            T::from_f64(1.0),
                        )
                    };
                },
            );
        });
        demb
    }
}

/// The gradients of `w1` (`[B·E·H]`) and `rest` (`[B·(2H+1)]`) from each image's `A` (the sum
/// of its `tasks` partial `[(E+1)×H]` matrices in `partial`, image after image; row `i < E`
/// belongs to feature `feature(i)`, row `E` is the bias row) and the logits' gradient `g`
/// (`[B·Q]`), as the module's docs derive them. Shared by the Klein op, whose rows are in
/// class order.
pub(super) fn gradients_from_a<T: WithDType>(
    partial: &[Vec<T>],
    tasks: usize,
    w1: &[T],
    rest: &[T],
    g: &[T],
    (nb, q, e, h): (usize, usize, usize, usize),
    feature: &(dyn Fn(usize) -> usize + Sync),
) -> (Vec<T>, Vec<T>) {
    let zero = T::from_f64(0.0);
    let mut dw1 = vec![zero; nb * e * h];
    let mut drest = vec![zero; nb * (2 * h + 1)];
    dw1.par_chunks_mut(e * h).zip(drest.par_chunks_mut(2 * h + 1)).enumerate().for_each(|(b, (dw1, dr))| {
        let mut a = partial[b * tasks].clone();
        for p in &partial[b * tasks + 1..(b + 1) * tasks] {
            a.iter_mut().zip(p).for_each(|(x, &y)| *x += y);
        }
        let w1 = &w1[b * e * h..(b + 1) * e * h];
        let r = &rest[b * (2 * h + 1)..(b + 1) * (2 * h + 1)];
        let (b1, w2) = (&r[..h], &r[h..2 * h]);
        let (db1, rem) = dr.split_at_mut(h);
        let (dw2, db2) = rem.split_at_mut(h);
        let last = &a[e * h..];
        for j in 0..h {
            db1[j] = w2[j] * last[j];
            dw2[j] = b1[j] * last[j];
        }
        for (i, ar) in a.chunks_exact(h).take(e).enumerate() {
            let f = feature(i);
            let (dr, wr) = (&mut dw1[f * h..(f + 1) * h], &w1[f * h..(f + 1) * h]);
            for j in 0..h {
                dr[j] = w2[j] * ar[j];
                dw2[j] += wr[j] * ar[j];
            }
        }
        let mut s = zero;
        for &v in &g[b * q..(b + 1) * q] {
            s += v;
        }
        db2[0] = s;
    });
    (dw1, drest)
}

fused_op3!(GeneratedMlpOp {
    name: "fused-generated-mlp",
    label: "fused generated MLP",
    regions: ("head.fwd", "head.bwd"),
    shape: |op| (op.b, op.q),
});

impl GeneratedMlpOp {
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
            .ok_or_else(|| candle_core::Error::Msg("fused generated MLP: backward before forward".into()))?;
        let want_demb = emb.track_op();
        // Every gradient from one borrow of the inputs; the embedding's only when it is tracked.
        type Grads<T> = (Vec<T>, Vec<T>, Option<Vec<T>>);
        fn run<T: WithDType>(
            op: &GeneratedMlpOp,
            [w1, rest, emb, grad]: [&Tensor; 4],
            mask: &[u8],
            want_demb: bool,
        ) -> CResult<Grads<T>> {
            with_slice::<T, _>(w1, "fused op backward", |w1| {
                with_slice::<T, _>(rest, "fused op backward", |rest| {
                    with_slice::<T, _>(emb, "fused op backward", |emb| {
                        with_slice::<T, _>(grad, "fused op backward", |g| {
                            let (dw1, drest) = op.backward(w1, rest, emb, g, mask);
                            Ok((dw1, drest, want_demb.then(|| op.backward_emb(w1, rest, g, mask))))
                        })
                    })
                })
            })
        }
        let dev = w1.device();
        macro_rules! finish {
            ($t:ty) => {{
                let (a, b, d) = run::<$t>(self, [w1, rest, emb, grad], mask, want_demb)?;
                (
                    Tensor::from_vec(a, w1.shape(), dev)?,
                    Tensor::from_vec(b, rest.shape(), dev)?,
                    d.map(|d| Tensor::from_vec(d, emb.shape(), dev)).transpose()?,
                )
            }};
        }
        let (dw1, drest, demb) = match w1.dtype() {
            candle_core::DType::F32 => finish!(f32),
            candle_core::DType::F64 => finish!(f64),
            d => candle_core::bail!("fused generated MLP: f32 or f64 only, got {d:?}"),
        };
        Ok((Some(dw1), Some(drest), demb))
    }
}

/// Output rows of the hyper-layer per task: a `[512×F]` block of the weight (1 MB at F = 512).
const LINEAR_ROWS: usize = 512;

/// `y [B, N] = x [B, F] · wᵀ + bias` (`w [N, F]`, `bias [N]`) for a small batch and a wide
/// output, as the hypernetwork's hyper-layer is (`[16×512]·[512×18945]`), f32 or f64 on the
/// CPU.
///
/// candle's `x.matmul(&w.t())` + broadcast add computes the weight gradient as `[F×N]`, then
/// transposes it into a strided copy of the 38 MB weight on one thread, and broadcasts the
/// bias' gradient through a reduction; here the gradients come out of gemms over blocks of
/// `N` on rayon threads, in the weight's own layout, and `x` gets none when it is a constant.
/// On f32, where the CPU has AVX2 and FMA, the forward and `x`'s gradient run AVX2 kernels
/// instead (`hyper_linear.rs`).
pub fn linear(x: &Tensor, w: &Tensor, bias: &Tensor) -> CResult<Tensor> {
    linear_op(x, w, bias, None)
}

/// [`linear`] whose backward pass, on f32, leaves the weight's gradient in `slot` as its two
/// factors ([`OuterGrad`]) instead of returning it: the weight then has no entry in the
/// gradient store, and the optimiser takes it from the slot (`Adam::step_with`). The bias'
/// gradient and `x`'s are returned as [`linear`] returns them; on f64 all three are.
pub fn linear_deferred(x: &Tensor, w: &Tensor, bias: &Tensor, slot: &DeferredGrad) -> CResult<Tensor> {
    let defer = (w.dtype() == candle_core::DType::F32).then(|| slot.clone());
    linear_op(x, w, bias, defer)
}

fn linear_op(x: &Tensor, w: &Tensor, bias: &Tensor, defer: Option<DeferredGrad>) -> CResult<Tensor> {
    let (b, f) = x.dims2()?;
    let (n, wf) = w.dims2()?;
    if wf != f || bias.dims() != [n] {
        candle_core::bail!(
            "fused linear: shapes x {:?}, w {:?}, bias {:?} do not fit [B,F], [N,F], [N]",
            x.dims(),
            w.dims(),
            bias.dims()
        );
    }
    let (x, w, bias) = (x.contiguous()?, w.contiguous()?, bias.contiguous()?);
    x.apply_op3(&w, &bias, LinearOp { b, f, n, defer })
}

/// (∂x if wanted, ∂w if wanted, ∂bias).
type LinearGrads<T> = (Option<Vec<T>>, Option<Vec<T>>, Vec<T>);

struct LinearOp {
    b: usize,
    f: usize,
    n: usize,
    /// Where the backward leaves the weight's gradient as factors ([`linear_deferred`]).
    defer: Option<DeferredGrad>,
}

/// Weight rows per call of the AVX2 input-gradient kernel: a 16-column strip of 128 rows
/// (8 KB) stays in L1 while each group of six images reads it.
#[cfg(target_arch = "x86_64")]
const DX_ROWS: usize = 128;

/// What [`LinearOp`]'s forward hands its AVX2 kernel (`crate::hyper_linear`): the images transposed
/// and padded, and the weight and bias as f32.
#[cfg(target_arch = "x86_64")]
struct Avx2Forward<'a> {
    xt: Vec<f32>,
    nbp: usize,
    w: &'a [f32],
    bias: &'a [f32],
}

/// The AVX2 kernel's inputs where it applies: f32 values, a CPU with AVX2 and FMA, and three
/// images or more. The kernel sums in the order of `gemm`'s microkernel, which `gemm` used for
/// whole blocks of 3–17 images where it was compared (AVX2, F up to 512); for fewer images it
/// sums otherwise, so those keep `gemm`, and training stays bit for bit what it was
/// (docs/performance.md). `None` elsewhere (f64, other CPUs), which keeps `gemm` too.
#[cfg(target_arch = "x86_64")]
fn avx2_forward<'a, T: WithDType>(
    x: &'a [T],
    w: &'a [T],
    bias: &'a [T],
    nb: usize,
    f: usize,
) -> Option<Avx2Forward<'a>> {
    if nb < 3 || T::DTYPE != candle_core::DType::F32 || !crate::hyper_linear::available() {
        return None;
    }
    // SAFETY: T is f32 (its DTYPE says so, checked above), so the slices are f32 slices.
    let f32s = |s: &'a [T]| unsafe { std::slice::from_raw_parts(s.as_ptr().cast::<f32>(), s.len()) };
    let (xt, nbp) = crate::hyper_linear::transpose_padded(f32s(x), nb, f);
    let (w, bias) = (f32s(w), f32s(bias));
    Some(Avx2Forward { xt, nbp, w, bias })
}

impl LinearOp {
    fn forward<T: WithDType>(&self, x: &[T], w: &[T], bias: &[T]) -> Vec<T> {
        let (nb, f, n) = (self.b, self.f, self.n);
        let mut y = vec![T::from_f64(0.0); nb * n];
        let yp = SendPtr(y.as_mut_ptr());
        #[cfg(target_arch = "x86_64")]
        let avx2 = avx2_forward(x, w, bias, nb, f);
        (0..n.div_ceil(LINEAR_ROWS)).into_par_iter().for_each(move |c| {
            let yp = yp;
            let n0 = c * LINEAR_ROWS;
            let len = LINEAR_ROWS.min(n - n0);
            // A short last block keeps `gemm`, which sums it in another order (`avx2_forward`).
            #[cfg(target_arch = "x86_64")]
            if let (Some(k), true) = (&avx2, len == LINEAR_ROWS) {
                // SAFETY: `avx2_forward` checked AVX2/FMA; xt is f×nbp; w's rows n0..n0+len
                // and bias[n0..n0+len] are in bounds, and y[:, n0..n0+len] (row stride n) is
                // written by this task only.
                unsafe {
                    crate::hyper_linear::forward(
                        &k.xt,
                        nb,
                        k.nbp,
                        f,
                        &k.w[n0 * f..(n0 + len) * f],
                        len,
                        yp.0.add(n0).cast::<f32>(),
                        n,
                        &k.bias[n0..n0 + len],
                    )
                };
                return;
            }
            // SAFETY: y[:, n0..n0+len] (row stride n) is written by this task only; x is
            // nb×f and w's rows n0..n0+len, read as wᵀ (k stride 1, column stride f).
            unsafe {
                gemm::single(
                    nb,
                    len,
                    f,
                    yp.0.add(n0),
                    n as isize,
                    x.as_ptr(),
                    f as isize,
                    1,
                    w.as_ptr().add(n0 * f),
                    1,
                    f as isize,
                    false,
                    T::from_f64(1.0),
                );
                for r in 0..nb {
                    for j in 0..len {
                        let p = yp.0.add(r * n + n0 + j);
                        *p += bias[n0 + j];
                    }
                }
            }
        });
        y
    }

    /// (∂x if wanted, ∂w if wanted, ∂bias) of `dy [B, N]`.
    fn backward<T: WithDType>(&self, x: &[T], w: &[T], dy: &[T], want_dx: bool, want_dw: bool) -> LinearGrads<T> {
        let (nb, f, n) = (self.b, self.f, self.n);
        let zero = T::from_f64(0.0);
        let one = T::from_f64(1.0);
        if nb == 0 {
            // An empty batch: the gemms below would have no products to write ∂w with.
            return (want_dx.then(Vec::new), want_dw.then(|| vec![zero; n * f]), vec![zero; n]);
        }
        // Not zeroed first: each task's gemm overwrites its rows of ∂w, and a 20 MB memset on
        // one thread cost more than the gemms that follow it.
        let mut dw: Vec<T> = Vec::with_capacity(if want_dw { n * f } else { 0 });
        let dwp = SendPtr(dw.as_mut_ptr());
        let mut db = vec![zero; n];
        // ∂x by the AVX2 kernel where it applies (f32, AVX2 and FMA): gemm packs each block of
        // the weight before reading it, a second pass over the 38 MB.
        #[cfg(target_arch = "x86_64")]
        let avx2_dx = want_dx && T::DTYPE == candle_core::DType::F32 && crate::hyper_linear::available();
        let partial_dx: Vec<Vec<T>> = db
            .par_chunks_mut(LINEAR_ROWS)
            .enumerate()
            .map(|(c, db)| {
                let dwp = &dwp;
                let n0 = c * LINEAR_ROWS;
                let len = db.len();
                if want_dw {
                    // SAFETY: rows n0..n0+len of dw (len×f) are written by this task only, every
                    // element (no accumulation); dyᵀ's rows n0..n0+len are dy's columns (row
                    // stride 1, column stride n); x is nb×f.
                    unsafe {
                        gemm::single(
                            len,
                            f,
                            nb,
                            dwp.ptr().add(n0 * f),
                            f as isize,
                            dy.as_ptr().add(n0),
                            1,
                            n as isize,
                            x.as_ptr(),
                            f as isize,
                            1,
                            false,
                            one,
                        )
                    };
                }
                for (j, d) in db.iter_mut().enumerate() {
                    let mut s = zero;
                    for r in 0..nb {
                        s += dy[r * n + n0 + j];
                    }
                    *d = s;
                }
                if !want_dx {
                    return Vec::new();
                }
                let mut dx = vec![zero; nb * f];
                #[cfg(target_arch = "x86_64")]
                if avx2_dx {
                    // SAFETY: T is f32 (checked above), so the slices are f32 slices.
                    let f32s = |s: &[T]| unsafe { std::slice::from_raw_parts(s.as_ptr().cast::<f32>(), s.len()) };
                    let (dy, w) = (f32s(dy), f32s(w));
                    // SAFETY: as above, for the output.
                    let dxf = unsafe { std::slice::from_raw_parts_mut(dx.as_mut_ptr().cast::<f32>(), dx.len()) };
                    let nbp = crate::hyper_linear::input_grad_stride(nb);
                    let mut dyt = vec![0.0f32; DX_ROWS * nbp];
                    for s0 in (0..len).step_by(DX_ROWS) {
                        let sl = DX_ROWS.min(len - s0);
                        crate::hyper_linear::columns_as_rows(dy, nb, n, n0 + s0, sl, nbp, &mut dyt);
                        let wb = &w[(n0 + s0) * f..(n0 + s0 + sl) * f];
                        // SAFETY: AVX2/FMA checked; dyt holds sl×nbp values, wb sl×f, dx nb×f.
                        unsafe { crate::hyper_linear::input_grad(&dyt, nb, nbp, wb, sl, f, dxf, s0 > 0) };
                    }
                    return dx;
                }
                // SAFETY: dx is nb×f; dy[:, n0..n0+len] (row stride n) and w's rows
                // n0..n0+len (len×f) are in bounds.
                unsafe {
                    gemm::single(
                        nb,
                        f,
                        len,
                        dx.as_mut_ptr(),
                        f as isize,
                        dy.as_ptr().add(n0),
                        n as isize,
                        1,
                        w.as_ptr().add(n0 * f),
                        f as isize,
                        1,
                        false,
                        one,
                    )
                };
                dx
            })
            .collect();
        if want_dw {
            // SAFETY: the tasks covered rows 0..n, and each task's gemm wrote all of its rows.
            unsafe { dw.set_len(n * f) };
        }
        let dx = want_dx.then(|| {
            let mut dx = vec![zero; nb * f];
            for p in &partial_dx {
                dx.iter_mut().zip(p).for_each(|(a, &b)| *a += b);
            }
            dx
        });
        (dx, want_dw.then_some(dw), db)
    }
}

fused_op3!(LinearOp {
    name: "fused-linear",
    label: "fused linear",
    regions: ("head.linear.fwd", "head.linear.bwd"),
    shape: |op| (op.b, op.n),
});

impl LinearOp {
    /// The backward pass that `CustomOp3::bwd` runs: the input tensors' gradients from the
    /// output's.
    fn tensor_backward(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> CResult<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let want_dx = x.track_op();
        // The weight's gradient is left as factors on f32 ([`linear_deferred`]).
        let defer = self.defer.as_ref().filter(|_| w.dtype() == candle_core::DType::F32);
        fn run<T: WithDType>(
            op: &LinearOp,
            x: &Tensor,
            w: &Tensor,
            grad: &Tensor,
            want_dx: bool,
            want_dw: bool,
        ) -> CResult<LinearGrads<T>> {
            with_slice::<T, _>(x, "fused op backward", |x| {
                with_slice::<T, _>(w, "fused op backward", |w| {
                    with_slice::<T, _>(grad, "fused op backward", |g| Ok(op.backward(x, w, g, want_dx, want_dw)))
                })
            })
        }
        let dev = w.device();
        macro_rules! finish {
            ($t:ty) => {{
                let (dx, dw, db) = run::<$t>(self, x, w, grad, want_dx, defer.is_none())?;
                let dx = match dx {
                    Some(v) => Some(Tensor::from_vec(v, x.shape(), dev)?),
                    None => None,
                };
                let dw = match dw {
                    Some(v) => Some(Tensor::from_vec(v, w.shape(), dev)?),
                    None => None,
                };
                (dx, dw, Tensor::from_vec(db, bias.shape(), dev)?)
            }};
        }
        let (dx, dw, db) = match w.dtype() {
            candle_core::DType::F32 => finish!(f32),
            candle_core::DType::F64 => finish!(f64),
            d => candle_core::bail!("fused linear: f32 or f64 only, got {d:?}"),
        };
        if let Some(slot) = defer {
            let x = x.flatten_all()?.to_vec1::<f32>()?;
            let dy = grad.flatten_all()?.to_vec1::<f32>()?;
            let g = OuterGrad::new(x, dy, self.b, self.f, self.n)
                .ok_or_else(|| candle_core::Error::Msg("fused linear: gradient factors of the wrong length".into()))?;
            slot.put(g)?;
        }
        Ok((dx, dw, Some(db)))
    }
}
