//! 2-D convolution (NCHW input, OIHW weight, square kernel, no bias, no dilation or groups)
//! by im2col + `gemm` or by direct kernels, with a hand-written backward pass: per image,
//! batched, direct or small-plane ([`ConvLayout`]; `Auto` picks one of the four by shape).
//!
//! **Per image**, for layers with many output pixels per image (the stem and the first two
//! stages of a ResNet at 64² input): each image's column matrix `[Cin·K·K, Ho·Wo]` is built
//! and multiplied by one single-threaded gemm while it is in L2, images in parallel. An
//! image's `[Cout, Ho·Wo]` output is already its NCHW slice, so nothing is transposed. The
//! weight gradient is summed per fixed group of images and then over the groups in order, so
//! the result does not depend on the thread count. The batched layout runs these layers'
//! weight gradients (a long reduction for a small result) at a fraction of the per-image
//! speed (`hyperpose bench conv`; docs/performance.md, "Figures behind the kernels").
//!
//! **Batched**, for the small late layers: the batch is folded into the gemm's N dimension,
//! so the column matrix is `[Cin·K·K, B·Ho·Wo]` and layer4 (2×2 outputs per image) is still
//! one well-shaped gemm, and the weight gradient `grad·colᵀ` is summed over the batch by the
//! gemm itself. The price is one transpose of the output (forward) and of the output gradient
//! (backward) between `[B, Cout, P]` and `[Cout, B·P]`. The gemms run on rayon's threads;
//! im2col and col2im are parallel over rows and image planes.
//!
//! **Direct**, for the 3×3 stride-1 convolutions of the first two stages and the stem in f32
//! on an AVX2 CPU: `conv::padded_plane`'s kernels read the zero-padded image in place, with no
//! column matrix, images in parallel as per image, faster than `gemm` on these shapes even
//! with its columns already in cache (docs/performance.md, "Figures behind the kernels").
//!
//! The gemm layouts keep the forward pass's column matrices for the backward pass when they are small
//! (16 MB in f32) and otherwise recompute them, and compute only the gradients whose
//! argument is tracked ([`Tensor::track_op`]): the stem's image input gets none.

use candle_core::{CpuStorage, CustomOp2, DType, Error, Layout, Result, Shape, Tensor, WithDType};
use std::mem::MaybeUninit;
use std::sync::Mutex;

use candle_core::backend::BackendStorage;
use rayon::prelude::*;

use crate::gemm;
use crate::profile;
use crate::storage::{build_par, build_with, cpu_slice, from_vec, with_slice, zero};
#[cfg(target_arch = "x86_64")]
mod padded_plane;
#[cfg(target_arch = "x86_64")]
mod small_plane;

/// Sizes of one convolution.
#[derive(Debug, Clone, Copy)]
struct Geom {
    b: usize,
    cin: usize,
    h: usize,
    w: usize,
    cout: usize,
    k: usize,
    s: usize,
    p: usize,
    ho: usize,
    wo: usize,
}

impl Geom {
    fn new(x: &[usize], w: &[usize], stride: usize, padding: usize) -> Result<Self> {
        let (&[b, cin, h, wi], &[cout, wcin, kh, kw]) = (x, w) else {
            return Err(Error::Msg(format!("conv2d: expected a 4-D input and weight, got {x:?} and {w:?}")));
        };
        if wcin != cin || kh != kw || kh == 0 || stride == 0 {
            return Err(Error::Msg(format!(
                "conv2d: input {x:?} and weight {w:?} (stride {stride}) do not fit: needs equal channels, a square kernel and stride ≥ 1"
            )));
        }
        if h + 2 * padding < kh || wi + 2 * padding < kw {
            return Err(Error::Msg(format!(
                "conv2d: input {x:?} with padding {padding} is smaller than the kernel {kh}"
            )));
        }
        let ho = (h + 2 * padding - kh) / stride + 1;
        let wo = (wi + 2 * padding - kw) / stride + 1;
        Ok(Geom { b, cin, h, w: wi, cout, k: kh, s: stride, p: padding, ho, wo })
    }

    /// Output pixels per image.
    fn pix(&self) -> usize {
        self.ho * self.wo
    }

    /// Rows of the column matrix.
    fn rows(&self) -> usize {
        self.cin * self.k * self.k
    }

    /// Columns of the column matrix.
    fn cols(&self) -> usize {
        self.b * self.pix()
    }

    /// The output columns `ox` whose input column `ox·s + kx − p` lies inside the image.
    fn ox_range(&self, kx: usize) -> (usize, usize) {
        let lo = if self.p > kx { (self.p - kx).div_ceil(self.s) } else { 0 };
        let hi = if self.w + self.p > kx { (self.w + self.p - kx).div_ceil(self.s).min(self.wo) } else { 0 };
        (lo, hi.max(lo))
    }

    /// The input row of output row `oy` under kernel row `ky`, if inside the image.
    fn iy(&self, oy: usize, ky: usize) -> Option<usize> {
        (oy * self.s + ky).checked_sub(self.p).filter(|&iy| iy < self.h)
    }

    /// Whether the column matrix of one image is the image itself.
    fn is_pointwise(&self) -> bool {
        self.k == 1 && self.s == 1 && self.p == 0
    }
}

/// Writes one output row (`Wo` values) of a column-matrix row with kernel column `kx`, whose
/// in-image output columns are `lo..hi` ([`Geom::ox_range`]), from the input row `src`
/// (`None` where the kernel row falls in the padding).
#[inline]
fn im2col_out_row<T: WithDType>(
    src: Option<&[T]>,
    g: &Geom,
    kx: usize,
    (lo, hi): (usize, usize),
    dst: &mut [MaybeUninit<T>],
) {
    let z = MaybeUninit::new(zero::<T>());
    let Some(src) = src.filter(|_| hi > lo) else {
        dst.fill(z);
        return;
    };
    dst[..lo].fill(z);
    dst[hi..].fill(z);
    if g.s == 1 {
        let off = lo + kx - g.p;
        for (d, &v) in dst[lo..hi].iter_mut().zip(&src[off..off + hi - lo]) {
            d.write(v);
        }
    } else {
        for ox in lo..hi {
            dst[ox].write(src[ox * g.s + kx - g.p]);
        }
    }
}

/// Writes one image's segment of row `r` of the column matrix (`Ho·Wo` values) into `dst`,
/// reading the input plane `plane [H, W]` of the row's channel.
fn im2col_segment<T: WithDType>(plane: &[T], g: &Geom, r: usize, dst: &mut [MaybeUninit<T>]) {
    let kk = g.k * g.k;
    let (ky, kx) = ((r % kk) / g.k, r % g.k);
    let range = g.ox_range(kx);
    for (oy, dst) in dst.chunks_exact_mut(g.wo).enumerate() {
        let src = g.iy(oy, ky).map(|iy| &plane[iy * g.w..][..g.w]);
        im2col_out_row(src, g, kx, range, dst);
    }
}

/// The column matrix `[Cin·K·K, B·Ho·Wo]` of `x [B, Cin, H, W]`. The images go innermost,
/// so that a row's kernel offsets and each output row's input row are worked out once for
/// the whole batch: with 2×2-pixel images (layer4 at 64² input) that bookkeeping is most of
/// the work.
fn im2col<T: WithDType>(x: &[T], g: &Geom) -> Vec<T> {
    let _p = profile::scope("conv.im2col");
    let (cols, pix, kk, hw) = (g.cols(), g.pix(), g.k * g.k, g.h * g.w);
    build_par(g.rows() * cols, cols, |r, row| {
        let (ci, ky, kx) = (r / kk, (r % kk) / g.k, r % g.k);
        let range = g.ox_range(kx);
        for oy in 0..g.ho {
            let iy = g.iy(oy, ky);
            for b in 0..g.b {
                let src = iy.map(|iy| &x[(b * g.cin + ci) * hw + iy * g.w..][..g.w]);
                im2col_out_row(src, g, kx, range, &mut row[b * pix + oy * g.wo..][..g.wo]);
            }
        }
    })
}

/// One image's column matrix `[Cin·K·K, Ho·Wo]` of `x [Cin, H, W]`, written into `col`.
fn im2col_image<T: WithDType>(x: &[T], g: &Geom, col: &mut [MaybeUninit<T>]) {
    let (pix, kk, hw) = (g.pix(), g.k * g.k, g.h * g.w);
    for (r, dst) in col.chunks_exact_mut(pix).enumerate() {
        im2col_segment(&x[(r / kk) * hw..][..hw], g, r, dst);
    }
}

/// Adds to the input-gradient plane `plane [H, W]` of channel `ci` the column-matrix
/// gradient rows that read it; `row(r)` is one image's segment (`Ho·Wo` values) of row `r`.
fn col2im_plane<'a, T: WithDType>(plane: &mut [T], g: &Geom, ci: usize, row: impl Fn(usize) -> &'a [T]) {
    for ky in 0..g.k {
        for kx in 0..g.k {
            let row = row((ci * g.k + ky) * g.k + kx);
            let (lo, hi) = g.ox_range(kx);
            if hi == lo {
                continue;
            }
            for oy in 0..g.ho {
                let Some(iy) = g.iy(oy, ky) else { continue };
                let dst = &mut plane[iy * g.w..][..g.w];
                let src = &row[oy * g.wo..][..g.wo];
                if g.s == 1 {
                    let off = lo + kx - g.p;
                    for (d, &v) in dst[off..off + hi - lo].iter_mut().zip(&src[lo..hi]) {
                        *d += v;
                    }
                } else {
                    for ox in lo..hi {
                        dst[ox * g.s + kx - g.p] += src[ox];
                    }
                }
            }
        }
    }
}

/// `dx [B, Cin, H, W]` from the column-matrix gradient `dcol [Cin·K·K, B·Ho·Wo]` (the adjoint
/// of [`im2col`]), parallel over image planes so that no two threads write one element.
fn col2im<T: WithDType>(dcol: &[T], g: &Geom) -> Vec<T> {
    let _p = profile::scope("conv.col2im");
    let (cols, pix, hw) = (g.cols(), g.pix(), g.h * g.w);
    let mut dx = vec![zero::<T>(); g.b * g.cin * hw];
    dx.par_chunks_mut(hw).enumerate().for_each(|(i, plane)| {
        let (b, ci) = (i / g.cin, i % g.cin);
        col2im_plane(plane, g, ci, |r| &dcol[r * cols + b * pix..][..pix]);
    });
    dx
}

/// `[B, C, P]` → `[C, B·P]` (or back with `inverse`).
fn transpose_bc<T: WithDType>(src: &[T], b: usize, c: usize, pix: usize, inverse: bool) -> Vec<T> {
    let _p = profile::scope("conv.transpose");
    build_par(b * c * pix, pix, |i, d| {
        // Destination block i is (c, b) in the forward direction, (b, c) in the inverse.
        let (bi, ci) = if inverse { (i / c, i % c) } else { (i % b, i / b) };
        let s = if inverse { (ci * b + bi) * pix } else { (bi * c + ci) * pix };
        for (d, &v) in d.iter_mut().zip(&src[s..s + pix]) {
            d.write(v);
        }
    })
}

/// Column matrices up to this many elements are kept from the forward pass for the weight
/// gradient (16 MB in f32: all of ResNet-18's at 64² input and batch 16, ~120 MB in all);
/// larger ones are recomputed, so that big inputs do not hold gigabytes for a step.
const KEEP_COL_MAX: usize = 4 << 20;

/// The output `[B, Cout, Ho, Wo]` and, if small enough to keep, the column matrix.
fn forward<T: WithDType>(x: &[T], w: &[T], g: &Geom) -> (Vec<T>, Option<Vec<T>>) {
    let _p = profile::scope("conv.fwd");
    let (rows, cols) = (g.rows(), g.cols());
    let owned = if g.is_pointwise() && g.b == 1 { None } else { Some(im2col(x, g)) };
    let col: &[T] = owned.as_deref().unwrap_or(x);
    // SAFETY: w is [cout × rows], col [rows × cols], out [cout × cols], all row-major; the
    // gemm overwrites all of out.
    let out = unsafe {
        build_with(g.cout * cols, |o| {
            gemm::parallel(g.cout, cols, rows, o, cols, 1, false, w.as_ptr(), rows, 1, col.as_ptr(), cols, 1)
        })
    };
    let y = if g.b == 1 { out } else { transpose_bc(&out, g.b, g.cout, g.pix(), true) };
    (y, owned.filter(|c| c.len() <= KEEP_COL_MAX))
}

/// How [`conv2d_with`] arranges a convolution's gemms.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ConvLayout {
    /// [`ConvLayout::Direct`] where it applies, else [`ConvLayout::Lanes`] where it applies
    /// to a kernel larger than 1×1 on an input plane of at most [`LANES_MAX_PIXELS`] pixels,
    /// else
    /// [`ConvLayout::PerImage`] where an image has at least [`PER_IMAGE_MIN_PIXELS`] output
    /// pixels and the batch holds two images or more, [`ConvLayout::Batched`] otherwise. The choice depends on the shapes and the CPU's
    /// instruction set alone, never on the thread count, so that a run gives the same numbers
    /// on any machine of one kind.
    #[default]
    Auto,
    /// One gemm per pass over the whole batch's column matrix, threaded inside the gemm.
    Batched,
    /// One single-threaded gemm per image, images in parallel.
    PerImage,
    /// The direct kernels (`conv::padded_plane`) where they apply: f32 on a CPU with AVX2 and FMA,
    /// output rows a multiple of 8 pixels wide, output channels in eights, and either stride
    /// 1 with "same" padding and input channels in fours, or stride 2 and an input that needs
    /// no gradient (the stem). [`ConvLayout::PerImage`] elsewhere.
    Direct,
    /// The small-plane kernels (`conv::small_plane`) where they apply: f32 on a CPU with AVX2 and
    /// FMA and input channels in eights. [`ConvLayout::Batched`] elsewhere.
    Lanes,
}

/// Output pixels per image from which [`ConvLayout::Auto`] goes image by image: at 64² input
/// that is the stem and the first two stages of a ResNet, whose batched gemms have a small
/// `Cout` and a long `B·Ho·Wo` and run their weight gradients at a fraction of the per-image
/// speed (`hyperpose bench conv --layouts batched,per-image`).
pub const PER_IMAGE_MIN_PIXELS: usize = 64;

/// At most this many partial weight gradients (one per group of images) are summed.
const MAX_PARTIALS: usize = 16;

impl ConvLayout {
    fn per_image(self, g: &Geom) -> bool {
        match self {
            ConvLayout::Auto => g.b >= 2 && g.pix() >= PER_IMAGE_MIN_PIXELS,
            ConvLayout::Batched | ConvLayout::Lanes => false,
            ConvLayout::PerImage | ConvLayout::Direct => true,
        }
    }

    /// The kernels that run a convolution of `g` (`f32`: in f32; `grad_input`: whether its
    /// input gradient is wanted, which rules the direct kernels out at stride 2). The forward
    /// and the backward pass both ask this, so they agree.
    fn kernel(self, g: &Geom, f32: bool, grad_input: bool) -> Kernel {
        let direct = f32 && matches!(self, ConvLayout::Auto | ConvLayout::Direct) && direct_fits(g, grad_input);
        let lanes = f32
            && match self {
                ConvLayout::Auto => g.h * g.w <= LANES_MAX_PIXELS && g.k > 1 && lanes_fit(g),
                ConvLayout::Lanes => lanes_fit(g),
                _ => false,
            };
        if direct {
            Kernel::Direct
        } else if lanes {
            Kernel::Lanes
        } else if self.per_image(g) {
            Kernel::PerImage
        } else {
            Kernel::Batched
        }
    }
}

/// What [`ConvLayout::kernel`] picks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kernel {
    Direct,
    Lanes,
    PerImage,
    Batched,
}

/// Input pixels per image up to which [`ConvLayout::Auto`] takes the small-plane kernels. They
/// win on ResNet-18's layer3 and layer4 3×3 convolutions (8×8 inputs and smaller;
/// `hyperpose bench conv --layouts lanes,per-image`), but lose to the per-image gemm on
/// layer2's strided 16×16 input, whose rearrangement into lanes reads across 16 images'
/// planes, and on the 1×1 projections, where a pair per position leaves the loop overhead.
pub const LANES_MAX_PIXELS: usize = 64;

/// Whether the small-plane kernels take `g` on this CPU.
#[cfg(target_arch = "x86_64")]
fn lanes_fit(g: &Geom) -> bool {
    small_plane::fits(g.cin)
}

/// The small-plane kernels are written for x86-64.
#[cfg(not(target_arch = "x86_64"))]
fn lanes_fit(_: &Geom) -> bool {
    false
}

/// Whether the direct kernels take `g` on this CPU, with its input gradient if `grad_input`.
#[cfg(target_arch = "x86_64")]
fn direct_fits(g: &Geom, grad_input: bool) -> bool {
    window(g).fits(g.cout, grad_input) && crate::hyper_linear::available()
}

/// The direct kernels are written for x86-64.
#[cfg(not(target_arch = "x86_64"))]
fn direct_fits(_: &Geom, _: bool) -> bool {
    false
}

/// One image's window for [`padded_plane`].
#[cfg(target_arch = "x86_64")]
fn window(g: &Geom) -> padded_plane::Window {
    padded_plane::Window { c_in: g.cin, h: g.h, w: g.w, k: g.k, s: g.s, p: g.p }
}

/// A scratch buffer for one image's column matrix.
fn col_buffer<T: WithDType>(g: &Geom) -> Vec<MaybeUninit<T>> {
    if g.is_pointwise() {
        Vec::new()
    } else {
        vec![MaybeUninit::uninit(); g.rows() * g.pix()]
    }
}

/// Image `xb [Cin, H, W]`'s column matrix: `xb` itself for a pointwise convolution, else
/// written into `col`.
fn image_columns<'a, T: WithDType>(xb: &'a [T], g: &Geom, col: &'a mut [MaybeUninit<T>]) -> *const T {
    if g.is_pointwise() {
        return xb.as_ptr();
    }
    im2col_image(xb, g, col);
    col.as_ptr() as *const T
}

/// The output `[B, Cout, Ho, Wo]`, image by image: each image's `[Cout, Ho·Wo]` block is
/// already its NCHW slice, so no transpose follows, and its column matrix is still in L2 when
/// the gemm reads it. The column matrices (`[B, Cin·K·K, Ho·Wo]`) are returned to be kept
/// for the backward pass when they are small enough ([`KEEP_COL_MAX`]).
fn forward_per_image<T: WithDType>(x: &[T], w: &[T], g: &Geom) -> (Vec<T>, Option<Vec<T>>) {
    let _p = profile::scope("conv.fwd");
    let (rows, pix, img) = (g.rows(), g.pix(), g.cin * g.h * g.w);
    let n = g.b * g.cout * pix;
    let image = |b: usize, yb: &mut [MaybeUninit<T>], col: &mut [MaybeUninit<T>]| {
        let colp = image_columns(&x[b * img..][..img], g, col);
        // SAFETY: w is [cout × rows], the columns [rows × pix] and yb [cout × pix], all
        // row-major; the gemm overwrites all of yb.
        unsafe {
            gemm::single(
                g.cout,
                pix,
                rows,
                yb.as_mut_ptr() as *mut T,
                pix as isize,
                w.as_ptr(),
                rows as isize,
                1,
                colp,
                pix as isize,
                1,
                false,
                T::from_f64(1.0),
            )
        };
    };
    let mut y = Vec::with_capacity(n);
    let blocks = y.spare_capacity_mut()[..n].par_chunks_mut(g.cout * pix).enumerate();
    let kept = if !g.is_pointwise() && rows * g.cols() <= KEEP_COL_MAX {
        let mut kept = Vec::with_capacity(rows * g.cols());
        let cols = kept.spare_capacity_mut()[..rows * g.cols()].par_chunks_mut(rows * pix);
        blocks.zip(cols).for_each(|((b, yb), col)| image(b, yb, col));
        // SAFETY: every image's column matrix was written by `image_columns`.
        unsafe { kept.set_len(rows * g.cols()) };
        Some(kept)
    } else {
        blocks.for_each_init(|| col_buffer::<T>(g), |col, (b, yb)| image(b, yb, col));
        None
    };
    // SAFETY: every image's block was written by its gemm, and the blocks cover 0..n.
    unsafe { y.set_len(n) };
    (y, kept)
}

/// (∂w, ∂x) image by image, each as asked for, in fixed groups of images: `image(state, b,
/// dw, dx)` writes image `b`'s weight gradient into `dw` (`Some((dw, accumulate))`: added to
/// it after the group's first image) and its input gradient into `dx` (zeroed). Each group
/// sums its images' weight gradients in order and the groups' sums are added in order, so the
/// result does not depend on the thread count.
fn grouped_backward<T: WithDType, S>(
    g: &Geom,
    want_dw: bool,
    want_dx: bool,
    init: impl Fn() -> S + Sync + Send,
    image: impl Fn(&mut S, usize, Option<(&mut [T], bool)>, Option<&mut [T]>) + Sync + Send,
) -> (Option<Vec<T>>, Option<Vec<T>>) {
    let (rows, img_in) = (g.rows(), g.cin * g.h * g.w);
    let per = g.b.div_ceil(MAX_PARTIALS);
    let groups = g.b.div_ceil(per);
    let mut dx = if want_dx { vec![zero::<T>(); g.b * img_in] } else { Vec::new() };
    let slots: Vec<Option<&mut [T]>> =
        if want_dx { dx.chunks_mut(per * img_in).map(Some).collect() } else { (0..groups).map(|_| None).collect() };
    let partials: Vec<Vec<T>> = slots
        .into_par_iter()
        .enumerate()
        .map_init(&init, |state, (grp, mut dxg)| {
            let mut dw = vec![zero::<T>(); if want_dw { g.cout * rows } else { 0 }];
            for (i, b) in (grp * per..((grp + 1) * per).min(g.b)).enumerate() {
                let dxb = dxg.as_deref_mut().map(|d| &mut d[i * img_in..][..img_in]);
                image(state, b, want_dw.then_some((&mut dw[..], i > 0)), dxb);
            }
            dw
        })
        .collect();
    let dw = want_dw.then(|| {
        let mut it = partials.into_iter();
        let mut dw = it.next().unwrap_or_default();
        for p in it {
            dw.iter_mut().zip(&p).for_each(|(a, &v)| *a += v);
        }
        dw
    });
    (dw, want_dx.then_some(dx))
}

/// (∂w, ∂x) image by image ([`grouped_backward`]), reading the column matrices `kept` by the
/// forward pass or else recomputing each image's.
fn backward_per_image<T: WithDType>(
    x: &[T],
    kept: Option<&[T]>,
    w: &[T],
    grad: &[T],
    g: &Geom,
    want_dw: bool,
    want_dx: bool,
) -> (Option<Vec<T>>, Option<Vec<T>>) {
    let _p = profile::scope("conv.bwd_per_image");
    let (rows, pix, img_in, img_out) = (g.rows(), g.pix(), g.cin * g.h * g.w, g.cout * g.pix());
    let one = T::from_f64(1.0);
    grouped_backward(
        g,
        want_dw,
        want_dx,
        // Only what is used: no column buffer where the forward's columns were kept, no
        // column-gradient buffer where the gemm writes the input gradient itself.
        || {
            let col = if kept.is_none() { col_buffer::<T>(g) } else { Vec::new() };
            (col, vec![zero::<T>(); if want_dx && !g.is_pointwise() { rows * pix } else { 0 }])
        },
        |(col, dcol), b, dw, dxb| {
            let gb = &grad[b * img_out..][..img_out];
            if let Some((dw, accumulate)) = dw {
                let colp = match kept {
                    Some(k) => k[b * rows * pix..].as_ptr(),
                    None => image_columns(&x[b * img_in..][..img_in], g, col),
                };
                // ∂w [cout × rows] (+)= grad_b [cout × pix] · colᵀ [pix × rows].
                // SAFETY: the columns are [rows × pix] row-major, read transposed.
                unsafe {
                    gemm::single(
                        g.cout,
                        rows,
                        pix,
                        dw.as_mut_ptr(),
                        rows as isize,
                        gb.as_ptr(),
                        pix as isize,
                        1,
                        colp,
                        1,
                        pix as isize,
                        accumulate,
                        one,
                    )
                };
            }
            if let Some(dxb) = dxb {
                // ∂col [rows × pix] = wᵀ [rows × cout] · grad_b [cout × pix].
                // SAFETY: w is [cout × rows] read transposed; dst holds rows × pix.
                let dcol_into = |dst: &mut [T]| unsafe {
                    gemm::single(
                        rows,
                        pix,
                        g.cout,
                        dst.as_mut_ptr(),
                        pix as isize,
                        w.as_ptr(),
                        1,
                        rows as isize,
                        gb.as_ptr(),
                        pix as isize,
                        1,
                        false,
                        one,
                    )
                };
                if g.is_pointwise() {
                    // The pointwise column gradient is the input gradient itself.
                    dcol_into(dxb);
                } else {
                    dcol_into(dcol);
                    for (ci, plane) in dxb.chunks_exact_mut(g.h * g.w).enumerate() {
                        col2im_plane(plane, g, ci, |r| &dcol[r * pix..][..pix]);
                    }
                }
            }
        },
    )
}

/// `src [rows, cols]` transposed into `dst [cols, rows]` (resized to fit).
#[cfg(target_arch = "x86_64")]
fn transpose(src: &[f32], rows: usize, cols: usize, dst: &mut Vec<f32>) {
    dst.resize(rows * cols, 0.0);
    crate::hyper_linear::columns_as_rows(src, rows, cols, 0, cols, rows, dst);
}

/// The output `[B, Cout, H, W]` on the direct kernels, image by image; nothing is kept.
#[cfg(target_arch = "x86_64")]
fn forward_direct(x: &[f32], w: &[f32], g: &Geom) -> Vec<f32> {
    let _p = profile::scope("conv.fwd");
    let (out, img) = (g.cout * g.pix(), g.cin * g.h * g.w);
    let (win, kk) = (window(g), g.k * g.k);
    let wpk = padded_plane::pack(w, g.cout, g.cin, kk, false);
    let n = g.b * out;
    let mut y = Vec::with_capacity(n);
    y.spare_capacity_mut()[..n].par_chunks_mut(out).enumerate().for_each_init(Vec::new, |xp, (b, yb)| {
        win.pad(&x[b * img..][..img], xp);
        // SAFETY: `direct_fits` checked AVX2, FMA and the sizes; yb holds the image's
        // cout·pix outputs, all of which the kernel writes.
        unsafe { padded_plane::forward(&win, xp, &wpk, g.cout, yb.as_mut_ptr() as *mut f32) };
    });
    // SAFETY: every image's block was written, and the blocks cover 0..n.
    unsafe { y.set_len(n) };
    y
}

/// (∂w, ∂x) on the direct kernels ([`grouped_backward`]): the image padded again and the
/// output gradient transposed for the weight gradient (which comes out transposed, `[Cin·9,
/// Cout]`, and is turned once at the end), the output gradient padded for the input gradient.
#[cfg(target_arch = "x86_64")]
fn backward_direct(
    x: &[f32],
    w: &[f32],
    grad: &[f32],
    g: &Geom,
    want_dw: bool,
    want_dx: bool,
) -> (Option<Vec<f32>>, Option<Vec<f32>>) {
    let _p = profile::scope("conv.bwd_direct");
    let (img_in, img_out) = (g.cin * g.h * g.w, g.cout * g.pix());
    let (win, kk) = (window(g), g.k * g.k);
    let adjoint = if want_dx { padded_plane::pack(w, g.cout, g.cin, kk, true) } else { Vec::new() };
    let aw = win.adjoint(g.cout);
    let (dwt, dx) = grouped_backward(
        g,
        want_dw,
        want_dx,
        || (Vec::new(), Vec::new()),
        |(pad, dyt): &mut (Vec<f32>, Vec<f32>), b, dwt, dxb| {
            let gb = &grad[b * img_out..][..img_out];
            // SAFETY (both kernels): `direct_fits` checked AVX2, FMA and the sizes.
            if let Some((dwt, accumulate)) = dwt {
                win.pad(&x[b * img_in..][..img_in], pad);
                transpose(gb, g.cout, g.pix(), dyt);
                unsafe { padded_plane::weight_grad(&win, pad, dyt, g.cout, dwt, accumulate) };
            }
            if let Some(dxb) = dxb {
                aw.pad(gb, pad);
                unsafe { padded_plane::forward(&aw, pad, &adjoint, g.cin, dxb.as_mut_ptr()) };
            }
        },
    );
    let dw = dwt.map(|t| {
        let mut dw = Vec::new();
        transpose(&t, g.rows(), g.cout, &mut dw);
        dw
    });
    (dw, dx)
}

/// The sizes [`small_plane`] works with.
#[cfg(target_arch = "x86_64")]
fn plane(g: &Geom) -> small_plane::Plane {
    small_plane::Plane { h: g.h, w: g.w, ho: g.ho, wo: g.wo, k: g.k, s: g.s, p: g.p }
}

/// The output `[B, Cout, Ho, Wo]` on the small-plane kernels.
#[cfg(target_arch = "x86_64")]
fn forward_lanes(x: &[f32], w: &[f32], g: &Geom) -> Vec<f32> {
    let _p = profile::scope("conv.fwd");
    let (bp, kk) = (g.b.div_ceil(8) * 8, g.k * g.k);
    let xl = small_plane::to_lanes(x, g.b, g.cin, g.h * g.w, bp);
    let pairs = small_plane::Pairs::forward(&plane(g));
    // SAFETY: `lanes_fit` checked AVX2 and FMA; the pairs name positions of these planes and
    // the strides address w [cout, cin, k, k].
    let yl = unsafe { small_plane::positions(&xl, g.cin, bp, &pairs, w, (g.cin * kk, kk), g.cout) };
    small_plane::from_lanes(&yl, g.b, g.cout, g.pix(), bp)
}

/// (∂w, ∂x) on the small-plane kernels, each as asked for.
#[cfg(target_arch = "x86_64")]
fn backward_lanes(
    x: &[f32],
    w: &[f32],
    grad: &[f32],
    g: &Geom,
    want_dw: bool,
    want_dx: bool,
) -> (Option<Vec<f32>>, Option<Vec<f32>>) {
    let _p = profile::scope("conv.bwd_lanes");
    let (bp, kk, pl) = (g.b.div_ceil(8) * 8, g.k * g.k, plane(g));
    let dyl = small_plane::to_lanes(grad, g.b, g.cout, g.pix(), bp);
    // SAFETY (both): `lanes_fit` checked AVX2, FMA and the input channels; the pairs name
    // positions of these planes and the strides address w [cout, cin, k, k].
    let dx = want_dx.then(|| {
        let dxl = unsafe {
            small_plane::positions(&dyl, g.cout, bp, &small_plane::Pairs::adjoint(&pl), w, (kk, g.cin * kk), g.cin)
        };
        small_plane::from_lanes(&dxl, g.b, g.cin, g.h * g.w, bp)
    });
    let dw = want_dw.then(|| {
        let xc = small_plane::to_channels_last(x, g.b, g.cin, g.h * g.w);
        unsafe { small_plane::weight_grad(&dyl, g.cout, bp, &xc, g.b, g.cin, &small_plane::Pairs::by_tap(&pl)) }
    });
    (dw, dx)
}

/// An f32 backward pass: `(x, w, grad, geometry, want_dw, want_dx)` to `(∂w, ∂x)`.
#[cfg(target_arch = "x86_64")]
type F32Backward = fn(&[f32], &[f32], &[f32], &Geom, bool, bool) -> (Option<Vec<f32>>, Option<Vec<f32>>);

/// The convolution as a candle op: `x [B, Cin, H, W]` ⊛ `w [Cout, Cin, K, K]`.
struct Conv2dOp {
    stride: usize,
    padding: usize,
    layout: ConvLayout,
    /// The forward pass's column matrix, taken by the (first) backward pass.
    col: Mutex<Option<CpuStorage>>,
    /// Whether the input is tracked, so that the backward pass owes its gradient: the layout
    /// is chosen once, in the forward pass, for both.
    grad_input: bool,
}

impl Conv2dOp {
    fn geom(&self, x: &Tensor, w: &Tensor) -> Result<Geom> {
        Geom::new(x.dims(), w.dims(), self.stride, self.padding)
    }

    /// The column matrices the forward pass kept, if any (taken: a second backward recomputes).
    fn take_kept<T: WithDType>(&self) -> Result<Option<Vec<T>>> {
        let kept = self.col.lock().unwrap_or_else(|e| e.into_inner()).take();
        kept.map(T::cpu_storage_data).transpose()
    }

    /// The backward pass on the f32 kernels `kernel` (direct or small-plane).
    #[cfg(target_arch = "x86_64")]
    fn bwd_f32(
        &self,
        x: &Tensor,
        w: &Tensor,
        grad: &Tensor,
        kernel: F32Backward,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let g = self.geom(x, w)?;
        let (want_dw, want_dx) = (w.track_op(), x.track_op());
        let (dw, dx) = with_slice::<f32, _>(x, "conv2d backward", |xs| {
            with_slice::<f32, _>(w, "conv2d backward", |ws| {
                with_slice::<f32, _>(grad, "conv2d backward", |gr| Ok(kernel(xs, ws, gr, &g, want_dw, want_dx)))
            })
        })?;
        let dx = dx.map(|v| from_vec(v, x.dims())).transpose()?;
        let dw = dw.map(|v| from_vec(v, w.dims())).transpose()?;
        Ok((dx, dw))
    }

    fn bwd_t<T: WithDType>(&self, x: &Tensor, w: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let g = self.geom(x, w)?;
        if self.layout.per_image(&g) {
            let (want_dw, want_dx) = (w.track_op(), x.track_op());
            let kept = self.take_kept::<T>()?;
            let (dw, dx) = with_slice::<T, _>(x, "conv2d backward", |xs| {
                with_slice::<T, _>(w, "conv2d backward", |ws| {
                    with_slice::<T, _>(grad, "conv2d backward", |gr| {
                        Ok(backward_per_image(xs, kept.as_deref(), ws, gr, &g, want_dw, want_dx))
                    })
                })
            })?;
            let dx = dx.map(|v| from_vec(v, x.dims())).transpose()?;
            let dw = dw.map(|v| from_vec(v, w.dims())).transpose()?;
            return Ok((dx, dw));
        }
        let (rows, cols) = (g.rows(), g.cols());
        let gt = with_slice::<T, _>(grad, "conv2d backward", |gr| {
            Ok(if g.b == 1 { gr.to_vec() } else { transpose_bc(gr, g.b, g.cout, g.pix(), false) })
        })?;
        let dw = if w.track_op() {
            let _p = profile::scope("conv.bwd_weight");
            let kept = self.take_kept::<T>()?;
            let dw = with_slice::<T, _>(x, "conv2d backward", |xs| {
                let owned = match kept {
                    Some(c) => Some(c),
                    None if g.is_pointwise() && g.b == 1 => None,
                    None => Some(im2col(xs, &g)),
                };
                let col: &[T] = owned.as_deref().unwrap_or(xs);
                // SAFETY: gt is [cout × cols]; colᵀ is col [rows × cols] read with swapped
                // strides; dw is [cout × rows], overwritten by the gemm.
                Ok(unsafe {
                    build_with(g.cout * rows, |d| {
                        gemm::parallel(
                            g.cout,
                            rows,
                            cols,
                            d,
                            rows,
                            1,
                            false,
                            gt.as_ptr(),
                            cols,
                            1,
                            col.as_ptr(),
                            1,
                            cols,
                        )
                    })
                })
            })?;
            Some(from_vec(dw, w.dims())?)
        } else {
            None
        };
        let dx = if x.track_op() {
            let _p = profile::scope("conv.bwd_input");
            let dcol = with_slice::<T, _>(w, "conv2d backward", |ws| {
                // SAFETY: wᵀ is w [cout × rows] read with swapped strides; gt is
                // [cout × cols]; dcol is [rows × cols], overwritten by the gemm.
                Ok(unsafe {
                    build_with(rows * cols, |d| {
                        gemm::parallel(
                            rows,
                            cols,
                            g.cout,
                            d,
                            cols,
                            1,
                            false,
                            ws.as_ptr(),
                            1,
                            rows,
                            gt.as_ptr(),
                            cols,
                            1,
                        )
                    })
                })
            })?;
            let dx = if g.is_pointwise() && g.b == 1 { dcol } else { col2im(&dcol, &g) };
            Some(from_vec(dx, x.dims())?)
        } else {
            None
        };
        Ok((dx, dw))
    }
}

impl CustomOp2 for Conv2dOp {
    fn name(&self) -> &'static str {
        "hyperpose-conv2d"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = Geom::new(l1.dims(), l2.dims(), self.stride, self.padding)?;
        let shape = Shape::from((g.b, g.cout, g.ho, g.wo));
        match (s1, s2) {
            (CpuStorage::F32(_), CpuStorage::F32(_)) => {
                let (x, w) = (cpu_slice::<f32>(s1, l1, "conv2d")?, cpu_slice::<f32>(s2, l2, "conv2d")?);
                #[cfg(target_arch = "x86_64")]
                match self.layout.kernel(&g, true, self.grad_input) {
                    Kernel::Direct => return Ok((CpuStorage::F32(forward_direct(x, w, &g)), shape)),
                    Kernel::Lanes => return Ok((CpuStorage::F32(forward_lanes(x, w, &g)), shape)),
                    Kernel::PerImage | Kernel::Batched => {}
                }
                let (y, col) = if self.layout.per_image(&g) { forward_per_image(x, w, &g) } else { forward(x, w, &g) };
                *self.col.lock().unwrap_or_else(|e| e.into_inner()) = col.map(CpuStorage::F32);
                Ok((CpuStorage::F32(y), shape))
            }
            (CpuStorage::F64(_), CpuStorage::F64(_)) => {
                let (x, w) = (cpu_slice::<f64>(s1, l1, "conv2d")?, cpu_slice::<f64>(s2, l2, "conv2d")?);
                let (y, col) = if self.layout.per_image(&g) { forward_per_image(x, w, &g) } else { forward(x, w, &g) };
                *self.col.lock().unwrap_or_else(|e| e.into_inner()) = col.map(CpuStorage::F64);
                Ok((CpuStorage::F64(y), shape))
            }
            _ => Err(Error::Msg(format!(
                "conv2d: the fused kernel takes f32 or f64 input and weight of one type, got {:?} and {:?}",
                s1.dtype(),
                s2.dtype()
            ))),
        }
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        match x.dtype() {
            DType::F32 => match self.layout.kernel(&self.geom(x, w)?, true, self.grad_input) {
                #[cfg(target_arch = "x86_64")]
                Kernel::Direct => self.bwd_f32(x, w, grad, backward_direct),
                #[cfg(target_arch = "x86_64")]
                Kernel::Lanes => self.bwd_f32(x, w, grad, backward_lanes),
                _ => self.bwd_t::<f32>(x, w, grad),
            },
            DType::F64 => self.bwd_t::<f64>(x, w, grad),
            d => Err(Error::Msg(format!("conv2d backward: unsupported dtype {d:?}"))),
        }
    }
}

/// `x [B, Cin, H, W]` convolved with `w [Cout, Cin, K, K]` (cross-correlation, as
/// `Tensor::conv2d`), with `stride` and symmetric zero `padding`; f32 or f64 on the CPU.
/// Non-contiguous arguments are made contiguous first.
pub fn conv2d(x: &Tensor, w: &Tensor, stride: usize, padding: usize) -> Result<Tensor> {
    conv2d_with(x, w, stride, padding, ConvLayout::Auto)
}

/// The kernels that run a convolution of `x_dims` by `w_dims` in `dtype` under `layout`:
/// `"direct"`, `"lanes"`, `"per_image"` or `"batched"` (`grad_input`: whether the input's
/// gradient is wanted, which rules the direct kernels out at stride 2). For benchmarks and
/// profiles that report what ran.
pub fn kernel_for(
    x_dims: &[usize],
    w_dims: &[usize],
    stride: usize,
    padding: usize,
    layout: ConvLayout,
    dtype: DType,
    grad_input: bool,
) -> Result<&'static str> {
    let g = Geom::new(x_dims, w_dims, stride, padding)?;
    Ok(match layout.kernel(&g, dtype == DType::F32, grad_input) {
        Kernel::Direct => "direct",
        Kernel::Lanes => "lanes",
        Kernel::PerImage => "per_image",
        Kernel::Batched => "batched",
    })
}

/// [`conv2d`] with its gemms arranged as `layout` says: the layouts agree to rounding, and
/// differ in speed (`hyperpose bench train-step --profile` shows the convolutions' share).
pub fn conv2d_with(x: &Tensor, w: &Tensor, stride: usize, padding: usize, layout: ConvLayout) -> Result<Tensor> {
    Geom::new(x.dims(), w.dims(), stride, padding)?;
    let op = Conv2dOp { stride, padding, layout, col: Mutex::new(None), grad_input: x.track_op() };
    x.contiguous()?.apply_op2(&w.contiguous()?, op)
}
