//! Rotation embeddings: the fixed Fourier features of `so3-fourier`, evaluated on the CPU
//! (queries are constants, so no gradient is needed), and the learnable SIREN sine layer,
//! evaluated with candle ops so that its weights train.

use candle_core::{Device, Result as CResult, Tensor};
use serde::{Deserialize, Serialize};
use so3_fourier::{
    ConcatEmbedding, GaussianFourierFeatures, PositionalEncoding, RotationEmbedding, SirenBias, SirenInit, SirenLayer,
    WignerFeatures,
};

use crate::error::{ModelError, Result};
use crate::params::{Init, ParamStore};
use hyperpose_kernels::klein::FeatureClass;

/// Which positional-encoding form.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PositionalFormConfig {
    /// The paper's `cos(π 2^{j/m} r), sin(π 2^{j/m} r)`.
    Paper,
    /// IPDF's `sin(2^k r), cos(2^k r)`.
    Ipdf,
}

/// The embedding of query rotations (configuration).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum EmbeddingConfig {
    /// Positional encoding with `frequencies` frequencies (18 per frequency).
    Positional {
        /// Number of frequencies m (paper 4 → 72 dims; IPDF SYMSOL I: 3).
        frequencies: usize,
        /// Paper or IPDF form.
        form: PositionalFormConfig,
    },
    /// Gaussian Fourier features `[cos 2πBr, sin 2πBr]`, B ~ N(0, σ²) of shape m×9.
    Gaussian {
        /// Rows of B (dims = 2m).
        features: usize,
        /// σ (paper's best: 2).
        sigma: f64,
        /// Seed of B.
        seed: u64,
    },
    /// A learnable first sine layer `sin(ω₀ (W r + b))` (SIREN).
    Siren {
        /// Output width.
        features: usize,
        /// ω₀ (30).
        omega_0: f32,
        /// Initial bias (paper's best: 1).
        bias: f32,
    },
    /// Real Wigner-D matrices of degrees 0..=L.
    Wigner {
        /// Largest degree L.
        max_degree: usize,
    },
    /// Fixed embeddings side by side (`so3_fourier::ConcatEmbedding`), each rotation's
    /// features in the order of `parts`: in TOML, `kind = "concat"` and one
    /// `[[model.embedding.parts]]` table per part. SIREN and nested concatenations are refused.
    Concat {
        /// The parts, at least one.
        parts: Vec<EmbeddingConfig>,
    },
}

impl Default for EmbeddingConfig {
    fn default() -> Self {
        EmbeddingConfig::Positional { frequencies: 4, form: PositionalFormConfig::Paper }
    }
}

impl EmbeddingConfig {
    /// Number of features per rotation.
    pub fn dim(&self) -> usize {
        match *self {
            EmbeddingConfig::Positional { frequencies, form } => positional(frequencies, form).dim(),
            EmbeddingConfig::Gaussian { features, .. } => 2 * features,
            EmbeddingConfig::Siren { features, .. } => features,
            EmbeddingConfig::Wigner { max_degree } => WignerFeatures::new(max_degree).dim(),
            EmbeddingConfig::Concat { ref parts } => parts.iter().map(EmbeddingConfig::dim).sum(),
        }
    }

    /// The `so3-fourier` description of a fixed embedding; `None` for SIREN (its weights are
    /// parameters) and for a concatenation.
    fn fixed(&self) -> Option<so3_fourier::EmbeddingConfig> {
        Some(match *self {
            EmbeddingConfig::Positional { frequencies, form } => so3_fourier::EmbeddingConfig::Positional {
                frequencies,
                form: match form {
                    PositionalFormConfig::Paper => so3_fourier::PositionalForm::Paper,
                    PositionalFormConfig::Ipdf => so3_fourier::PositionalForm::Ipdf,
                },
            },
            EmbeddingConfig::Gaussian { features, sigma, seed } => {
                so3_fourier::EmbeddingConfig::Gaussian { features, sigma, seed }
            }
            EmbeddingConfig::Wigner { max_degree } => so3_fourier::EmbeddingConfig::WignerD { max_degree },
            EmbeddingConfig::Siren { .. } | EmbeddingConfig::Concat { .. } => return None,
        })
    }

    /// Rejects values that cannot make an embedding.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if let Some(fixed) = self.fixed() {
            return fixed.validate().map_err(|e| e.to_string());
        }
        match *self {
            EmbeddingConfig::Siren { features, omega_0, .. }
                if features == 0 || !(omega_0.is_finite() && omega_0 > 0.0) =>
            {
                Err(format!("SIREN needs features > 0 and a finite omega_0 > 0 (got {features}, {omega_0})"))
            }
            EmbeddingConfig::Concat { ref parts } => {
                if parts.is_empty() {
                    return Err("a concat embedding needs at least one part".into());
                }
                for (i, part) in parts.iter().enumerate() {
                    // SIREN's weights are parameters, named once; a part is a fixed map.
                    let fixed = part.fixed().ok_or_else(|| {
                        format!("concat part {i}: only fixed embeddings can be parts (not siren or concat)")
                    })?;
                    fixed.validate().map_err(|e| format!("concat part {i}: {e}"))?;
                }
                Ok(())
            }
            _ => Ok(()),
        }
    }
}

fn positional(frequencies: usize, form: PositionalFormConfig) -> PositionalEncoding {
    match form {
        PositionalFormConfig::Paper => PositionalEncoding::paper(frequencies),
        PositionalFormConfig::Ipdf => PositionalEncoding::ipdf(frequencies),
    }
}

/// A built embedding.
pub enum Embedding {
    /// A constant embedding computed on the CPU.
    Fixed(Box<dyn RotationEmbedding>),
    /// A positional encoding (computed on the CPU; its frequencies kept for the fast path).
    Positional(PositionalEncoding),
    /// The learnable sine layer.
    Siren {
        /// `[m, 9]`.
        weight: Tensor,
        /// `[m]`.
        bias: Tensor,
        /// ω₀.
        omega_0: f32,
    },
}

impl std::fmt::Debug for Embedding {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Embedding::Fixed(e) => write!(f, "Embedding::Fixed(dim {})", e.dim()),
            Embedding::Positional(p) => write!(f, "Embedding::Positional({p:?})"),
            Embedding::Siren { omega_0, weight, .. } => {
                write!(f, "Embedding::Siren(ω₀ {omega_0}, {:?})", weight.dims())
            }
        }
    }
}

impl Embedding {
    /// Builds the embedding; SIREN creates `embedding.siren.weight` / `.bias` in `ps`.
    pub fn new(ps: &mut ParamStore, cfg: &EmbeddingConfig) -> Result<Self> {
        cfg.validate().map_err(ModelError::Invalid)?;
        Ok(match *cfg {
            EmbeddingConfig::Positional { frequencies, form } => Embedding::Positional(positional(frequencies, form)),
            EmbeddingConfig::Gaussian { features, sigma, seed } => {
                Embedding::Fixed(Box::new(GaussianFourierFeatures::new(features, sigma, seed)))
            }
            EmbeddingConfig::Wigner { max_degree } => Embedding::Fixed(Box::new(WignerFeatures::new(max_degree))),
            // Validated above: every part is fixed.
            EmbeddingConfig::Concat { ref parts } => Embedding::Fixed(Box::new(ConcatEmbedding::new(
                parts.iter().filter_map(EmbeddingConfig::fixed).map(|f| f.build()).collect(),
            ))),
            EmbeddingConfig::Siren { features, omega_0, bias } => {
                let init = SirenInit { omega_0, features, bias: SirenBias::Constant(bias) };
                let seed = ps.next_seed();
                let mut w = vec![0f32; features * 9];
                init.fill_weights(SirenLayer::First, 9, seed, &mut w)
                    .map_err(|e| ModelError::Invalid(e.to_string()))?;
                let weight = ps.create("embedding.siren.weight", &[features, 9], Init::Const(0.0), true)?;
                let b = ps.create("embedding.siren.bias", &[features], Init::Const(bias), true)?;
                if let Some(p) = ps.get("embedding.siren.weight") {
                    p.var.set(&Tensor::from_vec(w, (features, 9), ps.device())?.to_dtype(ps.dtype())?)?;
                }
                Embedding::Siren { weight, bias: b, omega_0 }
            }
        })
    }

    /// Number of features per rotation.
    pub fn dim(&self) -> usize {
        match self {
            Embedding::Fixed(e) => e.dim(),
            Embedding::Positional(p) => p.dim(),
            Embedding::Siren { bias, .. } => bias.dim(0).unwrap_or(0),
        }
    }

    /// Embeds row-major rotations into a tensor of shape `shape ++ [dim]` (with
    /// `shape.iter().product() == rotations.len()`).
    pub fn embed(&self, rotations: &[[f32; 9]], shape: &[usize], device: &Device) -> CResult<Tensor> {
        let mut dims = shape.to_vec();
        match self {
            Embedding::Fixed(e) => {
                dims.push(e.dim());
                let mut out = vec![0f32; rotations.len() * e.dim()];
                e.embed_into(rotations, &mut out);
                Tensor::from_vec(out, dims, device)
            }
            Embedding::Positional(p) => {
                dims.push(p.dim());
                let mut out = vec![0f32; rotations.len() * p.dim()];
                match self.cpu_snapshot()? {
                    CpuEmbedding::Positional { freqs, sin_first } => {
                        use rayon::prelude::*;
                        let d = p.dim();
                        out.par_chunks_mut(1024 * d)
                            .zip(rotations.par_chunks(1024))
                            .for_each(|(o, r)| positional_chunk(&freqs, sin_first, r, o));
                    }
                    _ => p.embed_into(rotations, &mut out),
                }
                Tensor::from_vec(out, dims, device)
            }
            Embedding::Siren { weight, bias, omega_0 } => {
                dims.push(9);
                let flat: Vec<f32> = rotations.iter().flatten().copied().collect();
                let r = Tensor::from_vec(flat, dims, device)?.to_dtype(weight.dtype())?;
                let pre = r.broadcast_matmul(&weight.t()?)?.broadcast_add(bias)?;
                (pre * *omega_0 as f64)?.sin()
            }
        }
    }

    /// How each feature changes when two rows of the rotation change sign (the Klein groups of
    /// [`hyperpose_kernels::klein`]). A positional encoding's cosines are even and its sines odd in
    /// their entry's row. Other fixed embeddings are probed ([`probed_klein_classes`]): real
    /// Wigner-D features, and concatenations of them with positional ones, have a sign per
    /// half-turn too (`D(hR) = D(h) D(R)`, `D(h)` diagonal with entries ±1 in the real basis).
    /// `None` for embeddings without that structure (Gaussian features, SIREN).
    pub fn klein_classes(&self) -> Option<Vec<FeatureClass>> {
        match self {
            Embedding::Positional(p) => {
                let sin_first = p.form == so3_fourier::PositionalForm::Ipdf;
                let block = |sin: bool| {
                    (0..9u8).map(move |entry| if sin { FeatureClass::OddInRow(entry / 3) } else { FeatureClass::Even })
                };
                Some((0..p.frequencies).flat_map(|_| block(sin_first).chain(block(!sin_first))).collect())
            }
            Embedding::Fixed(e) => probed_klein_classes(e.as_ref()),
            Embedding::Siren { .. } => None,
        }
    }

    /// A CPU snapshot for the fast density path (SIREN weights copied out once).
    pub(crate) fn cpu_snapshot(&self) -> CResult<CpuEmbedding<'_>> {
        Ok(match self {
            Embedding::Fixed(e) => CpuEmbedding::Fixed(e.as_ref()),
            Embedding::Positional(p) => {
                let freqs: Vec<f32> = p.frequency_values().iter().map(|&f| f as f32).collect();
                if p.frequencies > 0 && freqs.iter().all(|f| f.abs() <= FAST_PHASE_LIMIT) {
                    CpuEmbedding::Positional { freqs, sin_first: p.form == so3_fourier::PositionalForm::Ipdf }
                } else {
                    CpuEmbedding::Fixed(p)
                }
            }
            Embedding::Siren { weight, bias, omega_0 } => CpuEmbedding::Siren {
                weight: weight.to_dtype(candle_core::DType::F32)?.flatten_all()?.to_vec1()?,
                bias: bias.to_dtype(candle_core::DType::F32)?.to_vec1()?,
                omega_0: *omega_0,
            },
        })
    }
}

/// Rotations on which [`probed_klein_classes`] compares features: enough that no feature is
/// near zero on all of them by chance.
const KLEIN_PROBES: usize = 16;

/// The Klein class of each feature of `e`, read off its values on [`KLEIN_PROBES`] fixed
/// rotations `R` and on `h·R` for the three half-turns `h`: `None` unless every feature
/// is ± itself under each `h`, with signs that make one of the group's four characters.
/// A feature near zero on a probe says nothing there; one near zero on all of them counts as
/// even (the classes only have to reproduce the values).
pub fn probed_klein_classes(e: &dyn RotationEmbedding) -> Option<Vec<FeatureClass>> {
    use hyperpose_kernels::klein::{klein_turn, KLEIN};
    // Negating a row is exact in floating point, and the positional and Wigner-D features
    // follow it exactly (sines are odd, the recursion's products keep their signs); the
    // tolerance only bounds how far the Klein path may stray from the one-by-one values.
    const TOL: f32 = 1e-5;
    let rots: Vec<[f32; 9]> =
        so3_grid::uniform_rotations(0x4b4c_4549, KLEIN_PROBES).iter().map(so3_grid::to_row_major_f32).collect();
    let d = e.dim();
    let base = e.embed(&rots);
    // signs[i][k]: feature i's sign under KLEIN[k + 1]; 0 while no probe has decided it.
    let mut signs = vec![[0i8; 3]; d];
    for (k, h) in KLEIN[1..].iter().enumerate() {
        let turned: Vec<[f32; 9]> = rots.iter().map(|r| klein_turn(r, h)).collect();
        let got = e.embed(&turned);
        for (x, y) in base.chunks_exact(d).zip(got.chunks_exact(d)) {
            for (i, (&x, &y)) in x.iter().zip(y).enumerate() {
                let tol = TOL * (1.0 + x.abs());
                let s = match ((y - x).abs() <= tol, (y + x).abs() <= tol) {
                    (true, true) => continue,
                    (true, false) => 1,
                    (false, true) => -1,
                    (false, false) => return None,
                };
                match signs[i][k] {
                    0 => signs[i][k] = s,
                    prev if prev != s => return None,
                    _ => {}
                }
            }
        }
    }
    signs
        .iter()
        .map(|s| match s.map(|v| v >= 0) {
            [true, true, true] => Some(FeatureClass::Even),
            // Row r's sign: negated by the two half-turns whose diagonals hold −1 in row r.
            [true, false, false] => Some(FeatureClass::OddInRow(0)),
            [false, true, false] => Some(FeatureClass::OddInRow(1)),
            [false, false, true] => Some(FeatureClass::OddInRow(2)),
            _ => None,
        })
        .collect()
}

/// Largest phase for which [`sin_cos_fast`] is used (beyond it f32 phases are noise anyway).
const FAST_PHASE_LIMIT: f32 = 1024.0;

/// sin and cos of `x` (|x| ≤ [`FAST_PHASE_LIMIT`]) in f32, branch-free so that loops over it
/// vectorise: reduction by π/2 (in f64) to |y| ≤ π/4, Taylor polynomials
/// of degree 9 (sin) and 10 (cos) whose truncation error there is below 2e-9, and the
/// quadrant's swap and signs.
#[inline(always)]
pub fn sin_cos_fast(x: f32) -> (f32, f32) {
    // The reduction runs in f64: an f32 product q·(π/2) would lose 1 ulp of q·π/2, i.e.
    // 6e-5 at |x| = 1024, while f64 keeps it below 1e-12. Rounding to the nearest integer
    // uses the 1.5·2⁵² trick (no `floor` call, which baseline x86-64 cannot vectorise): after
    // the addition the low mantissa bits hold q in two's complement.
    const MAGIC: f64 = 6_755_399_441_055_744.0;
    let xd = x as f64;
    let t = xd * std::f64::consts::FRAC_2_PI + MAGIC;
    let q = t - MAGIC;
    let qi = t.to_bits() as i32;
    let y = (xd - q * std::f64::consts::FRAC_PI_2) as f32;
    let y2 = y * y;
    let s = y + y * y2 * (-1.0 / 6.0 + y2 * (1.0 / 120.0 + y2 * (-1.0 / 5040.0 + y2 * (1.0 / 362_880.0))));
    let c = 1.0 + y2 * (-0.5 + y2 * (1.0 / 24.0 + y2 * (-1.0 / 720.0 + y2 * (1.0 / 40_320.0 - y2 / 3_628_800.0))));
    let swap = qi & 1 != 0;
    let (ss, cc) = if swap { (c, s) } else { (s, c) };
    let sin_sign = ((qi & 2) as u32) << 30;
    let cos_sign = (((qi + 1) & 2) as u32) << 30;
    (f32::from_bits(ss.to_bits() ^ sin_sign), f32::from_bits(cc.to_bits() ^ cos_sign))
}

/// The embedding as plain CPU code.
pub(crate) enum CpuEmbedding<'a> {
    Fixed(&'a dyn RotationEmbedding),
    /// Positional encoding with [`sin_cos_fast`]: blocks of 18 per frequency, the first nine
    /// cos (paper) or sin (IPDF), then the other.
    Positional {
        freqs: Vec<f32>,
        sin_first: bool,
    },
    Siren {
        weight: Vec<f32>,
        bias: Vec<f32>,
        omega_0: f32,
    },
}

impl CpuEmbedding<'_> {
    pub(crate) fn dim(&self) -> usize {
        match self {
            CpuEmbedding::Fixed(e) => e.dim(),
            CpuEmbedding::Positional { freqs, .. } => 18 * freqs.len(),
            CpuEmbedding::Siren { bias, .. } => bias.len(),
        }
    }

    /// Single-threaded embedding of a chunk (the caller parallelises over chunks).
    pub(crate) fn embed_chunk(&self, rotations: &[[f32; 9]], out: &mut [f32]) {
        match self {
            CpuEmbedding::Fixed(e) => e.embed_into(rotations, out),
            CpuEmbedding::Positional { freqs, sin_first } => positional_chunk(freqs, *sin_first, rotations, out),
            CpuEmbedding::Siren { weight, bias, omega_0 } => {
                let m = bias.len();
                for (r, o) in rotations.iter().zip(out.chunks_exact_mut(m)) {
                    for k in 0..m {
                        let w = &weight[k * 9..k * 9 + 9];
                        let pre: f32 = (0..9).map(|i| w[i] * r[i]).sum::<f32>() + bias[k];
                        o[k] = (omega_0 * pre).sin();
                    }
                }
            }
        }
    }
}

/// Rows per inner block of [`positional_chunk`] (its sin/cos scratch stays in L1).
const POS_BLOCK: usize = 64;

hyperpose_kernels::simd_versions! {
    /// Fast positional encoding of a chunk: the phases of a block of rows are one flat array, so
    /// the sin/cos loop vectorises; results are then scattered into the `[cos ×9, sin ×9]`
    /// (or `[sin, cos]`) layout.
    fn positional_chunk(freqs: &[f32], sin_first: bool, rotations: &[[f32; 9]], out: &mut [f32])
        = positional_chunk_generic for ["avx2,fma" if hyperpose_kernels::simd::avx2_fma]
}

#[inline(always)]
fn positional_chunk_generic(freqs: &[f32], sin_first: bool, rotations: &[[f32; 9]], out: &mut [f32]) {
    let d = 18 * freqs.len();
    let mut sin = [0f32; POS_BLOCK * 9];
    let mut cos = [0f32; POS_BLOCK * 9];
    for (rows, o) in rotations.chunks(POS_BLOCK).zip(out.chunks_mut(POS_BLOCK * d)) {
        let flat = rows.as_flattened();
        let n = flat.len();
        for (j, &f) in freqs.iter().enumerate() {
            for ((x, s), c) in flat.iter().zip(&mut sin[..n]).zip(&mut cos[..n]) {
                (*s, *c) = sin_cos_fast(f * x);
            }
            let (a, b) = if sin_first { (&sin, &cos) } else { (&cos, &sin) };
            for (r, row) in o.chunks_exact_mut(d).enumerate() {
                row[18 * j..18 * j + 9].copy_from_slice(&a[9 * r..9 * r + 9]);
                row[18 * j + 9..18 * j + 18].copy_from_slice(&b[9 * r..9 * r + 9]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_sin_cos_matches_libm() {
        let mut worst = 0f64;
        let n = 200_000;
        for k in 0..=n {
            let x = -FAST_PHASE_LIMIT + 2.0 * FAST_PHASE_LIMIT * k as f32 / n as f32;
            let (s, c) = sin_cos_fast(x);
            let (ws, wc) = (x as f64).sin_cos();
            worst = worst.max((s as f64 - ws).abs()).max((c as f64 - wc).abs());
        }
        for &x in &[0.0f32, 1e-7, -1e-7, std::f32::consts::FRAC_PI_4, 3.0, -3.0, 5.3, -5.3] {
            let (s, c) = sin_cos_fast(x);
            worst = worst.max((s as f64 - (x as f64).sin()).abs()).max((c as f64 - (x as f64).cos()).abs());
        }
        assert!(worst < 1e-6, "worst error {worst}");
    }

    #[test]
    fn fast_positional_path_matches_so3_fourier() {
        let rots: Vec<[f32; 9]> = so3_grid::uniform_rotations(4, 300).iter().map(so3_grid::to_row_major_f32).collect();
        for p in [PositionalEncoding::paper(4), PositionalEncoding::ipdf(3), PositionalEncoding::ipdf(8)] {
            let e = Embedding::Positional(p);
            let snap = e.cpu_snapshot().unwrap();
            assert!(matches!(snap, CpuEmbedding::Positional { .. }));
            let mut fast = vec![0f32; 300 * p.dim()];
            snap.embed_chunk(&rots, &mut fast);
            let want = p.embed(&rots);
            let worst = fast.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            assert!(worst < 2e-6, "{p:?}: worst difference {worst}");
        }
    }

    #[test]
    fn klein_classes_say_how_features_change_when_rows_change_sign() {
        use hyperpose_kernels::klein::{klein_turn, KLEIN};
        let rots: Vec<[f32; 9]> = so3_grid::uniform_rotations(9, 50).iter().map(so3_grid::to_row_major_f32).collect();
        let concat = || {
            let parts: Vec<Box<dyn RotationEmbedding>> =
                vec![Box::new(PositionalEncoding::paper(2)), Box::new(WignerFeatures::new(2))];
            Embedding::Fixed(Box::new(ConcatEmbedding::new(parts)))
        };
        let embeddings = [
            Embedding::Positional(PositionalEncoding::paper(4)),
            Embedding::Positional(PositionalEncoding::ipdf(3)),
            Embedding::Fixed(Box::new(WignerFeatures::new(3))),
            concat(),
        ];
        for e in &embeddings {
            let classes = e.klein_classes().unwrap();
            assert_eq!(classes.len(), e.dim());
            // Every character of the group occurs (a wrong probe would tend to call all even).
            for c in
                [FeatureClass::Even, FeatureClass::OddInRow(0), FeatureClass::OddInRow(1), FeatureClass::OddInRow(2)]
            {
                assert!(classes.contains(&c), "{c:?} missing");
            }
            let base = e.embed(&rots, &[rots.len()], &Device::Cpu).unwrap().to_vec2::<f32>().unwrap();
            for signs in KLEIN {
                let flipped: Vec<[f32; 9]> = rots.iter().map(|r| klein_turn(r, &signs)).collect();
                let got = e.embed(&flipped, &[rots.len()], &Device::Cpu).unwrap().to_vec2::<f32>().unwrap();
                for (b, g) in base.iter().zip(&got) {
                    for ((x, y), c) in b.iter().zip(g).zip(&classes) {
                        let s = match c {
                            FeatureClass::Even => 1.0,
                            FeatureClass::OddInRow(r) => signs[*r as usize] as f32,
                        };
                        assert!((y - s * x).abs() < 2e-5, "{c:?}: {y} against {s}·{x}");
                    }
                }
            }
        }
        // The probe agrees with the positional encoding's classes worked out by hand.
        for p in [PositionalEncoding::paper(4), PositionalEncoding::ipdf(3)] {
            let by_hand = Embedding::Positional(p).klein_classes().unwrap();
            assert_eq!(probed_klein_classes(&p).unwrap(), by_hand);
            assert_eq!(by_hand.iter().filter(|c| **c == FeatureClass::Even).count(), p.dim() / 2);
        }
        let gaussian = Embedding::Fixed(Box::new(GaussianFourierFeatures::new(8, 1.0, 0)));
        assert!(gaussian.klein_classes().is_none());
    }
}
