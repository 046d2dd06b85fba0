//! The two heads: HyperPosePDF's hypernetwork and the Implicit-PDF MLP.
//!
//! Both map an image feature `[B, F]` and embedded query rotations `[B, Q, E]` to
//! unnormalised log densities (logits) `[B, Q]`.
//!
//! # Initialisation of the hypernetwork
//!
//! The hyper-layer is one linear map from the feature vector to every parameter of the
//! implicit MLP (`W1 [E×H]`, `b1 [H]`, `w2 [H]`, `b2`). It is stored as four blocks of rows
//! (`head.w1`, `head.b1`, `head.w2`, `head.b2`, each with `.weight [n×F]` and `.bias [n]`),
//! which is the same linear layer split by output rows, so that each block can be scaled for
//! what it generates. For features with E[f²] ≈ 1 (what a batch-normed ResNet trunk gives at
//! initialisation and roughly after ImageNet training):
//!
//! - `w1` rows ~ N(0, 2/(E·F)) so the generated `W1` has variance ≈ 2/E (He for the ReLU);
//! - `w2` rows ~ N(0, 1/(H·F)) so the generated `w2` has variance ≈ 1/H;
//! - `b1`, `b2`: weight 0, so the generated biases start as the learnable offsets
//!   (`.bias`, initially 0) and are free to become image dependent.
//!
//! With embedding entries of mean square ½ (sines and cosines) the hidden pre-activations
//! then have variance ≈ 1 and the logits variance ≈ ½, so the loss starts near the uniform
//! value ln Q (8.3 for 4096 queries) instead of far above it: the PyTorch reference with
//! default initialisation starts at ≈ 39 and spends 7 % of its run recovering.

use candle_core::{Result as CResult, Tensor, TensorId};
use serde::{Deserialize, Serialize};

use crate::error::Result;
use crate::params::{Init, ParamStore};
use hyperpose_kernels::deferred_grad::DeferredGrad;
use hyperpose_kernels::Kernels;

/// Which head, and its sizes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum HeadConfig {
    /// HyperPosePDF: the image generates a one-hidden-layer MLP over the embedding.
    Hyper {
        /// Hidden width of the generated MLP (paper: 256).
        #[serde(default = "default_width")]
        hidden: usize,
    },
    /// Implicit-PDF: Dense(w)(feature) + Dense(w)(embedding), ReLU, further Dense+ReLU, Dense(1).
    Ipdf {
        /// Width of every layer (SYMSOL I: 256).
        #[serde(default = "default_width")]
        width: usize,
        /// Number of Dense+ReLU layers including the first, joint one (SYMSOL I: 4).
        #[serde(default = "default_layers")]
        layers: usize,
    },
}

fn default_width() -> usize {
    256
}
fn default_layers() -> usize {
    4
}

impl Default for HeadConfig {
    fn default() -> Self {
        HeadConfig::Hyper { hidden: 256 }
    }
}

impl HeadConfig {
    /// The head's width: the generated MLP's hidden units, or each of IPDF's layers.
    pub fn width(&self) -> usize {
        match *self {
            HeadConfig::Hyper { hidden } => hidden,
            HeadConfig::Ipdf { width, .. } => width,
        }
    }

    /// The same head at width `w` (IPDF keeps its number of layers).
    pub fn with_width(self, w: usize) -> HeadConfig {
        match self {
            HeadConfig::Hyper { .. } => HeadConfig::Hyper { hidden: w },
            HeadConfig::Ipdf { layers, .. } => HeadConfig::Ipdf { width: w, layers },
        }
    }
}

#[derive(Debug, Clone)]
struct Linear {
    weight: Tensor,
    bias: Tensor,
}

impl Linear {
    fn new(ps: &mut ParamStore, name: &str, out: usize, inp: usize, w: Init, b: Init) -> Result<Self> {
        let weight = ps.create(&format!("{name}.weight"), &[out, inp], w, true)?;
        let bias = ps.create(&format!("{name}.bias"), &[out], b, true)?;
        Ok(Linear { weight, bias })
    }

    fn glorot(ps: &mut ParamStore, name: &str, out: usize, inp: usize) -> Result<Self> {
        let a = (6.0 / (inp + out) as f64).sqrt() as f32;
        Linear::new(ps, name, out, inp, Init::Uniform(a), Init::Const(0.0))
    }

    /// `x [.., in]` → `[.., out]`.
    fn forward(&self, x: &Tensor) -> CResult<Tensor> {
        let w = self.weight.t()?;
        let y = if x.rank() == 2 { x.matmul(&w)? } else { x.broadcast_matmul(&w)? };
        y.broadcast_add(&self.bias)
    }

    /// [`Linear::forward`] with the fused CPU op for a `[B, in]` input where `kernels`
    /// allows it.
    fn forward_k(&self, x: &Tensor, kernels: Kernels) -> CResult<Tensor> {
        self.forward_deferred(x, kernels, None)
    }

    /// [`Linear::forward_k`], leaving the weight's gradient in `slot` where the fused op runs
    /// ([`hyperpose_kernels::mlp::linear_deferred`]).
    fn forward_deferred(&self, x: &Tensor, kernels: Kernels, slot: Option<&DeferredGrad>) -> CResult<Tensor> {
        if x.rank() == 2 && hyperpose_kernels::fused(kernels, x) && hyperpose_kernels::fused(kernels, &self.weight) {
            return match slot {
                Some(slot) => hyperpose_kernels::mlp::linear_deferred(x, &self.weight, &self.bias, slot),
                None => hyperpose_kernels::mlp::linear(x, &self.weight, &self.bias),
            };
        }
        self.forward(x)
    }
}

/// The parameters of one image's generated MLP.
#[derive(Debug, Clone)]
pub struct GeneratedMlp {
    /// `[B, E, H]`.
    pub w1: Tensor,
    /// `[B, H]`.
    pub b1: Tensor,
    /// `[B, H]`.
    pub w2: Tensor,
    /// `[B, 1]`.
    pub b2: Tensor,
}

impl GeneratedMlp {
    /// Logits `[B, Q]` of embedded queries `[B, Q, E]`.
    pub fn logits(&self, emb: &Tensor) -> CResult<Tensor> {
        let h = emb.matmul(&self.w1)?.broadcast_add(&self.b1.unsqueeze(1)?)?.relu()?;
        h.matmul(&self.w2.unsqueeze(2)?)?.squeeze(2)?.broadcast_add(&self.b2)
    }

    /// [`GeneratedMlp::logits`] with the fused CPU op ([`hyperpose_kernels::mlp`]) where `kernels`
    /// allows it for `emb` (a learned embedding gets its gradient from the op too); candle's
    /// ops otherwise.
    pub fn logits_with(&self, emb: &Tensor, kernels: Kernels) -> CResult<Tensor> {
        if hyperpose_kernels::fused(kernels, emb) && hyperpose_kernels::fused(kernels, &self.w1) {
            return hyperpose_kernels::mlp::generated_mlp_logits(&self.w1, &self.rest()?, emb);
        }
        self.logits(emb)
    }

    /// Logits `[B, 4G + P]` of the Klein groups of `groups [B, G, E]` (the queries
    /// `diag(KLEIN[k])·R_g` in the order of [`hyperpose_kernels::klein::klein_mlp_logits`]) followed by
    /// the queries `plain [B, P, E]`, with the fused CPU ops (an error where `kernels` does not
    /// allow them: the caller embeds the groups' queries one by one instead).
    pub fn logits_klein(
        &self,
        groups: &Tensor,
        classes: &[hyperpose_kernels::klein::FeatureClass],
        plain: &Tensor,
        kernels: Kernels,
    ) -> CResult<Tensor> {
        if ![groups, plain, &self.w1].iter().all(|t| hyperpose_kernels::fused(kernels, t)) {
            candle_core::bail!("Klein queries need the fused CPU ops (f32 or f64 on the CPU)");
        }
        let rest = self.rest()?;
        let structured = hyperpose_kernels::klein::klein_mlp_logits(&self.w1, &rest, groups, classes)?;
        if plain.dim(1)? == 0 {
            return Ok(structured);
        }
        let alone = hyperpose_kernels::mlp::generated_mlp_logits(&self.w1, &rest, plain)?;
        Tensor::cat(&[&structured, &alone], 1)
    }

    /// `[b1 | w2 | b2]` (`[B, 2H+1]`), the fused ops' second input.
    fn rest(&self) -> CResult<Tensor> {
        Tensor::cat(&[&self.b1, &self.w2, &self.b2], 1)
    }
}

/// A head, built from a [`HeadConfig`].
#[derive(Debug, Clone)]
pub struct Head {
    inner: HeadInner,
    kernels: Kernels,
    /// Where the hyper-layer `head.w1` leaves its weight's gradient, once
    /// [`Head::defer_weight_grad`] has asked for it.
    defer_w1: Option<DeferredGrad>,
}

#[derive(Debug, Clone)]
enum HeadInner {
    Hyper { w1: Linear, rest: [Linear; 3], emb_dim: usize, hidden: usize },
    Ipdf { feat: Linear, rot: Linear, layers: Vec<Linear>, out: Linear },
}

impl Head {
    /// Creates the head's parameters under `head.` for features of length `feat_dim` and
    /// embeddings of length `emb_dim`.
    pub fn new(
        ps: &mut ParamStore,
        cfg: &HeadConfig,
        feat_dim: usize,
        emb_dim: usize,
        kernels: Kernels,
    ) -> Result<Self> {
        let inner = match *cfg {
            HeadConfig::Hyper { hidden } => {
                let f = feat_dim as f64;
                let std_w1 = (2.0 / (emb_dim as f64 * f)).sqrt() as f32;
                let std_w2 = (1.0 / (hidden as f64 * f)).sqrt() as f32;
                let w1 =
                    Linear::new(ps, "head.w1", emb_dim * hidden, feat_dim, Init::Normal(std_w1), Init::Const(0.0))?;
                let b1 = Linear::new(ps, "head.b1", hidden, feat_dim, Init::Const(0.0), Init::Const(0.0))?;
                let w2 = Linear::new(ps, "head.w2", hidden, feat_dim, Init::Normal(std_w2), Init::Const(0.0))?;
                let b2 = Linear::new(ps, "head.b2", 1, feat_dim, Init::Const(0.0), Init::Const(0.0))?;
                HeadInner::Hyper { w1, rest: [b1, w2, b2], emb_dim, hidden }
            }
            HeadConfig::Ipdf { width, layers } => {
                if layers == 0 {
                    return Err(crate::error::ModelError::Invalid("IPDF head needs at least one layer".into()));
                }
                let feat = Linear::glorot(ps, "head.feat", width, feat_dim)?;
                let rot = Linear::glorot(ps, "head.rot", width, emb_dim)?;
                let mut hidden = Vec::new();
                for i in 1..layers {
                    hidden.push(Linear::glorot(ps, &format!("head.layers.{i}"), width, width)?);
                }
                let out = Linear::glorot(ps, "head.out", 1, width)?;
                HeadInner::Ipdf { feat, rot, layers: hidden, out }
            }
        };
        Ok(Head { inner, kernels, defer_w1: None })
    }

    /// From now on, the hyper-layer `head.w1` (9.4 M weights at the tuned settings) leaves its
    /// weight's gradient as factors in the returned slot instead of the gradient store, where
    /// the fused CPU op runs on f32 (`hyperpose_kernels::deferred_grad`); returns the weight's id with the slot.
    /// Whoever calls this must take the gradient from the slot after each backward pass and
    /// hand it to the optimiser (`Adam::step_with`), as the trainer does. `None` (and nothing
    /// changes) for the IPDF head, other kernels or devices, f64 weights, and CPUs without
    /// AVX2 and FMA, where writing the gradient out is as fast.
    pub fn defer_weight_grad(&mut self) -> Option<(TensorId, DeferredGrad)> {
        let HeadInner::Hyper { w1, .. } = &self.inner else { return None };
        let fits = hyperpose_kernels::fused(self.kernels, &w1.weight) && w1.weight.dtype() == candle_core::DType::F32;
        if !fits || !hyperpose_kernels::deferred_grad::fused_adam_available() {
            return None;
        }
        let slot = self.defer_w1.get_or_insert_with(DeferredGrad::new).clone();
        Some((w1.weight.id(), slot))
    }

    /// Which implementation runs the head.
    pub fn kernels(&self) -> Kernels {
        self.kernels
    }

    /// The generated MLP of each image (hypernetwork head only).
    pub fn generate(&self, features: &Tensor) -> CResult<Option<GeneratedMlp>> {
        match &self.inner {
            HeadInner::Hyper { w1, rest, emb_dim, hidden } => {
                let b = features.dim(0)?;
                let k = self.kernels;
                let gw1 = w1.forward_deferred(features, k, self.defer_w1.as_ref())?.reshape((b, *emb_dim, *hidden))?;
                let gb1 = rest[0].forward_k(features, k)?;
                let gw2 = rest[1].forward_k(features, k)?;
                let gb2 = rest[2].forward_k(features, k)?;
                Ok(Some(GeneratedMlp { w1: gw1, b1: gb1, w2: gw2, b2: gb2 }))
            }
            HeadInner::Ipdf { .. } => Ok(None),
        }
    }

    /// Each image's IPDF MLP as plain CPU arrays, with its feature term folded into the
    /// first bias (IPDF head only; `None` for the hypernetwork head).
    pub fn ipdf_cpu(&self, features: &Tensor) -> CResult<Option<Vec<crate::ipdf_cpu::CpuIpdf>>> {
        let HeadInner::Ipdf { feat, rot, layers, out } = &self.inner else { return Ok(None) };
        let cpu = candle_core::Device::Cpu;
        // Weights are stored [out, in]; the kernel wants [in, out].
        let f32s = |t: &Tensor| t.to_device(&cpu)?.to_dtype(candle_core::DType::F32);
        let io = |t: &Tensor| -> CResult<Vec<f32>> { f32s(&t.t()?.contiguous()?)?.flatten_all()?.to_vec1() };
        let first: Vec<Vec<f32>> = f32s(&feat.forward(features)?.broadcast_add(&rot.bias)?)?.to_vec2()?;
        let w_rot = io(&rot.weight)?;
        let hidden: Vec<(Vec<f32>, Vec<f32>)> =
            layers.iter().map(|l| Ok((io(&l.weight)?, f32s(&l.bias)?.to_vec1()?))).collect::<CResult<_>>()?;
        let w_out = f32s(&out.weight)?.flatten_all()?.to_vec1()?;
        let b_out = f32s(&out.bias)?.to_vec1::<f32>()?[0];
        Ok(Some(
            first
                .into_iter()
                .map(|b_first| crate::ipdf_cpu::CpuIpdf {
                    w_rot: w_rot.clone(),
                    b_first,
                    layers: hidden.clone(),
                    w_out: w_out.clone(),
                    b_out,
                })
                .collect(),
        ))
    }

    /// Whether [`Head::logits_klein`] applies to features like `features`: the hypernetwork
    /// head with the fused CPU ops (checked before the caller embeds anything).
    pub fn fuses_klein(&self, features: &Tensor) -> bool {
        self.is_hyper() && hyperpose_kernels::fused(self.kernels, features)
    }

    /// [`GeneratedMlp::logits_klein`] of the image features `[B, F]`; an error where
    /// [`Head::fuses_klein`] is false.
    pub fn logits_klein(
        &self,
        features: &Tensor,
        groups: &Tensor,
        classes: &[hyperpose_kernels::klein::FeatureClass],
        plain: &Tensor,
    ) -> CResult<Tensor> {
        let mlp = match self.generate(features)? {
            Some(mlp) if self.fuses_klein(features) => mlp,
            _ => candle_core::bail!("Klein queries need the hypernetwork head with the fused CPU ops"),
        };
        mlp.logits_klein(groups, classes, plain, self.kernels)
    }

    /// Whether this is the hypernetwork head.
    pub fn is_hyper(&self) -> bool {
        matches!(self.inner, HeadInner::Hyper { .. })
    }

    /// Logits `[B, Q]` of features `[B, F]` and embedded queries `[B, Q, E]`.
    pub fn logits(&self, features: &Tensor, emb: &Tensor) -> CResult<Tensor> {
        match &self.inner {
            HeadInner::Hyper { .. } => match self.generate(features)? {
                Some(mlp) => mlp.logits_with(emb, self.kernels),
                None => unreachable!("a hypernetwork head always generates an MLP"),
            },
            HeadInner::Ipdf { feat, rot, layers, out } if hyperpose_kernels::fused(self.kernels, emb) => {
                use hyperpose_kernels::dense::dense;
                let b = features.dim(0)?;
                // The image term is the first layer's per-image bias.
                let first = feat.forward(features)?.broadcast_add(&rot.bias)?;
                let mut x = dense(emb, &rot.weight, &first, true)?;
                for l in layers {
                    x = dense(&x, &l.weight, &l.bias.unsqueeze(0)?.broadcast_as((b, l.bias.dim(0)?))?, true)?;
                }
                dense(&x, &out.weight, &out.bias.unsqueeze(0)?.broadcast_as((b, 1))?, false)?.squeeze(2)
            }
            HeadInner::Ipdf { feat, rot, layers, out } => {
                let f = feat.forward(features)?.unsqueeze(1)?;
                let mut x = rot.forward(emb)?.broadcast_add(&f)?.relu()?;
                for l in layers {
                    x = l.forward(&x)?.relu()?;
                }
                out.forward(&x)?.squeeze(2)
            }
        }
    }
}
