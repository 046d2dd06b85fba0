//! AVX2 kernels for a convolution of one f32 image at stride 1 or 2 whose output rows are a
//! multiple of 8 pixels wide ([`Window::fits`]): ResNet-18's 3×3 convolutions of the first two
//! stages at 64² input (16² and 8² planes) and its 7×7 stride-2 stem, the convolutions that go
//! image by image (`conv`). The input gradient runs at stride 1 with "same" padding only.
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

/// One image's convolution window: `c_in` channels of `h × w` pixels, a `k × k` kernel at
/// stride `s` (1 or 2) with padding `p`.
///
/// The padded image is stored so that eight adjacent output pixels read eight adjacent
/// values for every tap: as it is at stride 1, and at stride 2 with each padded row split
/// into its even columns and then its odd ones ([`Window::pad`]), so that the stride-2 stem
/// reads its taps as the 3×3 layers do.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Window {
    /// Input channels.
    pub c_in: usize,
    /// Input rows.
    pub h: usize,
    /// Input columns.
    pub w: usize,
    /// Kernel size.
    pub k: usize,
    /// Stride (1 or 2).
    pub s: usize,
    /// Padding.
    pub p: usize,
}

impl Window {
    /// Output rows.
    pub(crate) fn ho(&self) -> usize {
        (self.h + 2 * self.p - self.k) / self.s + 1
    }

    /// Output columns.
    pub(crate) fn wo(&self) -> usize {
        (self.w + 2 * self.p - self.k) / self.s + 1
    }

    /// Padded columns.
    fn wp(&self) -> usize {
        self.w + 2 * self.p
    }

    /// The even columns' share of a stored row at stride 2.
    fn half(&self) -> usize {
        self.wp().div_ceil(2)
    }

    /// Values per stored row.
    fn row_len(&self) -> usize {
        if self.s == 1 {
            self.wp()
        } else {
            2 * self.half()
        }
    }

    /// Values per stored plane.
    fn plane(&self) -> usize {
        (self.h + 2 * self.p) * self.row_len()
    }

    /// Values of the stored image.
    pub(crate) fn padded_len(&self) -> usize {
        self.c_in * self.plane()
    }

    /// Where padded column `j` lies in its stored row.
    fn col(&self, j: usize) -> usize {
        if self.s == 1 {
            j
        } else {
            (j % 2) * self.half() + j / 2
        }
    }

    /// Whether the kernels take this window to `c_out` channels: output rows of whole
    /// vectors, `c_out` in eights ([`weight_grad`] puts the output channels across the
    /// lanes), `c_in · k²` in whole tiles of taps when `adjoint` (the input gradient, which
    /// runs [`forward`] from `c_out` to `c_in` channels at stride 1 with "same" padding) is
    /// needed.
    pub(crate) fn fits(&self, c_out: usize, adjoint: bool) -> bool {
        let shape =
            self.h > 0 && self.w > 0 && self.k > 0 && self.h + 2 * self.p >= self.k && self.w + 2 * self.p >= self.k;
        shape
            && (self.s == 1 || self.s == 2)
            && self.wo() % 8 == 0
            && self.c_in > 0
            && c_out > 0
            && c_out % 8 == 0
            && (!adjoint || (self.s == 1 && 2 * self.p + 1 == self.k && self.c_in % CO == 0))
    }

    /// The window of the input gradient: `c_out` channels of the output's size, the same
    /// kernel and padding (only for [`fits`](Window::fits) with `adjoint`).
    pub(crate) fn adjoint(&self, c_out: usize) -> Window {
        Window { c_in: c_out, h: self.ho(), w: self.wo(), ..*self }
    }

    /// `x [c_in, h, w]` stored padded into `xp` (resized to fit).
    pub(crate) fn pad(&self, x: &[f32], xp: &mut Vec<f32>) {
        let (rl, plane, p) = (self.row_len(), self.plane(), self.p);
        xp.clear();
        xp.resize(self.padded_len(), 0.0);
        for (dst, src) in xp.chunks_exact_mut(plane).zip(x.chunks_exact(self.h * self.w)) {
            for (y, row) in src.chunks_exact(self.w).enumerate() {
                let d = &mut dst[(y + p) * rl..][..rl];
                if self.s == 1 {
                    d[p..p + self.w].copy_from_slice(row);
                } else {
                    for (x, &v) in row.iter().enumerate() {
                        d[self.col(x + p)] = v;
                    }
                }
            }
        }
    }

    /// The stored-image offset of each tap `(ci, ky, kx)` in order.
    fn taps(&self) -> Vec<usize> {
        let (k, rl, plane) = (self.k, self.row_len(), self.plane());
        (0..self.c_in * k * k).map(|t| (t / (k * k)) * plane + (t % (k * k)) / k * rl + self.col(t % k)).collect()
    }

    /// The stored-image offset of output pixel `(oy, ox)` under tap `(0, 0)`.
    fn pixel(&self, oy: usize, ox: usize) -> usize {
        self.s * oy * self.row_len() + ox
    }

    /// [`Window::pixel`] of each output pixel vector's first pixel.
    fn vector_offsets(&self) -> Vec<usize> {
        let wo = self.wo();
        (0..self.ho() * wo / 8).map(|v| self.pixel(8 * v / wo, (8 * v) % wo)).collect()
    }
}

/// The weight `w [c_out, c_in, k, k]` in [`forward`]'s order, `[c_out/CO][c_in·k²][CO]`; with
/// `adjoint`, the weight of the input gradient, `c_in` outputs from `c_out` inputs, each
/// kernel turned by a half-turn (`w'[ci, co, a, b] = w[co, ci, k−1−a, k−1−b]`).
pub(crate) fn pack(w: &[f32], c_out: usize, c_in: usize, kk: usize, adjoint: bool) -> Vec<f32> {
    let (outs, ins) = if adjoint { (c_in, c_out) } else { (c_out, c_in) };
    let mut p = vec![0.0f32; outs * ins * kk];
    for o in 0..outs {
        for i in 0..ins {
            for t in 0..kk {
                let src = if adjoint { (i * c_in + o) * kk + kk - 1 - t } else { (o * c_in + i) * kk + t };
                p[((o / CO) * ins * kk + i * kk + t) * CO + o % CO] = w[src];
            }
        }
    }
    p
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

/// `y [c_out, ho·wo]` of the stored image `xp` ([`Window::pad`]) and the packed weight `wpk`
/// ([`pack`]), each output the sum over the taps `(ci, ky, kx)` in order, one fused
/// multiply-add at a time.
///
/// # Safety
/// The CPU must support AVX2 and FMA; the window must [`fit`](Window::fits) (with `c_out`
/// a multiple of [`CO`] here), `xp` hold [`Window::padded_len`] values, `wpk` `c_out·c_in·k²`
/// and `y` `c_out·ho·wo`.
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn forward(win: &Window, xp: &[f32], wpk: &[f32], c_out: usize, y: *mut f32) {
    let kk = win.k * win.k;
    // The input gradient runs this from `c_out` to `c_in` channels, a multiple of CO only.
    debug_assert!(win.fits(c_out.div_ceil(8) * 8, false) && c_out % CO == 0);
    debug_assert!(xp.len() >= win.padded_len() && wpk.len() >= c_out * win.c_in * kk);
    let pix = win.ho() * win.wo();
    let (off, taps) = (win.vector_offsets(), win.taps());
    let nv = off.len();
    for ct in 0..c_out / CO {
        let wt = wpk.as_ptr().add(ct * win.c_in * kk * CO);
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
/// accumulators (the last tile of a window takes three taps or one at a time).
const WG_TAPS: usize = 6;

/// `acc[t][c]`: the tile's tap `t` against output channels `8c..8c+8`, summed over the pixels
/// in order.
#[inline(always)]
unsafe fn weight_grad_tile<const T: usize, const C: usize>(
    win: &Window,
    xp: *const f32,
    taps: &[usize],
    dyt: *const f32,
    c_out: usize,
) -> [[__m256; C]; T] {
    let mut acc = [[_mm256_setzero_ps(); C]; T];
    let x: [*const f32; T] = std::array::from_fn(|t| xp.add(taps[t]));
    let wo = win.wo();
    for oy in 0..win.ho() {
        let q0 = win.pixel(oy, 0);
        for ox in 0..wo {
            let (q, g) = (q0 + ox, dyt.add((oy * wo + ox) * c_out));
            let mut gv = [_mm256_setzero_ps(); C];
            for c in 0..C {
                gv[c] = _mm256_loadu_ps(g.add(8 * c));
            }
            for t in 0..T {
                let s = _mm256_broadcast_ss(&*x[t].add(q));
                for c in 0..C {
                    acc[t][c] = _mm256_fmadd_ps(gv[c], s, acc[t][c]);
                }
            }
        }
    }
    acc
}

/// The weight gradient, transposed: `dwt [c_in·k², c_out]` (`+=` with `accumulate`, else
/// `=`) of the stored image `xp` ([`Window::pad`]) and the output gradient given transposed,
/// `dyt [ho·wo, c_out]`, each element summed over the pixels in order, one fused multiply-add
/// at a time. The output channels go across the lanes, so no sum runs across them.
///
/// # Safety
/// The CPU must support AVX2 and FMA; the window must [`fit`](Window::fits) `c_out`, `xp`
/// hold [`Window::padded_len`] values, `dyt` `ho·wo·c_out` and `dwt` `c_in·k²·c_out`.
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn weight_grad(
    win: &Window,
    xp: &[f32],
    dyt: &[f32],
    c_out: usize,
    dwt: &mut [f32],
    accumulate: bool,
) {
    let n_taps = win.c_in * win.k * win.k;
    debug_assert!(win.fits(c_out, false) && xp.len() >= win.padded_len() && dyt.len() >= c_out * win.ho() * win.wo());
    debug_assert!(dwt.len() >= c_out * n_taps);
    let taps = win.taps();
    let out = dwt.as_mut_ptr();
    let mut t0 = 0;
    while t0 < n_taps {
        let tt = match n_taps - t0 {
            WG_TAPS.. => WG_TAPS,
            3..=5 => 3,
            _ => 1,
        };
        let mut c0 = 0;
        while c0 < c_out {
            macro_rules! tile {
                ($t:literal, $c:literal) => {{
                    let acc = weight_grad_tile::<$t, $c>(win, xp.as_ptr(), &taps[t0..], dyt.as_ptr().add(c0), c_out);
                    for t in 0..$t {
                        for c in 0..$c {
                            let d = out.add((t0 + t) * c_out + c0 + 8 * c);
                            let v = if accumulate { _mm256_add_ps(_mm256_loadu_ps(d), acc[t][c]) } else { acc[t][c] };
                            _mm256_storeu_ps(d, v);
                        }
                    }
                    8 * $c
                }};
            }
            let two = c_out - c0 >= 16;
            c0 += match (tt, two) {
                (WG_TAPS, true) => tile!(6, 2),
                (WG_TAPS, false) => tile!(6, 1),
                (3, true) => tile!(3, 2),
                (3, false) => tile!(3, 1),
                (_, true) => tile!(1, 2),
                (_, false) => tile!(1, 1),
            };
        }
        t0 += tt;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `src [rows, cols]` transposed into `[cols, rows]`.
    fn transpose(src: &[f32], rows: usize, cols: usize, dst: &mut Vec<f32>) {
        dst.resize(rows * cols, 0.0);
        crate::hyper_linear::columns_as_rows(src, rows, cols, 0, cols, rows, dst);
    }

    /// A plain correlation in f64: `y [c_out, ho·wo]`.
    fn reference(x: &[f32], w: &[f32], win: &Window, c_out: usize) -> Vec<f64> {
        let (k, ho, wo) = (win.k, win.ho(), win.wo());
        let mut y = vec![0.0f64; c_out * ho * wo];
        for co in 0..c_out {
            for oy in 0..ho {
                for ox in 0..wo {
                    let mut s = 0.0;
                    for ci in 0..win.c_in {
                        for ky in 0..k {
                            for kx in 0..k {
                                let (iy, ix) = (oy * win.s + ky, ox * win.s + kx);
                                if iy >= win.p && iy < win.h + win.p && ix >= win.p && ix < win.w + win.p {
                                    s += x[(ci * win.h + iy - win.p) * win.w + ix - win.p] as f64
                                        * w[((co * win.c_in + ci) * k + ky) * k + kx] as f64;
                                }
                            }
                        }
                    }
                    y[(co * ho + oy) * wo + ox] = s;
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

    fn win(c_in: usize, h: usize, w: usize, k: usize, s: usize, p: usize) -> Window {
        Window { c_in, h, w, k, s, p }
    }

    #[test]
    fn fits_only_whole_vectors_and_tiles() {
        assert!(win(4, 3, 16, 3, 1, 1).fits(8, true));
        assert!(!win(4, 3, 12, 3, 1, 1).fits(8, false));
        assert!(!win(6, 3, 16, 3, 1, 1).fits(8, true));
        assert!(win(6, 3, 16, 3, 1, 1).fits(8, false));
        assert!(!win(4, 3, 16, 3, 1, 1).fits(4, false));
        assert!(!win(4, 0, 16, 3, 1, 1).fits(8, false));
        // The stem: 7×7 at stride 2 on 64², 32×32 outputs; no input gradient at stride 2.
        assert!(win(3, 64, 64, 7, 2, 3).fits(32, false));
        assert!(!win(4, 64, 64, 7, 2, 3).fits(32, true));
        assert!(!win(3, 64, 64, 7, 3, 3).fits(32, false));
    }

    #[test]
    fn forward_adjoint_and_weight_gradient_match_the_plain_sums() {
        if !(is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")) {
            return;
        }
        // 5 pixel vectors at 5×8 (tiles of two and one); 24 output channels (a tile of
        // sixteen and one of eight); 3×3 at stride 2; the stem's 7×7 at stride 2 on three
        // channels (147 taps: tiles of six, then three); a 5×5 "same" window.
        for &(wn, c_out) in &[
            (win(4, 5, 8, 3, 1, 1), 8),
            (win(8, 7, 8, 3, 1, 1), 24),
            (win(4, 2, 16, 3, 1, 1), 16),
            (win(5, 6, 16, 3, 2, 1), 8),
            (win(3, 12, 32, 7, 2, 3), 16),
            (win(4, 3, 8, 5, 1, 2), 8),
        ] {
            let (kk, pix) = (wn.k * wn.k, wn.ho() * wn.wo());
            let x = values(wn.c_in * wn.h * wn.w, 1);
            let wt = values(c_out * wn.c_in * kk, 2);
            let dy = values(c_out * pix, 3);
            let mut xp = Vec::new();
            wn.pad(&x, &mut xp);
            let mut y = vec![f32::NAN; c_out * pix];
            unsafe { forward(&wn, &xp, &pack(&wt, c_out, wn.c_in, kk, false), c_out, y.as_mut_ptr()) };
            for (a, b) in y.iter().zip(&reference(&x, &wt, &wn, c_out)) {
                assert!((*a as f64 - b).abs() < 1e-5, "{wn:?}: forward {a} against {b}");
            }
            // ⟨dy, w ⊛ e⟩ for unit inputs and weights e: the adjoint and the weight gradient
            // against the plain forward sums.
            let mut dyt = Vec::new();
            transpose(&dy, c_out, pix, &mut dyt);
            let mut dwt = vec![f32::NAN; c_out * wn.c_in * kk];
            unsafe { weight_grad(&wn, &xp, &dyt, c_out, &mut dwt, false) };
            let mut dw = Vec::new();
            transpose(&dwt, wn.c_in * kk, c_out, &mut dw);
            for (i, got) in dw.iter().enumerate() {
                let mut e = vec![0.0f32; wt.len()];
                e[i] = 1.0;
                let want: f64 = reference(&x, &e, &wn, c_out).iter().zip(&dy).map(|(a, &b)| a * b as f64).sum();
                assert!((*got as f64 - want).abs() < 1e-5, "{wn:?}: dw[{i}] {got} against {want}");
            }
            // Accumulating adds to what is there.
            let before = dwt.clone();
            unsafe { weight_grad(&wn, &xp, &dyt, c_out, &mut dwt, true) };
            for (a, b) in dwt.iter().zip(&before) {
                assert_eq!(*a, 2.0 * b);
            }
            if !wn.fits(c_out, true) {
                assert!(wn.s == 2, "{wn:?}");
                continue;
            }
            let aw = wn.adjoint(c_out);
            let mut gp = Vec::new();
            aw.pad(&dy, &mut gp);
            let mut dx = vec![f32::NAN; x.len()];
            unsafe { forward(&aw, &gp, &pack(&wt, c_out, wn.c_in, kk, true), wn.c_in, dx.as_mut_ptr()) };
            for (i, got) in dx.iter().enumerate() {
                let mut e = vec![0.0f32; x.len()];
                e[i] = 1.0;
                let want: f64 = reference(&e, &wt, &wn, c_out).iter().zip(&dy).map(|(a, &b)| a * b as f64).sum();
                assert!((*got as f64 - want).abs() < 1e-5, "{wn:?}: dx[{i}] {got} against {want}");
            }
        }
    }
}
