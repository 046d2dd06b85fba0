//! The folder format: rotation forms against SciPy's numbers, symmetries from objects.json and
//! per-line equivalents, the default split, boxes and crops, and a rendered folder that loads the
//! same batches as the TFDS folder of the same seed.

use hyperpose_data::folder::{self, default_split, parse_rotation};
use hyperpose_data::symsol::{write_tfds, WriteSpec};
use hyperpose_data::{render, DataSource, Loader, LoaderConfig, Location, Shape, Split};
use serde_json::json;
use std::path::Path;

fn at() -> Location {
    Location::line("annotations.jsonl", 1)
}

fn close(r: &nalgebra::Rotation3<f64>, rows: &[f64; 9], tol: f64) {
    let m = so3_grid::to_row_major(r);
    for (a, b) in m.iter().zip(rows) {
        assert!((a - b).abs() <= tol, "{m:?} vs {rows:?}");
    }
}

#[test]
// SciPy's digits as printed, one of which happens to be 1/√2.
#[allow(clippy::approx_constant)]
fn rotation_forms_match_scipy() {
    // SciPy 1.17.1: Rotation.from_euler('ZYX', [30, 45, 60], degrees=True).as_matrix().
    let intrinsic = [
        0.6123724356957946,
        0.2803300858899106,
        0.7391989197401166,
        0.35355339059327373,
        0.7391989197401166,
        -0.573223304703363,
        -0.7071067811865476,
        0.6123724356957945,
        0.35355339059327395,
    ];
    let r = parse_rotation(&json!({"euler_deg": [30, 45, 60], "order": "ZYX"}), &at()).unwrap();
    close(&r, &intrinsic, 1e-12);
    let r = parse_rotation(&json!({"euler_deg": [30, 45, 60], "order": "ZYX", "extrinsic": false}), &at()).unwrap();
    close(&r, &intrinsic, 1e-12);
    // from_euler('zyx', …): extrinsic.
    let extrinsic = [
        0.6123724356957947,
        -0.35355339059327373,
        0.7071067811865477,
        0.7803300858899107,
        0.12682648404432229,
        -0.6123724356957946,
        0.12682648404432179,
        0.9267766952966371,
        0.35355339059327384,
    ];
    let r = parse_rotation(&json!({"euler_deg": [30, 45, 60], "order": "ZYX", "extrinsic": true}), &at()).unwrap();
    close(&r, &extrinsic, 1e-12);
    // from_quat([x, y, z, w]) = [0.1, 0.2, 0.3, 0.92736…]; ours is [w, x, y, z].
    let quat = [
        0.74,
        -0.5164171097297422,
        0.43094473981982817,
        0.5964171097297423,
        0.8,
        -0.06547236990991409,
        -0.3109447398198282,
        0.3054723699099141,
        0.9,
    ];
    let r = parse_rotation(&json!({"quaternion_wxyz": [0.9273618495495704, 0.1, 0.2, 0.3]}), &at()).unwrap();
    close(&r, &quat, 1e-12);
    let r = parse_rotation(&json!({"matrix": quat}), &at()).unwrap();
    close(&r, &quat, 0.0);
    // docs/datasets.md's worked example (the upright mug): both forms are one rotation, and it
    // takes the mug's axis (object +z) to the image's up (camera −y).
    let a = parse_rotation(&json!({"matrix": [1, 0, 0, 0, 0, -1, 0, 1, 0]}), &at()).unwrap();
    let b = parse_rotation(&json!({"euler_deg": [90, 0, 0], "order": "XYZ"}), &at()).unwrap();
    assert!((a.matrix() - b.matrix()).norm() < 1e-12);
    assert!((a * nalgebra::Vector3::z() - nalgebra::Vector3::new(0.0, -1.0, 0.0)).norm() < 1e-12);
    // Errors: two forms, none, a bad order, a reflection, a bad quaternion norm.
    for (v, says) in [
        (json!({"matrix": quat, "quaternion_wxyz": [1, 0, 0, 0]}), "give one"),
        (json!({}), "needs one of"),
        (json!({"euler_deg": [1, 2, 3], "order": "ZYQ"}), "unknown Euler order"),
        (json!({"matrix": [1, 0, 0, 0, 1, 0, 0, 0, -1]}), "not a rotation"),
        (json!({"quaternion_wxyz": [0, 0, 0, 0]}), "unit quaternion"),
        (json!([1, 0, 0, 0]), "must be an object"),
    ] {
        let e = parse_rotation(&v, &at()).unwrap_err().to_string();
        assert!(e.contains(says) && e.contains("annotations.jsonl: line 1"), "{v}: {e}");
    }
}

#[test]
fn the_default_split_holds_out_one_image_in_ten_stably() {
    let names: Vec<String> = (0..5000).map(|i| format!("images/{i:05}.jpg")).collect();
    let test = names.iter().filter(|n| default_split(n) == Split::Test).count();
    assert!((400..600).contains(&test), "{test} of 5000 in the test split");
    // A pure function of the path.
    assert!(names.iter().all(|n| default_split(n) == default_split(&n.clone())));
}

fn write(dir: &Path, name: &str, text: &str) {
    std::fs::write(dir.join(name), text).unwrap();
}

#[test]
fn instances_carry_boxes_symmetries_and_equivalents() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::create_dir_all(d.join("img")).unwrap();
    let mut img = image::RgbImage::from_pixel(100, 80, image::Rgb([255, 255, 255]));
    for y in 20..40 {
        for x in 50..70 {
            img.put_pixel(x, y, image::Rgb([200, 0, 0]));
        }
    }
    img.save(d.join("img/a.png")).unwrap();
    image::GrayImage::from_pixel(10, 10, image::Luma([7])).save(d.join("img/b.png")).unwrap();
    write(
        d,
        "objects.json",
        r#"{"box": {"symmetry": "cyl:2"}, "bolt": {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}, "plain": "none"}"#,
    );
    let rz90 = [0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0];
    let lines = [
        json!({"image": "img/a.png", "object": "box", "split": "test", "bbox": [50, 20, 70, 40], "rotation": {"matrix": rz90}}),
        json!({"image": "img/a.png", "object": "bolt", "split": "test", "rotation": {"quaternion_wxyz": [1, 0, 0, 0]}}),
        json!({"image": "img/b.png", "object": "plain", "split": "train", "rotation": {"euler_deg": [0, 0, 90], "order": "XYZ"}}),
        json!({"image": "img/b.png", "object": "plain", "split": "test", "rotation": {"matrix": rz90},
               "equivalent": [[-1, 0, 0, 0, -1, 0, 0, 0, 1], rz90]}),
    ];
    let text: String = lines.iter().map(|l| format!("{l}\n")).collect();
    write(d, "annotations.jsonl", &text);
    assert_eq!(folder::object_names(d).unwrap(), ["bolt", "box", "plain"]);
    let test = folder::instances(d, Split::Test, &[]).unwrap();
    assert_eq!(test.len(), 3);
    let (bx, bolt, plain) = (&test[0], &test[1], &test[2]);
    assert_eq!(bx.bbox, Some([50.0, 20.0, 70.0, 40.0]));
    assert_eq!(bx.equivalent().len(), 4, "cyl:2 is the 2-fold dihedral group");
    // R·S: the first equivalent is R itself, and each is R times a group element.
    close(&bx.equivalent()[0], &rz90, 0.0);
    for e in &bx.equivalent() {
        let s = bx.rotation.inverse() * e;
        assert!((s.matrix()[(2, 2)].abs() - 1.0).abs() < 1e-9, "S = Rᵀ·E keeps z up to sign");
    }
    assert_eq!(bolt.equivalent().len(), 360);
    assert_eq!(plain.equivalent().len(), 2, "a line's own equivalents replace the object's, R counted once");
    assert!(plain.at.to_string().ends_with("annotations.jsonl: line 4"), "{}", plain.at);
    // The crop of the box is mostly the red square; the whole image is mostly white.
    let crop = bx.load(16).unwrap();
    assert_eq!(crop.dimensions(), (16, 16));
    assert!(crop.get_pixel(8, 8)[1] < 30);
    let whole = bolt.load(16).unwrap();
    assert!(whole.get_pixel(1, 1)[1] > 200);
    // A greyscale image loads as RGB.
    assert_eq!(plain.load(8).unwrap().get_pixel(0, 0).0, [7, 7, 7]);
    // Selection by object, and an unknown object in the selection is an error.
    assert_eq!(folder::instances(d, Split::Test, &["bolt".into()]).unwrap().len(), 1);
    assert_eq!(folder::instances(d, Split::Train, &[]).unwrap().len(), 1);
    let e = folder::instances(d, Split::Test, &["cup".into()]).unwrap_err().to_string();
    assert!(e.contains("no object 'cup'") && e.contains("bolt, box, plain"), "{e}");
    assert_eq!(folder::count_objects(d, Split::Test).unwrap()["plain"], 1);
    // The loader labels by the dataset's sorted object list (bolt 0, box 1, plain 2).
    let source = DataSource::Folder { path: d.to_path_buf(), split: Split::Test, objects: Vec::new() };
    let cfg = LoaderConfig { batch_size: 3, image_size: 8, shuffle_buffer: 0, workers: 1, ..LoaderConfig::default() };
    let b = Loader::new(source, cfg).unwrap().next().unwrap().unwrap();
    assert_eq!(b.labels, [1, 0, 2]);
    assert_eq!(b.rotations[0], so3_grid::to_row_major_f32(&bx.rotation));
    // Evaluation sees exactly the training crop.
    let source = DataSource::Folder { path: d.to_path_buf(), split: Split::Test, objects: Vec::new() };
    let (samples, n) = hyperpose_data::open_samples(&source, Some(8)).unwrap();
    assert_eq!(n, Some(3));
    let samples: Vec<_> = samples.map(Result::unwrap).collect();
    for (k, s) in samples.iter().enumerate() {
        let mut planar = vec![0f32; 3 * 64];
        hyperpose_data::loader::write_planar(&s.image, &mut planar);
        assert_eq!(planar, b.images[k * 192..(k + 1) * 192], "sample {k}");
    }
    assert_eq!((samples[0].class.as_str(), samples[0].bbox), ("box", Some([50.0, 20.0, 70.0, 40.0])));
    assert_eq!(samples[1].equivalent.len(), 360);
    // Mirrors are refused: the dataset gives no mirror symmetry.
    let source = DataSource::Folder { path: d.to_path_buf(), split: Split::Test, objects: Vec::new() };
    let cfg = LoaderConfig { mirror: hyperpose_data::augment::Mirror::Light, ..LoaderConfig::default() };
    let e = Loader::new(source, cfg).err().expect("mirror refused").to_string();
    assert!(e.contains("folder") && e.contains("mirror symmetry"), "{e}");
}

#[test]
fn without_objects_json_every_object_is_asymmetric_and_a_bad_objects_json_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    image::RgbImage::new(8, 8).save(d.join("a.png")).unwrap();
    write(
        d,
        "annotations.jsonl",
        r#"{"image": "a.png", "split": "test", "rotation": {"quaternion_wxyz": [0, 1, 0, 0]}}"#,
    );
    let inst = folder::instances(d, Split::Test, &[]).unwrap();
    assert_eq!(inst[0].object, "object");
    assert_eq!(inst[0].equivalent().len(), 1);
    write(d, "objects.json", r#"{"object": "sphere"}"#);
    let e = folder::instances(d, Split::Test, &[]).unwrap_err().to_string();
    assert!(e.contains("objects.json") && e.contains("object 'object'") && e.contains("unknown symmetry"), "{e}");
    assert!(!e.contains('\n'));
    write(d, "objects.json", "[1, 2]");
    let e = folder::instances(d, Split::Test, &[]).unwrap_err().to_string();
    assert!(e.contains("objects.json") && e.contains("JSON object"), "{e}");
    std::fs::remove_file(d.join("objects.json")).unwrap();
    write(d, "annotations.jsonl", "\n");
    let e = folder::instances(d, Split::Test, &[]).unwrap_err().to_string();
    assert!(e.contains("no annotations"), "{e}");
}

#[test]
fn a_rendered_folder_loads_the_batches_of_the_tfds_folder_of_the_same_seed() {
    let dir = tempfile::tempdir().unwrap();
    let spec = WriteSpec {
        shapes: vec![Shape::Cube, Shape::TetX],
        train_per_shape: 5,
        test_per_shape: 3,
        size: 24,
        seed: 9,
        progress: false,
    };
    write_tfds(&dir.path().join("tfds"), &spec, render::synthetic_example).unwrap();
    let summary = folder::write_folder(&dir.path().join("folder"), &spec, render::synthetic_example).unwrap();
    assert_eq!(summary.splits.iter().map(|s| s.1).sum::<u64>(), 16);
    // Writing again is refused, and nothing partial is left beside it.
    assert!(folder::write_folder(&dir.path().join("folder"), &spec, render::synthetic_example).is_err());
    let names: Vec<String> =
        std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    assert_eq!(names.len(), 2, "{names:?}");
    for split in [Split::Train, Split::Test] {
        let cfg = LoaderConfig { batch_size: 4, image_size: 24, seed: 5, workers: 1, ..LoaderConfig::default() };
        let tfds = DataSource::Symsol { path: dir.path().join("tfds"), split, shapes: spec.shapes.clone() };
        let fold = DataSource::Folder { path: dir.path().join("folder"), split, objects: Vec::new() };
        let a: Vec<_> = Loader::new(tfds, cfg.clone()).unwrap().take(5).map(Result::unwrap).collect();
        let b: Vec<_> = Loader::new(fold, cfg).unwrap().take(5).map(Result::unwrap).collect();
        for (x, y) in a.iter().zip(&b) {
            assert_eq!(x.images, y.images, "{split:?}: images differ");
            assert_eq!(x.rotations, y.rotations, "{split:?}: rotations differ");
        }
    }
    // Resuming at batch k gives the uninterrupted stream's batch k, as for every source.
    let fold = || DataSource::Folder { path: dir.path().join("folder"), split: Split::Train, objects: Vec::new() };
    let cfg = LoaderConfig { batch_size: 3, image_size: 24, seed: 2, workers: 1, ..LoaderConfig::default() };
    let all: Vec<_> = Loader::new(fold(), cfg.clone()).unwrap().take(6).map(Result::unwrap).collect();
    let resumed = Loader::new(fold(), LoaderConfig { start_batch: 4, ..cfg }).unwrap().next().unwrap().unwrap();
    assert_eq!(resumed, all[4]);
    assert_ne!(all[0].rotations, all[4].rotations, "epochs are reshuffled");
    // The marked solid's visibility-aware equivalents travel on its lines; the cube's come from
    // objects.json; both match the TFDS annotations.
    let tfds: Vec<_> = hyperpose_data::symsol::examples(&dir.path().join("tfds"), Split::Test, &spec.shapes)
        .unwrap()
        .map(Result::unwrap)
        .collect();
    let fold = folder::instances(&dir.path().join("folder"), Split::Test, &[]).unwrap();
    assert_eq!(tfds.len(), fold.len());
    for (t, f) in tfds.iter().zip(&fold) {
        assert_eq!(t.shape.name(), f.object);
        assert_eq!(t.equivalent.len(), f.equivalent().len(), "{}", f.object);
        // (Matrix differences: arccos near 1 cannot resolve f32 rounding.)
        for e in &t.equivalent {
            let d = f.equivalent().iter().map(|g| (e.matrix() - g.matrix()).norm()).fold(f64::INFINITY, f64::min);
            assert!(d < 1e-6, "{}: an equivalent is {d} away", f.object);
        }
    }
}
