//! Pascal3D+: `.mat` files hand-assembled in the MATLAB level-5 format (compressed and not),
//! the split rules, crops, rotations and RenderForCNN names.

use std::path::Path;

use hyperpose_data::pascal3d::{self, parse_mat, pascal_rotation, CLASSES};
use hyperpose_data::{DataError, Split};
use nalgebra::{Rotation3, Vector3};

// ---- a minimal level-5 writer, independent of the crate's reader ----

const MI_INT8: u32 = 1;
const MI_UINT8: u32 = 2;
const MI_UINT16: u32 = 4;
const MI_INT32: u32 = 5;
const MI_UINT32: u32 = 6;
const MI_DOUBLE: u32 = 9;
const MI_MATRIX: u32 = 14;
const MI_UTF8: u32 = 16;
const MI_COMPRESSED: u32 = 15;
const MX_STRUCT: u32 = 2;
const MX_CHAR: u32 = 4;
const MX_DOUBLE: u32 = 6;

fn element(ty: u32, data: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    if data.len() <= 4 && !data.is_empty() {
        // Small data element: type and length share the first word.
        out.extend((ty as u16).to_le_bytes());
        out.extend((data.len() as u16).to_le_bytes());
        out.extend(data);
        out.resize(8, 0);
        return out;
    }
    out.extend(ty.to_le_bytes());
    out.extend((data.len() as u32).to_le_bytes());
    out.extend(data);
    while out.len() % 8 != 0 {
        out.push(0);
    }
    out
}

fn matrix(class: u32, dims: &[i32], name: &str, body: &[u8]) -> Vec<u8> {
    let mut m = element(MI_UINT32, &[class.to_le_bytes(), 0u32.to_le_bytes()].concat());
    m.extend(element(MI_INT32, &dims.iter().flat_map(|d| d.to_le_bytes()).collect::<Vec<_>>()));
    // A 0-byte name is a bare 8-byte tag.
    if name.is_empty() {
        m.extend(MI_INT8.to_le_bytes());
        m.extend(0u32.to_le_bytes());
    } else {
        m.extend(element(MI_INT8, name.as_bytes()));
    }
    m.extend(body);
    element(MI_MATRIX, &m)
}

fn double(name: &str, values: &[f64]) -> Vec<u8> {
    let data: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    matrix(MX_DOUBLE, &[1, values.len() as i32], name, &element(MI_DOUBLE, &data))
}

/// A double whose storage is narrowed to uint8, as MATLAB writes small integers.
fn double_as_u8(name: &str, v: u8) -> Vec<u8> {
    matrix(MX_DOUBLE, &[1, 1], name, &element(MI_UINT8, &[v]))
}

/// A char array with miUTF8 data, as MATLAB's v7 writer stores text.
fn chars(name: &str, s: &str) -> Vec<u8> {
    matrix(MX_CHAR, &[1, s.len() as i32], name, &element(MI_UTF8, s.as_bytes()))
}

/// A char array with miUINT16 data (the pre-v7 encoding).
fn chars_u16(name: &str, s: &str) -> Vec<u8> {
    let data: Vec<u8> = s.encode_utf16().flat_map(|c| c.to_le_bytes()).collect();
    matrix(MX_CHAR, &[1, s.len() as i32], name, &element(MI_UINT16, &data))
}

/// A 1×n struct array; `elements[j]` are the field values of element j (unnamed matrices).
fn structure(name: &str, fields: &[&str], elements: &[Vec<Vec<u8>>]) -> Vec<u8> {
    let mut body = element(MI_INT32, &32i32.to_le_bytes());
    let mut names = Vec::new();
    for f in fields {
        let mut n = f.as_bytes().to_vec();
        n.resize(32, 0);
        names.extend(n);
    }
    body.extend(element(MI_INT8, &names));
    for e in elements {
        assert_eq!(e.len(), fields.len());
        for v in e {
            body.extend(v);
        }
    }
    matrix(MX_STRUCT, &[1, elements.len() as i32], name, &body)
}

fn compressed(element_bytes: &[u8]) -> Vec<u8> {
    use std::io::Write;
    let mut z = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::default());
    z.write_all(element_bytes).unwrap();
    let data = z.finish().unwrap();
    let mut out = MI_COMPRESSED.to_le_bytes().to_vec();
    out.extend((data.len() as u32).to_le_bytes());
    out.extend(data);
    out
}

fn mat_file(elements: &[Vec<u8>]) -> Vec<u8> {
    let mut text = b"MATLAB 5.0 MAT-file, Platform: GLNXA64, Created on: Mon Jan  1 00:00:00 2024".to_vec();
    text.resize(116, b' ');
    let mut out = text;
    out.extend([0u8; 8]);
    out.extend(0x0100u16.to_le_bytes());
    out.extend(b"IM");
    for e in elements {
        out.extend(e);
    }
    out
}

struct Obj {
    class: &'static str,
    bbox: [f64; 4],
    truncated: u8,
    occluded: u8,
    difficult: u8,
    az: f64,
    el: f64,
    theta: f64,
    distance: f64,
}

fn record(filename: &str, objects: &[Obj], compress: bool) -> Vec<u8> {
    let objs: Vec<Vec<Vec<u8>>> = objects
        .iter()
        .map(|o| {
            let vp = structure(
                "",
                &["azimuth", "elevation", "theta", "distance", "azimuth_coarse"],
                &[vec![
                    double("", &[o.az]),
                    double("", &[o.el]),
                    double("", &[o.theta]),
                    double("", &[o.distance]),
                    double("", &[o.az.round()]),
                ]],
            );
            vec![
                chars("", o.class),
                double("", &o.bbox),
                double_as_u8("", o.truncated),
                double_as_u8("", o.occluded),
                double_as_u8("", o.difficult),
                vp,
            ]
        })
        .collect();
    let objects = structure("", &["class", "bbox", "truncated", "occluded", "difficult", "viewpoint"], &objs);
    let rec = structure("record", &["filename", "objects"], &[vec![chars("", filename), objects]]);
    let other = double("version", &[1.1]);
    if compress {
        mat_file(&[compressed(&other), compressed(&rec)])
    } else {
        mat_file(&[other, rec])
    }
}

fn car(az: f64, truncated: u8, distance: f64) -> Obj {
    Obj {
        class: "car",
        bbox: [11.0, 21.0, 50.0, 40.0],
        truncated,
        occluded: 0,
        difficult: 0,
        az,
        el: 10.0,
        theta: -5.0,
        distance,
    }
}

#[test]
fn reads_uncompressed_and_compressed_struct_arrays() {
    for compress in [false, true] {
        let bytes = record(
            "2008_000021.jpg",
            &[car(30.0, 0, 5.0), Obj { class: "person", ..car(0.0, 1, 0.0) }, car(200.5, 1, 3.0)],
            compress,
        );
        let rec = parse_mat(&bytes, Path::new("x.mat")).unwrap();
        assert_eq!(rec.filename.as_deref(), Some("2008_000021.jpg"));
        assert_eq!(rec.objects.len(), 3);
        let o = &rec.objects[2];
        assert_eq!(o.class, "car");
        assert_eq!(o.bbox, [11.0, 21.0, 50.0, 40.0]);
        assert!(o.truncated && !o.occluded && !o.difficult);
        assert_eq!((o.azimuth, o.elevation, o.theta, o.distance), (200.5, 10.0, -5.0, 3.0));
        assert_eq!(rec.objects[1].class, "person");
    }
}

#[test]
fn text_stored_as_uint16_is_read() {
    // MATLAB's older char encoding (miUINT16), in a normal and a small data element, plain and
    // compressed, nested in a struct array.
    for compress in [false, true] {
        let obj = structure("", &["class", "bbox"], &[vec![chars_u16("", "car"), double("", &[1.0, 2.0, 3.0, 4.0])]]);
        let rec = structure("record", &["filename", "objects"], &[vec![chars_u16("", "ab"), obj]]);
        let bytes = if compress { mat_file(&[compressed(&rec)]) } else { mat_file(&[rec]) };
        let parsed = parse_mat(&bytes, Path::new("old.mat")).unwrap();
        assert_eq!(parsed.filename.as_deref(), Some("ab"));
        assert_eq!(parsed.objects[0].class, "car");
        assert_eq!(parsed.objects[0].bbox, [1.0, 2.0, 3.0, 4.0]);
    }
}

#[test]
fn mat_without_record_is_a_clear_error() {
    let bytes = mat_file(&[double("something_else", &[1.0])]);
    let err = parse_mat(&bytes, Path::new("Annotations/car_pascal/x.mat")).unwrap_err();
    let msg = err.to_string();
    assert!(msg.contains("x.mat") && msg.contains("no 'record'"), "{msg}");
    for junk in [&b"not a mat file"[..], &[0u8; 200][..], &record("a.jpg", &[car(1.0, 0, 1.0)], true)[..300]] {
        let err = parse_mat(junk, Path::new("junk.mat")).unwrap_err();
        assert!(err.to_string().contains("junk.mat"), "{err}");
    }
}

#[test]
fn rotation_follows_the_ipdf_convention() {
    let r = pascal_rotation(30.0, 10.0, -5.0);
    let (a, e, t) = (30f64.to_radians(), 10f64.to_radians(), (-5f64).to_radians());
    let rz = |x: f64| Rotation3::from_axis_angle(&Vector3::z_axis(), x).into_inner();
    let rx = |x: f64| Rotation3::from_axis_angle(&Vector3::x_axis(), x).into_inner();
    let want = rz(t) * rx(e - std::f64::consts::FRAC_PI_2) * rz(-a);
    assert!((r.into_inner() - want).abs().max() < 1e-12);
    // Zero angles: a quarter turn about x (the camera looks down the object's −y... i.e. Rx(−π/2)).
    let r0 = pascal_rotation(0.0, 0.0, 0.0).into_inner();
    assert!((r0 - rx(-std::f64::consts::FRAC_PI_2)).abs().max() < 1e-12);
}

#[test]
fn synthetic_names_parse_and_negate_tilt() {
    assert_eq!(pascal3d::parse_synthetic_name("02958343_abc_a123_e-4_t7_d2.5.png"), Some((123.0, -4.0, 7.0, 2.5)));
    assert_eq!(pascal3d::parse_synthetic_name("x_a1_e2_t3.png"), None);
    assert_eq!(pascal3d::parse_synthetic_name("x_a1_e2_t3_d4.txt"), None);
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().join("02958343/model1");
    std::fs::create_dir_all(&d).unwrap();
    image::RgbImage::new(4, 4).save(d.join("m_a10_e20_t30_d2.png")).unwrap();
    std::fs::write(d.join("notes.txt"), "x").unwrap();
    let imgs = pascal3d::synthetic_images(dir.path(), &["car".to_string()]).unwrap();
    assert_eq!(imgs.len(), 1);
    assert!(so3_grid::geodesic_distance(&imgs[0].rotation, &pascal_rotation(10.0, 20.0, -30.0)) < 1e-12);
    assert!(pascal3d::synthetic_images(dir.path(), &["boat".to_string()]).is_err());
}

#[test]
fn crop_enlarges_the_box_about_its_centre() {
    // A 100×80 image, white inside [20,60)×[10,50) (0-based), black elsewhere.
    let mut img = image::RgbImage::new(100, 80);
    for y in 10..50 {
        for x in 20..60 {
            img.put_pixel(x, y, image::Rgb([255, 255, 255]));
        }
    }
    // 1-based inclusive box of the white square.
    let out = pascal3d::crop(&img, [21.0, 11.0, 60.0, 50.0], 48);
    assert_eq!(out.dimensions(), (48, 48));
    // The centre is white, the corners show the dark margin that enlarging added.
    assert_eq!(out.get_pixel(24, 24).0, [255, 255, 255]);
    assert!(out.get_pixel(0, 0).0[0] < 100);
    assert!(out.get_pixel(47, 47).0[0] < 100);
    // Margin is (1.1667 − 1)/2 of the side on each edge: ~8 % → about 4 of 48 pixels.
    let dark_cols = (0..48).take_while(|&x| out.get_pixel(x, 24).0[0] < 128).count();
    assert!((3..=5).contains(&dark_cols), "{dark_cols}");
    // A box at the border is clipped, not panicking.
    let edge = pascal3d::crop(&img, [1.0, 1.0, 100.0, 80.0], 16);
    assert_eq!(edge.dimensions(), (16, 16));
}

/// A tiny Pascal3D+ tree for `car` with the common split's files.
fn tiny_root(root: &Path) {
    let w = |p: &str, s: &[u8]| {
        let p = root.join(p);
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(p, s).unwrap();
    };
    w("Image_sets/car_imagenet_train.txt", b"n1\n");
    w("Image_sets/car_imagenet_val.txt", b"n2\n");
    w("PASCAL/VOCdevkit/VOC2012/ImageSets/Main/car_train.txt", b"2008_000001  1\n2008_000002 -1\n2008_000009  1\n");
    w("PASCAL/VOCdevkit/VOC2012/ImageSets/Main/car_val.txt", b"2008_000003  1\n");
    w("Annotations/car_imagenet/n1.mat", &record("n1.JPEG", &[car(10.0, 0, 4.0), car(20.0, 0, 0.0)], true));
    w("Annotations/car_imagenet/n2.mat", &record("n2.JPEG", &[car(30.0, 1, 4.0)], false));
    w("Annotations/car_pascal/2008_000001.mat", &record("2008_000001.jpg", &[car(40.0, 0, 4.0)], true));
    // 2008_000009 has no annotation file: skipped.
    w(
        "Annotations/car_pascal/2008_000003.mat",
        &record("2008_000003.jpg", &[car(50.0, 0, 4.0), car(60.0, 1, 4.0)], true),
    );
    let mut jpeg = Vec::new();
    image::RgbImage::from_pixel(64, 48, image::Rgb([200, 10, 10]))
        .write_to(&mut std::io::Cursor::new(&mut jpeg), image::ImageFormat::Jpeg)
        .unwrap();
    for p in [
        "Images/car_imagenet/n1.JPEG",
        "Images/car_imagenet/n2.JPEG",
        "Images/car_pascal/2008_000001.jpg",
        "Images/car_pascal/2008_000003.jpg",
    ] {
        w(p, &jpeg);
    }
}

#[test]
fn common_split_rules() {
    let dir = tempfile::tempdir().unwrap();
    tiny_root(dir.path());
    let cars = vec!["car".to_string()];
    let train = pascal3d::annotations(dir.path(), Split::Train, &cars).unwrap();
    // n1: one fine object (distance 0 skipped); n2: truncated still trains; VOC train: one.
    let az: Vec<f64> = train.iter().map(|a| a.object.azimuth).collect();
    assert_eq!(az, [10.0, 30.0, 40.0]);
    assert!(!train[1].easy);
    let test = pascal3d::annotations(dir.path(), Split::Test, &cars).unwrap();
    // Test: VOC val, easy only.
    assert_eq!(test.len(), 1);
    assert_eq!(test[0].object.azimuth, 50.0);
    assert!(test[0].image.ends_with("Images/car_pascal/2008_000003.jpg"));
    let v = test[0].list_record();
    assert_eq!(v["class"], "car");
    assert_eq!(v["easy"], true);
    assert_eq!(v["bbox"], serde_json::json!([11.0, 21.0, 50.0, 40.0]));
    assert_eq!(v["rotation"].as_array().unwrap().len(), 9);
    let crop = pascal3d::load_crop(&test[0], 32).unwrap();
    assert_eq!(crop.dimensions(), (32, 32));
    assert!(crop.get_pixel(16, 16).0[0] > 150);
    let counts = pascal3d::count_classes(dir.path(), Split::Train, &cars).unwrap();
    assert_eq!(counts["car"], 3);
    // A missing image list is a missing split naming the list.
    let err = pascal3d::annotations(dir.path(), Split::Train, &["boat".to_string()]).unwrap_err();
    assert!(
        matches!(err, DataError::MissingSplit { .. }) && err.to_string().contains("boat_imagenet_train.txt"),
        "{err}"
    );
}

#[test]
fn class_lists_parse() {
    assert_eq!(pascal3d::parse_classes("all").unwrap().len(), 12);
    assert_eq!(pascal3d::parse_classes("sofa,car").unwrap(), ["car", "sofa"]);
    assert!(pascal3d::parse_classes("person").is_err());
    assert_eq!(CLASSES.len(), pascal3d::SYNSETS.len());
}

#[test]
fn loader_crops_and_mixes_synthetic_images() {
    use hyperpose_data::{DataSource, Loader, LoaderConfig};
    let dir = tempfile::tempdir().unwrap();
    tiny_root(dir.path());
    let synth = dir.path().join("render");
    std::fs::create_dir_all(synth.join("car")).unwrap();
    for i in 0..4 {
        image::RgbImage::from_pixel(20, 10, image::Rgb([0, 0, 255]))
            .save(synth.join(format!("car/x{i}_a{}_e5_t1_d2.png", i * 10)))
            .unwrap();
    }
    let config = LoaderConfig {
        batch_size: 8,
        image_size: 16,
        seed: 4,
        shuffle_buffer: 1,
        workers: 2,
        start_batch: 0,
        label_repeats: Vec::new(),
        in_plane_rotation: Default::default(),
        mirror: Default::default(),
    };
    let source = |synthetic, real_fraction| DataSource::Pascal3d {
        path: dir.path().into(),
        split: Split::Train,
        classes: vec!["car".into()],
        synthetic,
        real_fraction,
    };
    let real_only: Vec<_> =
        Loader::new(source(None, 1.0), config.clone()).unwrap().take(2).map(Result::unwrap).collect();
    assert!(real_only.iter().all(|b| b.labels.iter().all(|&l| l == 5)));
    // Real crops are red (the fixture JPEGs), synthetic images blue.
    let blue = |b: &hyperpose_data::Batch, i: usize| b.images[(i * 3 + 2) * 256 + 8 * 16 + 8] > 0.5;
    assert!(real_only.iter().all(|b| (0..8).all(|i| !blue(b, i))));
    let mixed: Vec<_> =
        Loader::new(source(Some(synth.clone()), 0.25), config.clone()).unwrap().take(8).map(Result::unwrap).collect();
    let n_synth = mixed.iter().map(|b| (0..8).filter(|&i| blue(b, i)).count()).sum::<usize>();
    // 64 draws at 75 % synthetic: far from both 0 and 64.
    assert!((32..=60).contains(&n_synth), "{n_synth}");
    let again: Vec<_> = Loader::new(source(Some(synth), 0.25), LoaderConfig { start_batch: 5, ..config })
        .unwrap()
        .take(3)
        .map(Result::unwrap)
        .collect();
    assert_eq!(again, mixed[5..8]);
}

// ---- files written by other writers: scipy.io.savemat (tests/fixtures/make_scipy_mat.py) ----

fn fixture(name: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(name)
}

/// R = Rz(θ)·Rx(e − π/2)·Rz(−a), written out here independently of the crate.
fn ipdf_rotation(a: f64, e: f64, t: f64) -> nalgebra::Matrix3<f64> {
    let rz = |x: f64| Rotation3::from_axis_angle(&Vector3::z_axis(), x).into_inner();
    let rx = |x: f64| Rotation3::from_axis_angle(&Vector3::x_axis(), x).into_inner();
    rz(t.to_radians()) * rx(e.to_radians() - std::f64::consts::FRAC_PI_2) * rz(-a.to_radians())
}

/// `bytes` with its 116-byte header text replaced by `text`, padded with spaces.
fn with_header_text(bytes: &[u8], text: &str) -> Vec<u8> {
    let mut out = bytes.to_vec();
    let mut t = text.as_bytes().to_vec();
    t.resize(116, b' ');
    out[..116].copy_from_slice(&t);
    out
}

#[test]
fn scipy_savemat_files_are_read() {
    for name in ["scipy_compressed.mat", "scipy_uncompressed.mat"] {
        let path = fixture(name);
        let bytes = std::fs::read(&path).unwrap();
        // These are scipy's headers, without MATLAB's comma after `MAT-file`.
        assert!(bytes.starts_with(b"MATLAB 5.0 MAT-file Platform: posix, Created on: "), "{name}");
        let rec = pascal3d::read_mat(&path).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(rec.filename.as_deref(), Some("2008_000123.jpg"), "{name}");
        assert_eq!(rec.objects.len(), 2, "{name}");
        let car = &rec.objects[0];
        assert_eq!(car.class, "car");
        assert_eq!(car.bbox, [48.0, 95.0, 452.0, 311.0]);
        // truncated 0.0 (double), occluded uint8 1, difficult logical false.
        assert!(!car.truncated && car.occluded && !car.difficult, "{name}: {car:?}");
        assert_eq!((car.azimuth, car.elevation, car.theta, car.distance), (123.5, 12.25, -4.5, 5.75));
        // The person has an empty viewpoint, as Pascal3D+ stores classes outside the 12.
        let person = &rec.objects[1];
        assert_eq!((person.class.as_str(), person.bbox, person.distance), ("person", [1.0, 2.0, 30.0, 40.0], 0.0));
        assert!(person.truncated);

        // Through the split: the car (not easy: occluded) trains, with the IPDF rotation.
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        let w = |p: &str, s: &[u8]| {
            let p = root.join(p);
            std::fs::create_dir_all(p.parent().unwrap()).unwrap();
            std::fs::write(p, s).unwrap();
        };
        w("Image_sets/car_imagenet_train.txt", b"");
        w("Image_sets/car_imagenet_val.txt", b"");
        w("PASCAL/VOCdevkit/VOC2012/ImageSets/Main/car_train.txt", b"2008_000123  1\n");
        w("Annotations/car_pascal/2008_000123.mat", &bytes);
        let train = pascal3d::annotations(root, Split::Train, &["car".to_string()]).unwrap();
        assert_eq!(train.len(), 1, "{name}");
        let a = &train[0];
        assert!(a.image.ends_with("Images/car_pascal/2008_000123.jpg"));
        assert!(!a.easy);
        let want = ipdf_rotation(123.5, 12.25, -4.5);
        assert!((a.rotation.matrix() - want).abs().max() < 1e-12, "{name}: {} vs {want}", a.rotation.matrix());
    }
}

#[test]
fn any_level5_header_text_is_accepted() {
    let scipy = std::fs::read(fixture("scipy_compressed.mat")).unwrap();
    for text in [
        "MATLAB 5.0 MAT-file, written by Octave 8.4.0, 2024-01-01 00:00:00 UTC",
        "MATLAB 5.0 MAT-file, Platform: GLNXA64, Created on: Mon Jan  1 00:00:00 2024",
        "MATLAB 5.0 MAT-file",
        "MATLAB 5.0 MAT-file Platform: nt, Created on: Mon Jan  1 00:00:00 2024 HDF5 schema 1.00 .",
    ] {
        let rec = parse_mat(&with_header_text(&scipy, text), Path::new("octave.mat")).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(rec.objects[0].class, "car", "{text}");
        assert_eq!(rec.objects[0].azimuth, 123.5, "{text}");
    }
    // A null-padded header text (as scipy itself pads) is fine too: the fixture is one.
    assert!(scipy[..116].ends_with(&[0, 0, 0]));
    for (text, want) in [
        ("MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Mon Jan  1 00:00:00 2024 HDF5 schema 1.00 .", "7.3"),
        ("MATLAB 4.0 MAT-file, Platform: posix", "does not start with 'MATLAB 5.0 MAT-file'"),
        ("MATLAB 5.0 MAT-fil", "does not start with 'MATLAB 5.0 MAT-file'"),
        ("", "does not start with 'MATLAB 5.0 MAT-file'"),
    ] {
        let msg = parse_mat(&with_header_text(&scipy, text), Path::new("other.mat")).unwrap_err().to_string();
        assert!(msg.starts_with("other.mat: ") && msg.contains(want), "{text}: {msg}");
        assert!(!msg.contains('\n'), "{msg:?}");
    }
}

/// Every error is one line naming the file, without colour codes or paths into the registry.
fn assert_one_line(err: &DataError, file: &str, what: &str) -> String {
    let msg = err.to_string();
    assert!(!msg.contains('\n'), "{what}: {msg:?}");
    assert!(!msg.contains('\x1b'), "{what}: {msg:?}");
    assert!(!msg.contains(".cargo") && !msg.contains("registry") && !msg.contains(".rs:"), "{what}: {msg:?}");
    assert!(msg.contains(file), "{what}: {msg:?}");
    msg
}

#[test]
fn corrupt_mat_files_are_one_line_errors() {
    let scipy = std::fs::read(fixture("scipy_uncompressed.mat")).unwrap();
    let compressed = std::fs::read(fixture("scipy_compressed.mat")).unwrap();
    let mut cases: Vec<(String, Vec<u8>)> = vec![
        ("zero-length".into(), Vec::new()),
        ("half a header".into(), scipy[..60].to_vec()),
        ("text".into(), b"\x1b[31mnot a mat file\x1b[0m\nsecond line".to_vec()),
    ];
    for cut in [128, 136, 200, 1000, scipy.len() - 8] {
        cases.push((format!("truncated at {cut}"), scipy[..cut].to_vec()));
    }
    for cut in [136, 300, compressed.len() - 4] {
        cases.push((format!("compressed, truncated at {cut}"), compressed[..cut].to_vec()));
    }
    let mut garbage = scipy[..128].to_vec();
    garbage.extend((0..400u32).map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8));
    cases.push(("garbage after a valid header".into(), garbage));
    let mut tag_garbage = scipy[..128].to_vec();
    tag_garbage.extend(MI_MATRIX.to_le_bytes());
    tag_garbage.extend(64u32.to_le_bytes());
    tag_garbage.extend([0xee; 64]);
    cases.push(("a matrix element of garbage".into(), tag_garbage));
    let mut bad_zlib = compressed.clone();
    for b in &mut bad_zlib[140..200] {
        *b ^= 0x5a;
    }
    cases.push(("corrupt zlib stream".into(), bad_zlib));
    let mut version = scipy.clone();
    version[124..126].copy_from_slice(&0x0200u16.to_le_bytes());
    cases.push(("wrong version bytes".into(), version));
    let mut endian = scipy.clone();
    endian[126..128].copy_from_slice(b"XX");
    cases.push(("bad endian indicator".into(), endian));
    let record_not_struct = with_header_text(&mat_file(&[double("record", &[1.0])]), "MATLAB 5.0 MAT-file");
    cases.push(("record is a double".into(), record_not_struct));

    let path = Path::new("Annotations/car_pascal/2008_000123.mat");
    for (what, bytes) in &cases {
        let err = parse_mat(bytes, path).expect_err(what);
        let msg = assert_one_line(&err, "Annotations/car_pascal/2008_000123.mat", what);
        println!("{what}: {msg}");
    }
    // Our own words where the header is at fault.
    let msg = |i: usize| parse_mat(&cases[i].1, path).unwrap_err().to_string();
    assert!(msg(0).contains("empty file"), "{}", msg(0));
    assert!(msg(1).contains("truncated") && msg(1).contains("60 bytes"), "{}", msg(1));
    let find = |w: &str| cases.iter().position(|(what, _)| what == w).unwrap();
    assert!(msg(find("wrong version bytes")).contains("version 0x0200"));
    for (i, (what, _)) in cases.iter().enumerate() {
        if what.contains("truncated at") && what != "truncated at 128" {
            assert!(msg(i).contains(": truncated: the variable at byte 128 declares"), "{what}: {}", msg(i));
        }
    }
    assert!(msg(find("truncated at 128")).contains("holds no variables"));
    assert!(msg(find("corrupt zlib stream")).contains("does not inflate"));
    assert!(msg(find("garbage after a valid header")).contains("not a readable MATLAB level-5 file"));
    assert!(msg(find("bad endian indicator")).contains("'XX'"));
    // From a file on disk, read_mat names it too.
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("broken.mat");
    std::fs::write(&file, &scipy[..500]).unwrap();
    assert_one_line(&pascal3d::read_mat(&file).unwrap_err(), "broken.mat", "read_mat");
    assert_one_line(&pascal3d::read_mat(&dir.path().join("missing.mat")).unwrap_err(), "missing.mat", "missing");
}

#[test]
fn names_from_the_dataset_files_stay_inside_it() {
    let cars = vec!["car".to_string()];
    for bad in ["../../../../etc/passwd", "/etc/passwd", "sub/../../x.jpg", "a\nb.jpg"] {
        let dir = tempfile::tempdir().unwrap();
        tiny_root(dir.path());
        let mat = "Annotations/car_pascal/2008_000003.mat";
        std::fs::write(dir.path().join(mat), record(bad, &[car(50.0, 0, 4.0)], true)).unwrap();
        let err = pascal3d::annotations(dir.path(), Split::Test, &cars).unwrap_err();
        let msg = assert_one_line(&err, "2008_000003.mat", bad);
        assert!(msg.contains("record.filename"), "{msg}");
        assert!(matches!(err, DataError::Format { .. }), "{err:?}");
    }
    // An id in an image list that climbs out of Annotations/ is refused with its line.
    let dir = tempfile::tempdir().unwrap();
    tiny_root(dir.path());
    std::fs::write(dir.path().join("Image_sets/car_imagenet_val.txt"), "n2\n../../../outside\n").unwrap();
    let err = pascal3d::annotations(dir.path(), Split::Train, &cars).unwrap_err();
    let msg = assert_one_line(&err, "car_imagenet_val.txt", "id");
    assert!(msg.contains("line 2") && msg.contains(".."), "{msg}");
    // Plain names and `./` still work.
    let dir = tempfile::tempdir().unwrap();
    tiny_root(dir.path());
    std::fs::write(
        dir.path().join("Annotations/car_pascal/2008_000003.mat"),
        record("./2008_000003.jpg", &[car(50.0, 0, 4.0)], true),
    )
    .unwrap();
    let test = pascal3d::annotations(dir.path(), Split::Test, &cars).unwrap();
    assert!(pascal3d::load_crop(&test[0], 8).is_ok());
}

#[test]
fn crops_use_the_stored_pixels_of_exif_turned_photos() {
    // Pascal3D+'s boxes were drawn on the stored pixels (MATLAB's imread ignores EXIF): a photo
    // tagged "turn 90° clockwise" (tests/fixtures/exif_orientation_6.jpg, 24×16 stored with a red
    // block in its top-left 8×6 pixels) is cropped as stored.
    let dir = tempfile::tempdir().unwrap();
    tiny_root(dir.path());
    let jpeg = std::fs::read(fixture("exif_orientation_6.jpg")).unwrap();
    std::fs::write(dir.path().join("Images/car_pascal/2008_000003.jpg"), jpeg).unwrap();
    let mut red_box = car(50.0, 0, 4.0);
    red_box.bbox = [1.0, 1.0, 8.0, 6.0];
    std::fs::write(
        dir.path().join("Annotations/car_pascal/2008_000003.mat"),
        record("2008_000003.jpg", &[red_box], true),
    )
    .unwrap();
    let test = pascal3d::annotations(dir.path(), Split::Test, &["car".to_string()]).unwrap();
    let c = pascal3d::load_crop(&test[0], 8).unwrap();
    let p = c.get_pixel(4, 4).0;
    assert!(p[0] > 200 && p[1] < 60 && p[2] < 60, "the crop is of the red block: {p:?}");
    // load_image (for photos given to `predict`) turns it upright: 16 wide, 24 high.
    assert_eq!(pascal3d::load_image(&test[0].image).unwrap().dimensions(), (16, 24));
    assert_eq!(pascal3d::load_stored_image(&test[0].image).unwrap().dimensions(), (24, 16));
}

#[cfg(unix)]
#[test]
fn synthetic_folder_loops_are_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().join("car");
    std::fs::create_dir_all(&d).unwrap();
    image::RgbImage::new(4, 4).save(d.join("m_a10_e20_t30_d2.png")).unwrap();
    std::os::unix::fs::symlink(&d, d.join("loop")).unwrap();
    let err = pascal3d::synthetic_images(dir.path(), &["car".to_string()]).unwrap_err();
    assert_one_line(&err, "loop", "symlink loop");
}
