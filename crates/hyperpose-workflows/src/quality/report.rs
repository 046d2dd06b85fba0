//! The record of a benchmark: the machine and date, the JSON sections, the Markdown table
//! and the side-by-side figures.

use anyhow::{Context, Result};
use serde_json::{json, Map, Value};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use super::{EvalSplit, QualityConfig, RunResult, Suite};

/// The machine, for the record: CPU model, cores, load average at the start.
pub(crate) fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string());
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let load = std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|t| t.split_whitespace().next().map(str::to_string))
        .map(|l| format!(", load {l} at start"))
        .unwrap_or_default();
    format!("{cpu}, {cores} cores{load}")
}

/// Now as `YYYY-MM-DDTHH:MM:SSZ`.
pub(crate) fn utc_now() -> String {
    let secs = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    utc_string(secs)
}

/// Unix seconds as `YYYY-MM-DDTHH:MM:SSZ` (proleptic Gregorian, H. Hinnant's algorithm).
pub(crate) fn utc_string(secs: u64) -> String {
    let days = (secs / 86_400) as i64;
    let rem = secs % 86_400;
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!("{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}Z", rem / 3600, rem / 60 % 60, rem % 60)
}

/// `{"log_likelihood", "spread_deg"}` of one shape from an eval.json.
fn shape_metrics(eval: &Value, shape: &str) -> Result<(f64, f64)> {
    let m =
        eval.get("per_class").and_then(|c| c.get(shape)).with_context(|| format!("no `{shape}` in the evaluation"))?;
    let f =
        |k: &str| m.get(k).and_then(Value::as_f64).with_context(|| format!("no {k} for `{shape}` in the evaluation"));
    Ok((f("log_likelihood")?, f("spread_deg")?))
}

/// One head's section of the JSON: per shape, the mean over shapes, and how it trained.
pub(crate) fn section(p: &QualityConfig, runs: &[&RunResult], out: &Path) -> Result<Value> {
    let mut s = Map::new();
    let (mut ll_sum, mut spread_sum, mut n) = (0.0, 0.0, 0usize);
    for r in runs {
        for shape in &r.shapes {
            let (ll, spread) = shape_metrics(&r.eval, shape.name())?;
            let mut entry = json!({ "log_likelihood": ll, "spread_deg": spread });
            if p.suite == Suite::Symsol2 {
                entry["steps"] = json!(r.budget.steps);
                entry["seconds_per_step"] = json!(r.budget.seconds_per_step());
            }
            s.insert(shape.name().to_string(), entry);
            ll_sum += ll;
            spread_sum += spread;
            n += 1;
        }
    }
    // Unweighted over shapes, the paper's "avg." (equal images per shape).
    s.insert(
        "mean".into(),
        json!({ "log_likelihood": ll_sum / n.max(1) as f64, "spread_deg": spread_sum / n.max(1) as f64 }),
    );
    let steps: u64 = runs.iter().map(|r| r.budget.steps).sum();
    let seconds: f64 = runs.iter().map(|r| r.budget.seconds).sum();
    s.insert("steps".into(), json!(steps));
    s.insert("planned_steps".into(), json!(runs.iter().map(|r| r.budget.planned).sum::<u64>()));
    s.insert("scheduled_steps".into(), json!(runs.iter().map(|r| r.budget.scheduled).sum::<u64>()));
    s.insert("stopped_at_budget".into(), json!(runs.iter().any(|r| r.budget.stopped_at_budget)));
    s.insert("seconds_per_step".into(), json!(seconds / steps.max(1) as f64));
    let probes: Vec<f64> = runs.iter().filter_map(|r| r.probe_seconds_per_step).collect();
    if !probes.is_empty() {
        s.insert("probe_seconds_per_step".into(), json!(probes.iter().sum::<f64>() / probes.len() as f64));
    }
    s.insert("minutes".into(), json!(seconds / 60.0 / runs.len().max(1) as f64));
    s.insert("budget_minutes".into(), json!(p.budget_seconds / 60.0));
    if let Some(r) = runs.first() {
        s.insert("head".into(), serde_json::to_value(&r.config.model.head)?);
        s.insert("embedding".into(), serde_json::to_value(&r.config.model.embedding)?);
        // Everything a rerun needs (rates, widths, repeats) even when --config named a file
        // that is gone; SYMSOL II's runs differ only in shape and length from the first.
        s.insert("train_config".into(), serde_json::to_value(&r.config)?);
    }
    let rel = |d: &Path| d.strip_prefix(out).unwrap_or(d).display().to_string();
    s.insert("runs".into(), json!(runs.iter().map(|r| rel(&r.dir)).collect::<Vec<_>>()));
    Ok(Value::Object(s))
}

/// Pastes PNGs side by side (top-aligned, white filler), for the model-against-model figure.
pub(crate) fn side_by_side(parts: &[PathBuf], out: &Path) -> Result<()> {
    let images = parts
        .iter()
        .map(|p| image::open(p).map(|i| i.to_rgb8()).with_context(|| format!("cannot read {}", p.display())))
        .collect::<Result<Vec<_>>>()?;
    // A grey rule between panels tells the models apart.
    const GAP: u32 = 6;
    let w: u32 = images.iter().map(|i| i.width()).sum::<u32>() + GAP * (images.len() as u32).saturating_sub(1);
    let h = images.iter().map(|i| i.height()).max().unwrap_or(1);
    let mut canvas = image::RgbImage::from_pixel(w.max(1), h, image::Rgb([255, 255, 255]));
    let mut x = 0;
    for (k, img) in images.iter().enumerate() {
        if k > 0 {
            for gx in x + GAP / 2 - 1..x + GAP / 2 + 1 {
                for y in 0..h {
                    canvas.put_pixel(gx, y, image::Rgb([160, 160, 160]));
                }
            }
            x += GAP;
        }
        image::imageops::replace(&mut canvas, img, i64::from(x), 0);
        x += img.width();
    }
    canvas.save(out).with_context(|| format!("cannot write {}", out.display()))
}

/// A row of the PyTorch reference of issue 9 (same protocol, 20 minutes, level-4 grid, this
/// machine): per shape in table order (cone, cyl, tet, cube, icosa).
struct ReferenceRow {
    name: &'static str,
    per_shape: [f64; 5],
    mean: f64,
    spread_deg: f64,
    steps: u64,
    seconds_per_step: f64,
}

const PYTORCH_REFERENCE: [ReferenceRow; 2] = [
    ReferenceRow {
        name: "PyTorch HyperPosePDF (20 min)",
        per_shape: [2.64, 1.88, 1.33, 1.49, -2.08],
        mean: 1.05,
        spread_deg: 18.0,
        steps: 3258,
        seconds_per_step: 0.31,
    },
    ReferenceRow {
        name: "PyTorch IPDF (20 min)",
        per_shape: [0.94, -0.40, -0.32, -0.20, -2.31],
        mean: -0.46,
        spread_deg: 41.0,
        steps: 1433,
        seconds_per_step: 0.84,
    },
];

/// The Markdown table (and figure list) of the results.
pub(crate) fn markdown(p: &QualityConfig, results: &Value, plots: &[(String, PathBuf)], out: &Path) -> String {
    let order = p.suite.table_order();
    let mut s = String::new();
    let _ = writeln!(s, "# {} — HyperPosePDF against IPDF at an equal budget\n", p.suite.file_stem());
    if p.smoke {
        let _ = writeln!(s, "**Smoke run** (`--smoke`): a check that the protocol runs, not a result.\n");
    }
    let _ = writeln!(
        s,
        "Machine: {}. Date: {}. Command: `{}`.\n",
        results["machine"].as_str().unwrap_or("?"),
        results["date"].as_str().unwrap_or("?"),
        results["command"].as_str().unwrap_or("?")
    );
    let _ = writeln!(
        s,
        "Log likelihood ↑ per shape (spread ↓ in degrees in the mean column), level-{} grid, {} {} images per shape; budget {:.1} min per model.\n",
        p.grid_level,
        p.test_per_shape,
        match p.eval_split {
            EvalSplit::Test => format!("test (seed {})", p.test_seed),
            EvalSplit::Validation { seed } => format!("**validation** (seed {seed}; not the test split)"),
        },
        p.budget_seconds / 60.0
    );
    let _ = write!(s, "| head |");
    for name in order {
        let _ = write!(s, " {name} |");
    }
    let steps = if p.suite == Suite::Symsol2 { "steps (all models)" } else { "steps" };
    let _ = writeln!(s, " avg LL | avg spread (°) | {steps} | s/step |");
    let _ = writeln!(s, "|---|{}---|---|---|---|", "---|".repeat(order.len()));
    for head in ["hyper", "ipdf"] {
        let Some(sec) = results.get(head) else { continue };
        let _ = write!(s, "| {head} |");
        for name in order {
            let ll = sec[*name]["log_likelihood"].as_f64().unwrap_or(f64::NAN);
            let _ = write!(s, " {ll:.2} |");
        }
        let cut = if sec["stopped_at_budget"].as_bool() == Some(true) { " (stopped at budget)" } else { "" };
        let _ = writeln!(
            s,
            " **{:.2}** | {:.1} | {}{cut} | {:.3} |",
            sec["mean"]["log_likelihood"].as_f64().unwrap_or(f64::NAN),
            sec["mean"]["spread_deg"].as_f64().unwrap_or(f64::NAN),
            sec["steps"].as_u64().unwrap_or(0),
            sec["seconds_per_step"].as_f64().unwrap_or(f64::NAN)
        );
    }
    if p.suite == Suite::Symsol1 {
        for r in &PYTORCH_REFERENCE {
            let _ = write!(s, "| {} |", r.name);
            for v in r.per_shape {
                let _ = write!(s, " {v:.2} |");
            }
            let _ = writeln!(s, " {:.2} | {:.0} | {} | {:.2} |", r.mean, r.spread_deg, r.steps, r.seconds_per_step);
        }
        let _ = writeln!(
            s,
            "\nThe PyTorch rows are issue 9's reference, measured on 2026-12-14 on that day's host (level-4 grid), \
             not beside this run: compare steps and s/step with care."
        );
    }
    let _ = write!(s, "\nSpread (°) ↓ per shape:\n\n| head |");
    for name in order {
        let _ = write!(s, " {name} |");
    }
    let _ = writeln!(s, " avg | minutes trained |\n|---|{}---|---|", "---|".repeat(order.len()));
    for head in ["hyper", "ipdf"] {
        let Some(sec) = results.get(head) else { continue };
        let _ = write!(s, "| {head} |");
        for name in order.iter().chain(["mean"].iter()) {
            let _ = write!(s, " {:.1} |", sec[*name]["spread_deg"].as_f64().unwrap_or(f64::NAN));
        }
        let _ = writeln!(s, " {:.1} |", sec["minutes"].as_f64().unwrap_or(f64::NAN));
    }
    if !plots.is_empty() {
        let heads: Vec<&str> = ["hyper", "ipdf"].into_iter().filter(|h| results.get(*h).is_some()).collect();
        let _ = writeln!(
            s,
            "\n## Distributions\n\nThe same test image of each shape, left to right: {} (level-{} grid).\n",
            heads.join(", "),
            p.plot_level
        );
        for (shape, path) in plots {
            let rel = path.strip_prefix(out).unwrap_or(path).display().to_string();
            let _ = writeln!(s, "### {shape}\n\n![{shape}]({rel})\n");
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn utc_dates_are_civil() {
        assert_eq!(utc_string(0), "1970-01-01T00:00:00Z");
        // 2000-02-29 12:34:56 UTC (a leap day of a century leap year).
        assert_eq!(utc_string(951_827_696), "2000-02-29T12:34:56Z");
        assert_eq!(utc_string(1_797_206_400), "2026-12-14T00:00:00Z");
    }
}
