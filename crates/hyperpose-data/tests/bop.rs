//! The BOP reader against small datasets written here in the BOP layout, JSON files byte for byte
//! as the BOP toolkit's `inout.save_json` writes them, images made by pasting SYMSOL renders into
//! a larger canvas at known boxes.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};

use hyperpose_data::bop::{self, BopOptions};
use hyperpose_data::objects::named_symmetry;
use hyperpose_data::{render, DataError, Shape};
use nalgebra::{Matrix3, Rotation3};
use serde_json::{json, Value};

// ---- a writer of the BOP toolkit's JSON layout, independent of the reader ----

/// A float as Python's `repr` (and so `json.dumps`) writes it: the shortest digits that read
/// back, fixed notation for decimal exponents -4..16 (always with a fractional part), otherwise
/// `1.5e-05` / `1e+16`.
fn py_float(f: f64) -> String {
    assert!(f.is_finite());
    if f == 0.0 {
        return if f.is_sign_negative() { "-0.0" } else { "0.0" }.to_string();
    }
    let s = format!("{f:e}");
    let (mantissa, exp) = s.split_once('e').unwrap();
    let exp: i32 = exp.parse().unwrap();
    let (sign, mantissa) = mantissa.strip_prefix('-').map_or(("", mantissa), |m| ("-", m));
    let digits: String = mantissa.chars().filter(|c| *c != '.').collect();
    let body = if (-4..16).contains(&exp) {
        let point = exp + 1;
        if point <= 0 {
            format!("0.{}{digits}", "0".repeat((-point) as usize))
        } else if point as usize >= digits.len() {
            format!("{digits}{}.0", "0".repeat(point as usize - digits.len()))
        } else {
            format!("{}.{}", &digits[..point as usize], &digits[point as usize..])
        }
    } else {
        let m = if digits.len() == 1 { digits.clone() } else { format!("{}.{}", &digits[..1], &digits[1..]) };
        format!("{m}e{}{:02}", if exp < 0 { '-' } else { '+' }, exp.abs())
    };
    format!("{sign}{body}")
}

/// `json.dumps(v, sort_keys=True)`.
fn py_dumps(v: &Value) -> String {
    match v {
        Value::Null => "null".into(),
        Value::Bool(b) => b.to_string(),
        Value::Number(n) if n.is_f64() => py_float(n.as_f64().unwrap()),
        Value::Number(n) => n.to_string(),
        Value::String(s) => serde_json::to_string(s).unwrap(),
        Value::Array(items) => format!("[{}]", items.iter().map(py_dumps).collect::<Vec<_>>().join(", ")),
        Value::Object(map) => {
            let mut keys: Vec<&String> = map.keys().collect();
            keys.sort();
            let items: Vec<String> =
                keys.iter().map(|k| format!("{}: {}", serde_json::to_string(k).unwrap(), py_dumps(&map[*k]))).collect();
            format!("{{{}}}", items.join(", "))
        }
    }
}

/// `inout.save_json` of a dict keyed by ints: keys sorted numerically, one entry per line.
fn toolkit_json(content: &BTreeMap<u32, Value>) -> String {
    let mut out = String::from("{\n");
    for (i, (k, v)) in content.iter().enumerate() {
        out.push_str(&format!("  \"{k}\": {}", py_dumps(v)));
        if i + 1 != content.len() {
            out.push(',');
        }
        out.push('\n');
    }
    out.push('}');
    out
}

fn save_json(path: &Path, content: &BTreeMap<u32, Value>) {
    fs::create_dir_all(path.parent().unwrap()).unwrap();
    fs::write(path, toolkit_json(content)).unwrap();
}

#[test]
fn the_writer_matches_the_toolkit_layout() {
    // Expected strings from running the toolkit's save_json (Python 3) on the same content.
    for (f, py) in [
        (1.0, "1.0"),
        (0.1, "0.1"),
        (1e-5, "1e-05"),
        (1e16, "1e+16"),
        (123456789012345.0, "123456789012345.0"),
        (1234567890123456.0, "1234567890123456.0"),
        (-0.0, "-0.0"),
        (6.123233995736766e-17, "6.123233995736766e-17"),
        (0.0001, "0.0001"),
        (0.00012345, "0.00012345"),
        (-2.5e-7, "-2.5e-07"),
        (1.5e300, "1.5e+300"),
        (0.1 + 0.2, "0.30000000000000004"),
    ] {
        assert_eq!(py_float(f), py, "{f:e}");
    }
    let id = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
    let content = BTreeMap::from([
        (
            10,
            json!([{"obj_id": 3, "cam_t_m2c": [-105.3577515, 0.0, 1014.8770132],
                    "cam_R_m2c": [1.0, -0.0, 6.123233995736766e-17, 0.0, 1.0, 0.0, 1e-05, 0.0, 1.0]}]),
        ),
        (2, json!([])),
        (
            0,
            json!([{"obj_id": 1, "cam_t_m2c": [0.0, 0.0, 1e16],
                    "cam_R_m2c": [0.0001, 123456789012345.0, 0.1, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]},
                   {"obj_id": 2, "cam_t_m2c": [1.5, 2.25, 3.0], "cam_R_m2c": id}]),
        ),
    ]);
    assert_eq!(
        toolkit_json(&content),
        "{\n  \"0\": [{\"cam_R_m2c\": [0.0001, 123456789012345.0, 0.1, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], \"cam_t_m2c\": \
         [0.0, 0.0, 1e+16], \"obj_id\": 1}, {\"cam_R_m2c\": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], \
         \"cam_t_m2c\": [1.5, 2.25, 3.0], \"obj_id\": 2}],\n  \"2\": [],\n  \"10\": [{\"cam_R_m2c\": [1.0, -0.0, \
         6.123233995736766e-17, 0.0, 1.0, 0.0, 1e-05, 0.0, 1.0], \"cam_t_m2c\": [-105.3577515, 0.0, \
         1014.8770132], \"obj_id\": 3}]\n}"
    );
    assert_eq!(toolkit_json(&BTreeMap::new()), "{\n}");
    let info = BTreeMap::from([(
        0,
        json!([{"px_count_all": 4000, "px_count_valid": 3990, "px_count_visib": 3600, "visib_fract": 0.9,
                "bbox_obj": [10, 20, 64, 64], "bbox_visib": [-1, -1, -1, -1]}]),
    )]);
    assert_eq!(
        toolkit_json(&info),
        "{\n  \"0\": [{\"bbox_obj\": [10, 20, 64, 64], \"bbox_visib\": [-1, -1, -1, -1], \"px_count_all\": 4000, \
         \"px_count_valid\": 3990, \"px_count_visib\": 3600, \"visib_fract\": 0.9}]\n}"
    );
}

// ---- the fixture dataset ----

const W: u32 = 200;
const H: u32 = 150;
const CANVAS: [u8; 3] = [40, 120, 70];
const RENDER: u32 = 64;

#[derive(Clone)]
struct Inst {
    obj_id: u32,
    /// The rotation as written (row-major), perhaps rounded.
    written: [f64; 9],
    /// The rotation it was written from.
    rotation: Rotation3<f64>,
    /// `bbox_visib` `[x, y, w, h]`; a visible 64×64 box gets a render pasted there.
    bbox: [i64; 4],
    visib: f64,
}

#[derive(Clone)]
struct Img {
    id: u32,
    insts: Vec<Inst>,
}

#[derive(Clone)]
struct Scene {
    split: &'static str,
    id: u32,
    modality: &'static str,
    ext: &'static str,
    images: Vec<Img>,
}

fn shape_of(obj_id: u32) -> Shape {
    match obj_id {
        1 => Shape::TetX,
        2 => Shape::Cube,
        _ => Shape::Cyl,
    }
}

fn rows(r: &Rotation3<f64>) -> [f64; 9] {
    let m = r.matrix();
    [m[(0, 0)], m[(0, 1)], m[(0, 2)], m[(1, 0)], m[(1, 1)], m[(1, 2)], m[(2, 0)], m[(2, 1)], m[(2, 2)]]
}

fn inst(obj_id: u32, seed: u64, bbox: [i64; 4], visib: f64) -> Inst {
    let rotation = so3_grid::uniform_rotations(seed, 1)[0];
    Inst { obj_id, written: rows(&rotation), rotation, bbox, visib }
}

/// The cube's 23 rotations other than the identity, in `named_symmetry`'s order.
fn cube_symmetries() -> Vec<Rotation3<f64>> {
    let g = named_symmetry("cube").unwrap();
    assert!((g[0].matrix() - Matrix3::identity()).norm() < 1e-12);
    g[1..].to_vec()
}

/// `models_info.json`: 1 asymmetric, 2 a cube's symmetries (4×4 with translations), 3 a
/// continuous symmetry about z.
fn models_info() -> BTreeMap<u32, Value> {
    let info = |d: f64| {
        json!({"diameter": d, "min_x": -d / 2.0, "min_y": -d / 2.0, "min_z": -d / 2.0,
                               "size_x": d, "size_y": d, "size_z": d})
    };
    let mut two = info(80.0);
    let discrete: Vec<Value> = cube_symmetries()
        .iter()
        .enumerate()
        .map(|(k, s)| {
            let m = s.matrix();
            let t = [0.5 * k as f64, -1.25, 3.0];
            let mut v = Vec::new();
            for r in 0..3 {
                v.extend([m[(r, 0)], m[(r, 1)], m[(r, 2)], t[r]]);
            }
            v.extend([0.0, 0.0, 0.0, 1.0]);
            json!(v)
        })
        .collect();
    two["symmetries_discrete"] = json!(discrete);
    let mut three = info(60.0);
    three["symmetries_continuous"] = json!([{"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]}]);
    BTreeMap::from([(1, info(100.0)), (2, two), (3, three)])
}

fn scenes() -> Vec<Scene> {
    let mut rounded = inst(3, 3, [60, 40, 64, 64], 1.0);
    // Written with 8 decimals, as LM-O's files are.
    rounded.written = rounded.written.map(|v| (v * 1e8).round() / 1e8);
    vec![
        Scene {
            split: "test",
            id: 1,
            modality: "rgb",
            ext: "png",
            images: vec![
                Img { id: 0, insts: vec![inst(1, 1, [10, 20, 64, 64], 0.9), inst(2, 2, [120, 60, 64, 64], 0.05)] },
                Img { id: 1, insts: vec![rounded, inst(1, 4, [-1, -1, -1, -1], 0.0), inst(2, 5, [5, 5, 0, 30], 0.5)] },
            ],
        },
        Scene {
            split: "test",
            id: 2,
            modality: "gray",
            ext: "png",
            images: vec![
                Img { id: 0, insts: vec![inst(2, 6, [30, 30, 64, 64], 0.6)] },
                Img { id: 2, insts: vec![inst(1, 7, [100, 50, 64, 64], 0.1)] },
                Img { id: 10, insts: vec![inst(3, 8, [0, 0, 64, 64], 0.99)] },
            ],
        },
        Scene {
            split: "train_pbr",
            id: 0,
            modality: "rgb",
            ext: "jpg",
            images: vec![Img {
                id: 0,
                insts: vec![inst(1, 9, [20, 50, 64, 64], 0.8), inst(3, 10, [120, 20, 64, 64], 0.7)],
            }],
        },
    ]
}

fn scene_dir(root: &Path, s: &Scene) -> PathBuf {
    root.join(s.split).join(format!("{:06}", s.id))
}

fn image_path(root: &Path, s: &Scene, im: u32) -> PathBuf {
    scene_dir(root, s).join(s.modality).join(format!("{im:06}.{}", s.ext))
}

fn write_scene(root: &Path, s: &Scene) {
    let dir = scene_dir(root, s);
    fs::create_dir_all(dir.join(s.modality)).unwrap();
    fs::create_dir_all(dir.join("depth")).unwrap();
    let (mut gt, mut info, mut camera) = (BTreeMap::new(), BTreeMap::new(), BTreeMap::new());
    for im in &s.images {
        let mut canvas = image::RgbImage::from_pixel(W, H, image::Rgb(CANVAS));
        for i in &im.insts {
            if i.bbox[2] == RENDER as i64 && i.bbox[3] == RENDER as i64 {
                let r = render::render(shape_of(i.obj_id), &i.rotation, RENDER);
                image::imageops::replace(&mut canvas, &r, i.bbox[0], i.bbox[1]);
            }
        }
        let path = image_path(root, s, im.id);
        if s.modality == "gray" {
            image::DynamicImage::ImageRgb8(canvas).to_luma8().save(&path).unwrap();
        } else {
            canvas.save(&path).unwrap();
        }
        gt.insert(
            im.id,
            json!(im
                .insts
                .iter()
                .map(|i| json!({"cam_R_m2c": i.written, "cam_t_m2c": [10.5, -3.25, 800.0], "obj_id": i.obj_id}))
                .collect::<Vec<_>>()),
        );
        info.insert(
            im.id,
            json!(im
                .insts
                .iter()
                .map(|i| {
                    let px = (i.bbox[2].max(0) * i.bbox[3].max(0)) as f64;
                    json!({"bbox_obj": i.bbox, "bbox_visib": i.bbox, "px_count_all": (px / i.visib.max(0.01)) as i64,
                           "px_count_valid": px as i64, "px_count_visib": px as i64, "visib_fract": i.visib})
                })
                .collect::<Vec<_>>()),
        );
        camera.insert(
            im.id,
            json!({"cam_K": [572.4114, 0.0, 325.2611, 0.0, 573.57043, 242.04899, 0.0, 0.0, 1.0],
                                    "depth_scale": 1.0}),
        );
    }
    save_json(&dir.join("scene_gt.json"), &gt);
    save_json(&dir.join("scene_gt_info.json"), &info);
    save_json(&dir.join("scene_camera.json"), &camera);
}

fn write_dataset(root: &Path, scenes: &[Scene]) {
    save_json(&root.join("models/models_info.json"), &models_info());
    for s in scenes {
        write_scene(root, s);
    }
}

fn fixture() -> (tempfile::TempDir, Vec<Scene>) {
    let dir = tempfile::tempdir().unwrap();
    let s = scenes();
    write_dataset(dir.path(), &s);
    (dir, s)
}

fn with_min(min: f64) -> BopOptions {
    BopOptions { min_visib_fract: min, ..BopOptions::default() }
}

fn close(a: &Rotation3<f64>, b: &Rotation3<f64>, tol: f64) -> bool {
    (a.matrix() - b.matrix()).abs().max() < tol
}

/// The instances of `scenes` in split `split` that pass `min` and `objects`, in file order.
fn expected(scenes: &[Scene], split: &str, min: f64, objects: &[u32]) -> Vec<(usize, u32, Inst)> {
    let mut out = Vec::new();
    for (si, s) in scenes.iter().enumerate().filter(|(_, s)| s.split == split) {
        for im in &s.images {
            for i in &im.insts {
                if i.visib >= min
                    && i.bbox[2] > 0
                    && i.bbox[3] > 0
                    && (objects.is_empty() || objects.contains(&i.obj_id))
                {
                    out.push((si, im.id, i.clone()));
                }
            }
        }
    }
    out
}

fn distance(a: [u8; 3], b: [u8; 3]) -> i32 {
    a.iter().zip(b).map(|(x, y)| (*x as i32 - y as i32).abs()).max().unwrap()
}

// ---- what is read ----

#[test]
fn instances_carry_the_written_rotations_boxes_and_images_in_order() {
    let (dir, scenes) = fixture();
    let root = dir.path();
    let got = bop::instances(root, "test", &BopOptions::default()).unwrap();
    let want = expected(&scenes, "test", 0.1, &[]);
    assert_eq!(want.len(), 5, "fixture: 2 of scene 1 and 3 of scene 2 pass the defaults");
    assert_eq!(got.len(), want.len());
    for (g, (si, im, w)) in got.iter().zip(&want) {
        let s = &scenes[*si];
        assert_eq!(g.image, image_path(root, s, *im));
        assert_eq!(g.object, format!("obj_{:06}", w.obj_id));
        let [x, y, bw, bh] = w.bbox.map(|v| v as f64);
        assert_eq!(g.bbox, Some([x, y, x + bw, y + bh]));
        assert!(close(&g.rotation, &w.rotation, 1e-6), "{} vs {}", g.rotation, w.rotation);
        assert_eq!(g.at.path, scene_dir(root, s).join("scene_gt.json"));
        assert_eq!(g.at.record, Some(u64::from(*im)));
    }
    // Image ids in numeric order (0, 2, 10), not the string order of the keys.
    let scene2: Vec<String> = got[2..].iter().map(|g| g.image.file_name().unwrap().to_string_lossy().into()).collect();
    assert_eq!(scene2, ["000000.png", "000002.png", "000010.png"]);
    // The fully written rotation reads back to the last bits; the 8-decimal one to 1e-6.
    assert!(close(&got[0].rotation, &want[0].2.rotation, 1e-12));
    assert!(!close(&got[1].rotation, &want[1].2.rotation, 1e-12), "the rounded rotation was rounded");
    assert_eq!(
        bop::count_objects(root, "test", &BopOptions::default()).unwrap(),
        BTreeMap::from([("obj_000001".to_string(), 2), ("obj_000002".to_string(), 1), ("obj_000003".to_string(), 2)])
    );
}

#[test]
fn crops_show_the_pasted_object() {
    let (dir, scenes) = fixture();
    let root = dir.path();
    for split in ["test", "train_pbr"] {
        let got = bop::instances(root, split, &BopOptions::default()).unwrap();
        let want = expected(&scenes, split, 0.1, &[]);
        assert_eq!(got.len(), want.len());
        for (g, (si, _, w)) in got.iter().zip(&want) {
            let gray = scenes[*si].modality == "gray";
            let render = render::render(shape_of(w.obj_id), &w.rotation, RENDER);
            let centre = render.get_pixel(RENDER / 2, RENDER / 2).0;
            assert!(distance(centre, [255; 3]) > 30, "fixture: the render's centre is the object");
            let crop = g.load(32).unwrap();
            assert_eq!(crop.dimensions(), (32, 32));
            let c = crop.get_pixel(16, 16).0;
            let luma = |p: [u8; 3]| {
                image::DynamicImage::ImageRgb8(image::RgbImage::from_pixel(1, 1, image::Rgb(p)))
                    .to_luma8()
                    .get_pixel(0, 0)[0]
            };
            let (object, canvas) = if gray { ([luma(centre); 3], [luma(CANVAS); 3]) } else { (centre, CANVAS) };
            assert!(distance(c, object) < 40, "{}: crop centre {c:?}, object {object:?}", g.image.display());
            assert!(distance(c, canvas) > 40, "{}: crop centre {c:?} is the canvas", g.image.display());
            if gray {
                assert!(c[0] == c[1] && c[1] == c[2], "a gray image loads as equal channels");
            }
            // The enlarged box has canvas around the render (unless the box touches the border).
            if w.bbox[0] > 0 && w.bbox[1] > 0 {
                assert!(
                    distance(crop.get_pixel(0, 0).0, canvas) < 40,
                    "{}: corner {:?}",
                    g.image.display(),
                    crop.get_pixel(0, 0)
                );
            }
        }
    }
}

#[test]
fn equivalents_are_r_times_each_symmetry() {
    let (dir, _) = fixture();
    let got = bop::instances(dir.path(), "test", &with_min(0.0)).unwrap();
    let mut sizes = BTreeMap::new();
    for g in &got {
        sizes.insert(g.object.clone(), g.equivalent().len());
        assert!(close(&g.equivalent()[0], &g.rotation, 1e-12), "R first");
    }
    assert_eq!(
        sizes,
        BTreeMap::from([("obj_000001".into(), 1), ("obj_000002".into(), 24), ("obj_000003".into(), 360)])
    );
    let cube = got.iter().find(|g| g.object == "obj_000002").unwrap();
    for (k, s) in cube_symmetries().iter().enumerate() {
        // In the file's order: catches a transposed or reordered reading, which a set would not.
        assert!(close(&cube.equivalent()[k + 1], &(cube.rotation * s), 1e-9), "symmetry {k}");
    }
    let cyl = got.iter().find(|g| g.object == "obj_000003").unwrap();
    let mut angles = std::collections::BTreeSet::new();
    // The first obj_000003 instance was written with 8 decimals: Rᵀ·R is the identity to ~1e-8.
    for e in &cyl.equivalent() {
        let s = cyl.rotation.inverse() * e;
        assert!((s.matrix()[(2, 2)] - 1.0).abs() < 1e-6, "about z: {s}");
        let deg = s.matrix()[(1, 0)].atan2(s.matrix()[(0, 0)]).to_degrees().rem_euclid(360.0);
        assert!((deg - deg.round()).abs() < 1e-4, "{deg}");
        angles.insert(deg.round() as i64 % 360);
    }
    assert_eq!(angles.len(), 360, "every whole degree once");
}

#[test]
fn visibility_and_object_filters() {
    let (dir, scenes) = fixture();
    let root = dir.path();
    let names = |v: &[hyperpose_data::objects::ObjectInstance]| v.iter().map(|g| g.object.clone()).collect::<Vec<_>>();
    let default = bop::instances(root, "test", &BopOptions::default()).unwrap();
    let all = bop::instances(root, "test", &with_min(0.0)).unwrap();
    assert_eq!(all.len(), default.len() + 1, "the 0.05 instance is kept at 0.0 only");
    assert_eq!(all.len(), expected(&scenes, "test", 0.0, &[]).len());
    assert_eq!(all[1].object, "obj_000002");
    assert_eq!(all[1].bbox, Some([120.0, 60.0, 184.0, 124.0]));
    assert!(!default.iter().any(|g| g.bbox == Some([120.0, 60.0, 184.0, 124.0])));
    // The invisible box and the zero-width box are never kept, though their fractions pass.
    assert!(!all.iter().any(|g| g.bbox.unwrap()[0] < 0.0 || g.bbox.unwrap()[2] <= g.bbox.unwrap()[0]));
    let half = bop::instances(root, "test", &with_min(0.5)).unwrap();
    assert_eq!(half.len(), expected(&scenes, "test", 0.5, &[]).len());
    assert_eq!(half.len(), 4);

    let only3 = bop::instances(root, "test", &BopOptions { objects: vec![3], ..BopOptions::default() }).unwrap();
    assert_eq!(names(&only3), ["obj_000003", "obj_000003"]);
    let some = bop::instances(
        root,
        "test",
        &BopOptions { objects: vec![2, 1], min_visib_fract: 0.0, ..BopOptions::default() },
    )
    .unwrap();
    assert_eq!(names(&some), ["obj_000001", "obj_000002", "obj_000002", "obj_000001"]);
    let e = bop::instances(root, "test", &BopOptions { objects: vec![9], ..BopOptions::default() }).unwrap_err();
    assert!(matches!(e, DataError::Config(_)) && e.to_string().contains("object 9"), "{e}");
}

#[test]
fn jpeg_train_pbr_and_gray_scenes() {
    let (dir, _) = fixture();
    let root = dir.path();
    let pbr = bop::instances(root, "train", &BopOptions::default()).unwrap();
    assert_eq!(pbr.len(), 2);
    assert!(pbr.iter().all(|g| g.image.ends_with("train_pbr/000000/rgb/000000.jpg")), "{:?}", pbr[0].image);
    assert_eq!(bop::instances(root, "train_pbr", &BopOptions::default()).unwrap(), pbr);
    let test = bop::instances(root, "test", &BopOptions::default()).unwrap();
    assert!(test[2..].iter().all(|g| g.image.parent().unwrap().ends_with("000002/gray")));
}

#[test]
fn splits_are_found_by_name_or_folder() {
    let (dir, _) = fixture();
    let root = dir.path();
    assert_eq!(bop::find_split(root, "test").unwrap(), (root.to_path_buf(), root.join("test")));
    assert_eq!(bop::find_split(root, "train").unwrap(), (root.to_path_buf(), root.join("train_pbr")));
    assert_eq!(bop::find_split(&root.join("test"), "anything").unwrap(), (root.to_path_buf(), root.join("test")));
    let from_folder = bop::instances(&root.join("test"), "test", &BopOptions::default()).unwrap();
    assert_eq!(from_folder, bop::instances(root, "test", &BopOptions::default()).unwrap());

    let e = bop::find_split(root, "val").unwrap_err();
    let msg = e.to_string();
    assert!(matches!(e, DataError::MissingSplit { .. }), "{msg}");
    assert!(msg.contains("split folders found: test, train_pbr") && msg.contains(&root.display().to_string()), "{msg}");
    assert!(!msg.contains('\n'));
    assert!(bop::find_split(root, "../x").is_err());

    // T-LESS names its test split after the sensor; models only in models_cad/.
    fs::rename(root.join("test"), root.join("test_primesense")).unwrap();
    fs::rename(root.join("models"), root.join("models_cad")).unwrap();
    assert_eq!(bop::find_split(root, "test").unwrap().1, root.join("test_primesense"));
    assert_eq!(bop::instances(root, "test", &BopOptions::default()).unwrap().len(), 5);
}

#[test]
fn models_info_groups_fallbacks_and_override() {
    let (dir, _) = fixture();
    let root = dir.path();
    let groups = bop::read_models_info(&root.join("models/models_info.json"), 1.0).unwrap();
    let sizes: Vec<(u32, usize)> = groups.iter().map(|(k, v)| (*k, v.len())).collect();
    assert_eq!(sizes, [(1, 1), (2, 24), (3, 360)]);
    for g in groups.values() {
        assert!(close(&g[0], &Rotation3::identity(), 1e-12), "identity first");
    }
    assert_eq!(bop::read_models_info(&root.join("models/models_info.json"), 10.0).unwrap()[&3].len(), 36);
    let e = bop::read_models_info(&root.join("models/models_info.json"), 0.0).unwrap_err();
    assert!(matches!(e, DataError::Config(_)), "{e}");
    let opts = BopOptions { symmetry_step_deg: 5.0, ..BopOptions::default() };
    assert_eq!(bop::instances(root, "test", &opts).unwrap()[1].equivalent().len(), 72);

    // models_eval/ when there is no models/.
    fs::rename(root.join("models"), root.join("models_eval")).unwrap();
    assert_eq!(bop::instances(root, "test", &BopOptions::default()).unwrap()[1].equivalent().len(), 360);
    // An explicit file wins; one without symmetries leaves every object its identity.
    let plain = root.join("plain_info.json");
    save_json(&plain, &BTreeMap::from([(1, json!({"diameter": 1.0})), (2, json!({})), (3, json!({}))]));
    let opts = BopOptions { models_info: Some(plain), ..BopOptions::default() };
    assert!(bop::instances(root, "test", &opts).unwrap().iter().all(|g| g.equivalent().len() == 1));
    // None at all.
    fs::remove_dir_all(root.join("models_eval")).unwrap();
    let msg = bop::instances(root, "test", &BopOptions::default()).unwrap_err().to_string();
    assert!(msg.contains("models/models_info.json") && msg.contains("models_eval"), "{msg}");
}

// ---- bad inputs: one line, naming the file and the entry ----

fn one_line_error(root: &Path, split: &str) -> String {
    let msg = bop::instances(root, split, &BopOptions::default()).unwrap_err().to_string();
    assert!(!msg.contains('\n'), "one line: {msg}");
    msg
}

fn gt_file(root: &Path, s: &Scene) -> String {
    scene_dir(root, s).join("scene_gt.json").display().to_string()
}

fn info_file(root: &Path, s: &Scene) -> String {
    scene_dir(root, s).join("scene_gt_info.json").display().to_string()
}

#[test]
fn a_matrix_that_is_not_a_rotation() {
    let dir = tempfile::tempdir().unwrap();
    let mut s = scenes();
    s[0].images[1].insts[1].written = s[0].images[1].insts[1].written.map(|v| 2.0 * v);
    write_dataset(dir.path(), &s);
    let msg = one_line_error(dir.path(), "test");
    assert!(msg.starts_with(&format!("{}: ", gt_file(dir.path(), &s[0]))), "{msg}");
    assert!(msg.contains("not a rotation") && msg.contains("image 1, instance 1: cam_R_m2c"), "{msg}");
    // A reflection too, even for an instance whose box is invisible.
    let mut s = scenes();
    s[0].images[1].insts[1].written = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1.0];
    write_dataset(dir.path(), &s);
    assert!(one_line_error(dir.path(), "test").contains("image 1, instance 1"));
}

#[test]
fn an_object_not_in_models_info() {
    let dir = tempfile::tempdir().unwrap();
    let mut s = scenes();
    s[1].images[1].insts[0].obj_id = 7;
    write_dataset(dir.path(), &s);
    let msg = one_line_error(dir.path(), "test");
    assert!(msg.starts_with(&gt_file(dir.path(), &s[1])), "{msg}");
    assert!(msg.contains("image 2, instance 0: obj_id 7 is not in") && msg.contains("models_info.json"), "{msg}");
}

#[test]
fn a_missing_image() {
    let (dir, s) = fixture();
    let missing = image_path(dir.path(), &s[0], 1);
    fs::remove_file(&missing).unwrap();
    let msg = one_line_error(dir.path(), "test");
    assert!(msg.starts_with(&missing.display().to_string()) && msg.contains("missing"), "{msg}");
    assert!(msg.contains(&gt_file(dir.path(), &s[0])), "{msg}");
    // An image whose instances are all skipped is not needed.
    let (dir, s) = fixture();
    let mut s2 = s.clone();
    s2[0].images.push(Img { id: 5, insts: vec![inst(1, 11, [-1, -1, -1, -1], 0.0)] });
    write_dataset(dir.path(), &s2);
    fs::remove_file(image_path(dir.path(), &s2[0], 5)).unwrap();
    assert_eq!(bop::instances(dir.path(), "test", &BopOptions::default()).unwrap().len(), 5);
    // Neither rgb/ nor gray/.
    fs::remove_dir_all(scene_dir(dir.path(), &s[1]).join("gray")).unwrap();
    let msg = one_line_error(dir.path(), "test");
    assert!(msg.contains("neither rgb/ nor gray/") && msg.contains("000002"), "{msg}");
}

#[test]
fn truncated_or_invalid_json() {
    let (dir, s) = fixture();
    let info = scene_dir(dir.path(), &s[1]).join("scene_gt_info.json");
    let text = fs::read_to_string(&info).unwrap();
    fs::write(&info, &text[..text.len() / 2]).unwrap();
    let msg = one_line_error(dir.path(), "test");
    assert!(msg.starts_with(&info_file(dir.path(), &s[1])) && msg.contains("invalid JSON"), "{msg}");
    fs::write(&info, "[1, 2]").unwrap();
    assert!(one_line_error(dir.path(), "test").contains("expected an object keyed by an image id"));
    fs::write(&info, text.replacen("\"0\"", "\"zero\"", 1)).unwrap();
    assert!(one_line_error(dir.path(), "test").contains("key 'zero'"));
    fs::write(&info, text.replace("\"bbox_visib\"", "\"bbox\"")).unwrap();
    let msg = one_line_error(dir.path(), "test");
    assert!(msg.contains("image 0, instance 0: bbox_visib is not 4 numbers"), "{msg}");

    let models = dir.path().join("models/models_info.json");
    let text = fs::read_to_string(&models).unwrap();
    fs::write(&models, &text[..text.len() - 10]).unwrap();
    let msg = one_line_error(dir.path(), "test");
    assert!(msg.starts_with(&models.display().to_string()) && msg.contains("invalid JSON"), "{msg}");
    // A symmetry that is not a rotation names the object.
    let mut info = models_info();
    info.get_mut(&2).unwrap()["symmetries_discrete"][3][0] = json!(1.7);
    save_json(&models, &info);
    let msg = one_line_error(dir.path(), "test");
    assert!(msg.contains("object 2: symmetries_discrete[") && msg.contains("not a rotation"), "{msg}");
}

#[test]
fn lists_that_do_not_match() {
    let dir = tempfile::tempdir().unwrap();
    let s = scenes();
    write_dataset(dir.path(), &s);
    let info = scene_dir(dir.path(), &s[0]).join("scene_gt_info.json");
    let mut content: BTreeMap<u32, Value> =
        serde_json::from_str::<BTreeMap<String, Value>>(&fs::read_to_string(&info).unwrap())
            .unwrap()
            .into_iter()
            .map(|(k, v)| (k.parse().unwrap(), v))
            .collect();
    content.get_mut(&1).unwrap().as_array_mut().unwrap().pop();
    save_json(&info, &content);
    let msg = one_line_error(dir.path(), "test");
    assert!(msg.starts_with(&info_file(dir.path(), &s[0])), "{msg}");
    assert!(msg.contains("image 1: 2 entries, but scene_gt.json lists 3 instances"), "{msg}");
    // An image listed in one file only.
    content.remove(&1);
    save_json(&info, &content);
    let msg = one_line_error(dir.path(), "test");
    assert!(
        msg.starts_with(&info_file(dir.path(), &s[0])) && msg.contains("image 1 of scene_gt.json is not listed"),
        "{msg}"
    );
}

#[test]
fn boxes_outside_the_image_and_scenes_without_ground_truth() {
    let dir = tempfile::tempdir().unwrap();
    let mut s = scenes();
    s[1].images[2].insts[0].bbox = [150, 100, 64, 64];
    write_dataset(dir.path(), &s);
    let msg = one_line_error(dir.path(), "test");
    assert!(msg.starts_with(&info_file(dir.path(), &s[1])), "{msg}");
    assert!(
        msg.contains("image 10, instance 0: bbox_visib [150.0, 100.0, 64.0, 64.0]")
            && msg.contains("outside the 200×150 image"),
        "{msg}"
    );

    let (dir, s) = fixture();
    let extra = dir.path().join("test/000003");
    fs::create_dir_all(extra.join("rgb")).unwrap();
    save_json(
        &extra.join("scene_camera.json"),
        &BTreeMap::from([(0, json!({"cam_K": vec![1.0; 9], "depth_scale": 1.0}))]),
    );
    let msg = one_line_error(dir.path(), "test");
    assert!(msg.starts_with(&extra.join("scene_gt.json").display().to_string()) && msg.contains("missing"), "{msg}");
    // The scenes before it were fine.
    fs::remove_dir_all(&extra).unwrap();
    fs::remove_file(scene_dir(dir.path(), &s[1]).join("scene_gt_info.json")).unwrap();
    let msg = one_line_error(dir.path(), "test");
    assert!(msg.starts_with(&info_file(dir.path(), &s[1])) && msg.contains("calc_gt_info.py"), "{msg}");
}
