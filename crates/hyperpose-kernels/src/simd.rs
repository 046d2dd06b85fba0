//! Which instruction sets the fused CPU kernels use, and the switch that forces the portable ones.
//!
//! The kernels detect AVX2, FMA and AVX-512F at run time on x86-64 and run portable Rust
//! everywhere else: on aarch64 (Apple Silicon, Graviton), and on an x86-64 CPU without them.
//! Setting the environment variable `HYPERPOSE_KERNELS=portable` makes every kernel take its
//! portable path on any CPU, which is what an ARM machine runs: CI tests that path on x86 with it,
//! and a user can time what a machine without the SIMD kernels costs (docs/platforms.md). The
//! variable is read once, the first time a kernel asks; `auto` (or unset) detects.
//!
//! ```
//! use hyperpose_kernels::simd;
//! // On an x86-64 CPU with AVX2 and FMA (and without the variable) this is "avx2+fma".
//! println!("the fused kernels use {}", simd::describe());
//! if simd::portable() {
//!     assert!(!simd::avx2_fma() && !simd::avx512f());
//! }
//! ```

use std::sync::atomic::{AtomicU8, Ordering};

/// The environment variable that forces the portable kernels (`portable`) or detects (`auto`).
pub const ENV: &str = "HYPERPOSE_KERNELS";

const AVX2: u8 = 1;
const FMA: u8 = 2;
const AVX512F: u8 = 4;
const PORTABLE: u8 = 8;
const KNOWN: u8 = 128;

/// The detected features, `KNOWN` once set: one relaxed load per kernel call, as cheap as the
/// standard library's own detection cache.
static FEATURES: AtomicU8 = AtomicU8::new(0);

fn features() -> u8 {
    let f = FEATURES.load(Ordering::Relaxed);
    if f & KNOWN != 0 {
        return f;
    }
    let f = detect(std::env::var(ENV).ok().as_deref()) | KNOWN;
    FEATURES.store(f, Ordering::Relaxed);
    f
}

/// What a value of [`ENV`] asks for: `Some(true)` the portable kernels, `Some(false)` detection
/// (`auto` or empty), `None` a value it does not know (the binary refuses it).
pub fn parse_env(value: &str) -> Option<bool> {
    match value.trim() {
        v if v.eq_ignore_ascii_case("portable") => Some(true),
        v if v.is_empty() || v.eq_ignore_ascii_case("auto") => Some(false),
        _ => None,
    }
}

/// The feature bits for a value of [`ENV`]; a value [`parse_env`] does not know is reported
/// and read as `auto`.
fn detect(env: Option<&str>) -> u8 {
    match env.map(|v| (v, parse_env(v))) {
        Some((_, Some(true))) => return PORTABLE,
        None | Some((_, Some(false))) => {}
        Some((v, None)) => eprintln!("warning: {ENV}={v} is not `auto` or `portable`; detecting the CPU's features"),
    }
    #[allow(unused_mut)]
    let mut f = 0;
    #[cfg(target_arch = "x86_64")]
    {
        if is_x86_feature_detected!("avx2") {
            f |= AVX2;
        }
        if is_x86_feature_detected!("fma") {
            f |= FMA;
        }
        if is_x86_feature_detected!("avx512f") {
            f |= AVX512F;
        }
    }
    f
}

/// Whether the portable kernels were forced (`HYPERPOSE_KERNELS=portable`).
pub fn portable() -> bool {
    features() & PORTABLE != 0
}

/// Whether the kernels that need AVX2 alone may run.
#[inline]
pub fn avx2() -> bool {
    features() & AVX2 != 0
}

/// Whether the kernels that need AVX2 and FMA may run.
#[inline]
pub fn avx2_fma() -> bool {
    features() & (AVX2 | FMA) == AVX2 | FMA
}

/// Whether the kernels that need AVX-512F may run.
#[inline]
pub fn avx512f() -> bool {
    features() & AVX512F != 0
}

/// The widest instruction set the kernels use here, in words: `avx512f`, `avx2+fma`, `avx2`,
/// `portable (HYPERPOSE_KERNELS=portable)` or `portable (this CPU)`.
pub fn describe() -> &'static str {
    if avx512f() {
        "avx512f"
    } else if avx2_fma() {
        "avx2+fma"
    } else if avx2() {
        "avx2"
    } else if portable() {
        "portable (HYPERPOSE_KERNELS=portable)"
    } else {
        "portable (this CPU)"
    }
}

/// One pattern for a kernel whose portable body the compiler vectorises well once it may use
/// wider instructions: defines the function (or method) `$name` that runs `$body` compiled
/// for the first listed instruction set that this module allows (its check, e.g.
/// [`avx2_fma`]), else the portable build of the same body. Mark the body `#[inline(always)]`
/// so that each build inlines it. The arithmetic is the body's in every build, so the results
/// agree to the bit when the body does not rely on fused multiply-adds.
///
/// ```
/// /// Σ x² over a slice.
/// #[inline(always)]
/// fn sum_squares_generic(x: &[f32]) -> f32 {
///     x.iter().map(|v| v * v).sum()
/// }
///
/// hyperpose_kernels::simd_versions! {
///     /// Σ x², on AVX2 where the CPU has it.
///     fn sum_squares(x: &[f32]) -> f32 = sum_squares_generic
///         for ["avx2" if hyperpose_kernels::simd::avx2]
/// }
///
/// assert_eq!(sum_squares(&[1.0, 2.0, 3.0]), 14.0);
/// ```
#[macro_export]
macro_rules! simd_versions {
    (
        $(#[$meta:meta])*
        $vis:vis fn $name:ident $(<$($g:ident : $b:path),+>)? ($($arg:ident : $ty:ty),* $(,)?) $(-> $ret:ty)?
            = $body:ident for [$($feat:literal if $check:path),+ $(,)?]
    ) => {
        $(#[$meta])*
        $vis fn $name $(<$($g: $b),+>)? ($($arg: $ty),*) $(-> $ret)? {
            $crate::simd_versions!(@first [$(<$($g: $b),+>)?] ($($arg: $ty),*) [$(-> $ret)?]
                { $body($($arg),*) } ($($arg),*) ; $($feat if $check),+);
            $body($($arg),*)
        }
    };
    (
        $(#[$meta:meta])*
        $vis:vis fn $name:ident(&self $(, $arg:ident : $ty:ty)* $(,)?) $(-> $ret:ty)?
            = <$self_ty:ty>::$body:ident for [$($feat:literal if $check:path),+ $(,)?]
    ) => {
        $(#[$meta])*
        $vis fn $name(&self $(, $arg: $ty)*) $(-> $ret)? {
            $crate::simd_versions!(@first [] (this: &$self_ty $(, $arg: $ty)*) [$(-> $ret)?]
                { <$self_ty>::$body(this $(, $arg)*) } (self $(, $arg)*) ; $($feat if $check),+);
            self.$body($($arg),*)
        }
    };
    // The builds in the order listed.
    (@first [$($gen:tt)*] ($($params:tt)*) [$($ret:tt)*] {$($inner:tt)*} ($($call:tt)*) ;
        $feat:literal if $check:path $(,)?) => {
        $crate::simd_versions!(@one [$($gen)*] ($($params)*) [$($ret)*] {$($inner)*} ($($call)*) ; $feat if $check);
    };
    (@first [$($gen:tt)*] ($($params:tt)*) [$($ret:tt)*] {$($inner:tt)*} ($($call:tt)*) ;
        $feat:literal if $check:path, $($rest:tt)+) => {
        $crate::simd_versions!(@one [$($gen)*] ($($params)*) [$($ret)*] {$($inner)*} ($($call)*) ; $feat if $check);
        $crate::simd_versions!(@first [$($gen)*] ($($params)*) [$($ret)*] {$($inner)*} ($($call)*) ; $($rest)+);
    };
    // The build for `$feat`, which returns when `$check()` allows it.
    (@one [$($gen:tt)*] ($($params:tt)*) [$($ret:tt)*] {$($inner:tt)*} ($($call:tt)*) ;
        $feat:literal if $check:path) => {
        #[cfg(target_arch = "x86_64")]
        {
            if $check() {
                #[target_feature(enable = $feat)]
                unsafe fn variant $($gen)* ($($params)*) $($ret)* {
                    $($inner)*
                }
                // SAFETY: the CPU has these instruction sets, checked just above.
                return unsafe { variant($($call)*) };
            }
        }
    };
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn portable_turns_every_feature_off() {
        assert_eq!(detect(Some("portable")), PORTABLE);
        assert_eq!(detect(Some(" Portable ")), PORTABLE);
        assert_eq!(detect(Some("auto")), detect(None));
        assert_eq!(detect(Some("avx9")), detect(None), "an unknown value detects");
        #[cfg(target_arch = "x86_64")]
        assert_eq!(detect(None) & AVX2 != 0, is_x86_feature_detected!("avx2"));
        #[cfg(not(target_arch = "x86_64"))]
        assert_eq!(detect(None), 0, "no SIMD kernels off x86-64");
    }

    #[test]
    fn the_switch_follows_the_environment() {
        let forced = std::env::var(ENV).is_ok_and(|v| parse_env(&v) == Some(true));
        assert_eq!(portable(), forced);
        if forced {
            assert!(!avx2() && !avx2_fma() && !avx512f());
            assert_eq!(describe(), "portable (HYPERPOSE_KERNELS=portable)");
        }
    }
}
