//! # hyperpose-kernels
//!
//! **The fused CPU kernels as candle custom ops, and the process settings they want; nothing
//! here knows of models or datasets.**
//!
//! candle 0.11 runs a ResNet training step on the CPU about 4× slower than PyTorch
//! (reference §8): the convolution input gradient is a plain loop, elementwise ops run on
//! one thread and gradients are computed for constants. The ops here keep candle's autograd
//! (each is a `CustomOp` whose `bwd` returns the exact gradient) but do the arithmetic with
//! im2col + `gemm` and multi-threaded fused loops. Each is checked against the candle op it
//! replaces, in value and in gradient (finite differences in f64), in hyperpose-model's
//! `tests/ops_trunk.rs` (convolution, batch norm, max pool) and `tests/ops_head.rs` (generated
//! MLP, Klein groups, hyper-layer linear and its deferred gradient, IPDF dense layers).
//!
//! - the ops, one module per op they serve: [`conv`] (with its direct and small-plane AVX2
//!   kernels), [`bn`], [`maxpool`], [`dense`] (IPDF's layers), [`mlp`] (the generated MLP and
//!   the hyper-layer's linear, whose AVX2 products are in `hyper_linear`), [`klein`] (the
//!   generated MLP on Klein-group queries), [`grid_mlp`] (the grid density's per-row arithmetic);
//! - [`deferred_grad`], the exception to "the exact gradient in the store": the hyper-layer's
//!   weight gradient can be left as its two factors, for Adam to form inside its update;
//! - [`adam_update`]: Adam's element and slice update, which the optimiser and the deferred
//!   gradient share; [`storage`]: the CPU storages the kernels read and write;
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

/// The candle side of a three-input fused op, written once for every such op: its `name`, a
/// forward pass that hands the inputs' contiguous f32 or f64 values to the op's own
/// `forward::<T>` inside a profile region and declares the output shape, and a backward pass
/// that runs the op's own `tensor_backward` inside another region. The op itself then holds only its
/// arithmetic: `forward`, `tensor_backward` and the sizes `shape` reads.
macro_rules! fused_op3 {
    ($op:ty {
        name: $name:literal,
        label: $label:literal,
        regions: ($fwd:literal, $bwd:literal),
        shape: |$this:ident| $shape:expr $(,)?
    }) => {
        impl $crate::Forward3 for $op {
            fn forward3<T: candle_core::WithDType>(&self, a: &[T], b: &[T], c: &[T]) -> Vec<T> {
                self.forward(a, b, c)
            }
        }

        impl candle_core::CustomOp3 for $op {
            fn name(&self) -> &'static str {
                $name
            }

            fn cpu_fwd(
                &self,
                s1: &candle_core::CpuStorage,
                l1: &candle_core::Layout,
                s2: &candle_core::CpuStorage,
                l2: &candle_core::Layout,
                s3: &candle_core::CpuStorage,
                l3: &candle_core::Layout,
            ) -> candle_core::Result<(candle_core::CpuStorage, candle_core::Shape)> {
                let _g = $crate::profile::scope($fwd);
                let out = $crate::cpu_fwd3(self, $label, [(s1, l1), (s2, l2), (s3, l3)])?;
                let $this = self;
                Ok((out, candle_core::Shape::from($shape)))
            }

            fn bwd(
                &self,
                a: &candle_core::Tensor,
                b: &candle_core::Tensor,
                c: &candle_core::Tensor,
                res: &candle_core::Tensor,
                grad: &candle_core::Tensor,
            ) -> candle_core::Result<(
                Option<candle_core::Tensor>,
                Option<candle_core::Tensor>,
                Option<candle_core::Tensor>,
            )> {
                let _g = $crate::profile::scope($bwd);
                self.tensor_backward(a, b, c, res, grad)
            }
        }
    };
}

pub mod adam_update;
pub mod alloc;
pub mod bn;
pub mod conv;
pub mod deferred_grad;
pub mod dense;
pub mod fpenv;
pub(crate) mod gemm;
pub mod grid_mlp;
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
/// [`cpu_fwd3`] can do the f32/f64 dispatch once for every such op (`fused_op3!`).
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
