//! In-plane rotation augmentation: the image turned about the camera axis, the label turned
//! with it.
//!
//! Turning an image by `α` counter-clockwise about its centre shows the scene as it would
//! look with the world turned by `Rz(α)` about the camera axis: the object is drawn at pose
//! `Rz(α)·R` instead of `R`. That holds for any camera whose axis passes through the image
//! centre, which is the built-in renderer's frame (orthographic, looking down world −z,
//! columns along +x, rows along −y; `docs/renderer.md`) and IPDF's SYMSOL renders. Two things
//! turn with the image that a real re-render would hold still: the light direction (the
//! renderer's light is fixed in the world) and, for continuous angles, the pixel grid
//! (bilinear resampling). The label stays exact; the images become a little more varied than
//! the test set.
//!
//! Why it pays for the symmetric solids: a model learns that one appearance belongs to all
//! of a solid's equivalent rotations only from training images that look alike but carry
//! different labels. Each turn of a training image is one more such image.
//!
//! Mirror images ([`Mirror`]): every SYMSOL solid has a mirror symmetry `P` (an improper
//! orthogonal matrix with `P·X = X` for the solid's point set `X`), so the mirror image of a
//! render of `R·X` across a line through the image centre is a render of `M·R·X = (M·R·P)·X`,
//! where `M` is the reflection of the world across the plane through the camera axis and that
//! line. `M·R·P` is a proper rotation, so the mirrored image has an exact label. The shading
//! stays exact too when the line is the light's own direction on screen ([`Mirror::Light`]):
//! then `M` leaves the light where it is, and `n·L` is the same for every mirrored normal.
//!
//! ```
//! use hyperpose_data::augment::{camera_roll, rotate_image};
//! use hyperpose_data::{render, Shape};
//! use nalgebra::Rotation3;
//!
//! let r = Rotation3::from_euler_angles(0.3, -0.2, 1.1);
//! let turned = rotate_image(&render::render(Shape::Cube, &r, 32), std::f64::consts::FRAC_PI_2);
//! // A quarter turn moves pixels without resampling them, and the label turns with the image.
//! let label = camera_roll(std::f64::consts::FRAC_PI_2) * r;
//! assert_eq!(turned.dimensions(), (32, 32));
//! assert!((label.matrix()[(0, 0)] + r.matrix()[(1, 0)]).abs() < 1e-12);
//! ```

use image::RgbImage;
use nalgebra::{Rotation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::Shape;

/// Which in-plane turns the loader applies to training images.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum InPlaneRotation {
    /// None (the default, as in the paper).
    #[default]
    None,
    /// A multiple of 90°, each of the four equally likely: pixels move, none is resampled.
    QuarterTurns,
    /// An angle uniform in `[−max_deg, max_deg)` degrees (the whole circle at 180), resampled
    /// bilinearly. Why a limit: the renderer's light is fixed in the world, so a turned
    /// image is lit from a turned direction, and small turns keep the shading close to the
    /// test images' (docs/experiments.md, #44–#45).
    Uniform {
        /// The largest turn either way, in degrees: more than 0, at most 180.
        max_deg: f64,
    },
}

impl InPlaneRotation {
    /// The name used in configs and on the command line: `none`, `quarter-turns`, `uniform`
    /// (the whole circle) or `uniform:D` (at most D degrees either way).
    pub fn name(self) -> String {
        match self {
            InPlaneRotation::None => "none".into(),
            InPlaneRotation::QuarterTurns => "quarter-turns".into(),
            InPlaneRotation::Uniform { max_deg: 180.0 } => "uniform".into(),
            InPlaneRotation::Uniform { max_deg } => format!("uniform:{max_deg}"),
        }
    }

    /// The accepted names, for error messages.
    pub const NAMES: &'static str = "none, quarter-turns, uniform or uniform:DEGREES (0 < DEGREES ≤ 180)";

    /// The setting with this [`InPlaneRotation::name`], if any (`uniform:D` needs
    /// `0 < D ≤ 180`).
    pub fn from_name(name: &str) -> Option<InPlaneRotation> {
        match name {
            "none" => Some(InPlaneRotation::None),
            "quarter-turns" => Some(InPlaneRotation::QuarterTurns),
            "uniform" => Some(InPlaneRotation::Uniform { max_deg: 180.0 }),
            _ => {
                let max_deg: f64 = name.strip_prefix("uniform:")?.parse().ok()?;
                (max_deg > 0.0 && max_deg <= 180.0).then_some(InPlaneRotation::Uniform { max_deg })
            }
        }
    }

    /// The turn, in radians, given to item `p` of a training stream with this seed: a pure
    /// function of both, so that a resumed run turns every image as the uninterrupted run did.
    pub fn angle(self, seed: u64, p: u64) -> f64 {
        let draw = || {
            let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x524F_4C4C_524F_4C4C);
            rng.set_stream(p);
            rng
        };
        match self {
            InPlaneRotation::None => 0.0,
            InPlaneRotation::QuarterTurns => f64::from(draw().random_range(0..4u32)) * std::f64::consts::FRAC_PI_2,
            // The whole circle as [0, 2π): the same turns as [−π, π), drawn as the first runs drew them.
            InPlaneRotation::Uniform { max_deg: 180.0 } => draw().random::<f64>() * std::f64::consts::TAU,
            InPlaneRotation::Uniform { max_deg } => (2.0 * draw().random::<f64>() - 1.0) * max_deg.to_radians(),
        }
    }
}

/// Which mirror images the loader makes of training images (each image mirrored or not, with
/// equal odds, before any in-plane turn).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum Mirror {
    /// None (the default, as in the paper).
    #[default]
    None,
    /// Across the built-in renderer's light direction on screen ([`LIGHT_LINE_DEG`]): the
    /// mirrored image is exactly what the renderer draws at the mirrored label, shading
    /// included. On renders lit from elsewhere it is a mirror across that same line.
    Light,
    /// Across the line through the image centre at `deg` degrees counter-clockwise from the
    /// image's +x axis (its rows' direction): exact geometry; the light is mirrored with the
    /// scene unless the line is the light's own direction.
    Line {
        /// The line's angle in degrees, in `[0, 180)`.
        deg: f64,
    },
}

/// Angle on screen, in degrees from +x counter-clockwise, of the built-in renderer's light
/// direction `(0.40, 0.50, 0.77)` projected onto the image plane: `atan2(0.50, 0.40)`.
pub const LIGHT_LINE_DEG: f64 = 51.340_191_745_909_91;

impl Mirror {
    /// The name used in configs and on the command line: `none`, `light` or `line:DEG`.
    pub fn name(self) -> String {
        match self {
            Mirror::None => "none".into(),
            Mirror::Light => "light".into(),
            Mirror::Line { deg } => format!("line:{deg}"),
        }
    }

    /// The accepted names, for error messages.
    pub const NAMES: &'static str = "none, light or line:DEGREES (0 ≤ DEGREES < 180)";

    /// The setting with this [`Mirror::name`], if any.
    pub fn from_name(name: &str) -> Option<Mirror> {
        match name {
            "none" => Some(Mirror::None),
            "light" => Some(Mirror::Light),
            _ => {
                let deg: f64 = name.strip_prefix("line:")?.parse().ok()?;
                (deg.is_finite() && (0.0..180.0).contains(&deg)).then_some(Mirror::Line { deg })
            }
        }
    }

    /// The mirror line's angle in radians, `None` for [`Mirror::None`].
    pub fn line_angle(self) -> Option<f64> {
        match self {
            Mirror::None => None,
            Mirror::Light => Some(LIGHT_LINE_DEG.to_radians()),
            Mirror::Line { deg } => Some(deg.to_radians()),
        }
    }

    /// Whether item `p` of a training stream with this seed is mirrored: a fair coin that is
    /// a pure function of both (so resuming mirrors what the uninterrupted run did), drawn
    /// from its own stream so that the in-plane turns stay those of a run without mirrors.
    pub fn flips(self, seed: u64, p: u64) -> bool {
        if self == Mirror::None {
            return false;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x4D49_5252_4F52_4D49);
        rng.set_stream(p);
        rng.random::<bool>()
    }
}

/// The mirror symmetry `P` of a SYMSOL solid in its own frame, row-major: a reflection that
/// maps the solid, marks included, onto itself. `x → −x` for the five SYMSOL I solids and
/// tetX; `y → −y` for cylO, whose dot sits on the +x side; `x ↔ y` for sphereX, whose dot
/// caps the stroke along `+(x+y)` (`x → −x` would move either mark: a label off by `Rz(π)`
/// for cylO and `Rz(π/2)` for sphereX). Derived from the renderer's own mark positions, so
/// that the two cannot disagree.
pub fn object_mirror(shape: Shape) -> [f64; 9] {
    crate::render::mirror_symmetry(shape)
}

/// The reflection of the world across the plane through the camera axis (world z) and the
/// screen line at `line_angle` radians from +x, row-major.
pub fn world_mirror(line_angle: f64) -> [f64; 9] {
    let (c2, s2) = ((2.0 * line_angle).cos(), (2.0 * line_angle).sin());
    [c2, s2, 0.0, s2, -c2, 0.0, 0.0, 0.0, 1.0]
}

fn mul3(a: &[f64; 9], b: &[f64; 9]) -> [f64; 9] {
    let mut out = [0.0; 9];
    for i in 0..3 {
        for j in 0..3 {
            out[3 * i + j] = (0..3).map(|k| a[3 * i + k] * b[3 * k + j]).sum();
        }
    }
    out
}

/// A row-major rotation label of `shape` mirrored: `M·R·P` with `M` = [`world_mirror`] of
/// `line_angle` and `P` = [`object_mirror`] of `shape`, in f64.
pub fn mirror_label(rotation: &[f64; 9], line_angle: f64, shape: Shape) -> [f64; 9] {
    mul3(&mul3(&world_mirror(line_angle), rotation), &object_mirror(shape))
}

/// `image` mirrored across the line through its centre at `line_angle` radians
/// counter-clockwise from +x, the same size, sampled bilinearly as [`rotate_image`] samples.
pub fn mirror_image(image: &RgbImage, line_angle: f64) -> RgbImage {
    let m = world_mirror(line_angle);
    warp_image(image, [[m[0], m[1]], [m[3], m[4]]])
}

/// A training example mirrored (or not) and then turned: the image resampled once, by the
/// composite of the two, and the label `Rz(angle)·M·R·P` (or `Rz(angle)·R`) rounded once to
/// f32. `mirror` is the mirror line's angle and the solid, whose [`object_mirror`] the label
/// takes. With `mirror = None` this is exactly [`rotate_image`] and [`roll_label`].
pub fn mirror_and_roll(
    image: &RgbImage,
    rotation: &[f32; 9],
    mirror: Option<(f64, Shape)>,
    angle: f64,
) -> (RgbImage, [f32; 9]) {
    let Some((line, shape)) = mirror else {
        return (rotate_image(image, angle), roll_label(rotation, angle));
    };
    let (c, s) = cos_sin(angle);
    let m = world_mirror(line);
    // Output pixel p samples the input at M·Rz(−angle)·p (M is its own inverse).
    let back = [[m[0] * c - m[1] * s, m[0] * s + m[1] * c], [m[3] * c - m[4] * s, m[3] * s + m[4] * c]];
    let label = mirror_label(&rotation.map(f64::from), line, shape);
    let roll = [c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0];
    (warp_image(image, back), mul3(&roll, &label).map(|v| v as f32))
}

/// The rotation by `angle` about the camera axis (world +z) that turns the scene
/// counter-clockwise on screen by `angle`.
pub fn camera_roll(angle: f64) -> Rotation3<f64> {
    Rotation3::from_axis_angle(&Vector3::z_axis(), angle)
}

/// `(cos, sin)` of `angle`, exact at multiples of 90° so that quarter turns move whole pixels.
fn cos_sin(angle: f64) -> (f64, f64) {
    let quarters = angle / std::f64::consts::FRAC_PI_2;
    if (quarters - quarters.round()).abs() < 1e-12 {
        match (quarters.round() as i64).rem_euclid(4) {
            0 => (1.0, 0.0),
            1 => (0.0, 1.0),
            2 => (-1.0, 0.0),
            _ => (0.0, -1.0),
        }
    } else {
        (angle.cos(), angle.sin())
    }
}

/// `image` turned counter-clockwise by `angle` radians about its centre, the same size.
///
/// Each output pixel centre is turned back onto the input and sampled bilinearly; points
/// past the input's border take the nearest border pixel (the solids' renders have a uniform
/// background there). At multiples of 90° on a square image every sample lands on a pixel
/// centre, so the output is an exact permutation of the input's pixels.
pub fn rotate_image(image: &RgbImage, angle: f64) -> RgbImage {
    let (c, s) = cos_sin(angle);
    warp_image(image, [[c, s], [-s, c]])
}

/// `image` resampled so that the output pixel at screen offset `p` (from the centre, y up)
/// shows the input at `back·p`, bilinearly; points past the border take the nearest border
/// pixel.
fn warp_image(image: &RgbImage, back: [[f64; 2]; 2]) -> RgbImage {
    let (w, h) = image.dimensions();
    let mut out = RgbImage::new(w, h);
    if w == 0 || h == 0 {
        return out;
    }
    let (cx, cy) = (f64::from(w) / 2.0, f64::from(h) / 2.0);
    let raw = image.as_raw();
    let at = |col: usize, row: usize, ch: usize| f64::from(raw[(row * w as usize + col) * 3 + ch]);
    for (col, row, px) in out.enumerate_pixels_mut() {
        // Screen coordinates with y up, so that a positive angle turns counter-clockwise.
        let u = f64::from(col) + 0.5 - cx;
        let v = cy - (f64::from(row) + 0.5);
        let (us, vs) = (back[0][0] * u + back[0][1] * v, back[1][0] * u + back[1][1] * v);
        let sc = (us + cx - 0.5).clamp(0.0, f64::from(w - 1));
        let sr = (cy - vs - 0.5).clamp(0.0, f64::from(h - 1));
        let (c0, r0) = (sc.floor() as usize, sr.floor() as usize);
        let (c1, r1) = ((c0 + 1).min(w as usize - 1), (r0 + 1).min(h as usize - 1));
        let (fc, fr) = (sc - c0 as f64, sr - r0 as f64);
        for ch in 0..3 {
            let top = at(c0, r0, ch) * (1.0 - fc) + at(c1, r0, ch) * fc;
            let bottom = at(c0, r1, ch) * (1.0 - fc) + at(c1, r1, ch) * fc;
            px.0[ch] = (top * (1.0 - fr) + bottom * fr).round().clamp(0.0, 255.0) as u8;
        }
    }
    out
}

/// A row-major rotation label (the loader's [`crate::Batch::rotations`]) turned by
/// [`camera_roll`] on the left, in f64 and rounded once to f32.
pub fn roll_label(rotation: &[f32; 9], angle: f64) -> [f32; 9] {
    let (c, s) = cos_sin(angle);
    let m = rotation.map(f64::from);
    let mut out = [0f32; 9];
    for j in 0..3 {
        out[j] = (c * m[j] - s * m[3 + j]) as f32;
        out[3 + j] = (s * m[j] + c * m[3 + j]) as f32;
        out[6 + j] = rotation[6 + j];
    }
    out
}

/// An example turned in-plane: the image by [`rotate_image`], its rotation by
/// [`camera_roll`] on the left.
pub fn roll_example(image: &RgbImage, rotation: &Rotation3<f64>, angle: f64) -> (RgbImage, Rotation3<f64>) {
    (rotate_image(image, angle), camera_roll(angle) * rotation)
}
