//! The cells of the Hopf grid: the region of SO(3) each grid rotation stands for, a uniform
//! point inside one, the cell that holds a rotation, and the nested hierarchy across levels.
//!
//! A rotation of the grid is `B(v)·Rx(t)`: its first column `v` a HEALPix pixel centre, `t` a
//! tilt (reference §2). Its cell is the set of `B(v′)·Rx(t′)` with `v′` in the same HEALPix
//! pixel and `t′` within half a tilt step of `t`. HEALPix pixels have equal areas and the map
//! `(v, t) ↦ B(v)·Rx(t)` takes area × angle to the Haar measure (the Hopf fibration), so the
//! cells have equal volumes, `π²/N`, and a point uniform in a pixel with a uniform tilt is a
//! uniform rotation of the cell. Near the poles of the HEALPix sphere the cells are long and
//! thin (the tilt and the pixel's azimuth turn about nearly the same axis there), so a cell's
//! points are not all close to its grid rotation; they are its share of the volume.
//!
//! Across levels the cells nest as HEALPix's NESTED scheme does (a pixel's four children) and
//! as tilt intervals `[kΔ, (k+1)Δ)` do (tilt `k`'s children `2k` and `2k+1`):
//! [`HopfGrid::children`] lists a cell's eight children on the next level's grid. These nested
//! cells start at their grid tilt instead of centring on it; [`TiltCell`] says where a cell's
//! tilts begin so that a coarse-to-fine search (hyperpose-metrics) can centre the hierarchy on
//! the finest level's grid.
//!
//! ```
//! use rand::SeedableRng;
//! use so3_grid::{geodesic_distance, HopfGrid};
//!
//! let grid = HopfGrid::new(2)?;
//! let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
//! let r = grid.sample_in_cell(1234, &mut rng);
//! // The sample lies in the cell it was drawn from, as the grid rotation does.
//! assert_eq!(grid.cell_of(&r), 1234);
//! assert_eq!(grid.cell_of(&grid.rotation(1234)), 1234);
//! assert!(geodesic_distance(&r, &grid.rotation(1234)) > 0.0);
//! // The eight children at level 3 of a level-2 cell.
//! let children = grid.children(1234);
//! let fine = HopfGrid::new(3)?;
//! assert!(children.iter().all(|&c| c < fine.len()));
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::f64::consts::PI;

use nalgebra::{Matrix3, Rotation3};
use rand::Rng;

use crate::grid::HopfGrid;

/// The rotation `B(v)·Rx(t)` of the grid's parametrisation for any point `v` of the sphere
/// (`z = cos θ` and azimuth `φ` of HEALPix) and any tilt `t` in radians: what
/// [`HopfGrid::rotation`] computes for the pixel centres and grid tilts.
pub fn hopf_rotation(z: f64, phi: f64, tilt: f64) -> Rotation3<f64> {
    let z = z.clamp(-1.0, 1.0);
    let st = ((1.0 - z) * (1.0 + z)).max(0.0).sqrt();
    Rotation3::from_matrix_unchecked(Matrix3::from_row_slice(&hopf_row_major(z, st, phi.cos(), phi.sin(), tilt)))
}

/// Row-major `B(v)·Rx(t)` from `cos θ`, `sin θ`, `cos φ`, `sin φ` and the tilt.
fn hopf_row_major(ct: f64, st: f64, cp: f64, sp: f64, tilt: f64) -> [f64; 9] {
    let b = crate::grid::base_columns(&[ct, st, cp, sp]);
    let (s, c) = tilt.sin_cos();
    let c1 = [c * b[1][0] + s * b[2][0], c * b[1][1] + s * b[2][1], c * b[1][2] + s * b[2][2]];
    let c2 = [-s * b[1][0] + c * b[2][0], -s * b[1][1] + c * b[2][1], -s * b[1][2] + c * b[2][2]];
    [b[0][0], c1[0], c2[0], b[0][1], c1[1], c2[1], b[0][2], c1[2], c2[2]]
}

/// `(z, φ, t)` of a rotation in the grid's parametrisation: its first column's HEALPix `z` and
/// azimuth `φ ∈ [0, 2π)`, and its tilt `t ∈ [0, 2π)` about that column from `B(v)`.
pub fn hopf_coordinates(r: &Rotation3<f64>) -> (f64, f64, f64) {
    let m = r.matrix();
    // The first column is (z, x, y) of HEALPix (reference §2).
    let (z, x, y) = (m[(0, 0)].clamp(-1.0, 1.0), m[(1, 0)], m[(2, 0)]);
    let phi = y.atan2(x).rem_euclid(2.0 * PI);
    let st = ((1.0 - z) * (1.0 + z)).max(0.0).sqrt();
    let b = crate::grid::base_columns(&[z, st, phi.cos(), phi.sin()]);
    // Rx(t) = Bᵀ R: cos t = b1·r1, sin t = b2·r1 (r1 the second column).
    let r1 = [m[(0, 1)], m[(1, 1)], m[(2, 1)]];
    let dot = |u: &[f64; 3]| u[0] * r1[0] + u[1] * r1[1] + u[2] * r1[2];
    let t = dot(&b[2]).atan2(dot(&b[1])).rem_euclid(2.0 * PI);
    (z, phi, t)
}

/// Where a cell's tilts lie: `[start, start + width)` in radians.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TiltCell {
    /// The first tilt of the cell.
    pub start: f64,
    /// The cell's width in tilt (`2π` over the level's number of tilts).
    pub width: f64,
}

/// A rotation uniform over the cell of HEALPix pixel `pixel` (RING index at `nside`, a power of
/// two) with tilts in `tilts`, from three uniforms in `[0, 1)`.
///
/// # Panics
/// If `nside` is not a power of two up to 2²⁹ or `pixel >= 12·nside²`.
pub fn rotation_in_cell(nside: u64, pixel: u64, tilts: TiltCell, u: [f64; 3]) -> Rotation3<f64> {
    assert!(nside.is_power_of_two() && nside <= 1 << 29, "nside {nside} is not a power of two up to 2^29");
    assert!(pixel < crate::healpix::npix(nside), "pixel {pixel} is out of range for nside {nside}");
    let depth = nside.trailing_zeros() as u8;
    let layer = cdshealpix::nested::get(depth);
    // The HEALPix projection is equal-area and linear inside a cell, so uniform (dx, dy) in
    // the projected square is uniform over the pixel's area.
    let (lon, lat) = layer.sph_coo(layer.from_ring(pixel), u[0], u[1]);
    let (sl, cl) = lat.sin_cos();
    let (sp, cp) = lon.sin_cos();
    let m = hopf_row_major(sl, cl.abs(), cp, sp, tilts.start + tilts.width * u[2]);
    Rotation3::from_matrix_unchecked(Matrix3::from_row_slice(&m))
}

impl HopfGrid {
    /// The angle between neighbouring tilts, `2π / num_tilts()`.
    pub fn tilt_step(&self) -> f64 {
        2.0 * PI / self.num_tilts() as f64
    }

    /// The tilts of grid rotation `index`'s cell: half a step either side of its tilt.
    pub fn tilt_cell(&self, index: usize) -> TiltCell {
        let (t, _) = self.split_index(index);
        let step = self.tilt_step();
        TiltCell { start: (t as f64 - 0.5) * step, width: step }
    }

    /// The index of the cell that holds `r`: the HEALPix pixel of its first column and the
    /// nearest grid tilt. Grid rotations are in their own cells; rotations drawn by
    /// [`HopfGrid::sample_in_cell`] are in the cell they were drawn from.
    pub fn cell_of(&self, r: &Rotation3<f64>) -> usize {
        let (z, phi, t) = hopf_coordinates(r);
        let lat = z.asin();
        let nside = 1u32 << self.level();
        let pixel = cdshealpix::ring::hash(nside, phi, lat) as usize;
        let tilt = ((t / self.tilt_step()).round() as usize) % self.num_tilts();
        tilt * self.num_pixels() + pixel
    }

    /// A rotation drawn uniformly (Haar measure) from the cell of grid rotation `index`.
    ///
    /// # Panics
    /// If `index >= len()`.
    pub fn sample_in_cell<R: Rng + ?Sized>(&self, index: usize, rng: &mut R) -> Rotation3<f64> {
        assert!(index < self.len(), "cell {index} is out of range for a grid of {}", self.len());
        let (_, pixel) = self.split_index(index);
        let u = [rng.random::<f64>(), rng.random::<f64>(), rng.random::<f64>()];
        rotation_in_cell(1 << self.level(), pixel as u64, self.tilt_cell(index), u)
    }

    /// The eight cells of the next level's grid (indices into `HopfGrid::new(level + 1)`) that
    /// nest in cell `index` of the nested hierarchy (its pixel, tilts `[kΔ, (k+1)Δ)`): the four
    /// NESTED children of its pixel, each at tilts `2k` and `2k + 1` for its tilt `k`
    /// ([`cell_children`]).
    ///
    /// # Panics
    /// If `index >= len()`.
    pub fn children(&self, index: usize) -> [usize; 8] {
        assert!(index < self.len(), "cell {index} is out of range for a grid of {}", self.len());
        cell_children(self.level(), index)
    }
}

/// Number of cells at `level` of the nested hierarchy, any level (the grid's `72·8^level`;
/// [`HopfGrid`] itself stops at [`crate::MAX_LEVEL`]).
pub fn cells_at_level(level: u32) -> usize {
    72usize << (3 * level)
}

/// The eight children at `level + 1` of cell `index` at `level` (index `tilt·12·4^level +
/// pixel`, as the grid's), for any level up to 27: [`HopfGrid::children`] without a grid.
///
/// # Panics
/// If `level > 27` or `index` is out of range for the level.
pub fn cell_children(level: u32, index: usize) -> [usize; 8] {
    assert!(level <= 27, "level {level} is beyond HEALPix's depth 28");
    assert!(index < cells_at_level(level), "cell {index} is out of range at level {level}");
    let npix = 12usize << (2 * level);
    let (t, p) = (index / npix, index % npix);
    let nested = cdshealpix::nested::get(level as u8).from_ring(p as u64);
    let fine = cdshealpix::nested::get(level as u8 + 1);
    let fine_npix = 4 * npix;
    let mut out = [0; 8];
    for (c, slot) in out.chunks_exact_mut(2).enumerate() {
        let q = fine.to_ring(4 * nested + c as u64) as usize;
        slot[0] = 2 * t * fine_npix + q;
        slot[1] = (2 * t + 1) * fine_npix + q;
    }
    out
}
