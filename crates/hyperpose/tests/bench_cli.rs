//! `hyperpose bench train-step` and `bench conv`: the benchmarks' flags reach what they time,
//! and a bad value is a clear error rather than a panic.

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

#[test]
fn conv_times_every_trunk_shape_in_each_layout_and_names_the_kernels() {
    let args = ["bench", "conv", "--backbone-width", "8", "--size", "32", "--batch", "2", "--runs", "1"];
    let o = hyperpose(&[&args[..], &["--layouts", "auto,batched"]].concat());
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let lines: Vec<serde_json::Value> =
        String::from_utf8(o.stdout).unwrap().lines().map(|l| serde_json::from_str(l).expect("a JSON line")).collect();
    // The stem, layer1, and per later stage its strided conv, its projection and the rest.
    assert_eq!(lines.len(), 11 * 2);
    let count: u64 = lines.iter().filter(|v| v["layout"] == "Auto").map(|v| v["count"].as_u64().unwrap()).sum();
    assert_eq!(count, 20, "ResNet-18 has 20 convolutions");
    let stem = &lines[0];
    assert_eq!(
        (stem["layer"].as_str(), stem["input"][1].as_u64(), stem["weight"][2].as_u64()),
        (Some("stem"), Some(3), Some(7))
    );
    for v in &lines {
        assert!(v["forward_s"].as_f64().unwrap() > 0.0 && v["backward_s"].as_f64().unwrap() > 0.0, "{v}");
        if v["layout"] == "Batched" {
            assert_eq!(v["kernel"], "batched", "{v}");
        }
    }
    // layer1 at 32² input: 8×8 planes, rows of one vector: direct on an AVX2 CPU.
    let avx2 = hyperpose_kernels::simd::avx2_fma();
    let layer1 = lines.iter().find(|v| v["layer"] == "layer1" && v["layout"] == "Auto").unwrap();
    assert_eq!(layer1["kernel"], if avx2 { "direct" } else { "per_image" }, "{layer1}");
    let o = hyperpose(&[&args[..], &["--layouts", "auto,fastest"]].concat());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("unknown layout `fastest`") && !err.contains("panicked"), "{err}");
}

#[test]
fn the_portable_switch_reaches_the_kernels_and_agrees_with_candle() {
    let run = |env: &str, args: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_hyperpose")).args(args).env("HYPERPOSE_KERNELS", env).output().unwrap()
    };
    let o = run("portable", &TINY);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_str(String::from_utf8(o.stdout).unwrap().trim()).unwrap();
    assert_eq!(v["simd"], "portable (HYPERPOSE_KERNELS=portable)", "{v}");
    let o = run("auto", &TINY);
    let v: serde_json::Value = serde_json::from_str(String::from_utf8(o.stdout).unwrap().trim()).unwrap();
    // `auto` detects: one of the SIMD levels on x86-64 (or none on an old CPU), none elsewhere.
    let simd = v["simd"].as_str().unwrap_or_default();
    let detected: &[&str] = if cfg!(target_arch = "x86_64") { &["avx512f", "avx2+fma", "avx2"] } else { &[] };
    assert!(detected.contains(&simd) || simd == "portable (this CPU)", "{v}");
    #[cfg(target_arch = "x86_64")]
    assert_eq!(
        simd == "avx2+fma" || simd == "avx512f",
        std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma"),
        "{v}"
    );
    // The portable kernels against candle's ops, value and gradient, in one step.
    let args = ["bench", "parity", "--backbone-width", "8", "--batch", "4", "--queries", "16", "--level", "1"];
    let o = run("portable", &[&args[..], &["--device", "cpu", "--kernels", "candle"]].concat());
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_str(String::from_utf8(o.stdout).unwrap().trim()).unwrap();
    assert!(v["grad_rel_diff"].as_f64().unwrap() < 1e-3, "{v}");
    let o = run("sse9", &TINY);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("HYPERPOSE_KERNELS=sse9: expected auto or portable"), "{err}");
}
