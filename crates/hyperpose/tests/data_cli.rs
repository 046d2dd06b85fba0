//! `hyperpose render` then `hyperpose data list|stats` on what it wrote: the rendered
//! TFDS folder reads back through the same reader as the real dataset.

use std::process::Command;

fn hyperpose() -> Command {
    Command::new(env!("CARGO_BIN_EXE_hyperpose"))
}

#[test]
fn render_then_list_and_stats() {
    let dir = std::env::temp_dir().join(format!("hyperpose-data-cli-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let out = hyperpose()
        .args([
            "render",
            "--shapes",
            "cube,cone",
            "--train",
            "3",
            "--test",
            "2",
            "--size",
            "32",
            "--seed",
            "5",
            "--out",
        ])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let version = dir.join("symmetric_solids/1.0.0");
    for f in ["dataset_info.json", "features.json", "label_shape.labels.txt"] {
        assert!(version.join(f).is_file(), "{f} missing");
    }

    let out = hyperpose()
        .args(["data", "list", "--dataset", "symsol", "--split", "test", "--format", "jsonl"])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let lines: Vec<serde_json::Value> =
        String::from_utf8(out.stdout).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 4);
    for l in &lines {
        let shape = l["shape"].as_str().unwrap();
        let expected = match shape {
            "cube" => 24,
            "cone" => 360,
            other => panic!("unexpected shape {other}"),
        };
        assert_eq!(l["num_equivalent"].as_u64().unwrap(), expected);
        assert_eq!(l["rotation"].as_array().unwrap().len(), 9);
        assert_eq!(l["image_sha256"].as_str().unwrap().len(), 64);
        assert_eq!(l["label"].as_u64().unwrap(), if shape == "cube" { 1 } else { 3 });
    }

    let out = hyperpose().args(["data", "stats", "--dataset", "symsol"]).arg(&dir).output().unwrap();
    assert!(out.status.success());
    let stats: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(stats["train"]["total"], 6);
    assert_eq!(stats["test"]["cone"], 2);

    // Rendering into the same folder again is refused rather than overwriting it.
    let again = hyperpose()
        .args(["render", "--shapes", "cube", "--train", "1", "--test", "1", "--out"])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(!again.status.success());
    assert!(!String::from_utf8_lossy(&again.stderr).contains("panicked"));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn missing_dataset_is_a_clear_error() {
    let out = hyperpose().args(["data", "list", "--dataset", "symsol", "/nonexistent/symsol"]).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("/nonexistent/symsol") && !err.contains("panicked"), "{err}");
}

#[test]
fn an_os_error_is_printed_once() {
    // A folder without annotations.jsonl: the I/O error names the file and says the OS's words
    // once (they are both in the error's message and its source).
    let dir = std::env::temp_dir().join(format!("hyperpose-once-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = hyperpose().args(["data", "list", "--dataset", "folder"]).arg(&dir).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("annotations.jsonl"), "{err}");
    assert_eq!(err.matches("No such file or directory").count(), 1, "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
}
