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

/// The row-sign patterns of a sign orbit's members, `(+,+,+)`, `(+,−,−)`, `(−,+,−)`,
/// `(−,−,+)`: the four left multiplications by `diag(±1, ±1, ±1)` that map the Hopf grid onto
/// itself. [`orbit_epilogue`]'s `members` index them.
pub const ROW_SIGN_PATTERNS: [[f32; 3]; 4] = [[1.0, 1.0, 1.0], [1.0, -1.0, -1.0], [-1.0, 1.0, -1.0], [-1.0, -1.0, 1.0]];

/// The members of a whole sign orbit: all four patterns of [`ROW_SIGN_PATTERNS`].
pub const KLEIN_MEMBERS: [usize; 4] = [0, 1, 2, 3];

/// The members of an orbit under `diag(−1, −1, 1) = Rz(π)` alone: the identity and that
/// pattern. `Rz(π)` commutes with every turn about the camera axis, so a grid turned on the
/// left keeps these orbits when it has lost the other two patterns.
pub const HALF_TURN_MEMBERS: [usize; 2] = [0, 3];

/// Logits of one representative row's related rotations, `[member][sign of the sines]`: two
/// per member of the orbit (the row and the row half a turn of tilt away).
pub type RowLogits<const N: usize> = [[f32; 2]; N];

/// The logits of one representative row from its products `[C·W_c, S₀W₀', S₁W₁', S₂W₂']`
/// and the members' biases `[N×H]`: member `n` adds `±s·(S₀W₀', S₁W₁', S₂W₂')`, with `s` the
/// row signs [`ROW_SIGN_PATTERNS`]`[members[n]]` (each index below 4).
#[inline(always)]
pub fn orbit_epilogue<const N: usize>(
    prods: [&[f32]; 4],
    bias: &[f32],
    w2: &[f32],
    b2: f32,
    members: [usize; N],
) -> RowLogits<N> {
    assert!(
        prods.iter().all(|p| p.len() == w2.len()) && bias.len() == N * w2.len() && members.iter().all(|&g| g < 4),
        "epilogue shapes"
    );
    #[cfg(target_arch = "x86_64")]
    {
        if crate::simd::avx2_fma() {
            // SAFETY: the CPU supports AVX2 and FMA (checked just above); the shapes are
            // checked by the assertion.
            return unsafe { orbit_epilogue_avx2(prods, bias, w2, b2, members) };
        }
    }
    orbit_epilogue_tail(prods, bias, w2, [[b2; 2]; N], 0, members)
}

/// The sines' signed sums `r[g]` for the four row-sign patterns, from the three rows' products.
#[inline(always)]
fn signed_sums<V: Copy>(a0: V, a1: V, a2: V, add: impl Fn(V, V) -> V, sub: impl Fn(V, V) -> V, zero: V) -> [V; 4] {
    let s = add(a1, a2);
    let d = sub(a1, a2);
    [add(a0, s), sub(a0, s), sub(d, a0), sub(zero, add(a0, d))]
}

/// [`orbit_epilogue`] in 8-lane AVX registers (written with intrinsics: the auto-vectoriser
/// kept the 64 partial sums in memory, one scalar at a time).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn orbit_epilogue_avx2<const N: usize>(
    prods: [&[f32]; 4],
    bias: &[f32],
    w2: &[f32],
    b2: f32,
    members: [usize; N],
) -> RowLogits<N> {
    use std::arch::x86_64::*;
    let hd = w2.len();
    let main = hd - hd % 8;
    let zero = _mm256_setzero_ps();
    let mut acc = [[zero; 2]; N];
    let ld = |x: &[f32], j: usize| {
        debug_assert!(j + 8 <= x.len());
        // SAFETY: every call below reads 8 floats inside `x`: j + 8 ≤ main ≤ H for the
        // products and w2, and n·H + j + 8 ≤ N·H for the biases.
        unsafe { _mm256_loadu_ps(x.as_ptr().add(j)) }
    };
    let add = |a, b| _mm256_add_ps(a, b);
    let sub = |a, b| _mm256_sub_ps(a, b);
    for jb in (0..main).step_by(8) {
        let c = ld(prods[0], jb);
        let r = signed_sums(ld(prods[1], jb), ld(prods[2], jb), ld(prods[3], jb), add, sub, zero);
        let w = ld(w2, jb);
        for (n, &g) in members.iter().enumerate() {
            let t = _mm256_add_ps(ld(bias, n * hd + jb), c);
            let plus = _mm256_max_ps(_mm256_add_ps(t, r[g]), zero);
            let minus = _mm256_max_ps(_mm256_sub_ps(t, r[g]), zero);
            acc[n][0] = _mm256_fmadd_ps(plus, w, acc[n][0]);
            acc[n][1] = _mm256_fmadd_ps(minus, w, acc[n][1]);
        }
    }
    let mut out = [[b2; 2]; N];
    for (o, a) in out.iter_mut().zip(&acc) {
        for (v, lanes8) in o.iter_mut().zip(a) {
            let mut lanes = [0f32; 8];
            // SAFETY: `lanes` holds 8 floats.
            unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), *lanes8) };
            *v += lanes.iter().sum::<f32>();
        }
    }
    orbit_epilogue_tail(prods, bias, w2, out, main, members)
}

/// The epilogue's columns `from..H`, added to `out`.
#[inline(always)]
pub fn orbit_epilogue_tail<const N: usize>(
    prods: [&[f32]; 4],
    bias: &[f32],
    w2: &[f32],
    mut out: RowLogits<N>,
    from: usize,
    members: [usize; N],
) -> RowLogits<N> {
    let hd = w2.len();
    for j in from..hd {
        let c = prods[0][j];
        let r = signed_sums(prods[1][j], prods[2][j], prods[3][j], |a, b| a + b, |a, b| a - b, 0.0);
        for (n, &g) in members.iter().enumerate() {
            let t = bias[n * hd + j] + c;
            out[n][0] += (t + r[g]).max(0.0) * w2[j];
            out[n][1] += (t - r[g]).max(0.0) * w2[j];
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
            let fast = orbit_epilogue(prods, bias, &w2, b2, KLEIN_MEMBERS);
            let slow = orbit_epilogue_tail(prods, bias, &w2, [[b2; 2]; 4], 0, KLEIN_MEMBERS);
            for (f, s) in fast.as_flattened().iter().zip(slow.as_flattened()) {
                assert!((f - s).abs() < 1e-4 * (1.0 + s.abs()), "H = {h}: {f} vs {s}");
            }
            assert!(slow.as_flattened().iter().any(|&v| (v - b2).abs() > 1e-3), "H = {h}: vacuous");
            // Against the definition: member g's row is relu(bias + C ± s_g·(S₀, S₁, S₂))·w2.
            for (g, got) in slow.iter().enumerate() {
                let s = ROW_SIGN_PATTERNS[g];
                for (k, sign) in [1.0f32, -1.0].into_iter().enumerate() {
                    let want = b2
                        + (0..h)
                            .map(|j| {
                                let r = s[0] * prods[1][j] + s[1] * prods[2][j] + s[2] * prods[3][j];
                                (bias[g * h + j] + prods[0][j] + sign * r).max(0.0) * w2[j]
                            })
                            .sum::<f32>();
                    assert!(
                        (got[k] - want).abs() < 1e-4 * (1.0 + want.abs()),
                        "H = {h}, member {g}: {} vs {want}",
                        got[k]
                    );
                }
            }
            // The half-turn members alone, with their own biases, are members 0 and 3 of the whole orbit.
            let pair_bias: Vec<f32> = bias[..h].iter().chain(&bias[3 * h..]).copied().collect();
            let pair = orbit_epilogue(prods, &pair_bias, &w2, b2, HALF_TURN_MEMBERS);
            for (p, g) in pair.iter().zip(HALF_TURN_MEMBERS) {
                for k in 0..2 {
                    assert!((p[k] - fast[g][k]).abs() < 1e-4 * (1.0 + p[k].abs()), "H = {h}, member {g}");
                }
            }
        }
    }
}
