//! Batch normalisation fused with an optional residual add and an optional ReLU,
//! `y = relu(γ·(x − μ)/√(σ² + ε) + β + residual)`, with a hand-written backward pass.
//!
//! In training mode μ and σ² are the batch statistics (biased variance, as PyTorch normalises
//! with) and the op hands them back so that the caller can update the running statistics; in
//! evaluation mode they are the given running statistics. Statistics are accumulated in f64.
//! `γ` and `β` travel as one `[2, C]` argument (candle custom ops take at most three), so
//! their gradient comes back through a cheap `stack`. The ReLU mask is read from the output
//! (`y > 0`), so nothing but the per-channel statistics is kept for the backward pass.

use std::sync::{Arc, Mutex};

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp2, CustomOp3, DType, Error, Layout, Result, Shape, Tensor, WithDType};
use rayon::prelude::*;

use crate::profile;
use crate::storage::{build_par, cpu_slice, from_vec, with_slice, zero};

/// Per-channel mean and (biased) variance.
#[derive(Debug, Clone, Default)]
pub struct Stats {
    /// Mean per channel.
    pub mean: Vec<f64>,
    /// Biased variance per channel.
    pub var: Vec<f64>,
}

struct BnOp {
    relu: bool,
    eps: f64,
    /// Running statistics in evaluation mode; `None` in training mode.
    fixed: Option<Stats>,
    /// The statistics the forward pass normalised with (shared with the caller).
    used: Arc<Mutex<Option<Stats>>>,
}

/// `(B, C, P)` of an `[B, C, …]` shape.
fn bcp(dims: &[usize]) -> Result<(usize, usize, usize)> {
    if dims.len() < 2 {
        return Err(Error::Msg(format!("batch norm: expected an input [B, C, …], got {dims:?}")));
    }
    Ok((dims[0], dims[1], dims[2..].iter().product()))
}

/// `Σ f(a[i], b[i])` in f64 with eight independent accumulators (a single running sum is
/// bound by the latency of one addition per element).
#[inline]
pub fn sum2<T: WithDType>(a: &[T], b: &[T], f: impl Fn(f64, f64) -> f64) -> f64 {
    let mut acc = [0.0f64; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f64 = ca.remainder().iter().zip(cb.remainder()).map(|(x, y)| f(x.to_f64(), y.to_f64())).sum();
    for (x, y) in ca.zip(cb) {
        for j in 0..8 {
            acc[j] += f(x[j].to_f64(), y[j].to_f64());
        }
    }
    acc.iter().sum::<f64>() + tail
}

fn channel_stats<T: WithDType>(x: &[T], b: usize, c: usize, p: usize) -> Stats {
    let per: Vec<(f64, f64)> = (0..c)
        .into_par_iter()
        .map(|ci| {
            let n = (b * p) as f64;
            let plane = |bi: usize| &x[(bi * c + ci) * p..][..p];
            let sum: f64 = (0..b).map(|bi| sum2(plane(bi), plane(bi), |v, _| v)).sum();
            let mean = sum / n;
            let ss: f64 = (0..b)
                .map(|bi| {
                    sum2(plane(bi), plane(bi), |v, _| {
                        let d = v - mean;
                        d * d
                    })
                })
                .sum();
            (mean, ss / n)
        })
        .collect();
    Stats { mean: per.iter().map(|s| s.0).collect(), var: per.iter().map(|s| s.1).collect() }
}

impl BnOp {
    fn fwd_t<T: WithDType>(&self, x: &[T], dims: &[usize], params: &[T], residual: Option<&[T]>) -> Result<Vec<T>> {
        let _p = profile::scope("bn.fwd");
        let (b, c, p) = bcp(dims)?;
        if params.len() != 2 * c {
            return Err(Error::Msg(format!("batch norm: weight and bias must have {c} entries each")));
        }
        let stats = match &self.fixed {
            Some(s) => s.clone(),
            None => channel_stats(x, b, c, p),
        };
        let scale: Vec<T> =
            (0..c).map(|ci| T::from_f64(params[ci].to_f64() / (stats.var[ci] + self.eps).sqrt())).collect();
        let shift: Vec<T> =
            (0..c).map(|ci| T::from_f64(params[c + ci].to_f64() - stats.mean[ci] * scale[ci].to_f64())).collect();
        let relu = self.relu;
        let z = zero::<T>();
        // Every element is written once, so the output is not zeroed first; one loop per case
        // keeps each of them vectorised.
        let y = build_par(x.len(), p, |i, yp| {
            let (sc, sh) = (scale[i % c], shift[i % c]);
            let xp = &x[i * p..][..p];
            match residual.map(|r| &r[i * p..][..p]) {
                Some(rp) if relu => {
                    for ((y, &x), &r) in yp.iter_mut().zip(xp).zip(rp) {
                        let v = x * sc + sh + r;
                        y.write(if v > z { v } else { z });
                    }
                }
                Some(rp) => {
                    for ((y, &x), &r) in yp.iter_mut().zip(xp).zip(rp) {
                        y.write(x * sc + sh + r);
                    }
                }
                None if relu => {
                    for (y, &x) in yp.iter_mut().zip(xp) {
                        let v = x * sc + sh;
                        y.write(if v > z { v } else { z });
                    }
                }
                None => {
                    for (y, &x) in yp.iter_mut().zip(xp) {
                        y.write(x * sc + sh);
                    }
                }
            }
        });
        *self.used.lock().unwrap_or_else(|e| e.into_inner()) = Some(stats);
        Ok(y)
    }

    fn fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        res: Option<(&CpuStorage, &Layout)>,
    ) -> Result<(CpuStorage, Shape)> {
        if let Some((_, lr)) = res {
            if lr.dims() != l1.dims() {
                return Err(Error::Msg(format!(
                    "batch norm: residual {:?} and input {:?} differ in shape",
                    lr.dims(),
                    l1.dims()
                )));
            }
        }
        let shape = l1.shape().clone();
        match s1 {
            CpuStorage::F32(_) => {
                let r = res.map(|(s, l)| cpu_slice::<f32>(s, l, "batch norm")).transpose()?;
                let y = self.fwd_t(cpu_slice(s1, l1, "batch norm")?, l1.dims(), cpu_slice(s2, l2, "batch norm")?, r)?;
                Ok((CpuStorage::F32(y), shape))
            }
            CpuStorage::F64(_) => {
                let r = res.map(|(s, l)| cpu_slice::<f64>(s, l, "batch norm")).transpose()?;
                let y = self.fwd_t(cpu_slice(s1, l1, "batch norm")?, l1.dims(), cpu_slice(s2, l2, "batch norm")?, r)?;
                Ok((CpuStorage::F64(y), shape))
            }
            s => Err(Error::Msg(format!("batch norm: the fused kernel takes f32 or f64, got {:?}", s.dtype()))),
        }
    }

    /// Gradients of x, `[γ; β]` and the residual (each only where `want_*`).
    fn bwd_t<T: WithDType>(
        &self,
        x: &Tensor,
        params: &Tensor,
        y: &Tensor,
        grad: &Tensor,
        want: [bool; 3],
    ) -> Result<[Option<Tensor>; 3]> {
        let _p = profile::scope("bn.bwd");
        let (b, c, p) = bcp(x.dims())?;
        let stats = self
            .used
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
            .ok_or_else(|| Error::Msg("batch norm backward: the forward pass left no statistics".into()))?;
        let gamma: Vec<f64> = params.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?[..c].to_vec();
        let invstd: Vec<f64> = stats.var.iter().map(|v| 1.0 / (v + self.eps).sqrt()).collect();
        let relu = self.relu;
        with_slice::<T, _>(x, "batch norm backward", |xs| {
            with_slice::<T, _>(y, "batch norm backward", |ys| {
                with_slice::<T, _>(grad, "batch norm backward", |gs| {
                    // The gradient at the pre-ReLU sum.
                    let gz_owned: Option<Vec<T>> = relu.then(|| {
                        build_par(gs.len(), p, |i, d| {
                            for ((d, &g), &y) in d.iter_mut().zip(&gs[i * p..][..p]).zip(&ys[i * p..][..p]) {
                                d.write(if y > zero::<T>() { g } else { zero::<T>() });
                            }
                        })
                    });
                    let gz: &[T] = gz_owned.as_deref().unwrap_or(gs);
                    // Σ gz and Σ gz·(x − μ) per channel.
                    let sums: Vec<(f64, f64)> = (0..c)
                        .into_par_iter()
                        .map(|ci| {
                            let m = stats.mean[ci];
                            let (mut sg, mut sgx) = (0.0, 0.0);
                            for bi in 0..b {
                                let o = (bi * c + ci) * p;
                                let (g, x) = (&gz[o..o + p], &xs[o..o + p]);
                                sg += sum2(g, g, |g, _| g);
                                sgx += sum2(g, x, |g, x| g * (x - m));
                            }
                            (sg, sgx)
                        })
                        .collect();
                    let dx = if want[0] {
                        let n = (b * p) as f64;
                        let train = self.fixed.is_none();
                        // dx = k·(gz − a − (x − μ)·q), per channel.
                        let coef: Vec<(T, T, T, T)> = (0..c)
                            .map(|ci| {
                                let k = gamma[ci] * invstd[ci];
                                let (a, q) = if train {
                                    (sums[ci].0 / n, invstd[ci] * invstd[ci] * sums[ci].1 / n)
                                } else {
                                    (0.0, 0.0)
                                };
                                (T::from_f64(k), T::from_f64(a), T::from_f64(q), T::from_f64(stats.mean[ci]))
                            })
                            .collect();
                        let dx = build_par(xs.len(), p, |i, d| {
                            let (k, a, q, m) = coef[i % c];
                            for ((d, &g), &x) in d.iter_mut().zip(&gz[i * p..][..p]).zip(&xs[i * p..][..p]) {
                                d.write(k * (g - a - (x - m) * q));
                            }
                        });
                        Some(from_vec(dx, x.dims())?)
                    } else {
                        None
                    };
                    let dparams = if want[1] {
                        let mut v: Vec<T> = (0..c).map(|ci| T::from_f64(sums[ci].1 * invstd[ci])).collect();
                        v.extend((0..c).map(|ci| T::from_f64(sums[ci].0)));
                        Some(from_vec(v, &[2, c])?)
                    } else {
                        None
                    };
                    // The residual's gradient is gz itself: hand over the buffer, no copy.
                    let dr =
                        if want[2] { Some(from_vec(gz_owned.unwrap_or_else(|| gs.to_vec()), x.dims())?) } else { None };
                    Ok([dx, dparams, dr])
                })
            })
        })
    }

    fn backward(
        &self,
        x: &Tensor,
        params: &Tensor,
        y: &Tensor,
        grad: &Tensor,
        want: [bool; 3],
    ) -> Result<[Option<Tensor>; 3]> {
        match x.dtype() {
            DType::F32 => self.bwd_t::<f32>(x, params, y, grad, want),
            DType::F64 => self.bwd_t::<f64>(x, params, y, grad, want),
            d => Err(Error::Msg(format!("batch norm backward: unsupported dtype {d:?}"))),
        }
    }
}

impl CustomOp2 for BnOp {
    fn name(&self) -> &'static str {
        "hyperpose-batch-norm"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        self.fwd(s1, l1, s2, l2, None)
    }

    fn bwd(
        &self,
        x: &Tensor,
        params: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let [dx, dp, _] = BnOp::backward(self, x, params, res, grad, [x.track_op(), params.track_op(), false])?;
        Ok((dx, dp))
    }
}

impl CustomOp3 for BnOp {
    fn name(&self) -> &'static str {
        "hyperpose-batch-norm-residual"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.fwd(s1, l1, s2, l2, Some((s3, l3)))
    }

    fn bwd(
        &self,
        x: &Tensor,
        params: &Tensor,
        r: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let [dx, dp, dr] = BnOp::backward(self, x, params, res, grad, [x.track_op(), params.track_op(), r.track_op()])?;
        Ok((dx, dp, dr))
    }
}

fn apply(x: &Tensor, weight: &Tensor, bias: &Tensor, residual: Option<&Tensor>, op: BnOp) -> Result<Tensor> {
    let (_, c, _) = bcp(x.dims())?;
    if weight.dims() != [c] || bias.dims() != [c] {
        return Err(Error::Msg(format!(
            "batch norm: weight {:?} and bias {:?} must be [{c}] for input {:?}",
            weight.dims(),
            bias.dims(),
            x.dims()
        )));
    }
    let params = Tensor::stack(&[weight, bias], 0)?.to_dtype(x.dtype())?;
    let x = x.contiguous()?;
    match residual {
        Some(r) => x.apply_op3(&params, &r.contiguous()?, op),
        None => x.apply_op2(&params, op),
    }
}

/// Training-mode batch norm of `x [B, C, …]` with batch statistics, plus `residual` (same
/// shape) if given, then ReLU if `relu`. Returns the output and the batch mean and biased
/// variance per channel (for the running statistics).
pub fn batch_norm_train(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    residual: Option<&Tensor>,
    relu: bool,
    eps: f64,
) -> Result<(Tensor, Stats)> {
    let used = Arc::new(Mutex::new(None));
    let y = apply(x, weight, bias, residual, BnOp { relu, eps, fixed: None, used: used.clone() })?;
    let stats = used
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .clone()
        .ok_or_else(|| Error::Msg("batch norm: the forward pass left no statistics".into()))?;
    Ok((y, stats))
}

/// Evaluation-mode batch norm of `x [B, C, …]` with the given running statistics, plus
/// `residual` if given, then ReLU if `relu` (differentiable too).
#[allow(clippy::too_many_arguments)]
pub fn batch_norm_eval(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    running_mean: &Tensor,
    running_var: &Tensor,
    residual: Option<&Tensor>,
    relu: bool,
    eps: f64,
) -> Result<Tensor> {
    let read = |t: &Tensor| -> Result<Vec<f64>> { t.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>() };
    let fixed = Stats { mean: read(running_mean)?, var: read(running_var)? };
    let (_, c, _) = bcp(x.dims())?;
    if fixed.mean.len() != c || fixed.var.len() != c {
        return Err(Error::Msg(format!("batch norm: running statistics must have {c} entries")));
    }
    apply(x, weight, bias, residual, BnOp { relu, eps, fixed: Some(fixed), used: Arc::new(Mutex::new(None)) })
}
