//! Flushing subnormal floats to zero in the threads that train.
//!
//! Once a model is sharp, most of the queries of an image sit 87 or more nats below its
//! peak, so their softmax probabilities, and the gradients that flow back from them through
//! the head, are subnormal (below `f32::MIN_POSITIVE`, 1.2·10⁻³⁸). x86 cores compute FMAs
//! on subnormal operands in microcode, tens of times slower than on normal ones, so a training
//! step slows down as the model sharpens (docs/performance.md, "Subnormal floats";
//! docs/experiments.md #58–#60). Flushing them costs nothing and changes only values that are within 10⁻³⁸ of zero.
//! TensorFlow does the same in its CPU thread pools.
//!
//! The flags (MXCSR's FTZ and DAZ on x86-64, FPCR's FZ on AArch64) belong to a thread, so
//! [`flush_subnormals`] sets them on the calling thread, on every thread of rayon's global
//! pool (gemm and the fused kernels) and on candle's barrier pool (its element-wise ops).
//! Elsewhere it is a no-op.
//!
//! ```
//! use std::hint::black_box;
//! // On a thread of its own, so that the caller's floating-point state is left alone.
//! let tiny = std::thread::spawn(|| {
//!     let on = hyperpose_kernels::fpenv::flush_this_thread();
//!     (on, black_box(f32::MIN_POSITIVE) * black_box(0.3))
//! })
//! .join()
//! .unwrap();
//! match tiny {
//!     (true, product) => assert_eq!(product, 0.0),
//!     (false, product) => assert!(product > 0.0 && product < f32::MIN_POSITIVE),
//! }
//! ```

/// Sets flush-to-zero (and denormals-are-zero where the CPU has it) on the calling thread.
/// Returns whether this target supports it.
pub fn flush_this_thread() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        // MXCSR bit 15 (FTZ) flushes subnormal results, bit 6 (DAZ) reads subnormal inputs
        // as zero; both are needed, since gradients arrive already subnormal.
        const FTZ_DAZ: u32 = (1 << 15) | (1 << 6);
        let mut csr: u32 = 0;
        // SAFETY: stmxcsr/ldmxcsr read and write this thread's SSE control register; the
        // value written differs from the one read only in the FTZ and DAZ bits, which every
        // x86-64 CPU with SSE2 (all of them) implements.
        unsafe {
            core::arch::asm!("stmxcsr [{}]", in(reg) &mut csr, options(nostack, preserves_flags));
            csr |= FTZ_DAZ;
            core::arch::asm!("ldmxcsr [{}]", in(reg) &csr, options(nostack, preserves_flags, readonly));
        }
        true
    }
    #[cfg(target_arch = "aarch64")]
    {
        // FPCR bit 24 (FZ) flushes subnormal inputs and results of AArch64 float ops.
        let mut fpcr: u64;
        // SAFETY: reads and writes this thread's FPCR, changing only the FZ bit.
        unsafe {
            core::arch::asm!("mrs {}, fpcr", out(reg) fpcr, options(nomem, nostack, preserves_flags));
            fpcr |= 1 << 24;
            core::arch::asm!("msr fpcr, {}", in(reg) fpcr, options(nomem, nostack, preserves_flags));
        }
        true
    }
    #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
    {
        false
    }
}

/// Whether the calling thread flushes subnormals: a product of two normal floats that is
/// subnormal comes out as zero.
pub fn flushing() -> bool {
    use std::hint::black_box;
    // Inexact, so that a flush-on-underflow rule applies whatever its view of exact results.
    black_box(f32::MIN_POSITIVE) * black_box(0.3) == 0.0
}

/// Flushes subnormals to zero on the calling thread, on every thread of the current rayon
/// pool (the global one, started now if it is not yet, when called outside a pool) and on
/// candle's barrier pool. Returns whether every one of them now flushes; on targets without
/// the flags nothing changes and the result is `false`.
///
/// Call it once before training. It changes the floating-point behaviour of those threads
/// for the rest of the process, which is why the library never calls it on its own: the
/// binary does, unless `HYPERPOSE_SUBNORMALS=keep` is set.
pub fn flush_subnormals() -> bool {
    let here = flush_this_thread() && flushing();
    let pool = rayon::broadcast(|_| flush_this_thread() && flushing());
    // candle runs its element-wise ops on these threads, which no rayon pool reaches.
    let candle = on_candle_workers(|| flush_this_thread() && flushing());
    here && pool.into_iter().all(|ok| ok) && candle
}

/// Runs `f` on every thread of candle's barrier pool (the caller takes part as the last
/// worker); whether it returned true on all of them.
fn on_candle_workers(f: impl Fn() -> bool + Sync) -> bool {
    use std::sync::atomic::{AtomicBool, Ordering};
    let all = AtomicBool::new(true);
    candle_core::utils::barrier_pool().execute(|_| {
        if !f() {
            all.store(false, Ordering::Relaxed);
        }
    });
    all.into_inner()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_flushed_pool_computes_zero_where_ieee_gives_a_subnormal() {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
        let before: Vec<bool> = pool.broadcast(|_| flushing());
        assert_eq!(before, [false, false], "fresh threads follow IEEE");
        // `flush_subnormals` works on the global pool; run it inside ours to cover ours.
        let all = pool.install(flush_subnormals);
        let after: Vec<bool> = pool.broadcast(|_| flushing());
        if cfg!(any(target_arch = "x86_64", target_arch = "aarch64")) {
            assert!(all);
            assert_eq!(after, [true, true]);
            assert!(pool.install(|| on_candle_workers(flushing)), "candle's workers flush too");
            // DAZ: a subnormal input reads as zero, so x + x is zero, not 2x.
            let doubled: Vec<f32> = pool.broadcast(|_| {
                let x = std::hint::black_box(f32::from_bits(1));
                x + x
            });
            assert_eq!(doubled, [0.0, 0.0]);
        } else {
            assert!(!all);
        }
    }
}
