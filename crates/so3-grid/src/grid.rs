//! `HopfGrid`: Implicit-PDF's equivolumetric grid on SO(3) (Yershova et al. 2010).
//!
//! Level `L` takes the `12·4^L` HEALPix RING pixel centres on the sphere and
//! `6·2^L` tilts about the first axis: rotation `index = tilt·npix + pixel` is
//! `Rx(azimuth)·Rz(polar)·Rx(tilt)` (reference §2), exactly as IPDF's
//! `generate_healpix_grid`, so densities and indices compare one to one.
//!
//! Nothing is materialised up front: rotations are computed from a per-pixel table
//! on demand, in parallel when writing the whole grid. [`HopfGrid::nearest`] finds
//! the exact nearest grid rotation with a cone search over HEALPix rings (the first
//! column of a grid rotation is its pixel centre, and a rotation by θ moves any
//! vector by at most θ, so only pixels within the current best distance can win).

use crate::healpix::{self, Ring};
use nalgebra::{Matrix3, Rotation3};
use rayon::prelude::*;
use std::f64::consts::PI;

/// Largest supported level: 18 874 368 rotations.
pub const MAX_LEVEL: u32 = 6;

/// Errors building a grid.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GridError {
    /// The level is outside `0..=6`.
    #[error("grid level {0} is out of range: levels 0 to {MAX_LEVEL} are supported (72·8^level rotations)")]
    LevelOutOfRange(u32),
    /// A size of zero was requested.
    #[error("grid size must be at least 1")]
    ZeroSize,
}

/// The equivolumetric HEALPix/Hopf grid of IPDF at one level.
#[derive(Debug, Clone)]
pub struct HopfGrid {
    level: u32,
    npix: usize,
    ntilt: usize,
    /// Per pixel: cos polar, sin polar, cos azimuth, sin azimuth.
    pixels: Vec<[f64; 4]>,
    /// Per tilt: cos, sin.
    tilts: Vec<[f64; 2]>,
    rings: Vec<Ring>,
}

impl HopfGrid {
    /// The grid at `level` (0 to 6): `72·8^level` rotations.
    pub fn new(level: u32) -> Result<HopfGrid, GridError> {
        if level > MAX_LEVEL {
            return Err(GridError::LevelOutOfRange(level));
        }
        let nside = 1u64 << level;
        let npix = healpix::npix(nside) as usize;
        let ntilt = 6 << level;
        let pixels = (0..npix as u64)
            .into_par_iter()
            .map(|p| {
                let (z, phi) = healpix::pix2zphi_ring(nside, p);
                let st = ((1.0 - z) * (1.0 + z)).max(0.0).sqrt();
                [z, st, phi.cos(), phi.sin()]
            })
            .collect();
        let tilts = (0..ntilt)
            .map(|k| {
                let t = k as f64 * 2.0 * PI / ntilt as f64;
                [t.cos(), t.sin()]
            })
            .collect();
        Ok(HopfGrid { level, npix, ntilt, pixels, tilts, rings: healpix::rings(nside) })
    }

    /// The level whose size is nearest to `size` in log space, IPDF's rule
    /// `max(round(ln(size/72)/ln 8), 0)`: 4096 gives 4 608, 2 000 000 gives 2 359 296.
    pub fn from_size(size: usize) -> Result<HopfGrid, GridError> {
        HopfGrid::new(HopfGrid::level_for_size(size)?)
    }

    /// The level whose grid has exactly `size` rotations, if any (where
    /// [`HopfGrid::level_for_size`] rounds to the nearest level).
    pub fn level_of_size(size: usize) -> Option<u32> {
        (0..=MAX_LEVEL).find(|&l| HopfGrid::size_of_level(l) == size)
    }

    /// The level [`HopfGrid::from_size`] picks for `size`.
    pub fn level_for_size(size: usize) -> Result<u32, GridError> {
        if size == 0 {
            return Err(GridError::ZeroSize);
        }
        let l = ((size as f64 / 72.0).ln() / 8f64.ln()).round().max(0.0);
        if l > MAX_LEVEL as f64 {
            return Err(GridError::LevelOutOfRange(l as u32));
        }
        Ok(l as u32)
    }

    /// Number of rotations at `level`: `72·8^level`.
    pub fn size_of_level(level: u32) -> usize {
        72usize << (3 * level)
    }

    /// The grid's level.
    pub fn level(&self) -> u32 {
        self.level
    }

    /// Number of rotations.
    pub fn len(&self) -> usize {
        self.npix * self.ntilt
    }

    /// Always false: every level has at least 72 rotations.
    pub fn is_empty(&self) -> bool {
        false
    }

    /// Number of HEALPix pixels (`12·4^level`).
    pub fn num_pixels(&self) -> usize {
        self.npix
    }

    /// Number of tilts (`6·2^level`).
    pub fn num_tilts(&self) -> usize {
        self.ntilt
    }

    /// Volume of one cell, `π²/N` (SO(3) has volume π² in this convention).
    pub fn cell_volume(&self) -> f64 {
        PI * PI / self.len() as f64
    }

    /// `(tilt index, pixel index)` of a grid index.
    pub fn split_index(&self, index: usize) -> (usize, usize) {
        (index / self.npix, index % self.npix)
    }

    /// Row-major entries of rotation `index`.
    ///
    /// # Panics
    /// If `index >= len()`.
    #[inline]
    pub fn row_major(&self, index: usize) -> [f64; 9] {
        let (t, p) = self.split_index(index);
        let [ct, st] = self.tilts[t];
        let b = base_columns(&self.pixels[p]);
        // R = B·Rx(t): column 0 is B's, columns 1 and 2 mix B's by the tilt.
        let c1 = [ct * b[1][0] + st * b[2][0], ct * b[1][1] + st * b[2][1], ct * b[1][2] + st * b[2][2]];
        let c2 = [-st * b[1][0] + ct * b[2][0], -st * b[1][1] + ct * b[2][1], -st * b[1][2] + ct * b[2][2]];
        [b[0][0], c1[0], c2[0], b[0][1], c1[1], c2[1], b[0][2], c1[2], c2[2]]
    }

    /// Rotation `index` (random access, `O(1)`).
    ///
    /// # Panics
    /// If `index >= len()`.
    pub fn rotation(&self, index: usize) -> Rotation3<f64> {
        Rotation3::from_matrix_unchecked(Matrix3::from_row_slice(&self.row_major(index)))
    }

    /// A parallel iterator over `(index, rotation)` that computes each rotation on the fly.
    pub fn par_iter(&self) -> impl IndexedParallelIterator<Item = (usize, Rotation3<f64>)> + '_ {
        (0..self.len()).into_par_iter().map(move |i| (i, self.rotation(i)))
    }

    /// A sequential iterator over all rotations in index order.
    pub fn iter(&self) -> impl ExactSizeIterator<Item = Rotation3<f64>> + '_ {
        (0..self.len()).map(move |i| self.rotation(i))
    }

    /// All rotations, materialised (level 5 is 2.36 M rotations, 170 MB).
    pub fn rotations(&self) -> Vec<Rotation3<f64>> {
        self.par_iter().map(|(_, r)| r).collect()
    }

    /// Writes the whole grid as `[N, 3, 3]` row-major f64 (NumPy C order) into `out`.
    ///
    /// # Panics
    /// If `out.len() != 9·len()`.
    pub fn write_row_major_f64(&self, out: &mut [f64]) {
        self.write_with(out, |v| v);
    }

    /// Writes the whole grid as `[N, 3, 3]` row-major f32 into `out`.
    ///
    /// # Panics
    /// If `out.len() != 9·len()`.
    pub fn write_row_major_f32(&self, out: &mut [f32]) {
        self.write_with(out, |v| v as f32);
    }

    fn write_with<T: Send>(&self, out: &mut [T], conv: impl Fn(f64) -> T + Sync) {
        assert_eq!(out.len(), 9 * self.len(), "output buffer must hold 9·N values");
        // One task per (tilt, block of pixels): large enough to amortise scheduling,
        // small enough to balance two cores on level 0.
        let block = 512.min(self.npix);
        out.par_chunks_mut(9 * block).enumerate().for_each(|(c, chunk)| {
            let first = c * block;
            for (k, dst) in chunk.chunks_exact_mut(9).enumerate() {
                for (d, v) in dst.iter_mut().zip(self.row_major(first + k)) {
                    *d = conv(v);
                }
            }
        });
    }

    /// All rotations as row-major f32 arrays (the input of `so3-fourier` embeddings).
    pub fn rotations_row_major_f32(&self) -> Vec<[f32; 9]> {
        let mut out = vec![[0f32; 9]; self.len()];
        self.write_row_major_f32(out.as_flattened_mut());
        out
    }

    /// The grid rotation nearest to `r` and its geodesic distance in radians.
    ///
    /// Exact (ties aside): IPDF's nearest-grid-point rule (largest |quaternion dot|)
    /// is the same minimum. Runs in about a microsecond at level 5.
    pub fn nearest(&self, r: &Rotation3<f64>) -> (usize, f64) {
        let m = r.matrix();
        let cols =
            [[m[(0, 0)], m[(1, 0)], m[(2, 0)]], [m[(0, 1)], m[(1, 1)], m[(2, 1)]], [m[(0, 2)], m[(1, 2)], m[(2, 2)]]];
        // The first column of a grid rotation is its HEALPix centre with axes
        // permuted: (x, y, z)_healpix = (col0[1], col0[2], col0[0]).
        let z0 = cols[0][0].clamp(-1.0, 1.0);
        let s0 = ((1.0 - z0) * (1.0 + z0)).max(0.0).sqrt();
        let phi0 = cols[0][2].atan2(cols[0][1]);
        let spacing = (4.0 * PI / self.npix as f64).sqrt();
        let dtilt = 2.0 * PI / self.ntilt as f64;
        let mut radius = 0.75 * spacing.max(dtilt);
        for attempt in 0.. {
            if attempt >= 4 {
                // Never reached in practice; searching everything is still exact.
                radius = PI;
            }
            let (best, best_cos) = self.search_cone(&cols, z0, s0, phi0, radius);
            // Every rotation closer than the best found lies in the searched cone.
            match best {
                Some(i) if best_cos >= radius.cos() || radius >= PI => return (i, self.distance_to(i, r)),
                Some(_) => radius = (best_cos.clamp(-1.0, 1.0).acos() + 1e-9).min(PI),
                None => radius = (2.0 * radius).min(PI),
            }
        }
        unreachable!("the search over the whole sphere always returns")
    }

    fn distance_to(&self, index: usize, r: &Rotation3<f64>) -> f64 {
        crate::rotation::geodesic_distance(&self.rotation(index), r)
    }

    /// Best `(index, cos of angle)` among grid rotations whose pixel lies within
    /// `radius` of the query's first column.
    fn search_cone(&self, cols: &[[f64; 3]; 3], z0: f64, s0: f64, phi0: f64, radius: f64) -> (Option<usize>, f64) {
        let theta0 = z0.acos();
        let zmax = (theta0 - radius).max(0.0).cos();
        let zmin = (theta0 + radius).min(PI).cos();
        let cos_r = radius.cos();
        // Rings are ordered by decreasing z.
        let start = self.rings.partition_point(|ring| ring.z > zmax);
        let end = self.rings.partition_point(|ring| ring.z >= zmin);
        let mut best = (None, f64::NEG_INFINITY);
        for ring in &self.rings[start..end.max(start)] {
            let si = ((1.0 - ring.z) * (1.0 + ring.z)).max(0.0).sqrt();
            let denom = s0 * si;
            let len = ring.len as i64;
            let step = 2.0 * PI / ring.len as f64;
            let (lo, hi) = if denom < 1e-12 {
                (0, len - 1)
            } else {
                let x = (cos_r - z0 * ring.z) / denom;
                if x > 1.0 {
                    continue;
                }
                if x <= -1.0 {
                    (0, len - 1)
                } else {
                    let dphi = x.acos();
                    let lo = ((phi0 - dphi - ring.phi0) / step).ceil() as i64;
                    let hi = ((phi0 + dphi - ring.phi0) / step).floor() as i64;
                    if hi - lo + 1 >= len {
                        (0, len - 1)
                    } else {
                        (lo, hi)
                    }
                }
            };
            for j in lo..=hi {
                let p = ring.first_pixel as usize + j.rem_euclid(len) as usize;
                let (tilt, cos) = self.best_tilt(p, cols);
                if cos > best.1 {
                    best = (Some(tilt * self.npix + p), cos);
                }
            }
        }
        best
    }

    /// Best tilt index for pixel `p` and the cosine of its angle to the query.
    #[inline]
    fn best_tilt(&self, p: usize, cols: &[[f64; 3]; 3]) -> (usize, f64) {
        let b = base_columns(&self.pixels[p]);
        let dot = |u: &[f64; 3], v: &[f64; 3]| u[0] * v[0] + u[1] * v[1] + u[2] * v[2];
        // M = Bᵀ R; tr(Rx(t)ᵀ M) = M00 + cos t (M11 + M22) + sin t (M21 − M12).
        let m00 = dot(&b[0], &cols[0]);
        let a = dot(&b[1], &cols[1]) + dot(&b[2], &cols[2]);
        let s = dot(&b[2], &cols[1]) - dot(&b[1], &cols[2]);
        let t = s.atan2(a).rem_euclid(2.0 * PI);
        let k = (t / (2.0 * PI) * self.ntilt as f64).floor() as usize;
        let mut best = (0, f64::NEG_INFINITY);
        for kk in [k % self.ntilt, (k + 1) % self.ntilt] {
            let [ct, st] = self.tilts[kk];
            let tr = m00 + ct * a + st * s;
            if tr > best.1 {
                best = (kk, tr);
            }
        }
        (best.0, (best.1 - 1.0) * 0.5)
    }
}

/// Columns of `B = Rx(azimuth)·Rz(polar)` from (cos polar, sin polar, cos az, sin az).
#[inline]
pub(crate) fn base_columns(&[ct, st, cp, sp]: &[f64; 4]) -> [[f64; 3]; 3] {
    [[ct, cp * st, sp * st], [-st, cp * ct, sp * ct], [0.0, -sp, cp]]
}
