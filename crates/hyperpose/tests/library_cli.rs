//! The library and the command give the same numbers: `hyperpose eval`'s log likelihood and
//! `hyperpose predict --json`'s mode density equal what `hyperpose_model::predict::Predictor`
//! computes for the same run and image.

use std::path::Path;
use std::process::{Command, Stdio};

use hyperpose_model::predict::{PredictOptions, Predictor};

fn hyperpose() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_hyperpose"));
    c.stdout(Stdio::piped()).stderr(Stdio::piped());
    c
}

fn ok(mut c: Command) -> std::process::Output {
    let o = c.output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    o
}

#[test]
fn eval_predict_and_the_predictor_agree() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let cfg = d.join("tiny.toml");
    std::fs::write(
        &cfg,
        "iterations = 3\nbatch_size = 2\nimage_size = 32\nqueries = 8\nwarmup = 1\ncheckpoint_every = 0\n\
         shapes = [\"cube\"]\n[model.head]\nkind = \"hyper\"\nhidden = 8\n",
    )
    .unwrap();
    let mut c = hyperpose();
    c.args(["train", "--quiet", "--config"]).arg(&cfg).arg("--out").arg(d.join("run"));
    ok(c);
    // One photo-like image with the object in a box, as a folder dataset without symmetries.
    let data = d.join("data");
    std::fs::create_dir_all(&data).unwrap();
    let rotation =
        so3_grid::euler_to_rotation(so3_grid::EulerOrder::ZYX, so3_grid::EulerConvention::Intrinsic, [0.4, -0.3, 1.1]);
    let mut photo = image::RgbImage::from_pixel(90, 70, image::Rgb([250, 250, 250]));
    image::imageops::overlay(
        &mut photo,
        &hyperpose_data::render::render(hyperpose_data::Shape::Cube, &rotation, 40),
        30,
        20,
    );
    photo.save(data.join("photo.png")).unwrap();
    let bbox = [30.0, 20.0, 70.0, 60.0];
    let line = serde_json::json!({"image": "photo.png", "split": "test", "bbox": bbox,
        "rotation": {"matrix": so3_grid::to_row_major(&rotation)}});
    std::fs::write(data.join("annotations.jsonl"), format!("{line}\n")).unwrap();

    let predictor = Predictor::load(&d.join("run"), &candle_core::Device::Cpu).unwrap();
    let grid = so3_grid::HopfGrid::new(2).unwrap();
    let crop = predictor.preprocess(&photo, Some(bbox));
    let rotation = hyperpose_data::folder::instances(&data, hyperpose_data::Split::Test, &[]).unwrap()[0].rotation;
    let library_ll = predictor.log_density_at(&crop, &[rotation], &grid).unwrap()[0];

    let out = d.join("eval.json");
    let mut c = hyperpose();
    c.args(["eval", "--quiet", "--grid-level", "2", "--checkpoint"]).arg(d.join("run"));
    c.arg("--data").arg(&data).arg("--out").arg(&out);
    ok(c);
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    let eval_ll = v["per_class"]["object"]["log_likelihood"].as_f64().unwrap();
    assert!((eval_ll - f64::from(library_ll)).abs() < 1e-4, "eval {eval_ll}, library {library_ll}");

    // predict --bbox: the mode's density is the grid maximum of the library's density.
    let mut c = hyperpose();
    c.args(["predict", "--json", "--grid-level", "2", "--bbox", "30,20,70,60", "--checkpoint"]).arg(d.join("run"));
    c.arg(data.join("photo.png"));
    let o = ok(c);
    let p: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let predicted = p["mode"]["log_density"].as_f64().unwrap();
    let density = predictor.log_density(&crop, &grid).unwrap();
    let max = density.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    assert!((predicted - f64::from(max)).abs() < 1e-4, "predict {predicted}, library {max}");
    assert!(Path::new(&d.join("run/weights.safetensors")).is_file());

    // The whole report: `Predictor::predict` (what the command calls) gives predict --json's
    // entropy, mode count and top modes, and `Predictor::modes` the same modes.
    let options = PredictOptions::default();
    let library = predictor.predict(&crop, &grid, &options).unwrap();
    assert!((p["entropy"].as_f64().unwrap() - library.entropy).abs() < 1e-6, "{p} vs {}", library.entropy);
    assert_eq!(p["num_modes"].as_u64().unwrap() as usize, library.num_modes);
    let listed = p["top_modes"].as_array().unwrap();
    let modes = predictor.modes(&crop, &grid, options.top_k, options.min_separation_deg).unwrap();
    assert_eq!(listed.len(), library.top_modes.len());
    assert_eq!(modes, library.top_modes);
    for (json, m) in listed.iter().zip(&modes) {
        assert!((json["log_density"].as_f64().unwrap() - m.log_density).abs() < 1e-6);
        let r = so3_grid::to_row_major(&m.rotation);
        let rows = json["rotation"].as_array().unwrap().iter().flat_map(|row| row.as_array().unwrap().clone());
        for (a, b) in rows.zip(r) {
            assert!((a.as_f64().unwrap() - b).abs() < 1e-12);
        }
    }

    // --device cuda without CUDA (this build or this machine): one line, nothing written.
    if !Path::new("/proc/driver/nvidia/version").exists() {
        let bad = d.join("cuda.json");
        let mut c = hyperpose();
        c.args(["eval", "--device", "cuda", "--grid-level", "1", "--checkpoint"]).arg(d.join("run"));
        c.arg("--data").arg(&data).arg("--out").arg(&bad);
        let o = c.output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains("CUDA") && !err.contains("panicked"), "{err}");
        assert_eq!(err.trim_end().lines().count(), 1, "{err}");
        assert!(!bad.exists());
    }
}
