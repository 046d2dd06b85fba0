//! Fused CPU kernels as candle custom ops with hand-written backward passes.
//!
//! candle 0.11 runs a ResNet training step on the CPU about 4× slower than PyTorch
//! (reference §8): the convolution input gradient is a plain loop, elementwise ops run on
//! one thread and gradients are computed for constants. The ops here keep candle's autograd
//! (each is a `CustomOp` whose `bwd` returns the exact gradient) but do the arithmetic with
//! im2col + `gemm` and multi-threaded fused loops. Each is checked against the candle op it
//! replaces, in value and in gradient (finite differences in f64), in `tests/ops.rs`.
//!
//! They apply to f32 tensors on the CPU when the model's [`Kernels`] is `Fused`; everywhere
//! else (CUDA, [`Kernels::Candle`]) the layers use candle's own ops.

use candle_core::{DType, Device, Tensor};

use crate::config::Kernels;

pub mod bn;
pub mod conv;
pub mod dense;
pub mod maxpool;
pub mod mlp;
pub mod profile;

/// Whether the fused CPU kernels apply to `t` under `kernels`.
pub fn fused(kernels: Kernels, t: &Tensor) -> bool {
    kernels == Kernels::Fused && matches!(t.device(), Device::Cpu) && t.dtype() == DType::F32
}
