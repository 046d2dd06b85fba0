//! Meshes of the SYMSOL solids and of a few everyday symmetric parts, built exactly, for tests,
//! examples and the mesh benchmark. Each is centred near the origin in its own natural frame.

use std::f64::consts::PI;

use crate::{Material, Mesh};

/// SYMSOL's tetrahedron (its vertices, circumradius 1): the tetrahedral group T.
pub fn tetrahedron() -> Mesh {
    let positions: Vec<[f64; 3]> = so3_grid::symmetry::tetrahedron_vertices().iter().map(|v| [v.x, v.y, v.z]).collect();
    Mesh { positions, triangles: vec![[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]], ..Mesh::default() }
}

/// A cube with corners at ±0.5: the octahedral group O.
pub fn cube() -> Mesh {
    Mesh::cube()
}

/// SYMSOL's icosahedron (its 12 vertices, circumradius 1, 20 faces): the icosahedral group I.
pub fn icosahedron() -> Mesh {
    let v = so3_grid::symmetry::icosahedron_vertices();
    let edge = (v[0] - v[1]).norm().min((v[0] - v[5]).norm());
    let adjacent = |a: usize, b: usize| ((v[a] - v[b]).norm() - edge).abs() < 1e-6;
    let mut triangles = Vec::new();
    for a in 0..12 {
        for b in a + 1..12 {
            for c in b + 1..12 {
                if adjacent(a, b) && adjacent(b, c) && adjacent(a, c) {
                    triangles.push([a as u32, b as u32, c as u32]);
                }
            }
        }
    }
    Mesh { positions: v.iter().map(|p| [p.x, p.y, p.z]).collect(), triangles, ..Mesh::default() }
}

/// A closed ring of `n` points `(r cos θ, r sin θ, z)`, `θ = 2πk/n + phase`.
fn ring(positions: &mut Vec<[f64; 3]>, n: usize, r: f64, z: f64, phase: f64) -> u32 {
    let start = positions.len() as u32;
    for k in 0..n {
        let t = 2.0 * PI * k as f64 / n as f64 + phase;
        positions.push([r * t.cos(), r * t.sin(), z]);
    }
    start
}

/// Quads between two rings of `n` points (each split into two triangles).
fn strip(triangles: &mut Vec<[u32; 3]>, a: u32, b: u32, n: usize) {
    for k in 0..n as u32 {
        let k1 = (k + 1) % n as u32;
        triangles.push([a + k, a + k1, b + k1]);
        triangles.push([a + k, b + k1, b + k]);
    }
}

/// A disc fanned from a centre vertex to a ring of `n` points.
fn fan(positions: &mut Vec<[f64; 3]>, triangles: &mut Vec<[u32; 3]>, ring_start: u32, n: usize, z: f64) {
    let c = positions.len() as u32;
    positions.push([0.0, 0.0, z]);
    for k in 0..n as u32 {
        triangles.push([c, ring_start + (k + 1) % n as u32, ring_start + k]);
    }
}

/// A cone of base radius 1 and height 2 along z with `segments` sides and its base: a surface
/// of revolution without the flip (at the symmetry tolerance) or C_segments.
pub fn cone(segments: usize) -> Mesh {
    let mut positions = Vec::new();
    let mut triangles = Vec::new();
    let base = ring(&mut positions, segments, 1.0, -1.0, 0.0);
    let apex = positions.len() as u32;
    positions.push([0.0, 0.0, 1.0]);
    for k in 0..segments as u32 {
        triangles.push([base + k, base + (k + 1) % segments as u32, apex]);
    }
    fan(&mut positions, &mut triangles, base, segments, -1.0);
    Mesh { positions, triangles, ..Mesh::default() }
}

/// A closed cylinder of radius 1 and height `height` along z with `segments` sides: a surface
/// of revolution with the flip (at the symmetry tolerance) or D_segments.
pub fn cylinder(segments: usize, height: f64) -> Mesh {
    let mut positions = Vec::new();
    let mut triangles = Vec::new();
    let bottom = ring(&mut positions, segments, 1.0, -height / 2.0, 0.0);
    let top = ring(&mut positions, segments, 1.0, height / 2.0, 0.0);
    strip(&mut triangles, bottom, top, segments);
    fan(&mut positions, &mut triangles, bottom, segments, -height / 2.0);
    fan(&mut positions, &mut triangles, top, segments, height / 2.0);
    Mesh { positions, triangles, ..Mesh::default() }
}

/// A hexagonal nut: a hexagonal prism (corner radius 1, height 0.8) with a round hole of radius
/// 0.5 in 36 segments; D6. The flat annuli are strips between the hexagon (sampled at 36
/// points) and the hole, a triangulation that is not itself symmetric.
pub fn hex_nut() -> Mesh {
    let n = 36;
    let (h, hole) = (0.4, 0.5);
    let mut positions = Vec::new();
    let hexagon = |positions: &mut Vec<[f64; 3]>, z: f64| {
        let start = positions.len() as u32;
        for k in 0..n {
            // Six points along each hexagon edge, corners at angles 2πj/6.
            let (edge, s) = (k / 6, (k % 6) as f64 / 6.0);
            let a0 = 2.0 * PI * edge as f64 / 6.0;
            let a1 = 2.0 * PI * (edge + 1) as f64 / 6.0;
            let (x, y) = ((1.0 - s) * a0.cos() + s * a1.cos(), (1.0 - s) * a0.sin() + s * a1.sin());
            positions.push([x, y, z]);
        }
        start
    };
    let out_b = hexagon(&mut positions, -h);
    let out_t = hexagon(&mut positions, h);
    let in_b = ring(&mut positions, n, hole, -h, 0.17);
    let in_t = ring(&mut positions, n, hole, h, 0.17);
    let mut triangles = Vec::new();
    strip(&mut triangles, out_b, out_t, n);
    strip(&mut triangles, in_t, in_b, n);
    strip(&mut triangles, out_t, in_t, n);
    strip(&mut triangles, in_b, out_b, n);
    Mesh { positions, triangles, ..Mesh::default() }
}

/// A square pyramid (base side 2 at z = −0.5, apex at z = 1): C4.
pub fn square_pyramid() -> Mesh {
    let positions = vec![[-1.0, -1.0, -0.5], [1.0, -1.0, -0.5], [1.0, 1.0, -0.5], [-1.0, 1.0, -0.5], [0.0, 0.0, 1.0]];
    let triangles = vec![[0, 2, 1], [0, 3, 2], [0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]];
    Mesh { positions, triangles, ..Mesh::default() }
}

/// An L bracket: an L of two equal arms (2 × 0.5) extruded 1 along z; C2 about the L's diagonal.
pub fn l_bracket() -> Mesh {
    let outline: [[f64; 2]; 6] = [[0.0, 0.0], [2.0, 0.0], [2.0, 0.5], [0.5, 0.5], [0.5, 2.0], [0.0, 2.0]];
    let mut positions = Vec::new();
    for z in [-0.5, 0.5] {
        for p in outline {
            positions.push([p[0] - 0.7, p[1] - 0.7, z]);
        }
    }
    // The L's cap as four triangles (the corner square and two arm rectangles).
    let cap = [[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 5]];
    let mut triangles: Vec<[u32; 3]> = cap.iter().map(|t| [t[0], t[2], t[1]]).collect();
    triangles.extend(cap.iter().map(|t| [t[0] + 6, t[1] + 6, t[2] + 6]));
    for k in 0..6u32 {
        let k1 = (k + 1) % 6;
        triangles.push([k, k1, k1 + 6]);
        triangles.push([k, k1 + 6, k + 6]);
    }
    Mesh { positions, triangles, ..Mesh::default() }
}

/// A cup: an open cylinder wall with a bottom (radius 1, height 2, 48 segments) and a box
/// handle on one side; no rotation symmetry.
pub fn cup() -> Mesh {
    let segments = 48;
    let mut mesh = {
        let mut positions = Vec::new();
        let mut triangles = Vec::new();
        let bottom = ring(&mut positions, segments, 1.0, -1.0, 0.0);
        let top = ring(&mut positions, segments, 1.0, 1.0, 0.0);
        strip(&mut triangles, bottom, top, segments);
        fan(&mut positions, &mut triangles, bottom, segments, -1.0);
        Mesh { positions, triangles, ..Mesh::default() }
    };
    let mut handle = Mesh::cube();
    for p in &mut handle.positions {
        *p = [p[0] * 0.4 + 1.2, p[1] * 0.2, p[2] * 1.2 + 0.1];
    }
    append(&mut mesh, &handle);
    mesh
}

/// The cube with one face (+z) red and the rest white, as two materials: C4 about z.
pub fn cube_with_red_face() -> Mesh {
    let mut mesh = Mesh::cube();
    mesh.materials = vec![
        Material { name: "white".into(), diffuse: [0.9, 0.9, 0.9], texture: None },
        Material { name: "red".into(), diffuse: [0.8, 0.1, 0.1], texture: None },
    ];
    let z = |t: &[u32; 3]| t.iter().all(|&i| mesh.positions[i as usize][2] > 0.0);
    mesh.triangle_materials = Some(mesh.triangles.iter().map(|t| u32::from(z(t))).collect());
    mesh
}

/// SYMSOL II's tetX: the tetrahedron with one face red: C3 about that face's normal.
pub fn tetrahedron_with_red_face() -> Mesh {
    let mut mesh = tetrahedron();
    mesh.materials = vec![
        Material { name: "white".into(), diffuse: [0.9, 0.9, 0.9], texture: None },
        Material { name: "red".into(), diffuse: [0.8, 0.1, 0.1], texture: None },
    ];
    mesh.triangle_materials = Some(vec![1, 0, 0, 0]);
    mesh
}

/// Appends `other`'s triangles and positions to `mesh` (attributes are dropped when only one
/// side has them).
pub fn append(mesh: &mut Mesh, other: &Mesh) {
    let offset = mesh.positions.len() as u32;
    mesh.positions.extend_from_slice(&other.positions);
    mesh.triangles.extend(other.triangles.iter().map(|t| t.map(|i| i + offset)));
    mesh.normals = None;
    mesh.colors = None;
    mesh.uvs = None;
}

/// A torus (ring radius 1, tube radius 0.35) of `major × minor` quads, `2·major·minor`
/// triangles: a surface of revolution with the flip. Dense meshes for the benchmarks.
pub fn torus(major: usize, minor: usize) -> Mesh {
    let mut positions = Vec::with_capacity(major * minor);
    for i in 0..major {
        let u = 2.0 * PI * i as f64 / major as f64;
        for j in 0..minor {
            let v = 2.0 * PI * j as f64 / minor as f64;
            let r = 1.0 + 0.35 * v.cos();
            positions.push([r * u.cos(), r * u.sin(), 0.35 * v.sin()]);
        }
    }
    let at = |i: usize, j: usize| ((i % major) * minor + j % minor) as u32;
    let mut triangles = Vec::with_capacity(2 * major * minor);
    for i in 0..major {
        for j in 0..minor {
            triangles.push([at(i, j), at(i + 1, j), at(i + 1, j + 1)]);
            triangles.push([at(i, j), at(i + 1, j + 1), at(i, j + 1)]);
        }
    }
    Mesh { positions, triangles, ..Mesh::default() }
}

/// `mesh` with every triangle split into four at its edge midpoints, `levels` times (the
/// surface is unchanged; shared edges get one midpoint each).
pub fn subdivided(mesh: &Mesh, levels: u32) -> Mesh {
    let mut out = Mesh { positions: mesh.positions.clone(), triangles: mesh.triangles.clone(), ..Mesh::default() };
    for _ in 0..levels {
        let mut mid = std::collections::HashMap::new();
        let mut triangles = Vec::with_capacity(out.triangles.len() * 4);
        for t in out.triangles.clone() {
            let mut m = [0u32; 3];
            for k in 0..3 {
                let (a, b) = (t[k], t[(k + 1) % 3]);
                let key = (a.min(b), a.max(b));
                m[k] = *mid.entry(key).or_insert_with(|| {
                    let (p, q) = (out.positions[a as usize], out.positions[b as usize]);
                    out.positions.push([(p[0] + q[0]) / 2.0, (p[1] + q[1]) / 2.0, (p[2] + q[2]) / 2.0]);
                    (out.positions.len() - 1) as u32
                });
            }
            triangles.extend([[t[0], m[0], m[2]], [m[0], t[1], m[1]], [m[2], m[1], t[2]], [m[0], m[1], m[2]]]);
        }
        out.triangles = triangles;
    }
    out
}

/// A sphere of radius 1: the icosahedron subdivided `levels` times, its vertices pushed out to
/// the sphere (within 0.2 % of the radius at 3 levels): every rotation at the symmetry
/// tolerance.
pub fn sphere(levels: u32) -> Mesh {
    let mut mesh = subdivided(&icosahedron(), levels);
    for p in &mut mesh.positions {
        let n = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
        *p = p.map(|v| v / n);
    }
    mesh
}

/// A gear: a prism (height 0.4) over a star of `teeth` points at radius 1 and `teeth` notches at
/// radius 0.85; D_teeth.
pub fn gear(teeth: usize) -> Mesh {
    let n = 2 * teeth;
    let mut positions = Vec::new();
    for z in [-0.2, 0.2] {
        for k in 0..n {
            let t = 2.0 * PI * k as f64 / n as f64;
            let r = if k % 2 == 0 { 1.0 } else { 0.85 };
            positions.push([r * t.cos(), r * t.sin(), z]);
        }
    }
    let mut triangles = Vec::new();
    strip(&mut triangles, 0, n as u32, n);
    fan(&mut positions, &mut triangles, 0, n, -0.2);
    fan(&mut positions, &mut triangles, n as u32, n, 0.2);
    Mesh { positions, triangles, ..Mesh::default() }
}
