//! AVX2 kernels for a 3×3, stride-1, padding-1 convolution of one f32 image whose rows are a
//! multiple of 8 pixels wide: ResNet-18's first two stages at 64² input (16² and 8² planes),
//! the convolutions that go image by image (`ops::conv`).
//!
//! im2col + `gemm` writes every input value nine times into a column matrix and `gemm` then
//! copies that matrix once more into its packed panels. These kernels read the input where it
//! lies, once zero-padded: the column-matrix row of tap `(ci, ky, kx)` over eight adjacent
//! output pixels is eight adjacent values of the padded plane, so a tile loads it with one
//! unaligned load. Nothing is kept from the forward pass; the backward pass pads the image
//! again, which costs a copy of the image.
//!
//! - [`forward`]: `y [Cout, H·W] = w ⊛ x`, tiles of four output channels by three vectors of
//!   eight pixels, twelve accumulators, summed over the taps in im2col's order `(ci, ky, kx)`,
//!   one fused multiply-add at a time.
//! - The input gradient is the same kernel: `dx = w' ⊛ dy` with `w'[ci, co, a, b] =
//!   w[co, ci, 2−a, 2−b]` ([`pack`] with `adjoint`).
//! - [`weight_grad`]: `dwᵀ [Cin·9, Cout] (+)= Σ_p x[ci, oy+ky−1, ox+kx−1]·dyᵀ[p, co]`, tiles
//!   of six taps by sixteen output channels, the channels across the lanes, each element
//!   summed over the pixels in order.
//!
//! Each sum runs in a fixed order, so no result depends on the thread count.

// The tiles index fixed-size register arrays by constant loop counters, which the compiler
// unrolls; iterators over them would hide that.
#![allow(clippy::needless_range_loop)]

use std::arch::x86_64::*;

/// Output channels per tile (the channel counts must be multiples of it).
pub(crate) const CO: usize = 4;

/// Whether the kernels take an image of `c_in` channels of `h × w` pixels to `c_out`
/// channels: rows of whole vectors, channel counts in whole tiles. The input gradient runs
/// [`forward`] from `c_out` to `c_in` channels, so both must be multiples of [`CO`], and
/// [`weight_grad`] puts the output channels across the lanes: `c_out` a multiple of 8.
pub(crate) fn fits(c_in: usize, c_out: usize, h: usize, w: usize) -> bool {
    h > 0 && w > 0 && w % 8 == 0 && c_in > 0 && c_in % CO == 0 && c_out > 0 && c_out % 8 == 0
}

/// `x [c, h, w]` with a border of one zero pixel, as `xp [c, h+2, w+2]` (resized to fit).
pub(crate) fn pad(x: &[f32], c: usize, h: usize, w: usize, xp: &mut Vec<f32>) {
    let wp = w + 2;
    xp.resize(c * (h + 2) * wp, 0.0);
    for (plane, src) in xp.chunks_exact_mut((h + 2) * wp).zip(x.chunks_exact(h * w)) {
        plane[..wp].fill(0.0);
        plane[(h + 1) * wp..].fill(0.0);
        for (row, s) in plane[wp..(h + 1) * wp].chunks_exact_mut(wp).zip(src.chunks_exact(w)) {
            row[0] = 0.0;
            row[1..=w].copy_from_slice(s);
            row[w + 1] = 0.0;
        }
    }
}

/// The weight `w [c_out, c_in, 3, 3]` in [`forward`]'s order, `[c_out/CO][c_in·9][CO]`; with
/// `adjoint`, the weight of the input gradient, `c_in` outputs from `c_out` inputs, each
/// kernel turned by a half-turn (`w'[ci, co, a, b] = w[co, ci, 2−a, 2−b]`).
pub(crate) fn pack(w: &[f32], c_out: usize, c_in: usize, adjoint: bool) -> Vec<f32> {
    let (outs, ins) = if adjoint { (c_in, c_out) } else { (c_out, c_in) };
    let mut p = vec![0.0f32; outs * ins * 9];
    for o in 0..outs {
        for i in 0..ins {
            for t in 0..9 {
                let src = if adjoint { (i * c_in + o) * 9 + 8 - t } else { (o * c_in + i) * 9 + t };
                p[((o / CO) * ins * 9 + i * 9 + t) * CO + o % CO] = w[src];
            }
        }
    }
    p
}

/// The padded-plane offset of each output pixel vector's first pixel (`(oy+1)·wp + ox + 1`
/// less the tap's `wp + 1`, so that tap `(ky, kx)` adds `ky·wp + kx`).
fn vector_offsets(h: usize, w: usize) -> Vec<usize> {
    (0..h * w / 8).map(|v| (8 * v / w) * (w + 2) + (8 * v) % w).collect()
}

/// `acc[r][v]`: output channel `r` of the tile over pixel vector `v`, summed over the taps in
/// order. The taps' plane offsets come from a table (`taps`), so that the loop body is one tap
/// and the compiler does not unroll the 3×3 window into more live vectors than there are
/// registers.
#[inline(always)]
unsafe fn forward_tile<const V: usize>(
    xp: *const f32,
    off: &[usize],
    wt: *const f32,
    taps: &[usize],
) -> [[__m256; V]; CO] {
    let mut acc = [[_mm256_setzero_ps(); V]; CO];
    let base: [*const f32; V] = std::array::from_fn(|v| xp.add(off[v]));
    for (t, &o) in taps.iter().enumerate() {
        let mut xv = [_mm256_setzero_ps(); V];
        for v in 0..V {
            xv[v] = _mm256_loadu_ps(base[v].add(o));
        }
        let wk = wt.add(t * CO);
        for r in 0..CO {
            let s = _mm256_broadcast_ss(&*wk.add(r));
            for v in 0..V {
                acc[r][v] = _mm256_fmadd_ps(xv[v], s, acc[r][v]);
            }
        }
    }
    acc
}

/// The padded-plane offset of each tap `(ci, ky, kx)` in order.
fn tap_offsets(c_in: usize, h: usize, w: usize) -> Vec<usize> {
    let (wp, plane) = (w + 2, (h + 2) * (w + 2));
    (0..c_in * 9).map(|t| (t / 9) * plane + (t % 9) / 3 * wp + t % 3).collect()
}

/// `y [c_out, h·w]` of the padded image `xp [c_in, h+2, w+2]` ([`pad`]) and the packed weight
/// `wpk` ([`pack`]), each output the sum over the taps `(ci, ky, kx)` in order, one fused
/// multiply-add at a time.
///
/// # Safety
/// The CPU must support AVX2 and FMA; the sizes must [`fit`](fits), `xp` hold
/// `c_in·(h+2)·(w+2)` values, `wpk` `c_out·c_in·9` and `y` `c_out·h·w`.
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn forward(xp: &[f32], wpk: &[f32], c_in: usize, c_out: usize, h: usize, w: usize, y: *mut f32) {
    debug_assert!(fits(c_in, c_out, h, w) && xp.len() >= c_in * (h + 2) * (w + 2) && wpk.len() >= c_out * c_in * 9);
    let pix = h * w;
    let (off, taps) = (vector_offsets(h, w), tap_offsets(c_in, h, w));
    let nv = off.len();
    for ct in 0..c_out / CO {
        let wt = wpk.as_ptr().add(ct * c_in * 9 * CO);
        let out = y.add(ct * CO * pix);
        let mut v0 = 0;
        while v0 < nv {
            let o = &off[v0..];
            macro_rules! tile {
                ($v:literal) => {{
                    let acc = forward_tile::<$v>(xp.as_ptr(), o, wt, &taps);
                    for r in 0..CO {
                        for v in 0..$v {
                            _mm256_storeu_ps(out.add(r * pix + 8 * (v0 + v)), acc[r][v]);
                        }
                    }
                    $v
                }};
            }
            // Three vectors: with [`CO`] channels, twelve accumulators, three loaded vectors
            // and a broadcast fill the sixteen registers.
            v0 += match nv - v0 {
                1 => tile!(1),
                _ => tile!(2),
            };
        }
    }
}

/// Taps per tile of [`weight_grad`]: six taps by sixteen output channels are twelve
/// accumulators.
const WG_TAPS: usize = 6;

/// `acc[t][c]`: the tile's tap `t` against output channels `8c..8c+8`, summed over the pixels
/// in order.
#[inline(always)]
unsafe fn weight_grad_tile<const C: usize>(
    xp: *const f32,
    taps: &[usize],
    dyt: *const f32,
    c_out: usize,
    h: usize,
    w: usize,
) -> [[__m256; C]; WG_TAPS] {
    let mut acc = [[_mm256_setzero_ps(); C]; WG_TAPS];
    let x: [*const f32; WG_TAPS] = std::array::from_fn(|t| xp.add(taps[t]));
    let wp = w + 2;
    for oy in 0..h {
        for ox in 0..w {
            let (q, g) = (oy * wp + ox, dyt.add((oy * w + ox) * c_out));
            let mut gv = [_mm256_setzero_ps(); C];
            for c in 0..C {
                gv[c] = _mm256_loadu_ps(g.add(8 * c));
            }
            for t in 0..WG_TAPS {
                let s = _mm256_broadcast_ss(&*x[t].add(q));
                for c in 0..C {
                    acc[t][c] = _mm256_fmadd_ps(gv[c], s, acc[t][c]);
                }
            }
        }
    }
    acc
}

/// The weight gradient, transposed: `dwt [c_in·9, c_out]` (`+=` with `accumulate`, else `=`)
/// of the padded image `xp` ([`pad`]) and the output gradient given transposed, `dyt
/// [h·w, c_out]`, each element summed over the pixels in order, one fused multiply-add at a
/// time. The output channels go across the lanes, so no sum runs across them.
///
/// # Safety
/// The CPU must support AVX2 and FMA; the sizes must [`fit`](fits), `xp` hold
/// `c_in·(h+2)·(w+2)` values, `dyt` `h·w·c_out` and `dwt` `c_in·9·c_out`.
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn weight_grad(
    xp: &[f32],
    dyt: &[f32],
    c_in: usize,
    c_out: usize,
    h: usize,
    w: usize,
    dwt: &mut [f32],
    accumulate: bool,
) {
    debug_assert!(fits(c_in, c_out, h, w) && xp.len() >= c_in * (h + 2) * (w + 2) && dyt.len() >= c_out * h * w);
    debug_assert!(dwt.len() >= c_out * c_in * 9 && (c_in * 9) % WG_TAPS == 0);
    let taps = tap_offsets(c_in, h, w);
    let out = dwt.as_mut_ptr();
    for t0 in (0..c_in * 9).step_by(WG_TAPS) {
        let mut c0 = 0;
        while c0 < c_out {
            macro_rules! tile {
                ($c:literal) => {{
                    let acc = weight_grad_tile::<$c>(xp.as_ptr(), &taps[t0..], dyt.as_ptr().add(c0), c_out, h, w);
                    for t in 0..WG_TAPS {
                        for c in 0..$c {
                            let d = out.add((t0 + t) * c_out + c0 + 8 * c);
                            let v = if accumulate { _mm256_add_ps(_mm256_loadu_ps(d), acc[t][c]) } else { acc[t][c] };
                            _mm256_storeu_ps(d, v);
                        }
                    }
                    8 * $c
                }};
            }
            c0 += if c_out - c0 >= 16 { tile!(2) } else { tile!(1) };
        }
    }
}

/// `src [rows, cols]` transposed into `dst [cols, rows]` (resized to fit).
pub(crate) fn transpose(src: &[f32], rows: usize, cols: usize, dst: &mut Vec<f32>) {
    dst.resize(rows * cols, 0.0);
    for (r, row) in src.chunks_exact(cols).enumerate() {
        for (c, &v) in row.iter().enumerate() {
            dst[c * rows + r] = v;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A plain 3×3, padding-1 correlation in f64.
    fn reference(x: &[f32], w: &[f32], c_in: usize, c_out: usize, h: usize, wd: usize) -> Vec<f64> {
        let mut y = vec![0.0f64; c_out * h * wd];
        for co in 0..c_out {
            for oy in 0..h {
                for ox in 0..wd {
                    let mut s = 0.0;
                    for ci in 0..c_in {
                        for ky in 0..3 {
                            for kx in 0..3 {
                                let (iy, ix) = (oy + ky, ox + kx);
                                if iy >= 1 && iy <= h && ix >= 1 && ix <= wd {
                                    s += x[(ci * h + iy - 1) * wd + ix - 1] as f64
                                        * w[((co * c_in + ci) * 3 + ky) * 3 + kx] as f64;
                                }
                            }
                        }
                    }
                    y[(co * h + oy) * wd + ox] = s;
                }
            }
        }
        y
    }

    fn values(n: usize, seed: u32) -> Vec<f32> {
        (0..n)
            .map(|i| ((i as u32).wrapping_mul(2654435761).wrapping_add(seed) >> 8) as f32 / (1 << 24) as f32 - 0.5)
            .collect()
    }

    #[test]
    fn fits_only_whole_vectors_and_tiles() {
        assert!(fits(4, 8, 3, 16));
        assert!(!fits(4, 8, 3, 12));
        assert!(!fits(6, 8, 3, 16));
        assert!(!fits(4, 4, 3, 16));
        assert!(!fits(4, 8, 0, 16));
    }

    #[test]
    fn forward_adjoint_and_weight_gradient_match_the_plain_sums() {
        if !(is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")) {
            return;
        }
        // 5 pixel vectors at 5×8 (a tile of three and one of two), 7 at 7×8 (3, 3, 1).
        // 5 pixel vectors at 5×8 (tiles of two and one); 24 output channels (a tile of
        // sixteen and one of eight).
        for &(c_in, c_out, h, w) in &[(4, 8, 5, 8), (8, 24, 7, 8), (4, 16, 2, 16)] {
            let x = values(c_in * h * w, 1);
            let wt = values(c_out * c_in * 9, 2);
            let dy = values(c_out * h * w, 3);
            let mut xp = Vec::new();
            pad(&x, c_in, h, w, &mut xp);
            let mut y = vec![f32::NAN; c_out * h * w];
            unsafe { forward(&xp, &pack(&wt, c_out, c_in, false), c_in, c_out, h, w, y.as_mut_ptr()) };
            let want = reference(&x, &wt, c_in, c_out, h, w);
            for (a, b) in y.iter().zip(&want) {
                assert!((*a as f64 - b).abs() < 1e-5, "forward {a} against {b}");
            }
            // ⟨dy, w ⊛ x⟩ = ⟨dx, x⟩ = ⟨dw, w⟩: the adjoint and the weight gradient against
            // the plain forward sums.
            let mut gp = Vec::new();
            pad(&dy, c_out, h, w, &mut gp);
            let mut dx = vec![f32::NAN; c_in * h * w];
            unsafe { forward(&gp, &pack(&wt, c_out, c_in, true), c_out, c_in, h, w, dx.as_mut_ptr()) };
            let mut dyt = Vec::new();
            transpose(&dy, c_out, h * w, &mut dyt);
            let mut dwt = vec![f32::NAN; c_out * c_in * 9];
            unsafe { weight_grad(&xp, &dyt, c_in, c_out, h, w, &mut dwt, false) };
            let mut dw = Vec::new();
            transpose(&dwt, c_in * 9, c_out, &mut dw);
            for i in 0..x.len() {
                let mut e = x.clone();
                e.iter_mut().enumerate().for_each(|(j, v)| *v = (j == i) as u8 as f32);
                let col = reference(&e, &wt, c_in, c_out, h, w);
                let want: f64 = col.iter().zip(&dy).map(|(a, &b)| a * b as f64).sum();
                assert!((dx[i] as f64 - want).abs() < 1e-5, "dx[{i}] {} against {want}", dx[i]);
            }
            for i in 0..wt.len() {
                let mut e = vec![0.0f32; wt.len()];
                e[i] = 1.0;
                let col = reference(&x, &e, c_in, c_out, h, w);
                let want: f64 = col.iter().zip(&dy).map(|(a, &b)| a * b as f64).sum();
                assert!((dw[i] as f64 - want).abs() < 1e-5, "dw[{i}] {} against {want}", dw[i]);
            }
            // Accumulating adds to what is there.
            let before = dwt.clone();
            unsafe { weight_grad(&xp, &dyt, c_in, c_out, h, w, &mut dwt, true) };
            for (a, b) in dwt.iter().zip(&before) {
                assert_eq!(*a, 2.0 * b);
            }
        }
    }
}
