//! AVX2 kernels for f32 convolutions of small planes (ResNet-18's last two stages and its
//! strided convolutions at 64² input, 8×8 outputs and fewer) with the batch's images across
//! the lanes.
//!
//! On a 2×2 plane with padding 1, five of a 3×3 kernel's nine taps fall in the padding for
//! every output pixel but the centre: 56 % of im2col's column matrix is zeros, and a 4×4
//! plane's is 31 %. Here every output position lists the taps that land inside the image
//! ([`Pairs`]), the same for all images, so only those are multiplied. With the images
//! across the lanes, a tap reads sixteen images' values of one input channel in two loads.
//!
//! - [`positions`]: `out[q, r, ·] = Σ_c Σ_(t,p)∈pairs(q) inp[p, c, ·]·w[r·so + c·si + t]`,
//!   tiles of six output channels by sixteen images (twelve accumulators), each element summed
//!   over `c` in order and within it over the pairs in order, one fused multiply-add at a
//!   time. With `(so, si) = (Cin·K², K²)` it is the forward pass; with `(K², Cin·K²)` and the
//!   pairs turned round ([`Pairs::adjoint`]) the input gradient. Either way the weight is read
//!   where it lies, `[Cout, Cin, K, K]`, with no packing.
//! - [`weight_grad`]: `dw[co, ci, t] = Σ_(o,i)∈pairs(t) Σ_b dy[o, co, b]·x[i, b, ci]`, tiles of
//!   six output by sixteen input channels (these across the lanes), each element summed over
//!   the pairs and the images in order.
//!
//! Layouts: `[P, C, Bp]` for the images across the lanes (`Bp` = the batch rounded up to 8,
//! the extra images zero), `[P, B, C]` for the channels across them ([`to_lanes`],
//! [`to_channels_last`], [`from_lanes`]). No result depends on the thread count.

// The tiles index fixed-size register arrays by constant loop counters, which the compiler
// unrolls; iterators over them would hide that.
#![allow(clippy::needless_range_loop)]

use std::arch::x86_64::*;

use rayon::prelude::*;

use crate::gemm::SendPtr;

/// Output channels per tile of [`positions`] and [`weight_grad`].
const R: usize = 6;

/// For each position of one side of a convolution, the `(tap, position)` pairs of the other
/// side that it meets inside the image.
pub(crate) struct Pairs {
    start: Vec<usize>,
    list: Vec<(u32, u32)>,
    /// The kernel's taps, `K²`.
    kk: usize,
}

/// The sizes of a convolution: input `h × w`, output `ho × wo`, kernel `k`, stride, padding.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Plane {
    /// Input rows.
    pub h: usize,
    /// Input columns.
    pub w: usize,
    /// Output rows.
    pub ho: usize,
    /// Output columns.
    pub wo: usize,
    /// Kernel size.
    pub k: usize,
    /// Stride.
    pub s: usize,
    /// Padding.
    pub p: usize,
}

impl Plane {
    /// Every `(output position, tap, input position)` inside the image, by output position
    /// and then tap.
    fn triples(&self) -> Vec<(usize, usize, usize)> {
        let mut v = Vec::new();
        for oy in 0..self.ho {
            for ox in 0..self.wo {
                for ky in 0..self.k {
                    for kx in 0..self.k {
                        let (iy, ix) = ((oy * self.s + ky).checked_sub(self.p), (ox * self.s + kx).checked_sub(self.p));
                        if let (Some(iy), Some(ix)) = (iy, ix) {
                            if iy < self.h && ix < self.w {
                                v.push((oy * self.wo + ox, ky * self.k + kx, iy * self.w + ix));
                            }
                        }
                    }
                }
            }
        }
        v
    }
}

impl Pairs {
    fn bucket(n: usize, kk: usize, items: impl Iterator<Item = (usize, usize, usize)> + Clone) -> Pairs {
        let mut start = vec![0usize; n + 1];
        for (q, _, _) in items.clone() {
            start[q + 1] += 1;
        }
        for q in 0..n {
            start[q + 1] += start[q];
        }
        let mut fill = start.clone();
        let mut list = vec![(0u32, 0u32); start[n]];
        for (q, t, p) in items {
            list[fill[q]] = (t as u32, p as u32);
            fill[q] += 1;
        }
        Pairs { start, list, kk }
    }

    /// For each output position, its `(tap, input position)` pairs (the forward pass).
    pub(crate) fn forward(pl: &Plane) -> Pairs {
        Pairs::bucket(pl.ho * pl.wo, pl.k * pl.k, pl.triples().iter().copied())
    }

    /// For each input position, its `(tap, output position)` pairs (the input gradient).
    pub(crate) fn adjoint(pl: &Plane) -> Pairs {
        Pairs::bucket(pl.h * pl.w, pl.k * pl.k, pl.triples().iter().map(|&(o, k, i)| (i, k, o)))
    }

    /// For each tap, its `(output position, input position)` pairs (the weight gradient).
    pub(crate) fn by_tap(pl: &Plane) -> Pairs {
        Pairs::bucket(pl.k * pl.k, pl.k * pl.k, pl.triples().iter().map(|&(o, k, i)| (k, o, i)))
    }

    fn of(&self, q: usize) -> &[(u32, u32)] {
        &self.list[self.start[q]..self.start[q + 1]]
    }

    fn len(&self) -> usize {
        self.start.len() - 1
    }
}

/// Whether the CPU runs these kernels, and whether `c_in` input channels fill
/// [`weight_grad`]'s tiles of eight lanes.
pub(crate) fn fits(c_in: usize) -> bool {
    c_in > 0 && c_in % 8 == 0 && crate::hyper_linear::available()
}

/// `x [B, C, P]` as `[P, C, bp]`, images `B..bp` zero.
pub(crate) fn to_lanes(x: &[f32], b: usize, c: usize, p: usize, bp: usize) -> Vec<f32> {
    let mut v = vec![0.0f32; p * c * bp];
    v.par_chunks_mut(c * bp).enumerate().for_each(|(q, d)| {
        for ci in 0..c {
            for bi in 0..b {
                d[ci * bp + bi] = x[(bi * c + ci) * p + q];
            }
        }
    });
    v
}

/// `x [B, C, P]` as `[P, B, C]`.
pub(crate) fn to_channels_last(x: &[f32], b: usize, c: usize, p: usize) -> Vec<f32> {
    let mut v = vec![0.0f32; p * b * c];
    v.par_chunks_mut(b * c).enumerate().for_each(|(q, d)| {
        for bi in 0..b {
            for ci in 0..c {
                d[bi * c + ci] = x[(bi * c + ci) * p + q];
            }
        }
    });
    v
}

/// `[P, C, bp]` back as `[B, C, P]`.
pub(crate) fn from_lanes(v: &[f32], b: usize, c: usize, p: usize, bp: usize) -> Vec<f32> {
    let mut x = vec![0.0f32; b * c * p];
    x.par_chunks_mut(c * p).enumerate().for_each(|(bi, d)| {
        for ci in 0..c {
            for q in 0..p {
                d[ci * p + q] = v[(q * c + ci) * bp + bi];
            }
        }
    });
    x
}

/// One tile of [`positions`]: `RR` output channels from `r0` by `V` image vectors from `b0`,
/// at the output position whose pairs are `pairs`, the weight of output `r`, input `c` and
/// tap `t` at `w[r·so + c·si + t·st]`.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
unsafe fn positions_tile<const RR: usize, const V: usize>(
    inp: *const f32,
    n_in: usize,
    bp: usize,
    pairs: &[(u32, u32)],
    w: *const f32,
    (so, si, st): (usize, usize, usize),
    r0: usize,
    b0: usize,
) -> [[__m256; V]; RR] {
    let mut acc = [[_mm256_setzero_ps(); V]; RR];
    for c in 0..n_in {
        let wc = w.add(r0 * so + c * si);
        for &(t, p) in pairs {
            let x = inp.add((p as usize * n_in + c) * bp + b0);
            let mut xv = [_mm256_setzero_ps(); V];
            for v in 0..V {
                xv[v] = _mm256_loadu_ps(x.add(8 * v));
            }
            let wt = wc.add(t as usize * st);
            fma_rows(&mut acc, &xv, |r| wt.add(r * so));
        }
    }
    acc
}

/// `acc[r][v] += xv[v]·*s(r)`: the tiles' step, a broadcast scalar per row against the
/// loaded vectors, one fused multiply-add each.
#[inline(always)]
unsafe fn fma_rows<const RR: usize, const V: usize>(
    acc: &mut [[__m256; V]; RR],
    xv: &[__m256; V],
    s: impl Fn(usize) -> *const f32,
) {
    for r in 0..RR {
        let b = _mm256_broadcast_ss(&*s(r));
        for v in 0..V {
            acc[r][v] = _mm256_fmadd_ps(xv[v], b, acc[r][v]);
        }
    }
}

/// `out [Q, n_out, bp]` with `out[q, r, b] = Σ_c Σ_(t,p)∈pairs(q) inp[p, c, b]·w[r·so + c·si + t]`
/// for the input `inp [P, n_in, bp]`, tiles of output channels in parallel.
///
/// # Safety
/// The CPU must support AVX2 and FMA ([`fits`]); `bp` must be a multiple of 8, `inp` cover
/// every position the pairs name, and `w` every `r·so + c·si + t`.
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn positions(
    inp: &[f32],
    n_in: usize,
    bp: usize,
    pairs: &Pairs,
    w: &[f32],
    strides: (usize, usize),
    n_out: usize,
) -> Vec<f32> {
    debug_assert!(bp % 8 == 0);
    let q_n = pairs.len();
    let mut out = vec![0.0f32; q_n * n_out * bp];
    let dst = SendPtr(out.as_mut_ptr());
    let tiles = n_out.div_ceil(R);
    (0..tiles).into_par_iter().for_each(|tile| {
        // SAFETY: the caller's promises; each tile writes its own output channels only.
        unsafe { positions_channels(inp, n_in, bp, pairs, w, strides, n_out, tile * R, dst) }
    });
    out
}

/// The output channels `r0..r0+R` (fewer at the end) of [`positions`].
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx2,fma")]
unsafe fn positions_channels(
    inp: &[f32],
    n_in: usize,
    bp: usize,
    pairs: &Pairs,
    w: &[f32],
    strides: (usize, usize),
    n_out: usize,
    r0: usize,
    dst: SendPtr<f32>,
) {
    let (so, si) = strides;
    let kk = pairs.kk;
    let rows = (n_out - r0).min(R);
    // The task's weights in the order the tiles read them, `[n_in, kk, R]`: six broadcasts
    // from one 24-byte run instead of six rows up to 9 KB apart, re-read at every position.
    // Packing pays where the task reads its weights at many positions: layer3's 16, not
    // layer4's 4 (docs/performance.md, "Figures behind the kernels").
    let pack_them = pairs.len() >= 8;
    let mut packed = vec![0.0f32; if pack_them { n_in * kk * R } else { 0 }];
    // Read along the weight's rows: a row's taps are adjacent, and its inputs too in the
    // forward pass (so > si), the tile's rows in the input gradient's.
    let pack = |r: usize, c: usize, p: &mut [f32]| {
        for t in 0..kk {
            p[(c * kk + t) * R + r] = w[(r0 + r) * so + c * si + t];
        }
    };
    if pack_them && so > si {
        (0..rows).for_each(|r| (0..n_in).for_each(|c| pack(r, c, &mut packed)));
    } else if pack_them {
        (0..n_in).for_each(|c| (0..rows).for_each(|r| pack(r, c, &mut packed)));
    }
    let (wq, ws, wr) = if pack_them { (packed.as_ptr(), (1, kk * R, R), r0) } else { (w.as_ptr(), (so, si, 1), 0) };
    let (ip, out) = (inp.as_ptr(), dst.ptr());
    for q in 0..pairs.len() {
        let pq = pairs.of(q);
        let mut r = r0;
        while r < r0 + rows {
            let mut b0 = 0;
            macro_rules! tile {
                ($rr:literal, $v:literal) => {{
                    let acc = positions_tile::<$rr, $v>(ip, n_in, bp, pq, wq, ws, r - wr, b0);
                    for i in 0..$rr {
                        for v in 0..$v {
                            _mm256_storeu_ps(out.add((q * n_out + r + i) * bp + b0 + 8 * v), acc[i][v]);
                        }
                    }
                }};
            }
            let rr = match r0 + rows - r {
                6.. => 6,
                4 | 5 => 4,
                2 | 3 => 2,
                _ => 1,
            };
            while b0 < bp {
                let two = bp - b0 >= 16;
                match (rr, two) {
                    (6, true) => tile!(6, 2),
                    (6, false) => tile!(6, 1),
                    (4, true) => tile!(4, 2),
                    (4, false) => tile!(4, 1),
                    (2, true) => tile!(2, 2),
                    (2, false) => tile!(2, 1),
                    (_, true) => tile!(1, 2),
                    (_, false) => tile!(1, 1),
                }
                b0 += if two { 16 } else { 8 };
            }
            r += rr;
        }
    }
}

/// One tile of [`weight_grad`] for tap `t`: `RR` output channels from `co0` by `V` vectors of
/// input channels from `ci0`.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
unsafe fn weight_tile<const RR: usize, const V: usize>(
    dy: *const f32,
    c_out: usize,
    bp: usize,
    x: *const f32,
    b: usize,
    c_in: usize,
    pairs: &[(u32, u32)],
    co0: usize,
    ci0: usize,
) -> [[__m256; V]; RR] {
    let mut acc = [[_mm256_setzero_ps(); V]; RR];
    for &(o, i) in pairs {
        let g = dy.add((o as usize * c_out + co0) * bp);
        let xi = x.add(i as usize * b * c_in + ci0);
        for bi in 0..b {
            let mut xv = [_mm256_setzero_ps(); V];
            for v in 0..V {
                xv[v] = _mm256_loadu_ps(xi.add(bi * c_in + 8 * v));
            }
            fma_rows(&mut acc, &xv, |r| g.add(r * bp + bi));
        }
    }
    acc
}

/// `dw [c_out, c_in, K²]` from the output gradient `dy [Q, c_out, bp]` ([`to_lanes`]) and the
/// input `x [P, b, c_in]` ([`to_channels_last`]): `dw[co, ci, t] = Σ_(o,i)∈pairs(t) Σ_b
/// dy[o, co, b]·x[i, b, ci]`, summed over the pairs and then the images in order.
///
/// # Safety
/// The CPU must support AVX2 and FMA and `c_in` be a multiple of 8 ([`fits`]); `dy` and `x`
/// must cover every position the pairs name.
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn weight_grad(
    dy: &[f32],
    c_out: usize,
    bp: usize,
    x: &[f32],
    b: usize,
    c_in: usize,
    by_tap: &Pairs,
) -> Vec<f32> {
    debug_assert!(c_in % 8 == 0 && bp >= b);
    let kk = by_tap.len();
    let mut dw = vec![0.0f32; c_out * c_in * kk];
    let dst = SendPtr(dw.as_mut_ptr());
    let (ct, cb) = (c_out.div_ceil(R), c_in.div_ceil(16));
    (0..ct * cb).into_par_iter().for_each(|task| {
        // SAFETY: the caller's promises; each task writes its own block of channels only.
        unsafe { weight_block(dy, c_out, bp, x, b, c_in, by_tap, (task / cb) * R, (task % cb) * 16, dst) }
    });
    dw
}

/// The block of output channels `co0..co0+R` by input channels `ci0..ci0+16` (fewer at the
/// ends) of [`weight_grad`], all taps.
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx2,fma")]
unsafe fn weight_block(
    dy: &[f32],
    c_out: usize,
    bp: usize,
    x: &[f32],
    b: usize,
    c_in: usize,
    by_tap: &Pairs,
    co0: usize,
    ci0: usize,
    dst: SendPtr<f32>,
) {
    let kk = by_tap.len();
    let (rows, cols) = ((c_out - co0).min(R), (c_in - ci0).min(16));
    // The block's results by tap, [kk][R][16], written out tap-innermost at the end.
    let mut buf = vec![0.0f32; kk * R * 16];
    let (gp, xp, bq) = (dy.as_ptr(), x.as_ptr(), buf.as_mut_ptr());
    for t in 0..kk {
        let pt = by_tap.of(t);
        let mut r = 0;
        while r < rows {
            macro_rules! tile {
                ($rr:literal, $v:literal) => {{
                    let acc = weight_tile::<$rr, $v>(gp, c_out, bp, xp, b, c_in, pt, co0 + r, ci0);
                    for i in 0..$rr {
                        for v in 0..$v {
                            _mm256_storeu_ps(bq.add((t * R + r + i) * 16 + 8 * v), acc[i][v]);
                        }
                    }
                    $rr
                }};
            }
            r += match (rows - r, cols == 16) {
                (6.., true) => tile!(6, 2),
                (6.., false) => tile!(6, 1),
                (4 | 5, true) => tile!(4, 2),
                (4 | 5, false) => tile!(4, 1),
                (2 | 3, true) => tile!(2, 2),
                (2 | 3, false) => tile!(2, 1),
                (_, true) => tile!(1, 2),
                (_, false) => tile!(1, 1),
            };
        }
    }
    let out = dst.ptr();
    for r in 0..rows {
        for c in 0..cols {
            let d = out.add(((co0 + r) * c_in + ci0 + c) * kk);
            for t in 0..kk {
                *d.add(t) = buf[(t * R + r) * 16 + c];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(n: usize, seed: u32) -> Vec<f32> {
        (0..n)
            .map(|i| ((i as u32).wrapping_mul(2654435761).wrapping_add(seed) >> 8) as f32 / (1 << 24) as f32 - 0.5)
            .collect()
    }

    /// A plain convolution in f64: `y [B, Cout, ho·wo]`.
    fn reference(x: &[f32], w: &[f32], b: usize, c_in: usize, c_out: usize, pl: &Plane) -> Vec<f64> {
        let mut y = vec![0.0f64; b * c_out * pl.ho * pl.wo];
        for (o, t, i) in pl.triples() {
            for bi in 0..b {
                for co in 0..c_out {
                    for ci in 0..c_in {
                        y[(bi * c_out + co) * pl.ho * pl.wo + o] +=
                            x[(bi * c_in + ci) * pl.h * pl.w + i] as f64 * w[(co * c_in + ci) * pl.k * pl.k + t] as f64;
                    }
                }
            }
        }
        y
    }

    #[test]
    fn pairs_list_the_taps_inside_the_image() {
        // 2×2, 3×3 kernel, padding 1: every output pixel meets all four input pixels.
        let pl = Plane { h: 2, w: 2, ho: 2, wo: 2, k: 3, s: 1, p: 1 };
        let f = Pairs::forward(&pl);
        assert_eq!(f.len(), 4);
        assert_eq!(f.of(0), &[(4, 0), (5, 1), (7, 2), (8, 3)]);
        assert_eq!(Pairs::adjoint(&pl).of(3), &[(8, 0), (7, 1), (5, 2), (4, 3)]);
        let t = Pairs::by_tap(&pl);
        assert_eq!((t.of(4).len(), t.of(1).len(), t.of(0).len()), (4, 2, 1));
    }

    #[test]
    fn forward_adjoint_and_weight_gradient_match_the_plain_sums() {
        if !crate::hyper_linear::available() {
            return;
        }
        // Batches of 3 (padded to 8 lanes) and 21 (16 + 8); 13 output channels (6 + 6 + 1) and
        // 11 (6 + 4 + 1); 24 input channels (16 + 8); stride 2 and a 1×1 kernel.
        for &(b, c_in, c_out, pl) in &[
            (3usize, 8usize, 13usize, Plane { h: 2, w: 2, ho: 2, wo: 2, k: 3, s: 1, p: 1 }),
            (21, 24, 11, Plane { h: 5, w: 4, ho: 3, wo: 2, k: 3, s: 2, p: 1 }),
            (16, 16, 8, Plane { h: 4, w: 4, ho: 2, wo: 2, k: 1, s: 2, p: 0 }),
        ] {
            let (pi, po, kk) = (pl.h * pl.w, pl.ho * pl.wo, pl.k * pl.k);
            let bp = b.div_ceil(8) * 8;
            let x = values(b * c_in * pi, 1);
            let w = values(c_out * c_in * kk, 2);
            let dy = values(b * c_out * po, 3);
            let y = unsafe {
                positions(&to_lanes(&x, b, c_in, pi, bp), c_in, bp, &Pairs::forward(&pl), &w, (c_in * kk, kk), c_out)
            };
            let y = from_lanes(&y, b, c_out, po, bp);
            for (a, r) in y.iter().zip(reference(&x, &w, b, c_in, c_out, &pl)) {
                assert!((*a as f64 - r).abs() < 1e-5, "forward {a} against {r}");
            }
            let dyl = to_lanes(&dy, b, c_out, po, bp);
            let dx = unsafe { positions(&dyl, c_out, bp, &Pairs::adjoint(&pl), &w, (kk, c_in * kk), c_in) };
            let dx = from_lanes(&dx, b, c_in, pi, bp);
            let dw = unsafe {
                weight_grad(&dyl, c_out, bp, &to_channels_last(&x, b, c_in, pi), b, c_in, &Pairs::by_tap(&pl))
            };
            // ⟨dy, w ⊛ e⟩ for unit inputs and weights e: the adjoint and the weight gradient
            // against the plain forward sums.
            for (i, got) in dx.iter().enumerate() {
                let mut e = vec![0.0f32; x.len()];
                e[i] = 1.0;
                let want: f64 =
                    reference(&e, &w, b, c_in, c_out, &pl).iter().zip(&dy).map(|(a, &g)| a * g as f64).sum();
                assert!((*got as f64 - want).abs() < 1e-5, "dx[{i}] {got} against {want}");
            }
            for (i, got) in dw.iter().enumerate() {
                let mut e = vec![0.0f32; w.len()];
                e[i] = 1.0;
                let want: f64 =
                    reference(&x, &e, b, c_in, c_out, &pl).iter().zip(&dy).map(|(a, &g)| a * g as f64).sum();
                assert!((*got as f64 - want).abs() < 1e-5, "dw[{i}] {got} against {want}");
            }
        }
    }
}
