//! Spread: the expected geodesic distance to the closest annotation.

use crate::annotations::AnnotationSet;
use crate::density::{GridDensity, CHUNK};
use crate::error::MetricsError;
use nalgebra::Rotation3;
use rayon::prelude::*;
use so3_grid::HopfGrid;

/// Anything that yields rotations by index: a [`HopfGrid`] (computed on the fly, no
/// memory) or a slice of rotations.
pub trait RotationSource: Sync {
    /// Number of rotations.
    fn count(&self) -> usize;
    /// Rotation `i` (`i < count()`).
    fn rotation_at(&self, i: usize) -> Rotation3<f64>;
}

impl RotationSource for HopfGrid {
    fn count(&self) -> usize {
        self.len()
    }
    fn rotation_at(&self, i: usize) -> Rotation3<f64> {
        self.rotation(i)
    }
}

impl RotationSource for [Rotation3<f64>] {
    fn count(&self) -> usize {
        self.len()
    }
    fn rotation_at(&self, i: usize) -> Rotation3<f64> {
        self[i]
    }
}

impl RotationSource for Vec<Rotation3<f64>> {
    fn count(&self) -> usize {
        self.len()
    }
    fn rotation_at(&self, i: usize) -> Rotation3<f64> {
        self[i]
    }
}

/// Default absolute tolerance of [`spread`]: 1e-6 degrees (in radians).
pub const SPREAD_TOLERANCE: f64 = 1e-6 * std::f64::consts::PI / 180.0;

/// Spread in radians: `Σᵢ Pᵢ · min_k d(Rᵢ, A_k)` over the grid, `P` the cell probabilities,
/// to within [`SPREAD_TOLERANCE`] (1e-6°): [`spread_with_tolerance`].
pub fn spread<G: RotationSource + ?Sized>(
    grid: &G,
    density: &GridDensity,
    annotations: &AnnotationSet,
) -> Result<f64, MetricsError> {
    spread_with_tolerance(grid, density, annotations, SPREAD_TOLERANCE)
}

/// Binary orders of magnitude of cell probabilities told apart by the pruning (2^-1100 is
/// below the smallest f64).
const PROBABILITY_OCTAVES: usize = 1100;

/// Spread in radians, `Σᵢ Pᵢ · min_k d(Rᵢ, A_k)`, leaving out cells whose total
/// probability times π — the largest possible distance — is at most `tolerance` (radians):
/// the result is in `[exact − tolerance, exact]`. A peaked density then costs only its few
/// likely cells; a flat one visits every cell. `tolerance = 0` skips only cells whose
/// probability underflows to exactly 0.
///
/// The cells to leave out are found without sorting: cell `i` falls in octave
/// `b = ⌊(lse − logitᵢ)/ln 2⌋`, so `Pᵢ ≤ 2^-b`; whole octaves are dropped from the least
/// likely end while `Σ_b count_b · 2^-b · π ≤ tolerance` (a bound on the dropped mass, so the
/// bound is exact). The minimum over the annotations is the exact discrete minimum of
/// [`AnnotationSet::min_distance`]. Runs in parallel over the grid; partial sums are added
/// in a fixed order, so the result does not depend on the number of threads.
pub fn spread_with_tolerance<G: RotationSource + ?Sized>(
    grid: &G,
    density: &GridDensity,
    annotations: &AnnotationSet,
    tolerance: f64,
) -> Result<f64, MetricsError> {
    if grid.count() != density.len() {
        return Err(MetricsError::LengthMismatch {
            what: "density vs grid",
            expected: grid.count(),
            got: density.len(),
        });
    }
    if !(tolerance.is_finite() && tolerance >= 0.0) {
        return Err(MetricsError::InvalidParameter {
            name: "tolerance",
            reason: format!("must be a finite number ≥ 0, got {tolerance}"),
        });
    }
    let lse = density.log_sum_exp();
    let logits = density.logits();
    let octave = |l: f32| (((lse - l as f64) / std::f64::consts::LN_2).max(0.0) as usize).min(PROBABILITY_OCTAVES);
    // Smallest octave that is kept: every octave ≥ `cut` is dropped.
    let cut = if tolerance > 0.0 {
        let counts = logits
            .par_chunks(CHUNK)
            .map(|c| {
                let mut h = vec![0u32; PROBABILITY_OCTAVES + 1];
                c.iter().for_each(|&l| h[octave(l)] += 1);
                h
            })
            .reduce(
                || vec![0u32; PROBABILITY_OCTAVES + 1],
                |mut a, b| {
                    a.iter_mut().zip(&b).for_each(|(x, y)| *x += y);
                    a
                },
            );
        let budget = tolerance / std::f64::consts::PI;
        let mut dropped = 0.0;
        let mut cut = PROBABILITY_OCTAVES + 1;
        for b in (0..=PROBABILITY_OCTAVES).rev() {
            dropped += counts[b] as f64 * (-(b as f64)).exp2();
            if dropped > budget {
                break;
            }
            cut = b;
        }
        cut
    } else {
        PROBABILITY_OCTAVES + 1
    };
    let partial: Vec<f64> = logits
        .par_chunks(CHUNK)
        .enumerate()
        .map(|(ci, chunk)| {
            let mut sum = 0.0;
            for (j, &l) in chunk.iter().enumerate() {
                if octave(l) >= cut {
                    continue;
                }
                let p = (l as f64 - lse).exp();
                if p == 0.0 {
                    continue;
                }
                sum += p * annotations.min_distance(&grid.rotation_at(ci * CHUNK + j));
            }
            sum
        })
        .collect();
    Ok(partial.iter().sum())
}

/// [`spread`] in degrees, as tables report it.
pub fn spread_deg<G: RotationSource + ?Sized>(
    grid: &G,
    density: &GridDensity,
    annotations: &AnnotationSet,
) -> Result<f64, MetricsError> {
    spread(grid, density, annotations).map(f64::to_degrees)
}
