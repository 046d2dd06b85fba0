//! A mesh's proper rotation symmetry group, found from its geometry and colours.
//!
//! A rotation `S` about the surface's area centroid `c` is a symmetry when every sampled surface
//! point `p` has a sampled counterpart within [`SymmetryOptions::tolerance`] (a fraction of the
//! diameter) of `c + S·(p − c)`, and, when the mesh has colours, of the same colour within
//! [`SymmetryOptions::color_tolerance`]; a fraction [`SymmetryOptions::max_unmatched`] of the
//! samples may go without one (sampling gaps). Nothing depends on the vertex order, the
//! triangulation or the frame.
//!
//! Candidates come from the surface's exact second moment (every symmetry permutes its
//! principal axes): the half-turns about the three principal axes; for an axis whose two other
//! moments are (nearly) equal, every turn `2π/n` about it up to [`SymmetryOptions::max_order`],
//! a test for a continuous symmetry, and the half-turns perpendicular to it that the angular
//! Fourier coefficients of the surface point to; when all three moments are equal (T, O, I, a
//! sphere), a search over a Hopf grid on SO(3) refined by ICP. The accepted rotations are closed
//! into a group, named (C_n, D_n, T, O, I, a surface of revolution with or without the flip, a
//! sphere) and rebuilt exactly in the frame that was found.
//!
//! ```
//! use hyperpose_mesh::symmetry::{find_symmetry, SymmetryKind, SymmetryOptions};
//! use hyperpose_mesh::Mesh;
//!
//! // A box of three different side lengths has the three half-turns: D2.
//! let mut mesh = Mesh::cube();
//! for p in &mut mesh.positions {
//!     p[0] *= 1.5;
//!     p[2] *= 0.6;
//! }
//! let found = find_symmetry(&mesh, &SymmetryOptions::default()).unwrap();
//! assert_eq!(found.kind, SymmetryKind::Dihedral(2));
//! assert_eq!(found.elements.len(), 4);
//! assert_eq!(found.describe(), "D2, 4 rotations");
//! ```

use std::f64::consts::PI;

use nalgebra::{Matrix3, Rotation3, SymmetricEigen, Unit, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::{Mesh, MeshError};

/// The knobs of [`find_symmetry`]; the defaults are what `hyperpose render --symmetry auto` uses.
#[derive(Debug, Clone, PartialEq)]
pub struct SymmetryOptions {
    /// How far (a fraction of the diameter) a rotated surface point may lie from the surface.
    pub tolerance: f64,
    /// How far two colours may differ in any sRGB channel (`[0, 1]`) and still be the same.
    pub color_tolerance: f32,
    /// Whether colours (vertex colours, materials, textures) can break a symmetry.
    pub use_color: bool,
    /// Fraction of the samples that may go without a counterpart.
    pub max_unmatched: f64,
    /// The largest order `n` of a turn `2π/n` about an axis that is tried.
    pub max_order: u32,
    /// Surface samples; 0 chooses from the area so that sampling gaps stay below the tolerance.
    pub samples: usize,
    /// Steps of the circle when a continuous symmetry is listed (360: SYMSOL's 1°).
    pub circle_steps: usize,
    /// Seed of the surface sampling.
    pub seed: u64,
}

impl Default for SymmetryOptions {
    fn default() -> Self {
        SymmetryOptions {
            tolerance: 0.01,
            color_tolerance: 0.12,
            use_color: true,
            max_unmatched: 0.002,
            max_order: 120,
            samples: 0,
            circle_steps: 360,
            seed: 0,
        }
    }
}

/// The kind of a proper rotation group.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum SymmetryKind {
    /// Only the identity.
    None,
    /// `n` turns about one axis (C_n).
    Cyclic(u32),
    /// `n` turns about one axis and `n` half-turns perpendicular to it (D_n, `2n` rotations).
    Dihedral(u32),
    /// The tetrahedron's 12 rotations.
    Tetrahedral,
    /// The cube's 24 rotations.
    Octahedral,
    /// The icosahedron's 60 rotations.
    Icosahedral,
    /// Every turn about one axis (a surface of revolution), with or without the half-turn
    /// that swaps its ends.
    Revolution {
        /// Whether the half-turns perpendicular to the axis are symmetries too.
        flip: bool,
    },
    /// Every rotation (a sphere).
    Sphere,
}

impl SymmetryKind {
    /// A short name: `none`, `C4`, `D6`, `T`, `O`, `I`, `continuous`, `sphere`.
    pub fn name(&self) -> String {
        match self {
            SymmetryKind::None => "none".into(),
            SymmetryKind::Cyclic(n) => format!("C{n}"),
            SymmetryKind::Dihedral(n) => format!("D{n}"),
            SymmetryKind::Tetrahedral => "T".into(),
            SymmetryKind::Octahedral => "O".into(),
            SymmetryKind::Icosahedral => "I".into(),
            SymmetryKind::Revolution { .. } => "continuous".into(),
            SymmetryKind::Sphere => "sphere".into(),
        }
    }
}

/// A mesh's symmetry group as [`find_symmetry`] found it.
#[derive(Debug, Clone, PartialEq)]
pub struct MeshSymmetry {
    /// What kind of group it is.
    pub kind: SymmetryKind,
    /// The main axis in the mesh's frame (C_n, D_n, revolution), a unit vector whose largest
    /// component is positive; `None` for the others.
    pub axis: Option<[f64; 3]>,
    /// The rotation from the group's standard frame (main axis along z, a half-turn axis along
    /// x; the coordinate axes along the 2-fold axes of T and I and the 4-fold axes of O) to the
    /// mesh's frame.
    pub frame: Rotation3<f64>,
    /// The elements, identity first, in the mesh's frame (about the centroid): the equivalent
    /// rotations of a pose `R` are `R·S`. A continuous group is listed at
    /// [`SymmetryOptions::circle_steps`]; a sphere on the level-1 Hopf grid.
    pub elements: Vec<Rotation3<f64>>,
    /// The area centroid, the point every symmetry fixes.
    pub center: [f64; 3],
    /// The diameter of the sphere about the centroid that holds the mesh.
    pub diameter: f64,
}

impl MeshSymmetry {
    /// One line: `none`, `D6, 12 rotations`, `continuous about [0.12, 0.80, 0.59] with the flip`.
    pub fn describe(&self) -> String {
        match self.kind {
            SymmetryKind::None => "none".into(),
            SymmetryKind::Revolution { flip } => {
                // No "-0.00" for a component that rounds to zero.
                let a = self.axis.unwrap_or([0.0, 0.0, 1.0]).map(|v| if v.abs() < 0.005 { 0.0 } else { v });
                format!(
                    "continuous about [{:.2}, {:.2}, {:.2}] {} the flip",
                    a[0],
                    a[1],
                    a[2],
                    if flip { "with" } else { "without" }
                )
            }
            SymmetryKind::Sphere => "every rotation (a sphere)".into(),
            kind => format!("{}, {} rotations", kind.name(), self.elements.len()),
        }
    }
}

/// The standard elements of a group of `kind` (frame of [`MeshSymmetry::frame`]), identity
/// first; continuous groups at `circle_steps`.
pub fn standard_elements(kind: SymmetryKind, circle_steps: usize) -> Vec<Rotation3<f64>> {
    let rz = |a: f64| Rotation3::from_axis_angle(&Vector3::z_axis(), a);
    let flip = Rotation3::from_axis_angle(&Vector3::x_axis(), PI);
    match kind {
        SymmetryKind::None => vec![Rotation3::identity()],
        SymmetryKind::Cyclic(n) => (0..n).map(|k| rz(2.0 * PI * f64::from(k) / f64::from(n))).collect(),
        SymmetryKind::Dihedral(n) => {
            let turns: Vec<_> = (0..n).map(|k| rz(2.0 * PI * f64::from(k) / f64::from(n))).collect();
            turns.iter().copied().chain(turns.iter().map(|t| t * flip)).collect()
        }
        SymmetryKind::Tetrahedral => so3_grid::symmetry::octahedral().into_iter().filter(is_tetrahedral).collect(),
        SymmetryKind::Octahedral => so3_grid::symmetry::octahedral(),
        SymmetryKind::Icosahedral => so3_grid::symmetry::icosahedral(),
        SymmetryKind::Revolution { flip: with_flip } => {
            let steps = circle_steps.max(1);
            let turns: Vec<_> = (0..steps).map(|k| rz(2.0 * PI * k as f64 / steps as f64)).collect();
            if with_flip {
                turns.iter().copied().chain(turns.iter().map(|t| t * flip)).collect()
            } else {
                turns
            }
        }
        SymmetryKind::Sphere => so3_grid::HopfGrid::new(1).map(|g| g.rotations()).unwrap_or_default(),
    }
}

/// The even signed permutations (with an even number of sign changes) among the cube's
/// rotations: the identity, the 120° turns about the diagonals, the half-turns about the axes.
fn is_tetrahedral(r: &Rotation3<f64>) -> bool {
    let angle = r.angle();
    if angle < 1e-6 || (angle - 2.0 * PI / 3.0).abs() < 1e-6 {
        return true;
    }
    let axis = r.axis().map(|a| a.into_inner()).unwrap_or_else(Vector3::z);
    (angle - PI).abs() < 1e-6 && axis.iter().filter(|v| v.abs() > 1e-6).count() == 1
}

/// Finds `mesh`'s proper rotation symmetry group (module docs).
pub fn find_symmetry(mesh: &Mesh, options: &SymmetryOptions) -> Result<MeshSymmetry, MeshError> {
    mesh.validate().map_err(MeshError::Invalid)?;
    if !(options.tolerance > 0.0 && options.tolerance < 0.5) {
        return Err(MeshError::Invalid(format!("symmetry tolerance {} is not in (0, 0.5)", options.tolerance)));
    }
    if !(0.0..1.0).contains(&options.max_unmatched) {
        return Err(MeshError::Invalid(format!("max_unmatched {} is not in [0, 1)", options.max_unmatched)));
    }
    let search = Search::new(mesh, options);
    Ok(search.run())
}

/// Surface samples in the normalised frame (centroid at 0, bounding radius 1) and the lookups
/// over them.
struct Search<'a> {
    options: &'a SymmetryOptions,
    center: Vector3<f64>,
    radius: f64,
    moment: Matrix3<f64>,
    /// Every sample, in cells of the tolerance's size, for the verification.
    fine: PointGrid,
    /// Coarser cells over a subset, for the search and ICP.
    coarse: PointGrid,
    /// The tolerance in normalised units.
    tol: f64,
}

#[derive(Clone, Default)]
struct Samples {
    points: Vec<Vector3<f64>>,
    /// The unit normal of each sample's triangle (either side).
    normals: Vec<Vector3<f64>>,
    colors: Option<Vec<[f32; 3]>>,
}

impl<'a> Search<'a> {
    fn new(mesh: &Mesh, options: &'a SymmetryOptions) -> Search<'a> {
        let center = mesh.centroid();
        let radius = mesh.radius_about(&center).max(f64::MIN_POSITIVE);
        let moment = mesh.second_moment(&center) / (radius * radius);
        // Tolerance relative to the diameter (2 in normalised units).
        let tol = 2.0 * options.tolerance;
        let area = mesh.area() / (radius * radius);
        // Enough samples that a disc of radius `tol` about a surface point holds ~10 of them
        // (a gap then has odds e⁻¹⁰, far below `max_unmatched`).
        let n = if options.samples > 0 {
            options.samples
        } else {
            ((10.0 * area / (PI * tol * tol)).ceil() as usize).clamp(20_000, 200_000)
        };
        let colored = options.use_color && mesh.has_color();
        let samples = sample_surface(mesh, &center, radius, n, colored, options.seed);
        let stride = (samples.points.len() / 3000).max(1);
        let sub = Samples {
            points: samples.points.iter().step_by(stride).copied().collect(),
            normals: samples.normals.iter().step_by(stride).copied().collect(),
            colors: samples.colors.as_ref().map(|c| c.iter().step_by(stride).copied().collect()),
        };
        let coarse = PointGrid::new(sub, 0.1);
        let fine = PointGrid::new(samples, tol);
        Search { options, center, radius, moment, fine, coarse, tol }
    }

    /// How many samples have no counterpart under `r`, counting (in parallel chunks) until
    /// `budget` is passed.
    fn unmatched(&self, r: &Matrix3<f64>, budget: usize) -> usize {
        use std::sync::atomic::{AtomicUsize, Ordering};
        let misses = AtomicUsize::new(0);
        let chunk = 2048;
        (0..self.fine.points.len().div_ceil(chunk)).into_par_iter().for_each(|c| {
            let start = c * chunk;
            let end = (start + chunk).min(self.fine.points.len());
            for i in start..end {
                if i % 256 == 0 && misses.load(Ordering::Relaxed) > budget {
                    return;
                }
                let q = r * self.fine.points[i];
                let color = self.fine.colors.as_ref().map(|c| c[i]);
                if !self.fine.has_within(&q, self.tol, color, self.options.color_tolerance) {
                    misses.fetch_add(1, Ordering::Relaxed);
                }
            }
        });
        misses.into_inner()
    }

    /// How many coarse samples have no counterpart within the tolerance under `r`.
    fn coarse_unmatched(&self, r: &Matrix3<f64>) -> usize {
        let pts = &self.coarse.points;
        (0..pts.len())
            .filter(|&i| {
                let color = self.coarse.colors.as_ref().map(|c| c[i]);
                !self.coarse.has_within(&(r * pts[i]), self.tol, color, self.options.color_tolerance)
            })
            .count()
    }

    fn budget(&self) -> usize {
        (self.options.max_unmatched * self.fine.points.len() as f64).floor() as usize
    }

    fn is_symmetry(&self, r: &Matrix3<f64>) -> bool {
        self.unmatched(r, self.budget()) <= self.budget()
    }

    /// `r` if it is a symmetry, else its ICP refinement if that is one.
    fn accept(&self, r: &Matrix3<f64>) -> Option<Matrix3<f64>> {
        if self.is_symmetry(r) {
            return Some(self.polish(r));
        }
        let refined = self.icp(r, 30);
        self.is_symmetry(&refined).then_some(refined)
    }

    /// An accepted rotation refined by ICP (an estimate from Fourier phases is only as good as
    /// the tolerance), kept as it was if the refinement does not verify.
    fn polish(&self, r: &Matrix3<f64>) -> Matrix3<f64> {
        let refined = self.icp(r, 30);
        if self.is_symmetry(&refined) {
            refined
        } else {
            *r
        }
    }

    /// Rotation-only ICP on the coarse samples: nearest counterparts (of the same colour)
    /// within a shrinking radius and the best rotation by Kabsch, then point-to-plane steps,
    /// which do not stall where flat faces slide along themselves.
    fn icp(&self, start: &Matrix3<f64>, iterations: usize) -> Matrix3<f64> {
        let pts = &self.coarse.points;
        let mut r = *start;
        let mut radius = 0.2;
        let floor = 2.0 * self.tol;
        for _ in 0..iterations {
            let mut h = Matrix3::zeros();
            let mut pairs = 0;
            for (i, p) in pts.iter().enumerate() {
                let color = self.coarse.colors.as_ref().map(|c| c[i]);
                if let Some(j) = self.coarse.nearest(&(r * p), radius, color, self.options.color_tolerance) {
                    h += p * pts[j].transpose();
                    pairs += 1;
                }
            }
            if pairs < 3 {
                return r;
            }
            let next = kabsch(&h);
            let change = (next - r).norm();
            r = next;
            if radius <= floor && change < 1e-4 {
                break;
            }
            radius = (radius * 0.7).max(floor);
        }
        for _ in 0..12 {
            // Minimise Σ ((I + [ω]×)·R·p − q)·n)² over the small turn ω.
            let (mut a, mut b) = (Matrix3::zeros(), Vector3::zeros());
            for (i, p) in pts.iter().enumerate() {
                let x = r * p;
                let color = self.coarse.colors.as_ref().map(|c| c[i]);
                if let Some(j) = self.coarse.nearest(&x, floor, color, self.options.color_tolerance) {
                    let n = self.coarse.normals[j];
                    let row = x.cross(&n);
                    a += row * row.transpose();
                    b += row * (x - pts[j]).dot(&n);
                }
            }
            let Some(omega) = a.try_inverse().map(|inv| -(inv * b)) else { break };
            let step = Rotation3::new(omega).into_inner();
            r = so3_grid::project_to_so3(&(step * r)).into_inner();
            if omega.norm() < 1e-7 {
                break;
            }
        }
        r
    }

    fn run(&self) -> MeshSymmetry {
        let eig = SymmetricEigen::new(self.moment);
        let mut order: Vec<usize> = (0..3).collect();
        order.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
        let values: Vec<f64> = order.iter().map(|&i| eig.eigenvalues[i]).collect();
        let axes: Vec<Vector3<f64>> = order.iter().map(|&i| eig.eigenvectors.column(i).into_owned()).collect();
        let scale = values[2].abs().max(1e-12);
        // Loose on purpose: a near-equality only adds candidates, the verification decides.
        let close = |a: f64, b: f64| (a - b).abs() <= 0.05 * scale;

        let mut found: Vec<Matrix3<f64>> = Vec::new();
        for a in &axes {
            let r = turn(a, PI);
            if self.is_symmetry(&r) {
                found.push(r);
            }
        }
        let all_close = close(values[0], values[1]) && close(values[1], values[2]);
        let mut axial: Vec<Vector3<f64>> = Vec::new();
        if all_close {
            // T, O, I, a sphere, or a group whose moments are equal by accident: the principal
            // axes say nothing, search SO(3).
            if self.is_sphere() {
                return self.finish(SymmetryKind::Sphere, Matrix3::identity(), None);
            }
            let (searched, axes) = self.grid_search();
            for a in searched.iter().map(rotation_axis).chain(axes) {
                if axial.len() < 6 && !axial.iter().any(|t| t.dot(&a).abs() > 0.999) {
                    axial.push(a);
                }
            }
            found.extend(searched);
        } else {
            for (i, axis) in axes.iter().enumerate() {
                if close(values[(i + 1) % 3], values[(i + 2) % 3]) {
                    axial.push(*axis);
                }
            }
        }
        for a in &axial {
            if self.is_continuous_about(a) {
                let u = perpendicular(a);
                let flip = self.is_symmetry(&turn(&u, PI));
                return self.finish(SymmetryKind::Revolution { flip }, frame_from(a, &u), Some(*a));
            }
            let m = self.cyclic_order_about(a);
            if m > 1 {
                found.push(turn(a, 2.0 * PI / f64::from(m)));
            }
            found.extend(self.flips_about(a, m.max(1)));
        }
        let group = close_group(&found);
        let (kind, frame, axis) = identify(&group);
        let frame = refine_frame(kind, frame, &group);
        let standard = standard_elements(kind, self.options.circle_steps);
        let snapped: Vec<Matrix3<f64>> = standard.iter().map(|s| frame * s.matrix() * frame.transpose()).collect();
        if kind != SymmetryKind::None && !snapped.iter().all(|s| self.is_symmetry(s)) {
            // The exact group in the found frame does not fit (a frame off by more than the
            // tolerance): keep the accepted rotations that verify, named from what they are.
            let kept: Vec<Matrix3<f64>> = group.iter().filter(|g| self.is_symmetry(g)).copied().collect();
            let (kind, frame, axis) = identify(&kept);
            return MeshSymmetry {
                kind,
                axis: axis.map(|a| canonical_sign(&a).into()),
                frame: so3_grid::project_to_so3(&frame),
                elements: kept.iter().map(so3_grid::project_to_so3).collect(),
                center: self.center.into(),
                diameter: 2.0 * self.radius,
            };
        }
        self.finish(kind, frame, axis)
    }

    fn finish(&self, kind: SymmetryKind, frame: Matrix3<f64>, axis: Option<Vector3<f64>>) -> MeshSymmetry {
        let frame = so3_grid::project_to_so3(&frame);
        let elements = standard_elements(kind, self.options.circle_steps)
            .iter()
            .map(|s| so3_grid::project_to_so3(&(frame.matrix() * s.matrix() * frame.matrix().transpose())))
            .collect();
        MeshSymmetry {
            kind,
            axis: axis.map(|a| canonical_sign(&a).into()),
            frame,
            elements,
            center: self.center.into(),
            diameter: 2.0 * self.radius,
        }
    }

    /// Whether turns about `a` by angles that no finite order up to `max_order` has are all
    /// symmetries: `π/max_order` lies half a step off every `C_n` with `n ≤ max_order`, and the
    /// other angles rule out the orders that come close to it.
    fn is_continuous_about(&self, a: &Vector3<f64>) -> bool {
        let fine = PI / f64::from(self.options.max_order.max(2));
        [fine, 1.0, 2.0 * PI / 3.7, 0.37, 2.9].iter().all(|&angle| self.is_symmetry(&turn(a, angle)))
    }

    /// Whether a few random rotations are all symmetries.
    fn is_sphere(&self) -> bool {
        let mut rng = ChaCha8Rng::seed_from_u64(self.options.seed ^ 0x5350_4845_5245);
        (0..6).all(|_| self.is_symmetry(&so3_grid::uniform_rotation(&mut rng).into_inner()))
    }

    /// The largest `n ≤ max_order` whose turns `2πj/n` about `a` are symmetries (1 if none).
    /// One turn `2π/n` is not enough: for a true order `N ≳ 20` the turn `2π/(N+1)` lies within
    /// the tolerance of `2π/N`, but the turns by about a quarter, a third and a half of the
    /// circle then drift by a whole step.
    fn cyclic_order_about(&self, a: &Vector3<f64>) -> u32 {
        (2..=self.options.max_order.max(1))
            .rev()
            .find(|&n| {
                let mut js = vec![1, n.div_ceil(4), n.div_ceil(3), n / 2];
                js.dedup();
                js.iter().all(|&j| self.is_symmetry(&turn(a, 2.0 * PI * f64::from(j) / f64::from(n))))
            })
            .unwrap_or(1)
    }

    /// The half-turns perpendicular to `a` that are symmetries, from the angular Fourier
    /// coefficients of order `m`, `2m`, `3m` of weights even or odd along `a` (a half-turn about
    /// the direction at angle `φ` maps angle `θ` to `2φ − θ`, which fixes `φ` modulo `π/k`).
    fn flips_about(&self, a: &Vector3<f64>, m: u32) -> Vec<Matrix3<f64>> {
        let u = perpendicular(a);
        let v = a.cross(&u);
        let pts = &self.fine.points;
        let colors = self.fine.colors.as_ref();
        let mut candidates: Vec<(f64, f64)> = Vec::new();
        for k in [m, 2 * m, 3 * m] {
            let kf = f64::from(k);
            // (weight, odd along a) for each sample.
            let weights: Vec<(Weight, bool)> = vec![
                (Box::new(|_, _, _| 1.0), false),
                (Box::new(|_, rho, _| rho), false),
                (Box::new(|_, _, h| h * h), false),
                (Box::new(|_, rho, h| rho * h * h), false),
                (Box::new(|_, _, h| h), true),
                (Box::new(|_, rho, h| rho * h), true),
                (Box::new(|i, _, _| colors.map_or(0.0, |c| f64::from(c[i][0]))), false),
                (Box::new(|i, _, _| colors.map_or(0.0, |c| f64::from(c[i][1]))), false),
                (Box::new(|i, _, _| colors.map_or(0.0, |c| f64::from(c[i][2]))), false),
                (Box::new(|i, _, h| colors.map_or(0.0, |c| f64::from(c[i][0]) * h)), true),
            ];
            for (w, odd) in &weights {
                let (mut re, mut im, mut total) = (0.0, 0.0, 0.0);
                for (i, p) in pts.iter().enumerate() {
                    let (x, y, h) = (p.dot(&u), p.dot(&v), p.dot(a));
                    let rho = (x * x + y * y).sqrt();
                    if rho < 1e-9 {
                        continue;
                    }
                    let theta = y.atan2(x);
                    let wi = w(i, rho, h);
                    re += wi * (kf * theta).cos();
                    im += wi * (kf * theta).sin();
                    total += wi.abs();
                }
                let strength = (re * re + im * im).sqrt() / total.max(f64::MIN_POSITIVE);
                if total == 0.0 || strength < 1e-3 {
                    continue;
                }
                let alpha = im.atan2(re) - if *odd { PI / 2.0 } else { 0.0 };
                for j in 0..(k / m) {
                    let phi = alpha / kf + f64::from(j) * PI / kf;
                    let r = turn(&(u * phi.cos() + v * phi.sin()), PI);
                    if self.is_symmetry(&r) {
                        return vec![self.polish(&r)];
                    }
                    candidates.push((strength, phi));
                }
            }
        }
        // None fits as estimated (sampling noise in a weak coefficient): refine the strongest.
        // A phase from a weak or high-order coefficient is off by up to a degree: scan ±1.5°
        // about the strongest estimates on the coarse samples, then verify the best.
        candidates.sort_by(|a, b| b.0.total_cmp(&a.0));
        let flip = |phi: f64| turn(&(u * phi.cos() + v * phi.sin()), PI);
        for &(_, phi) in candidates.iter().take(4) {
            let best = (-30..=30)
                .map(|d| phi + f64::from(d) * 0.05f64.to_radians())
                .min_by_key(|&p| self.coarse_unmatched(&flip(p)))
                .unwrap_or(phi);
            if let Some(r) = self.accept(&flip(best)) {
                return vec![r];
            }
        }
        Vec::new()
    }

    /// Rotations that are symmetries, found from a level-3 Hopf grid: each grid rotation scored
    /// on the coarse samples, the best distinct ones refined by ICP and verified; and the axes of
    /// all refined ones, best first, verified or not (a small mark that the coarse score cannot
    /// see breaks every turn about a cylinder's axis, but the axis is still the cylinder's).
    fn grid_search(&self) -> (Vec<Matrix3<f64>>, Vec<Vector3<f64>>) {
        let grid = so3_grid::HopfGrid::new(3).expect("level 3 is a valid grid level");
        let probe: Vec<usize> =
            (0..self.coarse.points.len()).step_by((self.coarse.points.len() / 128).max(1)).collect();
        let mut scored: Vec<(usize, usize)> = grid
            .par_iter()
            .map(|(i, r)| {
                let m = r.matrix();
                let misses = probe
                    .iter()
                    .filter(|&&k| {
                        let q = m * self.coarse.points[k];
                        let color = self.coarse.colors.as_ref().map(|c| c[k]);
                        !self.coarse.has_within(&q, 0.1, color, self.options.color_tolerance)
                    })
                    .count();
                (misses, i)
            })
            .collect();
        scored.sort_unstable();
        // The best 48 rotations at least 10° from each other and from the identity.
        let mut starts: Vec<Matrix3<f64>> = Vec::new();
        for &(_, i) in &scored {
            let r = grid.rotation(i).into_inner();
            let far = |q: &Matrix3<f64>| rotation_angle(&(q.transpose() * r)) > 10f64.to_radians();
            if far(&Matrix3::identity()) && starts.iter().all(far) {
                starts.push(r);
                if starts.len() == 48 {
                    break;
                }
            }
        }
        let refined: Vec<Matrix3<f64>> = starts.par_iter().map(|s| self.icp(s, 40)).collect();
        let axes = refined.iter().filter(|r| rotation_angle(r) > 1f64.to_radians()).map(rotation_axis).collect();
        let verified =
            refined.into_par_iter().filter(|r| rotation_angle(r) > 1f64.to_radians() && self.is_symmetry(r)).collect();
        (verified, axes)
    }
}

/// A weight of a sample from its index, distance from the axis and height along it.
type Weight<'a> = Box<dyn Fn(usize, f64, f64) -> f64 + Sync + 'a>;

/// The rotation by `angle` about `axis`.
fn turn(axis: &Vector3<f64>, angle: f64) -> Matrix3<f64> {
    Rotation3::from_axis_angle(&Unit::new_normalize(*axis), angle).into_inner()
}

/// A unit vector perpendicular to `a`.
fn perpendicular(a: &Vector3<f64>) -> Vector3<f64> {
    let helper = if a.x.abs() < 0.6 { Vector3::x() } else { Vector3::y() };
    (helper - a * a.dot(&helper)).normalize()
}

/// The rotation whose columns are `x`, `z × x`, `z` (z the main axis, x perpendicular).
fn frame_from(z: &Vector3<f64>, x: &Vector3<f64>) -> Matrix3<f64> {
    let z = z.normalize();
    let x = (x - z * x.dot(&z)).normalize();
    Matrix3::from_columns(&[x, z.cross(&x), z])
}

/// `a` or `−a`, whichever has its largest component positive.
fn canonical_sign(a: &Vector3<f64>) -> Vector3<f64> {
    let big = a.iter().copied().fold(0.0f64, |m, v| if v.abs() > m.abs() { v } else { m });
    if big < 0.0 {
        -a
    } else {
        *a
    }
}

/// The angle of a rotation matrix.
fn rotation_angle(m: &Matrix3<f64>) -> f64 {
    so3_grid::rotation::angle_from_trace(m.trace())
}

/// The unit axis of a rotation matrix (z for the identity), from its quaternion, which stays
/// well conditioned at half-turns where the skew-symmetric part vanishes.
fn rotation_axis(m: &Matrix3<f64>) -> Vector3<f64> {
    let q = nalgebra::UnitQuaternion::from_rotation_matrix(&so3_grid::project_to_so3(m));
    let v = q.vector().into_owned();
    if v.norm() < 1e-12 {
        Vector3::z()
    } else {
        v.normalize()
    }
}

/// `frame` moved so that the axes of the standard elements of `kind` land, on average, on the
/// axes of the group's elements nearest to them (Kabsch over all axes, three rounds): the
/// frame [`identify`] builds from two axes carries their errors alone.
fn refine_frame(kind: SymmetryKind, mut frame: Matrix3<f64>, group: &[Matrix3<f64>]) -> Matrix3<f64> {
    if matches!(kind, SymmetryKind::None | SymmetryKind::Cyclic(_)) {
        return frame;
    }
    let standard = standard_elements(kind, 0);
    for _ in 0..3 {
        let mut h = Matrix3::zeros();
        for s in standard.iter().skip(1) {
            let s = s.matrix();
            let posed = frame * s * frame.transpose();
            let Some(g) = group.iter().min_by(|a, b| {
                rotation_angle(&(a.transpose() * posed)).total_cmp(&rotation_angle(&(b.transpose() * posed)))
            }) else {
                continue;
            };
            if rotation_angle(&(g.transpose() * posed)) > 10f64.to_radians() {
                continue;
            }
            let p = rotation_axis(s);
            let mut q = rotation_axis(g);
            if q.dot(&(frame * p)) < 0.0 {
                q = -q;
            }
            h += p * q.transpose();
        }
        frame = kabsch(&h);
    }
    frame
}

/// The rotation `R` minimising `Σ |R·pᵢ − qᵢ|²` given `H = Σ pᵢ qᵢᵀ`.
fn kabsch(h: &Matrix3<f64>) -> Matrix3<f64> {
    let svd = h.svd(true, true);
    let (u, vt) = (svd.u.expect("computed"), svd.v_t.expect("computed"));
    let v = vt.transpose();
    let d = (v * u.transpose()).determinant().signum();
    v * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * u.transpose()
}

/// The group the accepted rotations generate (identity first), products snapped to SO(3);
/// stops past 480 elements (D_240, twice the largest order tried).
fn close_group(found: &[Matrix3<f64>]) -> Vec<Matrix3<f64>> {
    // Products of rotations accepted within the tolerance drift by a degree or two; two
    // elements count as one below a threshold under half the smallest turn found (at most
    // 10°: the rotation groups of T, O and I turn by 72° or more).
    let smallest = found.iter().map(rotation_angle).filter(|&a| a > 1e-6).fold(PI, f64::min);
    let threshold = (0.45 * smallest).clamp(0.5f64.to_radians(), 10f64.to_radians());
    let same = |a: &Matrix3<f64>, b: &Matrix3<f64>| rotation_angle(&(a.transpose() * b)) < threshold;
    let mut group = vec![Matrix3::identity()];
    for f in found {
        if !group.iter().any(|g| same(g, f)) {
            group.push(*f);
        }
    }
    let gens = group.clone();
    let limit = 2 * 240;
    let mut i = 0;
    while i < group.len() && group.len() <= limit {
        for g in &gens {
            let p = so3_grid::project_to_so3(&(group[i] * g)).into_inner();
            if !group.iter().any(|q| same(q, &p)) {
                group.push(p);
            }
        }
        i += 1;
    }
    group
}

/// The kind of a closed group, the frame that carries its standard elements onto it, and its
/// main axis.
fn identify(group: &[Matrix3<f64>]) -> (SymmetryKind, Matrix3<f64>, Option<Vector3<f64>>) {
    let n = group.len();
    if n <= 1 {
        return (SymmetryKind::None, Matrix3::identity(), None);
    }
    // Axis and order of each non-identity element.
    let elements: Vec<(Vector3<f64>, u32)> =
        group[1..].iter().map(|m| (rotation_axis(m), order_of(rotation_angle(m), n))).collect();
    // Axes of rotations accepted within the tolerance are a few degrees off; distinct axes of one
    // order in T, O and I are 36° or more apart.
    let parallel = |a: &Vector3<f64>, b: &Vector3<f64>| a.dot(b).abs() > (6f64.to_radians()).cos();
    let top = elements.iter().map(|e| e.1).max().unwrap_or(1);
    let main = elements.iter().find(|e| e.1 == top).map(|e| e.0).unwrap_or_else(Vector3::z);
    if elements.iter().all(|e| parallel(&e.0, &main)) {
        return (SymmetryKind::Cyclic(n as u32), frame_from(&main, &perpendicular(&main)), Some(main));
    }
    let count = |k: u32| elements.iter().filter(|e| e.1 == k).count();
    let distinct_axes = |k: u32| {
        let mut axes: Vec<Vector3<f64>> = Vec::new();
        for e in elements.iter().filter(|e| e.1 == k) {
            if !axes.iter().any(|a| parallel(a, &e.0)) {
                axes.push(e.0);
            }
        }
        axes
    };
    let orthogonal_triple = |axes: &[Vector3<f64>]| -> Option<Matrix3<f64>> {
        for (i, a) in axes.iter().enumerate() {
            for b in &axes[i + 1..] {
                if a.dot(b).abs() < 0.1 {
                    return Some(frame_from(&a.cross(b), a));
                }
            }
        }
        None
    };
    match (n, top) {
        (12, 3) if count(3) == 8 => {
            if let Some(f) = orthogonal_triple(&distinct_axes(2)) {
                return (SymmetryKind::Tetrahedral, f, None);
            }
        }
        (24, 4) => {
            if let Some(f) = orthogonal_triple(&distinct_axes(4)) {
                return (SymmetryKind::Octahedral, f, None);
            }
        }
        (60, 5) => {
            if let Some(f) = orthogonal_triple(&distinct_axes(2)) {
                // Two icosahedra share the three 2-fold axes; keep the one whose 5-fold axes
                // are the group's.
                let swap = Rotation3::from_axis_angle(&Vector3::z_axis(), PI / 2.0).into_inner();
                let fives = distinct_axes(5);
                let fit = |frame: &Matrix3<f64>| {
                    so3_grid::symmetry::icosahedron_vertices()
                        .iter()
                        .map(|v| frame * v)
                        .filter(|v| fives.iter().any(|a| parallel(a, v)))
                        .count()
                };
                let g = f * swap;
                return (SymmetryKind::Icosahedral, if fit(&g) > fit(&f) { g } else { f }, None);
            }
        }
        _ => {}
    }
    if n % 2 == 0 {
        let half = (n / 2) as u32;
        // D_n: an axis with the n turns, the other elements half-turns perpendicular to it.
        let candidates: Vec<Vector3<f64>> =
            if half == 2 { distinct_axes(2) } else { elements.iter().filter(|e| e.1 == half).map(|e| e.0).collect() };
        for a in candidates {
            let on_axis = elements.iter().filter(|e| parallel(&e.0, &a)).count() + 1;
            let flips: Vec<&Vector3<f64>> =
                elements.iter().filter(|e| e.1 == 2 && e.0.dot(&a).abs() < 0.1).map(|e| &e.0).collect();
            if on_axis as u32 == half && flips.len() as u32 == half {
                return (SymmetryKind::Dihedral(half), frame_from(&a, flips[0]), Some(a));
            }
        }
    }
    // Not a group this tolerance can name (rotations from noise): keep the largest cyclic part.
    let on_main = elements.iter().filter(|e| parallel(&e.0, &main)).count() + 1;
    (SymmetryKind::Cyclic(on_main as u32), frame_from(&main, &perpendicular(&main)), Some(main))
}

/// The order of a turn by `angle` in a group of `n` rotations: the smallest divisor `k` of `n`
/// (Lagrange) with `angle` within 1.5° of some `2πj/k`. Rounding `2π/angle` would misname a
/// turn a little off, and any `k` up to `n` would let 105° of a C24 pass for 2/7 of a turn.
fn order_of(angle: f64, n: usize) -> u32 {
    let tol = 1.5f64.to_radians();
    for k in (2..=n as u32).filter(|k| n as u32 % k == 0) {
        let step = 2.0 * PI / f64::from(k);
        let j = (angle / step).round();
        if j >= 1.0 && (angle - j * step).abs() < tol.min(step / 3.0) && gcd(j as u32, k) == 1 {
            return k;
        }
    }
    n.max(2) as u32
}

fn gcd(a: u32, b: u32) -> u32 {
    if b == 0 {
        a
    } else {
        gcd(b, a % b)
    }
}

/// Area-weighted random surface samples, normalised to the centroid and bounding radius.
fn sample_surface(mesh: &Mesh, center: &Vector3<f64>, radius: f64, n: usize, colored: bool, seed: u64) -> Samples {
    let mut cdf = Vec::with_capacity(mesh.triangles.len());
    let mut acc = 0.0;
    for t in 0..mesh.triangles.len() {
        acc += mesh.triangle_area(t);
        cdf.push(acc);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x4d45_5348_5359_4d4d);
    let mut points = Vec::with_capacity(n);
    let mut normals = Vec::with_capacity(n);
    let mut colors = colored.then(|| Vec::with_capacity(n));
    for _ in 0..n {
        let x = rng.random::<f64>() * acc;
        let t = cdf.partition_point(|&c| c < x).min(cdf.len() - 1);
        let (mut a, mut b) = (rng.random::<f64>(), rng.random::<f64>());
        if a + b > 1.0 {
            a = 1.0 - a;
            b = 1.0 - b;
        }
        let w = [1.0 - a - b, a, b];
        let [p0, p1, p2] = mesh.corners(t);
        points.push((p0 * w[0] + p1 * w[1] + p2 * w[2] - center) / radius);
        normals.push((p1 - p0).cross(&(p2 - p0)).try_normalize(0.0).unwrap_or_else(Vector3::z));
        if let Some(c) = colors.as_mut() {
            c.push(mesh.color_at(t, w));
        }
    }
    Samples { points, normals, colors }
}

/// Points bucketed in cubic cells over `[−1, 1]³` (with a margin) for radius queries.
struct PointGrid {
    points: Vec<Vector3<f64>>,
    normals: Vec<Vector3<f64>>,
    colors: Option<Vec<[f32; 3]>>,
    cell: f64,
    dims: usize,
    starts: Vec<u32>,
    items: Vec<u32>,
}

impl PointGrid {
    const EXTENT: f64 = 1.05;

    fn new(samples: Samples, cell: f64) -> PointGrid {
        let dims = ((2.0 * Self::EXTENT / cell).ceil() as usize).clamp(1, 160);
        let cell = 2.0 * Self::EXTENT / dims as f64;
        let mut counts = vec![0u32; dims * dims * dims + 1];
        let keys: Vec<usize> = samples.points.iter().map(|p| Self::key(p, cell, dims)).collect();
        for &k in &keys {
            counts[k + 1] += 1;
        }
        for i in 1..counts.len() {
            counts[i] += counts[i - 1];
        }
        let mut fill = counts.clone();
        let mut items = vec![0u32; keys.len()];
        for (i, &k) in keys.iter().enumerate() {
            items[fill[k] as usize] = i as u32;
            fill[k] += 1;
        }
        PointGrid {
            points: samples.points,
            normals: samples.normals,
            colors: samples.colors,
            cell,
            dims,
            starts: counts,
            items,
        }
    }

    fn coord(v: f64, cell: f64, dims: usize) -> usize {
        (((v + Self::EXTENT) / cell).floor().max(0.0) as usize).min(dims - 1)
    }

    fn key(p: &Vector3<f64>, cell: f64, dims: usize) -> usize {
        let [x, y, z] = [p.x, p.y, p.z].map(|v| Self::coord(v, cell, dims));
        (x * dims + y) * dims + z
    }

    /// Calls `f(index, squared distance)` for every point within `radius` of `q` whose colour
    /// matches; stops when `f` returns `true`.
    fn visit(
        &self,
        q: &Vector3<f64>,
        radius: f64,
        color: Option<[f32; 3]>,
        ctol: f32,
        mut f: impl FnMut(usize, f64) -> bool,
    ) {
        let r2 = radius * radius;
        let lo = [q.x, q.y, q.z].map(|v| Self::coord(v - radius, self.cell, self.dims));
        let hi = [q.x, q.y, q.z].map(|v| Self::coord(v + radius, self.cell, self.dims));
        for x in lo[0]..=hi[0] {
            for y in lo[1]..=hi[1] {
                for z in lo[2]..=hi[2] {
                    let k = (x * self.dims + y) * self.dims + z;
                    for &i in &self.items[self.starts[k] as usize..self.starts[k + 1] as usize] {
                        let i = i as usize;
                        let d2 = (self.points[i] - q).norm_squared();
                        if d2 > r2 {
                            continue;
                        }
                        if let (Some(c), Some(cs)) = (color, &self.colors) {
                            if c.iter().zip(cs[i]).any(|(a, b)| (a - b).abs() > ctol) {
                                continue;
                            }
                        }
                        if f(i, d2) {
                            return;
                        }
                    }
                }
            }
        }
    }

    fn has_within(&self, q: &Vector3<f64>, radius: f64, color: Option<[f32; 3]>, ctol: f32) -> bool {
        let mut hit = false;
        self.visit(q, radius, color, ctol, |_, _| {
            hit = true;
            true
        });
        hit
    }

    fn nearest(&self, q: &Vector3<f64>, radius: f64, color: Option<[f32; 3]>, ctol: f32) -> Option<usize> {
        let mut best: Option<(usize, f64)> = None;
        self.visit(q, radius, color, ctol, |i, d2| {
            if best.is_none_or(|(_, b)| d2 < b) {
                best = Some((i, d2));
            }
            false
        });
        best.map(|b| b.0)
    }
}
