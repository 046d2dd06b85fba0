//! The fused CPU kernels train like candle's ops: 200 iterations from the same seed on the same
//! batches with `Kernels::Fused` and `Kernels::Candle` give the same loss curve and the same
//! final weights, to float tolerance.
//!
//! The two paths compute the same functions with sums in other orders (blocked gemm vs
//! candle's matmul, the generated MLP's gradient through one product `[x ⊙ g, g]ᵀ M`, …), so
//! they differ by rounding, ≈ 1e-7 relative per op in f32 and ≈ 1e-16 in f64.
//!
//! In f64 ([`fused_and_candle_kernels_train_identically_in_f64`]) that is the whole story:
//! the two 200-iteration curves agree to ≈ 1e-10 and the weights to ≈ 1e-8 of how far training
//! moved them, so any real difference between the paths (a wrong gradient anywhere, state
//! carried wrongly between steps: running statistics, Adam's moments) would show far above
//! the tolerance.
//!
//! In f32, the production type ([`fused_and_candle_kernels_train_alike_in_f32`]), rounding
//! does not stay small. At this size (32×32 images, batch 4) the last stage's batch norm
//! normalises over 4 values per channel, which amplifies it to ≈ 1e-4 in the trunk's
//! features and 4e-4 in the gradients after one step ([`one_step_gradients_agree`]); Adam's
//! first steps are ≈ ±lr whatever the gradient's size, so entries whose gradient is at f32
//! rounding level (≈ 1e-9, against Adam's ε = 1e-8) take steps whose sign the rounding sets;
//! and the run memorises its 8 batches, where the loss is steep. So the f32 curves agree to
//! 1e-5 at the start and to a few percent later; the tolerances below are measured values
//! with room to spare. In f64 the same entries have gradients near 1e-17, which ε damps to
//! nothing.

use hyperpose_data::{Batch, DataSource, Loader, LoaderConfig, Shape};
use hyperpose_model::{BackboneKind, HeadConfig, Kernels, ModelConfig, Precision, TrainConfig};
use hyperpose_train::train::Trainer;

const ITERATIONS: usize = 200;
/// Iterations of the f32 run: enough to show the curves do not part (the tight check over the
/// full [`ITERATIONS`] is the f64 run).
const ITERATIONS_F32: usize = 100;
/// Iterations per window of the windowed comparison.
const WINDOW: usize = 20;
/// f32: relative tolerance of the first loss (same weights, same batch: rounding only;
/// measured 1.3e-5).
const FIRST_TOL: f64 = 1e-4;
/// Largest allowed |loss_fused − loss_candle| at any single iteration (losses fall from 4.75 to
/// ≈ 0.02; measured up to 6.2e-2 on batches where both are ≈ 0.1–0.2 with the gemm
/// convolutions, 0.27 at iteration 30, where both fall through 0.8–1.0, since the direct and
/// small-plane kernels sum in other orders; their one-step gradients agree with candle's as
/// the gemm's did, to 5e-4, [`one_step_gradients_agree`]).
const LOSS_TOL: f64 = 0.4;
/// Largest allowed relative difference of the mean loss over a window of [`WINDOW`]
/// iterations.
const WINDOW_TOL: f64 = 0.1;
/// Largest allowed ‖w_fused − w_candle‖₂ / ‖w_candle − w_init‖₂ per parameter tensor: the
/// paths' disagreement relative to how far training moved the tensor. (Not the largest
/// entry: entries whose gradient is at rounding level take Adam steps of ±lr with a sign
/// set by the rounding, so single entries differ by as much as they moved. Measured 0.47, in
/// layer1's batch norm, with the direct and small-plane kernels.)
const WEIGHT_TOL: f64 = 0.75;

fn config(kernels: Kernels) -> TrainConfig {
    config_in(kernels, Precision::F32, ITERATIONS_F32)
}

/// The trunk's width: torchvision's 64 in f32 (the production layout), 16 in f64, where the
/// work that scales with the parameter count (Adam, the gradient store) would otherwise make
/// the 200-iteration run minutes long; every kernel runs the same code at either width.
fn width(precision: Precision) -> usize {
    match precision {
        Precision::F32 => 64,
        Precision::F64 => 16,
    }
}

fn config_in(kernels: Kernels, precision: Precision, iterations: usize) -> TrainConfig {
    TrainConfig {
        model: ModelConfig {
            backbone: BackboneKind::Resnet18,
            backbone_width: width(precision),
            head: HeadConfig::Hyper { hidden: 32 },
            kernels,
            precision,
            ..ModelConfig::default()
        },
        iterations: iterations as u64,
        batch_size: 4,
        image_size: 32,
        queries: 64,
        lr: 1e-5,
        warmup: 5,
        seed: 11,
        shapes: vec!["cube".into()],
        ..TrainConfig::default()
    }
}

fn batches(n: usize) -> Vec<Batch> {
    let loader = Loader::new(
        DataSource::Synthetic { shapes: vec![Shape::Cube], seed: 5 },
        LoaderConfig {
            batch_size: 4,
            image_size: 32,
            seed: 5,
            shuffle_buffer: 0,
            workers: 1,
            start_batch: 0,
            label_repeats: Vec::new(),
            in_plane_rotation: Default::default(),
            mirror: Default::default(),
        },
    )
    .unwrap();
    loader.take(n).map(|b| b.unwrap()).collect()
}

/// (losses, initial and final weights by name, in f64 whatever the run's type).
type Run = (Vec<f64>, Vec<(String, Vec<f64>, Vec<f64>)>);

fn run(kernels: Kernels, precision: Precision, iterations: usize, data: &[Batch]) -> Run {
    let mut t = Trainer::new(config_in(kernels, precision, iterations)).unwrap();
    let snapshot = |t: &Trainer| -> Vec<(String, Vec<f64>)> {
        t.model().params().trainable().into_iter().map(|(n, v)| (n, flat64(v.as_tensor()))).collect()
    };
    let init = snapshot(&t);
    let start = std::time::Instant::now();
    let losses: Vec<f64> = (0..iterations).map(|i| t.train_step(&data[i % data.len()]).unwrap()).collect();
    eprintln!("{kernels:?} {precision:?}: {iterations} iterations in {:.1} s", start.elapsed().as_secs_f64());
    let fin = snapshot(&t);
    let weights = init.into_iter().zip(fin).map(|((n, a), (_, b))| (n, a, b)).collect();
    (losses, weights)
}

/// The output bias block `head.b2.*`: the loss is invariant under adding a constant to all
/// logits of an image (log-softmax), so these gradients are zero up to rounding in both paths,
/// and Adam turns that noise into full ±lr steps of random sign. They cannot affect the loss,
/// and are left out of the comparisons.
fn gauge(name: &str) -> bool {
    name.starts_with("head.b2.")
}

fn flat(t: &candle_core::Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

fn flat64(t: &candle_core::Tensor) -> Vec<f64> {
    t.flatten_all().unwrap().to_dtype(candle_core::DType::F64).unwrap().to_vec1::<f64>().unwrap()
}

fn l2_diff(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>().sqrt()
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (*x as f64 - *y as f64).abs()).fold(0.0, f64::max)
}

/// Tolerances of one comparison of a fused and a candle run.
struct Tolerances {
    /// Relative difference of the first loss.
    first: f64,
    /// Largest |loss_fused − loss_candle| at any iteration.
    loss: f64,
    /// Largest relative difference of a [`WINDOW`]-iteration mean loss.
    window: f64,
    /// Largest ‖w_fused − w_candle‖₂ / ‖w_candle − w_init‖₂ of any parameter tensor.
    weight: f64,
}

/// Trains both paths for `iterations` on the same 8 batches and checks the curves and final
/// weights against `tol`.
fn compare_runs(precision: Precision, iterations: usize, tol: Tolerances) {
    let data = batches(8);
    let (lf, wf) = run(Kernels::Fused, precision, iterations, &data);
    let (lc, wc) = run(Kernels::Candle, precision, iterations, &data);
    // The run must actually train, or agreeing curves would prove little.
    let (first, last) = (lc[0], lc[iterations - WINDOW..].iter().sum::<f64>() / WINDOW as f64);
    assert!(last < 0.5 * first, "candle run did not train: {first:.3} → {last:.3}");
    let mut worst = (0, 0.0);
    for (i, (a, b)) in lf.iter().zip(&lc).enumerate() {
        if (a - b).abs() > worst.1 {
            worst = (i, (a - b).abs());
        }
    }
    let mean = |l: &[f64], w: usize| l[w * WINDOW..(w + 1) * WINDOW].iter().sum::<f64>() / WINDOW as f64;
    let worst_window =
        (0..iterations / WINDOW).map(|w| (mean(&lf, w) - mean(&lc, w)).abs() / mean(&lc, w)).fold(0.0, f64::max);
    eprintln!(
        "{precision:?}: largest loss difference {:.3e} at iteration {}; of {WINDOW}-iteration means {worst_window:.3e} (relative)",
        worst.1, worst.0
    );
    for i in (0..iterations).step_by(10) {
        eprintln!("{i:4} fused {:.12} candle {:.12} Δ {:.2e}", lf[i], lc[i], lf[i] - lc[i]);
    }
    let mut report = Vec::new();
    for ((name, init, f), (name_c, _, c)) in wf.iter().zip(&wc).filter(|((n, _, _), _)| !gauge(n)) {
        assert_eq!(name, name_c);
        let moved = l2_diff(c, init);
        let rel = l2_diff(f, c) / moved.max(1e-12);
        report.push((rel, name.clone()));
    }
    report.sort_by(|a, b| b.0.total_cmp(&a.0));
    eprintln!("largest relative weight differences: {:?}", &report[..5.min(report.len())]);
    let rel_first = (lf[0] - lc[0]).abs() / lc[0];
    assert!(rel_first < tol.first, "first loss {} (fused) vs {} (candle): {rel_first:.3e}", lf[0], lc[0]);
    assert!(worst.1 < tol.loss, "loss curves part: |Δ| = {:.3e} at iteration {}", worst.1, worst.0);
    assert!(worst_window < tol.window, "{WINDOW}-iteration mean losses differ by {worst_window:.3e} (relative)");
    let (rel, name) = &report[0];
    assert!(*rel < tol.weight, "{name}: fused and candle weights differ by {rel:.3e} of the training change");
}

#[test]
fn fused_and_candle_kernels_train_alike_in_f32() {
    compare_runs(
        Precision::F32,
        ITERATIONS_F32,
        Tolerances { first: FIRST_TOL, loss: LOSS_TOL, window: WINDOW_TOL, weight: WEIGHT_TOL },
    );
}

/// The tight check: in f64 the two paths' 200-iteration curves and weights agree to rounding
/// level.
#[test]
fn fused_and_candle_kernels_train_identically_in_f64() {
    compare_runs(Precision::F64, ITERATIONS, Tolerances { first: 1e-12, loss: 1e-8, window: 1e-8, weight: 1e-5 });
}

/// One step's loss and gradients agree parameter by parameter (the check that names the layer
/// when the training curves part).
#[test]
fn one_step_gradients_agree() {
    let data = batches(1);
    let b = &data[0];
    let grads = |kernels: Kernels| {
        let cfg = config(kernels);
        let model = hyperpose_model::Model::new(&cfg.model, &candle_core::Device::Cpu, cfg.seed).unwrap();
        let queries: Vec<[f32; 9]> = b
            .rotations
            .iter()
            .enumerate()
            .flat_map(|(k, gt)| hyperpose_model::queries::make_queries(cfg.seed, 0, k, cfg.queries, gt, None))
            .collect();
        let images = model.images_tensor(&b.images, b.batch_size, b.height, b.width).unwrap();
        // The head on fixed features, and the trunk, separately: which part disagrees.
        let fixed = candle_core::Tensor::from_vec(
            (0..b.batch_size * 512).map(|i| (i * 37 % 101) as f32 / 50.0 - 1.0).collect::<Vec<f32>>(),
            (b.batch_size, 512),
            &candle_core::Device::Cpu,
        )
        .unwrap();
        let head = flat(&model.logits(&fixed, &queries).unwrap());
        let trunk = flat(&model.features_t(&images, true).unwrap());
        let loss = model.loss(&images, &queries).unwrap();
        let g = loss.backward().unwrap();
        let per_param: Vec<(String, Vec<f32>)> = model
            .params()
            .trainable()
            .into_iter()
            .map(|(n, v)| {
                let gv = g.get(v.as_tensor()).map(|t| t.flatten_all().unwrap().to_vec1::<f32>().unwrap());
                (n, gv.unwrap_or_default())
            })
            .collect();
        (loss.to_scalar::<f32>().unwrap() as f64, per_param, head, trunk)
    };
    let (lf, gf, hf, tf) = grads(Kernels::Fused);
    let (lc, gc, hc, tc) = grads(Kernels::Candle);
    let rel = |a: &[f32], b: &[f32]| max_abs_diff(a, b) / b.iter().fold(1e-12f64, |m, v| m.max(v.abs() as f64));
    let (eh, et) = (rel(&hf, &hc), rel(&tf, &tc));
    eprintln!("relative difference of head logits {eh:.3e}, of trunk features {et:.3e}");
    let mut worst = (0.0, String::new());
    for ((n, f), (_, c)) in gf.iter().zip(&gc).filter(|((n, _), _)| !gauge(n)) {
        assert_eq!(f.len(), c.len(), "{n}: gradient present in one path only");
        let scale = c.iter().fold(0f64, |m, v| m.max(v.abs() as f64));
        let rel = max_abs_diff(f, c) / scale.max(1e-12);
        if rel > worst.0 {
            worst = (rel, n.clone());
        }
    }
    let mut all: Vec<(f64, &str)> = gf
        .iter()
        .zip(&gc)
        .filter(|((n, _), _)| !gauge(n))
        .map(|((n, f), (_, c))| {
            (max_abs_diff(f, c) / c.iter().fold(1e-12f64, |m, v| m.max(v.abs() as f64)), n.as_str())
        })
        .collect();
    all.sort_by(|a, b| b.0.total_cmp(&a.0));
    eprintln!("loss {lf} (fused) vs {lc} (candle); largest relative gradient differences {:?}", &all[..8]);
    assert!(eh < 1e-5, "head logits differ by {eh:.3e}");
    assert!(et < 1e-3, "trunk features differ by {et:.3e}");
    assert!((lf - lc).abs() < FIRST_TOL * lc.abs().max(1.0), "loss {lf} (fused) vs {lc} (candle)");
    assert!(worst.0 < 2e-3, "gradients differ: {:.3e} of the largest entry in {}", worst.0, worst.1);
}
