//! The IPDF head's CPU grid kernel against the chunked candle path.

use candle_core::{Device, Tensor};
use hyperpose_model::embedding::{EmbeddingConfig, PositionalFormConfig};
use hyperpose_model::{HeadConfig, Model, ModelConfig};

fn images(b: usize, size: usize) -> Tensor {
    let n = b * 3 * size * size;
    let v: Vec<f32> = (0..n).map(|i| ((i as u64 * 2_654_435_761) % 991) as f32 / 991.0).collect();
    Tensor::from_vec(v, (b, 3, size, size), &Device::Cpu).unwrap()
}

#[test]
fn ipdf_cpu_kernel_equals_candle_ops() {
    for (layers, embedding) in [
        (4, EmbeddingConfig::Positional { frequencies: 3, form: PositionalFormConfig::Ipdf }),
        (1, EmbeddingConfig::default()),
        (2, EmbeddingConfig::Siren { features: 20, omega_0: 30.0, bias: 1.0 }),
    ] {
        let cfg = ModelConfig { head: HeadConfig::Ipdf { width: 40, layers }, embedding, ..ModelConfig::default() };
        let model = Model::new(&cfg, &Device::Cpu, 5).unwrap();
        let f = model.features(&images(3, 32)).unwrap();
        // 1000 rotations: not a multiple of the kernel's chunk.
        let rots: Vec<[f32; 9]> = so3_grid::random::uniform_rotations(9, 1000)
            .iter()
            .map(|r| {
                let m = r.matrix();
                std::array::from_fn(|k| m[(k / 3, k % 3)] as f32)
            })
            .collect();
        let fast = model.logits_at(&f, &rots).unwrap();
        let slow = model.logits_at_generic(&f, &rots).unwrap();
        assert_eq!(fast.len(), 3);
        let scale = slow.iter().flatten().map(|x| x.abs()).fold(0f32, f32::max).max(1e-3);
        for (a, b) in fast.iter().flatten().zip(slow.iter().flatten()) {
            assert!((a - b).abs() <= 1e-4 * scale, "layers {layers}: fused {a} vs candle {b}");
        }
        // The images differ, so a kernel that ignored the feature term would fail here.
        assert!(fast[0].iter().zip(&fast[1]).any(|(a, b)| (a - b).abs() > 1e-3 * scale));
    }
}
