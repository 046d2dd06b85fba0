//! ResNet-18/34/50/101 backbones with torchvision parameter names.
//!
//! Names follow torchvision exactly (`conv1.weight`, `bn1.running_mean`,
//! `layer1.0.conv1.weight`, `layer2.0.downsample.0.weight`, `layer2.0.downsample.1.bias`, …),
//! so that a torchvision or timm ResNet exported to safetensors loads unchanged;
//! `num_batches_tracked` and the classifier `fc.*` are ignored. Without pretrained weights
//! the convolutions start Kaiming-normal (fan_out, ReLU gain) and batch norms at (1, 0), as
//! torchvision does. Batch norm uses batch statistics in training mode (updating the running
//! statistics with momentum 0.1 and the unbiased variance, as PyTorch) and the running
//! statistics in evaluation mode.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Result as CResult, Tensor, Var, D};
use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};
use crate::params::{Init, ParamStore};
use crate::pool::max_pool2d;
use hyperpose_kernels as ops;
use hyperpose_kernels::Kernels;

/// Which ResNet.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BackboneKind {
    /// ResNet-18 (basic blocks 2-2-2-2, 512 features).
    Resnet18,
    /// ResNet-34 (basic blocks 3-4-6-3, 512 features).
    Resnet34,
    /// ResNet-50 (bottlenecks 3-4-6-3, 2048 features).
    Resnet50,
    /// ResNet-101 (bottlenecks 3-4-23-3, 2048 features).
    Resnet101,
}

impl BackboneKind {
    fn layers(self) -> [usize; 4] {
        match self {
            BackboneKind::Resnet18 => [2, 2, 2, 2],
            BackboneKind::Resnet34 | BackboneKind::Resnet50 => [3, 4, 6, 3],
            BackboneKind::Resnet101 => [3, 4, 23, 3],
        }
    }

    fn bottleneck(self) -> bool {
        matches!(self, BackboneKind::Resnet50 | BackboneKind::Resnet101)
    }

    /// Length of the pooled feature vector at torchvision's width.
    pub fn feature_dim(self) -> usize {
        self.feature_dim_at(TORCHVISION_WIDTH)
    }

    /// Length of the pooled feature vector of a trunk whose first stage has `width` channels.
    pub fn feature_dim_at(self, width: usize) -> usize {
        width * 8 * if self.bottleneck() { 4 } else { 1 }
    }

    /// Parses `resnet18`, `resnet34`, `resnet50` or `resnet101`.
    pub fn parse(s: &str) -> Option<Self> {
        match s.to_ascii_lowercase().as_str() {
            "resnet18" => Some(BackboneKind::Resnet18),
            "resnet34" => Some(BackboneKind::Resnet34),
            "resnet50" => Some(BackboneKind::Resnet50),
            "resnet101" => Some(BackboneKind::Resnet101),
            _ => None,
        }
    }
}

/// 2-D batch normalisation with torchvision's parameter names.
#[derive(Debug, Clone)]
pub struct BatchNorm2d {
    weight: Tensor,
    bias: Tensor,
    running_mean: Var,
    running_var: Var,
}

const BN_EPS: f64 = 1e-5;
const BN_MOMENTUM: f64 = 0.1;

impl BatchNorm2d {
    fn new(ps: &mut ParamStore, name: &str, c: usize) -> Result<Self> {
        let weight = ps.create(&format!("{name}.weight"), &[c], Init::Const(1.0), true)?;
        let bias = ps.create(&format!("{name}.bias"), &[c], Init::Const(0.0), true)?;
        Self::with_running_stats(ps, name, weight, bias)
    }

    /// A batch norm that only standardises: running statistics under `name`, a constant unit
    /// scale and zero shift (no trainable parameters).
    pub fn standardize(ps: &mut ParamStore, name: &str, c: usize) -> Result<Self> {
        let weight = Tensor::ones(c, ps.dtype(), ps.device())?;
        let bias = Tensor::zeros(c, ps.dtype(), ps.device())?;
        Self::with_running_stats(ps, name, weight, bias)
    }

    /// Creates `{name}.running_mean` (0) and `{name}.running_var` (1) beside `weight` and `bias`.
    fn with_running_stats(ps: &mut ParamStore, name: &str, weight: Tensor, bias: Tensor) -> Result<Self> {
        let c = weight.dim(0)?;
        let mut stat = |suffix: &str, v: f32| -> Result<Var> {
            let n = format!("{name}.{suffix}");
            ps.create(&n, &[c], Init::Const(v), false)?;
            Ok(ps.get(&n).expect("just created").var.clone())
        };
        let running_mean = stat("running_mean", 0.0)?;
        let running_var = stat("running_var", 1.0)?;
        Ok(BatchNorm2d { weight, bias, running_mean, running_var })
    }

    /// [`BatchNorm2d::forward`] through the fused CPU kernel where `kernels` allows it.
    pub fn forward_k(&self, x: &Tensor, train: bool, kernels: Kernels) -> CResult<Tensor> {
        if ops::fused(kernels, x) {
            return self.forward_fused(x, train, None, false);
        }
        self.forward(x, train)
    }

    /// `relu(bn(x) + residual)` (each part optional) with the fused CPU kernel; training mode
    /// updates the running statistics as [`BatchNorm2d::forward`] does.
    fn forward_fused(&self, x: &Tensor, train: bool, residual: Option<&Tensor>, relu: bool) -> CResult<Tensor> {
        if !train {
            let (m, v) = (self.running_mean.as_tensor(), self.running_var.as_tensor());
            return ops::bn::batch_norm_eval(x, &self.weight, &self.bias, m, v, residual, relu, BN_EPS);
        }
        let (b, c, h, w) = x.dims4()?;
        let n = (b * h * w) as f64;
        let (y, stats) = ops::bn::batch_norm_train(x, &self.weight, &self.bias, residual, relu, BN_EPS)?;
        let dt = self.running_mean.dtype();
        let dev = self.running_mean.device();
        let m = Tensor::from_vec(stats.mean, c, dev)?.to_dtype(dt)?;
        let v = Tensor::from_vec(stats.var, c, dev)?.to_dtype(dt)?;
        let unbiased = if n > 1.0 { (v * (n / (n - 1.0)))? } else { v };
        self.running_mean.set(&((self.running_mean.as_tensor() * (1.0 - BN_MOMENTUM))? + (m * BN_MOMENTUM)?)?)?;
        self.running_var.set(&((self.running_var.as_tensor() * (1.0 - BN_MOMENTUM))? + (unbiased * BN_MOMENTUM)?)?)?;
        Ok(y)
    }

    /// Normalises `x` `[B, C, H, W]`: batch statistics when `train` (and updates the running
    /// statistics), running statistics otherwise.
    pub fn forward(&self, x: &Tensor, train: bool) -> CResult<Tensor> {
        let c = x.dim(1)?;
        if train {
            let (b, _, h, w) = x.dims4()?;
            let n = (b * h * w) as f64;
            let (y, mean, var) = batch_norm_train(x, &self.weight, &self.bias)?;
            let m = mean.detach().flatten_all()?;
            let v = var.detach().flatten_all()?;
            let unbiased = if n > 1.0 { (v * (n / (n - 1.0)))? } else { v };
            self.running_mean.set(&((self.running_mean.as_tensor() * (1.0 - BN_MOMENTUM))? + (m * BN_MOMENTUM)?)?)?;
            self.running_var
                .set(&((self.running_var.as_tensor() * (1.0 - BN_MOMENTUM))? + (unbiased * BN_MOMENTUM)?)?)?;
            return Ok(y);
        }
        let mean = self.running_mean.as_tensor().reshape((1, c, 1, 1))?;
        let var = self.running_var.as_tensor().reshape((1, c, 1, 1))?;
        let scale = self.weight.reshape((1, c, 1, 1))?.broadcast_div(&(var + BN_EPS)?.sqrt()?)?;
        let shift = self.bias.reshape((1, c, 1, 1))?.broadcast_sub(&mean.broadcast_mul(&scale)?)?;
        x.broadcast_mul(&scale)?.broadcast_add(&shift)
    }
}

/// Batch normalisation with batch statistics (training mode) of `x [B, C, H, W]` with per-channel
/// `weight` and `bias`; returns the output and the batch mean and (biased) variance `[1, C, 1, 1]`.
/// Built from differentiable candle ops, so its gradient is exact.
pub fn batch_norm_train(x: &Tensor, weight: &Tensor, bias: &Tensor) -> CResult<(Tensor, Tensor, Tensor)> {
    let c = x.dim(1)?;
    let mean = x.mean_keepdim((0, 2, 3))?;
    let centred = x.broadcast_sub(&mean)?;
    let var = centred.sqr()?.mean_keepdim((0, 2, 3))?;
    let scale = weight.reshape((1, c, 1, 1))?.broadcast_div(&(&var + BN_EPS)?.sqrt()?)?;
    let y = centred.broadcast_mul(&scale)?.broadcast_add(&bias.reshape((1, c, 1, 1))?)?;
    Ok((y, mean, var))
}

#[derive(Debug, Clone)]
struct Conv {
    weight: Tensor,
    stride: usize,
    padding: usize,
}

impl Conv {
    #[allow(clippy::too_many_arguments)]
    fn new(
        ps: &mut ParamStore,
        name: &str,
        cin: usize,
        cout: usize,
        k: usize,
        stride: usize,
        padding: usize,
    ) -> Result<Self> {
        // torchvision: kaiming_normal_(mode="fan_out", nonlinearity="relu").
        let std = (2.0 / (cout * k * k) as f64).sqrt() as f32;
        let weight = ps.create(&format!("{name}.weight"), &[cout, cin, k, k], Init::Normal(std), true)?;
        Ok(Conv { weight, stride, padding })
    }

    fn forward(&self, x: &Tensor, kernels: Kernels) -> CResult<Tensor> {
        if ops::fused(kernels, x) {
            // Computes no input gradient where `x` is a constant (the stem's images).
            return ops::conv::conv2d(x, &self.weight, self.stride, self.padding);
        }
        x.conv2d(&self.weight, self.padding, self.stride, 1, 1)
    }
}

#[derive(Debug, Clone)]
struct Block {
    convs: Vec<(Conv, BatchNorm2d)>,
    downsample: Option<(Conv, BatchNorm2d)>,
}

impl Block {
    fn forward(&self, x: &Tensor, train: bool, kernels: Kernels) -> CResult<Tensor> {
        let last = self.convs.len() - 1;
        if ops::fused(kernels, x) {
            // conv → bn+relu …, downsample conv → bn, last conv → bn+residual+relu, each
            // bn fused with what follows it.
            let identity = match &self.downsample {
                Some((conv, bn)) => bn.forward_fused(&conv.forward(x, kernels)?, train, None, false)?,
                None => x.clone(),
            };
            let mut y = x.clone();
            for (i, (conv, bn)) in self.convs.iter().enumerate() {
                let z = conv.forward(&y, kernels)?;
                y = if i < last {
                    bn.forward_fused(&z, train, None, true)?
                } else {
                    bn.forward_fused(&z, train, Some(&identity), true)?
                };
            }
            return Ok(y);
        }
        let mut y = x.clone();
        for (i, (conv, bn)) in self.convs.iter().enumerate() {
            y = bn.forward(&conv.forward(&y, kernels)?, train)?;
            if i < last {
                y = y.relu()?;
            }
        }
        let identity = match &self.downsample {
            Some((conv, bn)) => bn.forward(&conv.forward(x, kernels)?, train)?,
            None => x.clone(),
        };
        (y + identity)?.relu()
    }
}

/// The stem's and first stage's channels in torchvision's ResNets.
pub const TORCHVISION_WIDTH: usize = 64;

/// ImageNet channel means and standard deviations (torchvision's).
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// See [`IMAGENET_MEAN`].
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// A ResNet trunk without its classifier: image `[B, 3, H, W]` in `[0, 1]` → `[B, F]`.
#[derive(Debug, Clone)]
pub struct ResNet {
    kind: BackboneKind,
    conv1: Conv,
    bn1: BatchNorm2d,
    blocks: Vec<Block>,
    imagenet_normalize: bool,
    kernels: Kernels,
}

impl ResNet {
    /// Creates the parameters under `prefix` (e.g. `backbone.`) in `ps`, with `width`
    /// channels in the stem and first stage ([`TORCHVISION_WIDTH`] for torchvision's layout).
    pub fn new(
        ps: &mut ParamStore,
        prefix: &str,
        kind: BackboneKind,
        width: usize,
        imagenet_normalize: bool,
        kernels: Kernels,
    ) -> Result<Self> {
        if width == 0 {
            return Err(ModelError::Invalid("backbone width must be at least 1".into()));
        }
        let conv1 = Conv::new(ps, &format!("{prefix}conv1"), 3, width, 7, 2, 3)?;
        let bn1 = BatchNorm2d::new(ps, &format!("{prefix}bn1"), width)?;
        let expansion = if kind.bottleneck() { 4 } else { 1 };
        let mut inplanes = width;
        let mut blocks = Vec::new();
        for (li, &count) in kind.layers().iter().enumerate() {
            let planes = width << li;
            for bi in 0..count {
                let stride = if li > 0 && bi == 0 { 2 } else { 1 };
                let name = format!("{prefix}layer{}.{bi}", li + 1);
                let mut convs = Vec::new();
                if kind.bottleneck() {
                    convs.push((
                        Conv::new(ps, &format!("{name}.conv1"), inplanes, planes, 1, 1, 0)?,
                        BatchNorm2d::new(ps, &format!("{name}.bn1"), planes)?,
                    ));
                    convs.push((
                        Conv::new(ps, &format!("{name}.conv2"), planes, planes, 3, stride, 1)?,
                        BatchNorm2d::new(ps, &format!("{name}.bn2"), planes)?,
                    ));
                    convs.push((
                        Conv::new(ps, &format!("{name}.conv3"), planes, planes * 4, 1, 1, 0)?,
                        BatchNorm2d::new(ps, &format!("{name}.bn3"), planes * 4)?,
                    ));
                } else {
                    convs.push((
                        Conv::new(ps, &format!("{name}.conv1"), inplanes, planes, 3, stride, 1)?,
                        BatchNorm2d::new(ps, &format!("{name}.bn1"), planes)?,
                    ));
                    convs.push((
                        Conv::new(ps, &format!("{name}.conv2"), planes, planes, 3, 1, 1)?,
                        BatchNorm2d::new(ps, &format!("{name}.bn2"), planes)?,
                    ));
                }
                let downsample = if stride != 1 || inplanes != planes * expansion {
                    Some((
                        Conv::new(ps, &format!("{name}.downsample.0"), inplanes, planes * expansion, 1, stride, 0)?,
                        BatchNorm2d::new(ps, &format!("{name}.downsample.1"), planes * expansion)?,
                    ))
                } else {
                    None
                };
                blocks.push(Block { convs, downsample });
                inplanes = planes * expansion;
            }
        }
        Ok(ResNet { kind, conv1, bn1, blocks, imagenet_normalize, kernels })
    }

    /// Which ResNet this is.
    pub fn kind(&self) -> BackboneKind {
        self.kind
    }

    /// Which implementation runs the layers.
    pub fn kernels(&self) -> Kernels {
        self.kernels
    }

    /// Pooled features `[B, F]` of images `[B, 3, H, W]`.
    pub fn forward(&self, images: &Tensor, train: bool) -> CResult<Tensor> {
        let mut x = images.clone();
        if self.imagenet_normalize {
            let dev = images.device();
            let mean = Tensor::from_slice(&IMAGENET_MEAN, (1, 3, 1, 1), dev)?.to_dtype(images.dtype())?;
            let std = Tensor::from_slice(&IMAGENET_STD, (1, 3, 1, 1), dev)?.to_dtype(images.dtype())?;
            x = x.broadcast_sub(&mean)?.broadcast_div(&std)?;
        }
        if ops::fused(self.kernels, &x) {
            x = self.bn1.forward_fused(&self.conv1.forward(&x, self.kernels)?, train, None, true)?;
            x = ops::maxpool::max_pool2d(&x, 3, 2, 1)?;
        } else {
            x = self.bn1.forward(&self.conv1.forward(&x, self.kernels)?, train)?.relu()?;
            x = max_pool2d(&x, 3, 2, 1)?;
        }
        for b in &self.blocks {
            x = b.forward(&x, train, self.kernels)?;
        }
        x.mean(D::Minus1)?.mean(D::Minus1)
    }
}

/// Loads a torchvision/timm ResNet safetensors file into the parameters under `prefix`.
/// Tensors the trunk does not have (`fc.*`, `*.num_batches_tracked`) are ignored; a missing
/// tensor or a shape mismatch is an error naming the file and the tensor.
pub fn load_torchvision(ps: &ParamStore, prefix: &str, path: &Path) -> Result<()> {
    let tensors: HashMap<String, Tensor> = crate::params::read_safetensors(path, ps.device())?
        .into_iter()
        .filter(|(n, _)| !n.ends_with("num_batches_tracked") && !n.starts_with("fc."))
        .collect();
    for (name, t) in &tensors {
        if !matches!(t.dtype(), DType::F32 | DType::F16 | DType::BF16 | DType::F64) {
            return Err(ModelError::Safetensors {
                path: path.to_path_buf(),
                message: format!("tensor `{name}` has dtype {:?}, expected a float type", t.dtype()),
            });
        }
    }
    ps.assign_from(path, &tensors, prefix)
}
