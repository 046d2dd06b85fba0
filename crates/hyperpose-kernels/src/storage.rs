//! CPU tensor storage for the fused kernels: contiguous slices of a tensor, and output
//! buffers built in parallel without zeroing them first.

use std::mem::MaybeUninit;

use candle_core::{CpuStorage, Device, Error, Layout, Result, Storage, Tensor, WithDType};
use rayon::prelude::*;

/// The elements of a contiguous tensor stored in `s` with layout `l`.
pub fn cpu_slice<'a, T: WithDType>(s: &'a CpuStorage, l: &Layout, op: &str) -> Result<&'a [T]> {
    let (a, b) = l
        .contiguous_offsets()
        .ok_or_else(|| Error::Msg(format!("{op}: the input of shape {:?} must be contiguous", l.shape().dims())))?;
    Ok(&T::cpu_storage_as_slice(s)?[a..b])
}

/// Runs `f` on the elements of `t` (made contiguous first), which must be a CPU tensor of `T`.
pub fn with_slice<T: WithDType, R>(t: &Tensor, op: &str, f: impl FnOnce(&[T]) -> Result<R>) -> Result<R> {
    let t = t.contiguous()?;
    let (st, l) = t.storage_and_layout();
    match &*st {
        Storage::Cpu(s) => f(cpu_slice::<T>(s, l, op)?),
        _ => Err(Error::Msg(format!("{op}: the fused kernel runs on the CPU only"))),
    }
}

/// A CPU tensor of `dims` holding `v`.
pub fn from_vec<T: WithDType>(v: Vec<T>, dims: &[usize]) -> Result<Tensor> {
    Tensor::from_vec(v, dims, &Device::Cpu)
}

/// A vector of `n` elements built in parallel chunks of `chunk` elements by `f(index, chunk)`,
/// which must write every element of its chunk (the buffer is not zeroed first: zeroing
/// costs a pass over memory that these kernels would then overwrite).
pub fn build_par<T: WithDType>(
    n: usize,
    chunk: usize,
    f: impl Fn(usize, &mut [MaybeUninit<T>]) + Sync + Send,
) -> Vec<T> {
    let mut v = Vec::with_capacity(n);
    v.spare_capacity_mut()[..n].par_chunks_mut(chunk.max(1)).enumerate().for_each(|(i, c)| f(i, c));
    // SAFETY: `f` wrote every element of every chunk, and the chunks cover 0..n.
    unsafe { v.set_len(n) };
    v
}

/// `n` elements written by `f(ptr)` (a gemm that overwrites all of them) before they are read.
///
/// # Safety
/// `f` must write all `n` elements behind the pointer.
pub unsafe fn build_with<T: WithDType>(n: usize, f: impl FnOnce(*mut T)) -> Vec<T> {
    let mut v: Vec<T> = Vec::with_capacity(n);
    f(v.as_mut_ptr());
    v.set_len(n);
    v
}

/// Zero of `T`.
#[inline]
pub fn zero<T: WithDType>() -> T {
    T::from_f64(0.0)
}
