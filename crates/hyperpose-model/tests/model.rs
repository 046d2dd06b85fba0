//! Model behaviour: torchvision weights, densities, the fused CPU path, architecture errors.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use hyperpose_model::embedding::EmbeddingConfig;
use hyperpose_model::{BackboneKind, HeadConfig, Model, ModelConfig, ModelError, BACKBONE_PREFIX, FEATURE_NORM};
use so3_grid::HopfGrid;

fn small(head: HeadConfig, embedding: EmbeddingConfig) -> ModelConfig {
    ModelConfig {
        backbone: BackboneKind::Resnet18,
        imagenet_normalize: true,
        head,
        embedding,
        ..ModelConfig::default()
    }
}

fn images(b: usize, size: usize, seed: u64) -> Tensor {
    let n = b * 3 * size * size;
    let v: Vec<f32> = (0..n).map(|i| (((i as u64 + seed) * 2_654_435_761) % 997) as f32 / 997.0).collect();
    Tensor::from_vec(v, (b, 3, size, size), &Device::Cpu).unwrap()
}

fn tmp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("hyperpose-model-test-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn torchvision_named_checkpoint_reproduces_saved_outputs() {
    let cfg = small(HeadConfig::Hyper { hidden: 16 }, EmbeddingConfig::default());
    let source = Model::new(&cfg, &Device::Cpu, 1).unwrap();
    let x = images(2, 32, 0);
    // Give the running statistics non-default values, as a trained network has.
    source.features_t(&x, true).unwrap();
    let saved = source.features(&x).unwrap();
    // Export the trunk with torchvision's names, plus what torchvision files also hold.
    let mut file: HashMap<String, Tensor> = HashMap::new();
    for (name, p) in source.params().iter() {
        if let Some(tv) = name.strip_prefix(BACKBONE_PREFIX) {
            file.insert(tv.to_string(), p.var.as_tensor().clone());
            if tv.ends_with("running_var") {
                let nbt = tv.replace("running_var", "num_batches_tracked");
                file.insert(nbt, Tensor::new(&[7i64], &Device::Cpu).unwrap().squeeze(0).unwrap());
            }
        }
    }
    assert!(file.contains_key("layer1.0.conv1.weight") && file.contains_key("layer2.0.downsample.1.running_mean"));
    file.insert("fc.weight".into(), Tensor::zeros((1000, 512), DType::F32, &Device::Cpu).unwrap());
    file.insert("fc.bias".into(), Tensor::zeros(1000, DType::F32, &Device::Cpu).unwrap());
    let dir = tmp("tv");
    let path = dir.join("resnet18.safetensors");
    candle_core::safetensors::save(&file, &path).unwrap();

    let target = Model::new(&cfg, &Device::Cpu, 2).unwrap();
    let before = target.features(&x).unwrap();
    let differs = (&before - &saved).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    assert!(differs > 1e-3, "different seeds should give different features");
    target.load_backbone_weights(&path).unwrap();
    let after = target.features(&x).unwrap();
    let err = (&after - &saved).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    assert!(err < 1e-6, "loaded backbone differs by {err}");

    // The same file into a ResNet-34 names the file and the first missing tensor.
    let r34 = Model::new(&ModelConfig { backbone: BackboneKind::Resnet34, ..cfg.clone() }, &Device::Cpu, 0).unwrap();
    let e = r34.load_backbone_weights(&path).unwrap_err();
    assert!(matches!(e, ModelError::MissingTensor { .. }), "{e}");
    let msg = e.to_string();
    assert!(msg.contains("resnet18.safetensors") && msg.contains("layer1.2."), "{msg}");
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn checkpoint_of_another_architecture_names_the_tensor() {
    let dir = tmp("arch");
    let path = dir.join("weights.safetensors");
    let a = Model::new(&small(HeadConfig::Hyper { hidden: 16 }, EmbeddingConfig::default()), &Device::Cpu, 0).unwrap();
    a.save_weights(&path).unwrap();
    let b = Model::new(&small(HeadConfig::Hyper { hidden: 8 }, EmbeddingConfig::default()), &Device::Cpu, 0).unwrap();
    let e = b.load_weights(&path).unwrap_err().to_string();
    assert!(e.contains("weights.safetensors") && e.contains("head.") && e.contains("shape"), "{e}");
    let c = Model::new(&small(HeadConfig::Ipdf { width: 16, layers: 2 }, EmbeddingConfig::default()), &Device::Cpu, 0)
        .unwrap();
    let e = c.load_weights(&path).unwrap_err().to_string();
    assert!(e.contains("weights.safetensors") && e.contains("head."), "{e}");
    // A round trip into the same architecture restores the outputs exactly.
    let d = Model::new(&small(HeadConfig::Hyper { hidden: 16 }, EmbeddingConfig::default()), &Device::Cpu, 9).unwrap();
    d.load_weights(&path).unwrap();
    let x = images(1, 32, 3);
    let (fa, fd) = (a.features(&x).unwrap(), d.features(&x).unwrap());
    assert_eq!(fa.to_vec2::<f32>().unwrap(), fd.to_vec2::<f32>().unwrap());
    let garbage = dir.join("garbage.safetensors");
    std::fs::write(&garbage, b"not a safetensors file").unwrap();
    let e = d.load_weights(&garbage).unwrap_err().to_string();
    assert!(e.contains("garbage.safetensors"), "{e}");
    std::fs::remove_dir_all(dir).unwrap();
}

fn check_density(cfg: &ModelConfig) {
    let model = Model::new(cfg, &Device::Cpu, 5).unwrap();
    let grid = HopfGrid::new(1).unwrap();
    let x = images(2, 32, 11);
    let log_p = model.log_density_on_grid(&x, &grid).unwrap();
    assert_eq!(log_p.len(), 2);
    for lp in &log_p {
        assert_eq!(lp.len(), grid.len());
        let total: f64 = lp.iter().map(|&l| (l as f64).exp() * grid.cell_volume()).sum();
        assert!((total - 1.0).abs() < 1e-4, "density integrates to {total}");
    }
    // Fast path (if any) equals the plain candle path.
    let f = model.features(&x).unwrap();
    let rot = grid.rotations_row_major_f32();
    let fast = model.logits_at(&f, &rot).unwrap();
    let on_grid = model.logits_on_grid(&f, &grid, &rot).unwrap();
    let slow = model.logits_at_generic(&f, &rot).unwrap();
    let mut spread = 0f32;
    for ((a, g), b) in fast.iter().zip(&on_grid).zip(&slow) {
        for (x, y) in g.iter().zip(b) {
            assert!((x - y).abs() < 1e-4 * (1.0 + y.abs()), "grid kernel {x} vs candle {y}");
        }
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() < 1e-4 * (1.0 + y.abs()), "fast {x} vs candle {y}");
        }
        let (lo, hi) = b.iter().fold((f32::MAX, f32::MIN), |(l, h), &v| (l.min(v), h.max(v)));
        spread = spread.max(hi - lo);
    }
    assert!(spread > 1e-4, "logits are constant over the grid: the comparison would be vacuous");
    // Exact evaluation at grid points agrees with the grid values.
    let one = x.narrow(0, 0, 1).unwrap();
    let idx = [0usize, 17, 300, 575];
    let at: Vec<_> = idx.iter().map(|&i| grid.rotation(i)).collect();
    let exact = model.log_density_at(&one, &at, &grid).unwrap();
    for (k, &i) in idx.iter().enumerate() {
        assert!((exact[k] - log_p[0][i]).abs() < 1e-3, "at {i}: {} vs {}", exact[k], log_p[0][i]);
    }
    // The combined call gives the same numbers for every image.
    let both = model.log_density_on_grid_and_at(&x, &grid, &[at.clone(), at[..2].to_vec()]).unwrap();
    assert_eq!(both.len(), 2);
    for (b, (g, a)) in both.iter().enumerate() {
        assert_eq!(g, &log_p[b]);
        for (k, v) in a.iter().enumerate() {
            assert!((v - log_p[b][idx[k]]).abs() < 1e-3, "image {b}, rotation {k}: {v} vs {}", log_p[b][idx[k]]);
        }
    }
}

#[test]
fn density_normalised_and_fast_path_matches_candle_hyper_positional() {
    check_density(&small(HeadConfig::Hyper { hidden: 32 }, EmbeddingConfig::default()));
}

#[test]
fn density_normalised_siren_gaussian_and_ipdf() {
    check_density(&small(
        HeadConfig::Hyper { hidden: 16 },
        EmbeddingConfig::Siren { features: 24, omega_0: 30.0, bias: 1.0 },
    ));
    check_density(&small(
        HeadConfig::Hyper { hidden: 16 },
        EmbeddingConfig::Gaussian { features: 16, sigma: 2.0, seed: 1 },
    ));
    check_density(&small(HeadConfig::Ipdf { width: 16, layers: 2 }, EmbeddingConfig::Wigner { max_degree: 2 }));
}

#[test]
fn density_normalised_with_a_concatenated_embedding() {
    let parts = vec![
        EmbeddingConfig::Wigner { max_degree: 2 },
        EmbeddingConfig::Positional { frequencies: 1, form: hyperpose_model::PositionalFormConfig::Paper },
    ];
    let cfg = small(HeadConfig::Hyper { hidden: 16 }, EmbeddingConfig::Concat { parts });
    assert_eq!(cfg.embedding.dim(), 35 + 18);
    check_density(&cfg);
    // A learnable or nested part is refused when the model is built.
    for bad in [
        EmbeddingConfig::Siren { features: 8, omega_0: 30.0, bias: 1.0 },
        EmbeddingConfig::Concat { parts: vec![EmbeddingConfig::default()] },
    ] {
        let cfg = small(HeadConfig::Hyper { hidden: 16 }, EmbeddingConfig::Concat { parts: vec![bad] });
        let Err(err) = Model::new(&cfg, &Device::Cpu, 0) else { panic!("a {cfg:?} part was accepted") };
        let err = err.to_string();
        assert!(err.contains("concat part 0"), "{err}");
    }
    let empty = small(HeadConfig::Hyper { hidden: 16 }, EmbeddingConfig::Concat { parts: vec![] });
    assert!(Model::new(&empty, &Device::Cpu, 0).is_err());
}

#[test]
fn hypernetwork_starts_near_the_uniform_loss() {
    let model =
        Model::new(&small(HeadConfig::Hyper { hidden: 256 }, EmbeddingConfig::default()), &Device::Cpu, 0).unwrap();
    let x = images(4, 32, 1);
    let q = 512;
    let rots: Vec<[f32; 9]> = so3_grid::uniform_rotations(3, 4 * q).iter().map(so3_grid::to_row_major_f32).collect();
    let loss = model.loss(&x, &rots).unwrap().to_scalar::<f32>().unwrap() as f64;
    let uniform = (q as f64).ln();
    assert!((loss - uniform).abs() < 1.5, "initial loss {loss}, uniform {uniform}");
}

#[test]
fn prepared_image_gives_the_same_logits_as_the_plain_entry_points() {
    // Hypernetwork (cached MLP), and IPDF (no MLP: the generic path).
    for cfg in [
        small(HeadConfig::Hyper { hidden: 24 }, EmbeddingConfig::default()),
        small(HeadConfig::Ipdf { width: 16, layers: 2 }, EmbeddingConfig::default()),
    ] {
        let model = Model::new(&cfg, &Device::Cpu, 3).unwrap();
        let grid = HopfGrid::new(2).unwrap();
        let rot = grid.rotations_row_major_f32();
        let x = images(2, 32, 4);
        let f = model.features(&x).unwrap();
        let one = f.narrow(0, 1, 1).unwrap();
        let prepared = model.prepare(&one).unwrap();
        assert_eq!(prepared.mlp().is_some(), matches!(cfg.head, HeadConfig::Hyper { .. }));
        let slow = model.logits_at_generic(&one, &rot).unwrap().swap_remove(0);
        let on_grid = model.prepared_logits_on_grid(&prepared, &grid, &rot).unwrap();
        let queries = &rot[100..130];
        let at = model.prepared_logits_at(&prepared, queries).unwrap();
        assert_eq!(at, model.logits_at(&one, queries).unwrap().swap_remove(0));
        for (i, (a, b)) in on_grid.iter().zip(&slow).enumerate() {
            assert!((a - b).abs() < 1e-4 * (1.0 + b.abs()), "grid index {i}: {a} vs {b}");
        }
        for (k, a) in at.iter().enumerate() {
            assert!((a - slow[100 + k]).abs() < 1e-4 * (1.0 + slow[100 + k].abs()));
        }
        let (lo, hi) = slow.iter().fold((f32::MAX, f32::MIN), |(l, h), &v| (l.min(v), h.max(v)));
        assert!(hi - lo > 1e-4, "constant logits: the comparison would be vacuous");
        // Bad input: two images, or rotations that are not the grid's.
        assert!(model.prepare(&f).is_err());
        assert!(model.prepared_logits_on_grid(&prepared, &grid, &rot[1..]).is_err());
    }
}

/// A learned SIREN embedding trains on the fused generated-MLP op: the same loss and the same
/// gradients (SIREN weights included) as candle's ops.
#[test]
fn siren_head_gradients_match_on_the_fused_op() {
    let queries: Vec<[f32; 9]> =
        so3_grid::uniform_rotations(5, 2 * 300).iter().map(so3_grid::to_row_major_f32).collect();
    let features = Tensor::from_vec(
        (0..2 * 512).map(|i| (i * 37 % 101) as f32 / 50.0 - 1.0).collect::<Vec<f32>>(),
        (2, 512),
        &Device::Cpu,
    )
    .unwrap();
    let grads = |kernels: hyperpose_model::Kernels| {
        let cfg = ModelConfig {
            kernels,
            ..small(HeadConfig::Hyper { hidden: 32 }, EmbeddingConfig::Siren { features: 24, omega_0: 30.0, bias: 1.0 })
        };
        let model = Model::new(&cfg, &Device::Cpu, 3).unwrap();
        let l = model.logits(&features, &queries).unwrap();
        let w: Vec<f32> = (0..2 * 300).map(|i| ((i * 13 % 29) as f32 / 14.0) - 1.0).collect();
        let loss = (l * Tensor::from_vec(w, (2, 300), &Device::Cpu).unwrap()).unwrap().sum_all().unwrap();
        let g = loss.backward().unwrap();
        let get = |name: &str| -> Vec<f32> {
            let (_, p) = model.params().iter().find(|(n, _)| n.as_str() == name).unwrap();
            g.get(p.var.as_tensor()).unwrap().flatten_all().unwrap().to_vec1().unwrap()
        };
        (loss.to_scalar::<f32>().unwrap(), get("embedding.siren.weight"), get("embedding.siren.bias"))
    };
    let (lf, wf, bf) = grads(hyperpose_model::Kernels::Fused);
    let (lc, wc, bc) = grads(hyperpose_model::Kernels::Candle);
    assert!((lf - lc).abs() <= 1e-4 * lc.abs().max(1.0), "loss {lf} (fused) vs {lc} (candle)");
    for (name, f, c) in [("weight", &wf, &wc), ("bias", &bf, &bc)] {
        let scale = c.iter().fold(1e-12f32, |m, v| m.max(v.abs()));
        let worst = f.iter().zip(c).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max) / scale;
        assert!(scale > 1e-6 && worst < 1e-4, "SIREN {name} gradient: relative difference {worst:e} (scale {scale:e})");
    }
}

/// Klein-group queries ([`hyperpose_model::queries::make_klein_queries`]): each group is one
/// rotation with two rows negated three ways, the ground truth is the last query, and the
/// model's Klein path (the first layer once per group) gives the logits and every head
/// gradient of the same queries embedded one by one, with the fused kernels and with candle's,
/// for a positional encoding and for Wigner-D features.
#[test]
fn klein_queries_give_the_logits_and_gradients_of_the_queries_one_by_one() {
    use hyperpose_kernels::klein::{klein_turn, GROUP, KLEIN};
    use hyperpose_model::queries::{klein_groups, make_klein_queries};
    let gts: Vec<[f32; 9]> = so3_grid::uniform_rotations(8, 3).iter().map(so3_grid::to_row_major_f32).collect();
    let q = 203;
    let groups = klein_groups(q);
    assert_eq!(groups, 50);
    let queries: Vec<[f32; 9]> =
        gts.iter().enumerate().flat_map(|(b, gt)| make_klein_queries(4, 9, b, q, gt)).collect();
    assert_eq!(queries.len(), 3 * q);
    for (image, gt) in queries.chunks_exact(q).zip(&gts) {
        assert_eq!(image.last(), Some(gt));
        for group in image[..GROUP * groups].chunks_exact(GROUP) {
            for (r, signs) in group.iter().zip(KLEIN) {
                assert_eq!(*r, klein_turn(&group[0], &signs));
            }
        }
        for r in image {
            let m = nalgebra::Matrix3::from_row_slice(&r.map(|v| v as f64));
            assert!(
                (m.determinant() - 1.0).abs() < 1e-5
                    && (m * m.transpose() - nalgebra::Matrix3::identity()).norm() < 1e-5
            );
        }
    }
    // Uniform queries average to the zero matrix; 600 of them within ±4σ (σ = 1/√(3·600)).
    let mean: Vec<f64> =
        (0..9).map(|i| queries.iter().map(|r| r[i] as f64).sum::<f64>() / queries.len() as f64).collect();
    assert!(mean.iter().all(|m| m.abs() < 4.0 / (3.0 * 600.0f64).sqrt()), "mean query {mean:?}");

    let features = Tensor::from_vec(
        (0..3 * 512).map(|i| (i * 37 % 101) as f64 / 50.0 - 1.0).collect::<Vec<f64>>(),
        (3, 512),
        &Device::Cpu,
    )
    .unwrap();
    // The positional encoding's classes are worked out by hand, the Wigner-D features' probed.
    for embedding in [EmbeddingConfig::default(), EmbeddingConfig::Wigner { max_degree: 2 }] {
        let run = |kernels: hyperpose_model::Kernels, groups: usize| {
            let cfg = ModelConfig {
                kernels,
                precision: hyperpose_model::Precision::F64,
                ..small(HeadConfig::Hyper { hidden: 24 }, embedding.clone())
            };
            let model = Model::new(&cfg, &Device::Cpu, 6).unwrap();
            let l = model.logits_klein(&features, &queries, groups).unwrap();
            let logits: Vec<f64> = l.flatten_all().unwrap().to_vec1().unwrap();
            let w: Vec<f64> = (0..3 * q).map(|i| ((i * 7 % 31) as f64 / 15.0) - 1.0).collect();
            let g = (l * Tensor::from_vec(w, (3, q), &Device::Cpu).unwrap())
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let grads: Vec<Vec<f64>> = model
                .params()
                .iter()
                .filter(|(n, _)| n.starts_with("head."))
                .map(|(_, p)| g.get(p.var.as_tensor()).unwrap().flatten_all().unwrap().to_vec1().unwrap())
                .collect();
            (logits, grads)
        };
        let rel = |a: &[f64], b: &[f64]| {
            let scale = b.iter().fold(1e-12f64, |m, v| m.max(v.abs()));
            a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0f64, f64::max) / scale
        };
        // Groups only, no lone query after them (scoring rather than training).
        let cfg = ModelConfig {
            precision: hyperpose_model::Precision::F64,
            ..small(HeadConfig::Hyper { hidden: 24 }, embedding.clone())
        };
        let model = Model::new(&cfg, &Device::Cpu, 6).unwrap();
        // Else the comparisons below would hold trivially: both sides one by one.
        assert!(model.embedding().klein_classes().is_some(), "{embedding:?} has no Klein classes");
        let only_groups: Vec<[f32; 9]> =
            queries.chunks_exact(q).flat_map(|image| image[..GROUP * groups].to_vec()).collect();
        let k: Vec<f64> =
            model.logits_klein(&features, &only_groups, groups).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let p: Vec<f64> = model.logits(&features, &only_groups).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(k.len(), 3 * GROUP * groups);
        assert!(rel(&k, &p) < 1e-12, "{embedding:?}, groups only: logits differ by {:e}", rel(&k, &p));
        let (lp, gp) = run(hyperpose_model::Kernels::Fused, 0);
        for (kernels, name) in
            [(hyperpose_model::Kernels::Fused, "fused"), (hyperpose_model::Kernels::Candle, "candle")]
        {
            let (lk, gk) = run(kernels, groups);
            assert!(rel(&lk, &lp) < 1e-12, "{embedding:?}, {name}: logits differ by {:e}", rel(&lk, &lp));
            assert!(gk.len() >= 4);
            for (k, p) in gk.iter().zip(&gp) {
                assert!(rel(k, p) < 1e-10, "{embedding:?}, {name}: a head gradient differs by {:e}", rel(k, p));
            }
        }
    }
}

/// The IPDF head trains on the fused dense op: the same logits and the same gradient for
/// every head parameter as candle's ops.
#[test]
fn ipdf_head_gradients_match_on_the_fused_op() {
    let queries: Vec<[f32; 9]> =
        so3_grid::uniform_rotations(6, 3 * 300).iter().map(so3_grid::to_row_major_f32).collect();
    let features = Tensor::from_vec(
        (0..3 * 512).map(|i| (i * 41 % 103) as f32 / 51.0 - 1.0).collect::<Vec<f32>>(),
        (3, 512),
        &Device::Cpu,
    )
    .unwrap();
    let run = |kernels: hyperpose_model::Kernels| {
        let cfg =
            ModelConfig { kernels, ..small(HeadConfig::Ipdf { width: 48, layers: 3 }, EmbeddingConfig::default()) };
        let model = Model::new(&cfg, &Device::Cpu, 4).unwrap();
        let l = model.logits(&features, &queries).unwrap();
        let logits: Vec<f32> = l.flatten_all().unwrap().to_vec1().unwrap();
        let w: Vec<f32> = (0..3 * 300).map(|i| ((i * 7 % 31) as f32 / 15.0) - 1.0).collect();
        let g =
            (l * Tensor::from_vec(w, (3, 300), &Device::Cpu).unwrap()).unwrap().sum_all().unwrap().backward().unwrap();
        let grads: Vec<(String, Vec<f32>)> = model
            .params()
            .iter()
            .filter(|(n, _)| n.starts_with("head."))
            .map(|(n, p)| (n.clone(), g.get(p.var.as_tensor()).unwrap().flatten_all().unwrap().to_vec1().unwrap()))
            .collect();
        (logits, grads)
    };
    let (lf, gf) = run(hyperpose_model::Kernels::Fused);
    let (lc, gc) = run(hyperpose_model::Kernels::Candle);
    let rel = |a: &[f32], b: &[f32]| {
        let scale = b.iter().fold(1e-12f32, |m, v| m.max(v.abs()));
        a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max) / scale
    };
    assert!(rel(&lf, &lc) < 1e-5, "logits differ by {:e}", rel(&lf, &lc));
    assert_eq!(gf.len(), gc.len());
    assert!(gf.len() >= 8, "every head layer has a weight and a bias: {}", gf.len());
    for ((n, f), (_, c)) in gf.iter().zip(&gc) {
        assert!(rel(f, c) < 1e-4, "{n}: gradients differ by {:e}", rel(f, c));
    }
}

/// An f64 model starts from exactly the f32 model's weights (same seed), evaluates through
/// every density path (which run in f32), and gives the f32 model's densities.
#[test]
fn f64_model_starts_from_the_f32_weights_and_evaluates_like_it() {
    let heads = [
        (HeadConfig::Hyper { hidden: 16 }, EmbeddingConfig::default()),
        (HeadConfig::Ipdf { width: 16, layers: 2 }, EmbeddingConfig::default()),
        (HeadConfig::Hyper { hidden: 16 }, EmbeddingConfig::Siren { features: 24, omega_0: 30.0, bias: 1.0 }),
    ];
    for (head, emb) in heads {
        let single = small(head.clone(), emb.clone());
        let double = ModelConfig { precision: hyperpose_model::Precision::F64, ..single.clone() };
        let (a, b) = (Model::new(&single, &Device::Cpu, 3).unwrap(), Model::new(&double, &Device::Cpu, 3).unwrap());
        for ((na, pa), (nb, pb)) in a.params().iter().zip(b.params().iter()) {
            assert_eq!(na, nb);
            assert_eq!(pb.var.dtype(), DType::F64, "{nb}");
            let back = pb.var.as_tensor().to_dtype(DType::F32).unwrap().flatten_all().unwrap();
            assert_eq!(
                back.to_vec1::<f32>().unwrap(),
                pa.var.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap()
            );
        }
        check_density(&double);
        let grid = HopfGrid::new(1).unwrap();
        let x = images(2, 32, 4);
        let (la, lb) = (a.log_density_on_grid(&x, &grid).unwrap(), b.log_density_on_grid(&x, &grid).unwrap());
        let worst = la.iter().flatten().zip(lb.iter().flatten()).map(|(p, q)| (p - q).abs()).fold(0f32, f32::max);
        assert!(worst < 1e-3, "{head:?}: f32 and f64 densities differ by {worst}");
    }
}

/// A narrower trunk has `8 · width` features and trains; a torchvision-width checkpoint does
/// not load into it, and the error names the tensor.
#[test]
fn narrow_backbone_has_fewer_features_and_refuses_full_width_weights() {
    let full = small(HeadConfig::Hyper { hidden: 16 }, EmbeddingConfig::default());
    let narrow = ModelConfig { backbone_width: 16, ..full.clone() };
    let m = Model::new(&narrow, &Device::Cpu, 0).unwrap();
    let x = images(2, 32, 1);
    assert_eq!(m.features(&x).unwrap().dims(), &[2, 128]);
    let few = m.params().trainable_count();
    let many = Model::new(&full, &Device::Cpu, 0).unwrap().params().trainable_count();
    assert!(few * 8 < many, "{few} parameters at width 16 against {many} at 64");
    let q: Vec<[f32; 9]> = so3_grid::uniform_rotations(1, 2 * 8).iter().map(so3_grid::to_row_major_f32).collect();
    let loss = m.loss(&x, &q).unwrap();
    let g = loss.backward().unwrap();
    assert!(m.params().trainable().iter().all(|(_, v)| g.get(v.as_tensor()).is_some()), "every parameter trains");
    let dir = tmp("narrow");
    let path = dir.join("weights.safetensors");
    Model::new(&full, &Device::Cpu, 0).unwrap().save_weights(&path).unwrap();
    let e = m.load_weights(&path).unwrap_err().to_string();
    assert!(e.contains("weights.safetensors") && e.contains("backbone.") && e.contains("shape"), "{e}");
    std::fs::remove_dir_all(dir).unwrap();
}

/// Per-column mean and biased variance of a `[B, F]` matrix.
fn column_stats(x: &[Vec<f32>]) -> Vec<(f64, f64)> {
    let n = x.len() as f64;
    (0..x[0].len())
        .map(|j| {
            let m = x.iter().map(|r| r[j] as f64).sum::<f64>() / n;
            (m, x.iter().map(|r| (r[j] as f64 - m).powi(2)).sum::<f64>() / n)
        })
        .collect()
}

#[test]
fn feature_norm_standardises_with_batch_statistics_and_then_running_ones() {
    for kernels in [hyperpose_model::Kernels::Fused, hyperpose_model::Kernels::Candle] {
        let plain_cfg = ModelConfig { kernels, ..small(HeadConfig::Hyper { hidden: 16 }, EmbeddingConfig::default()) };
        let normed_cfg = ModelConfig { feature_norm: true, ..plain_cfg.clone() };
        // The same seed: the norm is created last and draws nothing, so the trunks agree.
        let plain = Model::new(&plain_cfg, &Device::Cpu, 4).unwrap();
        let normed = Model::new(&normed_cfg, &Device::Cpu, 4).unwrap();
        assert_eq!(
            plain.params().trainable_count(),
            normed.params().trainable_count(),
            "no trainable parameters added"
        );
        let x = images(6, 32, 2);
        let f: Vec<Vec<f32>> = plain.features_t(&x, true).unwrap().to_vec2().unwrap();
        let g: Vec<Vec<f32>> = normed.features_t(&x, true).unwrap().to_vec2().unwrap();
        let stats = column_stats(&f);
        for (i, (fr, gr)) in f.iter().zip(&g).enumerate() {
            for (j, (&a, &b)) in fr.iter().zip(gr).enumerate() {
                let (m, v) = stats[j];
                let want = (a as f64 - m) / (v + 1e-5).sqrt();
                assert!((b as f64 - want).abs() < 1e-3 * (1.0 + want.abs()), "{kernels:?} [{i},{j}]: {b} vs {want}");
            }
        }
        // Training mode updated the running statistics with momentum 0.1 and the unbiased
        // variance; evaluation mode then uses them.
        let read = |name: &str| -> Vec<f32> { normed.params().get(name).unwrap().var.as_tensor().to_vec1().unwrap() };
        let (rm, rv) = (read(&format!("{FEATURE_NORM}.running_mean")), read(&format!("{FEATURE_NORM}.running_var")));
        for (j, &(m, v)) in stats.iter().enumerate() {
            assert!((rm[j] as f64 - 0.1 * m).abs() < 1e-5 * (1.0 + m.abs()), "{kernels:?} running mean {j}");
            let want = 0.9 + 0.1 * v * 6.0 / 5.0;
            assert!((rv[j] as f64 - want).abs() < 1e-4 * want, "{kernels:?} running var {j}: {} vs {want}", rv[j]);
        }
        let fe: Vec<Vec<f32>> = plain.features(&x).unwrap().to_vec2().unwrap();
        let ge: Vec<Vec<f32>> = normed.features(&x).unwrap().to_vec2().unwrap();
        for (fr, gr) in fe.iter().zip(&ge) {
            for (j, (&a, &b)) in fr.iter().zip(gr).enumerate() {
                let want = (a as f64 - rm[j] as f64) / (rv[j] as f64 + 1e-5).sqrt();
                assert!((b as f64 - want).abs() < 1e-4 * (1.0 + want.abs()), "{kernels:?} eval {j}: {b} vs {want}");
            }
        }
        // The statistics travel in the checkpoint, and a checkpoint without them is refused
        // naming the missing tensor.
        let dir = tmp(&format!("feature-norm-{kernels:?}"));
        let path = dir.join("weights.safetensors");
        normed.save_weights(&path).unwrap();
        let back = Model::new(&normed_cfg, &Device::Cpu, 9).unwrap();
        back.load_weights(&path).unwrap();
        assert_eq!(back.features(&x).unwrap().to_vec2::<f32>().unwrap(), ge);
        plain.save_weights(&path).unwrap();
        let e = back.load_weights(&path).unwrap_err().to_string();
        assert!(e.contains("weights.safetensors") && e.contains(FEATURE_NORM), "{e}");
        std::fs::remove_dir_all(dir).unwrap();
    }
}

/// `loss_weighted` with weight k is the plain loss of a query set in which every drawn
/// non-ground-truth query appears k times: equal in value and in every parameter's gradient;
/// k = 1 is the plain loss bit for bit, and the value matches the formula on the logits.
#[test]
fn weighted_loss_is_the_loss_of_repeated_negatives() {
    let cfg = small(HeadConfig::Hyper { hidden: 16 }, EmbeddingConfig::default());
    let m = Model::new(&cfg, &Device::Cpu, 5).unwrap();
    let (b, n, k) = (2, 5, 3);
    let x = images(b, 32, 2);
    let q: Vec<[f32; 9]> = so3_grid::uniform_rotations(9, b * n).iter().map(so3_grid::to_row_major_f32).collect();
    let mut repeated = Vec::new();
    for img in q.chunks(n) {
        for _ in 0..k {
            repeated.extend_from_slice(&img[..n - 1]);
        }
        repeated.push(img[n - 1]);
    }
    let scalar = |t: &Tensor| t.to_scalar::<f32>().unwrap() as f64;
    let plain = m.loss(&x, &q).unwrap();
    assert_eq!(scalar(&m.loss_weighted(&x, &q, 1.0).unwrap()), scalar(&plain));
    let weighted = m.loss_weighted(&x, &q, k as f64).unwrap();
    let long = m.loss(&x, &repeated).unwrap();
    assert!((scalar(&weighted) - scalar(&long)).abs() < 1e-5, "{} against {}", scalar(&weighted), scalar(&long));
    assert!(scalar(&weighted) > scalar(&plain) + 0.5, "more normaliser mass, larger loss");
    // The formula, from the logits in training mode (batch statistics, as the loss uses).
    let logits = m.logits(&m.features_t(&x, true).unwrap(), &q).unwrap().to_vec2::<f32>().unwrap();
    let by_hand: f64 = logits
        .iter()
        .map(|l| {
            let gt = l[n - 1] as f64;
            let z = gt.exp() + k as f64 * l[..n - 1].iter().map(|&v| (v as f64).exp()).sum::<f64>();
            z.ln() - gt
        })
        .sum::<f64>()
        / b as f64;
    assert!((scalar(&weighted) - by_hand).abs() < 1e-4, "{} against {by_hand}", scalar(&weighted));
    let (gw, gl) = (weighted.backward().unwrap(), long.backward().unwrap());
    for (name, v) in m.params().trainable() {
        let a = gw.get(v.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let c = gl.get(v.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        // The floor: a shift of every logit (the last layer's generated bias) has a zero
        // gradient, which both losses round to about 1e-7.
        let scale = c.iter().fold(1e-3f32, |s, v| s.max(v.abs()));
        for (i, (a, c)) in a.iter().zip(&c).enumerate() {
            assert!((a - c).abs() <= 1e-3 * scale, "{name}[{i}]: {a} against {c}");
        }
    }
    for bad in [0.0, -1.0, f64::NAN] {
        let e = m.loss_weighted(&x, &q, bad).unwrap_err().to_string();
        assert!(e.contains("negative_weight must be positive"), "{e}");
    }
}

/// The hyper-layer defers its weight gradient only where the fused f32 kernels and the AVX2
/// update run: never for the IPDF head, candle's kernels or f64 weights.
#[test]
fn only_the_fused_f32_hyper_layer_defers_its_weight_gradient() {
    use hyperpose_model::{Kernels, Precision};
    let dev = Device::Cpu;
    let hyper = ModelConfig { backbone_width: 8, ..small(HeadConfig::Hyper { hidden: 8 }, EmbeddingConfig::default()) };
    let mut m = Model::new(&hyper, &dev, 0).unwrap();
    let got = m.defer_hyper_weight_grad();
    assert_eq!(got.is_some(), hyperpose_kernels::deferred_grad::fused_adam_available());
    if let Some((id, _)) = got {
        assert_eq!(id, m.params().get("head.w1.weight").unwrap().var.as_tensor().id());
    }
    for cfg in [
        ModelConfig { head: HeadConfig::Ipdf { width: 8, layers: 1 }, ..hyper.clone() },
        ModelConfig { kernels: Kernels::Candle, ..hyper.clone() },
        ModelConfig { precision: Precision::F64, ..hyper.clone() },
    ] {
        let mut m = Model::new(&cfg, &dev, 0).unwrap();
        assert!(m.defer_hyper_weight_grad().is_none(), "{cfg:?}");
    }
}

#[test]
fn a_model_saved_as_a_run_loads_with_the_same_outputs() {
    let cfg = hyperpose_model::TrainConfig {
        image_size: 32,
        seed: 7,
        model: small(HeadConfig::Hyper { hidden: 8 }, EmbeddingConfig::default()),
        ..hyperpose_model::TrainConfig::default()
    };
    let model = Model::new(&cfg.model, &Device::Cpu, cfg.seed).unwrap();
    let dir = tmp("save-run");
    model.save_run(&dir, &cfg).unwrap();
    let (back, back_cfg) = Model::load(&dir).unwrap();
    assert_eq!((&back_cfg.model, back_cfg.seed, back_cfg.image_size), (&cfg.model, 7, 32));
    let x = images(2, 32, 3);
    let (a, b) = (model.features(&x).unwrap(), back.features(&x).unwrap());
    let diff = (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    assert_eq!(diff, 0.0);
    // No optimiser state: the run folder is for inference, not for `--resume`.
    assert!(!dir.join(hyperpose_model::checkpoint::OPTIMIZER_FILE).exists());
    // A configuration of another architecture is refused before anything is written.
    let other = hyperpose_model::TrainConfig {
        model: small(HeadConfig::Hyper { hidden: 16 }, EmbeddingConfig::default()),
        ..cfg
    };
    let elsewhere = std::env::temp_dir().join(format!("hyperpose-model-test-{}-save-run-other", std::process::id()));
    let err = model.save_run(&elsewhere, &other).unwrap_err();
    assert!(err.to_string().contains("not this model's"), "{err}");
    assert!(!elsewhere.exists());
}

/// `loss_klein_offsets` adds each query's offset to its logit before the softmax: zero
/// offsets are `loss_klein` bit for bit, others match the formula on the logits, and offsets
/// of the wrong length or not finite are refused.
#[test]
fn loss_offsets_shift_each_querys_logit() {
    let cfg = small(HeadConfig::Hyper { hidden: 16 }, EmbeddingConfig::default());
    let m = Model::new(&cfg, &Device::Cpu, 5).unwrap();
    let (b, n) = (2, 6);
    let x = images(b, 32, 3);
    let q: Vec<[f32; 9]> = so3_grid::uniform_rotations(11, b * n).iter().map(so3_grid::to_row_major_f32).collect();
    let scalar = |t: &Tensor| t.to_scalar::<f32>().unwrap() as f64;
    let plain = scalar(&m.loss_klein(&x, &q, 0, 1.0).unwrap());
    let zeros = vec![0.0f32; b * n];
    assert_eq!(scalar(&m.loss_klein_offsets(&x, &q, 0, 1.0, Some(&zeros)).unwrap()), plain);
    let offsets: Vec<f32> = (0..b * n).map(|i| (i as f32 * 0.7).sin() * 2.0).collect();
    let shifted = scalar(&m.loss_klein_offsets(&x, &q, 0, 1.0, Some(&offsets)).unwrap());
    let logits = m.logits(&m.features_t(&x, true).unwrap(), &q).unwrap().to_vec2::<f32>().unwrap();
    let by_hand: f64 = logits
        .iter()
        .zip(offsets.chunks(n))
        .map(|(l, o)| {
            let s: Vec<f64> = l.iter().zip(o).map(|(&l, &o)| l as f64 + o as f64).collect();
            s.iter().map(|v| v.exp()).sum::<f64>().ln() - s[n - 1]
        })
        .sum::<f64>()
        / b as f64;
    assert!((shifted - by_hand).abs() < 1e-4, "{shifted} against {by_hand}");
    assert!((shifted - plain).abs() > 0.1, "the offsets change the loss");
    let e = m.loss_klein_offsets(&x, &q, 0, 1.0, Some(&zeros[1..])).unwrap_err().to_string();
    assert!(e.contains("11 loss offsets for 12 queries"), "{e}");
    let mut nan = zeros.clone();
    nan[3] = f32::NAN;
    assert!(m.loss_klein_offsets(&x, &q, 0, 1.0, Some(&nan)).is_err());
}

/// The local queries' angles from the ground truth follow the density the offsets use: the
/// empirical distribution of 40 000 draws against the CDF `∫ g(θ) π(1 − cos θ) dθ` (the
/// shell's volume in the measure of total π²), which is also 1 over the whole group.
#[test]
fn local_queries_are_drawn_from_their_density() {
    use hyperpose_model::queries::LocalQueries;
    use rand::SeedableRng;
    let local = LocalQueries { count: 1, scales: [1.5f64, 4.0, 10.0, 30.0].map(f64::to_radians).to_vec() };
    let steps = 200_000;
    let dt = std::f64::consts::PI / steps as f64;
    let mut cdf = vec![0.0; steps + 1];
    for i in 0..steps {
        let t = (i as f64 + 0.5) * dt;
        cdf[i + 1] = cdf[i] + local.density(t) * std::f64::consts::PI * (1.0 - t.cos()) * dt;
    }
    assert!((cdf[steps] - 1.0).abs() < 2e-3, "total {}", cdf[steps]);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let gt = so3_grid::uniform_rotations(4, 1)[0];
    let mut angles: Vec<f64> =
        (0..40_000).map(|_| so3_grid::geodesic_distance(&gt, &local.draw(&mut rng, &gt))).collect();
    angles.sort_by(f64::total_cmp);
    let worst = angles
        .iter()
        .enumerate()
        .map(|(i, &a)| ((i as f64 + 0.5) / angles.len() as f64 - cdf[((a / dt) as usize).min(steps)]).abs())
        .fold(0.0, f64::max);
    // Kolmogorov–Smirnov at 40 000 samples: 0.0097 is the 0.1 % level.
    assert!(worst < 0.0097, "largest gap between the empirical and the density's CDF: {worst}");
}

/// With local queries the loss's normaliser, `Σ e^{f(x)}/D(x)` over the queries, estimates
/// `∫ e^f` of a density peaked at the ground truth (about 3° wide) within 0.1 in the log,
/// in Klein and random query modes, where the uniform queries alone are capped by the ground
/// truth's own term several nats above it.
#[test]
fn local_query_offsets_estimate_a_sharp_normaliser() {
    use hyperpose_model::queries::draw_queries;
    use hyperpose_model::{QueryMode, TrainConfig};
    let kappa = 1.0 / 3f64.to_radians().powi(2);
    // ∫ e^{κ(cos θ − 1)} π(1 − cos θ) dθ over [0, π].
    let steps = 100_000;
    let dt = std::f64::consts::PI / steps as f64;
    let z: f64 = (0..steps)
        .map(|i| {
            let t = (i as f64 + 0.5) * dt;
            (kappa * (t.cos() - 1.0)).exp() * std::f64::consts::PI * (1.0 - t.cos()) * dt
        })
        .sum();
    let gts: Vec<[f32; 9]> = so3_grid::uniform_rotations(8, 4).iter().map(so3_grid::to_row_major_f32).collect();
    let f = |gt: &[f32; 9], x: &[f32; 9]| {
        let tr: f64 = gt.iter().zip(x).map(|(a, b)| (*a as f64) * (*b as f64)).sum();
        kappa * ((tr - 1.0) / 2.0 - 1.0)
    };
    for mode in [QueryMode::Klein, QueryMode::Random] {
        let cfg = TrainConfig { queries: 1024, query_mode: mode, local_queries: 32, ..TrainConfig::default() };
        cfg.validate(std::path::Path::new("test")).unwrap();
        let (mut local_err, mut uniform_err) = (0.0f64, 0.0f64);
        let draws = 16;
        for step in 0..draws {
            let s = draw_queries(&cfg, step, &gts, None);
            let offsets = s.offsets.as_ref().expect("local queries have offsets");
            for (b, gt) in gts.iter().enumerate() {
                let range = b * 1024..(b + 1) * 1024;
                let (xs, os) = (&s.rotations[range.clone()], &offsets[range]);
                assert_eq!(xs[1023], *gt, "the ground truth is last");
                let lse = |v: &mut dyn Iterator<Item = f64>| {
                    let v: Vec<f64> = v.collect();
                    let m = v.iter().cloned().fold(f64::MIN, f64::max);
                    m + v.iter().map(|x| (x - m).exp()).sum::<f64>().ln()
                };
                let q_over_pi2 = (1024.0 / (std::f64::consts::PI * std::f64::consts::PI)).ln();
                let local = lse(&mut xs.iter().zip(os).map(|(x, o)| f(gt, x) + *o as f64)) - q_over_pi2;
                let uniform = lse(&mut xs.iter().map(|x| f(gt, x))) - q_over_pi2;
                local_err += (local - z.ln()) / (draws as usize * gts.len()) as f64;
                uniform_err += (uniform - z.ln()) / (draws as usize * gts.len()) as f64;
            }
        }
        assert!(local_err.abs() < 0.1, "{mode:?}: the local estimate is {local_err:+.3} off ln Z = {:.3}", z.ln());
        assert!(uniform_err > 3.0, "{mode:?}: the uniform estimate is only {uniform_err:+.3} off");
    }
    // Without local queries there are no offsets, and the queries are the uniform ones.
    let plain = TrainConfig { queries: 1024, query_mode: QueryMode::Klein, ..TrainConfig::default() };
    assert!(draw_queries(&plain, 3, &gts, None).offsets.is_none());
}
