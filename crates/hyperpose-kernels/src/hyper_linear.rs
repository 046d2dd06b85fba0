//! AVX2 kernels for the hyper-layer's three products: 16 images `x` `[B×F]` against a 38 MB
//! weight `w` `[N×F]` (row-major, N ≈ 37 000 rows).
//!
//! - [`forward`], `y = x·wᵀ + bias`. `gemm` packs `w` into its microkernel's layout before
//!   multiplying it, and with only 16 output rows the packing costs about as much as the
//!   products. This kernel reads `w` where it lies: a tile of six weight rows by sixteen
//!   images keeps its twelve accumulators in registers, the images across the lanes, and sums
//!   over `F` in order, one fused multiply-add at a time, as `gemm`'s microkernel does. On
//!   whole 512-row blocks of three images or more that is `gemm`'s result to the bit (fewer
//!   images and short blocks, which `gemm` sums in other orders, keep `gemm`). It and the
//!   prefetch of the next tile's rows halve the forward's time (docs/performance.md,
//!   "Figures behind the kernels").
//! - [`input_grad`], `dx = dy·w`, six images by sixteen columns, a little faster than `gemm`
//!   (which again packs `w`).
//! - [`outer_rows`], rows of the weight gradient `dyᵀ·x`, which Adam makes inside its update
//!   instead of reading them from memory (`deferred_grad`).
//!
//! Each sum is taken in a fixed order, so no result depends on the thread count.

// The tiles index fixed-size register arrays by constant loop counters, which the compiler
// unrolls; iterators over them would hide that.
#![allow(clippy::needless_range_loop)]

use std::arch::x86_64::*;

/// Whether the CPU runs these kernels (AVX2 and FMA).
pub(crate) fn available() -> bool {
    crate::simd::avx2_fma()
}

/// Weight rows per tile of [`forward`]: six rows by sixteen images are twelve accumulators,
/// enough to hide the fused multiply-add's latency, where four rows' eight left some of it
/// showing.
const FORWARD_R: usize = 6;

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
        // The next tile's rows, a line every other step, while this tile's are read.
        if k % 2 == 0 && k * 8 < R * f {
            _mm_prefetch::<_MM_HINT_T0>(w.wrapping_add(R * f + k * 8).cast::<i8>());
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
    let mut out = [0.0f32; FORWARD_R * 16];
    let mut j = 0;
    while j < len {
        let rows = (len - j).min(FORWARD_R);
        let mut b0 = 0;
        while b0 < nb {
            let vs = ((nbp - b0) / 8).min(2);
            if rows == FORWARD_R && vs == 2 {
                let acc = forward_tile::<FORWARD_R, 2>(xt.add(b0), nbp, f, w.add(j * f));
                for v in 0..2 {
                    for r in 0..FORWARD_R {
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

/// `acc[r][c]` = lanes `8c..8c + 8` of the weight gradient's row `r` from the first of `dyt`,
/// `Σ_b dyt[r, b]·x[b, ·]`, summed over `b` in order, one fused multiply-add at a time.
#[inline(always)]
unsafe fn outer_tile<const R: usize, const C: usize>(
    dyt: *const f32,
    nbp: usize,
    x: *const f32,
    f: usize,
    nb: usize,
) -> [[__m256; C]; R] {
    let mut acc = [[_mm256_setzero_ps(); C]; R];
    for b in 0..nb {
        let mut xv = [_mm256_setzero_ps(); C];
        for c in 0..C {
            xv[c] = _mm256_loadu_ps(x.add(b * f + 8 * c));
        }
        for r in 0..R {
            let s = _mm256_broadcast_ss(&*dyt.add(r * nbp + b));
            for c in 0..C {
                acc[r][c] = _mm256_fmadd_ps(xv[c], s, acc[r][c]);
            }
        }
    }
    acc
}

/// Weight rows per tile of [`outer_rows`]: six rows by sixteen columns are twelve
/// accumulators, enough to hide the fused multiply-add's latency (eight, in tiles of four
/// rows, left a third of it showing).
const OUTER_R: usize = 6;

/// Rows of the weight gradient `dyᵀ·x` (`x [nb×f]`) into `g` (`rows·f` values), from
/// those rows' `dy` given transposed (`dyt [rows×nbp]`, row `r` holding `dy[·, j0 + r]`, so
/// that a tile reads its images from one or two cache lines: `dy`'s own rows, 147 KB apart,
/// all fell in one L1 set), each element `Σ_b dy[b, j]·x[b, k]` summed over `b` in order, one fused
/// multiply-add at a time (`tests::outer_rows_sum_in_order_with_fused_multiply_adds`).
///
/// # Safety
/// The CPU must support AVX2 and FMA ([`available`]); `dyt` holds `rows·nbp` values with
/// `nbp ≥ nb`, `x` `nb·f` and `g` `rows·f`.
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn outer_rows(dyt: &[f32], nbp: usize, x: &[f32], nb: usize, f: usize, g: &mut [f32]) {
    let rows = g.len() / f.max(1);
    debug_assert!(nbp >= nb && dyt.len() >= rows * nbp && x.len() >= nb * f && rows * f == g.len());
    let (dyp, xp, gp) = (dyt.as_ptr(), x.as_ptr(), g.as_mut_ptr());
    let kv = f / 16 * 16;
    let mut j = 0;
    while j < rows {
        let r = (rows - j).min(OUTER_R);
        let mut k = 0;
        while k < kv {
            if r == OUTER_R {
                let acc = outer_tile::<OUTER_R, 2>(dyp.add(j * nbp), nbp, xp.add(k), f, nb);
                for rr in 0..OUTER_R {
                    for cc in 0..2 {
                        _mm256_storeu_ps(gp.add((j + rr) * f + k + 8 * cc), acc[rr][cc]);
                    }
                }
            } else {
                for rr in 0..r {
                    let acc = outer_tile::<1, 2>(dyp.add((j + rr) * nbp), nbp, xp.add(k), f, nb);
                    for cc in 0..2 {
                        _mm256_storeu_ps(gp.add((j + rr) * f + k + 8 * cc), acc[0][cc]);
                    }
                }
            }
            k += 16;
        }
        for rr in 0..r {
            for kk in kv..f {
                *gp.add((j + rr) * f + kk) =
                    (0..nb).fold(0.0f32, |acc, b| (*dyp.add((j + rr) * nbp + b)).mul_add(*xp.add(b * f + kk), acc));
            }
        }
        j += r;
    }
}

/// Images per tile of [`input_grad`]: six images by sixteen columns are twelve accumulators
/// and two weight vectors, fourteen of the sixteen registers (eight images spilled).
pub(crate) const INPUT_GRAD_IMAGES: usize = 6;

/// `nb` rounded up to whole tiles of [`input_grad`]: the row length of its `dyt`.
pub(crate) fn input_grad_stride(nb: usize) -> usize {
    nb.div_ceil(INPUT_GRAD_IMAGES) * INPUT_GRAD_IMAGES
}

/// `dx[b, k] (+)= Σ_j dy[b, j]·w[j, k]` over the `len` rows of a block of `w` (`[len×f]`):
/// `dyt` is the block's `dy` transposed, each row zero-padded to `nbp` =
/// [`input_grad_stride`]`(nb)` values (`[len×nbp]`), and `dx` is `[nb×f]`. Each sum starts
/// from `dx`'s value when `accumulate` holds (from 0 otherwise) and runs over `j` in order, one
/// fused multiply-add at a time (`tests::input_grad_sums_in_order_with_fused_multiply_adds`),
/// so that consecutive blocks, accumulated, sum as one block would.
///
/// # Safety
/// The CPU must support AVX2 and FMA ([`available`]); `nbp` is `input_grad_stride(nb)`, `dyt`
/// holds `len·nbp` values, `w` `len·f` and `dx` `nb·f`.
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn input_grad(
    dyt: &[f32],
    nb: usize,
    nbp: usize,
    w: &[f32],
    len: usize,
    f: usize,
    dx: &mut [f32],
    accumulate: bool,
) {
    const G: usize = INPUT_GRAD_IMAGES;
    debug_assert!(nbp == input_grad_stride(nb) && dyt.len() >= len * nbp && w.len() >= len * f && dx.len() >= nb * f);
    let (dyt, w) = (dyt.as_ptr(), w.as_ptr());
    let kv = f / 16 * 16;
    // One tile's results: G images by sixteen columns.
    let mut out = [0.0f32; G * 16];
    let mut ahead = 0;
    let mut b0 = 0;
    while b0 < nb {
        let live = G.min(nb - b0);
        let mut k = 0;
        while k < kv {
            for bb in 0..G {
                let row = &mut out[bb * 16..bb * 16 + 16];
                if accumulate && bb < live {
                    row.copy_from_slice(&dx[(b0 + bb) * f + k..(b0 + bb) * f + k + 16]);
                } else {
                    row.fill(0.0);
                }
            }
            let mut acc = [[_mm256_setzero_ps(); 2]; G];
            for bb in 0..G {
                for cc in 0..2 {
                    acc[bb][cc] = _mm256_loadu_ps(out.as_ptr().add(bb * 16 + 8 * cc));
                }
            }
            for j in 0..len {
                let wv = [_mm256_loadu_ps(w.add(j * f + k)), _mm256_loadu_ps(w.add(j * f + k + 8))];
                // The block after this one, a line per step, in order: the strips read this
                // block a kilobyte apart, which the hardware prefetched late.
                if ahead < len * f {
                    _mm_prefetch::<_MM_HINT_T1>(w.wrapping_add(len * f + ahead).cast::<i8>());
                    ahead += 16;
                }
                for bb in 0..G {
                    let s = _mm256_broadcast_ss(&*dyt.add(j * nbp + b0 + bb));
                    for cc in 0..2 {
                        acc[bb][cc] = _mm256_fmadd_ps(wv[cc], s, acc[bb][cc]);
                    }
                }
            }
            for bb in 0..G {
                for cc in 0..2 {
                    _mm256_storeu_ps(out.as_mut_ptr().add(bb * 16 + 8 * cc), acc[bb][cc]);
                }
            }
            for bb in 0..live {
                dx[(b0 + bb) * f + k..(b0 + bb) * f + k + 16].copy_from_slice(&out[bb * 16..bb * 16 + 16]);
            }
            k += 16;
        }
        for bb in 0..live {
            for kk in kv..f {
                let d = &mut dx[(b0 + bb) * f + kk];
                let start = if accumulate { *d } else { 0.0 };
                *d = (0..len).fold(start, |acc, j| (*dyt.add(j * nbp + b0 + bb)).mul_add(*w.add(j * f + kk), acc));
            }
        }
        b0 += G;
    }
}

/// Columns `j0..j0 + rows` of `src` (`[nb×n]`) as the rows of `dst` (`[rows×nbp]`, row `r`
/// holding `src[·, j0 + r]`), the layout [`outer_rows`] and [`input_grad`] read `dy` in (and,
/// with all columns and `nbp = nb`, a plain transpose); lanes `nb..nbp` are not written (zero
/// in a zeroed buffer).
#[allow(clippy::too_many_arguments)]
pub(crate) fn columns_as_rows(src: &[f32], nb: usize, n: usize, j0: usize, rows: usize, nbp: usize, dst: &mut [f32]) {
    for r in 0..rows {
        for b in 0..nb {
            dst[r * nbp + b] = src[b * n + j0 + r];
        }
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

    /// Every tile and tail of the weight-gradient kernel (1–17 images, widths 1–256, 1–13
    /// rows) against the sum it claims: over the images in order, one fused multiply-add at a
    /// time. Equal to the bit.
    #[test]
    fn outer_rows_sum_in_order_with_fused_multiply_adds() {
        if !available() {
            eprintln!("skipped: no AVX2/FMA on this CPU");
            return;
        }
        for &nb in &[1usize, 2, 5, 8, 16, 17] {
            for &f in &[1usize, 7, 16, 37, 256] {
                for &rows in &[1usize, 5, 6, 7, 13] {
                    let seed = (nb * 10000 + f * 10 + rows) as u64;
                    let x = values(nb * f, seed);
                    let dy = values(rows * nb, seed + 1); // dyt [rows × nb], read as dy's columns
                    let nbp = nb + 3; // any stride of at least nb
                    let mut dyt = vec![f32::NAN; rows * nbp];
                    for r in 0..rows {
                        dyt[r * nbp..r * nbp + nb].copy_from_slice(&dy[r * nb..(r + 1) * nb]);
                    }
                    // Three guard values past the rows, which the kernel must leave alone.
                    let mut g = vec![f32::NAN; rows * f + 3];
                    // SAFETY: AVX2/FMA checked above; the buffers have the documented sizes.
                    unsafe { outer_rows(&dyt, nbp, &x, nb, f, &mut g[..rows * f]) };
                    assert!(g[rows * f..].iter().all(|v| v.is_nan()), "wrote past the rows");
                    for r in 0..rows {
                        for k in 0..f {
                            let want = (0..nb).fold(0.0f32, |acc, b| dy[r * nb + b].mul_add(x[b * f + k], acc));
                            let got = g[r * f + k];
                            assert_eq!(got.to_bits(), want.to_bits(), "nb={nb} f={f} rows={rows} r={r} k={k}");
                        }
                    }
                }
            }
        }
    }

    /// The input-gradient kernel (1–17 images, widths 1–256, 1–130 rows), from zero and
    /// accumulated onto earlier values, against the in-order sum of fused multiply-adds it
    /// claims; two blocks accumulated equal one block of both, to the bit.
    #[test]
    fn input_grad_sums_in_order_with_fused_multiply_adds() {
        if !available() {
            eprintln!("skipped: no AVX2/FMA on this CPU");
            return;
        }
        for &nb in &[1usize, 5, 6, 7, 16, 17] {
            for &f in &[1usize, 9, 16, 40, 256] {
                for &len in &[1usize, 3, 130] {
                    let seed = (nb * 10000 + f * 10 + len) as u64;
                    let w = values(len * f, seed);
                    let dy = values(nb * len, seed + 1); // [nb × len]
                    let nbp = input_grad_stride(nb);
                    let mut dyt = vec![0.0f32; len * nbp];
                    for j in 0..len {
                        for b in 0..nb {
                            dyt[j * nbp + b] = dy[b * len + j];
                        }
                    }
                    let start = values(nb * f, seed + 2);
                    for accumulate in [false, true] {
                        let mut dx = start.clone();
                        // SAFETY: AVX2/FMA checked above; the buffers have the documented sizes.
                        unsafe { input_grad(&dyt, nb, nbp, &w, len, f, &mut dx, accumulate) };
                        for b in 0..nb {
                            for k in 0..f {
                                let s0 = if accumulate { start[b * f + k] } else { 0.0 };
                                let want = (0..len).fold(s0, |acc, j| dy[b * len + j].mul_add(w[j * f + k], acc));
                                let got = dx[b * f + k];
                                assert_eq!(got.to_bits(), want.to_bits(), "nb={nb} f={f} len={len} acc={accumulate}");
                            }
                        }
                    }
                    if len > 1 {
                        // The first row, then the rest accumulated, against all rows at once.
                        let (mut split, mut whole) = (vec![0.0f32; nb * f], vec![0.0f32; nb * f]);
                        // SAFETY: as above; the sub-blocks are rows 0..1 and 1..len.
                        unsafe {
                            input_grad(&dyt[..nbp], nb, nbp, &w[..f], 1, f, &mut split, false);
                            input_grad(&dyt[nbp..], nb, nbp, &w[f..], len - 1, f, &mut split, true);
                            input_grad(&dyt, nb, nbp, &w, len, f, &mut whole, false);
                        }
                        assert!(split.iter().zip(&whole).all(|(a, b)| a.to_bits() == b.to_bits()), "nb={nb} f={f}");
                    }
                }
            }
        }
    }
}
