//! glibc allocator settings for training.
//!
//! candle allocates and frees large tensors every step; with glibc's defaults the big ones
//! are served by `mmap` and returned with `munmap`, so every step pays page faults and
//! zeroing for hundreds of MB (reference §8; the figure is in docs/performance.md, "Figures
//! behind the kernels"). Disabling mmap for allocations and never trimming the heap keeps the
//! memory in the process for reuse.

/// Applies `M_MMAP_MAX = 0`, `M_TRIM_THRESHOLD = max`, `M_TOP_PAD = 256 MiB` (glibc on Linux
/// only; elsewhere a no-op). Returns whether the settings were applied.
pub fn tune_allocator() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // M_TRIM_THRESHOLD = -1, M_TOP_PAD = -2, M_MMAP_MAX = -4 in glibc's malloc.h.
        const M_TRIM_THRESHOLD: libc::c_int = -1;
        const M_TOP_PAD: libc::c_int = -2;
        const M_MMAP_MAX: libc::c_int = -4;
        // SAFETY: mallopt only changes allocator tuning parameters; it is safe to call at
        // any time from any thread.
        unsafe {
            let a = libc::mallopt(M_MMAP_MAX, 0);
            let b = libc::mallopt(M_TRIM_THRESHOLD, libc::c_int::MAX);
            let c = libc::mallopt(M_TOP_PAD, 256 << 20);
            a == 1 && b == 1 && c == 1
        }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_settings_apply_on_glibc_and_nowhere_else() {
        // glibc accepts all three on every architecture (x86-64 and aarch64 in CI).
        assert_eq!(super::tune_allocator(), cfg!(all(target_os = "linux", target_env = "gnu")));
        // The heap still serves a large block after the change.
        let v = vec![1u8; 64 << 20];
        assert_eq!(v.iter().map(|&b| usize::from(b)).sum::<usize>(), 64 << 20);
    }
}
