//! 2-D max pooling (PyTorch semantics: floor mode, −∞ padding) with a saved argmax and an
//! exact backward pass.
//!
//! Each output's gradient goes to the one input its forward pass selected. Ties follow
//! PyTorch's rule: the first maximum in row-major window order wins (a later equal value does
//! not replace it), so a tied input gets the whole gradient and the others none — unlike
//! `hyperpose_model::pool::max_pool2d`, which shares it; the totals agree. Parallel over image planes.

use std::sync::Mutex;

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp1, DType, Error, Layout, Result, Shape, Tensor, WithDType};
use rayon::prelude::*;

use crate::profile;
use crate::storage::{cpu_slice, from_vec, with_slice, zero};

struct MaxPoolOp {
    kernel: usize,
    stride: usize,
    padding: usize,
    /// Per output, the index inside its plane of the input it took.
    argmax: Mutex<Vec<u32>>,
}

/// `(planes, H, W, Ho, Wo)` for `[B, C, H, W]`.
fn geom(dims: &[usize], k: usize, s: usize, p: usize) -> Result<(usize, usize, usize, usize, usize)> {
    let &[b, c, h, w] = dims else {
        return Err(Error::Msg(format!("max pool: expected an input [B, C, H, W], got {dims:?}")));
    };
    if k == 0 || s == 0 || 2 * p > k || h + 2 * p < k || w + 2 * p < k {
        return Err(Error::Msg(format!(
            "max pool: kernel {k}, stride {s}, padding {p} do not fit input {dims:?} (needs stride ≥ 1, padding ≤ kernel/2 and the padded input at least the kernel)"
        )));
    }
    if h * w > u32::MAX as usize {
        return Err(Error::Msg(format!("max pool: image planes of {h}×{w} are too large")));
    }
    Ok((b * c, h, w, (h + 2 * p - k) / s + 1, (w + 2 * p - k) / s + 1))
}

impl MaxPoolOp {
    fn fwd_t<T: WithDType>(&self, x: &[T], dims: &[usize]) -> Result<Vec<T>> {
        let _p = profile::scope("maxpool.fwd");
        let (k, s, p) = (self.kernel, self.stride, self.padding);
        let (planes, h, w, ho, wo) = geom(dims, k, s, p)?;
        let mut y = vec![zero::<T>(); planes * ho * wo];
        let mut arg = vec![0u32; planes * ho * wo];
        y.par_chunks_mut(ho * wo).zip(arg.par_chunks_mut(ho * wo)).enumerate().for_each(|(i, (yp, ap))| {
            let xp = &x[i * h * w..][..h * w];
            for oy in 0..ho {
                let y0 = (oy * s).saturating_sub(p);
                let y1 = (oy * s + k - p).min(h);
                for ox in 0..wo {
                    let x0 = (ox * s).saturating_sub(p);
                    let x1 = (ox * s + k - p).min(w);
                    // padding ≤ k/2 puts at least one input in every window.
                    let mut best = y0 * w + x0;
                    let mut bv = xp[best];
                    for iy in y0..y1 {
                        for (ix, &v) in xp[iy * w + x0..iy * w + x1].iter().enumerate() {
                            // Selects, not a branch: which input wins is data, and a branch
                            // mispredicts on it (docs/performance.md, "Figures behind the kernels").
                            let gt = v > bv;
                            bv = if gt { v } else { bv };
                            best = if gt { iy * w + x0 + ix } else { best };
                        }
                    }
                    yp[oy * wo + ox] = bv;
                    ap[oy * wo + ox] = best as u32;
                }
            }
        });
        *self.argmax.lock().unwrap_or_else(|e| e.into_inner()) = arg;
        Ok(y)
    }

    fn bwd_t<T: WithDType>(&self, x: &Tensor, grad: &Tensor) -> Result<Tensor> {
        let _p = profile::scope("maxpool.bwd");
        let (planes, h, w, ho, wo) = geom(x.dims(), self.kernel, self.stride, self.padding)?;
        let arg = self.argmax.lock().unwrap_or_else(|e| e.into_inner());
        if arg.len() != planes * ho * wo {
            return Err(Error::Msg("max pool backward: the forward pass left no argmax".into()));
        }
        let dx = with_slice::<T, _>(grad, "max pool backward", |g| {
            let mut dx = vec![zero::<T>(); planes * h * w];
            dx.par_chunks_mut(h * w).enumerate().for_each(|(i, d)| {
                let o = i * ho * wo;
                for (&a, &g) in arg[o..o + ho * wo].iter().zip(&g[o..o + ho * wo]) {
                    d[a as usize] += g;
                }
            });
            Ok(dx)
        })?;
        from_vec(dx, x.dims())
    }
}

impl CustomOp1 for MaxPoolOp {
    fn name(&self) -> &'static str {
        "hyperpose-max-pool2d"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (_, _, _, ho, wo) = geom(l.dims(), self.kernel, self.stride, self.padding)?;
        let shape = Shape::from((l.dims()[0], l.dims()[1], ho, wo));
        match s {
            CpuStorage::F32(_) => Ok((CpuStorage::F32(self.fwd_t(cpu_slice(s, l, "max pool")?, l.dims())?), shape)),
            CpuStorage::F64(_) => Ok((CpuStorage::F64(self.fwd_t(cpu_slice(s, l, "max pool")?, l.dims())?), shape)),
            s => Err(Error::Msg(format!("max pool: the fused kernel takes f32 or f64, got {:?}", s.dtype()))),
        }
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        if !x.track_op() {
            return Ok(None);
        }
        match x.dtype() {
            DType::F32 => self.bwd_t::<f32>(x, grad).map(Some),
            DType::F64 => self.bwd_t::<f64>(x, grad).map(Some),
            d => Err(Error::Msg(format!("max pool backward: unsupported dtype {d:?}"))),
        }
    }
}

/// Max pooling of `x [B, C, H, W]` (f32 or f64 on the CPU) over `kernel`² windows with
/// `stride` and symmetric −∞ `padding` (at most `kernel / 2`, as PyTorch requires).
pub fn max_pool2d(x: &Tensor, kernel: usize, stride: usize, padding: usize) -> Result<Tensor> {
    geom(x.dims(), kernel, stride, padding)?;
    x.contiguous()?.apply_op1(MaxPoolOp { kernel, stride, padding, argmax: Mutex::new(Vec::new()) })
}
