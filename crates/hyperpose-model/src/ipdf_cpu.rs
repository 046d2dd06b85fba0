//! The IPDF head's MLP as plain CPU code, for evaluating many rotations of one image.
//!
//! IPDF's head is `Dense(w)(feature) + Dense(w)(embedding) → ReLU → (Dense(w) → ReLU)… →
//! Dense(1)`. Over a grid, the feature term is one vector per image, so it folds into the
//! first layer's bias; what remains per rotation is an `[E×w]` and several `[w×w]` products.
//! Through candle's ops the bias adds and ReLUs are separate single-threaded passes over
//! `[chunk × w]` (docs/performance.md, "Figures behind the kernels"); here each chunk of rotations goes through
//! every layer with single-threaded `gemm` calls into two L2-resident buffers, with the bias
//! and ReLU applied in place, and chunks run in parallel on rayon.

use rayon::prelude::*;

use crate::embedding::CpuEmbedding;
use hyperpose_kernels::grid_mlp::gemm_row_major;

/// Rows per chunk: two `[CHUNK × 256]` buffers stay in L2.
const CHUNK: usize = 256;

/// One image's IPDF MLP with the feature term folded in (weights stored `[in × out]`).
#[derive(Debug, Clone)]
pub struct CpuIpdf {
    /// `[E × W]`: the embedding layer.
    pub w_rot: Vec<f32>,
    /// `[W]`: both first-layer biases plus this image's feature term.
    pub b_first: Vec<f32>,
    /// Hidden layers `([W × W], [W])`.
    pub layers: Vec<(Vec<f32>, Vec<f32>)>,
    /// `[W]`: the output layer.
    pub w_out: Vec<f32>,
    /// Output bias.
    pub b_out: f32,
}

impl CpuIpdf {
    /// Layer width.
    pub fn width(&self) -> usize {
        self.b_first.len()
    }

    /// Logits of `rotations` (row-major), in parallel over chunks.
    pub(crate) fn logits(&self, embedding: &CpuEmbedding<'_>, rotations: &[[f32; 9]]) -> Vec<f32> {
        let e = embedding.dim();
        let w = self.width();
        let mut out = vec![0f32; rotations.len()];
        out.par_chunks_mut(CHUNK).zip(rotations.par_chunks(CHUNK)).for_each_init(
            || (vec![0f32; CHUNK * e], vec![0f32; CHUNK * w], vec![0f32; CHUNK * w]),
            |(emb, a, b), (o, rots)| {
                let c = rots.len();
                embedding.embed_chunk(rots, &mut emb[..c * e]);
                gemm_row_major(c, w, e, &emb[..c * e], e, &self.w_rot, &mut a[..c * w]);
                bias_relu(&mut a[..c * w], &self.b_first);
                for (wl, bl) in &self.layers {
                    gemm_row_major(c, w, w, &a[..c * w], w, wl, &mut b[..c * w]);
                    bias_relu(&mut b[..c * w], bl);
                    std::mem::swap(a, b);
                }
                for (oi, row) in o.iter_mut().zip(a[..c * w].chunks_exact(w)) {
                    *oi = row.iter().zip(&self.w_out).map(|(x, y)| x * y).sum::<f32>() + self.b_out;
                }
            },
        );
        out
    }
}

fn bias_relu(x: &mut [f32], bias: &[f32]) {
    for row in x.chunks_exact_mut(bias.len()) {
        for (v, b) in row.iter_mut().zip(bias) {
            *v = (*v + b).max(0.0);
        }
    }
}
