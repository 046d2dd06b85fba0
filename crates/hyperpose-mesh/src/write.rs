//! Writing meshes: binary little-endian PLY (as trimesh writes it) with vertex or face
//! colours, and OBJ + MTL with one material per colour. For the test objects of the mesh path
//! and for users who build a mesh in code; the readers take both back.

use std::io::Write;
use std::path::Path;

use crate::{Mesh, MeshError};

/// sRGB `[0, 1]` → 0–255.
fn byte(v: f32) -> u8 {
    (v.clamp(0.0, 1.0) * 255.0).round() as u8
}

/// The colour of triangle `t`'s material, if the mesh has materials.
fn face_color(mesh: &Mesh, t: usize) -> [f32; 3] {
    let m = mesh.triangle_materials.as_ref().map_or(0, |m| m[t] as usize);
    mesh.materials.get(m).map_or([1.0; 3], |m| m.diffuse)
}

/// Writes `mesh` as a binary little-endian PLY atomically (`double` positions, `uchar` vertex
/// colours when it has them, `uchar` face colours when it has several materials).
pub fn write_ply(mesh: &Mesh, path: &Path) -> Result<(), MeshError> {
    mesh.validate().map_err(|d| MeshError::format(path, d))?;
    let face_colors = mesh.materials.len() > 1;
    let mut header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment written by hyperpose-mesh\nelement vertex {}\n\
         property double x\nproperty double y\nproperty double z\n",
        mesh.positions.len()
    );
    if mesh.colors.is_some() {
        header.push_str("property uchar red\nproperty uchar green\nproperty uchar blue\n");
    }
    header.push_str(&format!("element face {}\nproperty list uchar int vertex_indices\n", mesh.triangles.len()));
    if face_colors {
        header.push_str("property uchar red\nproperty uchar green\nproperty uchar blue\n");
    }
    header.push_str("end_header\n");
    let mut out = header.into_bytes();
    for (i, p) in mesh.positions.iter().enumerate() {
        for v in p {
            out.extend_from_slice(&v.to_le_bytes());
        }
        if let Some(c) = &mesh.colors {
            out.extend(c[i].map(byte));
        }
    }
    for (t, tri) in mesh.triangles.iter().enumerate() {
        out.push(3);
        for &i in tri {
            out.extend_from_slice(&(i as i32).to_le_bytes());
        }
        if face_colors {
            out.extend(face_color(mesh, t).map(byte));
        }
    }
    write_file(path, &out)
}

/// Writes `mesh` as OBJ (positions, triangles, `usemtl` per material) and, when it has
/// materials, `NAME.mtl` beside it with their `Kd` colours, each atomically.
pub fn write_obj(mesh: &Mesh, path: &Path) -> Result<(), MeshError> {
    mesh.validate().map_err(|d| MeshError::format(path, d))?;
    let mut obj = Vec::new();
    let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "mesh".into());
    let with_mtl = !mesh.materials.is_empty();
    writeln!(obj, "# written by hyperpose-mesh").expect("in memory");
    if with_mtl {
        writeln!(obj, "mtllib {stem}.mtl").expect("in memory");
    }
    for p in &mesh.positions {
        writeln!(obj, "v {} {} {}", p[0], p[1], p[2]).expect("in memory");
    }
    let mut current = None;
    for (t, tri) in mesh.triangles.iter().enumerate() {
        let m = mesh.triangle_materials.as_ref().map_or(0, |m| m[t] as usize);
        if with_mtl && current != Some(m) {
            writeln!(obj, "usemtl m{m}").expect("in memory");
            current = Some(m);
        }
        writeln!(obj, "f {} {} {}", tri[0] + 1, tri[1] + 1, tri[2] + 1).expect("in memory");
    }
    if with_mtl {
        let mut mtl = String::new();
        for (i, m) in mesh.materials.iter().enumerate() {
            let [r, g, b] = m.diffuse;
            mtl.push_str(&format!("newmtl m{i}\nKd {r} {g} {b}\n\n"));
        }
        write_file(&path.with_extension("mtl"), mtl.as_bytes())?;
    }
    write_file(path, &obj)
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<(), MeshError> {
    hyperpose_io::write_atomic(path, bytes).map_err(|e| MeshError::io(path, &e.source))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::primitives;

    #[test]
    fn meshes_come_back_as_written() {
        let dir = tempfile::tempdir().unwrap();
        for (name, mesh) in [("nut", primitives::hex_nut()), ("cube", primitives::cube_with_red_face())] {
            for ext in ["ply", "obj"] {
                let path = dir.path().join(format!("{name}.{ext}"));
                if ext == "ply" {
                    write_ply(&mesh, &path).unwrap();
                } else {
                    write_obj(&mesh, &path).unwrap();
                }
                let back = crate::read_mesh(&path).unwrap();
                assert_eq!(back.triangles.len(), mesh.triangles.len(), "{name}.{ext}");
                // tobj reads f32 coordinates; the PLY keeps doubles.
                let tol = if ext == "obj" { 1e-5 } else { 1e-12 };
                assert!((back.area() - mesh.area()).abs() < tol * mesh.area(), "{name}.{ext}");
                let red = (0..back.triangles.len()).filter(|&t| back.color_at(t, [1.0 / 3.0; 3])[1] < 0.5).count();
                let expected = (0..mesh.triangles.len()).filter(|&t| mesh.color_at(t, [1.0 / 3.0; 3])[1] < 0.5).count();
                assert_eq!(red, expected, "{name}.{ext}: the red triangles");
            }
        }
    }
}
