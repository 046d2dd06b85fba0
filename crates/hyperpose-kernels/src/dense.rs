//! The IPDF head's dense layers as one fused op with a hand-written backward pass.
//!
//! IPDF scores every query with a 4 × 256 MLP: at batch 16 and 4096 queries each layer's
//! activation is `[65 536 × 256]` (67 MB). candle runs the bias add, the ReLU and their
//! gradients as single-threaded passes over those tensors and accumulates each gradient into
//! a zero-filled copy; [`dense`] does `relu(x Wᵀ + b_img)` as gemms over cache-sized chunks
//! of rows on rayon threads, with the bias add and ReLU in the same pass, and its backward
//! reads the ReLU mask off the layer's own output.
//!
//! The bias is per image (`[B, O]`), so the first layer takes IPDF's image term
//! `feat(features) + rot.bias` as its bias and the embedding as `x`; the hidden layers take
//! their bias broadcast to `[B, O]`. The weight gradient is summed over fixed groups of rows
//! in a fixed order, so results do not depend on the thread count.
//!
//! ```
//! use candle_core::{Device, Tensor};
//! use hyperpose_kernels::dense::dense;
//! let x = Tensor::new(&[[[1f32, 2.0], [3.0, -4.0]]], &Device::Cpu)?; // [B=1, Q=2, I=2]
//! let w = Tensor::new(&[[1f32, 1.0]], &Device::Cpu)?; //               [O=1, I=2]
//! let b = Tensor::new(&[[0.5f32]], &Device::Cpu)?; //                  [B=1, O=1]
//! let y = dense(&x, &w, &b, true)?;
//! assert_eq!(y.to_vec3::<f32>()?, vec![vec![vec![3.5], vec![0.0]]]);
//! # Ok::<(), candle_core::Error>(())
//! ```

use candle_core::{Result as CResult, Tensor, WithDType};
use rayon::prelude::*;

use super::gemm::{self, SendPtr};
use super::storage::with_slice;

/// Rows per chunk: a `[256 × 256]` output block (256 KB in f32) stays in L2.
pub const ROWS: usize = 256;

/// `y [B, Q, O] = act(x [B, Q, I] · wᵀ + bias_b)` with `w [O, I]`, `bias [B, O]` and `act` the
/// ReLU when `relu` holds (the identity otherwise), f32 or f64 on the CPU. Gradients flow to
/// `w` and `bias`, and to `x` when it is tracked.
pub fn dense(x: &Tensor, w: &Tensor, bias: &Tensor, relu: bool) -> CResult<Tensor> {
    let (b, q, i) = x.dims3()?;
    let (o, wi) = w.dims2()?;
    if wi != i || bias.dims() != [b, o] || q == 0 {
        candle_core::bail!(
            "fused dense: shapes x {:?}, w {:?}, bias {:?} do not fit [B,Q,I], [O,I], [B,O]",
            x.dims(),
            w.dims(),
            bias.dims()
        );
    }
    let (x, w, bias) = (x.contiguous()?, w.contiguous()?, bias.contiguous()?);
    x.apply_op3(&w, &bias, DenseOp { b, q, i, o, relu })
}

struct DenseOp {
    b: usize,
    q: usize,
    i: usize,
    o: usize,
    relu: bool,
}

/// (∂x if wanted, ∂w, ∂bias).
type DenseGrads<T> = (Option<Vec<T>>, Vec<T>, Vec<T>);

impl DenseOp {
    fn forward<T: WithDType>(&self, x: &[T], w: &[T], bias: &[T]) -> Vec<T> {
        let (q, ni, no) = (self.q, self.i, self.o);
        let zero = T::from_f64(0.0);
        let mut y = vec![zero; self.b * q * no];
        y.par_chunks_mut(q * no).enumerate().for_each(|(b, yb)| {
            let bias = &bias[b * no..(b + 1) * no];
            yb.par_chunks_mut(ROWS * no).enumerate().for_each(|(c, yc)| {
                let n = yc.len() / no;
                let xc = &x[(b * q + c * ROWS) * ni..(b * q + c * ROWS + n) * ni];
                // SAFETY: yc is n×O, xc n×I, and wᵀ is w (O×I) read column-major.
                unsafe {
                    gemm::single(
                        n,
                        no,
                        ni,
                        yc.as_mut_ptr(),
                        no as isize,
                        xc.as_ptr(),
                        ni as isize,
                        1,
                        w.as_ptr(),
                        1,
                        ni as isize,
                        false,
                        T::from_f64(1.0),
                    )
                };
                for row in yc.chunks_exact_mut(no) {
                    for (v, &bv) in row.iter_mut().zip(bias) {
                        let z = *v + bv;
                        *v = if self.relu && z <= zero { zero } else { z };
                    }
                }
            });
        });
        y
    }

    /// Gradients given the layer's output `y` (its ReLU mask) and `dy`.
    fn backward<T: WithDType>(&self, x: &[T], w: &[T], y: &[T], dy: &[T], want_dx: bool) -> DenseGrads<T> {
        let (nb, q, ni, no) = (self.b, self.q, self.i, self.o);
        let zero = T::from_f64(0.0);
        let one = T::from_f64(1.0);
        let nchunks = q.div_ceil(ROWS);
        // A fixed number of row groups per image (not the thread count): each sums its chunks'
        // weight gradient in order, and the groups are added in order afterwards.
        let groups = nchunks.clamp(1, 4);
        let per_group = nchunks.div_ceil(groups);
        let mut dx = if want_dx { vec![zero; nb * q * ni] } else { Vec::new() };
        let dxp = SendPtr(dx.as_mut_ptr());
        let partial: Vec<(Vec<T>, Vec<T>)> = (0..nb * groups)
            .into_par_iter()
            .map_init(
                || vec![zero; ROWS * no],
                |dz, t| {
                    let (b, grp) = (t / groups, t % groups);
                    let mut dw = vec![zero; no * ni];
                    let mut db = vec![zero; no];
                    let mut first = true;
                    for c in grp * per_group..((grp + 1) * per_group).min(nchunks) {
                        let r0 = b * q + c * ROWS;
                        let n = ROWS.min(q - c * ROWS);
                        let dz = &mut dz[..n * no];
                        for ((d, &g), &v) in dz.iter_mut().zip(&dy[r0 * no..(r0 + n) * no]).zip(&y[r0 * no..]) {
                            *d = if self.relu && v <= zero { zero } else { g };
                        }
                        for row in dz.chunks_exact(no) {
                            for (s, &v) in db.iter_mut().zip(row) {
                                *s += v;
                            }
                        }
                        let xc = &x[r0 * ni..(r0 + n) * ni];
                        // ∂w [O×I] (+)= dzᵀ [O×n] · x [n×I]; dzᵀ is dz read column-major.
                        // SAFETY: dz holds n×O, xc n×I and dw O×I values, row-major.
                        unsafe {
                            gemm::single(
                                no,
                                ni,
                                n,
                                dw.as_mut_ptr(),
                                ni as isize,
                                dz.as_ptr(),
                                1,
                                no as isize,
                                xc.as_ptr(),
                                ni as isize,
                                1,
                                !first,
                                one,
                            )
                        };
                        first = false;
                        if want_dx {
                            // ∂x [n×I] = dz [n×O] · w [O×I], into rows r0..r0+n (this task's
                            // own rows).
                            // SAFETY: dx has nb·q×I values; rows r0..r0+n are written by this
                            // task only.
                            unsafe {
                                gemm::single(
                                    n,
                                    ni,
                                    no,
                                    dxp.ptr().add(r0 * ni),
                                    ni as isize,
                                    dz.as_ptr(),
                                    no as isize,
                                    1,
                                    w.as_ptr(),
                                    ni as isize,
                                    1,
                                    false,
                                    one,
                                )
                            };
                        }
                    }
                    (dw, db)
                },
            )
            .collect();
        // One parallel pass over blocks of ∂w, each adding the tasks' partials in task order.
        const BLOCK: usize = 4096;
        let mut dw = vec![zero; no * ni];
        dw.par_chunks_mut(BLOCK).enumerate().for_each(|(k, a)| {
            for (pw, _) in &partial {
                a.iter_mut().zip(&pw[k * BLOCK..]).for_each(|(a, &v)| *a += v);
            }
        });
        let mut db = vec![zero; nb * no];
        for (t, (_, pb)) in partial.iter().enumerate() {
            let b = t / groups;
            db[b * no..(b + 1) * no].iter_mut().zip(pb).for_each(|(a, &v)| *a += v);
        }
        (want_dx.then_some(dx), dw, db)
    }
}

fused_op3!(DenseOp {
    name: "fused-dense",
    label: "fused dense",
    regions: ("dense.fwd", "dense.bwd"),
    shape: |op| (op.b, op.q, op.o),
});

impl DenseOp {
    /// The backward pass that `CustomOp3::bwd` runs: the input tensors' gradients from the
    /// output's.
    fn tensor_backward(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> CResult<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let want_dx = x.track_op();
        fn run<T: WithDType>(
            op: &DenseOp,
            x: &Tensor,
            w: &Tensor,
            res: &Tensor,
            grad: &Tensor,
            want_dx: bool,
        ) -> CResult<DenseGrads<T>> {
            with_slice::<T, _>(x, "fused op backward", |x| {
                with_slice::<T, _>(w, "fused op backward", |w| {
                    with_slice::<T, _>(res, "fused op backward", |y| {
                        with_slice::<T, _>(grad, "fused op backward", |g| Ok(op.backward(x, w, y, g, want_dx)))
                    })
                })
            })
        }
        let dev = w.device();
        macro_rules! finish {
            ($t:ty) => {{
                let (dx, dw, db) = run::<$t>(self, x, w, res, grad, want_dx)?;
                let dx = match dx {
                    Some(v) => Some(Tensor::from_vec(v, x.shape(), dev)?),
                    None => None,
                };
                (dx, Tensor::from_vec(dw, w.shape(), dev)?, Tensor::from_vec(db, bias.shape(), dev)?)
            }};
        }
        let (dx, dw, db) = match w.dtype() {
            candle_core::DType::F32 => finish!(f32),
            candle_core::DType::F64 => finish!(f64),
            d => candle_core::bail!("fused dense: f32 or f64 only, got {d:?}"),
        };
        Ok((dx, Some(dw), Some(db)))
    }
}
