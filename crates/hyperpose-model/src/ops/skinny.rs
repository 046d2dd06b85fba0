//! An AVX2 kernel for the hyper-layer's forward product `y = x·wᵀ + bias`: 16 images `x`
//! `[B×F]` against a 39 MB weight `w` `[N×F]` (row-major, N ≈ 38 000 rows).
//!
//! `gemm` packs `w` into its microkernel's layout before multiplying it, and with only 16
//! output rows the packing costs about as much as the products. This kernel reads `w` where it
//! lies: a tile of four weight rows by sixteen images keeps its eight accumulators in
//! registers, the images across the lanes, and sums over `F` in order, one fused multiply-add
//! at a time, as `gemm`'s microkernel does. On whole 512-row blocks of three images or more
//! that is `gemm`'s result to the bit (fewer images and short blocks, which `gemm` sums in
//! other orders, keep `gemm`), so training is byte-identical. On a 2-core AVX2 EPYC the forward
//! went from 9.1 to 6.4 ms per training step (`hyperpose bench train-step --profile`;
//! docs/performance.md, "The hyper-layer's forward, and an AVX2 host"). The backward products
//! stay on `gemm`: hand-written tiles for them were no faster there.
//!
//! Each sum is taken in that fixed order, so the result does not depend on the thread count.

// The tiles index fixed-size register arrays by constant loop counters, which the compiler
// unrolls; iterators over them would hide that.
#![allow(clippy::needless_range_loop)]

use std::arch::x86_64::*;

/// Whether the CPU runs these kernels (AVX2 and FMA).
pub(crate) fn available() -> bool {
    is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")
}

/// `acc[v][r]` = lanes `8v..8v+8` of the images' products with weight row `r`, summed over `k`
/// in order.
#[inline(always)]
unsafe fn forward_tile<const R: usize, const V: usize>(
    xt: *const f32,
    nbp: usize,
    f: usize,
    w: *const f32,
) -> [[__m256; R]; V] {
    let mut acc = [[_mm256_setzero_ps(); R]; V];
    for k in 0..f {
        let mut xv = [_mm256_setzero_ps(); V];
        for v in 0..V {
            xv[v] = _mm256_loadu_ps(xt.add(k * nbp + 8 * v));
        }
        for r in 0..R {
            let s = _mm256_broadcast_ss(&*w.add(r * f + k));
            for v in 0..V {
                acc[v][r] = _mm256_fmadd_ps(xv[v], s, acc[v][r]);
            }
        }
    }
    acc
}

/// `y[b·n + j] = bias[j] + Σ_k x[b, k]·w[j, k]` for the `len` rows of a block of `w`
/// (`[len×f]`) and every image `b`, with `x` given transposed and zero-padded as `xt`
/// (`[f×nbp]`, `nbp` = `nb` rounded up to a multiple of 8); `y` points at the block's first
/// column of a row-major `[nb×n]` output. Each sum runs over `k` in order, one fused
/// multiply-add at a time, then adds the bias (`tests::forward_sums_in_order_with_fused_multiply_adds`).
///
/// # Safety
/// The CPU must support AVX2 and FMA ([`available`]); `xt` holds `f·nbp`, `w` `len·f` and
/// `bias` `len` values, and `y` covers columns `0..len` of `nb` rows at stride `n`.
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn forward(
    xt: &[f32],
    nb: usize,
    nbp: usize,
    f: usize,
    w: &[f32],
    len: usize,
    y: *mut f32,
    n: usize,
    bias: &[f32],
) {
    debug_assert!(nbp % 8 == 0 && nbp >= nb && xt.len() >= f * nbp && w.len() >= len * f && bias.len() >= len);
    let (xt, w) = (xt.as_ptr(), w.as_ptr());
    // One tile's results, image-major per row: row r's images at r·16..r·16+16.
    let mut out = [0.0f32; 4 * 16];
    let mut j = 0;
    while j < len {
        let rows = (len - j).min(4);
        let mut b0 = 0;
        while b0 < nb {
            let vs = ((nbp - b0) / 8).min(2);
            if rows == 4 && vs == 2 {
                let acc = forward_tile::<4, 2>(xt.add(b0), nbp, f, w.add(j * f));
                for v in 0..2 {
                    for r in 0..4 {
                        _mm256_storeu_ps(out.as_mut_ptr().add(r * 16 + 8 * v), acc[v][r]);
                    }
                }
            } else {
                for r in 0..rows {
                    for v in 0..vs {
                        let acc = forward_tile::<1, 1>(xt.add(b0 + 8 * v), nbp, f, w.add((j + r) * f));
                        _mm256_storeu_ps(out.as_mut_ptr().add(r * 16 + 8 * v), acc[0][0]);
                    }
                }
            }
            for r in 0..rows {
                for bb in 0..(8 * vs).min(nb - b0) {
                    *y.add((b0 + bb) * n + j + r) = out[r * 16 + bb] + bias[j + r];
                }
            }
            b0 += 8 * vs;
        }
        j += rows;
    }
}

/// `x` (`[nb×f]`) transposed into `[f×nbp]` with `nbp` = `nb` rounded up to 8, the padding 0.
pub(crate) fn transpose_padded(x: &[f32], nb: usize, f: usize) -> (Vec<f32>, usize) {
    let nbp = nb.div_ceil(8) * 8;
    let mut xt = vec![0.0f32; f * nbp];
    for b in 0..nb {
        for k in 0..f {
            xt[k * nbp + b] = x[b * f + k];
        }
    }
    (xt, nbp)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(n: usize, seed: u64) -> Vec<f32> {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n).map(|_| rng.random_range(-0.5f32..0.5)).collect()
    }

    /// Every tile and tail (batches of 1, 2, 3, 5, 8, 16 and 17 images, widths 1–512, blocks
    /// of 1–7 rows and a full 512-row block) against the sum it claims: over `k` in order, one
    /// fused multiply-add at a time, then the bias. Equal to the bit, and nothing written outside
    /// the block.
    #[test]
    fn forward_sums_in_order_with_fused_multiply_adds() {
        if !available() {
            eprintln!("skipped: no AVX2/FMA on this CPU");
            return;
        }
        let mut cases = 0;
        for &nb in &[1usize, 2, 3, 5, 8, 16, 17] {
            for &f in &[1usize, 7, 8, 13, 37, 256, 512] {
                for &len in &[1usize, 2, 3, 4, 5, 7, 512] {
                    let seed = (nb * 10000 + f * 10 + len) as u64;
                    let x = values(nb * f, seed);
                    let w = values(len * f, seed + 1);
                    let bias = values(len, seed + 2);
                    // The block's columns start at 1 of a row of len + 3.
                    let n = len + 3;
                    let mut y = vec![f32::NAN; nb * n];
                    let (xt, nbp) = transpose_padded(&x, nb, f);
                    // SAFETY: AVX2/FMA checked above; the buffers have the documented sizes.
                    unsafe { forward(&xt, nb, nbp, f, &w, len, y.as_mut_ptr().add(1), n, &bias) };
                    for b in 0..nb {
                        let row = &y[b * n..(b + 1) * n];
                        assert!(row[0].is_nan() && row[len + 1..].iter().all(|v| v.is_nan()), "wrote outside");
                        for j in 0..len {
                            let sum = (0..f).fold(0.0f32, |acc, k| x[b * f + k].mul_add(w[j * f + k], acc));
                            let want = sum + bias[j];
                            let got = row[1 + j];
                            assert_eq!(
                                got.to_bits(),
                                want.to_bits(),
                                "nb={nb} f={f} len={len} b={b} j={j}: {got} vs {want}"
                            );
                        }
                    }
                    cases += 1;
                }
            }
        }
        assert_eq!(cases, 7 * 7 * 7);
    }
}
