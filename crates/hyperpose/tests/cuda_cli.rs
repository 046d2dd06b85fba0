//! The `cuda` build as a process: it starts and runs CPU commands on a machine without CUDA,
//! and `--device cuda` there is a one-line error that leaves the run folder empty. On a machine
//! with an NVIDIA driver the same test trains two steps on the GPU instead.
//!
//! Built only with `--features cuda` (CI: `scripts/cuda-build cargo test -p hyperpose --features
//! cuda --test cuda_cli`).
#![cfg(feature = "cuda")]

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

fn hyperpose() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_hyperpose"));
    c.stdout(Stdio::piped()).stderr(Stdio::piped());
    c
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("hyperpose-cuda-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn config(dir: &Path) -> PathBuf {
    let path = dir.join("tiny.toml");
    std::fs::write(
        &path,
        "iterations = 2\nbatch_size = 2\nimage_size = 32\nqueries = 8\nwarmup = 1\ncheckpoint_every = 0\n\
         shapes = [\"cube\"]\n[model.head]\nkind = \"hyper\"\nhidden = 8\n",
    )
    .unwrap();
    path
}

/// Whether this machine has an NVIDIA driver loaded.
fn has_driver() -> bool {
    Path::new("/proc/driver/nvidia/version").exists()
}

#[test]
fn cpu_commands_run_and_cuda_is_a_clear_error_without_a_driver() {
    let dir = scratch("cpu");
    let grid = dir.join("grid.npy");
    let o = hyperpose().args(["grid", "--level", "0", "--out"]).arg(&grid).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(grid.metadata().unwrap().len() > 72 * 9 * 4);
    let cfg = config(&dir);
    let o = hyperpose()
        .args(["train", "--quiet", "--config"])
        .arg(&cfg)
        .arg("--out")
        .arg(dir.join("cpu"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(dir.join("cpu/weights.safetensors").is_file());

    let run = dir.join("gpu");
    let o = hyperpose()
        .args(["train", "--quiet", "--device", "cuda", "--config"])
        .arg(&cfg)
        .arg("--out")
        .arg(&run)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    if has_driver() {
        assert!(o.status.success(), "{err}");
        assert!(run.join("weights.safetensors").is_file());
    } else {
        assert_eq!(o.status.code(), Some(1), "{err}");
        assert!(err.contains("no CUDA device found"), "{err}");
        assert!(!err.contains("panicked"), "{err}");
        assert_eq!(err.trim_end().lines().count(), 1, "one line: {err}");
        let left: Vec<_> =
            std::fs::read_dir(&run).map(|d| d.flatten().map(|e| e.file_name()).collect()).unwrap_or_default();
        assert!(left.is_empty(), "the run folder holds {left:?}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
