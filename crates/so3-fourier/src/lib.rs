//! # so3-fourier
//!
//! Fourier embeddings of rotations, the input layer of the implicit networks
//! that HyperPose (and Implicit-PDF) evaluate over SO(3). Each embedding maps
//! a rotation matrix, flattened row-major to `r ∈ R⁹`, to a fixed-length
//! feature vector, in batches: [`RotationEmbedding::embed_into`] fills a
//! row-major `f32` buffer of shape `[N, dim]` in parallel (rayon).
//!
//! | embedding | features per rotation (in this order) | `dim` |
//! |---|---|---|
//! | [`PositionalEncoding::paper`]`(m)` | for j = 0…m−1: `cos(π·2^{j/m} r)` ×9, then `sin(π·2^{j/m} r)` ×9 | 18m |
//! | [`PositionalEncoding::ipdf`]`(m)` | for k = 0…m−1: `sin(2^k r)` ×9, then `cos(2^k r)` ×9 | 18m |
//! | [`GaussianFourierFeatures`] (m×9 matrix B) | `cos(2π B r)` ×m, then `sin(2π B r)` ×m | 2m |
//! | [`WignerFeatures`]`(L)` | real Wigner matrices `D^0, …, D^L`, each row-major | Σ(2l+1)² |
//! | [`IdentityEmbedding`] | `r` itself | 9 |
//! | [`ConcatEmbedding`] of parts | each part's features in turn | Σ part dims |
//!
//! `×9` runs over the nine matrix entries in row-major order
//! (`r = [R00, R01, R02, R10, …, R22]`). With `m = 0` both positional forms
//! return `r` itself, as Implicit-PDF does.
//!
//! The SIREN alternative is a learnable sine layer, so it is not a fixed
//! embedding here: [`SirenInit`] holds its initialisation rule as plain data
//! and fills weight buffers from a seed for the model crate to train.
//!
//! Features are `f32`. Rows are computed independently, in parallel chunks,
//! so the output is bit-identical for any number of threads. The sin/cos
//! kernel is branch-free and vectorised (absolute error < 2.4e-7); the hot
//! loops are also compiled for AVX2 and chosen at run time, without FMA so
//! that results do not depend on the CPU. [`EmbeddingConfig`] builds any of
//! the embeddings from a plain description.
//!
//! ```
//! use so3_fourier::{EmbeddingConfig, PositionalEncoding, RotationEmbedding};
//!
//! let identity = [1.0f32, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
//! let pe = PositionalEncoding::paper(4);
//! assert_eq!(pe.dim(), 72);
//! let features = pe.embed(&[identity, identity]);
//! assert_eq!(features.len(), 2 * 72);
//! // j = 0: cos(π r) then sin(π r); cos(π·1) = −1 for the diagonal.
//! assert!((features[0] + 1.0).abs() < 1e-6 && (features[1] - 1.0).abs() < 1e-6);
//!
//! // The same through the configuration enum, as a trait object.
//! let e = EmbeddingConfig::WignerD { max_degree: 2 }.build();
//! assert_eq!(e.dim(), 1 + 9 + 25);
//! ```

#![warn(missing_docs)]

mod concat;
mod gaussian;
mod positional;
mod sincos;
mod siren;
mod wigner;

use rayon::prelude::*;

pub use concat::ConcatEmbedding;
pub use gaussian::GaussianFourierFeatures;
pub use positional::{IdentityEmbedding, PositionalEncoding, PositionalForm};
pub use siren::{SirenBias, SirenInit, SirenLayer};
pub use wigner::WignerFeatures;

/// Errors from checked embedding calls, imports and configurations.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EmbedError {
    /// An output buffer does not have `rows × dim` entries.
    #[error("embedding output for {rows} rotations × {dim} features must hold {expected} values, got {actual}")]
    BufferLength {
        /// Number of rotations given.
        rows: usize,
        /// Features per rotation.
        dim: usize,
        /// `rows * dim`.
        expected: usize,
        /// The length of the buffer given.
        actual: usize,
    },
    /// An imported Gaussian matrix B is malformed.
    #[error("Gaussian Fourier matrix B: {0}")]
    InvalidB(String),
    /// A configuration value is out of range.
    #[error("embedding configuration: {0}")]
    InvalidConfig(String),
    /// A SIREN weight or bias buffer has the wrong shape.
    #[error("SIREN initialisation: {0}")]
    SirenShape(String),
}

/// A fixed map from rotations to feature vectors, evaluated in batches.
///
/// Rotations are row-major 3×3 matrices `[R00, R01, R02, R10, …, R22]`; the
/// output is row-major `[rotations.len(), dim()]`. Implementations run in
/// parallel over chunks of rotations; the result does not depend on the
/// number of threads.
pub trait RotationEmbedding: Send + Sync {
    /// Number of features per rotation.
    fn dim(&self) -> usize;

    /// Writes the features of every rotation into `out`, row `i` at
    /// `out[i*dim .. (i+1)*dim]`.
    ///
    /// # Panics
    /// If `out.len() != rotations.len() * self.dim()`; use
    /// [`try_embed_into`](Self::try_embed_into) to get an error instead.
    fn embed_into(&self, rotations: &[[f32; 9]], out: &mut [f32]);

    /// Like [`embed_into`](Self::embed_into), but reports a wrongly sized
    /// buffer as an error instead of panicking.
    fn try_embed_into(&self, rotations: &[[f32; 9]], out: &mut [f32]) -> Result<(), EmbedError> {
        check_buffer(rotations.len(), self.dim(), out.len())?;
        self.embed_into(rotations, out);
        Ok(())
    }

    /// Allocates and returns the `[rotations.len(), dim()]` feature matrix.
    fn embed(&self, rotations: &[[f32; 9]]) -> Vec<f32> {
        let mut out = vec![0.0; rotations.len() * self.dim()];
        self.embed_into(rotations, &mut out);
        out
    }
}

/// Which embedding to build; a plain description that a model configuration
/// can map onto (see [`build`](Self::build)).
#[derive(Debug, Clone, PartialEq)]
pub enum EmbeddingConfig {
    /// [`PositionalEncoding`] with `frequencies` frequencies in the given form.
    Positional {
        /// Number of frequencies m (the paper uses 4, IPDF's SYMSOL runs 3).
        frequencies: usize,
        /// Paper (log-linear, with π) or IPDF (powers of two, no π).
        form: PositionalForm,
    },
    /// [`GaussianFourierFeatures`] with a seeded `features × 9` matrix B.
    Gaussian {
        /// Number of rows m of B; the embedding has 2m features.
        features: usize,
        /// Standard deviation of the entries of B (the paper's best: 2).
        sigma: f64,
        /// Seed of the ChaCha8 generator that draws B.
        seed: u64,
    },
    /// [`WignerFeatures`]: all real Wigner-D entries of degrees `0..=max_degree`.
    WignerD {
        /// Largest degree L.
        max_degree: usize,
    },
    /// [`IdentityEmbedding`]: the nine matrix entries unchanged.
    Identity,
}

impl Default for EmbeddingConfig {
    /// The paper's setting: positional encoding with 4 frequencies (72 dims).
    fn default() -> Self {
        EmbeddingConfig::Positional { frequencies: 4, form: PositionalForm::Paper }
    }
}

/// Degrees above this make a feature vector of more than 1.4 M entries per
/// rotation; nobody wants that as a network input, and it flags typos.
const MAX_WIGNER_DEGREE: usize = 64;

impl EmbeddingConfig {
    /// Builds the embedding. Construction never fails: use
    /// [`validate`](Self::validate) first to reject out-of-range values
    /// (e.g. from a user's configuration file) with a clear message.
    pub fn build(&self) -> Box<dyn RotationEmbedding> {
        match *self {
            EmbeddingConfig::Positional { frequencies, form } => Box::new(PositionalEncoding { frequencies, form }),
            EmbeddingConfig::Gaussian { features, sigma, seed } => {
                Box::new(GaussianFourierFeatures::new(features, sigma, seed))
            }
            EmbeddingConfig::WignerD { max_degree } => Box::new(WignerFeatures::new(max_degree)),
            EmbeddingConfig::Identity => Box::new(IdentityEmbedding),
        }
    }

    /// Number of features per rotation of the embedding [`build`](Self::build) makes.
    pub fn dim(&self) -> usize {
        match *self {
            EmbeddingConfig::Positional { frequencies, form } => PositionalEncoding { frequencies, form }.dim(),
            EmbeddingConfig::Gaussian { features, .. } => 2 * features,
            EmbeddingConfig::WignerD { max_degree } => so3_grid::wigner::wigner_total_len(max_degree),
            EmbeddingConfig::Identity => 9,
        }
    }

    /// Checks that the values make a usable embedding: at least one Gaussian
    /// feature with a finite σ > 0, at most 64 frequencies (2^64 overflows
    /// `f32` phases into noise) and a Wigner degree of at most 64.
    pub fn validate(&self) -> Result<(), EmbedError> {
        match *self {
            EmbeddingConfig::Positional { frequencies, .. } if frequencies > 64 => Err(EmbedError::InvalidConfig(
                format!("{frequencies} positional frequencies requested; at most 64 are meaningful in f32"),
            )),
            EmbeddingConfig::Gaussian { features: 0, .. } => {
                Err(EmbedError::InvalidConfig("Gaussian Fourier features need at least one feature".into()))
            }
            EmbeddingConfig::Gaussian { sigma, .. } if !(sigma.is_finite() && sigma > 0.0) => Err(
                EmbedError::InvalidConfig(format!("Gaussian Fourier features need a finite sigma > 0, got {sigma}")),
            ),
            EmbeddingConfig::WignerD { max_degree } if max_degree > MAX_WIGNER_DEGREE => {
                Err(EmbedError::InvalidConfig(format!(
                    "Wigner-D degree {max_degree} is above the supported maximum {MAX_WIGNER_DEGREE}"
                )))
            }
            _ => Ok(()),
        }
    }
}

fn check_buffer(rows: usize, dim: usize, actual: usize) -> Result<(), EmbedError> {
    let expected = rows * dim;
    if actual == expected {
        Ok(())
    } else {
        Err(EmbedError::BufferLength { rows, dim, expected, actual })
    }
}

/// Rotations per parallel task: large enough to amortise scheduling, small
/// enough that a training batch of 4096 queries still spreads over threads.
const CHUNK_ROWS: usize = 512;

/// The per-chunk work of an embedding. `rows` must be `#[inline(always)]` so
/// that it is compiled into [`rows_avx2`] with AVX2 enabled.
trait ChunkKernel: Sync {
    /// Features per rotation.
    fn width(&self) -> usize;
    /// Fills `out` (`rotations.len() × width()`, row-major).
    fn rows(&self, rotations: &[[f32; 9]], out: &mut [f32]);
}

/// [`ChunkKernel::rows`] compiled for AVX2 (8-wide instead of SSE2's 4-wide
/// vectors). Only AVX2, not FMA: fused multiply-adds round differently, and
/// features must not depend on the machine.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn rows_avx2<K: ChunkKernel>(kernel: &K, rotations: &[[f32; 9]], out: &mut [f32]) {
    kernel.rows(rotations, out)
}

/// Whether `HYPERPOSE_KERNELS=portable` asks for the portable build on any CPU (as
/// `hyperpose_kernels::simd` reads it; this crate stays free of that one), read once.
#[cfg(target_arch = "x86_64")]
fn portable_forced() -> bool {
    static FORCED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *FORCED.get_or_init(|| std::env::var("HYPERPOSE_KERNELS").is_ok_and(|v| v.trim().eq_ignore_ascii_case("portable")))
}

/// Runs the kernel over chunks of [`CHUNK_ROWS`] rotations in parallel, with
/// the AVX2 build when the CPU has it (unless `HYPERPOSE_KERNELS=portable`). Each row depends only on its rotation
/// and the same arithmetic runs on every path, so the result does not depend
/// on the number of threads (or on AVX2).
///
/// # Panics
/// If `out.len() != rotations.len() * kernel.width()`.
fn par_chunks<K: ChunkKernel>(kernel: &K, rotations: &[[f32; 9]], out: &mut [f32]) {
    let dim = kernel.width();
    if let Err(e) = check_buffer(rotations.len(), dim, out.len()) {
        panic!("{e}");
    }
    if dim == 0 {
        return;
    }
    #[cfg(target_arch = "x86_64")]
    let avx2 = std::arch::is_x86_feature_detected!("avx2") && !portable_forced();
    out.par_chunks_mut(CHUNK_ROWS * dim).zip(rotations.par_chunks(CHUNK_ROWS)).for_each(|(out_chunk, rot_chunk)| {
        #[cfg(target_arch = "x86_64")]
        if avx2 {
            // SAFETY: the CPU supports AVX2 (detected above); the kernel is
            // safe code.
            unsafe { rows_avx2(kernel, rot_chunk, out_chunk) };
            return;
        }
        kernel.rows(rot_chunk, out_chunk);
    });
}
