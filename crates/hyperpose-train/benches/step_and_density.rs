//! `cargo bench -p hyperpose-train`: the two figures of docs/performance.md as JSON lines
//! (the same code as `hyperpose bench density` and `hyperpose bench train-step`).
//! Set `HYPERPOSE_BENCH=density`, `density-parts`, `density-kernels` (the per-pixel grid
//! kernel against the sign-orbit kernel) or `train-step` to run one of them
//! (`HYPERPOSE_QUERIES` sets the queries of `train-step`, default 4096).

use candle_core::Device;
use hyperpose_model::bench::density;
use hyperpose_model::{BackboneKind, HeadConfig};
use hyperpose_train::bench::{median, train_step, TrainStepBench};

fn main() {
    let which = std::env::var("HYPERPOSE_BENCH").unwrap_or_default();
    if which == "density-parts" {
        let [r, e, all, g] = hyperpose_model::bench::density_parts(5).expect("density parts");
        println!("{{\"grid_rotations_s\": {r:.4}, \"embedding_s\": {e:.4}, \"embedding_and_mlp_s\": {all:.4}, \"mlp_gflops_one_thread\": {g:.1}}}");
        return;
    }
    if which == "density-kernels" {
        // The per-pixel kernel against the sign-orbit kernel, interleaved (same load), on the
        // grid and on the grid turned by 20° as a turned view's is (orbits of two).
        for turn_deg in [0.0f64, 20.0] {
            let [old, new] = hyperpose_model::density::compare_grid_kernels(5, 7, turn_deg.to_radians()).expect("grid");
            println!(
                "{{\"bench\": \"density-kernels\", \"level\": 5, \"turn_deg\": {turn_deg}, \"pixel_kernel_median_s\": {:.4}, \"orbit_kernel_median_s\": {:.4}, \"pixel_runs_s\": {old:?}, \"orbit_runs_s\": {new:?}}}",
                median(&old),
                median(&new)
            );
        }
        return;
    }
    if which.is_empty() || which == "density" {
        let t = density(5, 5, &Device::Cpu).expect("density benchmark");
        println!("{{\"bench\": \"density\", \"level\": 5, \"median_s\": {:.4}, \"runs_s\": {t:?}}}", median(&t));
    }
    if which.is_empty() || which == "train-step" {
        // HYPERPOSE_QUERIES=2 isolates the backbone's share of a step.
        let queries: usize = std::env::var("HYPERPOSE_QUERIES").ok().and_then(|q| q.parse().ok()).unwrap_or(4096);
        let t = train_step(&TrainStepBench {
            backbone: BackboneKind::Resnet18,
            width: hyperpose_model::resnet::TORCHVISION_WIDTH,
            size: 64,
            batch: 16,
            queries,
            query_mode: hyperpose_model::QueryMode::Random,
            head: HeadConfig::Hyper { hidden: 256 },
            runs: 5,
            device: "cpu".into(),
        })
        .expect("train-step benchmark");
        println!("{{\"bench\": \"train-step\", \"backbone\": \"resnet18\", \"size\": 64, \"batch\": 16, \"queries\": {queries}, \"median_s\": {:.4}, \"runs_s\": {t:?}}}", median(&t));
    }
}
