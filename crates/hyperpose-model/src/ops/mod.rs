//! Fused CPU kernels as candle custom ops with hand-written backward passes.
//!
//! candle 0.11 runs a ResNet training step on the CPU about 4× slower than PyTorch
//! (reference §8): the convolution input gradient is a plain loop, elementwise ops run on
//! one thread and gradients are computed for constants. The ops here keep candle's autograd
//! (each is a `CustomOp` whose `bwd` returns the exact gradient) but do the arithmetic with
//! im2col + `gemm` and multi-threaded fused loops. Each is checked against the candle op it
//! replaces, in value and in gradient (finite differences in f64), in `tests/ops_trunk.rs`
//! (convolution, batch norm, max pool) and `tests/ops_head.rs` (generated MLP, hyper-layer
//! linear, IPDF dense layers).
//!
//! [`outer`] is the exception to "the exact gradient in the store": the hyper-layer's weight
//! gradient can be left as its two factors, for Adam to form inside its update.
//!
//! They apply to f32 and f64 tensors on the CPU when the model's [`Kernels`] is `Fused`; everywhere
//! else (CUDA, [`Kernels::Candle`]) the layers use candle's own ops.

use candle_core::{CpuStorage, DType, Device, Layout, Tensor, WithDType};

use crate::config::Kernels;

pub(crate) mod adam_update;
pub mod bn;
pub mod conv;
pub mod dense;
#[cfg(target_arch = "x86_64")]
mod direct;
pub(crate) mod gemm;
pub mod klein;
#[cfg(target_arch = "x86_64")]
mod lanes;
pub mod maxpool;
pub mod mlp;
pub mod outer;
pub mod profile;
#[cfg(target_arch = "x86_64")]
mod skinny;
pub(crate) mod storage;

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
