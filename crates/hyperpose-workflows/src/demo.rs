//! `hyperpose demo`: the first run on a fresh machine. Renders a held-out SYMSOL I
//! test set, trains the tuned CPU recipe (`configs/symsol1-lite-cpu.toml`) for a time budget on synthetic
//! renders, evaluates log likelihood and spread per shape, draws distribution plots
//! and training curves, and writes a Markdown report — all into one folder.

use anyhow::{bail, Context, Result};
use hyperpose_data::Shape;
use hyperpose_model::TrainConfig;
use hyperpose_train::budget::{plan, train_within};
use hyperpose_train::train::TrainOptions;
use so3_grid::HopfGrid;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::common::check_grid_level;
use hyperpose_io::write_atomic;

/// The demo's settings ([`DemoConfig::new`] gives `hyperpose demo`'s defaults).
///
/// Everything lands in `out`: the checkpoint (config.toml, weights.safetensors,
/// state.json, optimizer.safetensors), metrics.jsonl (training log), metrics.json
/// (evaluation), curves.png, plots/*.png and report.md, which links them all.
#[derive(Debug, Clone)]
pub struct DemoConfig {
    /// Training budget in minutes of wall-clock time; the learning-rate schedule is
    /// planned to end there (the number of iterations comes from a timed step).
    pub minutes: f64,
    /// Train exactly this many iterations instead of planning them from `minutes`.
    pub iterations: Option<u64>,
    /// Output folder.
    pub out: PathBuf,
    /// A training configuration (TOML) instead of the tuned CPU recipe
    /// (`configs/symsol1-lite-cpu.toml`, built in); its shapes, data and schedule length are
    /// the demo's.
    pub config: Option<PathBuf>,
    /// Held-out test renders per shape (from a seed the training never uses).
    pub test_per_shape: usize,
    /// Grid level of the evaluation (4: 294 912 rotations; 5 is the papers' 2.36 M grid).
    pub grid_level: u32,
    /// Image side in pixels, for training and test renders.
    pub image_size: usize,
    /// Random seed of the training run.
    pub seed: u64,
    /// Replace an existing demo folder.
    pub force: bool,
    /// Print only the final summary.
    pub quiet: bool,
}

impl DemoConfig {
    /// `hyperpose demo --out OUT`'s defaults: 10 minutes, 20 test renders per shape, level 4,
    /// 64², seed 0.
    pub fn new(out: impl Into<PathBuf>) -> DemoConfig {
        DemoConfig {
            minutes: 10.0,
            iterations: None,
            out: out.into(),
            config: None,
            test_per_shape: 20,
            grid_level: 4,
            image_size: 64,
            seed: 0,
            force: false,
            quiet: false,
        }
    }
}

/// What [`run_demo`] wrote and measured.
#[derive(Debug, Clone)]
pub struct DemoOutcome {
    /// Wall-clock minutes of the whole demo.
    pub minutes: f64,
    /// The Markdown report.
    pub report: PathBuf,
    /// The evaluation JSON.
    pub metrics_json: PathBuf,
    /// The held-out test renders.
    pub data: PathBuf,
    /// The evaluation's mean row (`log_likelihood`, `spread_deg`, …).
    pub mean: Option<serde_json::Value>,
}

/// The tuned CPU recipe of the SYMSOL I-lite benchmark, built in so that the demo shows the
/// best the budget allows on any machine and from any working directory.
pub const TUNED_CONFIG: &str = include_str!("../../../configs/symsol1-lite-cpu.toml");

/// Where [`TUNED_CONFIG`] lives in the repository, for messages and the report.
pub const TUNED_CONFIG_PATH: &str = "configs/symsol1-lite-cpu.toml";

/// The tuned recipe's 30-minute runs on the test split (seed, `hyperpose eval`'s JSON of the run,
/// as docs/results.md's table quotes them, experiments #107, #104 and #105): the demo's report
/// reads what 30 minutes reach from these files, not from a copy of their figures.
const TUNED_30_MIN_RUNS: [(u64, &str); 3] = [
    (0, include_str!("../../../docs/results/exp-w16-lr5e-4-test-l4-30min-s0-run3.json")),
    (1, include_str!("../../../docs/results/exp-w16-lr5e-4-test-l4-30min-s1.json")),
    (2, include_str!("../../../docs/results/exp-w16-lr5e-4-test-l4-30min-s2.json")),
];

/// The host those runs were measured on.
const TUNED_30_MIN_HOST: &str = "2 cores with AVX2";

/// Today's recipe (the config as committed) in 30 minutes on the same host, the test split (seed,
/// `hyperpose eval`'s JSON of the run, experiments #137, #138 and #139).
const TODAY_30_MIN_RUNS: [(u64, &str); 3] = [
    (0, include_str!("../../../docs/results/symsol1-lite-30min-avx2-test-l4-s0-2026-12-25.json")),
    (1, include_str!("../../../docs/results/symsol1-lite-30min-avx2-test-l4-s1-2026-12-25.json")),
    (2, include_str!("../../../docs/results/symsol1-lite-30min-avx2-test-l4-s2-2026-12-25.json")),
];

/// The mean log likelihood of a `hyperpose eval` JSON, two decimals ("?" if it has none).
fn mean_of(json: &str) -> String {
    serde_json::from_str::<serde_json::Value>(json)
        .ok()
        .and_then(|v| v["mean"]["log_likelihood"].as_f64())
        .map_or("?".into(), |m| format!("{m:.2}"))
}

/// What a recipe's 30-minute runs reach, read from their JSON: "4.90, 5.28 and 5.25 on seeds 0, 1
/// and 2".
fn thirty_minute_figures(runs: &[(u64, &str)]) -> String {
    let figures: Vec<String> = runs.iter().map(|(_, json)| mean_of(json)).collect();
    let seeds: Vec<String> = runs.iter().map(|(seed, _)| seed.to_string()).collect();
    let list = |items: &[String]| match items {
        [] => String::new(),
        [one] => one.clone(),
        [rest @ .., last] => format!("{} and {last}", rest.join(", ")),
    };
    let noun = if runs.len() == 1 { "seed" } else { "seeds" };
    format!("{} on {noun} {}", list(&figures), list(&seeds))
}

/// The demo's training configuration: the tuned recipe or `path`, for SYMSOL I rendered on
/// the fly at `size`² from `seed`.
fn demo_config(path: Option<&Path>, size: usize, seed: u64) -> Result<TrainConfig> {
    let mut cfg = match path {
        Some(p) => TrainConfig::from_file(p).with_context(|| format!("reading --config {}", p.display()))?,
        None => TrainConfig::from_toml(TUNED_CONFIG, Path::new(TUNED_CONFIG_PATH))?,
    };
    cfg.image_size = size;
    cfg.seed = seed;
    cfg.data = None;
    cfg.data_format = hyperpose_model::DataFormat::Symsol;
    cfg.shapes = Shape::SYMSOL1.iter().map(|s| s.name().to_string()).collect();
    cfg.validate(path.unwrap_or(Path::new(TUNED_CONFIG_PATH)))?;
    Ok(cfg)
}

/// The test renders' seed: far from any training seed, so no test image is trained on.
const TEST_SEED: u64 = 0x7E57_5EED;

/// Renders a held-out test set, trains within the budget, evaluates, draws and writes the
/// report, all into `args.out`.
pub fn run_demo(args: &DemoConfig) -> Result<DemoOutcome> {
    if !(args.minutes.is_finite() && args.minutes > 0.0) {
        bail!("--minutes must be a positive number, got {}", args.minutes);
    }
    if args.test_per_shape == 0 {
        bail!("--test-per-shape must be at least 1");
    }
    check_grid_level(args.grid_level)?;
    prepare_out(&args.out, args.force)?;
    let started = Instant::now();
    let say = |msg: String| {
        if !args.quiet {
            eprintln!("{msg}");
        }
    };

    // 1. The held-out test set, in the TFDS layout every command reads.
    let data = args.out.join("data");
    say(format!("[1/5] rendering {} test images per SYMSOL I shape into {}", args.test_per_shape, data.display()));
    crate::render::render(&crate::render::RenderRequest {
        shapes: "symsol1".into(),
        train: 0,
        test: args.test_per_shape,
        size: args.image_size as u32,
        seed: TEST_SEED,
        ..crate::render::RenderRequest::new(&data)
    })
    .context("rendering the demo's test set")?;

    // 2. Plan the run to fit the budget, then train.
    let mut cfg = demo_config(args.config.as_deref(), args.image_size, args.seed)?;
    let config_name = args.config.as_ref().map_or(TUNED_CONFIG_PATH.to_string(), |p| p.display().to_string());
    let (iterations, planned_step) = match args.iterations {
        Some(n) if n > 0 => (n, None),
        Some(_) => bail!("--iterations must be at least 1"),
        None => {
            say("[2/5] timing a training step to plan the schedule".into());
            let p = plan(&cfg, args.minutes * 60.0, 3).context("timing a training step")?;
            (p.iterations, Some(p.seconds_per_step))
        }
    };
    cfg.iterations = iterations;
    cfg.checkpoint_every = (iterations / 4).max(1);
    cfg.log_every = (iterations / 200).clamp(1, 10);
    // Held-out evaluations along the way put the log likelihood on the curves; at the
    // checkpoints, where the budget is checked anyway (each chunk ends with one).
    cfg.eval_every = cfg.checkpoint_every;
    say(format!(
        "[2/5] training {iterations} iterations{} ({config_name}: {}, {}², batch {}, {} queries, {:?})",
        planned_step
            .map(|s| format!(" at {s:.2} s/step ≈ {:.1} min", s * iterations as f64 / 60.0))
            .unwrap_or_default(),
        backbone_name(&cfg),
        cfg.image_size,
        cfg.batch_size,
        cfg.queries,
        cfg.model.head
    ));
    crate::train::record_invocation(&args.out)?;
    // A planned run also stops at the budget if the machine is slower than the probe said.
    let budget = planned_step.map(|_| args.minutes * 60.0);
    let summary = train_within(
        cfg.clone(),
        &args.out,
        budget,
        planned_step.map(|_| u64::MAX),
        &TrainOptions { progress: !args.quiet, ..TrainOptions::default() },
    )
    .with_context(|| format!("training into {}", args.out.display()))?;
    if summary.stopped_at_budget {
        say(format!(
            "[2/5] the budget ran out after {} of {} scheduled iterations (the machine was slower than the probe)",
            summary.steps, summary.scheduled
        ));
    }
    let final_loss = summary.losses.iter().rev().take(20).sum::<f64>() / summary.losses.len().clamp(1, 20) as f64;

    // 3. Evaluate on the held-out renders.
    let metrics_json = args.out.join("metrics.json");
    say(format!("[3/5] evaluating on the level-{} grid", args.grid_level));
    let metrics = crate::eval::evaluate(&crate::eval::EvalRequest {
        data: Some(data.clone()),
        grid_level: args.grid_level,
        shapes: Some("symsol1".into()),
        quiet: true,
        ..crate::eval::EvalRequest::new(&args.out, &metrics_json)
    })
    .context("evaluating the demo run")?
    .json;

    // 4. Pictures: one distribution per shape, and the training curves.
    say("[4/5] drawing distributions and training curves".into());
    let plots =
        crate::plot::draw_distributions(&args.out, &data, args.grid_level, &Shape::SYMSOL1, &args.out.join("plots"))?;
    crate::plot::plot_curves(&args.out, Some(&args.out.join("curves.png")), 100.0)
        .context("drawing the training curves")?;

    // 5. The report.
    let report = args.out.join("report.md");
    let text = report_markdown(&ReportInputs {
        iterations: summary.steps,
        train_seconds: summary.seconds,
        final_loss,
        cfg: &cfg,
        config: &config_name,
        tuned: args.config.is_none(),
        grid_level: args.grid_level,
        test_per_shape: args.test_per_shape,
        metrics: &metrics,
        plots: &plots,
    });
    write_atomic(&report, text.as_bytes())?;
    say("[5/5] report written".into());

    Ok(DemoOutcome {
        minutes: started.elapsed().as_secs_f64() / 60.0,
        report,
        metrics_json,
        data,
        mean: metrics.get("mean").cloned(),
    })
}

/// Refuses to mix a new demo into an old one unless `--force`.
fn prepare_out(out: &Path, force: bool) -> Result<()> {
    if out.exists() {
        let nonempty = std::fs::read_dir(out).map(|mut d| d.next().is_some()).unwrap_or(true);
        if nonempty && !force {
            bail!("{} already exists: pass --force to replace it, or --out another folder", out.display());
        }
        if nonempty {
            std::fs::remove_dir_all(out).with_context(|| format!("cannot remove {}", out.display()))?;
        }
    }
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))
}

struct ReportInputs<'a> {
    iterations: u64,
    train_seconds: f64,
    final_loss: f64,
    cfg: &'a TrainConfig,
    /// The configuration's name.
    config: &'a str,
    /// It is the built-in tuned recipe.
    tuned: bool,
    grid_level: u32,
    test_per_shape: usize,
    metrics: &'a serde_json::Value,
    plots: &'a [crate::plot::PlotFile],
}

/// "ResNet-18" or "ResNet-18 at width 32".
fn backbone_name(cfg: &TrainConfig) -> String {
    let depth = format!("{:?}", cfg.model.backbone).to_lowercase().replace("resnet", "ResNet-");
    if cfg.model.backbone_width == hyperpose_model::resnet::TORCHVISION_WIDTH {
        depth
    } else {
        format!("{depth} at width {}", cfg.model.backbone_width)
    }
}

/// The Markdown report; every path is relative to the report, so the folder can move.
fn report_markdown(r: &ReportInputs) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "# HyperPose demo\n");
    let _ = writeln!(
        s,
        "{} on {} from scratch ([config.toml](config.toml), from `{}`), trained {} iterations ({:.1} min, {:.2} \
         s/step) on synthetic SYMSOL I renders at {}×{}, batch {}, {} queries; final training loss {:.3} (uniform: \
         ln {} = {:.2}).\n",
        match r.cfg.model.head {
            hyperpose_model::HeadConfig::Hyper { hidden } => format!("HyperPosePDF head (a generated MLP of {hidden})"),
            hyperpose_model::HeadConfig::Ipdf { width, layers } => format!("Implicit-PDF head ({layers} × {width})"),
        },
        backbone_name(r.cfg),
        r.config,
        r.iterations,
        r.train_seconds / 60.0,
        r.train_seconds / r.iterations.max(1) as f64,
        r.cfg.image_size,
        r.cfg.image_size,
        r.cfg.batch_size,
        r.cfg.queries,
        r.final_loss,
        r.cfg.queries,
        (r.cfg.queries as f64).ln()
    );
    let _ = writeln!(
        s,
        "Evaluated on {} held-out renders per shape ([data/](data/)) on the level-{} grid ({} rotations), density \
         at the annotated rotations themselves. Full numbers: [metrics.json](metrics.json).\n",
        r.test_per_shape,
        r.grid_level,
        HopfGrid::size_of_level(r.grid_level)
    );
    let _ = writeln!(s, "| | log likelihood ↑ | spread (°) ↓ | Acc@15 | Acc@30 | median (°) | images |");
    let _ = writeln!(s, "|---|---|---|---|---|---|---|");
    let row = |s: &mut String, name: &str, m: &serde_json::Value| {
        let f = |k: &str| m.get(k).and_then(|v| v.as_f64()).map_or("–".to_string(), |v| format!("{v:.2}"));
        let _ = writeln!(
            s,
            "| {name} | {} | {} | {} | {} | {} | {} |",
            f("log_likelihood"),
            f("spread_deg"),
            f("acc15"),
            f("acc30"),
            f("median_deg"),
            m.get("count").and_then(|v| v.as_u64()).map_or("–".into(), |c| c.to_string())
        );
    };
    if let Some(per) = r.metrics.get("per_class").and_then(|v| v.as_object()) {
        for shape in Shape::SYMSOL1 {
            if let Some(m) = per.get(shape.name()) {
                row(&mut s, shape.name(), m);
            }
        }
    }
    if let Some(m) = r.metrics.get("mean") {
        row(&mut s, "**mean**", m);
    }
    if r.tuned {
        let _ = writeln!(
            s,
            "\nThis is the tuned CPU recipe of the SYMSOL I-lite benchmark; 30 minutes of it on 4000 pre-rendered \
             images per shape (`hyperpose bench quality --heads hyper --config {TUNED_CONFIG_PATH} --minutes 30`) \
             reach an average of {} ({TUNED_30_MIN_HOST}; the paper's full-scale figure is 5.78), and reached {} \
             with the backbone at its former 5e-4 and the five shapes drawn equally often; scoring each \
             image's density averaged over 8 turned views (`hyperpose eval --turned-views 8`, not the papers' \
             one-view protocol) adds about 0.45 more (docs/results.md).",
            thirty_minute_figures(&TODAY_30_MIN_RUNS),
            thirty_minute_figures(&TUNED_30_MIN_RUNS)
        );
    }
    let _ = writeln!(
        s,
        "\nFor scale: a uniform density scores −2.29; Implicit-PDF's published full-scale SYMSOL I average is 4.10 \
         and HyperPosePDF's 5.78 (ResNet-50, 224², 200k iterations on a GPU).\n"
    );
    let _ = writeln!(s, "## Distributions\n");
    let _ = writeln!(
        s,
        "Mollweide/Hopf plots as in Implicit-PDF and Figure 2 of the paper: dots are grid rotations (area ∝ \
         probability, colour = tilt), rings the annotated equivalent rotations.\n"
    );
    for p in r.plots {
        let name = p.path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let _ = writeln!(s, "### {}\n\n![{}](plots/{name})\n", p.shape, p.shape);
    }
    let _ = writeln!(s, "## Training\n\n![training curves](curves.png)\n");
    let _ = writeln!(s, "Log: [metrics.jsonl](metrics.jsonl). Configuration: [config.toml](config.toml).\n");
    let _ = writeln!(s, "## Files\n");
    for (f, what) in [
        ("config.toml", "the effective training configuration"),
        ("run.json", "HyperPose version and the command line that made this folder"),
        ("weights.safetensors", "model weights"),
        ("state.json", "step, RNG and schedule state (resume with `hyperpose train --resume`)"),
        ("optimizer.safetensors", "Adam moments"),
        ("metrics.jsonl", "training log"),
        ("metrics.json", "evaluation"),
        ("curves.png", "training curves"),
        ("data/", "the held-out test renders (TFDS layout)"),
        ("plots/", "distribution plots"),
    ] {
        let _ = writeln!(s, "- [{f}]({f}) — {what}");
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_thirty_minute_line_comes_from_the_runs_files() {
        // docs/results.md quotes these three figures; the report reads them from the runs' JSON.
        assert_eq!(thirty_minute_figures(&TUNED_30_MIN_RUNS), "4.90, 5.28 and 5.25 on seeds 0, 1 and 2");
        assert_eq!(thirty_minute_figures(&TODAY_30_MIN_RUNS), "5.74, 5.47 and 5.97 on seeds 0, 1 and 2");
        assert_eq!(thirty_minute_figures(&TODAY_30_MIN_RUNS[..1]), "5.74 on seed 0");
        assert_eq!(thirty_minute_figures(&[(3, "{}")]), "? on seed 3");
        for (seed, json) in TUNED_30_MIN_RUNS.into_iter().chain(TODAY_30_MIN_RUNS) {
            let v: serde_json::Value = serde_json::from_str(json).unwrap();
            assert_eq!((v["split"].as_str(), v["grid_level"].as_u64()), (Some("test"), Some(4)), "seed {seed}");
        }
    }

    #[test]
    fn refuses_to_overwrite_without_force() {
        let dir = std::env::temp_dir().join(format!("hyperpose-demo-out-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("report.md"), "old").unwrap();
        let err = prepare_out(&dir, false).unwrap_err().to_string();
        assert!(err.contains("--force"), "{err}");
        assert!(dir.join("report.md").exists());
        prepare_out(&dir, true).unwrap();
        assert!(!dir.join("report.md").exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
