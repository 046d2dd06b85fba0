//! In-plane rotation and mirror images: a turned or mirrored render is the render of the turned
//! or mirrored pose, and the loader changes images and labels together, reproducibly.

use std::f64::consts::{FRAC_PI_2, PI, TAU};

use hyperpose_data::augment::{
    camera_roll, mirror_and_roll, mirror_image, mirror_label, roll_example, roll_label, rotate_image, world_mirror,
    InPlaneRotation, Mirror, LIGHT_LINE_DEG,
};
use hyperpose_data::render::{RenderOptions, Renderer};
use hyperpose_data::{DataSource, Loader, LoaderConfig, Shape};
use nalgebra::Rotation3;
use so3_grid::{geodesic_distance, to_row_major_f32, uniform_rotations};

/// Mean absolute difference per channel, in 0..=255 units.
fn mae(a: &image::RgbImage, b: &image::RgbImage) -> f64 {
    assert_eq!(a.dimensions(), b.dimensions());
    let sum: u64 = a.as_raw().iter().zip(b.as_raw()).map(|(x, y)| u64::from(x.abs_diff(*y))).sum();
    sum as f64 / a.as_raw().len() as f64
}

/// The default renderer with its light turned about the camera axis by `angle`.
fn lit(angle: f64) -> Renderer {
    let l = RenderOptions::default().light_dir;
    let l = camera_roll(angle) * nalgebra::Vector3::from(l);
    Renderer::new(RenderOptions { light_dir: [l.x, l.y, l.z], ..RenderOptions::default() }).unwrap()
}

#[test]
fn a_turned_render_is_the_render_of_the_turned_pose() {
    // The marked solids have no symmetry about the camera axis that could hide a wrong sign.
    let shapes = [Shape::TetX, Shape::CylO, Shape::SphereX, Shape::Cube];
    let base = lit(0.0);
    let poses = uniform_rotations(11, 4);
    for (k, r) in poses.iter().enumerate() {
        let shape = shapes[k % shapes.len()];
        let img = base.render(shape, r, 64);
        for angle in [FRAC_PI_2, PI, 3.0 * FRAC_PI_2, 0.7, -2.2] {
            let (turned, label) = roll_example(&img, r, angle);
            let truth = lit(angle).render(shape, &label, 64);
            let exact = mae(&turned, &truth);
            // The wrong way round: the image turned one way, the label the other.
            let wrong = mae(&turned, &lit(-angle).render(shape, &(camera_roll(-angle) * r), 64));
            // Quarter turns move whole pixels (the anti-aliased edges differ by rounding);
            // other angles resample, which softens edges by about a pixel.
            let tol = if (angle / FRAC_PI_2).fract() == 0.0 { 0.3 } else { 3.0 };
            assert!(exact < tol, "{shape:?} at {angle}: {exact} ≥ {tol}");
            // (At 180° both ways are the same turn.)
            if angle != PI {
                assert!(wrong > 3.0 * exact.max(1.0), "{shape:?} at {angle}: the wrong turn is as close ({wrong})");
            }
            eprintln!("{shape:?} {angle:.2}: {exact:.3} (wrong way {wrong:.2})");
        }
    }
}

#[test]
fn quarter_turns_permute_pixels_exactly() {
    let r = Rotation3::from_euler_angles(0.4, 1.0, -0.3);
    let img = lit(0.0).render(Shape::SphereX, &r, 33);
    // image's rotate270 is a quarter turn counter-clockwise.
    assert_eq!(rotate_image(&img, FRAC_PI_2), image::imageops::rotate270(&img));
    assert_eq!(rotate_image(&img, PI), image::imageops::rotate180(&img));
    assert_eq!(rotate_image(&img, -FRAC_PI_2), image::imageops::rotate90(&img));
    assert_eq!(rotate_image(&img, TAU), img);
    assert_eq!(rotate_image(&img, 0.0), img);
    // A turn and its inverse give the image back, up to the resampling's blur.
    let back = rotate_image(&rotate_image(&img, 0.5), -0.5);
    let (blur, moved) = (mae(&back, &img), mae(&rotate_image(&img, 0.5), &img));
    eprintln!("there and back {blur:.2}, turned {moved:.2}");
    assert!(blur < 5.0, "{blur}");
    assert!(moved > 2.0 * blur, "{moved} vs {blur}");
}

#[test]
fn labels_turn_by_the_camera_roll() {
    for r in uniform_rotations(12, 20) {
        for angle in [0.0, FRAC_PI_2, 1.3, -4.0] {
            let got = roll_label(&to_row_major_f32(&r), angle);
            let want = to_row_major_f32(&(camera_roll(angle) * r));
            assert!(got.iter().zip(want).all(|(g, w)| (g - w).abs() < 1e-6), "{got:?} vs {want:?}");
        }
        // A quarter turn only moves and negates entries: exact in f32.
        let m = to_row_major_f32(&r);
        let q = roll_label(&m, FRAC_PI_2);
        assert_eq!(q, [-m[3], -m[4], -m[5], m[0], m[1], m[2], m[6], m[7], m[8]]);
    }
    // The roll turns the scene counter-clockwise on screen: image +x goes to +y.
    let v = camera_roll(FRAC_PI_2) * nalgebra::Vector3::x();
    assert!((v - nalgebra::Vector3::y()).norm() < 1e-12);
}

#[test]
fn angles_are_seeded_per_item_and_cover_their_range() {
    assert_eq!(InPlaneRotation::from_name("quarter-turns"), Some(InPlaneRotation::QuarterTurns));
    assert_eq!(InPlaneRotation::from_name("uniform"), Some(InPlaneRotation::Uniform { max_deg: 180.0 }));
    assert_eq!(InPlaneRotation::from_name("uniform:30"), Some(InPlaneRotation::Uniform { max_deg: 30.0 }));
    for bad in ["quarter", "uniform:0", "uniform:-5", "uniform:181", "uniform:x", "uniform:", "uniform:nan"] {
        assert_eq!(InPlaneRotation::from_name(bad), None, "{bad}");
    }
    for m in [
        InPlaneRotation::None,
        InPlaneRotation::QuarterTurns,
        InPlaneRotation::Uniform { max_deg: 180.0 },
        InPlaneRotation::Uniform { max_deg: 22.5 },
    ] {
        assert_eq!(InPlaneRotation::from_name(&m.name()), Some(m));
    }
    let limited: Vec<f64> = (0..400).map(|p| InPlaneRotation::Uniform { max_deg: 30.0 }.angle(3, p)).collect();
    let max = 30f64.to_radians();
    assert!(limited.iter().all(|a| (-max..max).contains(a)));
    let left = limited.iter().filter(|&&a| a < 0.0).count();
    assert!((160..240).contains(&left), "{left}");
    assert!(limited.iter().any(|&a| a > 0.9 * max) && limited.iter().any(|&a| a < -0.9 * max));
    let quarters: Vec<f64> = (0..400).map(|p| InPlaneRotation::QuarterTurns.angle(3, p)).collect();
    for k in 0..4 {
        let n = quarters.iter().filter(|&&a| a == f64::from(k) * FRAC_PI_2).count();
        assert!((70..130).contains(&n), "quarter {k} drawn {n} times in 400");
    }
    let uniform: Vec<f64> = (0..400).map(|p| InPlaneRotation::Uniform { max_deg: 180.0 }.angle(3, p)).collect();
    assert!(uniform.iter().all(|a| (0.0..TAU).contains(a)));
    let below_pi = uniform.iter().filter(|&&a| a < PI).count();
    assert!((160..240).contains(&below_pi), "{below_pi}");
    assert_eq!(InPlaneRotation::Uniform { max_deg: 180.0 }.angle(3, 17), uniform[17]);
    assert_ne!(InPlaneRotation::Uniform { max_deg: 180.0 }.angle(4, 17), uniform[17]);
    assert!((0..50).all(|p| InPlaneRotation::None.angle(3, p) == 0.0));
}

fn take(config: LoaderConfig, n: usize) -> Vec<hyperpose_data::Batch> {
    let source = DataSource::Synthetic { shapes: vec![Shape::TetX, Shape::Cube], seed: 5 };
    Loader::new(source, config).unwrap().take(n).map(Result::unwrap).collect()
}

/// Batches of 4 at 32² from seed 2, one worker, in file order.
fn stream_config(in_plane_rotation: InPlaneRotation, mirror: Mirror, start_batch: u64) -> LoaderConfig {
    LoaderConfig {
        batch_size: 4,
        image_size: 32,
        seed: 2,
        shuffle_buffer: 1,
        workers: 1,
        start_batch,
        label_repeats: Vec::new(),
        in_plane_rotation,
        mirror,
    }
}

#[test]
fn the_loader_turns_images_and_labels_together_and_resumes() {
    let config = |turn, start_batch| stream_config(turn, Mirror::None, start_batch);
    let plain = take(config(InPlaneRotation::None, 0), 3);
    let turned = take(config(InPlaneRotation::Uniform { max_deg: 180.0 }, 0), 3);
    let plane = 3 * 32 * 32;
    for (k, (a, b)) in plain.iter().zip(&turned).enumerate() {
        assert_eq!(a.labels, b.labels);
        for i in 0..4 {
            let angle = InPlaneRotation::Uniform { max_deg: 180.0 }.angle(2, (k * 4 + i) as u64);
            assert_eq!(b.rotations[i], roll_label(&a.rotations[i], angle));
            // The batch's image is the plain one turned by the same angle.
            let img = planar_to_image(&a.images[i * plane..(i + 1) * plane], 32);
            let want = rotate_image(&img, angle);
            let got = planar_to_image(&b.images[i * plane..(i + 1) * plane], 32);
            assert_eq!(got, want, "batch {k} item {i}");
            let ra =
                Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_row_slice(&a.rotations[i].map(f64::from)));
            let rb =
                Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_row_slice(&b.rotations[i].map(f64::from)));
            let expected = angle.min(TAU - angle);
            assert!((geodesic_distance(&ra, &rb) - expected).abs() < 1e-4);
        }
    }
    // Resuming at batch 2 yields the uninterrupted run's third batch, turned alike.
    assert_eq!(take(config(InPlaneRotation::Uniform { max_deg: 180.0 }, 2), 1)[0], turned[2]);
}

fn planar_to_image(planar: &[f32], size: u32) -> image::RgbImage {
    let n = (size * size) as usize;
    image::RgbImage::from_fn(size, size, |c, r| {
        let k = (r * size + c) as usize;
        image::Rgb([0, 1, 2].map(|ch| (planar[ch * n + k] * 255.0).round() as u8))
    })
}

fn rotation_of(m: &[f64; 9]) -> Rotation3<f64> {
    Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_row_slice(m))
}

#[test]
fn a_mirrored_render_is_the_render_of_the_mirrored_pose() {
    let base = lit(0.0);
    let line = LIGHT_LINE_DEG.to_radians();
    // The light's screen direction is the line: the world mirror leaves the light in place.
    let l = nalgebra::Vector3::from(RenderOptions::default().light_dir);
    let m = nalgebra::Matrix3::from_row_slice(&world_mirror(line));
    assert!((m * l - l).norm() < 1e-12);
    for (k, r) in uniform_rotations(12, 16).iter().enumerate() {
        let shape = Shape::ALL[k % Shape::ALL.len()];
        let img = base.render(shape, r, 64);
        let mirrored = mirror_image(&img, line);
        let label = rotation_of(&mirror_label(&so3_grid::to_row_major(r), line, shape));
        // A proper rotation, so the renderer can draw it.
        let lm = *label.matrix();
        assert!((lm.transpose() * lm - nalgebra::Matrix3::identity()).norm() < 1e-12);
        assert!((lm.determinant() - 1.0).abs() < 1e-12);
        let exact = mae(&mirrored, &base.render(shape, &label, 64));
        // The nearest wrong guesses: the unmirrored pose, and the mirror across another line,
        // which is exact in geometry but mirrors the light with the scene.
        let unmirrored = mae(&mirrored, &img);
        let other = 0.3;
        let label_other = rotation_of(&mirror_label(&so3_grid::to_row_major(r), other, shape));
        let off_light = mae(&mirror_image(&img, other), &base.render(shape, &label_other, 64));
        eprintln!("{shape:?}: {exact:.3} (unmirrored {unmirrored:.2}, across 17° {off_light:.2})");
        assert!(exact < 3.0, "{shape:?}: {exact}");
        // A wrong guess must read clearly worse (a view with the sphere's mark hidden is
        // its own mirror image, so it is told apart by the light alone).
        let wrong = unmirrored.max(off_light);
        assert!(wrong > 3.0 * exact.max(0.5), "{shape:?}: a wrong mirror is as close ({unmirrored}, {off_light})");
    }
}

/// Pixels that show a mark (tetX's red face, cylO's and sphereX's red-brown marks): far
/// redder than the grey body and the white background.
fn mark_mask(img: &image::RgbImage) -> Vec<bool> {
    img.pixels().map(|p| i32::from(p[0]) - i32::from(p[1]) > 60).collect()
}

#[test]
fn a_mirrored_mark_lands_where_the_renderer_draws_it() {
    // The whole-image error above barely sees a small mark in the wrong place (a dot is a
    // few dozen of 4096 pixels), so compare the mark's own pixels, on views that show it.
    let base = lit(0.0);
    let line = LIGHT_LINE_DEG.to_radians();
    for shape in [Shape::TetX, Shape::CylO, Shape::SphereX] {
        let mut views = 0;
        for r in uniform_rotations(7, 400).iter().filter(|r| hyperpose_data::render::marks_visible(shape, r)) {
            let img = base.render(shape, r, 64);
            let mirrored = mark_mask(&mirror_image(&img, line));
            let seen = mirrored.iter().filter(|&&m| m).count();
            if seen < 12 {
                continue; // a mark seen edge-on: too few pixels to place
            }
            let label = rotation_of(&mirror_label(&so3_grid::to_row_major(r), line, shape));
            let drawn = mark_mask(&base.render(shape, &label, 64));
            let overlap = mirrored.iter().zip(&drawn).filter(|(a, b)| **a && **b).count();
            assert!(
                overlap * 10 >= seen * 7,
                "{shape:?}: the mirrored image's mark ({seen} pixels) and the render's at the mirrored label overlap in {overlap}"
            );
            views += 1;
            if views == 12 {
                break;
            }
        }
        assert!(views >= 6, "{shape:?}: only {views} views with a visible mark");
    }
}

#[test]
fn mirror_then_turn_is_one_resample_of_both() {
    let r = Rotation3::from_euler_angles(0.4, 1.0, -0.3);
    let img = lit(0.0).render(Shape::TetX, &r, 48);
    let rot = to_row_major_f32(&r);
    let line = LIGHT_LINE_DEG.to_radians();
    // No mirror: exactly the turn alone, image and label.
    let (plain, plain_label) = mirror_and_roll(&img, &rot, None, 0.7);
    assert_eq!(plain, rotate_image(&img, 0.7));
    assert_eq!(plain_label, roll_label(&rot, 0.7));
    // A quarter turn after the mirror: the label is Rz·M·R·P, the image the mirror turned.
    let (both, label) = mirror_and_roll(&img, &rot, Some((line, Shape::TetX)), FRAC_PI_2);
    let want = camera_roll(FRAC_PI_2) * rotation_of(&mirror_label(&so3_grid::to_row_major(&r), line, Shape::TetX));
    let got = rotation_of(&label.map(f64::from));
    assert!(geodesic_distance(&got, &want) < 1e-6);
    let two_steps = rotate_image(&mirror_image(&img, line), FRAC_PI_2);
    assert!(mae(&both, &two_steps) < 0.5, "{}", mae(&both, &two_steps));
    // And it is what the renderer draws at that label, its light turned with the image.
    assert!(mae(&both, &lit(FRAC_PI_2).render(Shape::TetX, &want, 48)) < 3.0);
}

#[test]
fn mirror_names_parse_and_coins_are_fair_and_seeded() {
    for (name, want) in [("none", Mirror::None), ("light", Mirror::Light), ("line:30", Mirror::Line { deg: 30.0 })] {
        assert_eq!(Mirror::from_name(name), Some(want));
        assert_eq!(Mirror::from_name(&want.name()), Some(want));
    }
    for bad in ["mirror", "line:180", "line:-1", "line:x", "line:NaN"] {
        assert_eq!(Mirror::from_name(bad), None, "{bad}");
    }
    assert!((0..100).all(|p| !Mirror::None.flips(3, p)));
    let flips: Vec<bool> = (0..2000).map(|p| Mirror::Light.flips(3, p)).collect();
    let n = flips.iter().filter(|f| **f).count();
    assert!((900..1100).contains(&n), "{n} of 2000 mirrored");
    assert_eq!(flips, (0..2000).map(|p| Mirror::Light.flips(3, p)).collect::<Vec<_>>());
    assert_ne!(flips, (0..2000).map(|p| Mirror::Light.flips(4, p)).collect::<Vec<_>>());
}

#[test]
fn the_loader_mirrors_images_and_labels_together_and_resumes() {
    let config = |mirror, start_batch| stream_config(InPlaneRotation::Uniform { max_deg: 60.0 }, mirror, start_batch);
    let plain = take(config(Mirror::None, 0), 3);
    let mirrored = take(config(Mirror::Light, 0), 3);
    let plane = 3 * 32 * 32;
    let (mut flipped, mut kept) = (0, 0);
    for (k, (a, b)) in plain.iter().zip(&mirrored).enumerate() {
        assert_eq!(a.labels, b.labels);
        for i in 0..4 {
            let p = (k * 4 + i) as u64;
            let turn = InPlaneRotation::Uniform { max_deg: 60.0 }.angle(2, p);
            let got = planar_to_image(&b.images[i * plane..(i + 1) * plane], 32);
            if Mirror::Light.flips(2, p) {
                flipped += 1;
                // The same pose underneath: the plain item, turned back, then mirrored and turned.
                let plain_rot = roll_label(&a.rotations[i], -turn);
                let shape = Shape::from_label(a.labels[i].into()).expect("a SYMSOL label");
                let line = LIGHT_LINE_DEG.to_radians();
                let (_, want) = mirror_and_roll(&image::RgbImage::new(1, 1), &plain_rot, Some((line, shape)), turn);
                let d =
                    geodesic_distance(&rotation_of(&b.rotations[i].map(f64::from)), &rotation_of(&want.map(f64::from)));
                assert!(d < 1e-5, "batch {k} item {i}: {d}");
            } else {
                kept += 1;
                assert_eq!(b.rotations[i], a.rotations[i]);
                assert_eq!(got, planar_to_image(&a.images[i * plane..(i + 1) * plane], 32));
            }
        }
    }
    assert!(flipped > 0 && kept > 0, "{flipped} mirrored, {kept} kept");
    assert_eq!(take(config(Mirror::Light, 2), 1)[0], mirrored[2]);
}

#[test]
fn the_loader_refuses_mirrors_of_pascal3d() {
    let source = DataSource::Pascal3d {
        path: std::env::temp_dir().join("no-such-pascal3d"),
        split: hyperpose_data::Split::Train,
        classes: vec!["car".into()],
        synthetic: None,
        real_fraction: 0.25,
    };
    let Err(e) = Loader::new(source, LoaderConfig { mirror: Mirror::Light, ..LoaderConfig::default() }) else {
        panic!("a mirror of Pascal3D+ was accepted");
    };
    assert!(e.to_string().contains("SYMSOL data only"), "{e}");
}
