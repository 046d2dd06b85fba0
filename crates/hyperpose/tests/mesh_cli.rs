//! `hyperpose render --mesh` end to end: real PLY/OBJ files written by the test, their
//! symmetries found (or given, or declared by BOP), the folder read by `data stats`, a tiny
//! `train` and `eval` on it; and every bad mesh a one-line error with nothing left in --out.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

use hyperpose_mesh::{primitives, write};

fn hyperpose() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_hyperpose"));
    c.stdout(Stdio::piped()).stderr(Stdio::piped());
    c
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("hyperpose-mesh-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn ok(o: Output) -> Output {
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    o
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

fn render(meshes: &[&Path], extra: &[&str], out: &Path) -> Output {
    let mut c = hyperpose();
    c.args(["render", "--train", "8", "--test", "4", "--size", "32"]);
    for m in meshes {
        c.arg("--mesh").arg(m);
    }
    c.args(extra).arg("--out").arg(out).output().unwrap()
}

#[test]
fn meshes_render_train_and_evaluate_with_their_symmetries() {
    let dir = scratch("path");
    let (nut, cube) = (dir.join("nut.ply"), dir.join("cube_red.obj"));
    write::write_ply(&primitives::hex_nut(), &nut).unwrap();
    write::write_obj(&primitives::cube_with_red_face(), &cube).unwrap();
    let data = dir.join("data");
    let o = ok(render(&[&nut, &cube], &["--randomize"], &data));
    let stdout = String::from_utf8(o.stdout).unwrap();
    assert!(stdout.contains("nut: D6, 12 rotations (found)"), "{stdout}");
    assert!(stdout.contains("cube_red: C4, 4 rotations (found)"), "{stdout}");
    let objects = json(&data.join("objects.json"));
    assert_eq!(objects["nut"]["symmetry"]["rotations"].as_array().unwrap().len(), 12);
    assert_eq!(objects["cube_red"]["found"], "C4, 4 rotations");
    assert_eq!(std::fs::read_to_string(data.join("annotations.jsonl")).unwrap().lines().count(), 24);
    let img = image::open(data.join("images/train/nut_00003.png")).unwrap();
    assert_eq!(img.width(), 32);

    // `data stats` counts and says what was found.
    let o = ok(hyperpose().args(["data", "stats", "--dataset", "folder"]).arg(&data).output().unwrap());
    let stats: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(stats["train"]["nut"], 8);
    assert_eq!(stats["test"]["total"], 8);
    assert_eq!(stats["symmetry"]["nut"], "D6, 12 rotations (found)");

    // A tiny training run and its evaluation against every equivalent rotation.
    let cfg = dir.join("tiny.toml");
    std::fs::write(
        &cfg,
        "iterations = 3\nbatch_size = 4\nimage_size = 32\nqueries = 8\nwarmup = 1\nseed = 3\n\
         checkpoint_every = 0\nlog_every = 1\nshuffle_buffer = 4\n[model.head]\nkind = \"hyper\"\nhidden = 8\n",
    )
    .unwrap();
    let run = dir.join("run");
    ok(hyperpose()
        .args(["train", "--quiet", "--config"])
        .arg(&cfg)
        .arg("--data")
        .arg(&data)
        .arg("--out")
        .arg(&run)
        .output()
        .unwrap());
    let report = dir.join("eval.json");
    ok(hyperpose()
        .args(["eval", "--quiet", "--grid-level", "1", "--checkpoint"])
        .arg(&run)
        .arg("--data")
        .arg(&data)
        .arg("--out")
        .arg(&report)
        .output()
        .unwrap());
    let e = json(&report);
    assert_eq!(e["images"], 8);
    for object in ["nut", "cube_red"] {
        assert!(e["per_class"][object]["log_likelihood"].as_f64().unwrap().is_finite(), "{e}");
    }

    // The same seed renders the same images; --symmetry overrides the group.
    let none = dir.join("none");
    let o = ok(render(&[&nut], &["--randomize", "--symmetry", "none"], &none));
    assert!(String::from_utf8(o.stdout).unwrap().contains("nut: none (given)"));
    assert!(String::from_utf8(o.stderr).unwrap().contains("disagree"), "the found D6 is reported");
    assert_eq!(
        std::fs::read(none.join("images/test/nut_00002.png")).unwrap(),
        std::fs::read(data.join("images/test/nut_00002.png")).unwrap()
    );
    let c6 = dir.join("c6");
    ok(render(&[&nut], &["--symmetry", "cyclic:6"], &c6));
    assert_eq!(json(&c6.join("objects.json"))["nut"]["symmetry"]["rotations"].as_array().unwrap().len(), 6);
    let file = dir.join("sym.json");
    std::fs::write(&file, r#"{"nut": "dihedral:6"}"#).unwrap();
    let from_file = dir.join("from-file");
    let o = ok(render(&[&nut], &["--symmetry", file.to_str().unwrap()], &from_file));
    assert!(String::from_utf8(o.stdout).unwrap().contains("nut: 12 rotations (given)"));
    // objects.json's own forms: an entry with its "symmetry" field, or one symmetry for all.
    for (k, text, n) in
        [(0, r#"{"nut": {"symmetry": "cyclic:3", "description": "x"}}"#, 3), (1, r#"{"symmetry": "cyclic:2"}"#, 2)]
    {
        let file = dir.join(format!("sym{k}.json"));
        std::fs::write(&file, text).unwrap();
        let out = dir.join(format!("forms-{k}"));
        ok(render(&[&nut], &["--symmetry", file.to_str().unwrap()], &out));
        assert_eq!(json(&out.join("objects.json"))["nut"]["symmetry"]["rotations"].as_array().unwrap().len(), n);
    }
    let missing = dir.join("sym-missing.json");
    std::fs::write(&missing, r#"{"bolt": "cyl"}"#).unwrap();
    let o = render(&[&nut], &["--symmetry", missing.to_str().unwrap()], &dir.join("forms-missing"));
    let stderr = String::from_utf8(o.stderr).unwrap();
    assert!(stderr.contains("sym-missing.json") && stderr.contains("does not list object 'nut'"), "{stderr}");
}

#[test]
fn bop_models_render_with_their_declared_symmetries() {
    let dir = scratch("bop");
    let models = dir.join("models");
    std::fs::create_dir_all(&models).unwrap();
    // BOP models are in millimetres; obj 1 declares its half-turn, obj 2 declares nothing
    // although it is a square pyramid (C4): the disagreement is reported, the declared group used.
    let scale =
        |m: &hyperpose_mesh::Mesh| m.transformed(&(nalgebra::Matrix3::identity() * 40.0), &nalgebra::Vector3::zeros());
    write::write_ply(&scale(&primitives::l_bracket()), &models.join("obj_000001.ply")).unwrap();
    write::write_ply(&scale(&primitives::square_pyramid()), &models.join("obj_000002.ply")).unwrap();
    // The bracket's half-turn about (1, 1, 0) through its centroid (a 4×4, mm).
    let flip = [0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0];
    let info = serde_json::json!({
        "1": {"diameter": 120.0, "symmetries_discrete": [flip]},
        "2": {"diameter": 90.0},
    });
    std::fs::write(models.join("models_info.json"), info.to_string()).unwrap();
    let out = dir.join("data");
    let o = ok(hyperpose()
        .args(["render", "--train", "2", "--test", "1", "--size", "32", "--bop"])
        .arg(&dir)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap());
    let (stdout, stderr) = (String::from_utf8(o.stdout).unwrap(), String::from_utf8(o.stderr).unwrap());
    assert!(stdout.contains("obj_000001: 2 rotations (declared)"), "{stdout}");
    assert!(stdout.contains("obj_000002: none (declared)"), "{stdout}");
    assert!(stderr.contains("obj_000002") && stderr.contains("C4, 4 rotations"), "{stderr}");
    assert!(!stderr.contains("obj_000001:"), "the bracket's declared half-turn is the found one: {stderr}");
}

#[test]
fn bad_meshes_are_one_line_errors_with_nothing_written() {
    let dir = scratch("bad");
    let good = dir.join("good.ply");
    write::write_ply(&primitives::cube(), &good).unwrap();
    let truncated = {
        let bytes = std::fs::read(&good).unwrap();
        let p = dir.join("truncated.ply");
        std::fs::write(&p, &bytes[..bytes.len() - 10]).unwrap();
        p
    };
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        ("empty.ply", Vec::new(), "empty.ply"),
        ("nan.obj", b"v 0 0 0\nv 1 0 0\nv 0 nan 0\nf 1 2 3\n".to_vec(), "not finite"),
        ("past.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n".to_vec(), "past.obj"),
        ("nofaces.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\n".to_vec(), "no faces"),
        ("format.ply", b"ply\nformat binary_middle_endian 1.0\nelement vertex 0\nend_header\n".to_vec(), "format.ply"),
        (
            "type.ply",
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float128 x\nend_header\n0\n".to_vec(),
            "type.ply",
        ),
        (
            "notex.obj",
            b"mtllib notex.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nusemtl a\nf 1/1 2/1 3/1\n".to_vec(),
            "missing.png",
        ),
        ("mesh.stl", b"solid x\n".to_vec(), "unknown mesh extension"),
    ];
    std::fs::write(dir.join("notex.mtl"), "newmtl a\nKd 1 1 1\nmap_Kd missing.png\n").unwrap();
    let mut paths: Vec<(PathBuf, &str)> = vec![(truncated, "truncated.ply")];
    for (name, bytes, _) in &cases {
        let p = dir.join(name);
        std::fs::write(&p, bytes).unwrap();
        paths.push((p, name));
    }
    let expectations: Vec<&str> = std::iter::once("truncated.ply").chain(cases.iter().map(|c| c.2)).collect();
    for ((path, name), expect) in paths.iter().zip(expectations) {
        let out = dir.join(format!("out-{name}"));
        let o = render(&[&good, path], &[], &out);
        let stderr = String::from_utf8(o.stderr).unwrap();
        assert!(!o.status.success(), "{name} was accepted");
        assert!(stderr.contains(name) && stderr.contains(expect), "{name}: {stderr}");
        assert_eq!(stderr.trim().lines().count(), 1, "{name}: one line: {stderr}");
        assert!(!stderr.contains("panicked"), "{name}: {stderr}");
        assert!(!out.exists(), "{name}: --out was created");
    }
    let leftovers: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().starts_with(".out-"))
        .collect();
    assert!(leftovers.is_empty(), "partial folders left: {leftovers:?}");
    // A missing file, an existing --out and a size out of range.
    let o = render(&[&dir.join("nope.ply")], &[], &dir.join("o1"));
    let stderr = String::from_utf8(o.stderr).unwrap();
    assert!(stderr.contains("nope.ply") && stderr.trim().lines().count() == 1, "{stderr}");
    assert!(stderr.matches("No such file").count() == 1, "the OS error once: {stderr}");
    let o = hyperpose()
        .args(["render", "--size", "16", "--mesh"])
        .arg(&good)
        .arg("--out")
        .arg(dir.join("o2"))
        .output()
        .unwrap();
    let stderr = String::from_utf8(o.stderr).unwrap();
    assert!(stderr.contains("--size 16: must be between 32 and 256"), "{stderr}");
    assert!(!dir.join("o2").exists());
}
