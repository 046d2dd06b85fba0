//! Reliability of `hyperpose train` as a process: SIGKILL at random moments and resume give
//! the uninterrupted run's files; SIGTERM/SIGINT stop with a checkpoint; a diverging run stops
//! at the last good checkpoint; two processes never share a run folder and a finished run is
//! not overwritten without --force. Every run is a tiny ResNet-18 on 32×32 synthetic renders.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};

/// A run of `iterations` that checkpoints every 2 and logs every 3 iterations, so that
/// checkpoints fall between metrics lines (the mean of a line spans a resume).
fn config(dir: &Path, iterations: u64, extra: &str) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let path = dir.join(format!("config-{iterations}.toml"));
    let text = format!(
        "iterations = {iterations}\nbatch_size = 2\nimage_size = 32\nqueries = 8\nwarmup = 2\nseed = 7\n\
         checkpoint_every = 2\nlog_every = 3\nshapes = [\"cube\"]\nshuffle_buffer = 4\n{extra}\n\
         [model.head]\nkind = \"hyper\"\nhidden = 8\n"
    );
    std::fs::write(&path, text).unwrap();
    path
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("hyperpose-reliability-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn hyperpose() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_hyperpose"));
    c.stdout(Stdio::piped()).stderr(Stdio::piped());
    c
}

fn train_new(cfg: &Path, out: &Path) -> Command {
    let mut c = hyperpose();
    c.args(["train", "--quiet", "--config"]).arg(cfg).arg("--out").arg(out);
    c
}

fn train_resume(dir: &Path) -> Command {
    let mut c = hyperpose();
    c.args(["train", "--quiet", "--resume"]).arg(dir);
    c
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn signal(child: &Child, sig: i32) {
    // SAFETY: kill(2) on the pid of a child this test spawned and has not yet waited for.
    let rc = unsafe { libc::kill(child.id() as i32, sig) };
    assert_eq!(rc, 0, "kill({}, {sig}) failed", child.id());
}

/// metrics.jsonl without the wall-clock field, which no two runs share.
fn metrics_without_time(dir: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap_or_else(|e| panic!("line {l:?}: {e}"));
            v.as_object_mut().unwrap().remove("seconds");
            v
        })
        .collect()
}

fn state_step(dir: &Path) -> u64 {
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("state.json")).unwrap()).unwrap();
    v["step"].as_u64().unwrap()
}

/// Waits until `dir/metrics.jsonl` has at least `lines` lines (the run is under way).
fn wait_for_lines(child: &mut Child, dir: &Path, lines: usize) {
    let start = Instant::now();
    loop {
        let n = std::fs::read_to_string(dir.join("metrics.jsonl")).map(|t| t.lines().count()).unwrap_or(0);
        if n >= lines {
            return;
        }
        if let Some(status) = child.try_wait().unwrap() {
            panic!("training ended ({status}) before writing {lines} metrics lines");
        }
        assert!(start.elapsed() < Duration::from_secs(120), "no progress in {}", dir.display());
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// SIGKILL at seeded random moments (process start, data loading, steps and checkpoint
/// writes alike), each time resuming (or, before the first checkpoint, starting over with
/// --force): the final weights, optimiser moments and metrics log equal an uninterrupted
/// run's, and the two runs of the same seed are bit-identical (determinism on the CPU).
#[test]
fn sigkill_at_random_moments_then_resume_equals_an_uninterrupted_run() {
    let root = scratch("kill");
    let cfg = config(&root, 16, "");
    let (straight, killed) = (root.join("straight"), root.join("killed"));
    let t0 = Instant::now();
    let o = train_new(&cfg, &straight).output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let full = t0.elapsed().as_secs_f64();

    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x6b696c6c);
    let mut kills = 0;
    let mut finished = false;
    for attempt in 0..12 {
        let mut cmd = if killed.join("state.json").exists() {
            train_resume(&killed)
        } else {
            let mut c = train_new(&cfg, &killed);
            if attempt > 0 {
                // Killed before its first checkpoint: the folder holds a run that cannot resume.
                c.arg("--force");
            }
            c
        };
        let mut child = cmd.spawn().unwrap();
        if kills < 5 {
            // Anywhere from start-up to well into the run.
            let wait = Duration::from_secs_f64(rng.random_range(0.05..0.45) * full);
            let deadline = Instant::now() + wait;
            while Instant::now() < deadline && child.try_wait().unwrap().is_none() {
                std::thread::sleep(Duration::from_millis(5));
            }
            if child.try_wait().unwrap().is_none() {
                signal(&child, libc::SIGKILL);
                let status = child.wait().unwrap();
                assert!(!status.success());
                kills += 1;
                if killed.join("state.json").exists() {
                    // Whatever the moment, the folder reads as one complete checkpoint.
                    hyperpose_model::Model::load(&killed).unwrap_or_else(|e| panic!("after kill {kills}: {e}"));
                }
                continue;
            }
        }
        let o = child.wait_with_output().unwrap();
        assert!(o.status.success(), "attempt {attempt}: {}", stderr(&o));
        finished = true;
        break;
    }
    assert!(finished, "the killed run never finished");
    assert!(kills >= 3, "only {kills} kills landed");
    for f in ["weights.safetensors", "optimizer.safetensors", "state.json"] {
        let (a, b) = (std::fs::read(straight.join(f)).unwrap(), std::fs::read(killed.join(f)).unwrap());
        if f == "state.json" {
            // Equal but for the wall-clock seconds.
            let strip = |b: &[u8]| {
                let mut v: serde_json::Value = serde_json::from_slice(b).unwrap();
                v.as_object_mut().unwrap().remove("seconds");
                v
            };
            assert_eq!(strip(&a), strip(&b), "{f}");
        } else {
            assert!(a == b, "{f} differs after {kills} kills and resumes");
        }
    }
    let (ma, mb) = (metrics_without_time(&straight), metrics_without_time(&killed));
    assert_eq!(ma.len(), 16 / 3 + 1, "one line per 3 steps and one at the end");
    assert_eq!(ma, mb, "metrics.jsonl differs after {kills} kills and resumes");
    // No lock or temporary files are left behind.
    for dir in [&straight, &killed] {
        for e in std::fs::read_dir(dir).unwrap() {
            let name = e.unwrap().file_name().to_string_lossy().into_owned();
            assert!(!name.starts_with('.') && name != "train.lock", "{} left {name}", dir.display());
        }
    }
    std::fs::remove_dir_all(root).unwrap();
}

/// SIGTERM, then SIGINT on the resumed run: each stops after the current iteration with a
/// checkpoint at the step reached, says so, and exits with 128 + the signal number.
#[test]
fn sigterm_and_sigint_stop_with_a_checkpoint() {
    let root = scratch("term");
    // Checkpoints only at the end, so the one on disk is the signal's.
    let cfg = config(&root, 400, "");
    let text = std::fs::read_to_string(&cfg).unwrap().replace("checkpoint_every = 2", "checkpoint_every = 0");
    std::fs::write(&cfg, text).unwrap();
    let dir = root.join("run");
    let mut previous = 0;
    for (sig, name) in [(libc::SIGTERM, "SIGTERM"), (libc::SIGINT, "SIGINT")] {
        let mut child = if sig == libc::SIGTERM { train_new(&cfg, &dir) } else { train_resume(&dir) }.spawn().unwrap();
        wait_for_lines(&mut child, &dir, metrics_lines(&dir) + 1);
        signal(&child, sig);
        let o = child.wait_with_output().unwrap();
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(128 + sig), "{name}: {err}");
        let step = state_step(&dir);
        assert!(step > previous && step < 400, "{name}: checkpoint at step {step}");
        assert!(err.contains(&format!("interrupted: stopped at step {step} with a checkpoint")), "{name}: {err}");
        assert!(err.contains("--resume"), "{err}");
        assert!(!dir.join("train.lock").exists(), "{name}: lock left behind");
        previous = step;
    }
    // The checkpoint is complete: the run loads.
    let (model, cfg) = hyperpose_model::Model::load(&dir).unwrap();
    assert_eq!(cfg.iterations, 400);
    assert!(model.params().iter().count() > 10);
    std::fs::remove_dir_all(root).unwrap();
}

fn metrics_lines(dir: &Path) -> usize {
    std::fs::read_to_string(dir.join("metrics.jsonl")).map(|t| t.lines().count()).unwrap_or(0)
}

/// A learning rate so large that the weights overflow: the run stops naming the step, exits
/// non-zero, and leaves the checkpoint of the step before with finite weights.
#[test]
fn a_diverging_run_stops_at_the_last_good_checkpoint() {
    let root = scratch("nan");
    let cfg = config(&root, 30, "lr = 1e30");
    let text = std::fs::read_to_string(&cfg)
        .unwrap()
        .replace("checkpoint_every = 2", "checkpoint_every = 1")
        .replace("warmup = 2", "warmup = 0");
    std::fs::write(&cfg, text).unwrap();
    let dir = root.join("run");
    let o = train_new(&cfg, &dir).output().unwrap();
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    let at = err.split("at step ").nth(1).unwrap_or_else(|| panic!("no step in: {err}"));
    let failed: u64 = at.split(|c: char| !c.is_ascii_digit()).next().unwrap().parse().unwrap();
    assert!(err.contains("NaN") || err.contains("inf"), "{err}");
    assert!(err.contains(&format!("last good checkpoint (step {})", failed - 1)), "{err}");
    assert_eq!(state_step(&dir), failed - 1);
    let (model, _) = hyperpose_model::Model::load(&dir).unwrap();
    for (name, p) in model.params().iter() {
        let v: Vec<f32> = p.var.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        assert!(v.iter().all(|x| x.is_finite()), "{name} is not finite in the kept checkpoint");
    }
    assert!(!dir.join("train.lock").exists());
    std::fs::remove_dir_all(root).unwrap();
}

/// A second process on a folder in use is refused (new run and resume alike) and changes
/// nothing; a finished run is not overwritten without --force, and is with it.
#[test]
fn concurrent_and_repeated_runs_are_refused() {
    let root = scratch("lock");
    let cfg = config(&root, 400, "");
    let dir = root.join("run");
    let mut first = train_new(&cfg, &dir).spawn().unwrap();
    wait_for_lines(&mut first, &dir, 1);
    let run_json = std::fs::read(dir.join("run.json")).unwrap();
    for mut second in [train_new(&cfg, &dir), train_resume(&dir)] {
        let o = second.output().unwrap();
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(1), "{err}");
        assert!(err.contains("in use by another training process") && err.contains(&first.id().to_string()), "{err}");
    }
    assert_eq!(std::fs::read(dir.join("run.json")).unwrap(), run_json, "a refused run wrote run.json");
    signal(&first, libc::SIGTERM);
    assert_eq!(first.wait().unwrap().code(), Some(128 + libc::SIGTERM));

    let weights = std::fs::read(dir.join("weights.safetensors")).unwrap();
    let o = train_new(&cfg, &dir).output().unwrap();
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("already holds a run") && err.contains("--force"), "{err}");
    assert_eq!(std::fs::read(dir.join("weights.safetensors")).unwrap(), weights, "refused run touched weights");
    let short = config(&root, 2, "");
    let o = train_new(&short, &dir).arg("--force").output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(state_step(&dir), 2);
    assert_eq!(metrics_lines(&dir), 1, "the replaced run's metrics are gone");
    // A damaged run.json is reported, not replaced.
    std::fs::write(dir.join("run.json"), "{\"invocations\": [").unwrap();
    let o = train_resume(&dir).args(["--iterations", "3"]).output().unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("run.json") && stderr(&o).contains("not valid JSON"), "{}", stderr(&o));
    assert_eq!(std::fs::read_to_string(dir.join("run.json")).unwrap(), "{\"invocations\": [");
    assert_eq!(state_step(&dir), 2);
    let saved: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("state.json")).unwrap()).unwrap();
    assert_eq!(saved["config"]["iterations"], 2, "the refused resume changed the saved config");
    // Extending the finished run once run.json is sound again.
    std::fs::remove_file(dir.join("run.json")).unwrap();
    let o = train_resume(&dir).args(["--iterations", "3"]).output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(state_step(&dir), 3);
    assert!(std::fs::read_to_string(dir.join("config.toml")).unwrap().contains("iterations = 3"));
    std::fs::remove_dir_all(root).unwrap();
}

/// Bad flag values, configuration files and run folders: a non-zero exit with a message
/// naming the value or file, and no run folder created or changed.
#[test]
fn bad_flags_and_files_fail_before_writing_anything() {
    let root = scratch("flags");
    let out = root.join("never");
    let broken = root.join("broken.toml");
    std::fs::write(&broken, "iterations = \"many\"\n").unwrap();
    let typo = root.join("typo.toml");
    std::fs::write(&typo, "iteratons = 5\n").unwrap();
    let cases: Vec<(Vec<String>, &str)> = vec![
        (vec!["--iterations".into(), "0".into()], "iterations"),
        (vec!["--lr".into(), "nan".into()], "lr"),
        (vec!["--lr=-1".into()], "lr"),
        (vec!["--image-size".into(), "8".into()], "image_size"),
        (vec!["--backbone".into(), "resnet7".into()], "resnet7"),
        (vec!["--head".into(), "mlp".into()], "mlp"),
        (vec!["--device".into(), "tpu".into()], "tpu"),
        (vec!["--data-format".into(), "coco".into()], "coco"),
        (vec!["--batch-size".into(), "two".into()], "two"),
        (vec!["--in-plane-rotation".into(), "spin".into()], "--in-plane-rotation spin"),
        (vec!["--in-plane-rotation".into(), "uniform:400".into()], "uniform:400"),
        (vec!["--config".into(), root.join("missing.toml").display().to_string()], "missing.toml"),
        (vec!["--config".into(), broken.display().to_string()], "broken.toml"),
        (vec!["--config".into(), typo.display().to_string()], "iteratons"),
        (vec!["--data".into(), root.join("no-such-dataset").display().to_string()], "no-such-dataset"),
    ];
    for (args, says) in cases {
        let o = hyperpose().args(["train", "--quiet", "--out"]).arg(&out).args(&args).output().unwrap();
        let err = stderr(&o);
        assert!(!o.status.success() && o.status.code().is_some(), "{args:?}: {err}");
        assert!(err.contains(says) && !err.contains("panicked"), "{args:?}: {err}");
        // The folder may exist (it is locked first) but holds nothing.
        let left: Vec<_> =
            std::fs::read_dir(&out).map(|d| d.flatten().map(|e| e.file_name()).collect()).unwrap_or_default();
        assert!(left.is_empty(), "{args:?} left {left:?}");
        let _ = std::fs::remove_dir_all(&out);
    }
    // Resuming what is not a run.
    let o = hyperpose().args(["train", "--resume"]).arg(root.join("nowhere")).output().unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("state.json") && !root.join("nowhere").exists(), "{}", stderr(&o));
    let junk = root.join("junk");
    std::fs::create_dir_all(&junk).unwrap();
    std::fs::write(junk.join("state.json"), "{ not json").unwrap();
    let o = hyperpose().args(["train", "--resume"]).arg(&junk).output().unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("state.json"), "{}", stderr(&o));
    assert_eq!(std::fs::read_dir(&junk).unwrap().count(), 1, "a failed resume wrote into the folder");
    std::fs::remove_dir_all(root).unwrap();
}

/// `--in-plane-rotation` reaches the saved config, which a resume then uses.
#[test]
fn in_plane_rotation_flag_is_saved_with_the_run() {
    let root = scratch("in-plane");
    let out = root.join("run");
    let o = train_new(&config(&root, 2, ""), &out).args(["--in-plane-rotation", "uniform:30"]).output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let saved = std::fs::read_to_string(out.join("config.toml")).unwrap();
    assert!(saved.contains("in_plane_rotation = \"uniform:30\""), "{saved}");
    let o = train_resume(&out).args(["--iterations", "4"]).output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(state_step(&out), 4);
    assert!(std::fs::read_to_string(out.join("config.toml")).unwrap().contains("uniform:30"));
    std::fs::remove_dir_all(root).unwrap();
}

/// `--mirror` reaches the saved config, and a bad mode is refused with the accepted ones.
#[test]
fn mirror_flag_is_saved_with_the_run_and_checked() {
    let root = scratch("mirror");
    let out = root.join("run");
    let o = train_new(&config(&root, 2, ""), &out).args(["--mirror", "light"]).output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let saved = std::fs::read_to_string(out.join("config.toml")).unwrap();
    assert!(saved.contains("mirror = \"light\""), "{saved}");
    let o = train_new(&config(&root, 2, ""), &root.join("bad")).args(["--mirror", "flip"]).output().unwrap();
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(e.contains("--mirror flip") && e.contains("line:DEGREES"), "{e}");
    std::fs::remove_dir_all(root).unwrap();
}

/// `train --profile` times the parts of each iteration and prints one JSON line per region:
/// the whole step, its phases and the fused ops inside, with call counts per iteration.
#[test]
fn train_profile_prints_the_regions_of_each_step() {
    let root = scratch("profile");
    let cfg = config(&root, 3, "");
    let o = train_new(&cfg, &root.join("run")).arg("--profile").output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let lines: Vec<serde_json::Value> =
        stderr(&o).lines().filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok()).collect();
    let region = |name: &str| {
        lines.iter().find(|v| v["region"] == name).unwrap_or_else(|| panic!("no region {name} in {lines:?}"))
    };
    for name in ["run.step", "step.forward", "step.backward", "step.adam", "run.checkpoint", "conv.fwd"] {
        let r = region(name);
        assert!(r["seconds"].as_f64().unwrap() > 0.0, "{name}: {r}");
    }
    assert_eq!(region("run.step")["calls"], 3);
    // Nested regions take no more time than the step that holds them.
    let step = region("run.step")["seconds"].as_f64().unwrap();
    assert!(region("step.backward")["seconds"].as_f64().unwrap() <= step);
    let _ = std::fs::remove_dir_all(&root);
}

/// Subnormal floats are flushed to zero unless `HYPERPOSE_SUBNORMALS=keep`; `run.json` says
/// which, and a value that is neither is refused before anything is written.
#[test]
fn subnormals_are_flushed_unless_kept_and_run_json_says_so() {
    let root = scratch("subnormals");
    let cfg = config(&root, 2, "");
    let flushed = |out: &str| {
        let info: serde_json::Value =
            serde_json::from_slice(&std::fs::read(root.join(out).join("run.json")).unwrap()).unwrap();
        info["invocations"][0]["subnormals_flushed"].as_bool().unwrap()
    };
    let o = train_new(&cfg, &root.join("default")).output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let o = train_new(&cfg, &root.join("keep")).env("HYPERPOSE_SUBNORMALS", "keep").output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(!flushed("keep"), "keep computes IEEE subnormals");
    if cfg!(any(target_arch = "x86_64", target_arch = "aarch64")) {
        assert!(flushed("default"), "the default flushes");
    }
    let o = train_new(&cfg, &root.join("bad")).env("HYPERPOSE_SUBNORMALS", "kep").output().unwrap();
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(e.contains("HYPERPOSE_SUBNORMALS=kep") && e.contains("keep or flush"), "{e}");
    assert!(!root.join("bad").exists(), "nothing written for a refused value");
    std::fs::remove_dir_all(root).unwrap();
}
