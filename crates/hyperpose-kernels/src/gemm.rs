//! The two ways the fused kernels call `gemm` with explicit strides: [`parallel`] (on rayon's
//! threads when the product is large, for whole-batch convolutions) and [`single`] (one
//! thread, for the many small products that the kernels themselves run in parallel), and the
//! pointer type those parallel tasks write through.

use candle_core::WithDType;

use super::profile;

/// `dst [m×n] = (read_dst ? dst : 0) + lhs [m×k] · rhs [k×n]`, every matrix given by a
/// pointer, a row stride and a column stride (in elements).
///
/// # Safety
/// Each pointer must cover its matrix at the given strides, and `dst` must not alias `lhs`
/// or `rhs`.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn parallel<T: WithDType>(
    m: usize,
    n: usize,
    k: usize,
    dst: *mut T,
    dst_rs: usize,
    dst_cs: usize,
    read_dst: bool,
    lhs: *const T,
    lhs_rs: usize,
    lhs_cs: usize,
    rhs: *const T,
    rhs_rs: usize,
    rhs_cs: usize,
) {
    let _p = profile::scope("conv.gemm");
    let threads = rayon::current_num_threads();
    let par =
        if threads > 1 && m * n * k > 1 << 16 { gemm::Parallelism::Rayon(threads) } else { gemm::Parallelism::None };
    gemm::gemm(
        m,
        n,
        k,
        dst,
        dst_cs as isize,
        dst_rs as isize,
        read_dst,
        lhs,
        lhs_cs as isize,
        lhs_rs as isize,
        rhs,
        rhs_cs as isize,
        rhs_rs as isize,
        T::from_f64(1.0),
        T::from_f64(1.0),
        false,
        false,
        false,
        par,
    );
}

/// `c [m×n] (+)= a · b` with explicit (row, column) strides (`c`'s columns are adjacent),
/// single-threaded.
///
/// # Safety
/// The pointers with their strides must cover `m×k`, `k×n` and `m×n` matrices.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn single<T: Copy + 'static>(
    m: usize,
    n: usize,
    k: usize,
    c: *mut T,
    c_rs: isize,
    a: *const T,
    a_rs: isize,
    a_cs: isize,
    b: *const T,
    b_rs: isize,
    b_cs: isize,
    accumulate: bool,
    one: T,
) {
    // alpha (the factor of c's old value) is read only when accumulating.
    gemm::gemm(
        m,
        n,
        k,
        c,
        1,
        c_rs,
        accumulate,
        a,
        a_cs,
        a_rs,
        b,
        b_cs,
        b_rs,
        one,
        one,
        false,
        false,
        false,
        gemm::Parallelism::None,
    );
}

/// A raw pointer that may cross threads: every task writes a disjoint set of columns.
#[derive(Clone, Copy)]
pub(crate) struct SendPtr<T>(pub(crate) *mut T);
// SAFETY: used only to write disjoint elements from rayon tasks (see `LinearOp::forward`).
unsafe impl<T> Send for SendPtr<T> {}
// SAFETY: as above.
unsafe impl<T> Sync for SendPtr<T> {}

impl<T> SendPtr<T> {
    /// The pointer; a method, so that a closure calling it captures the whole `SendPtr`
    /// (which is `Sync`) rather than its raw field.
    pub(crate) fn ptr(&self) -> *mut T {
        self.0
    }
}
