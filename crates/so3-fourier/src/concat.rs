//! Several embeddings side by side.

use crate::{check_buffer, RotationEmbedding};

/// Embeddings side by side: each rotation's features are the first part's, then the
/// second's, and so on. It lets one network see features of different character at once, such
/// as the low Wigner-D degrees (exact harmonics of degree ≤ L) beside a positional encoding
/// (whose cosines of matrix entries carry every degree, which an icosahedral density needs:
/// its first invariant harmonic has degree 6).
///
/// ```
/// use so3_fourier::{ConcatEmbedding, PositionalEncoding, RotationEmbedding, WignerFeatures};
///
/// let both = ConcatEmbedding::new(vec![Box::new(WignerFeatures::new(1)), Box::new(PositionalEncoding::paper(1))]);
/// assert_eq!(both.dim(), 10 + 18);
/// let r = [0.0f32, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0];
/// let f = both.embed(&[r]);
/// assert_eq!(&f[..10], &WignerFeatures::new(1).embed(&[r])[..]);
/// assert_eq!(&f[10..], &PositionalEncoding::paper(1).embed(&[r])[..]);
/// ```
pub struct ConcatEmbedding {
    parts: Vec<Box<dyn RotationEmbedding>>,
}

impl ConcatEmbedding {
    /// The parts in the order their features appear.
    pub fn new(parts: Vec<Box<dyn RotationEmbedding>>) -> ConcatEmbedding {
        ConcatEmbedding { parts }
    }

    /// The parts, in order.
    pub fn parts(&self) -> &[Box<dyn RotationEmbedding>] {
        &self.parts
    }
}

impl std::fmt::Debug for ConcatEmbedding {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let dims: Vec<usize> = self.parts.iter().map(|p| p.dim()).collect();
        write!(f, "ConcatEmbedding(dims {dims:?})")
    }
}

impl RotationEmbedding for ConcatEmbedding {
    fn dim(&self) -> usize {
        self.parts.iter().map(|p| p.dim()).sum()
    }

    fn embed_into(&self, rotations: &[[f32; 9]], out: &mut [f32]) {
        let dim = self.dim();
        if let Err(e) = check_buffer(rotations.len(), dim, out.len()) {
            panic!("{e}");
        }
        let mut offset = 0;
        for part in &self.parts {
            let d = part.dim();
            if d == 0 {
                continue;
            }
            // Each part fills a dense buffer of its own (its kernels write whole rows), copied
            // into its columns: one extra pass over the features, small beside their sines.
            let features = part.embed(rotations);
            for (row, f) in out.chunks_exact_mut(dim).zip(features.chunks_exact(d)) {
                row[offset..offset + d].copy_from_slice(f);
            }
            offset += d;
        }
    }
}
