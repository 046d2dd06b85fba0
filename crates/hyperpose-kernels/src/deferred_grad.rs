//! A weight gradient kept as the two factors of its outer product, for the hyper-layer.
//!
//! The hyper-layer's weight gradient is `∂w = dyᵀ·x`: 9.4 M values (38 MB) at the tuned
//! settings, from only `16 × 36 864` output gradients and `16 × 256` inputs. Written out, it
//! costs a pass to store, a pass for its norm and a pass for Adam to read, on top of the
//! product itself (docs/performance.md). [`crate::mlp::linear_deferred`] instead leaves
//! the factors in a [`DeferredGrad`], and Adam makes each gradient element inside its update
//! (`adam_step`); the norm that clipping and the fault check need follows from the two
//! factors' Gram matrices, `‖dyᵀx‖² = Σ_bc (x xᵀ)_bc (dy dyᵀ)_bc`.
//!
//! ```
//! use hyperpose_kernels::deferred_grad::OuterGrad;
//! // dy [1×2], x [1×3]: ∂w = dyᵀ·x [2×3].
//! let g = OuterGrad::new(vec![1.0, 2.0, 3.0], vec![1.0, -1.0], 1, 3, 2).unwrap();
//! assert_eq!(g.to_dense(), vec![1.0, 2.0, 3.0, -1.0, -2.0, -3.0]);
//! assert_eq!(g.squared_norm(), 28.0);
//! ```

use std::sync::{Arc, Mutex};

use candle_core::TensorId;
use rayon::prelude::*;

use super::adam_update::AdamCoeffs;

/// `∂w = dyᵀ·x` for a weight `[n×f]`, as `x [nb×f]` and `dy [nb×n]` (f32, row-major).
#[derive(Debug, Clone, PartialEq)]
pub struct OuterGrad {
    x: Vec<f32>,
    dy: Vec<f32>,
    nb: usize,
    f: usize,
    n: usize,
}

impl OuterGrad {
    /// The gradient of a weight `[n×f]` from `x [nb×f]` and `dy [nb×n]`; `None` when the
    /// lengths do not fit those shapes.
    pub fn new(x: Vec<f32>, dy: Vec<f32>, nb: usize, f: usize, n: usize) -> Option<Self> {
        (x.len() == nb * f && dy.len() == nb * n).then_some(OuterGrad { x, dy, nb, f, n })
    }

    /// The weight's shape, `(n, f)`.
    pub fn shape(&self) -> (usize, usize) {
        (self.n, self.f)
    }

    /// `Σ_jk ∂w_jk²` in f64, from the Gram matrices of `x` and `dy` (16 × 16 each at the tuned
    /// batch), summed in a fixed order. NaN or ∞ when any factor element is.
    pub fn squared_norm(&self) -> f64 {
        let nb = self.nb;
        let pairs: Vec<(usize, usize)> = (0..nb).flat_map(|b| (b..nb).map(move |c| (b, c))).collect();
        let terms: Vec<f64> = pairs
            .par_iter()
            .map(|&(b, c)| {
                let (xr, dyr) =
                    (|i: usize| &self.x[i * self.f..][..self.f], |i: usize| &self.dy[i * self.n..][..self.n]);
                let gx = crate::bn::sum2(xr(b), xr(c), |p, q| p * q);
                let gy = crate::bn::sum2(dyr(b), dyr(c), |p, q| p * q);
                // Off the diagonal, (b, c) and (c, b) are equal terms.
                if b == c {
                    gx * gy
                } else {
                    2.0 * gx * gy
                }
            })
            .collect();
        terms.iter().sum()
    }

    /// `∂w [n×f]` written out, each element `Σ_b dy[b, j]·x[b, k]` summed over `b` in order,
    /// one fused multiply-add at a time: the values Adam's update uses.
    pub fn to_dense(&self) -> Vec<f32> {
        let mut out = vec![0.0f32; self.n * self.f];
        if self.f > 0 {
            out.par_chunks_mut(SUB_ROWS * self.f)
                .enumerate()
                .for_each_init(Vec::new, |dyt, (i, rows)| outer_rows(self, i * SUB_ROWS, rows, dyt));
        }
        out
    }
}

/// Where a [`crate::mlp::linear_deferred`] layer leaves its weight's gradient during the
/// backward pass, for the optimiser to take ([`DeferredGrad::take`]). Clones share the slot.
/// A backward pass that finds the slot still full fails: the last pass's gradient was never
/// taken, and the weight would silently not train.
#[derive(Debug, Clone, Default)]
pub struct DeferredGrad(Arc<Mutex<Option<OuterGrad>>>);

impl DeferredGrad {
    /// An empty slot.
    pub fn new() -> Self {
        DeferredGrad::default()
    }

    /// The gradient of the last backward pass, leaving the slot empty.
    pub fn take(&self) -> Option<OuterGrad> {
        self.0.lock().unwrap_or_else(|e| e.into_inner()).take()
    }

    pub(crate) fn put(&self, g: OuterGrad) -> candle_core::Result<()> {
        let mut slot = self.0.lock().unwrap_or_else(|e| e.into_inner());
        if slot.is_some() {
            candle_core::bail!(
                "the hyper-layer's deferred weight gradient from an earlier backward pass was never \
                 taken (take it after each backward pass, Adam::step_with; or apply the layer once per pass)"
            );
        }
        *slot = Some(g);
        Ok(())
    }
}

/// Rows of the weight per parallel task of [`adam_step`].
const ROWS: usize = 48;

/// Rows of the gradient made at a time: 24 rows of 256 are a 24 KB buffer, in L1, and
/// four tiles of the AVX2 kernel (`hyper_linear::outer_rows`).
const SUB_ROWS: usize = 24;

/// Rows `j0..` of `g`'s dense form into `out` (whole rows), as [`OuterGrad::to_dense`];
/// `dyt` is scratch for those rows' `dy`, transposed.
fn outer_rows(g: &OuterGrad, j0: usize, out: &mut [f32], dyt: &mut Vec<f32>) {
    let (nb, f, n) = (g.nb, g.f, g.n);
    #[cfg(target_arch = "x86_64")]
    if crate::hyper_linear::available() {
        let rows = out.len() / f;
        // The kernel reads lanes 0..nb only, so the padding may hold anything.
        let nbp = nb.div_ceil(8) * 8;
        dyt.resize(rows * nbp, 0.0);
        crate::hyper_linear::columns_as_rows(&g.dy, nb, n, j0, rows, nbp, dyt);
        // SAFETY: AVX2/FMA checked; dyt is rows×nbp, x nb×f (OuterGrad::new), out rows×f.
        unsafe { crate::hyper_linear::outer_rows(dyt, nbp, &g.x, nb, f, out) };
        return;
    }
    let _ = dyt;
    for (r, row) in out.chunks_mut(f).enumerate() {
        for (k, o) in row.iter_mut().enumerate() {
            *o = (0..nb).fold(0.0f32, |acc, b| g.dy[b * n + j0 + r].mul_add(g.x[b * f + k], acc));
        }
    }
}

/// The gradients that deferring layers left in `slots` (with their weights' ids, as
/// `hyperpose_train::Adam::step_with` takes them), leaving the slots empty.
pub fn take_deferred<'a>(slots: impl IntoIterator<Item = &'a (TensorId, DeferredGrad)>) -> Vec<(TensorId, OuterGrad)> {
    slots.into_iter().filter_map(|(id, slot)| slot.take().map(|g| (*id, g))).collect()
}

/// Whether Adam's update of a deferred gradient runs its AVX2 kernel here (x86-64 with AVX2 and FMA); elsewhere it
/// works too, on a scalar loop slower than writing the gradient out.
pub fn fused_adam_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        crate::hyper_linear::available()
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// One Adam step of the weight `p` (`[n×f]`, with moments `m` and `v`) on the gradient `g`,
/// in parallel over blocks of rows. Each element's gradient is made where it is used
/// ([`OuterGrad::to_dense`]'s value) and updated as [`AdamCoeffs::update`] does, so the result
/// is the dense step's to the bit, whatever the thread count.
pub fn adam_step(
    g: &OuterGrad,
    p: &mut [f32],
    m: &mut [f32],
    v: &mut [f32],
    c: &AdamCoeffs,
) -> candle_core::Result<()> {
    let (f, n) = (g.f, g.n);
    if p.len() != n * f || m.len() != p.len() || v.len() != p.len() {
        candle_core::bail!(
            "fused adam: a weight of {} values, moments of {} and {}, for a gradient [{n}×{f}]",
            p.len(),
            m.len(),
            v.len()
        );
    }
    if f == 0 {
        return Ok(());
    }
    let block = ROWS * f;
    p.par_chunks_mut(block).zip(m.par_chunks_mut(block)).zip(v.par_chunks_mut(block)).enumerate().for_each_init(
        || (vec![0.0f32; SUB_ROWS * f], Vec::new()),
        |(buf, dyt), (i, ((p, m), v))| {
            // A few rows' gradient at a time into a buffer that stays in L1, then the update
            // over it: the products and the streaming update, interleaved in one tile,
            // overlapped badly (slower than the update of a written-out gradient).
            for (s, ((p, m), v)) in
                p.chunks_mut(SUB_ROWS * f).zip(m.chunks_mut(SUB_ROWS * f)).zip(v.chunks_mut(SUB_ROWS * f)).enumerate()
            {
                let j0 = i * ROWS + s * SUB_ROWS;
                let gb = &mut buf[..p.len()];
                outer_rows(g, j0, gb, dyt);
                c.update_slice(p, m, v, gb);
            }
        },
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(len: usize, seed: f32) -> Vec<f32> {
        (0..len).map(|i| ((i as f32 + seed) * 0.917).sin()).collect()
    }

    /// The dense form is the outer product, and the Gram-matrix norm is its f64 norm.
    #[test]
    fn dense_form_and_norm_are_the_outer_product_s() {
        for &(nb, f, n) in &[(1usize, 1usize, 1usize), (3, 5, 7), (16, 40, 130)] {
            let (x, dy) = (values(nb * f, 1.0), values(nb * n, 2.0));
            let g = OuterGrad::new(x.clone(), dy.clone(), nb, f, n).unwrap();
            assert_eq!(g.shape(), (n, f));
            let dense = g.to_dense();
            let mut want = 0f64;
            for j in 0..n {
                for k in 0..f {
                    let e: f64 = (0..nb).map(|b| f64::from(dy[b * n + j]) * f64::from(x[b * f + k])).sum();
                    assert!((f64::from(dense[j * f + k]) - e).abs() < 1e-5 * (1.0 + e.abs()), "({j}, {k})");
                    want += e * e;
                }
            }
            let got = g.squared_norm();
            assert!((got - want).abs() < 1e-9 * want.max(1e-30), "{got} vs {want}");
        }
        assert!(OuterGrad::new(vec![0.0; 3], vec![0.0; 4], 1, 3, 5).is_none(), "wrong dy length accepted");
    }

    /// The slot hands its gradient over once, and refuses a second before it is taken.
    #[test]
    fn slot_is_emptied_by_take() {
        let slot = DeferredGrad::new();
        assert!(slot.take().is_none());
        let g = OuterGrad::new(vec![1.0], vec![2.0], 1, 1, 1).unwrap();
        slot.clone().put(g.clone()).unwrap();
        assert!(slot.put(g).unwrap_err().to_string().contains("never taken"), "a full slot was overwritten");
        assert_eq!(slot.take().map(|g| g.to_dense()), Some(vec![2.0]));
        assert!(slot.take().is_none());
    }

    /// A weight of the wrong size is an error, not a panic or a partial update.
    #[test]
    fn adam_step_refuses_mismatched_lengths() {
        let g = OuterGrad::new(vec![1.0; 2], vec![1.0; 3], 1, 2, 3).unwrap();
        let c = AdamCoeffs { beta1: 0.9, beta2: 0.999, eps: 1e-8, step: 1e-3, bc2_sqrt: 0.03, gscale: 1.0 };
        let (mut p, mut m, mut v) = (vec![0.5f32; 5], vec![0.0f32; 5], vec![0.0f32; 5]);
        let err = adam_step(&g, &mut p, &mut m, &mut v, &c).unwrap_err().to_string();
        assert!(err.contains("[3×2]"), "{err}");
        assert!(p.iter().all(|&x| x == 0.5));
    }
}
