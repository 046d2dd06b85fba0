//! The README's first command in a reduced form: `hyperpose demo` end to end, and a
//! report whose every link points at a file the demo wrote.

use std::process::Command;

#[test]
fn demo_runs_end_to_end_and_report_links_resolve() {
    let dir = std::env::temp_dir().join(format!("hyperpose-demo-cli-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let out = Command::new(env!("CARGO_BIN_EXE_hyperpose"))
        .args([
            "demo",
            "--iterations",
            "2",
            "--test-per-shape",
            "1",
            "--grid-level",
            "1",
            "--image-size",
            "32",
            "--quiet",
        ])
        .arg("--out")
        .arg(&dir)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "stdout: {stdout}\nstderr: {}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("report.md") && stdout.contains("mean log likelihood"), "{stdout}");

    let report = std::fs::read_to_string(dir.join("report.md")).unwrap();
    let mut links = 0;
    for part in report.split("](").skip(1) {
        let target = &part[..part.find(')').unwrap()];
        assert!(dir.join(target).exists(), "report links {target}, which the demo did not write");
        links += 1;
    }
    assert!(links >= 14, "report has only {links} links");
    for shape in ["tet", "cube", "icosa", "cone", "cyl"] {
        assert!(report.contains(&format!("| {shape} |")), "no table row for {shape}");
        assert!(dir.join(format!("plots/{shape}.png")).is_file());
    }
    // The run folder says what made it.
    let info: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("run.json")).unwrap()).unwrap();
    let argv = info["invocations"][0]["command_line"].as_array().unwrap();
    assert!(argv.iter().any(|a| a == "demo"), "{info}");
    assert!(info["invocations"][0]["hyperpose_version"].is_string());
    let metrics: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("metrics.json")).unwrap()).unwrap();
    assert!(metrics["mean"]["log_likelihood"].as_f64().unwrap().is_finite());

    // A second demo into the same folder is refused without --force.
    let again = Command::new(env!("CARGO_BIN_EXE_hyperpose"))
        .args(["demo", "--iterations", "1", "--quiet", "--out"])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("--force"));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn predict_plot_and_eval_plots_write_pictures() {
    let dir = std::env::temp_dir().join(format!("hyperpose-plots-cli-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let run = |args: &[&str]| {
        let out = Command::new(env!("CARGO_BIN_EXE_hyperpose")).args(args).output().unwrap();
        assert!(out.status.success(), "{args:?}: {}", String::from_utf8_lossy(&out.stderr));
        out
    };
    let d = |p: &str| dir.join(p).to_string_lossy().into_owned();
    run(&[
        "demo",
        "--iterations",
        "1",
        "--test-per-shape",
        "1",
        "--grid-level",
        "1",
        "--image-size",
        "32",
        "--quiet",
        "--out",
        &d("run"),
    ]);
    // Any image size is accepted and resized as in training.
    let input = d("input.png");
    image::RgbImage::from_pixel(40, 30, image::Rgb([255, 255, 255])).save(&input).unwrap();
    run(&["predict", "--checkpoint", &d("run"), &input, "--grid-level", "1", "--plot", &d("pred.svg")]);
    assert!(std::fs::read_to_string(d("pred.svg")).unwrap().contains("<svg"));
    // `hyperpose eval` of the demo's run on its own data at level 1, with `more` arguments.
    let eval = |more: &[&str]| {
        let (checkpoint, data) = (d("run"), d("run/data"));
        let mut args = vec!["eval", "--checkpoint", &checkpoint, "--data", &data, "--grid-level", "1"];
        args.extend_from_slice(more);
        run(&args)
    };
    eval(&["--plots", &d("evalplots"), "3", "--quiet", "--out", &d("eval.json")]);
    let drawn = std::fs::read_dir(d("evalplots")).unwrap().count();
    assert_eq!(drawn, 3);
    // The demo's recipe trains with turns of up to ±60°, so two turned views sit at ±30°.
    let out = eval(&["--turned-views", "2", "--out", &d("eval-turned.json")]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("averaged over 2 views turned by -30, 30°"), "{text}");
    let out =
        run(&["predict", "--checkpoint", &d("run"), &input, "--grid-level", "1", "--turned-views", "2", "--json"]);
    assert!(String::from_utf8_lossy(&out.stdout).contains("\"turned_views_deg\":[-30.0,30.0]"));
    // --plot with two images is refused before any work.
    let out = Command::new(env!("CARGO_BIN_EXE_hyperpose"))
        .args(["predict", "--checkpoint", &d("run"), &input, &input, "--plot", &d("x.png")])
        .output()
        .unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("exactly one image"));
    let metrics = std::fs::read_to_string(d("run/metrics.jsonl")).unwrap();
    assert!(metrics.contains("eval_log_likelihood"), "the demo's evaluation joins the training log");
    std::fs::remove_dir_all(&dir).unwrap();
}
