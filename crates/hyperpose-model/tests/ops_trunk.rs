//! The fused trunk kernels (convolution, batch norm, max pool) against candle's reference ops,
//! in value and in gradient (candle autograd in f32, finite differences in f64), and the
//! whole ResNet-18 trunk with `Kernels::Fused` against `Kernels::Candle`.

use candle_core::{DType, Device, Tensor, Var};
use hyperpose_kernels::{bn, conv, maxpool};
use hyperpose_model::resnet::batch_norm_train as candle_bn_train;
use hyperpose_model::{BackboneKind, Kernels, Model, ModelConfig};

const EPS: f64 = 1e-5;

/// Deterministic pseudo-random values in [-1, 1).
fn rand_vec(n: usize, seed: u64) -> Vec<f64> {
    let mut s = seed.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
    (0..n)
        .map(|_| {
            s = s.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
            ((s >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        })
        .collect()
}

fn rand_t(dims: &[usize], seed: u64, dtype: DType) -> Tensor {
    let n = dims.iter().product();
    Tensor::from_vec(rand_vec(n, seed), dims, &Device::Cpu).unwrap().to_dtype(dtype).unwrap()
}

fn vals(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap()
}

/// Max |a − b| relative to max(1, max |b|).
fn rel_err(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.dims(), b.dims(), "shapes differ");
    let (a, b) = (vals(a), vals(b));
    let scale = b.iter().fold(1.0f64, |m, v| m.max(v.abs()));
    a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max) / scale
}

/// (batch, cin, h, w, cout, kernel, stride, padding)
type ConvCase = (usize, usize, usize, usize, usize, usize, usize, usize);

const CONV_CASES: &[ConvCase] = &[
    (2, 3, 17, 15, 5, 7, 2, 3),
    (1, 4, 8, 8, 6, 3, 1, 1),
    (3, 5, 9, 7, 4, 3, 2, 1),
    (2, 6, 5, 5, 8, 1, 1, 0),
    (2, 6, 7, 7, 8, 1, 2, 0),
    (1, 3, 6, 6, 2, 1, 1, 0),
    (2, 8, 2, 2, 16, 3, 1, 1),
    (1, 2, 4, 5, 3, 3, 1, 0),
    // The direct kernels' shapes (f32, 3×3 at stride 1 and padding 1, rows of 8 pixels or
    // more, channels in fours and eights), with a pixel vector and 8 channels left over from
    // the tiles, and a stage-1-like plane; `direct_conv_*` below checks that they ran.
    (3, 4, 3, 8, 24, 3, 1, 1),
    (2, 8, 16, 16, 16, 3, 1, 1),
    // The small-plane kernels' (f32, input channels in eights): a batch of 9 (two vectors
    // of images, the second padded), stride 2, and a 1×1 projection (`Lanes` only).
    (9, 16, 8, 8, 13, 3, 2, 1),
    (3, 8, 4, 4, 7, 1, 2, 0),
];

const LAYOUTS: [conv::ConvLayout; 5] = [
    conv::ConvLayout::Auto,
    conv::ConvLayout::Batched,
    conv::ConvLayout::PerImage,
    conv::ConvLayout::Direct,
    conv::ConvLayout::Lanes,
];

/// The fused convolution in `layout` against candle's, in value and in both gradients.
fn check_conv_against_candle(case: ConvCase, seed: u64, layout: conv::ConvLayout) {
    let (b, cin, h, w, cout, k, s, p) = case;
    let x = Var::from_tensor(&rand_t(&[b, cin, h, w], 10 + seed, DType::F32)).unwrap();
    let wt = Var::from_tensor(&rand_t(&[cout, cin, k, k], 20 + seed, DType::F32)).unwrap();
    let want = x.as_tensor().conv2d(wt.as_tensor(), p, s, 1, 1).unwrap();
    let got = conv::conv2d_with(x.as_tensor(), wt.as_tensor(), s, p, layout).unwrap();
    let e = rel_err(&got, &want);
    assert!(e < 1e-5, "case {case:?} {layout:?}: forward error {e}");
    let r = rand_t(want.dims(), 30 + seed, DType::F32);
    let gw = (want * &r).unwrap().sum_all().unwrap().backward().unwrap();
    let gg = (got * &r).unwrap().sum_all().unwrap().backward().unwrap();
    for (name, v) in [("input", &x), ("weight", &wt)] {
        let e = rel_err(gg.get(v.as_tensor()).unwrap(), gw.get(v.as_tensor()).unwrap());
        assert!(e < 1e-5, "case {case:?} {layout:?}: {name} gradient error {e}");
    }
}

#[test]
fn conv_matches_candle_in_value_and_gradient() {
    for (i, &case) in CONV_CASES.iter().enumerate() {
        for layout in LAYOUTS {
            check_conv_against_candle(case, i as u64, layout);
        }
    }
}

#[test]
fn conv_goes_image_by_image_from_64_output_pixels_and_agrees_with_the_batched_gemm() {
    // 8×8 outputs (64 pixels): Auto takes the per-image path; 7×8 stays batched.
    for (i, &case) in
        [(3, 4, 8, 8, 6, 3, 1, 1), (3, 4, 7, 8, 6, 3, 1, 1), (5, 6, 16, 16, 4, 1, 2, 0)].iter().enumerate()
    {
        for layout in LAYOUTS {
            check_conv_against_candle(case, 40 + i as u64, layout);
        }
    }
    // 18 images: groups of 2, each summing two images' weight gradients.
    check_conv_against_candle((18, 2, 4, 4, 3, 3, 1, 1), 45, conv::ConvLayout::PerImage);
    // Column matrices above the kept limit (147 × 2·128² values) are recomputed per image in
    // the backward pass.
    check_conv_against_candle((2, 3, 128, 128, 2, 7, 1, 3), 50, conv::ConvLayout::PerImage);
}

#[test]
fn per_image_conv_gradients_do_not_depend_on_the_thread_count() {
    // 20 images: 10 groups of 2, each summing its weight gradient in order; per image by gemm
    // and on the direct kernels; and on the small-plane kernels, which split the work by
    // channels.
    for (cin, w, cout, layout) in [
        (3, 9, 5, conv::ConvLayout::PerImage),
        (4, 8, 8, conv::ConvLayout::Direct),
        (8, 4, 13, conv::ConvLayout::Lanes),
    ] {
        conv_gradients_do_not_depend_on_the_thread_count(cin, w, cout, layout);
    }
}

fn conv_gradients_do_not_depend_on_the_thread_count(cin: usize, w: usize, cout: usize, layout: conv::ConvLayout) {
    let x = Var::from_tensor(&rand_t(&[20, cin, 9, w], 61, DType::F32)).unwrap();
    let wt = Var::from_tensor(&rand_t(&[cout, cin, 3, 3], 62, DType::F32)).unwrap();
    let r = rand_t(&[20, cout, 9, w], 63, DType::F32);
    let grads = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| {
            let y = conv::conv2d_with(x.as_tensor(), wt.as_tensor(), 1, 1, layout).unwrap();
            let g = y.mul(&r).unwrap().sum_all().unwrap().backward().unwrap();
            let bits = |t: &Tensor| {
                t.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|v| v.to_bits()).collect::<Vec<_>>()
            };
            (bits(&y), bits(g.get(wt.as_tensor()).unwrap()), bits(g.get(x.as_tensor()).unwrap()))
        })
    };
    let one = grads(1);
    assert!(one.1.iter().any(|&b| b != 0), "the weight gradient is zero");
    assert_eq!(one, grads(3));
}

#[test]
fn the_avx2_kernels_run_where_the_cpu_has_avx2() {
    // The profile's region names say which kernel ran (no other test here records one):
    // a stage-1-like 16×16 plane goes direct, a layer4-like 2×2 plane to the small-plane
    // kernels, each only on a CPU with AVX2 and FMA.
    let avx2 = hyperpose_kernels::simd::avx2_fma();
    for (dims, fast, otherwise) in [
        ([2, 8, 16, 16], "conv.bwd_direct", "conv.bwd_per_image"),
        ([16, 8, 2, 2], "conv.bwd_lanes", "conv.bwd_weight"),
    ] {
        let x = Var::from_tensor(&rand_t(&dims, 71, DType::F32)).unwrap();
        let wt = Var::from_tensor(&rand_t(&[16, 8, 3, 3], 72, DType::F32)).unwrap();
        hyperpose_kernels::profile::enable(true);
        conv::conv2d(x.as_tensor(), wt.as_tensor(), 1, 1).unwrap().sum_all().unwrap().backward().unwrap();
        hyperpose_kernels::profile::enable(false);
        let ran: Vec<_> = hyperpose_kernels::profile::take().iter().map(|e| e.name).collect();
        let want = if avx2 { fast } else { otherwise };
        assert!(ran.contains(&want), "{dims:?}: {want} did not run: {ran:?}");
    }
}

#[test]
fn conv_of_a_constant_input_computes_no_input_gradient() {
    let x = rand_t(&[2, 3, 9, 9], 1, DType::F32);
    let wt = Var::from_tensor(&rand_t(&[4, 3, 3, 3], 2, DType::F32)).unwrap();
    let g = conv::conv2d(&x, wt.as_tensor(), 2, 1).unwrap().sum_all().unwrap().backward().unwrap();
    assert!(g.get(&x).is_none());
    assert!(g.get(wt.as_tensor()).is_some());
}

/// Checks the autograd gradient of `f` at every entry of `inputs` against central finite
/// differences (f64).
fn check_fd(inputs: &[Tensor], f: &dyn Fn(&[Tensor]) -> Tensor, what: &str) {
    let vars: Vec<Var> = inputs.iter().map(|t| Var::from_tensor(t).unwrap()).collect();
    let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
    let grads = f(&ts).backward().unwrap();
    let h = 1e-6;
    for (a, v) in vars.iter().enumerate() {
        let g = vals(grads.get(v.as_tensor()).unwrap_or_else(|| panic!("{what}: no gradient for input {a}")));
        let base = vals(&inputs[a]);
        for j in 0..base.len() {
            let at = |d: f64| {
                let mut p = base.clone();
                p[j] += d;
                let mut args = inputs.to_vec();
                args[a] = Tensor::from_vec(p, inputs[a].dims(), &Device::Cpu).unwrap();
                f(&args).to_scalar::<f64>().unwrap()
            };
            let fd = (at(h) - at(-h)) / (2.0 * h);
            assert!(
                (fd - g[j]).abs() < 1e-6 * (1.0 + fd.abs()),
                "{what}: input {a} entry {j}: autograd {} vs fd {fd}",
                g[j]
            );
        }
    }
}

#[test]
fn conv_gradient_matches_finite_differences_in_f64() {
    for &(b, cin, h, w, cout, k, s, p) in &[(2, 2, 5, 4, 3, 3, 2, 1), (1, 3, 4, 4, 2, 1, 1, 0)] {
        let r = rand_t(&[b, cout, (h + 2 * p - k) / s + 1, (w + 2 * p - k) / s + 1], 5, DType::F64);
        let inputs = [rand_t(&[b, cin, h, w], 3, DType::F64), rand_t(&[cout, cin, k, k], 4, DType::F64)];
        for layout in LAYOUTS {
            let f = |a: &[Tensor]| {
                conv::conv2d_with(&a[0], &a[1], s, p, layout).unwrap().mul(&r).unwrap().sum_all().unwrap()
            };
            check_fd(&inputs, &f, &format!("conv2d {layout:?}"));
        }
    }
}

/// The candle reference `relu(bn(x) + residual)`.
fn candle_bn(x: &Tensor, w: &Tensor, b: &Tensor, r: Option<&Tensor>, relu: bool) -> (Tensor, Tensor, Tensor) {
    let (mut y, m, v) = candle_bn_train(x, w, b).unwrap();
    if let Some(r) = r {
        y = (y + r).unwrap();
    }
    if relu {
        y = y.relu().unwrap();
    }
    (y, m, v)
}

#[test]
fn batch_norm_matches_candle_in_value_gradient_and_statistics() {
    for (i, &(dims, res, relu)) in [
        ([4usize, 3, 5, 5], true, true),
        ([1, 6, 3, 7], false, true),
        ([3, 2, 4, 4], true, false),
        ([2, 5, 1, 1], false, false),
    ]
    .iter()
    .enumerate()
    {
        let seed = 100 + 10 * i as u64;
        let c = dims[1];
        let x = Var::from_tensor(&(rand_t(&dims, seed, DType::F32) * 3.0).unwrap().affine(1.0, 0.5).unwrap()).unwrap();
        let w = Var::from_tensor(&rand_t(&[c], seed + 1, DType::F32)).unwrap();
        let b = Var::from_tensor(&rand_t(&[c], seed + 2, DType::F32)).unwrap();
        let r = Var::from_tensor(&rand_t(&dims, seed + 3, DType::F32)).unwrap();
        let r_opt = res.then_some(r.as_tensor());
        let (want, m, v) = candle_bn(x.as_tensor(), w.as_tensor(), b.as_tensor(), r_opt, relu);
        let (got, stats) = bn::batch_norm_train(x.as_tensor(), w.as_tensor(), b.as_tensor(), r_opt, relu, EPS).unwrap();
        assert!(rel_err(&got, &want) < 1e-5, "case {i}: forward error {}", rel_err(&got, &want));
        for (name, ours, theirs) in [("mean", &stats.mean, vals(&m)), ("var", &stats.var, vals(&v))] {
            for (a, e) in ours.iter().zip(&theirs) {
                assert!((a - e).abs() < 1e-5 * (1.0 + e.abs()), "case {i}: batch {name} {a} vs {e}");
            }
        }
        let gr = rand_t(&dims, seed + 4, DType::F32);
        let gw = (want * &gr).unwrap().sum_all().unwrap().backward().unwrap();
        let gg = (got * &gr).unwrap().sum_all().unwrap().backward().unwrap();
        let mut checked = vec![("x", &x), ("weight", &w), ("bias", &b)];
        if res {
            checked.push(("residual", &r));
        }
        for (name, t) in checked {
            let e = rel_err(gg.get(t.as_tensor()).unwrap(), gw.get(t.as_tensor()).unwrap());
            assert!(e < 1e-4, "case {i}: {name} gradient error {e}");
        }
        if !res {
            assert!(gg.get(r.as_tensor()).is_none());
        }
    }
}

#[test]
fn batch_norm_gradient_matches_finite_differences_in_f64() {
    // [5, 3, 1, 1] is the feature norm's shape (`model.feature_norm`): statistics over the
    // batch alone.
    for dims in [[3usize, 2, 3, 2], [5, 3, 1, 1]] {
        let c = dims[1];
        let gr = rand_t(&dims, 7, DType::F64);
        for relu in [false, true] {
            let f = |a: &[Tensor]| {
                let (y, _) = bn::batch_norm_train(&a[0], &a[1], &a[2], Some(&a[3]), relu, EPS).unwrap();
                y.mul(&gr).unwrap().sum_all().unwrap()
            };
            let inputs = [
                rand_t(&dims, 8, DType::F64),
                rand_t(&[c], 9, DType::F64),
                rand_t(&[c], 10, DType::F64),
                rand_t(&dims, 11, DType::F64),
            ];
            check_fd(&inputs, &f, &format!("batch norm (train) {dims:?}"));
            let (rm, rv) = (rand_t(&[c], 12, DType::F64), rand_t(&[c], 13, DType::F64).abs().unwrap());
            let fe = |a: &[Tensor]| {
                bn::batch_norm_eval(&a[0], &a[1], &a[2], &rm, &rv, Some(&a[3]), relu, EPS)
                    .unwrap()
                    .mul(&gr)
                    .unwrap()
                    .sum_all()
                    .unwrap()
            };
            check_fd(&inputs, &fe, &format!("batch norm (eval) {dims:?}"));
        }
    }
}

#[test]
fn batch_norm_eval_matches_the_running_statistics_formula() {
    let dims = [2usize, 4, 3, 5];
    let x = rand_t(&dims, 40, DType::F32);
    let (w, b) = (rand_t(&[4], 41, DType::F32), rand_t(&[4], 42, DType::F32));
    let (rm, rv) =
        (rand_t(&[4], 43, DType::F32), rand_t(&[4], 44, DType::F32).abs().unwrap().affine(1.0, 0.1).unwrap());
    let r = rand_t(&dims, 45, DType::F32);
    let got = bn::batch_norm_eval(&x, &w, &b, &rm, &rv, Some(&r), true, EPS).unwrap();
    let sh = (1, 4, 1, 1);
    let scale =
        w.reshape(sh).unwrap().broadcast_div(&(rv.reshape(sh).unwrap() + EPS).unwrap().sqrt().unwrap()).unwrap();
    let want = x
        .broadcast_sub(&rm.reshape(sh).unwrap())
        .unwrap()
        .broadcast_mul(&scale)
        .unwrap()
        .broadcast_add(&b.reshape(sh).unwrap())
        .unwrap()
        .add(&r)
        .unwrap()
        .relu()
        .unwrap();
    assert!(rel_err(&got, &want) < 1e-5, "error {}", rel_err(&got, &want));
}

#[test]
fn max_pool_matches_the_reference_pool_in_value_and_gradient() {
    for (i, dims) in [[2usize, 3, 8, 8], [1, 2, 7, 9], [3, 1, 5, 6], [1, 1, 2, 2]].iter().enumerate() {
        let x = Var::from_tensor(&rand_t(dims, 60 + i as u64, DType::F32)).unwrap();
        let want = hyperpose_model::pool::max_pool2d(x.as_tensor(), 3, 2, 1).unwrap();
        let got = maxpool::max_pool2d(x.as_tensor(), 3, 2, 1).unwrap();
        assert_eq!(vals(&got), vals(&want), "case {i}: forward");
        let r = rand_t(want.dims(), 70 + i as u64, DType::F32);
        let gw = (want * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let gg = (got * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let e = rel_err(gg.get(x.as_tensor()).unwrap(), gw.get(x.as_tensor()).unwrap());
        assert!(e < 1e-6, "case {i}: gradient error {e}");
    }
    let r = rand_t(&[1, 2, 4, 3], 80, DType::F64);
    let f = |a: &[Tensor]| maxpool::max_pool2d(&a[0], 3, 2, 1).unwrap().mul(&r).unwrap().sum_all().unwrap();
    check_fd(&[rand_t(&[1, 2, 7, 6], 81, DType::F64)], &f, "max pool");
}

#[test]
fn max_pool_ties_send_the_gradient_to_the_first_maximum() {
    let x = Var::from_vec(vec![1.0f64; 16], (1, 1, 4, 4), &Device::Cpu).unwrap();
    let g = maxpool::max_pool2d(x.as_tensor(), 3, 2, 1).unwrap().sum_all().unwrap().backward().unwrap();
    let g = vals(g.get(x.as_tensor()).unwrap());
    // Windows start at (0,0), (0,1), (1,0), (1,1) of the unpadded image.
    let mut want = vec![0.0; 16];
    for idx in [0, 1, 4, 5] {
        want[idx] = 1.0;
    }
    assert_eq!(g, want);
    assert!(maxpool::max_pool2d(x.as_tensor(), 3, 2, 2).is_err(), "padding above kernel/2 must be refused");
}

fn trunk(kernels: Kernels) -> Model {
    let cfg =
        ModelConfig { backbone: BackboneKind::Resnet18, imagenet_normalize: true, kernels, ..ModelConfig::default() };
    Model::new(&cfg, &Device::Cpu, 7).unwrap()
}

#[test]
fn resnet18_fused_matches_candle_in_loss_gradients_and_running_statistics() {
    let (fused, reference) = (trunk(Kernels::Fused), trunk(Kernels::Candle));
    let x = (rand_t(&[4, 3, 64, 64], 90, DType::F32).affine(0.5, 0.5)).unwrap();
    let mut losses = Vec::new();
    let mut grads = Vec::new();
    for m in [&fused, &reference] {
        let f = m.features_t(&x, true).unwrap();
        let r = rand_t(f.dims(), 91, DType::F32);
        let loss = (f * r).unwrap().sum_all().unwrap();
        losses.push(loss.to_scalar::<f32>().unwrap() as f64);
        grads.push(loss.backward().unwrap());
    }
    assert!((losses[0] - losses[1]).abs() < 1e-4 * (1.0 + losses[1].abs()), "loss {} vs {}", losses[0], losses[1]);
    let mut n_grads = 0;
    for ((name, p), (name_r, p_r)) in fused.params().iter().zip(reference.params().iter()) {
        assert_eq!(name, name_r);
        let (a, b) = (p.var.as_tensor(), p_r.var.as_tensor());
        if name.contains("running") {
            let e = rel_err(a, b);
            assert!(e < 1e-5, "{name}: running statistic error {e}");
            continue;
        }
        if !name.starts_with(hyperpose_model::BACKBONE_PREFIX) {
            continue;
        }
        let (ga, gb) = (grads[0].get(a), grads[1].get(b));
        let (ga, gb) = (ga.unwrap_or_else(|| panic!("{name}: no fused gradient")), gb.unwrap());
        let e = rel_err(ga, gb);
        assert!(e < 2e-3, "{name}: gradient error {e}");
        n_grads += 1;
    }
    assert!(n_grads > 50, "only {n_grads} trunk gradients compared");
    // Evaluation mode (running statistics) agrees too.
    let e = rel_err(&fused.features_t(&x, false).unwrap(), &reference.features_t(&x, false).unwrap());
    assert!(e < 1e-4, "evaluation features error {e}");
}

/// At 32² input the trunk is ill-conditioned (layer4 is 1×1, so its batch norms see 4
/// values), and f32 rounding alone moves the features by ~1e-4: the fused path must stay
/// within what a 1e-6 perturbation of the input does to the candle path itself.
#[test]
fn fused_trunk_at_32px_differs_from_candle_no_more_than_input_noise() {
    let (fused, reference) = (trunk(Kernels::Fused), trunk(Kernels::Candle));
    let x = (rand_t(&[4, 3, 32, 32], 90, DType::F32).affine(0.5, 0.5)).unwrap();
    let noise = (rand_t(&[4, 3, 32, 32], 91, DType::F32) * 1e-6).unwrap();
    let want = reference.features_t(&x, true).unwrap();
    let noisy = rel_err(&reference.features_t(&(&x + &noise).unwrap(), true).unwrap(), &want);
    let ours = rel_err(&fused.features_t(&x, true).unwrap(), &want);
    assert!(ours < noisy, "fused vs candle {ours:.3e}, candle vs candle on a 1e-6-perturbed input {noisy:.3e}");
}
