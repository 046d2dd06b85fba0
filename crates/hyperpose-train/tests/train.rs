//! Training: the loss goes down on rendered cubes, and a resumed run equals an uninterrupted one.

use std::path::PathBuf;

use hyperpose_data::{DataSource, Loader, LoaderConfig, Shape};
use hyperpose_model::checkpoint::{CheckpointState, WEIGHTS_FILE};
use hyperpose_model::{BackboneKind, HeadConfig, Model, ModelConfig, TrainConfig};
use hyperpose_train::train::{resume, train, TrainOptions, Trainer};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("hyperpose-train-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn tiny(iterations: u64) -> TrainConfig {
    TrainConfig {
        model: ModelConfig {
            backbone: BackboneKind::Resnet18,
            head: HeadConfig::Hyper { hidden: 64 },
            ..ModelConfig::default()
        },
        iterations,
        batch_size: 4,
        image_size: 32,
        queries: 64,
        lr: 1e-4,
        warmup: 2,
        seed: 3,
        checkpoint_every: 0,
        log_every: 1,
        shapes: vec!["cube".into()],
        ..TrainConfig::default()
    }
}

#[test]
fn train_writes_a_complete_loadable_run_folder() {
    let dir = tmp("lower");
    let s = train(tiny(12), &dir, &TrainOptions::default()).unwrap();
    assert_eq!(s.losses.len(), 12);
    assert!(s.losses.iter().all(|l| l.is_finite()));
    // The run folder is complete and loadable.
    let metrics = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap();
    assert_eq!(metrics.lines().count(), 12);
    let (model, cfg) = Model::load(&dir).unwrap();
    assert_eq!(cfg, tiny(12));
    assert_eq!(model.config(), &tiny(12).model);
    std::fs::remove_dir_all(dir).unwrap();
}

/// The first batch of 32² cube renders (seed 1).
fn cube_batch(batch_size: usize) -> hyperpose_data::Batch {
    Loader::new(
        DataSource::Synthetic { shapes: vec![Shape::Cube], seed: 1 },
        LoaderConfig {
            batch_size,
            image_size: 32,
            seed: 1,
            shuffle_buffer: 0,
            workers: 1,
            start_batch: 0,
            label_repeats: Vec::new(),
            in_plane_rotation: Default::default(),
            mirror: Default::default(),
        },
    )
    .unwrap()
    .next()
    .unwrap()
    .unwrap()
}

/// A parameter's values, flattened.
fn weights(t: &Trainer, name: &str) -> Vec<f32> {
    t.model().params().get(name).unwrap().var.as_tensor().flatten_all().unwrap().to_vec1().unwrap()
}

/// A few dozen iterations cannot learn poses of fresh renders, but they must fit a fixed batch
/// of rendered cubes: the loss of the repeated batch falls far below the uniform ln 64.
#[test]
fn repeated_batch_of_rendered_cubes_is_learned() {
    fits_the_repeated_batch(tiny(1000));
}

/// With the features standardised (`model.feature_norm`) the head starts as near the
/// uniform loss and still fits the batch; the run folder keeps the running statistics.
#[test]
fn feature_norm_fits_the_repeated_batch_and_its_statistics_are_saved() {
    let mut cfg = tiny(1000);
    cfg.model.feature_norm = true;
    fits_the_repeated_batch(cfg);
    let dir = tmp("feature-norm");
    let mut cfg = tiny(3);
    cfg.model.feature_norm = true;
    train(cfg, &dir, &TrainOptions::default()).unwrap();
    let (model, _) = Model::load(&dir).unwrap();
    let name = format!("{}.running_mean", hyperpose_model::FEATURE_NORM);
    let rm: Vec<f32> = model.params().get(&name).unwrap().var.as_tensor().to_vec1().unwrap();
    assert!(rm.iter().any(|&m| m != 0.0), "three training steps left the running mean at 0");
    std::fs::remove_dir_all(dir).unwrap();
}

fn fits_the_repeated_batch(cfg: TrainConfig) {
    let batch = cube_batch(4);
    let mut t = Trainer::new(cfg).unwrap();
    let losses: Vec<f64> = (0..12).map(|_| t.train_step(&batch).unwrap()).collect();
    let uniform = 64f64.ln();
    assert!((losses[0] - uniform).abs() < 1.5, "initial loss {} vs uniform {uniform}", losses[0]);
    let last = losses[8..].iter().sum::<f64>() / 4.0;
    assert!(last < 0.5 * losses[0], "loss {:.3} → {last:.3}: {losses:?}", losses[0]);
}

#[test]
fn resume_equals_uninterrupted_run() {
    let mut cfg = tiny(6);
    cfg.batch_size = 2;
    cfg.queries = 16;
    cfg.checkpoint_every = 2;
    resume_equals_uninterrupted(cfg, "random");
}

/// Klein-group queries (`query_mode = "klein"`, the fused path that computes the first layer
/// once per group) through the trainer: the repeated batch is fitted, and a resumed run equals
/// the uninterrupted one.
#[test]
fn klein_queries_fit_the_repeated_batch_and_resume_exactly() {
    let mut cfg = tiny(1000);
    cfg.query_mode = hyperpose_model::QueryMode::Klein;
    fits_the_repeated_batch(cfg.clone());
    cfg.iterations = 6;
    cfg.batch_size = 2;
    cfg.queries = 16;
    cfg.checkpoint_every = 2;
    resume_equals_uninterrupted(cfg, "klein");
}

fn resume_equals_uninterrupted(cfg: TrainConfig, name: &str) {
    let (a, b) = (tmp(&format!("straight-{name}")), tmp(&format!("resumed-{name}")));
    let full = train(cfg.clone(), &a, &TrainOptions::default()).unwrap();
    let part = train(cfg.clone(), &b, &TrainOptions { stop_after: Some(3), ..TrainOptions::default() }).unwrap();
    assert_eq!(part.step, 3);
    assert_eq!(CheckpointState::read(&b).unwrap().step, 3);
    // A second `train` into the same folder refuses instead of overwriting.
    assert!(train(cfg.clone(), &b, &TrainOptions::default()).unwrap_err().to_string().contains("--resume"));
    let rest = resume(&b, &TrainOptions::default()).unwrap();
    assert_eq!(rest.step, 6);
    let joined: Vec<f64> = part.losses.iter().chain(&rest.losses).copied().collect();
    assert_eq!(joined, full.losses);
    let wa = std::fs::read(a.join(WEIGHTS_FILE)).unwrap();
    let wb = std::fs::read(b.join(WEIGHTS_FILE)).unwrap();
    assert!(wa == wb, "weights after resume differ from the uninterrupted run");
    let lines = std::fs::read_to_string(b.join("metrics.jsonl")).unwrap().lines().count();
    assert_eq!(lines, 6);
    std::fs::remove_dir_all(a).unwrap();
    std::fs::remove_dir_all(b).unwrap();
}

#[test]
fn bad_config_file_is_reported_with_its_name() {
    let dir = tmp("cfg");
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("broken.toml");
    std::fs::write(&p, "[model]\nbackbone = \"resnet18\"\n[model.head]\nkind = \"hyper\"\nhiden = 3\n").unwrap();
    let e = TrainConfig::from_file(&p).unwrap_err().to_string();
    assert!(e.contains("broken.toml") && e.contains("hiden"), "{e}");
    let e = TrainConfig::from_file(&dir.join("missing.toml")).unwrap_err().to_string();
    assert!(e.contains("missing.toml"), "{e}");
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn held_out_evaluation_joins_the_metrics_log_and_survives_resume() {
    let dir = tmp("eval");
    let cfg = TrainConfig { eval_every: 2, eval_images_per_shape: 2, eval_grid_level: 1, ..tiny(4) };
    train(cfg, &dir, &TrainOptions { progress: false, stop_after: Some(2) }).unwrap();
    let evals = |text: &str| -> Vec<(u64, f64)> {
        text.lines()
            .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
            .filter_map(|v| Some((v["step"].as_u64()?, v.get("eval_log_likelihood")?.as_f64()?)))
            .collect()
    };
    let first = evals(&std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap());
    assert_eq!(first.iter().map(|e| e.0).collect::<Vec<_>>(), vec![2]);
    // An untrained density is near uniform: log likelihood near ln(1/π²) = −2.29.
    assert!(first[0].1.is_finite() && (first[0].1 + 2.29).abs() < 3.0, "{first:?}");
    resume(&dir, &TrainOptions::default()).unwrap();
    let all = evals(&std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap());
    assert_eq!(all.iter().map(|e| e.0).collect::<Vec<_>>(), vec![2, 4], "resume keeps the earlier evaluation");
    assert_eq!(all[0], first[0]);
    std::fs::remove_dir_all(dir).unwrap();

    let bad = TrainConfig { eval_grid_level: 9, ..tiny(1) };
    assert!(bad.validate(std::path::Path::new("x.toml")).unwrap_err().to_string().contains("eval_grid_level"));
}

fn metrics_without_time(dir: &std::path::Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            v.as_object_mut().unwrap().remove("seconds");
            v
        })
        .collect()
}

/// Same seed, data and configuration: bit-identical checkpoint files, in two runs on rayon
/// pools of different sizes (the CPU kernels' reductions must not depend on the split).
#[test]
fn same_seed_gives_bit_identical_checkpoints_whatever_the_thread_count() {
    let (a, b) = (tmp("det-1"), tmp("det-2"));
    let cfg = TrainConfig { checkpoint_every: 2, log_every: 2, ..tiny(4) };
    let pool = |n| rayon::ThreadPoolBuilder::new().num_threads(n).build().unwrap();
    let sa = pool(1).install(|| train(cfg.clone(), &a, &TrainOptions::default())).unwrap();
    let sb = pool(2).install(|| train(cfg.clone(), &b, &TrainOptions::default())).unwrap();
    assert_eq!(sa.losses, sb.losses);
    for f in [WEIGHTS_FILE, "optimizer.safetensors"] {
        assert!(std::fs::read(a.join(f)).unwrap() == std::fs::read(b.join(f)).unwrap(), "{f} differs");
    }
    assert_eq!(metrics_without_time(&a), metrics_without_time(&b));
    std::fs::remove_dir_all(a).unwrap();
    std::fs::remove_dir_all(b).unwrap();
}

/// A checkpoint between two metrics lines: the resumed run's next line still averages every
/// iteration since the previous line, so the log equals the uninterrupted run's.
#[test]
fn resume_between_metrics_lines_keeps_the_running_mean() {
    let (a, c) = (tmp("mean-straight"), tmp("mean-resumed"));
    let cfg = TrainConfig { batch_size: 2, queries: 16, checkpoint_every: 2, log_every: 3, ..tiny(6) };
    let full = train(cfg.clone(), &a, &TrainOptions::default()).unwrap();
    // Four iterations, checkpointing at 2 and 4 like the run above.
    train(cfg.clone(), &c, &TrainOptions { stop_after: Some(4), ..TrainOptions::default() }).unwrap();
    // stop_after closes a line at step 4, which an interrupted run would not have written:
    // rebuild what an interruption right after the step-4 checkpoint leaves.
    let lines: Vec<String> =
        std::fs::read_to_string(c.join("metrics.jsonl")).unwrap().lines().map(String::from).collect();
    assert_eq!(lines.len(), 2, "{lines:?}");
    // Also a line past the checkpoint and one cut off by a kill: both must go.
    std::fs::write(c.join("metrics.jsonl"), format!("{}\n{{\"step\":5,\"loss\":1.0}}\n{{\"step\":6,\"lo", lines[0]))
        .unwrap();
    let mut state = CheckpointState::read(&c).unwrap();
    assert_eq!((state.step, state.log_loss_count), (4, 0));
    state.log_loss_sum = full.losses[3];
    state.log_loss_count = 1;
    state.write(&c).unwrap();
    resume(&c, &TrainOptions::default()).unwrap();
    assert_eq!(metrics_without_time(&c), metrics_without_time(&a));
    std::fs::remove_dir_all(a).unwrap();
    std::fs::remove_dir_all(c).unwrap();
}

/// grad_clip bounds the global gradient norm: with a tiny bound the first Adam step moves
/// the weights far less than without (Adam's ε makes its step shrink with the gradient).
#[test]
fn gradient_clipping_takes_effect() {
    let batch = cube_batch(2);
    let moved = |clip: Option<f64>| {
        let cfg = TrainConfig { grad_clip: clip, warmup: 0, lr: 1e-3, ..tiny(10) };
        let mut t = Trainer::new(cfg).unwrap();
        let name =
            t.model().params().iter().find(|(n, p)| p.trainable && n.ends_with("conv1.weight")).unwrap().0.clone();
        let before = weights(&t, &name);
        t.train_step(&batch).unwrap();
        let after = weights(&t, &name);
        before.iter().zip(&after).map(|(x, y)| (x - y).abs() as f64).fold(0.0, f64::max)
    };
    let (free, clipped, loose) = (moved(None), moved(Some(1e-9)), moved(Some(1e9)));
    assert!(free > 1e-4, "an unclipped step moves the weights ({free})");
    assert!(clipped < 0.1 * free, "clipped step {clipped} vs free {free}");
    assert_eq!(loose, free, "a bound above the norm changes nothing");
}

#[test]
fn head_lr_scale_slows_the_head_and_leaves_the_backbone() {
    let batch = cube_batch(2);
    // Largest change of two parameters over one step: Adam's first step moves a weight with a
    // non-zero gradient by ≈ its learning rate.
    let moved = |scale: f64| {
        let cfg = TrainConfig { head_lr_scale: scale, warmup: 0, lr: 1e-3, ..tiny(10) };
        let mut t = Trainer::new(cfg).unwrap();
        let names = ["backbone.conv1.weight", "head.w1.weight"];
        let before: Vec<Vec<f32>> = names.iter().map(|n| weights(&t, n)).collect();
        t.train_step(&batch).unwrap();
        names
            .iter()
            .zip(&before)
            .map(|(n, b)| weights(&t, n).iter().zip(b).map(|(x, y)| (x - y).abs() as f64).fold(0.0, f64::max))
            .collect::<Vec<f64>>()
    };
    let (full, slow) = (moved(1.0), moved(0.1));
    assert!((full[0] - 1e-3).abs() < 1e-4 && (full[1] - 1e-3).abs() < 1e-4, "{full:?}");
    assert!((slow[0] - full[0]).abs() < 1e-6, "the backbone keeps lr: {slow:?} against {full:?}");
    assert!((slow[1] - 1e-4).abs() < 1e-5, "the head trains at lr / 10: {slow:?}");
}

/// `loss_queries` reaches the training step: an untrained model's loss is the uniform
/// ln M of the weighted normaliser, not ln N of the queries drawn, and the weighted run's
/// first step equals the plain loss on the same queries with the negatives counted k times.
#[test]
fn loss_queries_weight_the_training_loss() {
    let batch = cube_batch(4);
    let first = |loss_queries: Option<usize>| {
        let mut t = Trainer::new(TrainConfig { loss_queries, ..tiny(10) }).unwrap();
        t.train_step(&batch).unwrap()
    };
    let (plain, weighted) = (first(None), first(Some(6400)));
    assert!((plain - 64f64.ln()).abs() < 1.5, "{plain}");
    assert!((weighted - 6400f64.ln()).abs() < 1.5, "{weighted} against ln 6400");
    assert!(weighted - plain > 3.0, "{weighted} against {plain}");
    assert_eq!(first(Some(64)), plain, "loss_queries = queries is the plain loss");
}

/// Corrupt run folders: every file a resume or a load reads, damaged, is an error naming
/// that file (never a panic).
#[test]
fn corrupt_checkpoint_files_are_errors_naming_the_file() {
    let dir = tmp("corrupt");
    train(TrainConfig { batch_size: 2, queries: 8, ..tiny(1) }, &dir, &TrainOptions::default()).unwrap();
    let keep: Vec<(String, Vec<u8>)> = ["state.json", WEIGHTS_FILE, "optimizer.safetensors"]
        .iter()
        .map(|f| (f.to_string(), std::fs::read(dir.join(f)).unwrap()))
        .collect();
    let restore = || {
        for (f, b) in &keep {
            std::fs::write(dir.join(f), b).unwrap();
        }
    };
    type Damage = Box<dyn Fn(&[u8]) -> Vec<u8>>;
    let cases: Vec<(&str, Damage)> = vec![
        ("state.json", Box::new(|b| b[..b.len() / 2].to_vec())),
        ("state.json", Box::new(|_| b"{\"version\": 1, \"step\": \"three\"}".to_vec())),
        ("state.json", Box::new(|b| String::from_utf8_lossy(b).replace("\"step\"", "\"stepp\"").into_bytes())),
        (WEIGHTS_FILE, Box::new(|b| b[..b.len() / 2].to_vec())),
        (WEIGHTS_FILE, Box::new(|b| b[..7].to_vec())),
        (
            WEIGHTS_FILE,
            Box::new(|b| {
                let mut b = b.to_vec();
                b[8..40].fill(b'#'); // the JSON header
                b
            }),
        ),
        ("optimizer.safetensors", Box::new(|b| b[..b.len() - 1000].to_vec())),
        ("optimizer.safetensors", Box::new(|_| Vec::new())),
    ];
    for (i, (file, damage)) in cases.iter().enumerate() {
        restore();
        let original = &keep.iter().find(|(f, _)| f == file).unwrap().1;
        std::fs::write(dir.join(file), damage(original)).unwrap();
        let e = resume(&dir, &TrainOptions::default()).unwrap_err().to_string();
        assert!(e.contains(file), "case {i} ({file}): {e}");
        if *file != "optimizer.safetensors" {
            let e = Model::load(&dir).unwrap_err().to_string();
            assert!(e.contains(file), "case {i} ({file}) load: {e}");
        }
        // Nothing was written: the metrics log is as the finished run left it.
        assert_eq!(std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap().lines().count(), 1, "case {i}");
    }
    std::fs::remove_file(dir.join(WEIGHTS_FILE)).unwrap();
    let e = resume(&dir, &TrainOptions::default()).unwrap_err().to_string();
    assert!(e.contains(WEIGHTS_FILE), "{e}");
    std::fs::remove_dir_all(dir).unwrap();
}

/// A diverging run (a learning rate that overflows the weights) stops with an error naming
/// the step, and the checkpoint it leaves is the step before, with finite weights.
#[test]
fn divergence_stops_before_a_non_finite_update() {
    let dir = tmp("diverge");
    let cfg = TrainConfig { lr: 1e30, warmup: 0, checkpoint_every: 1, batch_size: 2, queries: 8, ..tiny(20) };
    let e = train(cfg, &dir, &TrainOptions::default()).unwrap_err().to_string();
    let step: u64 =
        e.split("at step ").nth(1).unwrap().split(|c: char| !c.is_ascii_digit()).next().unwrap().parse().unwrap();
    assert!(e.contains(&format!("last good checkpoint (step {})", step - 1)), "{e}");
    assert_eq!(CheckpointState::read(&dir).unwrap().step, step - 1);
    let (model, _) = Model::load(&dir).unwrap();
    for (name, p) in model.params().iter() {
        let v: Vec<f32> = p.var.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        assert!(v.iter().all(|x| x.is_finite()), "{name}");
    }
    std::fs::remove_dir_all(dir).unwrap();
}
