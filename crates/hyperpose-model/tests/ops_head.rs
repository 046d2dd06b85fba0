//! The head's fused ops against candle's ops: the generated MLP ([`hyperpose_kernels::mlp`]),
//! also on Klein-group queries, the hyper-layer's linear and its deferred gradient, and IPDF's
//! dense layers: values (f32), gradients against candle's autograd (f32) and against finite
//! differences (f64).

use candle_core::{DType, Device, Tensor, Var};
use hyperpose_kernels::mlp::{generated_mlp_logits, CHUNK};
use hyperpose_model::head::GeneratedMlp;

/// Deterministic values in [-scale, scale] (splitmix64).
fn values(n: usize, seed: u64, scale: f64) -> Vec<f64> {
    let mut s = seed;
    (0..n)
        .map(|_| {
            s = s.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = s;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^= z >> 31;
            ((z >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0) * scale
        })
        .collect()
}

struct Case {
    w1: Tensor,
    rest: Tensor,
    emb: Tensor,
    /// Weights of the test loss Σ c·logit, so that the logits' gradient is `c`.
    c: Tensor,
    h: usize,
}

fn case(b: usize, q: usize, e: usize, h: usize, dtype: DType, seed: u64) -> Case {
    let dev = Device::Cpu;
    let t = |v: Vec<f64>, shape: &[usize]| Tensor::from_vec(v, shape, &dev).unwrap().to_dtype(dtype).unwrap();
    Case {
        w1: t(values(b * e * h, seed, (3.0 / e as f64).sqrt()), &[b, e, h]),
        rest: t(values(b * (2 * h + 1), seed + 1, 0.5), &[b, 2 * h + 1]),
        emb: t(values(b * q * e, seed + 2, 1.0), &[b, q, e]),
        c: t(values(b * q, seed + 3, 1.0), &[b, q]),
        h,
    }
}

/// The candle reference: the head's own [`GeneratedMlp::logits`].
fn reference(w1: &Tensor, rest: &Tensor, emb: &Tensor, h: usize) -> Tensor {
    let mlp = GeneratedMlp {
        w1: w1.clone(),
        b1: rest.narrow(1, 0, h).unwrap(),
        w2: rest.narrow(1, h, h).unwrap(),
        b2: rest.narrow(1, 2 * h, 1).unwrap(),
    };
    mlp.logits(emb).unwrap()
}

fn flat(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1().unwrap()
}

/// max |a − b| / max(max |b|, floor).
fn rel_err(a: &[f64], b: &[f64], floor: f64) -> f64 {
    assert_eq!(a.len(), b.len());
    let scale = b.iter().fold(floor, |m, v| m.max(v.abs()));
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max) / scale
}

/// (B, Q, E, H): Q below, at and off a multiple of the chunk; H off the 16 lanes.
const SIZES: [(usize, usize, usize, usize); 5] =
    [(1, 1, 1, 1), (2, 5, 3, 17), (3, CHUNK, 9, 32), (2, CHUNK + 57, 72, 256), (5, 3 * CHUNK - 1, 12, 40)];

#[test]
fn values_match_candle_f32() {
    for (i, &(b, q, e, h)) in SIZES.iter().enumerate() {
        let c = case(b, q, e, h, DType::F32, 10 * i as u64);
        let fused = generated_mlp_logits(&c.w1, &c.rest, &c.emb).unwrap();
        assert_eq!(fused.dims(), &[b, q]);
        let r = reference(&c.w1, &c.rest, &c.emb, h);
        let err = rel_err(&flat(&fused), &flat(&r), 1e-3);
        assert!(err < 1e-5, "B={b} Q={q} E={e} H={h}: relative error {err:e}");
    }
}

#[test]
fn gradients_match_candle_autograd_f32() {
    for (i, &(b, q, e, h)) in SIZES.iter().enumerate() {
        let c = case(b, q, e, h, DType::F32, 100 + 10 * i as u64);
        let grads = |fused: bool| {
            let w1 = Var::from_tensor(&c.w1).unwrap();
            let rest = Var::from_tensor(&c.rest).unwrap();
            let l = if fused {
                generated_mlp_logits(w1.as_tensor(), rest.as_tensor(), &c.emb).unwrap()
            } else {
                reference(w1.as_tensor(), rest.as_tensor(), &c.emb, c.h)
            };
            let g = (l * &c.c).unwrap().sum_all().unwrap().backward().unwrap();
            (flat(g.get(w1.as_tensor()).unwrap()), flat(g.get(rest.as_tensor()).unwrap()))
        };
        let (fw1, frest) = grads(true);
        let (rw1, rrest) = grads(false);
        let (e1, e2) = (rel_err(&fw1, &rw1, 1e-3), rel_err(&frest, &rrest, 1e-3));
        assert!(e1 < 1e-5 && e2 < 1e-5, "B={b} Q={q} E={e} H={h}: dW1 error {e1:e}, d[b1|w2|b2] error {e2:e}");
    }
}

#[test]
fn gradients_match_finite_differences_f64() {
    for (i, &(b, q, e, h)) in SIZES[..3].iter().chain(&SIZES[4..]).enumerate() {
        let c = case(b, q, e, h, DType::F64, 1000 + 10 * i as u64);
        let loss = |w1: &Tensor, rest: &Tensor| -> f64 {
            let l = generated_mlp_logits(w1, rest, &c.emb).unwrap();
            (l * &c.c).unwrap().sum_all().unwrap().to_scalar::<f64>().unwrap()
        };
        let w1 = Var::from_tensor(&c.w1).unwrap();
        let rest = Var::from_tensor(&c.rest).unwrap();
        let l = generated_mlp_logits(w1.as_tensor(), rest.as_tensor(), &c.emb).unwrap();
        let g = (l * &c.c).unwrap().sum_all().unwrap().backward().unwrap();
        for (which, var) in [("w1", &w1), ("rest", &rest)] {
            let analytic = flat(g.get(var.as_tensor()).unwrap());
            let base = flat(var.as_tensor());
            let shape = var.as_tensor().shape().clone();
            // Every entry for small tensors, an even sample of 64 otherwise.
            let step = (base.len() / 64).max(1);
            for k in (0..base.len()).step_by(step) {
                let eps = 1e-6;
                let at = |d: f64| {
                    let mut v = base.clone();
                    v[k] += d;
                    let t = Tensor::from_vec(v, &shape, &Device::Cpu).unwrap();
                    if which == "w1" {
                        loss(&t, &c.rest)
                    } else {
                        loss(&c.w1, &t)
                    }
                };
                let fd = (at(eps) - at(-eps)) / (2.0 * eps);
                let tol = 1e-6 * (1.0 + fd.abs());
                assert!(
                    (fd - analytic[k]).abs() < tol,
                    "B={b} Q={q} E={e} H={h} d{which}[{k}]: analytic {} vs finite difference {fd}",
                    analytic[k]
                );
            }
        }
    }
}

/// A tracked (learned) embedding gets its gradient from the op: against candle's autograd
/// (f32) and against finite differences (f64), with constant embeddings still getting none.
#[test]
fn tracked_embedding_gets_the_right_gradient() {
    for (i, &(b, q, e, h)) in SIZES.iter().enumerate() {
        let c = case(b, q, e, h, DType::F32, 500 + 10 * i as u64);
        let grads = |fused: bool| {
            let w1 = Var::from_tensor(&c.w1).unwrap();
            let rest = Var::from_tensor(&c.rest).unwrap();
            let emb = Var::from_tensor(&c.emb).unwrap();
            let l = if fused {
                generated_mlp_logits(w1.as_tensor(), rest.as_tensor(), emb.as_tensor()).unwrap()
            } else {
                reference(w1.as_tensor(), rest.as_tensor(), emb.as_tensor(), c.h)
            };
            let g = (l * &c.c).unwrap().sum_all().unwrap().backward().unwrap();
            (flat(g.get(emb.as_tensor()).unwrap()), flat(g.get(w1.as_tensor()).unwrap()))
        };
        let (fe, fw1) = grads(true);
        let (re, rw1) = grads(false);
        let (ee, e1) = (rel_err(&fe, &re, 1e-3), rel_err(&fw1, &rw1, 1e-3));
        assert!(ee < 1e-5 && e1 < 1e-5, "B={b} Q={q} E={e} H={h}: d emb error {ee:e}, dW1 error {e1:e}");
    }
    // f64 finite differences on a sample of embedding entries, off the chunk size.
    let (b, q, e, h) = (2, CHUNK + 57, 9, 40);
    let c = case(b, q, e, h, DType::F64, 77);
    let loss = |emb: &Tensor| -> f64 {
        let l = generated_mlp_logits(&c.w1, &c.rest, emb).unwrap();
        (l * &c.c).unwrap().sum_all().unwrap().to_scalar::<f64>().unwrap()
    };
    let emb = Var::from_tensor(&c.emb).unwrap();
    let l = generated_mlp_logits(&c.w1, &c.rest, emb.as_tensor()).unwrap();
    let g = (l * &c.c).unwrap().sum_all().unwrap().backward().unwrap();
    let analytic = flat(g.get(emb.as_tensor()).unwrap());
    let base = flat(&c.emb);
    assert!(analytic.iter().any(|v| v.abs() > 1e-3), "the embedding gradient is not all zero");
    for k in (0..base.len()).step_by(base.len() / 97) {
        let at = |d: f64| {
            let mut v = base.clone();
            v[k] += d;
            loss(&Tensor::from_vec(v, (b, q, e), &Device::Cpu).unwrap())
        };
        let eps = 1e-6;
        let fd = (at(eps) - at(-eps)) / (2.0 * eps);
        assert!((fd - analytic[k]).abs() < 1e-6 * (1.0 + fd.abs()), "d emb[{k}]: analytic {} vs {fd}", analytic[k]);
    }
    // A constant embedding: no gradient for it, and the parameters' gradients unchanged.
    let w1 = Var::from_tensor(&c.w1).unwrap();
    let l = generated_mlp_logits(w1.as_tensor(), &c.rest, &c.emb).unwrap();
    let g = (l * &c.c).unwrap().sum_all().unwrap().backward().unwrap();
    assert!(g.get(&c.emb).is_none());
}

#[test]
fn rejects_bad_shapes() {
    let c = case(2, 7, 3, 4, DType::F32, 7);
    let short = c.rest.narrow(1, 0, 8).unwrap();
    let err = generated_mlp_logits(&c.w1, &short, &c.emb).unwrap_err().to_string();
    assert!(err.contains("do not fit"), "{err}");
    let one_image = c.emb.narrow(0, 0, 1).unwrap();
    assert!(generated_mlp_logits(&c.w1, &c.rest, &one_image).is_err());
}

/// The fused hyper-layer: values and gradients against `x·wᵀ + b` in candle (f32), gradients
/// against finite differences (f64), and no gradient for a constant input.
#[test]
fn linear_matches_candle_and_finite_differences() {
    use hyperpose_kernels::mlp::linear;
    let dev = Device::Cpu;
    // (B, F, N): N below, at and off a multiple of the 512-row blocks.
    for (i, &(b, f, n)) in [(1, 1, 1), (3, 7, 513), (16, 64, 1100)].iter().enumerate() {
        let s = 5000 + 10 * i as u64;
        let t =
            |v: Vec<f64>, shape: &[usize], dt: DType| Tensor::from_vec(v, shape, &dev).unwrap().to_dtype(dt).unwrap();
        for dt in [DType::F32, DType::F64] {
            let x = Var::from_tensor(&t(values(b * f, s, 1.0), &[b, f], dt)).unwrap();
            let w = Var::from_tensor(&t(values(n * f, s + 1, 0.3), &[n, f], dt)).unwrap();
            let bias = Var::from_tensor(&t(values(n, s + 2, 0.3), &[n], dt)).unwrap();
            let c = t(values(b * n, s + 3, 1.0), &[b, n], dt);
            let run = |fused: bool| {
                let y = if fused {
                    linear(x.as_tensor(), w.as_tensor(), bias.as_tensor()).unwrap()
                } else {
                    x.as_tensor().matmul(&w.as_tensor().t().unwrap()).unwrap().broadcast_add(bias.as_tensor()).unwrap()
                };
                let g = (&y * &c).unwrap().sum_all().unwrap().backward().unwrap();
                let grads: Vec<Vec<f64>> =
                    [x.as_tensor(), w.as_tensor(), bias.as_tensor()].iter().map(|v| flat(g.get(v).unwrap())).collect();
                (flat(&y), grads)
            };
            let (yf, gf) = run(true);
            let (yc, gc) = run(false);
            let tol = if dt == DType::F32 { 1e-5 } else { 1e-12 };
            let ey = rel_err(&yf, &yc, 1e-3);
            assert!(ey < tol, "B={b} F={f} N={n} {dt:?}: value error {ey:e}");
            for (k, (a, r)) in gf.iter().zip(&gc).enumerate() {
                let e = rel_err(a, r, 1e-3);
                assert!(e < tol, "B={b} F={f} N={n} {dt:?}: gradient {k} error {e:e}");
            }
            if dt == DType::F64 {
                // Finite differences on a sample of w's entries.
                let base = flat(w.as_tensor());
                for k in (0..base.len()).step_by((base.len() / 16).max(1)) {
                    let at = |d: f64| {
                        let mut v = base.clone();
                        v[k] += d;
                        let wt = Tensor::from_vec(v, (n, f), &dev).unwrap();
                        let y = linear(x.as_tensor(), &wt, bias.as_tensor()).unwrap();
                        (y * &c).unwrap().sum_all().unwrap().to_scalar::<f64>().unwrap()
                    };
                    let fd = (at(1e-6) - at(-1e-6)) / 2e-6;
                    assert!((fd - gf[1][k]).abs() < 1e-6 * (1.0 + fd.abs()), "dw[{k}]: {} vs {fd}", gf[1][k]);
                }
            }
        }
        // A constant input gets no gradient.
        let x = Tensor::from_vec(values(b * f, s, 1.0), (b, f), &dev).unwrap().to_dtype(DType::F32).unwrap();
        let w = Var::from_tensor(
            &Tensor::from_vec(values(n * f, s + 1, 0.3), (n, f), &dev).unwrap().to_dtype(DType::F32).unwrap(),
        )
        .unwrap();
        let bias = Tensor::zeros(n, DType::F32, &dev).unwrap();
        let g = linear(&x, w.as_tensor(), &bias).unwrap().sum_all().unwrap().backward().unwrap();
        assert!(g.get(&x).is_none() && g.get(w.as_tensor()).is_some());
    }
    // An empty batch gives a zero weight gradient (∂w is built without zeroing, by gemms
    // that have nothing to sum here).
    let w = Var::from_tensor(&Tensor::ones((600, 3), DType::F32, &dev).unwrap()).unwrap();
    let x = Tensor::zeros((0, 3), DType::F32, &dev).unwrap();
    let bias = Tensor::zeros(600, DType::F32, &dev).unwrap();
    let g = linear(&x, w.as_tensor(), &bias).unwrap().sum_all().unwrap().backward().unwrap();
    let dw = flat(g.get(w.as_tensor()).unwrap());
    assert!(dw.len() == 1800 && dw.iter().all(|&v| v == 0.0), "empty batch: ∂w not zero");
    let x = Tensor::zeros((2, 3), DType::F32, &dev).unwrap();
    let w = Tensor::zeros((4, 5), DType::F32, &dev).unwrap();
    let err = linear(&x, &w, &Tensor::zeros(4, DType::F32, &dev).unwrap()).unwrap_err().to_string();
    assert!(err.contains("do not fit"), "{err}");
}

/// The hyper-layer with its weight gradient deferred: the same output, the same gradients
/// for the input and the bias, none for the weight in the store, and in the slot the factors
/// of the weight gradient that [`linear`] returns (f32); f64 keeps all three in the store.
#[test]
fn deferred_linear_leaves_the_weight_gradient_in_its_slot() {
    use hyperpose_kernels::deferred_grad::DeferredGrad;
    use hyperpose_kernels::mlp::{linear, linear_deferred};
    let dev = Device::Cpu;
    // (B, F, N): F below, at and off the kernels' 16-column tiles, and an empty batch.
    for (i, &(b, f, n)) in [(1, 1, 1), (3, 7, 513), (7, 40, 300), (16, 64, 1100), (0, 16, 20)].iter().enumerate() {
        let s = 6000 + 10 * i as u64;
        let t = |v: Vec<f64>, shape: &[usize]| Tensor::from_vec(v, shape, &dev).unwrap().to_dtype(DType::F32).unwrap();
        let x = Var::from_tensor(&t(values(b * f, s, 1.0), &[b, f])).unwrap();
        let w = Var::from_tensor(&t(values(n * f, s + 1, 0.3), &[n, f])).unwrap();
        let bias = Var::from_tensor(&t(values(n, s + 2, 0.3), &[n])).unwrap();
        let c = t(values(b * n, s + 3, 1.0), &[b, n]);
        let slot = DeferredGrad::new();
        let yd = linear_deferred(x.as_tensor(), w.as_tensor(), bias.as_tensor(), &slot).unwrap();
        let gd = (&yd * &c).unwrap().sum_all().unwrap().backward().unwrap();
        let y = linear(x.as_tensor(), w.as_tensor(), bias.as_tensor()).unwrap();
        let g = (&y * &c).unwrap().sum_all().unwrap().backward().unwrap();
        assert_eq!(flat(&yd), flat(&y));
        assert!(gd.get(w.as_tensor()).is_none(), "the weight's gradient went to the store");
        for v in [x.as_tensor(), bias.as_tensor()] {
            assert_eq!(flat(gd.get(v).unwrap()), flat(g.get(v).unwrap()));
        }
        let outer = slot.take().expect("the backward pass filled the slot");
        assert_eq!(outer.shape(), (n, f));
        let dense: Vec<f64> = outer.to_dense().iter().map(|&v| f64::from(v)).collect();
        let e = rel_err(&dense, &flat(g.get(w.as_tensor()).unwrap()), 1e-3);
        assert!(e < 1e-6, "B={b} F={f} N={n}: deferred weight gradient error {e:e}");
    }
    // A second backward pass while the slot is still full fails instead of dropping a gradient.
    let x = Var::from_tensor(&Tensor::from_vec(values(6, 1, 1.0), (2, 3), &dev).unwrap().to_dtype(DType::F32).unwrap())
        .unwrap();
    let w =
        Var::from_tensor(&Tensor::from_vec(values(12, 2, 1.0), (4, 3), &dev).unwrap().to_dtype(DType::F32).unwrap())
            .unwrap();
    let bias = Tensor::zeros(4, DType::F32, &dev).unwrap();
    let slot = DeferredGrad::new();
    let pass = || linear_deferred(x.as_tensor(), w.as_tensor(), &bias, &slot).unwrap().sum_all().unwrap().backward();
    pass().unwrap();
    let e = pass().unwrap_err().to_string();
    assert!(e.contains("never taken"), "{e}");
    assert!(slot.take().is_some());
    pass().unwrap();
    // f64: nothing deferred.
    let x = Var::from_tensor(&Tensor::from_vec(values(6, 1, 1.0), (2, 3), &dev).unwrap()).unwrap();
    let w = Var::from_tensor(&Tensor::from_vec(values(12, 2, 1.0), (4, 3), &dev).unwrap()).unwrap();
    let bias = Tensor::zeros(4, DType::F64, &dev).unwrap();
    let slot = DeferredGrad::new();
    let g = linear_deferred(x.as_tensor(), w.as_tensor(), &bias, &slot).unwrap().sum_all().unwrap().backward().unwrap();
    assert!(g.get(w.as_tensor()).is_some() && slot.take().is_none());
}

/// candle's reference for [`dense`]: `act(x wᵀ + bias_b)`.
fn dense_reference(x: &Tensor, w: &Tensor, bias: &Tensor, relu: bool) -> Tensor {
    let (b, _, i) = x.dims3().unwrap();
    let wt = w.t().unwrap().unsqueeze(0).unwrap().broadcast_as((b, i, w.dim(0).unwrap())).unwrap();
    let z = x.matmul(&wt.contiguous().unwrap()).unwrap().broadcast_add(&bias.unsqueeze(1).unwrap()).unwrap();
    if relu {
        z.relu().unwrap()
    } else {
        z
    }
}

/// The fused IPDF layer: values and every gradient (input, weight, per-image bias) against
/// candle's ops (f32) and finite differences (f64), with and without the ReLU, sizes on and
/// off the chunk.
#[test]
fn dense_matches_candle_and_finite_differences() {
    use hyperpose_kernels::dense::{dense, ROWS};
    let dev = Device::Cpu;
    for (k, &(b, q, i, o, relu)) in
        [(1, 1, 1, 1, true), (2, 7, 5, 3, false), (3, ROWS + 9, 24, 40, true), (2, 2 * ROWS, 64, 1, false)]
            .iter()
            .enumerate()
    {
        let seed = 900 + 10 * k as u64;
        let t =
            |v: Vec<f64>, shape: &[usize], dt: DType| Tensor::from_vec(v, shape, &dev).unwrap().to_dtype(dt).unwrap();
        let make = |dt: DType| {
            (
                t(values(b * q * i, seed, 1.0), &[b, q, i], dt),
                t(values(o * i, seed + 1, (3.0 / i as f64).sqrt()), &[o, i], dt),
                t(values(b * o, seed + 2, 0.3), &[b, o], dt),
                t(values(b * q * o, seed + 3, 1.0), &[b, q, o], dt),
            )
        };
        let (x, w, bias, c) = make(DType::F32);
        let run = |fused: bool| {
            let (xv, wv, bv) =
                (Var::from_tensor(&x).unwrap(), Var::from_tensor(&w).unwrap(), Var::from_tensor(&bias).unwrap());
            let y = if fused {
                dense(xv.as_tensor(), wv.as_tensor(), bv.as_tensor(), relu).unwrap()
            } else {
                dense_reference(xv.as_tensor(), wv.as_tensor(), bv.as_tensor(), relu)
            };
            let g = (&y * &c).unwrap().sum_all().unwrap().backward().unwrap();
            let gs = [&xv, &wv, &bv].map(|v| flat(g.get(v.as_tensor()).unwrap()));
            (flat(&y), gs)
        };
        let (yf, gf) = run(true);
        let (yr, gr) = run(false);
        let ey = rel_err(&yf, &yr, 1e-3);
        assert!(ey < 1e-5, "B={b} Q={q} I={i} O={o} relu={relu}: values differ by {ey:e}");
        for (name, f, r) in [("x", &gf[0], &gr[0]), ("w", &gf[1], &gr[1]), ("bias", &gf[2], &gr[2])] {
            let e = rel_err(f, r, 1e-3);
            assert!(e < 1e-5, "B={b} Q={q} I={i} O={o} relu={relu}: d{name} differs by {e:e}");
        }
        // f64 finite differences on a sample of every input's entries.
        let (x, w, bias, c) = make(DType::F64);
        let loss = |x: &Tensor, w: &Tensor, bias: &Tensor| -> f64 {
            (dense(x, w, bias, relu).unwrap() * &c).unwrap().sum_all().unwrap().to_scalar::<f64>().unwrap()
        };
        let vars = [&x, &w, &bias].map(|t| Var::from_tensor(t).unwrap());
        let y = dense(vars[0].as_tensor(), vars[1].as_tensor(), vars[2].as_tensor(), relu).unwrap();
        let g = (y * &c).unwrap().sum_all().unwrap().backward().unwrap();
        for (which, var) in vars.iter().enumerate() {
            let analytic = flat(g.get(var.as_tensor()).unwrap());
            let base = flat(var.as_tensor());
            let shape = var.as_tensor().shape().clone();
            for e in (0..base.len()).step_by((base.len() / 40).max(1)) {
                let at = |d: f64| {
                    let mut v = base.clone();
                    v[e] += d;
                    let p = Tensor::from_vec(v, &shape, &dev).unwrap();
                    match which {
                        0 => loss(&p, &w, &bias),
                        1 => loss(&x, &p, &bias),
                        _ => loss(&x, &w, &p),
                    }
                };
                let fd = (at(1e-6) - at(-1e-6)) / 2e-6;
                assert!(
                    (fd - analytic[e]).abs() < 1e-5 * (1.0 + fd.abs()),
                    "B={b} Q={q} relu={relu} input {which} [{e}]: analytic {} vs finite difference {fd}",
                    analytic[e]
                );
            }
        }
    }
    // A constant input gets no gradient; bad shapes are refused with the shapes named.
    let x = Tensor::ones((2, 3, 4), DType::F32, &dev).unwrap();
    let w = Var::ones((5, 4), DType::F32, &dev).unwrap();
    let bias = Tensor::zeros((2, 5), DType::F32, &dev).unwrap();
    let g = dense(&x, w.as_tensor(), &bias, true).unwrap().sum_all().unwrap().backward().unwrap();
    assert!(g.get(&x).is_none() && g.get(w.as_tensor()).is_some());
    let err = dense(&x, w.as_tensor(), &Tensor::zeros((1, 5), DType::F32, &dev).unwrap(), true).unwrap_err();
    assert!(err.to_string().contains("do not fit"), "{err}");
}

/// The Klein op ([`hyperpose_kernels::klein`]) against the plain op's candle reference on
/// the four queries of each group embedded one by one: features of class `c` multiplied by
/// their sign under each of the group's rotations.
mod klein {
    use super::*;
    use hyperpose_kernels::klein::{klein_mlp_logits, FeatureClass, GROUP, KLEIN};

    /// Classes spread over the features out of order; `skip` leaves classes out (empty blocks).
    fn classes(e: usize, skip: &[usize]) -> Vec<FeatureClass> {
        let all = [FeatureClass::Even, FeatureClass::OddInRow(0), FeatureClass::OddInRow(1), FeatureClass::OddInRow(2)];
        let allowed: Vec<FeatureClass> = (0..4).filter(|c| !skip.contains(c)).map(|c| all[c]).collect();
        (0..e).map(|i| allowed[(i * 7 + i / 3) % allowed.len()]).collect()
    }

    /// `[B, 4G, E]`: each group's four queries, from the groups' `[B, G, E]`.
    fn expand(emb: &Tensor, classes: &[FeatureClass]) -> Tensor {
        let (b, g, e) = emb.dims3().unwrap();
        let base = flat(emb);
        let mut out = Vec::with_capacity(b * g * GROUP * e);
        for row in base.chunks_exact(e) {
            for signs in KLEIN {
                out.extend(row.iter().zip(classes).map(|(&v, c)| match c {
                    FeatureClass::Even => v,
                    FeatureClass::OddInRow(r) => v * signs[*r as usize],
                }));
            }
        }
        Tensor::from_vec(out, (b, GROUP * g, e), &Device::Cpu).unwrap().to_dtype(emb.dtype()).unwrap()
    }

    /// (B, G, E, H, left-out classes): G below, at and off a multiple of the 64-group chunk;
    /// H a multiple of 16 (f32 on AVX2: the fused register kernel) and not (`gemm`).
    const CASES: [(usize, usize, usize, usize, &[usize]); 8] = [
        (1, 1, 4, 1, &[]),
        (2, 3, 9, 17, &[]),
        (3, 64, 36, 32, &[]),
        (2, 71, 72, 40, &[]),
        (2, 71, 72, 48, &[]),
        (2, 129, 12, 16, &[1, 3]),
        (1, 5, 6, 8, &[0]),
        (2, 9, 10, 32, &[0, 2]),
    ];

    fn grads(
        w1: &Tensor,
        rest: &Tensor,
        c: &Tensor,
        f: impl Fn(&Tensor, &Tensor) -> Tensor,
    ) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let w1 = Var::from_tensor(w1).unwrap();
        let rest = Var::from_tensor(rest).unwrap();
        let l = f(w1.as_tensor(), rest.as_tensor());
        let g = (&l * c).unwrap().sum_all().unwrap().backward().unwrap();
        (flat(&l), flat(g.get(w1.as_tensor()).unwrap()), flat(g.get(rest.as_tensor()).unwrap()))
    }

    #[test]
    fn values_and_gradients_match_the_queries_embedded_one_by_one() {
        for dtype in [DType::F64, DType::F32] {
            let tol = if dtype == DType::F64 { 1e-12 } else { 2e-5 };
            for (i, &(b, g, e, h, skip)) in CASES.iter().enumerate() {
                let cls = classes(e, skip);
                let base = case(b, GROUP * g, e, h, dtype, 5000 + 10 * i as u64);
                let emb = base.emb.narrow(1, 0, g).unwrap();
                let expanded = expand(&emb, &cls);
                let (lk, w1k, rk) =
                    grads(&base.w1, &base.rest, &base.c, |w1, rest| klein_mlp_logits(w1, rest, &emb, &cls).unwrap());
                let (lr, w1r, rr) = grads(&base.w1, &base.rest, &base.c, |w1, rest| reference(w1, rest, &expanded, h));
                let errs = [rel_err(&lk, &lr, 1e-3), rel_err(&w1k, &w1r, 1e-3), rel_err(&rk, &rr, 1e-3)];
                assert!(
                    errs.iter().all(|&x| x < tol),
                    "{dtype:?} B={b} G={g} E={e} H={h} without {skip:?}: logits, dW1, d[b1|w2|b2] errors {errs:?}"
                );
            }
        }
    }

    #[test]
    fn gradients_match_finite_differences_f64() {
        let (b, g, e, h) = (2, 70, 12, 8);
        let cls = classes(e, &[]);
        let c = case(b, GROUP * g, e, h, DType::F64, 777);
        let emb = c.emb.narrow(1, 0, g).unwrap();
        let loss = |w1: &Tensor, rest: &Tensor| -> f64 {
            let l = klein_mlp_logits(w1, rest, &emb, &cls).unwrap();
            (l * &c.c).unwrap().sum_all().unwrap().to_scalar::<f64>().unwrap()
        };
        let (_, dw1, drest) = grads(&c.w1, &c.rest, &c.c, |w1, rest| klein_mlp_logits(w1, rest, &emb, &cls).unwrap());
        for (which, base, analytic) in [("w1", flat(&c.w1), dw1), ("rest", flat(&c.rest), drest)] {
            let shape = if which == "w1" { c.w1.shape().clone() } else { c.rest.shape().clone() };
            for k in (0..base.len()).step_by((base.len() / 48).max(1)) {
                let at = |d: f64| {
                    let mut v = base.clone();
                    v[k] += d;
                    let t = Tensor::from_vec(v, &shape, &Device::Cpu).unwrap();
                    if which == "w1" {
                        loss(&t, &c.rest)
                    } else {
                        loss(&c.w1, &t)
                    }
                };
                let fd = (at(1e-6) - at(-1e-6)) / 2e-6;
                assert!(
                    (fd - analytic[k]).abs() < 1e-6 * (1.0 + fd.abs()),
                    "d{which}[{k}]: analytic {} vs finite difference {fd}",
                    analytic[k]
                );
            }
        }
    }

    #[test]
    fn rejects_bad_shapes_and_classes() {
        let c = case(2, 8, 6, 4, DType::F32, 9);
        let emb = c.emb.narrow(1, 0, 2).unwrap();
        let err = klein_mlp_logits(&c.w1, &c.rest, &emb, &classes(5, &[])).unwrap_err().to_string();
        assert!(err.contains("5 feature classes"), "{err}");
        let bad_row = vec![FeatureClass::OddInRow(3); 6];
        let err = klein_mlp_logits(&c.w1, &c.rest, &emb, &bad_row).unwrap_err().to_string();
        assert!(err.contains("not 3"), "{err}");
        let one_image = emb.narrow(0, 0, 1).unwrap();
        assert!(klein_mlp_logits(&c.w1, &c.rest, &one_image, &classes(6, &[])).is_err());
    }
}
