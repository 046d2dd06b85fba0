//! Renders a triangle mesh under a rotation, as HyperPose's SYMSOL renders look, with the
//! randomisation that a model meant for a real camera needs. It knows meshes
//! ([`hyperpose_mesh::Mesh`]) and images, nothing of datasets or models.
//!
//! Camera: orthographic, OpenCV's axes (x right, y down, looking along +z), as the folder format
//! and BOP annotate rotations: the object point `p` is drawn where `R·(p − c)/ρ` projects, with
//! `c` the surface's area centroid (the point every symmetry fixes, so that `R·S` draws the same
//! image) and `ρ` the radius of the sphere about it that holds the mesh. That sphere covers
//! [`RenderOptions::scale`] of the frame's width (SYMSOL's 0.64). Shading: Lambertian,
//! `ambient + diffuse·max(0, n·L)` times the surface colour (vertex colours × material ×
//! texture), flat per face with the normal turned to the camera (files disagree on winding).
//! Each pixel averages `supersample²` samples of a z-buffer.
//!
//! ```
//! use hyperpose_mesh::Mesh;
//! use hyperpose_render::{MeshRenderer, RenderOptions, View};
//! use nalgebra::Rotation3;
//!
//! let renderer = MeshRenderer::new(&Mesh::cube(), RenderOptions::default()).unwrap();
//! let img = renderer.render(&Rotation3::from_euler_angles(0.3, -0.2, 1.1), &View::plain(64));
//! assert_eq!(img.dimensions(), (64, 64));
//! assert_eq!(img.get_pixel(0, 0).0, [255, 255, 255]); // white background
//! assert_ne!(img.get_pixel(32, 32).0, [255, 255, 255]); // the cube in the middle
//! ```

#![warn(missing_docs)]

use std::sync::Arc;

use hyperpose_mesh::Mesh;
use nalgebra::{Rotation3, Unit, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

/// Options that make a renderer unusable.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    /// An option is out of its range; the message names it.
    #[error("render option {0}")]
    Option(String),
    /// The mesh is unusable ([`Mesh::validate`]).
    #[error("{0}")]
    Mesh(String),
}

/// What every image of a renderer shares; per-image variation is a [`View`].
#[derive(Debug, Clone, PartialEq)]
pub struct RenderOptions {
    /// Samples per pixel along each axis (1..=8).
    pub supersample: u32,
    /// Fraction of the frame width that the mesh's bounding sphere covers, before jitter.
    pub scale: f64,
    /// Direction towards the light in camera coordinates (normalised on use); the default is
    /// SYMSOL's light, from the upper right in front.
    pub light_dir: [f64; 3],
    /// Intensity of a surface facing away from the light.
    pub ambient: f64,
    /// Added intensity of a surface facing the light.
    pub diffuse: f64,
}

impl Default for RenderOptions {
    fn default() -> Self {
        RenderOptions { supersample: 3, scale: 0.64, light_dir: [0.40, -0.50, -0.77], ambient: 0.24, diffuse: 0.57 }
    }
}

/// What to draw behind the object.
#[derive(Debug, Clone)]
pub enum Background {
    /// One colour.
    Flat([u8; 3]),
    /// Smooth random colour blobs with pixel noise, new for every image.
    Noise,
    /// Random crops of these images (resized to the image), one drawn per image.
    Images(Arc<Vec<image::RgbImage>>),
}

/// How much each image varies; [`Randomization::none`] renders every image alike (the SYMSOL
/// look), [`Randomization::camera`] is a preset for models meant for real photographs.
#[derive(Debug, Clone)]
pub struct Randomization {
    /// The background.
    pub background: Background,
    /// The light direction turns by up to this angle (degrees) about the default.
    pub light_deg: f64,
    /// The light's intensity is scaled by a factor in `[1 − j, 1 + j]`.
    pub intensity: f64,
    /// The object's size is scaled by a factor in `[1 − j, 1 + j]`.
    pub scale: f64,
    /// The object moves by up to this fraction of the frame width along each image axis.
    pub offset: f64,
    /// Chance that an image is blurred.
    pub blur_prob: f64,
    /// Largest Gaussian blur σ in pixels (drawn uniformly up to it).
    pub blur_sigma: f64,
    /// Standard deviation of additive Gaussian pixel noise (0–255 units).
    pub noise: f64,
}

impl Randomization {
    /// No variation, a white background.
    pub fn none() -> Randomization {
        Randomization {
            background: Background::Flat([255, 255, 255]),
            light_deg: 0.0,
            intensity: 0.0,
            scale: 0.0,
            offset: 0.0,
            blur_prob: 0.0,
            blur_sigma: 0.0,
            noise: 0.0,
        }
    }

    /// For a real camera: noise backgrounds, the light within 35° and ±25 % intensity, ±10 %
    /// size, ±5 % offset, a blur up to σ = 1 px on a third of the images, pixel noise σ = 3.
    pub fn camera() -> Randomization {
        Randomization {
            background: Background::Noise,
            light_deg: 35.0,
            intensity: 0.25,
            scale: 0.10,
            offset: 0.05,
            blur_prob: 1.0 / 3.0,
            blur_sigma: 1.0,
            noise: 3.0,
        }
    }

    /// Checks the ranges, naming the option that is out of one.
    pub fn validate(&self) -> Result<(), RenderError> {
        let checks = [
            ("light jitter", self.light_deg, 0.0, 180.0),
            ("intensity jitter", self.intensity, 0.0, 1.0),
            ("scale jitter", self.scale, 0.0, 0.5),
            ("offset jitter", self.offset, 0.0, 0.3),
            ("blur probability", self.blur_prob, 0.0, 1.0),
            ("blur sigma", self.blur_sigma, 0.0, 20.0),
            ("noise", self.noise, 0.0, 128.0),
        ];
        for (name, v, lo, hi) in checks {
            if !(v.is_finite() && (lo..=hi).contains(&v)) {
                return Err(RenderError::Option(format!("{name} = {v}: must be between {lo} and {hi}")));
            }
        }
        if let Background::Images(list) = &self.background {
            if list.is_empty() {
                return Err(RenderError::Option("backgrounds: no images given".into()));
            }
        }
        Ok(())
    }

    /// The draws for one image from `rng`.
    pub fn draw(&self, size: u32, rng: &mut ChaCha8Rng) -> View {
        let mut uniform = |j: f64| if j > 0.0 { rng.random_range(-j..=j) } else { 0.0 };
        let scale = 1.0 + uniform(self.scale);
        let offset = [uniform(self.offset), uniform(self.offset)];
        let intensity = 1.0 + uniform(self.intensity);
        let light_turn = if self.light_deg > 0.0 {
            // A uniformly random axis (a normalised Gaussian vector), an angle up to the limit.
            let normal = Normal::new(0.0, 1.0).expect("unit normal");
            let axis = Vector3::new(normal.sample(rng), normal.sample(rng), normal.sample(rng));
            let angle = rng.random_range(0.0..=self.light_deg.to_radians());
            Unit::try_new(axis, 1e-9).map_or(Rotation3::identity(), |a| Rotation3::from_axis_angle(&a, angle))
        } else {
            Rotation3::identity()
        };
        let blur = if self.blur_prob > 0.0 && rng.random::<f64>() < self.blur_prob {
            rng.random_range(0.0..=self.blur_sigma)
        } else {
            0.0
        };
        let background = match &self.background {
            Background::Flat(c) => image::RgbImage::from_pixel(size, size, image::Rgb(*c)),
            Background::Noise => noise_background(size, rng),
            Background::Images(list) => {
                let img = &list[rng.random_range(0..list.len())];
                crop_background(img, size, rng)
            }
        };
        View {
            size,
            scale,
            offset,
            intensity,
            light_turn,
            blur,
            noise: self.noise,
            noise_seed: rng.random(),
            background,
        }
    }
}

/// One image's draws: size, placement, light, background, blur and noise.
#[derive(Debug, Clone)]
pub struct View {
    /// Image side in pixels.
    pub size: u32,
    /// Size factor on [`RenderOptions::scale`].
    pub scale: f64,
    /// Offset of the object's centre, fractions of the frame width (x right, y down).
    pub offset: [f64; 2],
    /// Light intensity factor.
    pub intensity: f64,
    /// Turn of the light direction.
    pub light_turn: Rotation3<f64>,
    /// Gaussian blur σ in pixels (0: none).
    pub blur: f64,
    /// Pixel noise σ (0: none).
    pub noise: f64,
    /// Seed of the pixel noise.
    pub noise_seed: u64,
    /// The background, `size`×`size`.
    pub background: image::RgbImage,
}

impl View {
    /// The SYMSOL look: no variation, a white background.
    pub fn plain(size: u32) -> View {
        View {
            size,
            scale: 1.0,
            offset: [0.0; 2],
            intensity: 1.0,
            light_turn: Rotation3::identity(),
            blur: 0.0,
            noise: 0.0,
            noise_seed: 0,
            background: image::RgbImage::from_pixel(size, size, image::Rgb([255, 255, 255])),
        }
    }
}

/// A mesh prepared for rendering: positions centred and scaled, face normals.
#[derive(Debug, Clone)]
pub struct MeshRenderer {
    mesh: Mesh,
    /// `(p − c)/ρ` per vertex, f32 (the z-buffer's precision).
    unit: Vec<[f32; 3]>,
    normals: Vec<[f32; 3]>,
    center: Vector3<f64>,
    radius: f64,
    options: RenderOptions,
    light: Vector3<f64>,
}

impl MeshRenderer {
    /// Prepares `mesh` (checked with [`Mesh::validate`]) for rendering with `options`.
    pub fn new(mesh: &Mesh, options: RenderOptions) -> Result<MeshRenderer, RenderError> {
        mesh.validate().map_err(RenderError::Mesh)?;
        if !(1..=8).contains(&options.supersample) {
            return Err(RenderError::Option(format!("supersample = {}: must be between 1 and 8", options.supersample)));
        }
        if !(options.scale > 0.0 && options.scale <= 1.0) {
            return Err(RenderError::Option(format!("scale = {}: must be in (0, 1]", options.scale)));
        }
        let light = Vector3::from(options.light_dir);
        if !light.iter().all(|v| v.is_finite()) || light.norm() == 0.0 {
            return Err(RenderError::Option(format!(
                "light_dir = {:?}: must be finite and non-zero",
                options.light_dir
            )));
        }
        for (name, v) in [("ambient", options.ambient), ("diffuse", options.diffuse)] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(RenderError::Option(format!("{name} = {v}: must be finite and non-negative")));
            }
        }
        let center = mesh.centroid();
        let radius = mesh.radius_about(&center).max(f64::MIN_POSITIVE);
        let unit = mesh
            .positions
            .iter()
            .map(|p| {
                let v = (Vector3::from(*p) - center) / radius;
                [v.x as f32, v.y as f32, v.z as f32]
            })
            .collect();
        let normals = (0..mesh.triangles.len())
            .map(|t| {
                let [a, b, c] = mesh.corners(t);
                let n = (b - a).cross(&(c - a));
                let n = n / n.norm().max(f64::MIN_POSITIVE);
                [n.x as f32, n.y as f32, n.z as f32]
            })
            .collect();
        Ok(MeshRenderer { mesh: mesh.clone(), unit, normals, center, radius, light: light.normalize(), options })
    }

    /// The area centroid the renders are centred on.
    pub fn center(&self) -> Vector3<f64> {
        self.center
    }

    /// The radius of the sphere about the centroid that holds the mesh.
    pub fn radius(&self) -> f64 {
        self.radius
    }

    /// Renders the mesh under `rotation` (object to camera) with `view`'s draws.
    pub fn render(&self, rotation: &Rotation3<f64>, view: &View) -> image::RgbImage {
        let n = view.size as usize;
        let ss = self.options.supersample as usize;
        let w = n * ss;
        let r: [[f32; 3]; 3] = {
            let m = rotation.matrix();
            std::array::from_fn(|i| std::array::from_fn(|j| m[(i, j)] as f32))
        };
        // Unit coordinates → sample coordinates: the frame spans [−1/s, 1/s].
        let s = (self.options.scale * view.scale) as f32;
        let half = w as f32 / 2.0;
        let (ox, oy) = (view.offset[0] as f32 * w as f32, view.offset[1] as f32 * w as f32);
        let screen: Vec<[f32; 3]> = self
            .unit
            .iter()
            .map(|p| {
                let x = r[0][0] * p[0] + r[0][1] * p[1] + r[0][2] * p[2];
                let y = r[1][0] * p[0] + r[1][1] * p[1] + r[1][2] * p[2];
                let z = r[2][0] * p[0] + r[2][1] * p[1] + r[2][2] * p[2];
                [half + x * s * half + ox, half + y * s * half + oy, z]
            })
            .collect();
        const MISS: u32 = u32::MAX;
        let mut depth = vec![f32::INFINITY; w * w];
        let mut face = vec![MISS; w * w];
        let mut bary = vec![[0f32; 2]; w * w];
        for (t, tri) in self.mesh.triangles.iter().enumerate() {
            let [a, b, c] = tri.map(|i| screen[i as usize]);
            let area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
            if area.abs() < 1e-12 {
                continue;
            }
            let inv = 1.0 / area;
            let x0 = a[0].min(b[0]).min(c[0]).floor().max(0.0) as usize;
            let y0 = a[1].min(b[1]).min(c[1]).floor().max(0.0) as usize;
            let x1 = (a[0].max(b[0]).max(c[0]).ceil().max(0.0) as usize).min(w);
            let y1 = (a[1].max(b[1]).max(c[1]).ceil().max(0.0) as usize).min(w);
            for y in y0..y1 {
                let py = y as f32 + 0.5;
                for x in x0..x1 {
                    let px = x as f32 + 0.5;
                    // Barycentric weights of b and c; inside when all three are ≥ 0 (either winding).
                    let wb = ((px - a[0]) * (c[1] - a[1]) - (py - a[1]) * (c[0] - a[0])) * inv;
                    let wc = ((b[0] - a[0]) * (py - a[1]) - (b[1] - a[1]) * (px - a[0])) * inv;
                    let wa = 1.0 - wb - wc;
                    if wa < 0.0 || wb < 0.0 || wc < 0.0 {
                        continue;
                    }
                    let z = wa * a[2] + wb * b[2] + wc * c[2];
                    let k = y * w + x;
                    if z < depth[k] {
                        depth[k] = z;
                        face[k] = t as u32;
                        bary[k] = [wb, wc];
                    }
                }
            }
        }

        let light = (view.light_turn * self.light).normalize();
        let (ambient, diffuse) = (self.options.ambient * view.intensity, self.options.diffuse * view.intensity);
        let mut shade = vec![0f32; n * n * 3];
        let mut cover = vec![0u32; n * n];
        let m = rotation.matrix();
        for y in 0..w {
            for x in 0..w {
                let k = y * w + x;
                let t = face[k];
                if t == MISS {
                    continue;
                }
                let t = t as usize;
                let nrm = self.normals[t];
                let mut nc = Vector3::new(
                    m[(0, 0)] * f64::from(nrm[0]) + m[(0, 1)] * f64::from(nrm[1]) + m[(0, 2)] * f64::from(nrm[2]),
                    m[(1, 0)] * f64::from(nrm[0]) + m[(1, 1)] * f64::from(nrm[1]) + m[(1, 2)] * f64::from(nrm[2]),
                    m[(2, 0)] * f64::from(nrm[0]) + m[(2, 1)] * f64::from(nrm[1]) + m[(2, 2)] * f64::from(nrm[2]),
                );
                if nc.z > 0.0 {
                    nc = -nc; // towards the camera, which looks along +z
                }
                let k_light = (ambient + diffuse * nc.dot(&light).max(0.0)) as f32;
                let [wb, wc] = bary[k];
                let rgb = self.mesh.color_at(t, [f64::from(1.0 - wb - wc), f64::from(wb), f64::from(wc)]);
                let p = (y / ss) * n + x / ss;
                for ch in 0..3 {
                    shade[p * 3 + ch] += (rgb[ch] * k_light).min(1.0) * 255.0;
                }
                cover[p] += 1;
            }
        }
        let samples = (ss * ss) as f32;
        let mut img = view.background.clone();
        if img.dimensions() != (view.size, view.size) {
            img = image::imageops::resize(&img, view.size, view.size, image::imageops::FilterType::Triangle);
        }
        for (p, px) in img.pixels_mut().enumerate() {
            if cover[p] == 0 {
                continue;
            }
            let bg_weight = (samples - cover[p] as f32) / samples;
            for ch in 0..3 {
                let v = shade[p * 3 + ch] / samples + f32::from(px.0[ch]) * bg_weight;
                px.0[ch] = v.round().clamp(0.0, 255.0) as u8;
            }
        }
        if view.blur > 0.0 {
            img = image::imageops::blur(&img, view.blur as f32);
        }
        if view.noise > 0.0 {
            let mut rng = ChaCha8Rng::seed_from_u64(view.noise_seed);
            let normal = Normal::new(0.0, view.noise).expect("σ is finite and non-negative");
            for v in img.iter_mut() {
                *v = (f64::from(*v) + normal.sample(&mut rng)).round().clamp(0.0, 255.0) as u8;
            }
        }
        img
    }
}

/// A background of smooth colour blobs (a random 4×4 colour field, bilinearly enlarged) with
/// fine noise.
fn noise_background(size: u32, rng: &mut ChaCha8Rng) -> image::RgbImage {
    let mut coarse = image::RgbImage::new(4, 4);
    for p in coarse.pixels_mut() {
        *p = image::Rgb([rng.random(), rng.random(), rng.random()]);
    }
    let mut img = image::imageops::resize(&coarse, size, size, image::imageops::FilterType::Triangle);
    for v in img.iter_mut() {
        *v = (i32::from(*v) + rng.random_range(-12..=12)).clamp(0, 255) as u8;
    }
    img
}

/// A random square crop of `img` (at least a quarter of its shorter side), resized to `size`.
fn crop_background(img: &image::RgbImage, size: u32, rng: &mut ChaCha8Rng) -> image::RgbImage {
    let short = img.width().min(img.height()).max(1);
    let side = rng.random_range((short / 4).max(1)..=short);
    let x = rng.random_range(0..=img.width().saturating_sub(side));
    let y = rng.random_range(0..=img.height().saturating_sub(side));
    let crop = image::imageops::crop_imm(img, x, y, side.min(img.width()), side.min(img.height())).to_image();
    image::imageops::resize(&crop, size, size, image::imageops::FilterType::Triangle)
}

/// The rotation of example `index` of object `name` under `seed`: a uniformly random rotation
/// (`so3_grid::uniform_rotation`'s first draw) from a ChaCha8 generator keyed by
/// `seed`, the FNV-1a hash of `name` and `index`, so that adding objects moves no other
/// object's rotations.
pub fn example_rotation(seed: u64, name: &str, index: u64) -> Rotation3<f64> {
    so3_grid::uniform_rotation(&mut example_rng(seed, name, index))
}

/// The generator of example `index` of object `name` (its rotation first, then its view).
pub fn example_rng(seed: u64, name: &str, index: u64) -> ChaCha8Rng {
    let mut hash: u64 = 0xcbf2_9ce4_8422_2325;
    for b in name.bytes() {
        hash ^= u64::from(b);
        hash = hash.wrapping_mul(0x0100_0000_01b3);
    }
    let mut key = [0u8; 32];
    key[0..8].copy_from_slice(&seed.to_le_bytes());
    key[8..16].copy_from_slice(&hash.to_le_bytes());
    key[16..24].copy_from_slice(&index.to_le_bytes());
    key[24..32].copy_from_slice(b"MESHr1\0\0");
    ChaCha8Rng::from_seed(key)
}
