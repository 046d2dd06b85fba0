//! Which threads run candle's element-wise ops on the CPU.
//!
//! candle splits an element-wise op of 64 Ki elements or more (over a ResNet's first stages:
//! a sum of two gradients in the backward pass, a cast, a ReLU outside the fused kernels)
//! over a barrier pool of its own, beside rayon's pool that runs the matrix products and
//! HyperPose's fused kernels. After each op the pool's workers spin for 25 000 pauses before
//! they sleep, on the cores that rayon's threads need for the product that follows, and an
//! op that finds a worker asleep waits for it to wake. On the 2-core machine of
//! docs/performance.md ("candle's element-wise workers") a training step of the tuned model
//! is 14 % faster with the ops on the calling thread alone. The ops are element by element, so the results are bit for bit the same.
//!
//! candle reads its setting from `CANDLE_NUM_THREADS` when the pool is first used, so it
//! must be chosen before any tensor op, while the process has one thread: the `hyperpose`
//! binary calls [`prefer_serial_elementwise`] first thing. The library never sets it by
//! itself.
//!
//! ```
//! // The pool's size is fixed at its first use; whatever it is, the caller takes part.
//! let threads = hyperpose_kernels::threads::elementwise_threads();
//! assert!(threads >= 1);
//! assert_eq!(threads, hyperpose_kernels::threads::elementwise_threads());
//! ```

/// candle's environment variable for its element-wise pool (the caller included).
pub const CANDLE_NUM_THREADS: &str = "CANDLE_NUM_THREADS";
/// candle's environment variable for how long the pool's workers spin before they sleep.
pub const CANDLE_BARRIER_POOL_SPIN_LIMIT: &str = "CANDLE_BARRIER_POOL_SPIN_LIMIT";

/// Sets `CANDLE_NUM_THREADS=1` unless the user has set it (or candle's spin limit, which
/// says they tuned the pool themselves). Returns
/// whether it set it.
///
/// Call it at the start of `main`, before any other thread exists: setting a process's
/// environment while another thread reads it is undefined behaviour on most platforms.
pub fn prefer_serial_elementwise() -> bool {
    let chosen =
        std::env::var_os(CANDLE_NUM_THREADS).is_some() || std::env::var_os(CANDLE_BARRIER_POOL_SPIN_LIMIT).is_some();
    if !chosen {
        std::env::set_var(CANDLE_NUM_THREADS, "1");
    }
    !chosen
}

/// How many threads run candle's element-wise ops: its barrier pool's workers and the
/// caller. Starts the pool if no op has yet.
pub fn elementwise_threads() -> usize {
    candle_core::utils::barrier_pool().n_workers() + 1
}
