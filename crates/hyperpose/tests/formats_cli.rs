//! Every dataset through every command: the same solids rendered as a TFDS folder and as a
//! folder dataset train to the same weights and evaluate to the same metrics; `data list`
//! prints the same fields for both; `predict --bbox` crops as training does; bad folder lines
//! are one-line errors naming the file and line, with nothing written.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

fn hyperpose() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_hyperpose"));
    c.stdout(Stdio::piped()).stderr(Stdio::piped());
    c
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("hyperpose-formats-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn ok(o: Output) -> Output {
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    o
}

fn render(format: &str, out: &Path) {
    ok(hyperpose()
        .args(["render", "--quiet", "--format", format, "--shapes", "cube,cone", "--train", "6", "--test", "2"])
        .args(["--size", "32", "--seed", "11", "--out"])
        .arg(out)
        .output()
        .unwrap());
}

fn config(dir: &Path) -> PathBuf {
    let path = dir.join("tiny.toml");
    std::fs::write(
        &path,
        "iterations = 4\nbatch_size = 4\nimage_size = 32\nqueries = 8\nwarmup = 1\nseed = 3\n\
         checkpoint_every = 0\nlog_every = 1\nshapes = [\"cube\", \"cone\"]\nshuffle_buffer = 4\n\
         [model.head]\nkind = \"hyper\"\nhidden = 8\n",
    )
    .unwrap();
    path
}

/// `hyperpose eval --checkpoint RUN --data DATA --out OUT` with `extra` flags first.
fn eval(run: &Path, data: &Path, out: &Path, extra: &[&str]) -> Output {
    hyperpose()
        .arg("eval")
        .args(extra)
        .arg("--checkpoint")
        .arg(run)
        .arg("--data")
        .arg(data)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap()
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

#[test]
fn tfds_and_folder_renders_train_and_evaluate_alike() {
    let dir = scratch("same");
    let (tfds, folder) = (dir.join("tfds"), dir.join("folder"));
    render("tfds", &tfds);
    render("folder", &folder);
    assert!(folder.join("annotations.jsonl").is_file() && folder.join("objects.json").is_file());
    let cfg = config(&dir);
    for (data, run) in [(&tfds, "run-tfds"), (&folder, "run-folder")] {
        // The folder is recognised by its annotations.jsonl without --data-format.
        ok(hyperpose()
            .args(["train", "--quiet", "--config"])
            .arg(&cfg)
            .arg("--data")
            .arg(data)
            .arg("--out")
            .arg(dir.join(run))
            .output()
            .unwrap());
        ok(eval(&dir.join(run), data, &dir.join(format!("{run}.json")), &["--quiet", "--grid-level", "1"]));
    }
    // Same batches: the losses of every step and the weights agree bit for bit.
    let losses = |run: &str| std::fs::read_to_string(dir.join(run).join("metrics.jsonl")).unwrap();
    let (a, b) = (losses("run-tfds"), losses("run-folder"));
    let loss_of = |text: &str| -> Vec<f64> {
        text.lines().map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["loss"].as_f64().unwrap()).collect()
    };
    assert_eq!(loss_of(&a).len(), 4);
    assert_eq!(loss_of(&a), loss_of(&b), "the two formats gave different batches");
    let weights = |run: &str| std::fs::read(dir.join(run).join("weights.safetensors")).unwrap();
    assert!(weights("run-tfds") == weights("run-folder"), "the weights differ");
    // Same metrics: the folder's equivalents are R·S of objects.json's groups, TFDS's are the
    // renderer's stored f32 lists, so they agree to float precision.
    let (ea, eb) = (json(&dir.join("run-tfds.json")), json(&dir.join("run-folder.json")));
    assert_eq!(ea["images"], 4);
    assert_eq!(eb["images"], 4);
    for class in ["cube", "cone"] {
        for key in ["log_likelihood", "spread_deg", "acc15", "acc30", "median_deg"] {
            let (x, y) = (ea["per_class"][class][key].as_f64().unwrap(), eb["per_class"][class][key].as_f64().unwrap());
            assert!((x - y).abs() < 1e-3, "{class} {key}: tfds {x}, folder {y}");
        }
        assert_eq!(ea["per_class"][class]["count"], eb["per_class"][class]["count"]);
    }
    assert!(eb["data"].as_str().unwrap().contains("(folder)"), "{eb}");

    // `data list` prints the common fields for both formats, the same rotations in the same order.
    let list = |dataset: &str, path: &Path| -> Vec<serde_json::Value> {
        let o =
            ok(hyperpose().args(["data", "list", "--dataset", dataset, "--split", "test"]).arg(path).output().unwrap());
        String::from_utf8(o.stdout).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect()
    };
    let (la, lb) = (list("symsol", &tfds), list("folder", &folder));
    assert_eq!(la.len(), 4);
    assert_eq!(lb.len(), 4);
    for (x, y) in la.iter().zip(&lb) {
        for key in ["object", "image", "bbox", "rotation", "num_equivalent"] {
            assert!(x.get(key).is_some() && y.get(key).is_some(), "{key} missing: {x} / {y}");
        }
        assert_eq!(x["object"], y["object"]);
        assert_eq!(x["num_equivalent"], y["num_equivalent"]);
        let (rx, ry) = (x["rotation"].as_array().unwrap(), y["rotation"].as_array().unwrap());
        for (u, v) in rx.iter().zip(ry) {
            assert!((u.as_f64().unwrap() - v.as_f64().unwrap()).abs() < 1e-7);
        }
    }
    let o = ok(hyperpose().args(["data", "stats", "--dataset", "folder"]).arg(&folder).output().unwrap());
    let stats: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(stats["train"]["total"], 12);
    assert_eq!(stats["test"]["cone"], 2);

    // predict --bbox: the crop of a render pasted into a large canvas predicts what the render
    // itself predicts (the crop is the box enlarged by 1.1667 and resized, as in training).
    let img = image::open(folder.join("images/test/cube_00000.png")).unwrap().to_rgb8();
    let mut canvas = image::RgbImage::from_pixel(200, 150, image::Rgb([255, 255, 255]));
    image::imageops::overlay(&mut canvas, &img, 120, 40);
    let big = dir.join("big.png");
    canvas.save(&big).unwrap();
    let predict = |extra: &[&str], path: &Path| -> serde_json::Value {
        let o = ok(hyperpose()
            .args(["predict", "--json", "--grid-level", "1", "--checkpoint"])
            .arg(dir.join("run-folder"))
            .args(extra)
            .arg(path)
            .output()
            .unwrap());
        serde_json::from_slice(&o.stdout).unwrap()
    };
    let whole = predict(&[], &big);
    let boxed = predict(&["--bbox", "120,40,152,72"], &big);
    let crop = dir.join("crop.png");
    hyperpose_crop(&canvas, [120.0, 40.0, 152.0, 72.0], &crop);
    let reference = predict(&[], &crop);
    assert_eq!(boxed["mode"]["log_density"], reference["mode"]["log_density"], "{boxed} / {reference}");
    assert_ne!(boxed["mode"]["log_density"], whole["mode"]["log_density"], "the box changed nothing");
    let o = hyperpose()
        .args(["predict", "--bbox", "0,0,500,10", "--checkpoint"])
        .arg(dir.join("run-folder"))
        .arg(&big)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("outside the 200×150 image"), "{err}");
    let o = hyperpose()
        .args(["predict", "--bbox", "1,2,3", "--checkpoint"])
        .arg(dir.join("run-folder"))
        .arg(&big)
        .output()
        .unwrap();
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("X0,Y0,X1,Y1"));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The crop `predict --bbox` must make, computed here from the definition: the box enlarged by
/// 1.1667 about its centre, clipped, resized to 32×32 with a triangle filter.
fn hyperpose_crop(image: &image::RgbImage, b: [f64; 4], out: &Path) {
    let (cx, cy) = ((b[0] + b[2]) / 2.0, (b[1] + b[3]) / 2.0);
    let (hw, hh) = ((b[2] - b[0]) * 1.1667 / 2.0, (b[3] - b[1]) * 1.1667 / 2.0);
    let (l, t) = ((cx - hw).floor().max(0.0) as u32, (cy - hh).floor().max(0.0) as u32);
    let (r, btm) =
        ((cx + hw).ceil().min(image.width() as f64) as u32, (cy + hh).ceil().min(image.height() as f64) as u32);
    let view = image::imageops::crop_imm(image, l, t, r - l, btm - t).to_image();
    image::imageops::resize(&view, 32, 32, image::imageops::FilterType::Triangle).save(out).unwrap();
}

#[test]
fn bad_folder_lines_name_the_file_and_line_and_write_nothing() {
    let dir = scratch("bad");
    let data = dir.join("mine");
    std::fs::create_dir_all(data.join("images")).unwrap();
    image::RgbImage::from_pixel(40, 30, image::Rgb([9, 9, 9])).save(data.join("images/a.png")).unwrap();
    std::fs::write(data.join("objects.json"), r#"{"mug": "cyl"}"#).unwrap();
    let good =
        r#"{"image": "images/a.png", "object": "mug", "split": "test", "rotation": {"quaternion_wxyz": [1, 0, 0, 0]}}"#;
    let cases = [
        (
            r#"{"image": "images/a.png", "object": "mug", "rotation": {"matrix": [1, 0, 0, 0, 1, 0, 0, 0, -1]}}"#,
            "not a rotation",
        ),
        (
            r#"{"image": "images/b.png", "object": "mug", "rotation": {"quaternion_wxyz": [1, 0, 0, 0]}}"#,
            "images/b.png",
        ),
        (
            r#"{"image": "images/a.png", "object": "mug", "bbox": [0, 0, 41, 30], "rotation": {"quaternion_wxyz": [1, 0, 0, 0]}}"#,
            "outside the 40×30 image",
        ),
        (
            r#"{"image": "images/a.png", "object": "bowl", "rotation": {"quaternion_wxyz": [1, 0, 0, 0]}}"#,
            "object 'bowl' is not listed",
        ),
        (r#"{"image": "../outside.png", "object": "mug", "rotation": {"quaternion_wxyz": [1, 0, 0, 0]}}"#, "'..'"),
        (r#"{"image": "/etc/hostname", "object": "mug", "rotation": {"quaternion_wxyz": [1, 0, 0, 0]}}"#, "absolute"),
        (r#"{"image": "images/a.png", "rotation": {"quaternion_wxyz": [2, 0, 0, 0]}}"#, "unit quaternion"),
        (
            r#"{"image": "images/a.png", "object": "mug", "rotaton": {"quaternion_wxyz": [1, 0, 0, 0]}}"#,
            "unknown key 'rotaton'",
        ),
        (r#"{"image": "images/a.png", "object": "mug", "rotation": {"euler_deg": [1, 2, 3]}}"#, "order"),
        ("{not json", "not valid JSON"),
    ];
    let run = dir.join("run");
    let cfg = config(&dir);
    for (bad, says) in cases {
        std::fs::write(data.join("annotations.jsonl"), format!("{good}\n\n{bad}\n")).unwrap();
        for cmd in ["list", "train"] {
            let o = match cmd {
                "list" => hyperpose().args(["data", "list", "--dataset", "folder"]).arg(&data).output().unwrap(),
                _ => hyperpose()
                    .args(["train", "--quiet", "--config"])
                    .arg(&cfg)
                    .arg("--data")
                    .arg(&data)
                    .arg("--out")
                    .arg(&run)
                    .output()
                    .unwrap(),
            };
            let err = String::from_utf8_lossy(&o.stderr);
            assert!(!o.status.success(), "{cmd} {bad}: succeeded");
            assert!(err.contains("annotations.jsonl: line 3") && err.contains(says), "{cmd} {bad}: {err}");
            assert!(!err.contains("panicked"), "{err}");
            let left: Vec<_> =
                std::fs::read_dir(&run).map(|d| d.flatten().map(|e| e.file_name()).collect()).unwrap_or_default();
            assert!(left.is_empty(), "{cmd} {bad} left {left:?}");
            let _ = std::fs::remove_dir_all(&run);
        }
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A Pascal3D+ 1.1 tree with two easy VOC val objects, their annotations written by
/// scipy.io.savemat (tests/fixtures/pascal3d/make_mat.py), their images by the image crate.
fn pascal_root(root: &Path) {
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/pascal3d");
    let main = root.join("PASCAL/VOCdevkit/VOC2012/ImageSets/Main");
    std::fs::create_dir_all(&main).unwrap();
    std::fs::create_dir_all(root.join("Image_sets")).unwrap();
    for (cls, id) in [("car", "2008_000001"), ("aeroplane", "2008_000002")] {
        let ann = root.join(format!("Annotations/{cls}_pascal"));
        let img = root.join(format!("Images/{cls}_pascal"));
        std::fs::create_dir_all(&ann).unwrap();
        std::fs::create_dir_all(&img).unwrap();
        std::fs::copy(fixtures.join(format!("{cls}_{id}.mat")), ann.join(format!("{id}.mat"))).unwrap();
        let photo = image::RgbImage::from_fn(64, 48, |x, y| image::Rgb([(x * 4) as u8, (y * 5) as u8, 90]));
        photo.save(img.join(format!("{id}.jpg"))).unwrap();
        std::fs::write(main.join(format!("{cls}_val.txt")), format!("{id}  1\n2008_009999 -1\n")).unwrap();
        std::fs::write(main.join(format!("{cls}_train.txt")), "").unwrap();
        for s in ["train", "val"] {
            std::fs::write(root.join(format!("Image_sets/{cls}_imagenet_{s}.txt")), "").unwrap();
        }
    }
}

#[test]
fn pascal3d_evaluation_reports_per_class_and_the_mean() {
    let dir = scratch("pascal");
    let root = dir.join("PASCAL3D+_release1.1");
    pascal_root(&root);
    ok(hyperpose()
        .args(["train", "--quiet", "--config"])
        .arg(config(&dir))
        .args(["--iterations", "1", "--out"])
        .arg(dir.join("run"))
        .output()
        .unwrap());
    let out = dir.join("eval.json");
    let o = ok(eval(
        &dir.join("run"),
        &root,
        &out,
        &["--grid-level", "1", "--data-format", "pascal3d", "--classes", "aeroplane,car"],
    ));
    let v = json(&out);
    assert_eq!(v["images"], 2);
    for class in ["car", "aeroplane"] {
        let c = &v["per_class"][class];
        assert_eq!(c["count"], 1, "{v}");
        for key in ["acc30", "acc15"] {
            let a = c[key].as_f64().unwrap();
            assert!(a == 0.0 || a == 1.0, "one image: {key} is 0 or 1, got {a}");
        }
        let m = c["median_deg"].as_f64().unwrap();
        assert!((0.0..=180.0).contains(&m), "{m}");
        assert!(c["log_likelihood"].as_f64().unwrap().is_finite());
    }
    // The mean is over classes.
    let mean =
        |k: &str| (v["per_class"]["car"][k].as_f64().unwrap() + v["per_class"]["aeroplane"][k].as_f64().unwrap()) / 2.0;
    for key in ["acc30", "median_deg", "log_likelihood"] {
        assert!((v["mean"][key].as_f64().unwrap() - mean(key)).abs() < 1e-9, "{key}");
    }
    assert_eq!(v["mean"]["count"], 2);
    // The table is Pascal3D+'s, in the paper's class order.
    let table = String::from_utf8(o.stdout).unwrap();
    assert!(table.contains("| Pascal3D+ | aero | car | avg. |"), "{table}");
    // IPDF's reading at the nearest grid point runs too, and a bad class is refused.
    let nearest = ["--quiet", "--grid-level", "1", "--data-format", "pascal3d", "--likelihood", "nearest-grid"];
    ok(eval(&dir.join("run"), &root, &dir.join("nearest.json"), &[&nearest[..], &["--classes", "car"]].concat()));
    assert_eq!(json(&dir.join("nearest.json"))["likelihood"], "nearest-grid");
    let o = eval(&dir.join("run"), &root, &dir.join("bad.json"), &["--data-format", "pascal3d", "--classes", "cat"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("unknown Pascal3D+ class 'cat'"), "{err}");
    assert!(!dir.join("bad.json").exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A BOP dataset with one scene of two images, each with a cube render pasted at a known box
/// (the toolkit's layout; tests/bop.rs in hyperpose-data checks the reader against the
/// toolkit's exact JSON formatting).
fn bop_root(root: &Path) {
    use hyperpose_data::render::render;
    use hyperpose_data::Shape;
    let scene = root.join("test/000001");
    std::fs::create_dir_all(scene.join("rgb")).unwrap();
    std::fs::create_dir_all(root.join("models")).unwrap();
    std::fs::write(
        root.join("models/models_info.json"),
        r#"{"1": {"diameter": 10.0, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}, "2": {"diameter": 5.0}}"#,
    )
    .unwrap();
    let (mut gt, mut info, mut cam) = (serde_json::Map::new(), serde_json::Map::new(), serde_json::Map::new());
    for im in 0..2u32 {
        let r = so3_grid::euler_to_rotation(
            so3_grid::EulerOrder::ZYX,
            so3_grid::EulerConvention::Intrinsic,
            [0.3 * im as f64, 0.2, 0.1],
        );
        let mut canvas = image::RgbImage::from_pixel(120, 90, image::Rgb([128, 128, 128]));
        image::imageops::overlay(&mut canvas, &render(Shape::Cube, &r, 32), 40 + 10 * i64::from(im), 30);
        canvas.save(scene.join(format!("rgb/{im:06}.png"))).unwrap();
        let rows = so3_grid::to_row_major(&r);
        gt.insert(
            im.to_string(),
            serde_json::json!([{"cam_R_m2c": rows, "cam_t_m2c": [0, 0, 500], "obj_id": 1},
                               {"cam_R_m2c": rows, "cam_t_m2c": [0, 0, 600], "obj_id": 2}]),
        );
        info.insert(
            im.to_string(),
            serde_json::json!([
                {"bbox_obj": [40 + 10 * im, 30, 32, 32], "bbox_visib": [40 + 10 * im, 30, 32, 32], "px_count_all": 900,
                 "px_count_valid": 900, "px_count_visib": 900, "visib_fract": 1.0},
                {"bbox_obj": [0, 0, 10, 10], "bbox_visib": [0, 0, 10, 10], "px_count_all": 100, "px_count_valid": 100,
                 "px_count_visib": 5, "visib_fract": 0.05}
            ]),
        );
        cam.insert(im.to_string(), serde_json::json!({"cam_K": [500, 0, 60, 0, 500, 45, 0, 0, 1], "depth_scale": 1.0}));
    }
    for (name, v) in [("scene_gt.json", gt), ("scene_gt_info.json", info), ("scene_camera.json", cam)] {
        std::fs::write(scene.join(name), serde_json::to_string_pretty(&serde_json::Value::Object(v)).unwrap()).unwrap();
    }
}

#[test]
fn bop_datasets_list_train_and_evaluate() {
    let dir = scratch("bop");
    let root = dir.join("bop");
    bop_root(&root);
    let o = ok(hyperpose().args(["data", "list", "--dataset", "bop", "--split", "test"]).arg(&root).output().unwrap());
    let lines: Vec<serde_json::Value> =
        String::from_utf8(o.stdout).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    // Object 2 is 5 % visible: below the default 0.1.
    assert_eq!(lines.len(), 2, "{lines:?}");
    assert_eq!(lines[0]["object"], "obj_000001");
    assert_eq!(lines[0]["num_equivalent"], 360);
    assert_eq!(lines[1]["bbox"], serde_json::json!([50.0, 30.0, 82.0, 62.0]));
    let o = ok(hyperpose()
        .args(["data", "list", "--dataset", "bop", "--min-visib", "0", "--objects", "2"])
        .arg(&root)
        .output()
        .unwrap());
    assert_eq!(String::from_utf8(o.stdout).unwrap().lines().count(), 2);
    let o = ok(hyperpose().args(["data", "stats", "--dataset", "bop"]).arg(&root).output().unwrap());
    let stats: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(stats["test"]["obj_000001"], 2);
    assert!(stats["train"].is_null(), "no train split: {stats}");

    ok(hyperpose()
        .args(["train", "--quiet", "--data-format", "bop", "--split", "test", "--objects", "1,2", "--min-visib", "0"])
        .args(["--iterations", "2"])
        .arg("--config")
        .arg(config(&dir))
        .arg("--data")
        .arg(&root)
        .arg("--out")
        .arg(dir.join("run"))
        .output()
        .unwrap());
    let saved = std::fs::read_to_string(dir.join("run/config.toml")).unwrap();
    assert!(saved.contains("data_format = \"bop\"") && saved.contains("data_split = \"test\""), "{saved}");
    // eval takes the run's format and selection (objects 1 and 2, even 5 % visible); each
    // image of object 1 is scored against the 360 rotations about z.
    let out = dir.join("eval.json");
    ok(eval(&dir.join("run"), &root, &out, &["--quiet", "--grid-level", "1"]));
    let v = json(&out);
    assert_eq!(v["per_class"]["obj_000001"]["count"], 2, "{v}");
    assert_eq!(v["per_class"]["obj_000002"]["count"], 2, "{v}");
    // A missing split names the folders there.
    let o = eval(&dir.join("run"), &root, &dir.join("no.json"), &["--data-format", "bop", "--split", "train"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("train_pbr") && err.contains("test"), "{err}");
    // Mirrors are refused for BOP data.
    let o = hyperpose()
        .args(["train", "--quiet", "--data-format", "bop", "--split", "test", "--mirror", "light", "--config"])
        .arg(config(&dir))
        .arg("--data")
        .arg(&root)
        .arg("--out")
        .arg(dir.join("mirrored"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("mirror"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}
