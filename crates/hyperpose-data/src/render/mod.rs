//! A software renderer for the eight SYMSOL solids, with exact and
//! visibility-aware equivalent-rotation annotations.
//!
//! Camera: orthographic, looking down the world −z axis from +z. Image columns
//! run along world +x, image rows along world −y (row 0 at the top). The frame
//! spans `[−1/scale, 1/scale]²` in world units and every solid has circumradius 1
//! about the origin, so its bounding sphere covers `scale` (default 0.64) of the
//! frame's width. A rotation `R` maps object to world coordinates (active,
//! column vectors): the object point `p` is drawn where `R·p` projects.
//!
//! Shading: grey Lambertian, `ambient + diffuse·max(0, n·L)` with a fixed world
//! light direction `L`; flat per face for the polyhedra (their normals are
//! constant), smooth per sample for the cone, cylinder and sphere. Pixels on an
//! edge (silhouette, face boundary, mark outline) average `supersample²`
//! samples on a regular grid, which anti-aliases them; pixels inside one
//! surface are shaded from their centre. See `docs/renderer.md` for the frames, the marks
//! and how the visibility-aware annotations are discretised.
//!
//! ```
//! use hyperpose_data::{render, Shape};
//! use nalgebra::Rotation3;
//!
//! let r = Rotation3::from_euler_angles(0.3, -0.2, 1.1);
//! let img = render::render(Shape::Cube, &r, 64);
//! assert_eq!(img.dimensions(), (64, 64));
//! assert_eq!(img.get_pixel(0, 0).0, [255, 255, 255]); // white background
//! // The cube's 24 symmetries, the rendering rotation first.
//! let eq = render::equivalent_rotations(Shape::Cube, &r);
//! assert_eq!(eq.len(), 24);
//! assert_eq!(eq[0], r);
//! ```

mod solids;

use std::sync::OnceLock;

use nalgebra::{Rotation3, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use so3_grid::{HopfGrid, SymmetryGroup};

use crate::{Example, Shape};
use solids::{mark_points, Paint, Posed, Solid};

/// Colour of the cylO dot and the sphereX marks as seen on a surface facing the
/// camera (the reference's ≈ RGB 190, 75, 34).
const MARK_RGB: [f64; 3] = [190.0 / 255.0, 75.0 / 255.0, 34.0 / 255.0];
/// Colour of tetX's red face as seen facing the camera.
const RED_FACE_RGB: [f64; 3] = [200.0 / 255.0, 30.0 / 255.0, 30.0 / 255.0];
/// Two marked poses render the same marks iff their visible mark points match
/// to this distance (world units; the solid has circumradius 1).
const SAME_MARK_TOL: f64 = 1e-6;
/// Domain tag in the seed of `synthetic_example`'s random generator.
const SEED_TAG: [u8; 8] = *b"SYMSOLr1";

/// Errors from building a [`Renderer`] with unusable options.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    /// `supersample` must be 1..=16.
    #[error("render option supersample = {0}: must be between 1 and 16")]
    Supersample(u32),
    /// `scale` must be in (0, 1] so the solid stays inside the frame.
    #[error("render option scale = {0}: must be in (0, 1] so the solid fits the frame")]
    Scale(f64),
    /// The light direction must be finite and non-zero.
    #[error("render option light_dir = {0:?}: must be finite and non-zero")]
    Light([f64; 3]),
    /// Shading coefficients must be finite and non-negative.
    #[error("render option {name} = {value}: must be finite and non-negative")]
    Shading {
        /// Which coefficient.
        name: &'static str,
        /// Its value.
        value: f64,
    },
    /// The Hopf grid level for sphereX annotations is out of range.
    #[error("render option sphere_grid_level = {level}: {reason}")]
    GridLevel {
        /// The requested level.
        level: u32,
        /// What so3-grid said.
        reason: String,
    },
}

/// Knobs of the renderer; [`RenderOptions::default`] is what the free functions use.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderOptions {
    /// Samples per pixel along each axis (the pixel averages `supersample²`).
    pub supersample: u32,
    /// Background colour.
    pub background: [u8; 3],
    /// Direction towards the light, world coordinates (normalised on use).
    pub light_dir: [f64; 3],
    /// Intensity of a surface facing away from the light.
    pub ambient: f64,
    /// Added intensity of a surface facing the light.
    pub diffuse: f64,
    /// Fraction of the frame width covered by the solid's bounding sphere.
    pub scale: f64,
    /// Supersample only pixels on an edge (corners disagree, or a silhouette
    /// tip inside); `false` supersamples every pixel (slower, the reference).
    pub adaptive: bool,
    /// Level of the [`HopfGrid`] that discretises sphereX's symmetries
    /// (72·8^level candidates).
    pub sphere_grid_level: u32,
}

impl Default for RenderOptions {
    fn default() -> Self {
        RenderOptions {
            supersample: 3,
            background: [255, 255, 255],
            light_dir: [0.40, 0.50, 0.77],
            ambient: 0.24,
            diffuse: 0.57,
            scale: 0.64,
            adaptive: true,
            sphere_grid_level: 2,
        }
    }
}

/// A configured renderer: the solids, the lighting and the sphereX candidate grid.
#[derive(Debug, Clone)]
pub struct Renderer {
    options: RenderOptions,
    light: Vector3<f64>,
    /// Reflectance per [`Paint`]: grey body, red face, red-brown mark.
    albedo: [[f64; 3]; 3],
    solids: Vec<Solid>,
    sphere_grid: Vec<Rotation3<f64>>,
}

impl Renderer {
    /// Builds a renderer, checking the options.
    pub fn new(options: RenderOptions) -> Result<Renderer, RenderError> {
        if !(1..=16).contains(&options.supersample) {
            return Err(RenderError::Supersample(options.supersample));
        }
        if !(options.scale > 0.0 && options.scale <= 1.0) {
            return Err(RenderError::Scale(options.scale));
        }
        let light = Vector3::from(options.light_dir);
        if !light.iter().all(|v| v.is_finite()) || light.norm() == 0.0 {
            return Err(RenderError::Light(options.light_dir));
        }
        for (name, value) in [("ambient", options.ambient), ("diffuse", options.diffuse)] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(RenderError::Shading { name, value });
            }
        }
        let grid = HopfGrid::new(options.sphere_grid_level)
            .map_err(|e| RenderError::GridLevel { level: options.sphere_grid_level, reason: e.to_string() })?;
        let light = light.normalize();
        // Marks are given as the colour a surface facing the camera shows.
        let facing = options.ambient + options.diffuse * light.z.max(0.0);
        let albedo = |rgb: [f64; 3]| rgb.map(|c| if facing > 0.0 { c / facing } else { c });
        Ok(Renderer {
            light,
            albedo: [[1.0; 3], albedo(RED_FACE_RGB), albedo(MARK_RGB)],
            solids: Shape::ALL.iter().map(|&s| Solid::of(s)).collect(),
            sphere_grid: grid.rotations(),
            options,
        })
    }

    /// The options this renderer was built with.
    pub fn options(&self) -> &RenderOptions {
        &self.options
    }

    /// Renders `shape` under `rotation` into a `size`×`size` image.
    ///
    /// Every pixel corner is ray cast once and keyed by the surface and paint it
    /// sees. A pixel whose four corners agree (and that holds no silhouette
    /// tip) lies inside one surface and is shaded from its centre; any other
    /// pixel averages `supersample²` samples on a regular grid.
    pub fn render(&self, shape: Shape, rotation: &Rotation3<f64>, size: u32) -> image::RgbImage {
        let n = size as usize;
        let background = self.options.background;
        let mut buf = Vec::with_capacity(n * n * 3);
        for _ in 0..n * n {
            buf.extend_from_slice(&background);
        }
        if n == 0 {
            return image::RgbImage::new(0, 0);
        }
        let posed = Posed::new(&self.solids[shape as usize], rotation);
        let light = posed.to_object(&self.light);
        let bg = background.map(|c| c as f64 / 255.0);
        let half = 1.0 / self.options.scale;
        let px = 2.0 * half / n as f64;
        let shade = |x: f64, y: f64| -> Option<([f64; 3], u32)> {
            let h = posed.hit(x, y)?;
            let (normal, paint) = posed.surface(x, y, &h);
            let k = self.intensity(normal.dot(&light));
            let a = self.albedo[paint as usize];
            Some((a.map(|c| (c * k).min(1.0)), (h.surface << 2) | paint as u32))
        };

        // Which surface each pixel corner sees; the solid lies in the unit disk.
        const MISS: u32 = u32::MAX;
        let m = n + 1;
        let mut keys = vec![MISS; m * m];
        for cr in 0..m {
            let y = half - cr as f64 * px;
            if y.abs() > 1.0 {
                continue;
            }
            for cc in 0..m {
                let x = -half + cc as f64 * px;
                if x * x + y * y <= 1.0 {
                    if let Some((_, key)) = shade(x, y) {
                        keys[cr * m + cc] = key;
                    }
                }
            }
        }
        let mut tips = vec![false; n * n];
        for v in posed.corners() {
            let (c, r) = (((v.x + half) / px).floor(), ((half - v.y) / px).floor());
            if c >= 0.0 && r >= 0.0 && (c as usize) < n && (r as usize) < n {
                tips[r as usize * n + c as usize] = true;
            }
        }

        // Edge pixels: corners disagree or a tip lies inside. Their neighbours are
        // supersampled too, which catches features (a stroke's rounded end, a
        // sliver face) that cross a pixel between its corners.
        let mut edge = vec![!self.options.adaptive; n * n];
        for row in 0..n {
            for col in 0..n {
                let k = keys[row * m + col];
                if k != keys[row * m + col + 1]
                    || k != keys[(row + 1) * m + col]
                    || k != keys[(row + 1) * m + col + 1]
                    || tips[row * n + col]
                {
                    for r in row.saturating_sub(1)..(row + 2).min(n) {
                        for c in col.saturating_sub(1)..(col + 2).min(n) {
                            edge[r * n + c] = true;
                        }
                    }
                }
            }
        }

        let ss = self.options.supersample as usize;
        let sub = px / ss as f64;
        let inv_samples = 1.0 / (ss * ss) as f64;
        for row in 0..n {
            for col in 0..n {
                let uniform = !edge[row * n + col];
                if uniform && keys[row * m + col] == MISS {
                    continue;
                }
                let x_left = -half + col as f64 * px;
                let y_top = half - row as f64 * px;
                let rgb = if uniform {
                    shade(x_left + 0.5 * px, y_top - 0.5 * px).map_or(bg, |(c, _)| c)
                } else {
                    let mut acc = [0.0f64; 3];
                    for j in 0..ss {
                        let y = y_top - (j as f64 + 0.5) * sub;
                        for i in 0..ss {
                            let x = x_left + (i as f64 + 0.5) * sub;
                            let c = shade(x, y).map_or(bg, |(c, _)| c);
                            for (s, v) in acc.iter_mut().zip(c) {
                                *s += v;
                            }
                        }
                    }
                    acc.map(|s| s * inv_samples)
                };
                let o = (row * n + col) * 3;
                for (dst, v) in buf[o..o + 3].iter_mut().zip(rgb) {
                    *dst = (v * 255.0).round().clamp(0.0, 255.0) as u8;
                }
            }
        }
        image::RgbImage::from_raw(size, size, buf).expect("buffer holds size·size·3 bytes by construction")
    }

    /// Shading intensity for `cos` = n·L.
    #[inline]
    fn intensity(&self, cos: f64) -> f64 {
        self.options.ambient + self.options.diffuse * cos.max(0.0)
    }

    /// Whether any of `shape`'s marks (tetX's red face, cylO's dot, sphereX's X
    /// and dot) is visible under `rotation`; `false` for unmarked shapes.
    pub fn marks_visible(&self, shape: Shape, rotation: &Rotation3<f64>) -> bool {
        !self.visible_marks(shape, rotation, None).unwrap_or_default().is_empty()
    }

    /// World positions of the visible mark points of `shape` under `r`. With
    /// `target`, gives up (None) as soon as the result cannot equal `target`.
    fn visible_marks(
        &self,
        shape: Shape,
        r: &Rotation3<f64>,
        target: Option<&[Vector3<f64>]>,
    ) -> Option<Vec<Vector3<f64>>> {
        let posed = Posed::new(&self.solids[shape as usize], r);
        let mut seen = Vec::new();
        for p in marks_of(shape) {
            if let Some(w) = posed.sees(p) {
                if let Some(t) = target {
                    if seen.len() == t.len() || !t.iter().any(|q| (q - w).norm() <= SAME_MARK_TOL) {
                        return None;
                    }
                }
                seen.push(w);
            }
        }
        match target {
            Some(t) if t.len() != seen.len() => None,
            _ => Some(seen),
        }
    }

    /// All rotations that render the same image as `rotation`, `rotation` first.
    ///
    /// Unmarked solids: `R·S` for every `S` of the SYMSOL group (12, 24, 60; 360
    /// for the cone and 720 for the cylinder at 1° steps). Marked solids: the
    /// candidates `R·S` (tetX: the 12 tetrahedral `S`; cylO: the 720 cylinder
    /// `S`; sphereX: `S` on the Hopf grid of `sphere_grid_level`) whose visible
    /// mark points coincide with those of `R` — both empty when the marks are
    /// hidden in both.
    pub fn equivalent_rotations(&self, shape: Shape, rotation: &Rotation3<f64>) -> Vec<Rotation3<f64>> {
        let candidates: &[Rotation3<f64>] = match shape {
            Shape::SphereX => &self.sphere_grid,
            _ => group_of(shape),
        };
        let mut out = Vec::with_capacity(candidates.len());
        out.push(*rotation);
        let marked = matches!(shape, Shape::TetX | Shape::CylO | Shape::SphereX);
        let reference = if marked { self.visible_marks(shape, rotation, None).unwrap_or_default() } else { Vec::new() };
        for s in candidates {
            if is_identity(s) {
                continue;
            }
            let r = rotation * s;
            if !marked || self.visible_marks(shape, &r, Some(&reference)).is_some() {
                out.push(r);
            }
        }
        out
    }

    /// One synthetic example: a uniformly random rotation drawn from a ChaCha8
    /// generator seeded by `(seed, shape, index)`, its image and its equivalents.
    pub fn synthetic_example(&self, shape: Shape, seed: u64, index: u64, size: u32) -> Example {
        let rotation = example_rotation(shape, seed, index);
        Example {
            shape,
            image: self.render(shape, &rotation, size),
            equivalent: self.equivalent_rotations(shape, &rotation),
            rotation,
        }
    }
}

/// The rotation of example `index` of `shape` under `seed`: the first draw of
/// `so3_grid::uniform_rotation` from `ChaCha8Rng::from_seed(key)`, where `key`
/// is `seed` (u64 LE) ‖ `shape.label()` (u64 LE) ‖ `index` (u64 LE) ‖ `b"SYMSOLr1"`.
pub fn example_rotation(shape: Shape, seed: u64, index: u64) -> Rotation3<f64> {
    let mut key = [0u8; 32];
    key[0..8].copy_from_slice(&seed.to_le_bytes());
    key[8..16].copy_from_slice(&u64::from(shape.label()).to_le_bytes());
    key[16..24].copy_from_slice(&index.to_le_bytes());
    key[24..32].copy_from_slice(&SEED_TAG);
    let mut rng = ChaCha8Rng::from_seed(key);
    so3_grid::uniform_rotation(&mut rng)
}

fn is_identity(s: &Rotation3<f64>) -> bool {
    (s.matrix() - nalgebra::Matrix3::identity()).norm() < 1e-9
}

/// The SYMSOL group whose elements are the candidates for `shape`.
fn group_of(shape: Shape) -> &'static [Rotation3<f64>] {
    static GROUPS: OnceLock<Vec<Vec<Rotation3<f64>>>> = OnceLock::new();
    let groups = GROUPS.get_or_init(|| {
        ["tet", "cube", "icosa", "cone", "cyl"]
            .iter()
            .map(|name| SymmetryGroup::symsol(name).map(|g| g.elements()).unwrap_or_default())
            .collect()
    });
    let i = match shape {
        Shape::Tet | Shape::TetX => 0,
        Shape::Cube => 1,
        Shape::Icosa => 2,
        Shape::Cone => 3,
        Shape::Cyl | Shape::CylO => 4,
        Shape::SphereX => return &[],
    };
    &groups[i]
}

/// The mark points of each shape, computed once.
fn marks_of(shape: Shape) -> &'static [Vector3<f64>] {
    static MARKS: OnceLock<Vec<Vec<Vector3<f64>>>> = OnceLock::new();
    &MARKS.get_or_init(|| Shape::ALL.iter().map(|&s| mark_points(s)).collect())[shape as usize]
}

/// The mirror symmetry of `shape`'s solid in its own frame, row-major (see
/// [`crate::augment::object_mirror`]).
pub(crate) fn mirror_symmetry(shape: Shape) -> [f64; 9] {
    solids::mirror_symmetry(shape)
}

/// The default renderer, built once.
pub fn default_renderer() -> &'static Renderer {
    static DEFAULT: OnceLock<Renderer> = OnceLock::new();
    DEFAULT.get_or_init(|| Renderer::new(RenderOptions::default()).expect("the default options are valid"))
}

/// Renders `shape` under `rotation` at `size`×`size` with the default options.
pub fn render(shape: Shape, rotation: &Rotation3<f64>, size: u32) -> image::RgbImage {
    default_renderer().render(shape, rotation, size)
}

/// All rotations rendering the same image as `rotation`, `rotation` first
/// (see [`Renderer::equivalent_rotations`]).
pub fn equivalent_rotations(shape: Shape, rotation: &Rotation3<f64>) -> Vec<Rotation3<f64>> {
    default_renderer().equivalent_rotations(shape, rotation)
}

/// A deterministic synthetic example with the default options (see
/// [`Renderer::synthetic_example`] and [`example_rotation`]).
pub fn synthetic_example(shape: Shape, seed: u64, index: u64, size: u32) -> Example {
    default_renderer().synthetic_example(shape, seed, index, size)
}

/// Whether `shape`'s marks are visible under `rotation` (default options).
pub fn marks_visible(shape: Shape, rotation: &Rotation3<f64>) -> bool {
    default_renderer().marks_visible(shape, rotation)
}

// `Renderer::albedo` is indexed by `Paint as usize`.
const _: () = assert!(Paint::Body as usize == 0 && Paint::RedFace as usize == 1 && Paint::Mark as usize == 2);
