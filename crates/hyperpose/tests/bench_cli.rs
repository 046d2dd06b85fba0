//! `hyperpose bench train-step`: the step benchmark's flags reach the model it times, and a
//! bad value is a clear error rather than a panic.

use std::process::{Command, Output};

fn hyperpose(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_hyperpose")).args(args).output().expect("the hyperpose binary runs")
}

const TINY: [&str; 10] = ["bench", "train-step", "--size", "32", "--batch", "2", "--queries", "8", "--runs", "1"];

#[test]
fn train_step_times_a_narrow_backbone_and_says_so() {
    let o = hyperpose(&[&TINY[..], &["--backbone-width", "8"]].concat());
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let line = String::from_utf8(o.stdout).unwrap();
    let v: serde_json::Value = serde_json::from_str(line.trim()).expect("one JSON line");
    assert_eq!(v["backbone_width"], 8);
    assert_eq!(v["size"], 32);
    let runs = v["runs_s"].as_array().expect("runs_s");
    assert_eq!(runs.len(), 1);
    assert!(v["median_s"].as_f64().unwrap() > 0.0);
}

#[test]
fn train_step_times_the_head_width_it_is_given() {
    for (flags, hidden) in
        [(&[][..], 256), (&["--hidden", "48"][..], 48), (&["--head", "ipdf", "--hidden", "40"][..], 40)]
    {
        let o = hyperpose(&[&TINY[..], flags].concat());
        assert!(o.status.success(), "{flags:?}: {}", String::from_utf8_lossy(&o.stderr));
        let v: serde_json::Value =
            serde_json::from_str(String::from_utf8(o.stdout).unwrap().trim()).expect("one JSON line");
        assert_eq!(v["hidden"], hidden, "{flags:?}");
    }
    let o = hyperpose(&[&TINY[..], &["--hidden", "0"]].concat());
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("--hidden 0"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn train_step_refuses_a_zero_width_backbone() {
    let o = hyperpose(&[&TINY[..], &["--backbone-width", "0"]].concat());
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("backbone_width must be at least 1"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn parity_compares_the_fused_cpu_kernels_with_candle_and_refuses_a_missing_gpu() {
    let args = ["bench", "parity", "--backbone-width", "8", "--batch", "4", "--queries", "16", "--level", "1"];
    let o = hyperpose(&[&args[..], &["--device", "cpu", "--kernels", "candle"]].concat());
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_str(String::from_utf8(o.stdout).unwrap().trim()).unwrap();
    assert_eq!(v["reference"], "cpu/fused");
    assert_eq!(v["other"], "cpu/candle");
    assert!(v["grad_rel_diff"].as_f64().unwrap() < 1e-3, "{v}");
    assert!(v["density_max_abs_diff"].as_f64().unwrap() < 1e-4, "{v}");
    // The default compares with CUDA: on a machine or build without it, one clear line.
    if !std::path::Path::new("/proc/driver/nvidia/version").exists() {
        let o = hyperpose(&args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains("CUDA") && !err.contains("panicked"), "{err}");
    }
}

#[test]
fn candle_runs_element_wise_ops_on_the_calling_thread_unless_told_otherwise() {
    let threads = |env: Option<&str>| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_hyperpose"));
        c.args(TINY).env_remove("CANDLE_NUM_THREADS").env_remove("CANDLE_BARRIER_POOL_SPIN_LIMIT");
        if let Some(n) = env {
            c.env("CANDLE_NUM_THREADS", n);
        }
        let o = c.output().expect("the hyperpose binary runs");
        assert!(o.status.success(), "{env:?}: {}", String::from_utf8_lossy(&o.stderr));
        let v: serde_json::Value =
            serde_json::from_str(String::from_utf8(o.stdout).unwrap().trim()).expect("one JSON line");
        v["elementwise_threads"].as_u64().expect("elementwise_threads")
    };
    assert_eq!(threads(None), 1);
    assert_eq!(threads(Some("3")), 3, "the user's choice stands");
}
