//! The symmetry search against known groups: the SYMSOL solids and everyday parts, each in
//! random frames with shuffled vertices and triangles, and colour-broken variants.

use hyperpose_mesh::primitives;
use hyperpose_mesh::symmetry::{find_symmetry, standard_elements, MeshSymmetry, SymmetryKind, SymmetryOptions};
use hyperpose_mesh::Mesh;
use nalgebra::{Matrix3, Rotation3, Vector3};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// `mesh` in a random frame (rotation `q`, a translation, a scale), vertices and triangles
/// shuffled and each triangle's corners turned.
fn scrambled(mesh: &Mesh, seed: u64) -> (Mesh, Matrix3<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let q = so3_grid::uniform_rotation(&mut rng).into_inner();
    let t = Vector3::new(rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0));
    let scale = rng.random_range(0.01..100.0);
    let moved = mesh.transformed(&(q * scale), &t);
    let mut order: Vec<usize> = (0..moved.positions.len()).collect();
    order.shuffle(&mut rng);
    let mut new_index = vec![0u32; order.len()];
    for (new, &old) in order.iter().enumerate() {
        new_index[old] = new as u32;
    }
    let positions = order.iter().map(|&i| moved.positions[i]).collect();
    let mut tris: Vec<(usize, [u32; 3])> =
        moved.triangles.iter().enumerate().map(|(k, t)| (k, t.map(|i| new_index[i as usize]))).collect();
    tris.shuffle(&mut rng);
    for (_, t) in &mut tris {
        t.rotate_left(rng.random_range(0..3));
    }
    let triangle_materials = moved.triangle_materials.as_ref().map(|m| tris.iter().map(|(k, _)| m[*k]).collect());
    let colors = moved.colors.as_ref().map(|c| order.iter().map(|&i| c[i]).collect());
    let triangles = tris.iter().map(|(_, t)| *t).collect();
    (Mesh { positions, triangles, triangle_materials, normals: None, colors, uvs: None, ..moved }, q)
}

/// Every expected element (in the mesh's own frame, conjugated into the scrambled frame by `q`)
/// has a found element within 1°, and the counts agree.
fn assert_group(found: &MeshSymmetry, expected: &[Rotation3<f64>], q: &Matrix3<f64>, what: &str) {
    assert_eq!(found.elements.len(), expected.len(), "{what}: {}", found.describe());
    for e in expected {
        let target = q * e.matrix() * q.transpose();
        let best = found
            .elements
            .iter()
            .map(|f| so3_grid::rotation::angle_from_trace((f.matrix().transpose() * target).trace()))
            .fold(f64::INFINITY, f64::min);
        assert!(
            best < 1f64.to_radians(),
            "{what}: an expected element is {:.2}° from the found ones",
            best.to_degrees()
        );
    }
}

fn check(name: &str, mesh: &Mesh, kind: SymmetryKind, expected: &[Rotation3<f64>], seeds: std::ops::Range<u64>) {
    for seed in seeds {
        let (m, q) = scrambled(mesh, seed);
        let found = find_symmetry(&m, &SymmetryOptions::default()).unwrap();
        assert_eq!(found.kind, kind, "{name}, frame {seed}: found {}", found.describe());
        assert_group(&found, expected, &q, &format!("{name}, frame {seed}"));
        assert!(
            so3_grid::rotation::angle_from_trace(found.elements[0].matrix().trace()) < 1e-6,
            "{name}: the identity comes first"
        );
    }
}

fn turns_about_z(n: u32) -> Vec<Rotation3<f64>> {
    standard_elements(SymmetryKind::Cyclic(n), 0)
}

#[test]
fn symsol_polyhedra_have_their_groups() {
    check("tet", &primitives::tetrahedron(), SymmetryKind::Tetrahedral, &so3_grid::symmetry::tetrahedral(), 0..3);
    check("cube", &primitives::cube(), SymmetryKind::Octahedral, &so3_grid::symmetry::octahedral(), 0..3);
    check("icosa", &primitives::icosahedron(), SymmetryKind::Icosahedral, &so3_grid::symmetry::icosahedral(), 0..3);
}

#[test]
fn cone_and_cylinder_are_continuous() {
    for (name, mesh, flip) in [
        ("cone", primitives::cone(96), false),
        ("cyl", primitives::cylinder(96, 2.0), true),
        ("disc", primitives::cylinder(96, 0.3), true),
    ] {
        for seed in 0..2 {
            let (m, q) = scrambled(&mesh, seed);
            let found = find_symmetry(&m, &SymmetryOptions::default()).unwrap();
            assert_eq!(found.kind, SymmetryKind::Revolution { flip }, "{name}: {}", found.describe());
            let axis = Vector3::from(found.axis.unwrap());
            assert!((q * Vector3::z()).dot(&axis).abs() > 0.9999, "{name}: axis {axis:?}");
            assert_eq!(found.elements.len(), if flip { 720 } else { 360 });
            assert!(found.describe().starts_with("continuous about ["), "{}", found.describe());
        }
    }
}

#[test]
fn gears_of_many_teeth_have_their_order() {
    for teeth in [24u32, 32] {
        let d = standard_elements(SymmetryKind::Dihedral(teeth), 0);
        check(&format!("gear {teeth}"), &primitives::gear(teeth as usize), SymmetryKind::Dihedral(teeth), &d, 0..1);
    }
}

#[test]
fn vertex_colours_break_symmetries_in_any_frame() {
    // The cube with its +z corners red: the colours interpolate over the sides; C4 about z.
    let mut cube = primitives::cube();
    cube.colors =
        Some(cube.positions.iter().map(|p| if p[2] > 0.0 { [0.9, 0.1, 0.1] } else { [0.9, 0.9, 0.9] }).collect());
    check("cube, red top corners", &cube, SymmetryKind::Cyclic(4), &turns_about_z(4), 0..2);
}

#[test]
fn symsol_ii_marked_solids_lose_their_symmetry() {
    // cylO: a red dot at the cylinder's equator keeps only the half-turn through it.
    let mut cyl = primitives::subdivided(&primitives::cylinder(48, 2.0), 1);
    let dot = cyl.positions.iter().position(|p| p[2].abs() < 1e-9 && p[0] > 0.999).expect("a vertex at the equator");
    cyl.colors =
        Some((0..cyl.positions.len()).map(|i| if i == dot { [0.9, 0.1, 0.1] } else { [0.9, 0.9, 0.9] }).collect());
    let (m, q) = scrambled(&cyl, 5);
    let found = find_symmetry(&m, &SymmetryOptions::default()).unwrap();
    assert_eq!(found.kind, SymmetryKind::Cyclic(2), "cylO: {}", found.describe());
    let through = Vector3::from(cyl.positions[dot]).normalize();
    assert!((q * through).dot(&Vector3::from(found.axis.unwrap())).abs() > 0.999, "the half-turn's axis is the dot's");
    // sphereX: an X of two arcs and a dot on a sphere leave no rotation.
    let mut ball = primitives::sphere(4);
    let marked = |p: &[f64; 3]| {
        let x = p[2] > 0.7 && (p[0].abs() - p[1].abs()).abs() < 0.06;
        let d = p[0] < -0.97;
        x || d
    };
    ball.colors =
        Some(ball.positions.iter().map(|p| if marked(p) { [0.75, 0.3, 0.13] } else { [0.9, 0.9, 0.9] }).collect());
    let (m, _) = scrambled(&ball, 6);
    assert_eq!(find_symmetry(&m, &SymmetryOptions::default()).unwrap().kind, SymmetryKind::None, "sphereX");
}

#[test]
fn a_sphere_has_every_rotation() {
    let (m, _) = scrambled(&primitives::sphere(3), 4);
    let found = find_symmetry(&m, &SymmetryOptions::default()).unwrap();
    assert_eq!(found.kind, SymmetryKind::Sphere, "{}", found.describe());
    assert_eq!(found.elements.len(), 576);
}

#[test]
fn a_cylinder_as_tall_as_wide_is_found_though_its_moments_are_equal() {
    // Surface moments of a closed cylinder of radius 1 are isotropic near height 1.8.
    let (m, q) = scrambled(&primitives::cylinder(96, 1.8), 7);
    let found = find_symmetry(&m, &SymmetryOptions::default()).unwrap();
    assert_eq!(found.kind, SymmetryKind::Revolution { flip: true }, "{}", found.describe());
    assert!((q * Vector3::z()).dot(&Vector3::from(found.axis.unwrap())).abs() > 0.9999);
}

#[test]
fn everyday_parts_have_their_groups() {
    let d6 = standard_elements(SymmetryKind::Dihedral(6), 0);
    check("nut", &primitives::hex_nut(), SymmetryKind::Dihedral(6), &d6, 0..3);
    check("pyramid", &primitives::square_pyramid(), SymmetryKind::Cyclic(4), &turns_about_z(4), 0..3);
    // The L's diagonal half-turn: about (1, 1, 0) through the centroid.
    let half =
        Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(Vector3::new(1.0, 1.0, 0.0)), std::f64::consts::PI);
    check("bracket", &primitives::l_bracket(), SymmetryKind::Cyclic(2), &[Rotation3::identity(), half], 0..3);
    check("cup", &primitives::cup(), SymmetryKind::None, &[Rotation3::identity()], 0..3);
}

#[test]
fn a_coloured_face_breaks_the_symmetry() {
    check("cube, red +z", &primitives::cube_with_red_face(), SymmetryKind::Cyclic(4), &turns_about_z(4), 0..3);
    // tetX: C3 about the red face's normal.
    let tet = primitives::tetrahedron_with_red_face();
    let [a, b, c] = tet.corners(0);
    let normal = nalgebra::Unit::new_normalize((b - a).cross(&(c - a)));
    let c3: Vec<Rotation3<f64>> =
        (0..3).map(|k| Rotation3::from_axis_angle(&normal, 2.0 * std::f64::consts::PI * f64::from(k) / 3.0)).collect();
    check("tetX", &tet, SymmetryKind::Cyclic(3), &c3, 0..3);
    // Without colours the same meshes have their full groups.
    let plain = SymmetryOptions { use_color: false, ..SymmetryOptions::default() };
    assert_eq!(find_symmetry(&primitives::cube_with_red_face(), &plain).unwrap().kind, SymmetryKind::Octahedral);
}

#[test]
fn a_vertex_coloured_wedge_breaks_a_cylinder() {
    let mut mesh = primitives::cylinder(96, 2.0);
    let colors: Vec<[f32; 3]> = mesh
        .positions
        .iter()
        .map(|p| if p[0] > 0.97 && p[2] > 0.0 { [0.9, 0.1, 0.1] } else { [0.9, 0.9, 0.9] })
        .collect();
    mesh.colors = Some(colors);
    let found = find_symmetry(&mesh, &SymmetryOptions::default()).unwrap();
    // The red wedge on the top ring is fixed by no turn about z; its mirror image across z = 0
    // is white, so no half-turn keeps it either.
    assert_eq!(found.kind, SymmetryKind::None, "{}", found.describe());
}

#[test]
fn bad_options_and_meshes_are_refused() {
    let bad = SymmetryOptions { tolerance: 0.0, ..SymmetryOptions::default() };
    assert!(find_symmetry(&primitives::cube(), &bad).unwrap_err().to_string().contains("tolerance"));
    let mut m = primitives::cube();
    m.positions[0][1] = f64::INFINITY;
    assert!(find_symmetry(&m, &SymmetryOptions::default()).unwrap_err().to_string().contains("not finite"));
}
