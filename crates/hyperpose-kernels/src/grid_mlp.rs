//! The grid density's per-row arithmetic: what the model's generated MLP (and IPDF's dense
//! layers) do to each block of grid rotations once their first-layer products are formed.
//!
//! - [`epilogue`]: bias + ReLU + dot with the output weights, row by row;
//! - [`orbit_epilogue`]: the same for the eight related rotations of one sign orbit at once
//!   (the model's grid density shares one product among them), in AVX2 registers where the CPU
//!   has them;
//! - [`gemm_row_major`]: the single-threaded products that feed them.

crate::simd_versions! {
    /// `out[r] = b2 + Σ_j relu(hid[r, j] + b1[j]) · w2[j]`.
    pub fn epilogue(hid: &[f32], b1: &[f32], w2: &[f32], b2: f32, out: &mut [f32])
        = epilogue_generic for ["avx2,fma" if crate::simd::avx2_fma]
}

/// Lanes of independent partial sums: a single accumulator would serialise the row's 256
/// additions on the adder's latency (floating-point sums are not reassociated by the compiler).
const LANES: usize = 16;

#[inline(always)]
fn epilogue_generic(hid: &[f32], b1: &[f32], w2: &[f32], b2: f32, out: &mut [f32]) {
    let h = b1.len();
    let main = h - h % LANES;
    for (row, o) in hid.chunks_exact(h).zip(out.iter_mut()) {
        let mut acc = [0f32; LANES];
        for ((x, b), w) in
            row[..main].chunks_exact(LANES).zip(b1[..main].chunks_exact(LANES)).zip(w2[..main].chunks_exact(LANES))
        {
            for l in 0..LANES {
                acc[l] += (x[l] + b[l]).max(0.0) * w[l];
            }
        }
        let mut total: f32 = acc.iter().sum();
        for j in main..h {
            total += (row[j] + b1[j]).max(0.0) * w2[j];
        }
        *o = total + b2;
    }
}

/// `c [rows×n] = a [rows×k] (row stride a_rs) · b [k×n]`, all row-major.
pub fn gemm_row_major(rows: usize, n: usize, k: usize, a: &[f32], a_rs: usize, b: &[f32], c: &mut [f32]) {
    assert!(rows == 0 || (a.len() >= (rows - 1) * a_rs + k && b.len() >= k * n && c.len() >= rows * n), "gemm shapes");
    // SAFETY: the assertion above checks that the pointers cover the three matrices with the
    // given strides (column stride 1).
    unsafe {
        gemm::gemm(
            rows,
            n,
            k,
            c.as_mut_ptr(),
            1,
            n as isize,
            false,
            a.as_ptr(),
            1,
            a_rs as isize,
            b.as_ptr(),
            1,
            n as isize,
            0.0f32,
            1.0f32,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// Logits of one representative row's 8 related rotations, `[member][sign of the sines]`.
pub type RowLogits = [[f32; 2]; 4];

/// The 8 logits of one representative row from its products `[C·W_c, S₀W₀', S₁W₁', S₂W₂']`
/// and the members' biases `[4×H]`: member `g` adds `±s_g·(S₀W₀', S₁W₁', S₂W₂')` with `s_g` the signs of the rows under the four
/// rotations of the orbit, `(+,+,+)`, `(+,−,−)`, `(−,+,−)`, `(−,−,+)`.
#[inline(always)]
pub fn orbit_epilogue(prods: [&[f32]; 4], bias: &[f32], w2: &[f32], b2: f32) -> RowLogits {
    assert!(prods.iter().all(|p| p.len() == w2.len()) && bias.len() == 4 * w2.len(), "epilogue shapes");
    #[cfg(target_arch = "x86_64")]
    {
        if crate::simd::avx2_fma() {
            // SAFETY: the CPU supports AVX2 and FMA (checked just above); the shapes are
            // checked by the assertion.
            return unsafe { orbit_epilogue_avx2(prods, bias, w2, b2) };
        }
    }
    orbit_epilogue_tail(prods, bias, w2, [[b2; 2]; 4], 0)
}

/// [`orbit_epilogue`] in 8-lane AVX registers (written with intrinsics: the auto-vectoriser
/// kept the 64 partial sums in memory, one scalar at a time).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn orbit_epilogue_avx2(prods: [&[f32]; 4], bias: &[f32], w2: &[f32], b2: f32) -> RowLogits {
    use std::arch::x86_64::*;
    let hd = w2.len();
    let main = hd - hd % 8;
    let zero = _mm256_setzero_ps();
    let mut acc = [zero; 8];
    let ld = |x: &[f32], j: usize| {
        debug_assert!(j + 8 <= x.len());
        // SAFETY: every call below reads 8 floats inside `x`: j + 8 ≤ main ≤ H for the
        // products and w2, and g·H + j + 8 ≤ 4H for the biases.
        unsafe { _mm256_loadu_ps(x.as_ptr().add(j)) }
    };
    for jb in (0..main).step_by(8) {
        let c = ld(prods[0], jb);
        let a0 = ld(prods[1], jb);
        let a1 = ld(prods[2], jb);
        let a2 = ld(prods[3], jb);
        let w = ld(w2, jb);
        let s = _mm256_add_ps(a1, a2);
        let d = _mm256_sub_ps(a1, a2);
        let r = [
            _mm256_add_ps(a0, s),
            _mm256_sub_ps(a0, s),
            _mm256_sub_ps(d, a0),
            _mm256_sub_ps(zero, _mm256_add_ps(a0, d)),
        ];
        for g in 0..4 {
            let t = _mm256_add_ps(ld(bias, g * hd + jb), c);
            let plus = _mm256_max_ps(_mm256_add_ps(t, r[g]), zero);
            let minus = _mm256_max_ps(_mm256_sub_ps(t, r[g]), zero);
            acc[2 * g] = _mm256_fmadd_ps(plus, w, acc[2 * g]);
            acc[2 * g + 1] = _mm256_fmadd_ps(minus, w, acc[2 * g + 1]);
        }
    }
    let mut out = [[b2; 2]; 4];
    for (k, a) in acc.iter().enumerate() {
        let mut lanes = [0f32; 8];
        // SAFETY: `lanes` holds 8 floats.
        unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), *a) };
        out[k / 2][k % 2] += lanes.iter().sum::<f32>();
    }
    orbit_epilogue_tail(prods, bias, w2, out, main)
}

/// The epilogue's columns `from..H`, added to `out`.
#[inline(always)]
pub fn orbit_epilogue_tail(prods: [&[f32]; 4], bias: &[f32], w2: &[f32], mut out: RowLogits, from: usize) -> RowLogits {
    let hd = w2.len();
    for j in from..hd {
        let (c, a0, a1, a2) = (prods[0][j], prods[1][j], prods[2][j], prods[3][j]);
        let r = [a0 + a1 + a2, a0 - a1 - a2, a1 - a0 - a2, a2 - a0 - a1];
        for g in 0..4 {
            let t = bias[g * hd + j] + c;
            out[g][0] += (t + r[g]).max(0.0) * w2[j];
            out[g][1] += (t - r[g]).max(0.0) * w2[j];
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn vector_epilogue_matches_the_scalar_one() {
        for h in [8, 21, 256] {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(h as u64);
            let mut v = |n: usize, s: f32| -> Vec<f32> { (0..n).map(|_| rng.random_range(-s..s)).collect() };
            let (w1, w2, b2) = (v(6 * h, 0.5), v(h, 1.0), 0.3f32);
            let prods = [&w1[..h], &w1[h..2 * h], &w1[2 * h..3 * h], &w1[3 * h..4 * h]];
            let bias = &w1[2 * h..6 * h];
            let fast = orbit_epilogue(prods, bias, &w2, b2);
            let slow = orbit_epilogue_tail(prods, bias, &w2, [[b2; 2]; 4], 0);
            for (f, s) in fast.as_flattened().iter().zip(slow.as_flattened()) {
                assert!((f - s).abs() < 1e-4 * (1.0 + s.abs()), "H = {h}: {f} vs {s}");
            }
            assert!(slow.as_flattened().iter().any(|&v| (v - b2).abs() > 1e-3), "H = {h}: vacuous");
        }
    }
}
