//! The eight solids in their object frames, the marks they carry, and the one
//! ray caster that both the rasteriser and the visibility-aware annotations use.
//!
//! Every solid has circumradius 1 about the object origin. The camera ray through
//! the image point `(x, y)` is the world line `(x, y, s)`; the camera looks down
//! −z, so the first surface point is the one with the largest `s`.

use nalgebra::{Matrix3, Rotation3, Vector3};

use crate::Shape;

/// Rounding slack when deciding whether a ray meets a face or cap; without it a
/// sample exactly on the seam between two surfaces could miss both.
const SEAM_EPS: f64 = 1e-9;
/// A plane whose normal has `|n_z|` below this is treated as seen edge-on.
const EDGE_ON_EPS: f64 = 1e-12;
/// A surface point is visible iff the first hit along its camera ray lies at
/// most this far in front of it (world units, the solid has circumradius 1).
const VISIBLE_EPS: f64 = 1e-7;

/// Cone apex height: the apex is `(0, 0, CONE_APEX)`.
const CONE_APEX: f64 = 1.0;
/// Depth of the cone's base disk below the origin (the origin is the circumcentre).
const CONE_BASE: f64 = 0.6;
/// Radius of the cone's base disk (height 1.6 = base diameter; circumradius 1).
const CONE_RADIUS: f64 = 0.8;
/// Cylinder radius (height equals diameter, circumradius 1).
const CYL_RADIUS: f64 = std::f64::consts::FRAC_1_SQRT_2;
/// Cylinder half-height.
const CYL_HALF_HEIGHT: f64 = std::f64::consts::FRAC_1_SQRT_2;
/// Height of the cylO dot's centre, which sits on the curved side at azimuth 0
/// (the +x side): half-way up the upper half, so the flip Rx(π) moves it.
const DOT_HEIGHT: f64 = 0.5 * CYL_HALF_HEIGHT;
/// The cylO dot is the side's points within this 3-D distance of its centre.
const DOT_RADIUS: f64 = 0.12;
/// Half-length (radians) of each of the two great-circle strokes of sphereX's
/// X, which is centred on the +z pole.
const X_HALF_LENGTH: f64 = 0.45;
/// Angular half-width (radians) of the X's strokes.
const X_HALF_WIDTH: f64 = 0.06;
/// Angular radius (radians) of the dot capping the end of the stroke along +(x+y).
const X_DOT_RADIUS: f64 = 0.12;

/// What a surface point is painted with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Paint {
    /// The neutral grey body.
    Body,
    /// The red face of tetX.
    RedFace,
    /// The red-brown dot of cylO, and the X and dot of sphereX.
    Mark,
}

/// A face plane `n · p ≤ h` of a convex polyhedron, with its paint.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Plane {
    pub(crate) normal: Vector3<f64>,
    pub(crate) offset: f64,
    pub(crate) paint: Paint,
}

/// A solid in its object frame.
#[derive(Debug, Clone)]
pub(crate) enum Solid {
    /// Convex polyhedron given by its face planes and its vertices.
    Polyhedron {
        /// Face planes, outward normals.
        faces: Vec<Plane>,
        /// Corners, on the unit sphere.
        vertices: Vec<Vector3<f64>>,
    },
    /// Apex `(0,0,CONE_APEX)`, base disk at `z = −CONE_BASE`, radius `CONE_RADIUS`.
    Cone,
    /// Axis z, `|z| ≤ CYL_HALF_HEIGHT`, radius `CYL_RADIUS`; `dot` adds the cylO mark.
    Cylinder { dot: bool },
    /// Unit sphere; `marks` adds the sphereX X and dot.
    Sphere { marks: bool },
}

/// SYMSOL's tetrahedron (so3-grid's frame: alternate cube corners turned by
/// Rz(π/4)), on the unit sphere; vertex 0 is Rz(π/4)·(1,1,1)/√3.
pub(crate) fn tetrahedron_vertices() -> Vec<Vector3<f64>> {
    unit(so3_grid::symmetry::tetrahedron_vertices())
}

/// The axis-aligned cube's corners on the unit sphere.
pub(crate) fn cube_vertices() -> Vec<Vector3<f64>> {
    unit(so3_grid::symmetry::cube_vertices())
}

/// The icosahedron with vertices the cyclic permutations of `(0, ±1, ±φ)`, normalised.
pub(crate) fn icosahedron_vertices() -> Vec<Vector3<f64>> {
    unit(so3_grid::symmetry::icosahedron_vertices())
}

fn unit(v: Vec<Vector3<f64>>) -> Vec<Vector3<f64>> {
    v.into_iter().map(|p| p.normalize()).collect()
}

/// The cyclic permutations of `(0, ±a, ±b)`, normalised (12 points).
fn cyclic_sign_family(a: f64, b: f64) -> Vec<Vector3<f64>> {
    let mut v = Vec::with_capacity(12);
    for sa in [-1.0, 1.0] {
        for sb in [-1.0, 1.0] {
            let base = [0.0, sa * a, sb * b];
            for shift in 0..3 {
                v.push(Vector3::new(base[shift % 3], base[(shift + 1) % 3], base[(shift + 2) % 3]).normalize());
            }
        }
    }
    v
}

/// Planes with the given outward unit normals, each pushed out to touch `vertices`.
fn planes(normals: &[Vector3<f64>], vertices: &[Vector3<f64>]) -> Vec<Plane> {
    normals
        .iter()
        .map(|n| Plane {
            normal: *n,
            offset: vertices.iter().map(|v| n.dot(v)).fold(f64::MIN, f64::max),
            paint: Paint::Body,
        })
        .collect()
}

/// Index of the red face of tetX in `Solid::Polyhedron` for `Shape::TetX`: the
/// face opposite the first vertex, Rz(π/4)·(1,1,1)/√3.
pub(crate) const TETX_RED_FACE: usize = 0;

impl Solid {
    /// The solid (and marks) of a SYMSOL shape.
    pub(crate) fn of(shape: Shape) -> Solid {
        match shape {
            Shape::Tet | Shape::TetX => {
                let v = tetrahedron_vertices();
                let normals: Vec<_> = v.iter().map(|p| -p).collect();
                let mut faces = planes(&normals, &v);
                if shape == Shape::TetX {
                    faces[TETX_RED_FACE].paint = Paint::RedFace;
                }
                Solid::Polyhedron { faces, vertices: v }
            }
            Shape::Cube => {
                let normals: Vec<_> = (0..6)
                    .map(|i| {
                        let mut n = Vector3::zeros();
                        n[i % 3] = if i < 3 { 1.0 } else { -1.0 };
                        n
                    })
                    .collect();
                let vertices = cube_vertices();
                Solid::Polyhedron { faces: planes(&normals, &vertices), vertices }
            }
            Shape::Icosa => {
                // Face normals of the icosahedron are the dodecahedron's vertices.
                let phi = (1.0 + 5f64.sqrt()) / 2.0;
                let mut normals: Vec<_> = cube_vertices();
                normals.extend(cyclic_sign_family(phi, 1.0 / phi));
                let vertices = icosahedron_vertices();
                Solid::Polyhedron { faces: planes(&normals, &vertices), vertices }
            }
            Shape::Cone => Solid::Cone,
            Shape::Cyl => Solid::Cylinder { dot: false },
            Shape::CylO => Solid::Cylinder { dot: true },
            Shape::SphereX => Solid::Sphere { marks: true },
        }
    }
}

/// The first surface met by a camera ray: its depth along the ray and which
/// surface it is (face index; cone: 0 base, 1 side; cylinder: 0 bottom cap,
/// 1 top cap, 2 side; sphere: 0).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Hit {
    pub(crate) depth: f64,
    pub(crate) surface: u32,
}

/// A front-facing or back-facing polyhedron plane in world coordinates, as the
/// depth `s = a + b·x + c·y` at which the camera ray through `(x, y)` meets it.
#[derive(Debug, Clone, Copy)]
struct DepthPlane {
    a: f64,
    b: f64,
    c: f64,
    face: u32,
}

/// A solid placed by a rotation: what the ray caster needs per image.
#[derive(Debug, Clone)]
pub(crate) struct Posed<'a> {
    solid: &'a Solid,
    /// R: object → world.
    r: Matrix3<f64>,
    /// Rᵀ: world → object.
    rt: Matrix3<f64>,
    /// The camera direction (world +z) in object coordinates, Rᵀ·e_z.
    view: Vector3<f64>,
    front: Vec<DepthPlane>,
    back: Vec<DepthPlane>,
    /// Planes seen edge-on: `(n_x, n_y, h)` with `n_x·x + n_y·y ≤ h`.
    edge_on: Vec<(f64, f64, f64)>,
}

impl<'a> Posed<'a> {
    /// Places `solid` with rotation `r` (object → world).
    pub(crate) fn new(solid: &'a Solid, r: &Rotation3<f64>) -> Posed<'a> {
        let rt = r.matrix().transpose();
        let view = rt.column(2).into_owned();
        let mut front = Vec::new();
        let mut back = Vec::new();
        let mut edge_on = Vec::new();
        if let Solid::Polyhedron { faces, .. } = solid {
            for (face, p) in faces.iter().enumerate() {
                let n = r * p.normal;
                if n.z.abs() <= EDGE_ON_EPS {
                    edge_on.push((n.x, n.y, p.offset));
                    continue;
                }
                let dp = DepthPlane { a: p.offset / n.z, b: -n.x / n.z, c: -n.y / n.z, face: face as u32 };
                if n.z > 0.0 {
                    front.push(dp);
                } else {
                    back.push(dp);
                }
            }
        }
        Posed { solid, r: *r.matrix(), rt, view, front, back, edge_on }
    }

    /// A world vector in object coordinates.
    pub(crate) fn to_object(&self, world: &Vector3<f64>) -> Vector3<f64> {
        self.rt * world
    }

    /// World positions of the points where the silhouette can have a sharp
    /// corner (polyhedron vertices, the cone's apex): pixels holding one are
    /// always supersampled, since a tip can poke into a pixel between its corners.
    pub(crate) fn corners(&self) -> Vec<Vector3<f64>> {
        match self.solid {
            Solid::Polyhedron { vertices, .. } => vertices.iter().map(|p| self.r * p).collect(),
            Solid::Cone => vec![self.r * Vector3::new(0.0, 0.0, CONE_APEX)],
            _ => Vec::new(),
        }
    }

    /// The first surface on the camera ray through world `(x, y)`.
    #[inline]
    pub(crate) fn hit(&self, x: f64, y: f64) -> Option<Hit> {
        match self.solid {
            Solid::Polyhedron { .. } => self.hit_polyhedron(x, y),
            Solid::Cone => self.hit_cone(x, y),
            Solid::Cylinder { .. } => self.hit_cylinder(x, y),
            Solid::Sphere { .. } => {
                let d2 = x * x + y * y;
                (d2 <= 1.0).then(|| Hit { depth: (1.0 - d2).sqrt(), surface: 0 })
            }
        }
    }

    /// Outward unit normal (object coordinates) and paint at the hit `h` of the
    /// ray through `(x, y)`.
    #[inline]
    pub(crate) fn surface(&self, x: f64, y: f64, h: &Hit) -> (Vector3<f64>, Paint) {
        match self.solid {
            Solid::Polyhedron { faces, .. } => {
                let f = &faces[h.surface as usize];
                (f.normal, f.paint)
            }
            Solid::Cone => match h.surface {
                0 => (-Vector3::z(), Paint::Body),
                _ => {
                    let p = self.origin(x, y) + h.depth * self.view;
                    let k = CONE_RADIUS / (CONE_APEX + CONE_BASE);
                    let n = Vector3::new(p.x, p.y, k * k * (CONE_APEX - p.z));
                    let len = n.norm();
                    (if len > 0.0 { n / len } else { Vector3::z() }, Paint::Body)
                }
            },
            Solid::Cylinder { dot } => match h.surface {
                0 => (-Vector3::z(), Paint::Body),
                1 => (Vector3::z(), Paint::Body),
                _ => {
                    let p = self.origin(x, y) + h.depth * self.view;
                    let paint = if *dot && (p - cyl_dot_centre()).norm_squared() <= DOT_RADIUS * DOT_RADIUS {
                        Paint::Mark
                    } else {
                        Paint::Body
                    };
                    (Vector3::new(p.x, p.y, 0.0) / CYL_RADIUS, paint)
                }
            },
            Solid::Sphere { marks } => {
                let n = self.rt * Vector3::new(x, y, h.depth);
                let paint = if *marks && on_sphere_marks(&n) { Paint::Mark } else { Paint::Body };
                (n, paint)
            }
        }
    }

    #[inline]
    fn hit_polyhedron(&self, x: f64, y: f64) -> Option<Hit> {
        for &(nx, ny, h) in &self.edge_on {
            if nx * x + ny * y > h {
                return None;
            }
        }
        let mut top = f64::INFINITY;
        let mut face = u32::MAX;
        for p in &self.front {
            let s = p.a + p.b * x + p.c * y;
            if s < top {
                top = s;
                face = p.face;
            }
        }
        for p in &self.back {
            if p.a + p.b * x + p.c * y > top {
                return None;
            }
        }
        (face != u32::MAX).then_some(Hit { depth: top, surface: face })
    }

    /// The ray in object coordinates is `origin(x, y) + s·view`.
    #[inline]
    fn origin(&self, x: f64, y: f64) -> Vector3<f64> {
        Vector3::new(
            self.rt[(0, 0)] * x + self.rt[(0, 1)] * y,
            self.rt[(1, 0)] * x + self.rt[(1, 1)] * y,
            self.rt[(2, 0)] * x + self.rt[(2, 1)] * y,
        )
    }

    /// The solid is convex, so a ray crosses its boundary at most twice (or
    /// along a flat piece): the first surface is the deepest valid crossing.
    #[inline]
    fn hit_cone(&self, x: f64, y: f64) -> Option<Hit> {
        let o = self.origin(x, y);
        let w = self.view;
        let mut best: Option<Hit> = None;
        let mut offer = |depth: f64, surface: u32| {
            if best.is_none_or(|b| depth > b.depth) {
                best = Some(Hit { depth, surface });
            }
        };
        if w.z.abs() > EDGE_ON_EPS {
            let s = (-CONE_BASE - o.z) / w.z;
            let p = o + s * w;
            if p.x * p.x + p.y * p.y <= CONE_RADIUS * CONE_RADIUS * (1.0 + SEAM_EPS) {
                offer(s, 0);
            }
        }
        // Side: x² + y² = k²(apex − z)² with −base ≤ z ≤ apex.
        let k = CONE_RADIUS / (CONE_APEX + CONE_BASE);
        let k2 = k * k;
        let c0 = CONE_APEX - o.z;
        let qa = w.x * w.x + w.y * w.y - k2 * w.z * w.z;
        let qb = o.x * w.x + o.y * w.y + k2 * c0 * w.z;
        let qc = o.x * o.x + o.y * o.y - k2 * c0 * c0;
        for s in quadratic_roots(qa, qb, qc) {
            let z = o.z + s * w.z;
            if (-CONE_BASE - SEAM_EPS..=CONE_APEX + SEAM_EPS).contains(&z) {
                offer(s, 1);
            }
        }
        best
    }

    #[inline]
    fn hit_cylinder(&self, x: f64, y: f64) -> Option<Hit> {
        let o = self.origin(x, y);
        let w = self.view;
        let r2 = CYL_RADIUS * CYL_RADIUS;
        let mut best: Option<Hit> = None;
        let mut offer = |depth: f64, surface: u32| {
            if best.is_none_or(|b| depth > b.depth) {
                best = Some(Hit { depth, surface });
            }
        };
        if w.z.abs() > EDGE_ON_EPS {
            for (surface, cap) in [(0, -CYL_HALF_HEIGHT), (1, CYL_HALF_HEIGHT)] {
                let s = (cap - o.z) / w.z;
                let p = o + s * w;
                if p.x * p.x + p.y * p.y <= r2 * (1.0 + SEAM_EPS) {
                    offer(s, surface);
                }
            }
        }
        let qa = w.x * w.x + w.y * w.y;
        let qb = o.x * w.x + o.y * w.y;
        let qc = o.x * o.x + o.y * o.y - r2;
        for s in quadratic_roots(qa, qb, qc) {
            if (o.z + s * w.z).abs() <= CYL_HALF_HEIGHT + SEAM_EPS {
                offer(s, 2);
            }
        }
        best
    }

    /// Where the surface point `p` (object coordinates, on the solid) appears,
    /// if it is the first thing the camera sees along its ray: the rasteriser's
    /// own depth test, so a mark counts as visible exactly when it is drawn.
    #[inline]
    pub(crate) fn sees(&self, p: &Vector3<f64>) -> Option<Vector3<f64>> {
        let world = self.r * p;
        let hit = self.hit(world.x, world.y)?;
        (hit.depth <= world.z + VISIBLE_EPS).then_some(world)
    }
}

/// Real roots of `a s² + 2 b s + c = 0` (the linear case when `a ≈ 0`).
#[inline]
fn quadratic_roots(a: f64, b: f64, c: f64) -> impl Iterator<Item = f64> {
    let mut roots = [f64::NAN; 2];
    if a.abs() > 1e-14 {
        let disc = b * b - a * c;
        if disc >= 0.0 {
            let sq = disc.sqrt();
            roots = [(-b + sq) / a, (-b - sq) / a];
        }
    } else if b.abs() > 1e-14 {
        roots[0] = -c / (2.0 * b);
    }
    roots.into_iter().filter(|s| s.is_finite())
}

/// The centre of the X and its two stroke directions (unit tangents at the pole).
fn x_frame() -> (Vector3<f64>, [Vector3<f64>; 2]) {
    let s = std::f64::consts::FRAC_1_SQRT_2;
    (Vector3::z(), [Vector3::new(s, s, 0.0), Vector3::new(s, -s, 0.0)])
}

/// The centre of the cylO dot, on the curved side at azimuth 0.
fn cyl_dot_centre() -> Vector3<f64> {
    Vector3::new(CYL_RADIUS, 0.0, DOT_HEIGHT)
}

/// The mirror symmetry `P` of `shape`'s solid, marks included, row-major: the reflection
/// across the plane through the z axis and a horizontal direction `a`, `P = 2·a·aᵀ − I` on
/// x and y. Every solid here is symmetric about such a plane: for the unmarked solids and
/// tetX it is `x = 0` (`a` = y; the tetrahedra's frames are the cube corners' turned by
/// `Rz(π/4)`, which turns their mirror plane `x = y` into `x = 0`, and tetX's red face is
/// opposite a vertex with `x = 0`); the marked cylO and sphereX need the plane through
/// their dot, which the marks' own constants give here.
pub(crate) fn mirror_symmetry(shape: Shape) -> [f64; 9] {
    let dot = match shape {
        Shape::CylO => cyl_dot_centre(),
        Shape::SphereX => x_dot_centre(),
        _ => Vector3::y(),
    };
    let a = Vector3::new(dot.x, dot.y, 0.0).normalize();
    [2.0 * a.x * a.x - 1.0, 2.0 * a.x * a.y, 0.0, 2.0 * a.x * a.y, 2.0 * a.y * a.y - 1.0, 0.0, 0.0, 0.0, 1.0]
}

/// The centre of the sphereX dot: the end of the first stroke.
fn x_dot_centre() -> Vector3<f64> {
    let (c, u) = x_frame();
    c * X_HALF_LENGTH.cos() + u[0] * X_HALF_LENGTH.sin()
}

/// Whether the unit vector `q` lies on the X or the dot of sphereX.
fn on_sphere_marks(q: &Vector3<f64>) -> bool {
    let (c, u) = x_frame();
    let along_pole = q.dot(&c);
    if along_pole <= 0.0 {
        return false;
    }
    if q.dot(&x_dot_centre()) >= X_DOT_RADIUS.cos() {
        return true;
    }
    let (sin_w, tan_l) = (X_HALF_WIDTH.sin(), X_HALF_LENGTH.tan());
    u.iter().any(|t| {
        let across = q.dot(&c.cross(t));
        across.abs() <= sin_w && q.dot(t).abs() <= tan_l * along_pole
    })
}

/// Outline points sit this fraction of the way out to the mark's edge, so that
/// the rasteriser paints them as the mark despite rounding.
const RIM_INSET: f64 = 0.97;

/// Points (object coordinates, on the surface) that stand for a shape's marks
/// in the visibility test: a mark counts as hidden iff all its points are.
/// Empty for unmarked shapes. The sets are closed under each mark's own
/// symmetries (the red face's 3-fold turn), so a symmetry permutes them.
pub(crate) fn mark_points(shape: Shape) -> Vec<Vector3<f64>> {
    match shape {
        Shape::TetX => {
            // Interior points of the red face (opposite vertex 0): corners and
            // edge midpoints pulled 10 % towards the centroid, and the centroid;
            // boundary points would be shared with the neighbouring faces.
            let v = tetrahedron_vertices();
            let corners = [v[1], v[2], v[3]];
            let centroid = (v[1] + v[2] + v[3]) / 3.0;
            let mut pts = vec![centroid];
            for i in 0..3 {
                let mid = (corners[i] + corners[(i + 1) % 3]) / 2.0;
                pts.push(centroid + 0.9 * (corners[i] - centroid));
                pts.push(centroid + 0.9 * (mid - centroid));
            }
            pts
        }
        Shape::CylO => {
            // The dot's centre and 32 points on its rim (on the curved side, at
            // 3-D distance RIM_INSET·DOT_RADIUS from the centre).
            let mut pts = vec![Vector3::new(CYL_RADIUS, 0.0, DOT_HEIGHT)];
            for k in 0..32 {
                let psi = std::f64::consts::TAU * k as f64 / 32.0;
                let chord = RIM_INSET * DOT_RADIUS * psi.cos();
                let phi = 2.0 * (chord / (2.0 * CYL_RADIUS)).asin();
                pts.push(Vector3::new(
                    CYL_RADIUS * phi.cos(),
                    CYL_RADIUS * phi.sin(),
                    DOT_HEIGHT + RIM_INSET * DOT_RADIUS * psi.sin(),
                ));
            }
            pts
        }
        Shape::SphereX => {
            // The X's centre first (it is the point most often seen), then each
            // stroke's centre line and both edges at 9 stations, then the dot's
            // rim at 16 points and its centre.
            let (c, u) = x_frame();
            let mut pts = vec![c];
            for t in &u {
                let across = c.cross(t);
                for i in 0..9 {
                    let a = RIM_INSET * X_HALF_LENGTH * (2.0 * i as f64 / 8.0 - 1.0);
                    let centre = c * a.cos() + t * a.sin();
                    for w in [-X_HALF_WIDTH, 0.0, X_HALF_WIDTH].map(|w| RIM_INSET * w) {
                        pts.push((centre * w.cos() + across * w.sin()).normalize());
                    }
                }
            }
            let d = x_dot_centre();
            let e1 = d.cross(&c).normalize();
            let e2 = d.cross(&e1);
            for k in 0..16 {
                let psi = std::f64::consts::TAU * k as f64 / 16.0;
                let dir = e1 * psi.cos() + e2 * psi.sin();
                let rim = RIM_INSET * X_DOT_RADIUS;
                pts.push(d * rim.cos() + dir * rim.sin());
            }
            pts.push(d);
            pts
        }
        _ => Vec::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use so3_grid::SymmetryGroup;

    fn vertices(shape: Shape) -> Vec<Vector3<f64>> {
        match shape {
            Shape::Tet | Shape::TetX => tetrahedron_vertices(),
            Shape::Cube => cube_vertices(),
            _ => icosahedron_vertices(),
        }
    }

    #[test]
    fn polyhedra_faces_touch_the_right_vertices() {
        for (shape, faces, per_face) in [(Shape::Tet, 4, 3), (Shape::Cube, 6, 4), (Shape::Icosa, 20, 3)] {
            let Solid::Polyhedron { faces: planes, .. } = Solid::of(shape) else { panic!("{shape:?} is a polyhedron") };
            assert_eq!(planes.len(), faces);
            let v = vertices(shape);
            for p in &planes {
                assert!((p.normal.norm() - 1.0).abs() < 1e-12);
                assert!(v.iter().all(|q| p.normal.dot(q) <= p.offset + 1e-12));
                let on = v.iter().filter(|q| (p.normal.dot(q) - p.offset).abs() < 1e-9).count();
                assert_eq!(on, per_face, "{shape:?}");
            }
        }
    }

    #[test]
    fn symsol_groups_map_each_polyhedron_onto_itself() {
        for (shape, name) in [(Shape::Tet, "tet"), (Shape::Cube, "cube"), (Shape::Icosa, "icosa")] {
            let v = vertices(shape);
            for s in SymmetryGroup::symsol(name).unwrap().elements() {
                for p in &v {
                    let q = s * p;
                    assert!(v.iter().any(|w| (w - q).norm() < 1e-9), "{shape:?}");
                }
            }
        }
    }

    #[test]
    fn every_solid_has_circumradius_one() {
        for shape in [Shape::Tet, Shape::Cube, Shape::Icosa] {
            assert!(vertices(shape).iter().all(|v| (v.norm() - 1.0).abs() < 1e-12));
        }
        assert!((CONE_APEX - 1.0).abs() < 1e-12);
        assert!((CONE_RADIUS.hypot(CONE_BASE) - 1.0).abs() < 1e-12);
        assert!((CYL_RADIUS.hypot(CYL_HALF_HEIGHT) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn mark_points_lie_on_their_marks() {
        for shape in [Shape::TetX, Shape::CylO, Shape::SphereX] {
            let solid = Solid::of(shape);
            let pts = mark_points(shape);
            assert!(pts.len() > 5);
            for p in &pts {
                // Turn the point's outward normal to the camera and look at it.
                let n = match shape {
                    Shape::TetX => -tetrahedron_vertices()[0],
                    Shape::CylO => Vector3::new(p.x, p.y, 0.0),
                    _ => *p,
                };
                let r = Rotation3::rotation_between(&n, &Vector3::z()).unwrap();
                let posed = Posed::new(&solid, &r);
                let w = posed.sees(p).expect("a point facing the camera is seen");
                let hit = posed.hit(w.x, w.y).unwrap();
                assert!((hit.depth - w.z).abs() < 1e-9, "{shape:?}: point on the surface");
                assert_ne!(posed.surface(w.x, w.y, &hit).1, Paint::Body, "{shape:?}: {p:?}");
                // Turned away, the same point is hidden.
                let away = Rotation3::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI) * r;
                assert!(Posed::new(&solid, &away).sees(p).is_none(), "{shape:?}: {p:?}");
            }
        }
    }
}
