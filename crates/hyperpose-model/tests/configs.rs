//! The configuration files shipped in `configs/` parse and say what their comments promise.

use std::path::PathBuf;

use hyperpose_data::augment::InPlaneRotation;
use hyperpose_model::{BackboneKind, DataFormat, HeadConfig, TrainConfig};

fn config(name: &str) -> TrainConfig {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs").join(name);
    TrainConfig::from_file(&path).unwrap_or_else(|e| panic!("{e}"))
}

#[test]
fn shipped_configs_parse_with_the_papers_settings() {
    let s1 = config("symsol1-paper.toml");
    assert_eq!(
        (s1.model.backbone, s1.image_size, s1.batch_size, s1.iterations),
        (BackboneKind::Resnet50, 224, 16, 200_000)
    );
    assert_eq!((s1.lr, s1.warmup, s1.queries), (1e-4, 1000, 4096));
    assert_eq!(s1.model.embedding.dim(), 72);
    assert_eq!(s1.model.head, HeadConfig::Hyper { hidden: 256 });
    let s2 = config("symsol2-paper.toml");
    assert_eq!(s2.shapes, vec!["tetX".to_string()]);
    let p = config("pascal3d-paper.toml");
    assert_eq!(
        (p.model.backbone, p.lr, p.iterations, p.data_format),
        (BackboneKind::Resnet101, 1e-5, 150_000, DataFormat::Pascal3d)
    );
    let cpu = config("cpu-default.toml");
    assert_eq!(
        (cpu.model.backbone, cpu.image_size, cpu.batch_size, cpu.queries),
        (BackboneKind::Resnet18, 64, 16, 4096)
    );
    assert_eq!(cpu.effective_warmup(), 100);
    let lite = config("symsol1-lite-cpu.toml");
    assert_eq!((lite.model.backbone_width, lite.queries, lite.lr, lite.image_size), (16, 1024, 8e-4, 64));
    assert!(
        (lite.lr * lite.head_lr_scale - 8e-4 / 3.0).abs() < 1e-12,
        "the head trains at a third of the backbone's rate"
    );
    assert_eq!(lite.in_plane_rotation, InPlaneRotation::Uniform { max_deg: 60.0 });
    assert_eq!(lite.mirror, hyperpose_data::augment::Mirror::Light);
    assert_eq!(lite.model.head, HeadConfig::Hyper { hidden: 512 }, "the generated MLP at twice the paper's width");
    assert_eq!(lite.query_mode, hyperpose_model::QueryMode::Klein, "the queries in Klein groups");
    assert_eq!(
        lite.shape_repeats,
        [("icosa".to_string(), 2)].into(),
        "the icosahedron drawn twice as often, the others once"
    );
    // The paper's recipes train on the images as stored.
    for paper in ["symsol1-paper.toml", "symsol2-paper.toml", "pascal3d-paper.toml"] {
        assert_eq!(config(paper).in_plane_rotation, InPlaneRotation::None, "{paper}");
        assert_eq!(config(paper).mirror, hyperpose_data::augment::Mirror::None, "{paper}");
    }
    let ipdf = config("symsol1-ipdf.toml");
    assert_eq!(ipdf.model.head, HeadConfig::Ipdf { width: 256, layers: 4 });
    assert_eq!(ipdf.model.embedding.dim(), 54);
}
