//! Loader throughput: 64×64 and 224×224 training batches from a TFDS folder of real-looking
//! 224×224 renders (64×64 also with in-plane turns, which resample every image), and
//! on-the-fly synthetic batches.
//!
//! Targets (2-core machine): 64×64 batches of 16 at least 10× faster than a training step
//! (0.3–1 s), i.e. > 530 images/s; 224×224 at ≥ 500 images/s.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use hyperpose_data::augment::InPlaneRotation;
use hyperpose_data::symsol::{self, WriteSpec};
use hyperpose_data::{render, DataSource, Loader, LoaderConfig, Shape, Split};

fn bench(c: &mut Criterion) {
    let dir = tempfile::tempdir().expect("temp dir");
    let spec = WriteSpec {
        shapes: Shape::ALL.to_vec(),
        train_per_shape: 32,
        test_per_shape: 1,
        size: 224,
        seed: 1,
        progress: false,
    };
    symsol::write_tfds(dir.path(), &spec, render::synthetic_example).expect("fixture");
    let source =
        || DataSource::Symsol { path: dir.path().to_path_buf(), split: Split::Train, shapes: Shape::ALL.to_vec() };

    let mut g = c.benchmark_group("loader");
    g.sample_size(10);
    g.measurement_time(std::time::Duration::from_secs(4));
    let turned = InPlaneRotation::Uniform { max_deg: 30.0 };
    for (name, size, batch, turn) in [
        ("tfds_64px_batch16", 64, 16, InPlaneRotation::None),
        ("tfds_64px_batch16_turned", 64, 16, turned),
        ("tfds_224px_batch16", 224, 16, InPlaneRotation::None),
    ] {
        let config = LoaderConfig {
            batch_size: batch,
            image_size: size,
            seed: 0,
            shuffle_buffer: 1,
            workers: 0,
            start_batch: 0,
            label_repeats: Vec::new(),
            in_plane_rotation: turn,
            mirror: Default::default(),
        };
        let mut loader = Loader::new(source(), config).expect("loader");
        g.throughput(Throughput::Elements(batch as u64));
        g.bench_function(name, |b| b.iter(|| loader.next().expect("endless").expect("batch")));
    }
    let config = LoaderConfig {
        batch_size: 16,
        image_size: 64,
        seed: 0,
        shuffle_buffer: 1,
        workers: 0,
        start_batch: 0,
        label_repeats: Vec::new(),
        in_plane_rotation: Default::default(),
        mirror: Default::default(),
    };
    let mut loader =
        Loader::new(DataSource::Synthetic { shapes: Shape::ALL.to_vec(), seed: 0 }, config).expect("loader");
    g.throughput(Throughput::Elements(16));
    g.bench_function("synthetic_64px_batch16", |b| b.iter(|| loader.next().expect("endless").expect("batch")));
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
