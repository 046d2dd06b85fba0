//! # hyperpose-kernels
//!
//! **The fused CPU kernels as candle custom ops, and the process settings they want; nothing
//! here knows of models, datasets or training.**
//!
//! candle 0.11 runs a ResNet training step on the CPU about 4× slower than PyTorch
//! (reference §8): the convolution input gradient is a plain loop, elementwise ops run on
//! one thread and gradients are computed for constants. The ops here keep candle's autograd
//! (each is a `CustomOp` whose `bwd` returns the exact gradient) but do the arithmetic with
//! im2col + `gemm` and multi-threaded fused loops. Each is checked against the candle op it
//! replaces, in value and in gradient (finite differences in f64), in hyperpose-model's
//! `tests/ops_trunk.rs` (convolution, batch norm, max pool) and `tests/ops_head.rs` (generated
//! MLP, hyper-layer linear, IPDF dense layers).
//!
//! - the ops, one module per op they serve: [`conv`] (with its direct and small-plane AVX2
//!   kernels), [`bn`], [`maxpool`], [`dense`] (IPDF's layers), [`mlp`] (the generated MLP and
//!   the hyper-layer's linear, whose AVX2 products are in `hyper_linear`), [`klein`] (the
//!   generated MLP on Klein-group queries);
//! - [`deferred_grad`], the exception to "the exact gradient in the store": the hyper-layer's
//!   weight gradient can be left as its two factors, for Adam to form inside its update;
//! - [`profile`]: the per-op timing regions; [`simd`]: which instruction sets run;
//! - [`alloc`], [`fpenv`] and [`threads`]: the allocator, float environment and thread
//!   settings a training process wants.
//!
//! They apply to f32 and f64 tensors on the CPU when the model's [`Kernels`] is `Fused`; everywhere
//! else (CUDA, [`Kernels::Candle`]) the layers use candle's own ops.
//!
//! ```
//! use candle_core::{Device, Tensor};
//! use hyperpose_kernels::{fused, Kernels};
//!
//! let x = Tensor::zeros((2, 3), candle_core::DType::F32, &Device::Cpu)?;
//! assert!(fused(Kernels::Fused, &x));
//! assert!(!fused(Kernels::Candle, &x));
//! # Ok::<(), candle_core::Error>(())
//! ```

#![warn(missing_docs)]

use candle_core::{CpuStorage, DType, Device, Layout, Tensor, WithDType};

use serde::{Deserialize, Serialize};

pub mod adam_update;
pub mod alloc;
pub mod bn;
pub mod conv;
pub mod deferred_grad;
pub mod dense;
pub mod fpenv;
pub(crate) mod gemm;
#[cfg(target_arch = "x86_64")]
mod hyper_linear;
pub mod klein;
pub mod maxpool;
pub mod mlp;
pub mod profile;
pub mod simd;
pub mod storage;
pub mod threads;

/// The implementation of the network's layers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Kernels {
    /// HyperPose's fused CPU kernels (candle custom ops with hand-written backward passes)
    /// where they apply — f32 or f64 on the CPU — and candle's ops elsewhere (e.g. CUDA).
    #[default]
    Fused,
    /// candle's own ops everywhere (the reference path).
    Candle,
}

/// Whether the fused CPU kernels apply to `t` under `kernels`.
pub fn fused(kernels: Kernels, t: &Tensor) -> bool {
    kernels == Kernels::Fused && matches!(t.device(), Device::Cpu) && matches!(t.dtype(), DType::F32 | DType::F64)
}

/// The forward pass of a three-input fused op, generic over the float type, so that
/// [`cpu_fwd3`] can do the f32/f64 dispatch once for every such op.
pub(crate) trait Forward3 {
    /// The output values from the three inputs' contiguous values.
    fn forward3<T: WithDType>(&self, a: &[T], b: &[T], c: &[T]) -> Vec<T>;
}

/// `op`'s forward on three CPU storages of one float type (f32 or f64); `name` is the op's,
/// for errors.
pub(crate) fn cpu_fwd3<O: Forward3>(
    op: &O,
    name: &str,
    [(s1, l1), (s2, l2), (s3, l3)]: [(&CpuStorage, &Layout); 3],
) -> candle_core::Result<CpuStorage> {
    use storage::cpu_slice;
    Ok(match s1 {
        CpuStorage::F32(_) => CpuStorage::F32(op.forward3::<f32>(
            cpu_slice(s1, l1, name)?,
            cpu_slice(s2, l2, name)?,
            cpu_slice(s3, l3, name)?,
        )),
        CpuStorage::F64(_) => CpuStorage::F64(op.forward3::<f64>(
            cpu_slice(s1, l1, name)?,
            cpu_slice(s2, l2, name)?,
            cpu_slice(s3, l3, name)?,
        )),
        _ => candle_core::bail!("{name}: f32 or f64 only"),
    })
}
