//! The renders of the benchmark, cached by their specification, and its output folder.

use anyhow::{bail, Context, Result};
use hyperpose_data::render::synthetic_example;
use hyperpose_data::symsol::{write_tfds, WriteSpec, TEST_INDEX_OFFSET};
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::time::Instant;

use super::{EvalSplit, QualityConfig};
use hyperpose_io::write_atomic;

/// Name of the file that says which renders a data folder holds.
const DATA_SPEC_FILE: &str = "hyperpose-quality-data.json";

/// Renders the training and test splits into `data_dir`, and for a validation run the
/// validation split into `eval_dir`, each in the TFDS layout and each unless its folder
/// already holds exactly these renders.
pub(crate) fn prepare_data(p: &QualityConfig, say: &dyn Fn(String)) -> Result<()> {
    let both = Renders { train_per_shape: p.train_per_shape, train_seed: p.train_seed, eval: EvalSplit::Test };
    render_cached(p, &p.data_dir, both, say)?;
    if let EvalSplit::Validation { .. } = p.eval_split {
        // The evaluated split alone: training reads data_dir's.
        let validation = Renders { train_per_shape: 0, train_seed: p.train_seed, eval: p.eval_split };
        render_cached(p, &p.eval_dir, validation, say)?;
    }
    Ok(())
}

/// What one cache folder holds besides the benchmark's shapes, size and evaluation count.
#[derive(Clone, Copy)]
struct Renders {
    train_per_shape: usize,
    train_seed: u64,
    /// What the folder's `test` split holds: the test or the validation renders.
    eval: EvalSplit,
}

/// Renders `r` into `dir` unless its specification file says it holds them already.
fn render_cached(p: &QualityConfig, dir: &Path, r: Renders, say: &dyn Fn(String)) -> Result<()> {
    let shapes = p.suite.shapes();
    let split = r.eval.name();
    let eval_seed = match r.eval {
        EvalSplit::Test => p.test_seed,
        EvalSplit::Validation { seed } => seed,
    };
    let mut spec = json!({
        "shapes": shapes.iter().map(|s| s.name()).collect::<Vec<_>>(),
        "train_per_shape": r.train_per_shape,
        "test_per_shape": p.test_per_shape,
        "size": p.base.image_size,
        "train_seed": r.train_seed,
        "test_seed": eval_seed,
        "hyperpose_version": env!("CARGO_PKG_VERSION"),
    });
    if let EvalSplit::Validation { .. } = r.eval {
        // Its `test` split is the validation split: say so, so that it never reads as one.
        spec["split"] = json!("validation");
        spec["train_seed"] = Value::Null;
    }
    let marker = dir.join(DATA_SPEC_FILE);
    let tfds = dir.join("symmetric_solids");
    if let Ok(bytes) = std::fs::read(&marker) {
        let old: Value = serde_json::from_slice(&bytes).unwrap_or(Value::Null);
        if old == spec && tfds.is_dir() {
            say(format!("[data] reusing the renders in {}", dir.display()));
            return Ok(());
        }
        bail!("{} holds other renders ({}): remove it or pass another --data-dir", dir.display(), marker.display());
    }
    if tfds.exists() {
        bail!(
            "{} holds a symmetric_solids folder that `bench quality` did not write (no {DATA_SPEC_FILE}): \
             remove it or pass another --data-dir",
            dir.display()
        );
    }
    say(format!(
        "[data] rendering {} training (seed {}) and {} {split} (seed {}) images per shape at {}² into {}",
        r.train_per_shape,
        r.train_seed,
        p.test_per_shape,
        eval_seed,
        p.base.image_size,
        dir.display()
    ));
    let start = Instant::now();
    let write = WriteSpec {
        shapes: shapes.to_vec(),
        train_per_shape: r.train_per_shape,
        test_per_shape: p.test_per_shape,
        size: p.base.image_size as u32,
        seed: r.train_seed,
        progress: false,
    };
    // Test indices start at TEST_INDEX_OFFSET: those examples come from the evaluation seed.
    write_tfds(dir, &write, move |shape, _seed, index, size| {
        let seed = if index >= TEST_INDEX_OFFSET { eval_seed } else { r.train_seed };
        synthetic_example(shape, seed, index, size)
    })
    .with_context(|| format!("rendering the benchmark data into {}", dir.display()))?;
    let mut bytes = serde_json::to_vec_pretty(&spec)?;
    bytes.push(b'\n');
    write_atomic(&marker, &bytes)?;
    say(format!("[data] rendered in {:.0} s", start.elapsed().as_secs_f64()));
    Ok(())
}

/// Refuses to mix a new benchmark into an old one unless `--force`.
pub(crate) fn prepare_out(out: &Path, force: bool, caches: &[&Path]) -> Result<()> {
    let cache = |e: &Path| caches.iter().any(|c| c.starts_with(e));
    if out.exists() {
        let entries: Vec<PathBuf> = std::fs::read_dir(out)
            .with_context(|| format!("cannot read {}", out.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .collect();
        if !entries.is_empty() && !force {
            bail!("{} already exists: pass --force to replace it, or --out another folder", out.display());
        }
        // --force replaces an earlier benchmark, never an unrelated folder given by mistake.
        let ours = ["runs", "plots", "symsol-lite.json", "symsol2-lite.json"].iter().any(|f| out.join(f).exists());
        let only_cache = entries.iter().all(|e| cache(e));
        if !entries.is_empty() && !ours && !only_cache {
            bail!(
                "{} does not look like a `bench quality` output folder (no runs/, plots/ or results JSON): \
                 not removing it; pass another --out",
                out.display()
            );
        }
        // Replace the results but keep a render cache that lives inside the folder.
        for e in entries.iter().filter(|e| !cache(e)) {
            let r = if e.is_dir() { std::fs::remove_dir_all(e) } else { std::fs::remove_file(e) };
            r.with_context(|| format!("cannot remove {}", e.display()))?;
        }
    }
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::quality::QualityRequest;

    #[test]
    fn renders_are_cached_by_their_specification() {
        let dir = std::env::temp_dir().join(format!("hyperpose-quality-data-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let request =
            QualityRequest { smoke: true, quiet: true, data_dir: Some(dir.clone()), ..QualityRequest::default() };
        let mut p = QualityConfig::new(&request).unwrap();
        (p.train_per_shape, p.test_per_shape) = (1, 1);
        let said = std::sync::Mutex::new(Vec::new());
        let say = |m: String| said.lock().unwrap().push(m);
        prepare_data(&p, &say).unwrap();
        let shard = |split: &str| {
            std::fs::read_dir(dir.join("symmetric_solids/1.0.0"))
                .unwrap()
                .filter_map(|e| e.ok())
                .find(|e| e.file_name().to_string_lossy().contains(&format!("-{split}.tfrecord")))
                .map(|e| std::fs::metadata(e.path()).unwrap().modified().unwrap())
        };
        let before = shard("train").expect("a train shard");
        assert!(shard("test").is_some());
        // The same specification reuses the folder untouched.
        prepare_data(&p, &say).unwrap();
        assert_eq!(shard("train"), Some(before));
        assert!(said.lock().unwrap().iter().any(|m| m.contains("reusing")));
        // Another one is refused, naming the folder, and nothing is overwritten.
        p.test_seed = 7;
        let e = prepare_data(&p, &say).unwrap_err().to_string();
        assert!(e.contains("other renders") && e.contains(&dir.display().to_string()), "{e}");
        assert_eq!(shard("train"), Some(before));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn validation_renders_are_their_own_images() {
        let dir = tempfile::tempdir().unwrap();
        let request = QualityRequest {
            smoke: true,
            quiet: true,
            validation: true,
            out: dir.path().join("out"),
            ..QualityRequest::default()
        };
        let mut p = QualityConfig::new(&request).unwrap();
        (p.train_per_shape, p.test_per_shape) = (1, 1);
        prepare_data(&p, &|_| {}).unwrap();
        let read = |d: &Path| {
            let source = hyperpose_data::DataSource::Symsol {
                path: d.to_path_buf(),
                split: hyperpose_data::Split::Test,
                shapes: vec![hyperpose_data::Shape::Cube],
            };
            let ex = hyperpose_data::loader::open_examples(&source).unwrap().next().unwrap().unwrap();
            (ex.image, ex.rotation)
        };
        let (test, validation) = (read(&p.data_dir), read(&p.eval_dir));
        assert_ne!(test.1, validation.1, "the validation split has rotations of its own");
        assert_ne!(test.0, validation.0);
        // The validation folder holds no training images and says what it is.
        let marker: Value = serde_json::from_slice(&std::fs::read(p.eval_dir.join(DATA_SPEC_FILE)).unwrap()).unwrap();
        assert_eq!((marker["split"].as_str(), marker["train_per_shape"].as_u64()), (Some("validation"), Some(0)));
    }

    #[test]
    fn force_replaces_only_a_benchmark_folder_and_keeps_its_cache() {
        let dir = std::env::temp_dir().join(format!("hyperpose-quality-out-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(dir.join("data")).unwrap();
        std::fs::write(dir.join("notes.txt"), "mine").unwrap();
        // Not ours: refused even with --force, nothing removed.
        let e = prepare_out(&dir, true, &[&dir.join("data")]).unwrap_err().to_string();
        assert!(e.contains("does not look like"), "{e}");
        assert!(dir.join("notes.txt").exists());
        // Ours: refused without --force, replaced with it, the render cache kept.
        std::fs::create_dir_all(dir.join("runs/hyper")).unwrap();
        assert!(prepare_out(&dir, false, &[&dir.join("data")]).unwrap_err().to_string().contains("--force"));
        prepare_out(&dir, true, &[&dir.join("data")]).unwrap();
        assert!(!dir.join("runs").exists() && !dir.join("notes.txt").exists());
        assert!(dir.join("data").is_dir());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
