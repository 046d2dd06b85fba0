//! The mesh renderer: its camera convention, symmetric poses drawing the same image, the
//! randomisation, and refused options.

use hyperpose_mesh::{primitives, Material, Mesh};
use hyperpose_render::{example_rng, example_rotation, Background, MeshRenderer, Randomization, RenderOptions, View};
use nalgebra::{Rotation3, Vector3};
use rand::SeedableRng;

fn red(p: &image::Rgb<u8>) -> bool {
    p.0[0] > 120 && p.0[1] < 60 && p.0[2] < 60
}

/// Two squares in the plane z = 0: red at `red_at`, white at `−red_at`.
fn two_squares(red_at: [f64; 2]) -> Mesh {
    let mut positions = Vec::new();
    let mut triangles = Vec::new();
    for (k, c) in [red_at, [-red_at[0], -red_at[1]]].iter().enumerate() {
        let base = positions.len() as u32;
        for (dx, dy) in [(-0.2, -0.2), (0.2, -0.2), (0.2, 0.2), (-0.2, 0.2)] {
            positions.push([c[0] + dx, c[1] + dy, 0.0]);
        }
        let _ = k;
        triangles.push([base, base + 1, base + 2]);
        triangles.push([base, base + 2, base + 3]);
    }
    Mesh {
        positions,
        triangles,
        materials: vec![
            Material { name: "red".into(), diffuse: [0.9, 0.05, 0.05], texture: None },
            Material { name: "white".into(), diffuse: [1.0, 1.0, 1.0], texture: None },
        ],
        triangle_materials: Some(vec![0, 0, 1, 1]),
        ..Mesh::default()
    }
}

#[test]
fn the_camera_is_opencvs_x_right_y_down_looking_along_z() {
    let plain = View::plain(64);
    let right = MeshRenderer::new(&two_squares([0.5, 0.0]), RenderOptions::default()).unwrap();
    let img = right.render(&Rotation3::identity(), &plain);
    let reds: Vec<(u32, u32)> = img.enumerate_pixels().filter(|(_, _, p)| red(p)).map(|(x, y, _)| (x, y)).collect();
    assert!(!reds.is_empty());
    assert!(reds.iter().all(|&(x, _)| x > 32), "+x is to the right");
    let down = MeshRenderer::new(&two_squares([0.0, 0.5]), RenderOptions::default()).unwrap();
    let img = down.render(&Rotation3::identity(), &plain);
    assert!(img.enumerate_pixels().filter(|(_, _, p)| red(p)).all(|(_, y, _)| y > 32), "+y is down");

    // The cube's red +z face faces away from a camera looking along +z, and towards it after a
    // half-turn about x.
    let cube = MeshRenderer::new(&primitives::cube_with_red_face(), RenderOptions::default()).unwrap();
    let front = cube.render(&Rotation3::identity(), &plain);
    assert!(!red(front.get_pixel(32, 32)));
    let turned = cube.render(&Rotation3::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI), &plain);
    assert!(red(turned.get_pixel(32, 32)));
}

#[test]
fn symmetric_poses_draw_the_same_image() {
    let cube = MeshRenderer::new(&primitives::cube(), RenderOptions::default()).unwrap();
    let r = example_rotation(3, "cube", 7);
    let a = cube.render(&r, &View::plain(96));
    for s in so3_grid::symmetry::octahedral().iter().skip(1).take(6) {
        let b = cube.render(&(r * s), &View::plain(96));
        let diff: u64 = a.iter().zip(b.iter()).map(|(x, y)| u64::from(x.abs_diff(*y))).sum();
        assert!((diff as f64) / (a.len() as f64) < 0.2, "mean difference {}", diff as f64 / a.len() as f64);
    }
    // A pose that is not a symmetry draws a different image.
    let other = cube.render(&(r * Rotation3::from_euler_angles(0.3, 0.2, 0.1)), &View::plain(96));
    let diff: u64 = a.iter().zip(other.iter()).map(|(x, y)| u64::from(x.abs_diff(*y))).sum();
    assert!((diff as f64) / (a.len() as f64) > 2.0);
}

#[test]
fn the_object_fills_the_frame_as_symsol_does() {
    // A sphere-like icosahedron of circumradius 1 covers about 64 % of the width.
    let ico = MeshRenderer::new(&primitives::icosahedron(), RenderOptions::default()).unwrap();
    let img = ico.render(&Rotation3::identity(), &View::plain(100));
    let cols: Vec<u32> = img.enumerate_pixels().filter(|(_, _, p)| p.0 != [255, 255, 255]).map(|(x, _, _)| x).collect();
    let width = cols.iter().max().unwrap() - cols.iter().min().unwrap() + 1;
    assert!((52..=66).contains(&width), "{width} px of 100");
}

#[test]
fn randomisation_is_seeded_and_varies_per_image() {
    let cube = MeshRenderer::new(&primitives::cube(), RenderOptions::default()).unwrap();
    let rand = Randomization::camera();
    rand.validate().unwrap();
    let view = |i| rand.draw(64, &mut example_rng(0, "cube", i));
    let r = example_rotation(0, "cube", 1);
    let a = cube.render(&r, &view(1));
    assert_eq!(a, cube.render(&r, &view(1)), "same seed, same image");
    assert_ne!(a, cube.render(&r, &view(2)));
    assert_ne!(a.get_pixel(0, 0).0, [255, 255, 255], "a noise background");
    let bad = Randomization { scale: 0.9, ..Randomization::none() };
    assert!(bad.validate().unwrap_err().to_string().contains("scale jitter"));
    let empty = Randomization { background: Background::Images(Default::default()), ..Randomization::none() };
    assert!(empty.validate().is_err());
    let imgs = vec![image::RgbImage::from_pixel(50, 40, image::Rgb([0, 200, 0]))];
    let bg = Randomization { background: Background::Images(imgs.into()), ..Randomization::none() };
    let img = cube.render(&r, &bg.draw(32, &mut rand_chacha::ChaCha8Rng::seed_from_u64(1)));
    assert_eq!(img.get_pixel(0, 0).0, [0, 200, 0]);
}

#[test]
fn bad_options_and_meshes_are_refused() {
    let e = MeshRenderer::new(&primitives::cube(), RenderOptions { supersample: 0, ..RenderOptions::default() });
    assert!(e.unwrap_err().to_string().contains("supersample"));
    let e = MeshRenderer::new(&Mesh::default(), RenderOptions::default());
    assert!(e.unwrap_err().to_string().contains("no vertices"));
}
