//! The one mesh type every reader fills and every consumer reads.

use std::sync::Arc;

use nalgebra::{Matrix3, Vector3};

/// A surface material: a diffuse colour and, optionally, a diffuse texture sampled at the
/// vertices' texture coordinates (multiplied with the colour, as MTL's `Kd` and `map_Kd`).
#[derive(Debug, Clone, PartialEq)]
pub struct Material {
    /// The material's name (MTL `newmtl`, or `""`).
    pub name: String,
    /// Diffuse colour, sRGB in `[0, 1]`.
    pub diffuse: [f32; 3],
    /// Diffuse texture, if any (shared: many meshes of one file may use it).
    pub texture: Option<Arc<image::RgbImage>>,
}

impl Default for Material {
    fn default() -> Self {
        Material { name: String::new(), diffuse: [1.0; 3], texture: None }
    }
}

/// A triangle mesh with optional per-vertex normals, colours and texture coordinates and
/// per-triangle materials. Polygons are fanned into triangles by the readers.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Mesh {
    /// Vertex positions.
    pub positions: Vec<[f64; 3]>,
    /// Triangles as indices into `positions`, counter-clockwise where the file says so (the
    /// renderer and the symmetry search do not rely on the winding).
    pub triangles: Vec<[u32; 3]>,
    /// Per-vertex normals from the file, if any.
    pub normals: Option<Vec<[f32; 3]>>,
    /// Per-vertex colours (sRGB, `[0, 1]`), if any.
    pub colors: Option<Vec<[f32; 3]>>,
    /// Per-vertex texture coordinates (`u` right, `v` up, as OBJ and PLY store them), if any.
    pub uvs: Option<Vec<[f32; 2]>>,
    /// Materials; empty means one plain white material.
    pub materials: Vec<Material>,
    /// Per-triangle index into `materials` (absent: material 0 for every triangle).
    pub triangle_materials: Option<Vec<u32>>,
}

impl Mesh {
    /// Checks what every consumer relies on: at least one triangle, finite coordinates,
    /// indices inside the vertex list, attribute lists as long as the vertex list, material
    /// indices inside the material list, and a surface of non-zero area. The message says
    /// what is wrong in one line.
    pub fn validate(&self) -> Result<(), String> {
        if self.positions.is_empty() {
            return Err("the mesh has no vertices".into());
        }
        if self.triangles.is_empty() {
            return Err("the mesh has no faces (a point cloud is not a surface)".into());
        }
        if let Some(i) = self.positions.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
            return Err(format!("vertex {i} has a coordinate that is not finite: {:?}", self.positions[i]));
        }
        let n = self.positions.len();
        for (t, tri) in self.triangles.iter().enumerate() {
            if let Some(&i) = tri.iter().find(|&&i| i as usize >= n) {
                return Err(format!("face {t} uses vertex {i}, but the mesh has only {n} vertices"));
            }
        }
        let lengths = [
            ("normals", self.normals.as_ref().map(Vec::len)),
            ("colors", self.colors.as_ref().map(Vec::len)),
            ("texture coordinates", self.uvs.as_ref().map(Vec::len)),
        ];
        for (name, len) in lengths {
            if let Some(len) = len.filter(|&l| l != n) {
                return Err(format!("{len} vertex {name} for {n} vertices"));
            }
        }
        if let Some(mats) = &self.triangle_materials {
            if mats.len() != self.triangles.len() {
                return Err(format!("{} triangle materials for {} triangles", mats.len(), self.triangles.len()));
            }
            let count = self.materials.len().max(1);
            if let Some(&m) = mats.iter().find(|&&m| m as usize >= count) {
                return Err(format!("a triangle uses material {m}, but there are only {count}"));
            }
        }
        if let Some(c) = self.colors.as_ref().and_then(|c| c.iter().position(|c| c.iter().any(|v| !v.is_finite()))) {
            return Err(format!("vertex {c} has a colour that is not finite"));
        }
        let area = self.area();
        if !(area.is_finite() && area > 0.0) {
            return Err("the mesh's surface has zero area (every face is degenerate)".into());
        }
        Ok(())
    }

    /// Triangle `t`'s corners.
    pub fn corners(&self, t: usize) -> [Vector3<f64>; 3] {
        self.triangles[t].map(|i| Vector3::from(self.positions[i as usize]))
    }

    /// Triangle `t`'s area.
    pub fn triangle_area(&self, t: usize) -> f64 {
        let [a, b, c] = self.corners(t);
        0.5 * (b - a).cross(&(c - a)).norm()
    }

    /// The surface area.
    pub fn area(&self) -> f64 {
        (0..self.triangles.len()).map(|t| self.triangle_area(t)).sum()
    }

    /// The area-weighted centroid of the surface: every rotation symmetry fixes it.
    pub fn centroid(&self) -> Vector3<f64> {
        let (mut sum, mut area) = (Vector3::zeros(), 0.0);
        for t in 0..self.triangles.len() {
            let [a, b, c] = self.corners(t);
            let w = 0.5 * (b - a).cross(&(c - a)).norm();
            sum += w * (a + b + c) / 3.0;
            area += w;
        }
        if area > 0.0 {
            sum / area
        } else {
            Vector3::zeros()
        }
    }

    /// The surface's second moment about `center`, `∫ (p−c)(p−c)ᵀ dA / A`, exactly: for a
    /// triangle it is `A/12·(Σ vᵢvᵢᵀ + (Σ vᵢ)(Σ vᵢ)ᵀ)` with `vᵢ` its corners relative to `c`.
    pub fn second_moment(&self, center: &Vector3<f64>) -> Matrix3<f64> {
        let (mut m, mut area) = (Matrix3::zeros(), 0.0);
        for t in 0..self.triangles.len() {
            let [a, b, c] = self.corners(t).map(|v| v - center);
            let w = 0.5 * (b - a).cross(&(c - a)).norm();
            let s = a + b + c;
            m += (w / 12.0) * (a * a.transpose() + b * b.transpose() + c * c.transpose() + s * s.transpose());
            area += w;
        }
        if area > 0.0 {
            m / area
        } else {
            m
        }
    }

    /// The largest distance of a vertex from `center` (the radius of the sphere about it that
    /// holds the mesh).
    pub fn radius_about(&self, center: &Vector3<f64>) -> f64 {
        self.positions.iter().map(|p| (Vector3::from(*p) - center).norm()).fold(0.0, f64::max)
    }

    /// Whether the surface has colours of its own (vertex colours, coloured materials or a
    /// texture), which can break a geometric symmetry.
    pub fn has_color(&self) -> bool {
        self.colors.is_some()
            || self.materials.iter().any(|m| m.texture.is_some())
            || self.materials.windows(2).any(|w| w[0].diffuse != w[1].diffuse)
    }

    /// The colour of triangle `t` at barycentric coordinates `(w0, w1, w2)` (summing to 1):
    /// the interpolated vertex colour (white without one) times the triangle's material
    /// colour and its texture at the interpolated texture coordinate (nearest texel, wrapping).
    pub fn color_at(&self, t: usize, w: [f64; 3]) -> [f32; 3] {
        let tri = self.triangles[t];
        let mut rgb = match &self.colors {
            Some(c) => {
                let mut out = [0f32; 3];
                for (k, &i) in tri.iter().enumerate() {
                    for (o, v) in out.iter_mut().zip(c[i as usize]) {
                        *o += w[k] as f32 * v;
                    }
                }
                out
            }
            None => [1.0; 3],
        };
        let m = self.triangle_materials.as_ref().map_or(0, |m| m[t] as usize);
        if let Some(mat) = self.materials.get(m) {
            for (o, d) in rgb.iter_mut().zip(mat.diffuse) {
                *o *= d;
            }
            if let (Some(tex), Some(uvs)) = (&mat.texture, &self.uvs) {
                let mut uv = [0f64; 2];
                for (k, &i) in tri.iter().enumerate() {
                    uv[0] += w[k] * f64::from(uvs[i as usize][0]);
                    uv[1] += w[k] * f64::from(uvs[i as usize][1]);
                }
                let texel = texel(tex, uv);
                for (o, v) in rgb.iter_mut().zip(texel) {
                    *o *= v;
                }
            }
        }
        rgb.map(|v| v.clamp(0.0, 1.0))
    }

    /// The mesh with every position mapped by `p ↦ r·p + t` (normals rotated with it).
    pub fn transformed(&self, r: &Matrix3<f64>, t: &Vector3<f64>) -> Mesh {
        let mut out = self.clone();
        for p in &mut out.positions {
            *p = (r * Vector3::from(*p) + t).into();
        }
        if let Some(normals) = &mut out.normals {
            for n in normals {
                let v = r * Vector3::new(f64::from(n[0]), f64::from(n[1]), f64::from(n[2]));
                *n = [v.x as f32, v.y as f32, v.z as f32];
            }
        }
        out
    }

    /// A unit cube centred at the origin (corners at ±0.5), 8 vertices and 12 triangles.
    pub fn cube() -> Mesh {
        let positions: Vec<[f64; 3]> =
            (0..8).map(|i| [(i & 1) as f64 - 0.5, ((i >> 1) & 1) as f64 - 0.5, ((i >> 2) & 1) as f64 - 0.5]).collect();
        let quads = [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]];
        let triangles = quads.iter().flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]]).collect();
        Mesh { positions, triangles, ..Mesh::default() }
    }
}

/// The texel of `tex` at `uv` (`v` up), nearest, wrapping outside `[0, 1)`.
fn texel(tex: &image::RgbImage, uv: [f64; 2]) -> [f32; 3] {
    let (w, h) = (tex.width(), tex.height());
    if w == 0 || h == 0 {
        return [1.0; 3];
    }
    let fu = uv[0].rem_euclid(1.0);
    let fv = (1.0 - uv[1]).rem_euclid(1.0);
    let x = ((fu * f64::from(w)) as u32).min(w - 1);
    let y = ((fv * f64::from(h)) as u32).min(h - 1);
    tex.get_pixel(x, y).0.map(|c| f32::from(c) / 255.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cube_is_valid_with_the_textbook_moments() {
        let m = Mesh::cube();
        m.validate().unwrap();
        assert!((m.area() - 6.0).abs() < 1e-12);
        assert!(m.centroid().norm() < 1e-12);
        // A unit cube's surface: ∫x² dA / A = (2·¼·1 + 4·(1/12)) / 6 = 5/36.
        let s = m.second_moment(&Vector3::zeros());
        for i in 0..3 {
            assert!((s[(i, i)] - 5.0 / 36.0).abs() < 1e-12, "{s}");
        }
        assert!(s[(0, 1)].abs() < 1e-12);
    }

    #[test]
    fn validation_names_the_problem() {
        let mut m = Mesh::cube();
        m.triangles[3][1] = 99;
        assert!(m.validate().unwrap_err().contains("face 3 uses vertex 99"));
        let mut m = Mesh::cube();
        m.positions[2][0] = f64::NAN;
        assert!(m.validate().unwrap_err().contains("vertex 2"));
        let m = Mesh { positions: vec![[0.0; 3]], ..Mesh::default() };
        assert!(m.validate().unwrap_err().contains("no faces"));
        assert!(Mesh::default().validate().unwrap_err().contains("no vertices"));
        let m = Mesh { positions: vec![[0.0; 3]; 3], triangles: vec![[0, 1, 2]], ..Mesh::default() };
        assert!(m.validate().unwrap_err().contains("zero area"));
    }

    #[test]
    fn colours_interpolate_and_multiply() {
        let mut m = Mesh::cube();
        m.colors = Some(vec![[1.0, 0.0, 0.0]; 8]);
        m.colors.as_mut().unwrap()[0] = [0.0, 0.0, 1.0];
        m.materials = vec![Material { diffuse: [0.5, 1.0, 1.0], ..Material::default() }];
        let c = m.color_at(0, [0.5, 0.25, 0.25]); // vertex 0 is triangle 0's first corner
        assert!((c[0] - 0.25).abs() < 1e-6 && (c[2] - 0.5).abs() < 1e-6, "{c:?}");
    }
}
