//! Adam with the update fused into one in-place loop over each parameter's storage.
//!
//! candle's `AdamW` builds about ten temporary tensors per parameter per step and took a
//! third of a ResNet-18 training step on the reference machine (§8 of the reference). On the
//! CPU this optimiser keeps the moments as plain vectors and updates parameter, first and
//! second moment in one pass (parallel over chunks) through candle's `InplaceOp1`, writing the
//! parameter's storage in place. On other devices it falls back to generic tensor ops, with
//! the same arithmetic (PyTorch's `Adam`, no weight decay).
//!
//! [`Adam::grad_norm`] gives the global gradient norm that training checks for NaN/∞ and
//! clips with; [`Adam::step_scaled`] folds the clipping factor into the fused update.
//!
//! A layer may leave its weight's gradient as the two factors of an outer product instead of
//! in the gradient store (the hyper-layer, [`hyperpose_kernels::deferred_grad`]): [`Adam::grad_norm_with`]
//! and [`Adam::step_with`] take those too, make each gradient element inside the update and
//! move the weight exactly as the written-out gradient would.
//!
//! # Reduction order
//!
//! The update is elementwise, so rayon's chunking cannot change it. The gradient norm is a
//! reduction: it sums fixed [`CHUNK`]-sized pieces (in f64) in parallel and then adds the
//! partial sums in chunk order, so its value does not depend on the thread count or on how
//! rayon splits the work.

use std::cell::RefCell;
use std::collections::HashMap;

use candle_core::backprop::GradStore;
use candle_core::{CpuStorage, DType, Device, InplaceOp1, Layout, Result as CResult, Tensor, TensorId, Var};
use rayon::prelude::*;

use hyperpose_kernels::adam_update::AdamCoeffs;
use hyperpose_kernels::deferred_grad::OuterGrad;
use hyperpose_model::error::{ModelError, Result};

/// Adam's hyper-parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamConfig {
    /// β₁ (0.9).
    pub beta1: f64,
    /// β₂ (0.999).
    pub beta2: f64,
    /// ε (1e-8, added to √v̂ as PyTorch does).
    pub eps: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        AdamConfig { beta1: 0.9, beta2: 0.999, eps: 1e-8 }
    }
}

enum Moments {
    Cpu(Vec<f32>, Vec<f32>),
    Device(Tensor, Tensor),
}

/// The optimiser: parameters, their moments and the step count.
pub struct Adam {
    params: Vec<(String, Var)>,
    /// Per-parameter multiplier of the step's learning rate ([`Adam::set_lr_scale`]).
    lr_scales: Vec<f64>,
    moments: Vec<Moments>,
    step: u64,
    cfg: AdamConfig,
}

struct FusedStep<'a> {
    grad: &'a [f32],
    m: RefCell<&'a mut [f32]>,
    v: RefCell<&'a mut [f32]>,
    c: AdamCoeffs,
}

const CHUNK: usize = 1 << 14;

/// The parameter's values, which the fused updates write in place: contiguous f32 only.
fn param_slice<'s>(storage: &'s mut CpuStorage, layout: &Layout) -> CResult<&'s mut [f32]> {
    let (start, end) = layout
        .contiguous_offsets()
        .ok_or_else(|| candle_core::Error::Msg("fused adam: parameter is not contiguous".into()))?;
    match storage {
        CpuStorage::F32(v) => Ok(&mut v[start..end]),
        _ => candle_core::bail!("fused adam: parameters must be f32"),
    }
}

/// One chunk of (parameter, gradient, first moment, second moment), as rayon's zips nest them.
type AdamChunk<'a> = (((&'a mut [f32], &'a [f32]), &'a mut [f32]), &'a mut [f32]);

impl InplaceOp1 for FusedStep<'_> {
    fn name(&self) -> &'static str {
        "fused-adam"
    }

    fn cpu_fwd(&self, storage: &mut CpuStorage, layout: &Layout) -> CResult<()> {
        let p = param_slice(storage, layout)?;
        let mut m = self.m.borrow_mut();
        let mut v = self.v.borrow_mut();
        if p.len() != self.grad.len() || p.len() != m.len() {
            candle_core::bail!("fused adam: parameter, gradient and moment lengths differ");
        }
        let c = self.c;
        let update = |(((p, g), m), v): AdamChunk<'_>| c.update_slice(p, m, v, g);
        if p.len() >= 2 * CHUNK {
            p.par_chunks_mut(CHUNK)
                .zip(self.grad.par_chunks(CHUNK))
                .zip(m.par_chunks_mut(CHUNK))
                .zip(v.par_chunks_mut(CHUNK))
                .for_each(update);
        } else {
            update((((p, self.grad), &mut m[..]), &mut v[..]));
        }
        Ok(())
    }
}

/// A parameter's gradient: in the [`GradStore`], or left as factors by its layer.
enum Grad<'a> {
    Tensor(&'a Tensor),
    Outer(&'a OuterGrad),
}

/// `var`'s gradient in `grads`, else among `deferred`.
fn grad_of<'a>(grads: &'a GradStore, deferred: &'a [(TensorId, OuterGrad)], var: &Var) -> Option<Grad<'a>> {
    if let Some(g) = grads.get(var.as_tensor()) {
        return Some(Grad::Tensor(g));
    }
    let id = var.as_tensor().id();
    deferred.iter().find(|(i, _)| *i == id).map(|(_, o)| Grad::Outer(o))
}

/// The update of a parameter whose gradient is an [`OuterGrad`], in place.
struct OuterStep<'a> {
    grad: &'a OuterGrad,
    m: RefCell<&'a mut [f32]>,
    v: RefCell<&'a mut [f32]>,
    c: AdamCoeffs,
}

impl InplaceOp1 for OuterStep<'_> {
    fn name(&self) -> &'static str {
        "fused-adam-outer"
    }

    fn cpu_fwd(&self, storage: &mut CpuStorage, layout: &Layout) -> CResult<()> {
        let p = param_slice(storage, layout)?;
        let (mut m, mut v) = (self.m.borrow_mut(), self.v.borrow_mut());
        hyperpose_kernels::deferred_grad::adam_step(self.grad, p, &mut m, &mut v, &self.c)
    }
}

impl Adam {
    /// An optimiser for `params` (name, variable), moments at zero.
    pub fn new(params: Vec<(String, Var)>, cfg: AdamConfig) -> Result<Self> {
        let moments = params
            .iter()
            .map(|(_, v)| -> Result<Moments> {
                // The fused update is written for f32; other types (f64 reference runs) take the
                // generic tensor path, which does the same arithmetic.
                Ok(match v.device() {
                    Device::Cpu if v.dtype() == DType::F32 => {
                        Moments::Cpu(vec![0.0; v.elem_count()], vec![0.0; v.elem_count()])
                    }
                    _ => Moments::Device(v.zeros_like()?, v.zeros_like()?),
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let lr_scales = vec![1.0; params.len()];
        Ok(Adam { params, lr_scales, moments, step: 0, cfg })
    }

    /// Trains the parameters whose names start with `prefix` at `scale` times the learning
    /// rate given to each step (a parameter group, as PyTorch's optimisers have); returns how
    /// many parameters that covers. The scale is not part of the optimiser's state: a resumed
    /// run sets it again from its configuration.
    pub fn set_lr_scale(&mut self, prefix: &str, scale: f64) -> usize {
        let mut n = 0;
        for ((name, _), s) in self.params.iter().zip(self.lr_scales.iter_mut()) {
            if name.starts_with(prefix) {
                *s = scale;
                n += 1;
            }
        }
        n
    }

    /// Number of steps taken.
    pub fn step_count(&self) -> u64 {
        self.step
    }

    /// One Adam step with learning rate `lr`; parameters without a gradient are left alone
    /// (their moments too, as PyTorch does).
    pub fn step(&mut self, grads: &GradStore, lr: f64) -> Result<()> {
        self.step_scaled(grads, lr, 1.0)
    }

    /// The global L2 norm of the gradients of this optimiser's parameters (those that have
    /// one), accumulated in f64 in a fixed order (see the module documentation). NaN or ∞
    /// when any gradient element is.
    pub fn grad_norm(&self, grads: &GradStore) -> Result<f64> {
        self.grad_norm_with(grads, &[])
    }

    /// [`Adam::grad_norm`] counting `deferred` too: the gradients that a layer left as
    /// factors instead of in `grads` ([`hyperpose_kernels::deferred_grad`]), each given with its weight's
    /// [`TensorId`]; their squared norms come from the factors' Gram matrices.
    ///
    /// A deferred gradient whose norm passes f32's range counts as ∞ (only past it can an
    /// element overflow), so that the fault check stops where it would on an overflowed one. An error when a deferred gradient belongs to no parameter, to one
    /// with a gradient in `grads` too, or to a weight of another shape.
    pub fn grad_norm_with(&self, grads: &GradStore, deferred: &[(TensorId, OuterGrad)]) -> Result<f64> {
        self.check_deferred(grads, deferred)?;
        let mut total = 0f64;
        for (_, var) in &self.params {
            let g = match grad_of(grads, deferred, var) {
                Some(Grad::Tensor(g)) => g,
                Some(Grad::Outer(o)) => {
                    // The Gram sum may round just below 0 where dyᵀx cancels (NaN stays NaN).
                    let sq = o.squared_norm();
                    let sq = if sq < 0.0 { 0.0 } else { sq };
                    total += if sq.sqrt() >= f64::from(f32::MAX) { f64::INFINITY } else { sq };
                    continue;
                }
                None => continue,
            };
            total += match var.device() {
                Device::Cpu if g.dtype() == DType::F32 => {
                    hyperpose_kernels::storage::with_slice::<f32, _>(g, "adam", |gs| {
                        // Eight accumulators (batch norm's `sum2`): one running sum waits on the
                        // adder's latency for each of the millions of gradients.
                        let partial = |c: &[f32]| hyperpose_kernels::bn::sum2(c, c, |x, _| x * x);
                        Ok(if gs.len() >= 2 * CHUNK {
                            let parts: Vec<f64> = gs.par_chunks(CHUNK).map(partial).collect();
                            parts.iter().sum::<f64>()
                        } else {
                            partial(gs)
                        })
                    })?
                }
                _ => g.to_dtype(DType::F64)?.sqr()?.sum_all()?.to_scalar::<f64>()?,
            };
        }
        Ok(total.sqrt())
    }

    /// [`Adam::step`] on the gradients multiplied by `scale` (the clipping factor).
    pub fn step_scaled(&mut self, grads: &GradStore, lr: f64, scale: f64) -> Result<()> {
        self.step_with(grads, &[], lr, scale)
    }

    /// [`Adam::step_scaled`] with the `deferred` gradients of [`Adam::grad_norm_with`] as
    /// well. On the CPU each deferred gradient element is made inside the update and never
    /// stored ([`hyperpose_kernels::deferred_grad`]); the step is the one its dense gradient would give.
    pub fn step_with(
        &mut self,
        grads: &GradStore,
        deferred: &[(TensorId, OuterGrad)],
        lr: f64,
        scale: f64,
    ) -> Result<()> {
        self.check_deferred(grads, deferred)?;
        self.step += 1;
        let t = self.step as i32;
        let bc1 = 1.0 - self.cfg.beta1.powi(t);
        let bc2 = 1.0 - self.cfg.beta2.powi(t);
        for (((_, var), mom), &lr_scale) in self.params.iter().zip(self.moments.iter_mut()).zip(&self.lr_scales) {
            let Some(grad) = grad_of(grads, deferred, var) else { continue };
            let lr = lr * lr_scale;
            let coeffs = AdamCoeffs {
                beta1: self.cfg.beta1 as f32,
                beta2: self.cfg.beta2 as f32,
                eps: self.cfg.eps as f32,
                step: lr as f32 / bc1 as f32,
                bc2_sqrt: bc2.sqrt() as f32,
                gscale: scale as f32,
            };
            match (mom, grad) {
                (Moments::Cpu(m, v), Grad::Tensor(g)) => {
                    hyperpose_kernels::storage::with_slice::<f32, _>(g, "adam", |gs| {
                        let op =
                            FusedStep { grad: gs, m: RefCell::new(&mut m[..]), v: RefCell::new(&mut v[..]), c: coeffs };
                        var.as_tensor().inplace_op1(&op)
                    })?;
                }
                (Moments::Cpu(m, v), Grad::Outer(o)) => {
                    let op = OuterStep { grad: o, m: RefCell::new(&mut m[..]), v: RefCell::new(&mut v[..]), c: coeffs };
                    var.as_tensor().inplace_op1(&op)?;
                }
                (Moments::Device(m, v), grad) => {
                    let dense;
                    let g = match grad {
                        Grad::Tensor(g) => g,
                        Grad::Outer(o) => {
                            dense = Tensor::from_vec(o.to_dense(), o.shape(), var.device())?.to_dtype(var.dtype())?;
                            &dense
                        }
                    };
                    let (b1, b2) = (self.cfg.beta1, self.cfg.beta2);
                    let scaled;
                    let g = if scale == 1.0 {
                        g
                    } else {
                        scaled = (g * scale)?;
                        &scaled
                    };
                    let nm = ((&*m * b1)? + (g * (1.0 - b1))?)?;
                    let nv = ((&*v * b2)? + (g.sqr()? * (1.0 - b2))?)?;
                    let denom = ((nv.sqrt()? / bc2.sqrt())? + self.cfg.eps)?;
                    let upd = ((&nm / &denom)? * (lr / bc1))?;
                    var.set(&(var.as_tensor() - upd)?)?;
                    // Detached: the gradient carries the step's graph, and moments built from
                    // it would keep every step's activations alive.
                    *m = nm.detach();
                    *v = nv.detach();
                }
            }
        }
        Ok(())
    }

    /// That every deferred gradient belongs to one of this optimiser's parameters, of its
    /// shape, and that the parameter has no gradient in `grads` as well.
    fn check_deferred(&self, grads: &GradStore, deferred: &[(TensorId, OuterGrad)]) -> Result<()> {
        for (id, o) in deferred {
            let Some((name, var)) = self.params.iter().find(|(_, v)| v.as_tensor().id() == *id) else {
                return Err(ModelError::Invalid("a deferred gradient belongs to no parameter of the optimiser".into()));
            };
            let (n, f) = o.shape();
            if var.dims() != [n, f] {
                return Err(ModelError::Invalid(format!(
                    "the deferred gradient of `{name}` is [{n}×{f}], the parameter {:?}",
                    var.dims()
                )));
            }
            if grads.get(var.as_tensor()).is_some() {
                return Err(ModelError::Invalid(format!("`{name}` has a gradient in the store and a deferred one")));
            }
        }
        Ok(())
    }

    /// The moments as tensors named `m.<param>` and `v.<param>` (for checkpoints).
    pub fn state_tensors(&self) -> Result<HashMap<String, Tensor>> {
        let mut out = HashMap::new();
        for ((name, var), mom) in self.params.iter().zip(&self.moments) {
            let (m, v) = match mom {
                Moments::Cpu(m, v) => (
                    Tensor::from_slice(m, var.shape(), &Device::Cpu)?,
                    Tensor::from_slice(v, var.shape(), &Device::Cpu)?,
                ),
                Moments::Device(m, v) => (m.clone(), v.clone()),
            };
            out.insert(format!("m.{name}"), m);
            out.insert(format!("v.{name}"), v);
        }
        Ok(out)
    }

    /// Restores moments (from [`Adam::state_tensors`]) and the step count.
    pub fn load_state(&mut self, path: &std::path::Path, tensors: &HashMap<String, Tensor>, step: u64) -> Result<()> {
        let mut new = Vec::with_capacity(self.params.len());
        for ((name, var), mom) in self.params.iter().zip(&self.moments) {
            let mut pair = Vec::with_capacity(2);
            for prefix in ["m", "v"] {
                let key = format!("{prefix}.{name}");
                let t = tensors.get(&key).ok_or_else(|| ModelError::MissingTensor {
                    path: path.to_path_buf(),
                    name: key.clone(),
                    found: tensors.len(),
                })?;
                if t.dims() != var.dims() {
                    return Err(ModelError::ShapeMismatch {
                        path: path.to_path_buf(),
                        name: key,
                        expected: var.dims().to_vec(),
                        found: t.dims().to_vec(),
                    });
                }
                pair.push(t.to_dtype(var.dtype())?);
            }
            let (v, m) = (pair.pop().expect("two"), pair.pop().expect("two"));
            new.push(match mom {
                Moments::Cpu(..) => Moments::Cpu(m.flatten_all()?.to_vec1()?, v.flatten_all()?.to_vec1()?),
                Moments::Device(..) => Moments::Device(m.to_device(var.device())?, v.to_device(var.device())?),
            });
        }
        self.moments = new;
        self.step = step;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The fused CPU update equals the textbook Adam update computed with tensor ops.
    #[test]
    fn fused_step_matches_reference_formula() {
        let n = 40_000; // above the parallel threshold
        let p0: Vec<f32> = (0..n).map(|i| ((i as f32) * 0.37).sin()).collect();
        let var = Var::from_slice(&p0, n, &Device::Cpu).unwrap();
        let mut adam = Adam::new(vec![("p".into(), var.clone())], AdamConfig::default()).unwrap();
        let target =
            Tensor::from_vec((0..n).map(|i| ((i as f32) * 0.11).cos()).collect::<Vec<f32>>(), n, &Device::Cpu).unwrap();
        let (mut m, mut v, mut p) = (vec![0f64; n], vec![0f64; n], p0.iter().map(|&x| x as f64).collect::<Vec<_>>());
        for t in 1..=3 {
            let loss = (var.as_tensor() - &target).unwrap().sqr().unwrap().sum_all().unwrap();
            let grads = loss.backward().unwrap();
            let g: Vec<f32> = grads.get(var.as_tensor()).unwrap().to_vec1().unwrap();
            let lr = 1e-2 * t as f64;
            adam.step(&grads, lr).unwrap();
            let (bc1, bc2) = (1.0 - 0.9f64.powi(t), 1.0 - 0.999f64.powi(t));
            for i in 0..n {
                let gi = g[i] as f64;
                m[i] = 0.9 * m[i] + 0.1 * gi;
                v[i] = 0.999 * v[i] + 0.001 * gi * gi;
                p[i] -= lr * (m[i] / bc1) / ((v[i] / bc2).sqrt() + 1e-8);
            }
        }
        let got: Vec<f32> = var.as_tensor().to_vec1().unwrap();
        let worst = got.iter().zip(&p).map(|(a, b)| (*a as f64 - b).abs()).fold(0.0, f64::max);
        assert!(worst < 1e-5, "max deviation {worst}");
        assert_eq!(adam.step_count(), 3);
    }

    /// A parameter group's scale multiplies its learning rate on both paths (fused f32 and
    /// generic f64), and only for the names under the prefix.
    #[test]
    fn lr_scale_multiplies_the_step_of_its_group_only() {
        for dtype in [DType::F32, DType::F64] {
            let n = 64;
            let start = Tensor::from_vec((0..n).map(|i| (i as f64 * 0.3).sin()).collect::<Vec<f64>>(), n, &Device::Cpu)
                .and_then(|t| t.to_dtype(dtype))
                .unwrap();
            let vars = [(); 3].map(|_| Var::from_tensor(&start).unwrap());
            let names = ["backbone.conv1.weight", "head.w1.weight", "head.w2.weight"];
            let params = names.iter().zip(&vars).map(|(n, v)| (n.to_string(), v.clone())).collect();
            let mut adam = Adam::new(params, AdamConfig::default()).unwrap();
            assert_eq!(adam.set_lr_scale("head.", 0.25), 2);
            let before: Vec<Vec<f64>> =
                vars.iter().map(|v| v.as_tensor().to_dtype(DType::F64).unwrap().to_vec1().unwrap()).collect();
            // The same loss on each parameter, so that unscaled they would move alike.
            let loss = vars
                .iter()
                .map(|v| v.as_tensor().sqr().unwrap().sum_all().unwrap())
                .reduce(|x, y| (x + y).unwrap())
                .unwrap();
            adam.step(&loss.backward().unwrap(), 1e-2).unwrap();
            let moved: Vec<f64> = vars
                .iter()
                .zip(&before)
                .map(|(v, b)| {
                    let after: Vec<f64> = v.as_tensor().to_dtype(DType::F64).unwrap().to_vec1().unwrap();
                    after.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max)
                })
                .collect();
            // Adam's first step moves each weight by lr · g/(|g| + ε) ≈ lr.
            assert!((moved[0] - 1e-2).abs() < 1e-6, "{dtype:?}: unscaled step {}", moved[0]);
            for m in &moved[1..] {
                assert!((m - 0.25e-2).abs() < 1e-6, "{dtype:?}: scaled step {m} against {}", moved[0]);
            }
        }
    }

    /// The generic path (here an f64 parameter on the CPU; on CUDA every parameter) does the
    /// same update, and its moments keep nothing of the step's graph: candle's gradients are
    /// tracked tensors, and moments built from them held every step's activations alive.
    #[test]
    fn generic_step_matches_reference_formula_and_drops_the_graph() {
        let n = 1000;
        let p0: Vec<f64> = (0..n).map(|i| ((i as f64) * 0.37).sin()).collect();
        let var = Var::from_slice(&p0, n, &Device::Cpu).unwrap();
        let mut adam = Adam::new(vec![("p".into(), var.clone())], AdamConfig::default()).unwrap();
        assert!(matches!(adam.moments[0], Moments::Device(..)), "f64 takes the generic path");
        let target =
            Tensor::from_vec((0..n).map(|i| ((i as f64) * 0.11).cos()).collect::<Vec<f64>>(), n, &Device::Cpu).unwrap();
        let (mut m, mut v, mut p) = (vec![0f64; n], vec![0f64; n], p0.clone());
        for t in 1..=3 {
            // A loss through an op whose derivative reads the variable (as a layer's weight
            // gradient reads the activations), so that the gradient is tracked.
            let loss = (var.as_tensor().sqr().unwrap() - &target).unwrap().sqr().unwrap().sum_all().unwrap();
            let grads = loss.backward().unwrap();
            let gt = grads.get(var.as_tensor()).unwrap();
            assert!(gt.track_op(), "the gradient is part of the graph (else this test shows nothing)");
            let g: Vec<f64> = gt.to_vec1().unwrap();
            let lr = 1e-2 * t as f64;
            adam.step(&grads, lr).unwrap();
            let (bc1, bc2) = (1.0 - 0.9f64.powi(t), 1.0 - 0.999f64.powi(t));
            for i in 0..n {
                m[i] = 0.9 * m[i] + 0.1 * g[i];
                v[i] = 0.999 * v[i] + 0.001 * g[i] * g[i];
                p[i] -= lr * (m[i] / bc1) / ((v[i] / bc2).sqrt() + 1e-8);
            }
        }
        let got: Vec<f64> = var.as_tensor().to_vec1().unwrap();
        let worst = got.iter().zip(&p).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        assert!(worst < 1e-12, "max deviation {worst}");
        let state = adam.state_tensors().unwrap();
        assert!(!state["m.p"].track_op() && !state["v.p"].track_op(), "the moments hold the step's graph");
    }

    /// The gradient norm equals the f64 norm of the gradient, and is the same whatever the
    /// thread count; a clipped step equals a step on the scaled gradient.
    #[test]
    fn grad_norm_is_exact_and_clipping_scales_the_gradient() {
        let n = 50_000;
        let p0: Vec<f32> = (0..n).map(|i| ((i as f32) * 0.21).sin()).collect();
        let make = || Var::from_slice(&p0, n, &Device::Cpu).unwrap();
        let loss_of = |var: &Var| (var.as_tensor().sqr().unwrap() * 1.5).unwrap().sum_all().unwrap();
        let (va, vb) = (make(), make());
        let mut a = Adam::new(vec![("p".into(), va.clone())], AdamConfig::default()).unwrap();
        let mut b = Adam::new(vec![("p".into(), vb.clone())], AdamConfig::default()).unwrap();
        let ga = loss_of(&va).backward().unwrap();
        let want = p0.iter().map(|&x| (3.0 * f64::from(x)).powi(2)).sum::<f64>().sqrt();
        let got = a.grad_norm(&ga).unwrap();
        assert!((got - want).abs() < 1e-9 * want, "{got} vs {want}");
        let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        assert_eq!(one.install(|| a.grad_norm(&ga).unwrap()).to_bits(), got.to_bits());
        // Clipped update with factor 0.25 vs an update on a loss a quarter as steep.
        a.step_scaled(&ga, 1e-2, 0.25).unwrap();
        let gb = (loss_of(&vb) * 0.25).unwrap().backward().unwrap();
        b.step(&gb, 1e-2).unwrap();
        let (pa, pb): (Vec<f32>, Vec<f32>) = (va.as_tensor().to_vec1().unwrap(), vb.as_tensor().to_vec1().unwrap());
        let worst = pa.iter().zip(&pb).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
        assert!(worst < 1e-6, "clipped and pre-scaled updates differ by {worst}");
        assert_ne!(pa, p0, "the step moved the parameters");
        // Adam's update hardly depends on the gradient's scale; its first moment does.
        let m: Vec<f32> = a.state_tensors().unwrap()["m.p"].to_vec1().unwrap();
        let worst = m
            .iter()
            .zip(&p0)
            .map(|(m, p)| (f64::from(*m) - 0.1 * 0.25 * 3.0 * f64::from(*p)).abs())
            .fold(0.0, f64::max);
        assert!(worst < 1e-6, "first moment off the clipped gradient by {worst}");
        // A NaN anywhere makes the norm NaN.
        let bad = (va.as_tensor() * f64::NAN).unwrap().sum_all().unwrap().backward().unwrap();
        assert!(a.grad_norm(&bad).unwrap().is_nan());
    }

    /// A gradient left as factors ([`OuterGrad`]) moves the weight, the moments and the
    /// norm exactly as its dense form in the gradient store does: the same bits after three
    /// steps (clipped, with a group's learning-rate scale, a row count off the kernel's tiles
    /// and a width off its vectors), the same norm to f32 precision, whatever the thread count; and a
    /// NaN in a factor makes the norm NaN.
    #[test]
    fn deferred_gradient_steps_as_its_dense_form() {
        let (nb, f, n) = (5usize, 37usize, 101usize);
        let vals = |len: usize, seed: f32| (0..len).map(|i| ((i as f32 + seed) * 0.731).sin()).collect::<Vec<f32>>();
        let w0 = vals(n * f, 0.5);
        let make = || Var::from_slice(&w0, (n, f), &Device::Cpu).unwrap();
        let (va, vb, vc) = (make(), make(), make());
        let mut a = Adam::new(vec![("head.w1.weight".into(), va.clone())], AdamConfig::default()).unwrap();
        let mut b = Adam::new(vec![("head.w1.weight".into(), vb.clone())], AdamConfig::default()).unwrap();
        let mut c = Adam::new(vec![("head.w1.weight".into(), vc.clone())], AdamConfig::default()).unwrap();
        for o in [&mut a, &mut b, &mut c] {
            o.set_lr_scale("head.", 0.5);
        }
        let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        for t in 0..3u32 {
            let g = OuterGrad::new(vals(nb * f, 7.0 + t as f32), vals(nb * n, 11.0 + t as f32), nb, f, n).unwrap();
            // The dense path: the same gradient in a gradient store.
            let dense = Tensor::from_vec(g.to_dense(), (n, f), &Device::Cpu).unwrap();
            let loss = (vb.as_tensor() * &dense).unwrap().sum_all().unwrap();
            let store = loss.backward().unwrap();
            let want = b.grad_norm(&store).unwrap();
            let empty = (va.as_tensor().detach() * 0.0).unwrap().sum_all().unwrap().backward().unwrap();
            let deferred = [(va.as_tensor().id(), g)];
            let got = a.grad_norm_with(&empty, &deferred).unwrap();
            // The dense entries are rounded to f32 first; the Gram matrices use the exact products.
            assert!((got - want).abs() < 1e-7 * want, "step {t}: norm {got} vs {want}");
            assert_eq!(one.install(|| a.grad_norm_with(&empty, &deferred).unwrap()).to_bits(), got.to_bits());
            a.step_with(&empty, &deferred, 1e-2, 0.7).unwrap();
            b.step_scaled(&store, 1e-2, 0.7).unwrap();
            let deferred_c = [(vc.as_tensor().id(), deferred[0].1.clone())];
            one.install(|| c.step_with(&empty, &deferred_c, 1e-2, 0.7)).unwrap();
            let (pa, pb): (Vec<f32>, Vec<f32>) = (
                va.as_tensor().flatten_all().unwrap().to_vec1().unwrap(),
                vb.as_tensor().flatten_all().unwrap().to_vec1().unwrap(),
            );
            assert!(pa.iter().zip(&pb).all(|(x, y)| x.to_bits() == y.to_bits()), "step {t}: weights differ");
            let pc: Vec<f32> = vc.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
            assert!(pa.iter().zip(&pc).all(|(x, y)| x.to_bits() == y.to_bits()), "step {t}: one thread differs");
        }
        let (sa, sb) = (a.state_tensors().unwrap(), b.state_tensors().unwrap());
        for k in ["m.head.w1.weight", "v.head.w1.weight"] {
            let (x, y): (Vec<f32>, Vec<f32>) =
                (sa[k].flatten_all().unwrap().to_vec1().unwrap(), sb[k].flatten_all().unwrap().to_vec1().unwrap());
            assert!(x.iter().zip(&y).all(|(p, q)| p.to_bits() == q.to_bits()), "{k} differs");
        }
        let mut dy = vals(nb * n, 1.0);
        dy[17] = f32::NAN;
        let bad = [(va.as_tensor().id(), OuterGrad::new(vals(nb * f, 2.0), dy, nb, f, n).unwrap())];
        let empty = (va.as_tensor().detach() * 0.0).unwrap().sum_all().unwrap().backward().unwrap();
        assert!(a.grad_norm_with(&empty, &bad).unwrap().is_nan());
        // A norm past f32's range is ∞, as the fault check needs.
        let huge = [(va.as_tensor().id(), OuterGrad::new(vec![1e30; nb * f], vec![1e30; nb * n], nb, f, n).unwrap())];
        assert_eq!(a.grad_norm_with(&empty, &huge).unwrap(), f64::INFINITY);
        // A deferred gradient for no parameter, of another shape, or beside a stored one.
        let g = || OuterGrad::new(vals(nb * f, 3.0), vals(nb * n, 4.0), nb, f, n).unwrap();
        let stray = Var::from_slice(&w0, (n, f), &Device::Cpu).unwrap();
        let e = a.step_with(&empty, &[(stray.as_tensor().id(), g())], 1e-2, 1.0).unwrap_err().to_string();
        assert!(e.contains("no parameter"), "{e}");
        let wrong = OuterGrad::new(vals(nb * n, 3.0), vals(nb * f, 4.0), nb, n, f).unwrap();
        let e = a.grad_norm_with(&empty, &[(va.as_tensor().id(), wrong)]).unwrap_err().to_string();
        assert!(e.contains("[37×101]"), "{e}");
        let both = va.as_tensor().sqr().unwrap().sum_all().unwrap().backward().unwrap();
        let e = a.step_with(&both, &[(va.as_tensor().id(), g())], 1e-2, 1.0).unwrap_err().to_string();
        assert!(e.contains("in the store and a deferred one"), "{e}");
        assert_eq!(a.step_count(), 3, "a refused step counted");
    }
}
