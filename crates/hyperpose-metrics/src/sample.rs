//! Rotations drawn from a predicted density, and the coarse-to-fine density that reaches fine
//! grid levels by scoring only the cells that hold the mass.
//!
//! A grid density is piecewise constant: each cell of the grid (its pixel, half a tilt step
//! either side of its tilt, `so3_grid::cells`) holds the probability the softmax gives it, spread
//! evenly over the cell. [`sample_grid`] draws a cell by its mass and then a uniform (Haar) point
//! inside it, so samples are continuous rotations, not grid points.
//!
//! [`coarse_to_fine`] (SpyroPose's scheme, on IPDF's nested grid) scores every cell of a coarse
//! level, keeps the cells that hold the most mass, scores their eight children on the next level,
//! and repeats down to a fine level, up to 7 (151 M cells, which no full grid reaches here). The
//! cells that were not expanded stay in the density at their own level, so it is still a
//! normalised density over all of SO(3) ([`SparseDensity`]). It is exact where every cell holding
//! mass was expanded; a mode narrower than a coarse cell whose coarse score is low is missed.
//!
//! ```
//! use hyperpose_metrics::{coarse_to_fine, sample_grid, CoarseToFine, DensityModel, GridDensity};
//! use rand::SeedableRng;
//! use so3_grid::{geodesic_distance, HopfGrid, Rotation3};
//!
//! /// A sharp density about one rotation, standing in for a trained model.
//! struct Peak(Rotation3<f64>);
//! impl DensityModel for Peak {
//!     type Input = ();
//!     type Error = std::convert::Infallible;
//!     fn logits(&self, _: &(), rotations: &[[f32; 9]]) -> Result<Vec<f32>, Self::Error> {
//!         Ok(rotations
//!             .iter()
//!             .map(|r| {
//!                 let m = so3_grid::Matrix3::from_row_slice(&r.map(f64::from));
//!                 let d = geodesic_distance(&Rotation3::from_matrix_unchecked(m), &self.0);
//!                 (-(d / 0.05).powi(2)) as f32
//!             })
//!             .collect())
//!     }
//! }
//! let truth = so3_grid::uniform_rotations(3, 1)[0];
//! let model = Peak(truth);
//! let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
//!
//! // From the whole level-3 grid: samples near the peak.
//! let grid = HopfGrid::new(3)?;
//! let rows = grid.rotations_row_major_f32();
//! let density = GridDensity::from_logits(model.logits(&(), &rows)?)?;
//! let samples = sample_grid(&grid, &density, 100, &mut rng)?;
//! assert!(samples.iter().all(|r| geodesic_distance(r, &truth).to_degrees() < 30.0));
//!
//! // Coarse to fine, down to level 6 (18.9 M cells): all 4 608 cells of level 2, then the
//! // eight children of the 256 best cells of each level, 12 800 rotations in all.
//! let sparse = coarse_to_fine(&model, &(), &CoarseToFine { level: 6, ..CoarseToFine::default() })?;
//! assert_eq!(sparse.evaluations(), 4608 + 4 * 8 * 256);
//! let mode = &sparse.top_modes(1, 0.5)?[0];
//! assert!(geodesic_distance(&mode.rotation, &truth).to_degrees() < 2.0);
//! let samples = sparse.sample(100, &mut rng);
//! assert!(samples.iter().all(|r| geodesic_distance(r, &truth).to_degrees() < 15.0));
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use nalgebra::Rotation3;
use rand::distr::weighted::WeightedIndex;
use rand::distr::Distribution;
use rand::Rng;
use so3_grid::{cell_children, cells_at_level, HopfGrid, TiltCell};
use std::f64::consts::PI;

use crate::density::GridDensity;
use crate::driver::{DensityModel, EvalError};
use crate::error::MetricsError;
use crate::modes::Mode;

/// `n` rotations drawn from `density` over `grid`: a cell by its probability, then a uniform
/// rotation inside the cell ([`HopfGrid::sample_in_cell`]).
///
/// Errors if the density's length is not the grid's.
pub fn sample_grid<R: Rng + ?Sized>(
    grid: &HopfGrid,
    density: &GridDensity,
    n: usize,
    rng: &mut R,
) -> Result<Vec<Rotation3<f64>>, MetricsError> {
    if grid.len() != density.len() {
        return Err(MetricsError::LengthMismatch { what: "density vs grid", expected: grid.len(), got: density.len() });
    }
    let cells = WeightedIndex::new(density.probabilities()).map_err(|e| MetricsError::InvalidParameter {
        name: "density",
        reason: format!("its cell probabilities cannot be sampled: {e}"),
    })?;
    Ok((0..n).map(|_| grid.sample_in_cell(cells.sample(rng), rng)).collect())
}

/// How [`coarse_to_fine`] descends.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CoarseToFine {
    /// The level scored in full (2: 4 608 cells, IPDF's training grid).
    pub start_level: u32,
    /// The finest level (up to 7: cells 1.4° apart in tilt).
    pub level: u32,
    /// At most this many cells of each level are expanded into their eight children.
    pub keep: usize,
    /// Expansion of a level stops once the expanded cells hold this fraction of its mass
    /// (1.0: always `keep` cells).
    pub mass: f64,
}

impl Default for CoarseToFine {
    /// From level 2 down to level 6, 256 cells expanded per level, whatever their mass.
    fn default() -> Self {
        CoarseToFine { start_level: 2, level: 6, keep: 256, mass: 1.0 }
    }
}

/// The finest level [`coarse_to_fine`] goes to.
pub const MAX_FINE_LEVEL: u32 = 7;

/// One cell of a [`SparseDensity`]: its level, its index on that level's grid and its logit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cell {
    /// The level of the grid the cell belongs to.
    pub level: u32,
    /// The cell's index on that level's grid (`tilt·12·4^level + pixel`).
    pub index: usize,
    /// The model's logit at the cell's centre.
    pub logit: f32,
}

/// A density over SO(3) as the cells [`coarse_to_fine`] ended with: the expanded cells' children
/// down to the fine level, the rest at the level where they stopped. The cells partition SO(3).
///
/// The hierarchy is centred on the fine level's grid: a fine cell's centre is the fine grid's
/// rotation (the same rotation, index and logit as the full grid's), and a coarse cell's tilts
/// run from half a fine tilt step before its first fine tilt.
#[derive(Debug, Clone)]
pub struct SparseDensity {
    level: u32,
    cells: Vec<Cell>,
    /// `ln Σ exp(logit)·volume` over the cells.
    log_normalizer: f64,
    evaluations: usize,
}

impl SparseDensity {
    /// The fine level.
    pub fn level(&self) -> u32 {
        self.level
    }

    /// The cells, coarse and fine, in no particular order.
    pub fn cells(&self) -> &[Cell] {
        &self.cells
    }

    /// How many rotations the model scored.
    pub fn evaluations(&self) -> usize {
        self.evaluations
    }

    /// Log density (SO(3) of volume π²) of `cell`.
    pub fn log_density(&self, cell: &Cell) -> f64 {
        f64::from(cell.logit) - self.log_normalizer
    }

    /// Log density of any logit of the same model and input.
    pub fn log_density_of_logit(&self, logit: f64) -> f64 {
        logit - self.log_normalizer
    }

    /// The probability mass of `cell`.
    pub fn mass(&self, cell: &Cell) -> f64 {
        (self.log_density(cell) + cell_volume(cell.level).ln()).exp()
    }

    /// The rotation at the centre of `cell`, where its logit was taken.
    pub fn rotation(&self, cell: &Cell) -> Rotation3<f64> {
        centre(cell.level, cell.index, self.level)
    }

    /// Differential entropy in nats, of the piecewise-constant density.
    pub fn entropy(&self) -> f64 {
        -self.cells.iter().map(|c| self.mass(c) * self.log_density(c)).sum::<f64>()
    }

    /// The fine level's cells with their log densities, by fine-grid index.
    pub fn fine_cells(&self) -> Vec<(usize, f64)> {
        let mut out: Vec<_> =
            self.cells.iter().filter(|c| c.level == self.level).map(|c| (c.index, self.log_density(c))).collect();
        out.sort_unstable_by_key(|&(i, _)| i);
        out
    }

    /// The `k` cells of highest density pairwise more than `min_separation` radians apart
    /// (greedy non-maximum suppression), as [`crate::top_modes`] does on a full grid; a mode's
    /// `index` is on its cell's level's grid.
    pub fn top_modes(&self, k: usize, min_separation: f64) -> Result<Vec<Mode>, MetricsError> {
        if !(min_separation.is_finite() && min_separation >= 0.0) {
            return Err(MetricsError::InvalidParameter {
                name: "min_separation",
                reason: format!("{min_separation} is not a non-negative angle"),
            });
        }
        let mut order: Vec<&Cell> = self.cells.iter().collect();
        order.sort_by(|a, b| b.logit.total_cmp(&a.logit));
        let mut modes: Vec<Mode> = Vec::with_capacity(k);
        for c in order {
            if modes.len() == k {
                break;
            }
            let r = self.rotation(c);
            if modes.iter().all(|m| so3_grid::geodesic_distance(&m.rotation, &r) > min_separation) {
                modes.push(Mode {
                    index: c.index,
                    rotation: r,
                    log_density: self.log_density(c),
                    probability: self.mass(c),
                });
            }
        }
        Ok(modes)
    }

    /// `n` rotations drawn from the density: a cell by its mass, then a uniform rotation inside
    /// it.
    pub fn sample<R: Rng + ?Sized>(&self, n: usize, rng: &mut R) -> Vec<Rotation3<f64>> {
        let weights: Vec<f64> = self.cells.iter().map(|c| self.mass(c)).collect();
        // The masses are finite and positive for finite logits (checked when built).
        let pick = WeightedIndex::new(weights).expect("finite positive masses");
        (0..n)
            .map(|_| {
                let c = self.cells[pick.sample(rng)];
                let (pixel, tilts) = cell_geometry(c.level, c.index, self.level);
                let u = [rng.random::<f64>(), rng.random::<f64>(), rng.random::<f64>()];
                so3_grid::rotation_in_cell(1 << c.level, pixel as u64, tilts, u)
            })
            .collect()
    }
}

/// Volume of one cell at `level`: `π² / (72·8^level)`.
fn cell_volume(level: u32) -> f64 {
    PI * PI / cells_at_level(level) as f64
}

/// Pixel and tilts of cell `index` at `level` in the hierarchy centred on `fine`'s grid.
fn cell_geometry(level: u32, index: usize, fine: u32) -> (usize, TiltCell) {
    let npix = 12usize << (2 * level);
    let (t, p) = (index / npix, index % npix);
    let step = 2.0 * PI / (6usize << level) as f64;
    let fine_step = 2.0 * PI / (6usize << fine) as f64;
    (p, TiltCell { start: t as f64 * step - 0.5 * fine_step, width: step })
}

/// The centre of cell `index` at `level` (its pixel centre, the middle of its tilts).
fn centre(level: u32, index: usize, fine: u32) -> Rotation3<f64> {
    let (p, tilts) = cell_geometry(level, index, fine);
    let (z, phi) = so3_grid::healpix::pix2zphi_ring(1 << level, p as u64);
    so3_grid::hopf_rotation(z, phi, tilts.start + 0.5 * tilts.width)
}

/// The density of `input` under `model` from `opts.start_level` down to `opts.level`,
/// expanding the most probable cells of each level ([`CoarseToFine`]).
///
/// Errors on levels out of order or above [`MAX_FINE_LEVEL`], `keep == 0`, a mass fraction
/// outside `(0, 1]`, a model error or a non-finite logit.
pub fn coarse_to_fine<M: DensityModel>(
    model: &M,
    input: &M::Input,
    opts: &CoarseToFine,
) -> Result<SparseDensity, EvalError<M::Error>> {
    let invalid = |name, reason: String| EvalError::Metrics(MetricsError::InvalidParameter { name, reason });
    if opts.start_level > opts.level || opts.level > MAX_FINE_LEVEL {
        return Err(invalid(
            "level",
            format!(
                "coarse to fine goes from a start level to a finer level of at most {MAX_FINE_LEVEL}, got {} to {}",
                opts.start_level, opts.level
            ),
        ));
    }
    if opts.keep == 0 {
        return Err(invalid("keep", "at least one cell per level must be expanded".into()));
    }
    if !(opts.mass > 0.0 && opts.mass <= 1.0) {
        return Err(invalid("mass", format!("{} is not a fraction in (0, 1]", opts.mass)));
    }
    let fine = opts.level;
    let score = |level: u32, indices: &[usize]| -> Result<Vec<f32>, EvalError<M::Error>> {
        let rows: Vec<[f32; 9]> =
            indices.iter().map(|&i| so3_grid::to_row_major_f32(&centre(level, i, fine))).collect();
        let logits = model.logits(input, &rows).map_err(EvalError::Model)?;
        if logits.len() != indices.len() {
            return Err(EvalError::Metrics(MetricsError::LengthMismatch {
                what: "model logits vs rotations",
                expected: indices.len(),
                got: logits.len(),
            }));
        }
        crate::error::check_finite("logits", &logits).map_err(EvalError::Metrics)?;
        Ok(logits)
    };
    let mut level = opts.start_level;
    let mut frontier: Vec<usize> = (0..cells_at_level(level)).collect();
    let mut logits = score(level, &frontier)?;
    let mut evaluations = frontier.len();
    let mut cells = Vec::new();
    while level < fine {
        // Within a level the cells have equal volumes: mass follows the logit.
        let mut order: Vec<usize> = (0..frontier.len()).collect();
        order.sort_by(|&a, &b| logits[b].total_cmp(&logits[a]));
        let top = logits[order[0]] as f64;
        let total: f64 = logits.iter().map(|&l| (l as f64 - top).exp()).sum();
        let mut covered = 0.0;
        let mut expand = Vec::new();
        for &j in &order {
            if expand.len() == 8 * opts.keep || (opts.mass < 1.0 && covered >= opts.mass * total) {
                cells.push(Cell { level, index: frontier[j], logit: logits[j] });
                continue;
            }
            covered += (logits[j] as f64 - top).exp();
            expand.extend(cell_children(level, frontier[j]));
        }
        level += 1;
        logits = score(level, &expand)?;
        evaluations += expand.len();
        frontier = expand;
    }
    cells.extend(frontier.iter().zip(&logits).map(|(&index, &logit)| Cell { level, index, logit }));
    let top = cells.iter().map(|c| f64::from(c.logit)).fold(f64::NEG_INFINITY, f64::max);
    let sum: f64 = cells.iter().map(|c| (f64::from(c.logit) - top).exp() * cell_volume(c.level)).sum();
    Ok(SparseDensity { level: fine, cells, log_normalizer: top + sum.ln(), evaluations })
}
