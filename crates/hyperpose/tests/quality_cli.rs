//! `hyperpose bench quality --smoke`: the SYMSOL-lite protocol end to end (render, train
//! both heads to a budget, evaluate, plot, write JSON and Markdown), so that a change that
//! breaks the benchmark fails CI instead of the next 40-minute run.

use std::path::Path;
use std::process::{Command, Output};

const SHAPES: [&str; 5] = ["cone", "cyl", "tet", "cube", "icosa"];

fn hyperpose(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_hyperpose")).args(args).output().expect("the hyperpose binary runs")
}

fn is_png(path: &Path) -> bool {
    std::fs::read(path).map(|b| b.starts_with(b"\x89PNG\r\n\x1a\n")).unwrap_or(false)
}

fn png_width(path: &Path) -> u32 {
    // IHDR: width is the big-endian u32 at byte 16.
    let b = std::fs::read(path).unwrap();
    u32::from_be_bytes([b[16], b[17], b[18], b[19]])
}

#[test]
fn smoke_run_writes_both_sections_table_and_plots() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("quality");
    let o = hyperpose(&["bench", "quality", "--smoke", "--out", out.to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "bench quality --smoke failed:\n{stderr}");
    // Progress lines while it runs.
    for line in
        ["[data] rendering", "[hyper] timing", "[hyper] training", "[ipdf] training", "evaluating on the level-2 grid"]
    {
        assert!(stderr.contains(line), "no `{line}` progress line in:\n{stderr}");
    }

    let json_path = out.join("symsol-lite.json");
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json_path).unwrap()).unwrap();
    for head in ["hyper", "ipdf"] {
        let sec = &v[head];
        assert!(sec.is_object(), "no `{head}` section in {v}");
        for shape in SHAPES.iter().chain(["mean"].iter()) {
            for key in ["log_likelihood", "spread_deg"] {
                let x = sec[shape][key].as_f64().unwrap_or_else(|| panic!("{head}.{shape}.{key} missing: {sec}"));
                assert!(x.is_finite(), "{head}.{shape}.{key} = {x}");
            }
            // Spread is an angle in degrees; a density, not a constant, was evaluated.
            let spread = sec[shape]["spread_deg"].as_f64().unwrap();
            assert!(spread > 0.0 && spread <= 180.0, "{head}.{shape} spread {spread}");
        }
        // The mean is the unweighted mean over the five shapes.
        let mean: f64 = SHAPES.iter().map(|s| sec[*s]["log_likelihood"].as_f64().unwrap()).sum::<f64>() / 5.0;
        assert!((mean - sec["mean"]["log_likelihood"].as_f64().unwrap()).abs() < 1e-9);
        let steps = sec["steps"].as_u64().unwrap();
        assert!((1..=20).contains(&steps), "{head}: {steps} steps");
        assert!(sec["seconds_per_step"].as_f64().unwrap() > 0.0);
        assert!(sec["minutes"].as_f64().unwrap() > 0.0);
        assert!(sec["stopped_at_budget"].is_boolean());
        // A run that was not cut by the budget did every step of its last schedule.
        let scheduled = sec["scheduled_steps"].as_u64().unwrap();
        if sec["stopped_at_budget"] == false {
            assert_eq!(scheduled, steps, "{head}: {steps} steps of {scheduled} scheduled");
        }
        // The run folder is a complete checkpoint at the step reached.
        let run = out.join(sec["runs"][0].as_str().unwrap());
        let state: serde_json::Value = serde_json::from_slice(&std::fs::read(run.join("state.json")).unwrap()).unwrap();
        assert_eq!(state["step"].as_u64(), Some(steps));
    }
    assert_eq!(v["hyper"]["head"]["kind"], "hyper");
    assert_eq!(v["ipdf"]["head"]["kind"], "ipdf");
    assert_eq!(v["ipdf"]["head"]["layers"], 4);
    // Each section carries the whole training configuration of its run.
    for head in ["hyper", "ipdf"] {
        let cfg = &v[head]["train_config"];
        assert_eq!(cfg["model"]["head"], v[head]["head"], "{head}: {cfg}");
        assert_eq!(cfg["queries"], v["protocol"]["queries"], "{head}: {cfg}");
        assert_eq!(cfg["batch_size"], v["protocol"]["batch_size"], "{head}: {cfg}");
        assert_eq!(cfg["head_lr_scale"], 1.0, "{head}: {cfg}");
    }
    for key in ["machine", "date", "command"] {
        assert!(!v[key].as_str().unwrap_or("").is_empty(), "no {key} in {v}");
    }
    assert!(v["command"].as_str().unwrap().contains("--smoke"));
    assert_eq!(v["smoke"], true);

    let md = std::fs::read_to_string(out.join("symsol-lite.md")).unwrap();
    assert!(md.contains("| head | cone | cyl | tet | cube | icosa |"), "{md}");
    assert!(md.contains("| hyper |") && md.contains("| ipdf |"), "{md}");
    assert!(md.contains("Smoke run"));

    for shape in SHAPES {
        let both = out.join("plots").join(format!("{shape}.png"));
        let one = out.join("plots").join("hyper").join(format!("{shape}.png"));
        assert!(is_png(&both) && is_png(&one), "{} or {} missing", both.display(), one.display());
        assert!(is_png(&out.join("plots").join("ipdf").join(format!("{shape}.png"))));
        // Side by side: wider than two single panels.
        assert!(png_width(&both) >= 2 * png_width(&one), "{shape}: not side by side");
        assert!(md.contains(&format!("plots/{shape}.png")));
    }

    // Without --force the folder is not overwritten.
    let again = hyperpose(&["bench", "quality", "--smoke", "--out", out.to_str().unwrap()]);
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("--force"));
}

#[test]
fn bad_flag_values_are_clear_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("q");
    let out = out.to_str().unwrap();
    let cases: [(&[&str], &str); 5] = [
        (&["--heads", "hyper,mlp"], "unknown head `mlp`"),
        (&["--minutes", "0"], "--minutes must be a positive number"),
        (&["--test-seed", "0"], "--test-seed must differ from --train-seed"),
        (&["--grid-level", "9"], "--grid-level 0 to 6"),
        (&["--embedding", "fourier"], "positional"),
    ];
    for (flags, expected) in cases {
        let mut args = vec!["bench", "quality", "--smoke", "--out", out];
        args.extend_from_slice(flags);
        let o = hyperpose(&args);
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{flags:?} was accepted");
        assert!(stderr.contains(expected), "{flags:?}: expected `{expected}` in:\n{stderr}");
    }
    // Nothing was started for a rejected command.
    assert!(!Path::new(out).join("runs").exists());
}
