//! The batching loader: shapes of batches, determinism, resuming, epochs, all sources.

mod common;

use std::collections::BTreeMap;

use common::{fake_example, write_raw_layout, zip_dir};
use hyperpose_data::augment::Mirror;
use hyperpose_data::symsol::{self, WriteSpec};
use hyperpose_data::{open_examples, Batch, DataError, DataSource, Loader, LoaderConfig, Shape, Split};

fn config(batch_size: usize, image_size: usize, seed: u64) -> LoaderConfig {
    LoaderConfig {
        batch_size,
        image_size,
        seed,
        shuffle_buffer: 1,
        workers: 2,
        start_batch: 0,
        label_repeats: Vec::new(),
        in_plane_rotation: Default::default(),
        mirror: Default::default(),
    }
}

fn take(source: DataSource, config: LoaderConfig, n: usize) -> Vec<Batch> {
    Loader::new(source, config).unwrap().take(n).collect::<Result<_, _>>().unwrap()
}

fn tfds(dir: &std::path::Path, shapes: &[Shape], per_shape: usize) {
    let spec = WriteSpec {
        shapes: shapes.to_vec(),
        train_per_shape: per_shape,
        test_per_shape: 1,
        size: 12,
        seed: 5,
        progress: false,
    };
    symsol::write_tfds(dir, &spec, fake_example).unwrap();
}

fn symsol_source(dir: &std::path::Path, shapes: &[Shape]) -> DataSource {
    DataSource::Symsol { path: dir.to_path_buf(), split: Split::Train, shapes: shapes.to_vec() }
}

/// A key identifying an example inside a batch: its label and rotation bits.
fn keys(b: &Batch) -> Vec<(u8, [u32; 9])> {
    b.rotations.iter().zip(&b.labels).map(|(r, &l)| (l, r.map(f32::to_bits))).collect()
}

#[test]
fn batches_are_nchw_in_unit_range() {
    let dir = tempfile::tempdir().unwrap();
    tfds(dir.path(), &[Shape::Cube, Shape::Cone], 4);
    let b = &take(symsol_source(dir.path(), &Shape::ALL), config(3, 8, 0), 1)[0];
    assert_eq!((b.batch_size, b.height, b.width), (3, 8, 8));
    assert_eq!(b.images.len(), 3 * 3 * 8 * 8);
    assert_eq!(b.rotations.len(), 3);
    assert!(b.images.iter().all(|v| (0.0..=1.0).contains(v)));
    // Channel planes: the fake images are flat colour [label·30, index, seed] (seed 5).
    for i in 0..3 {
        let plane = |c: usize| b.images[(i * 3 + c) * 64 + 8 * 4 + 4];
        assert!((plane(0) - f32::from(b.labels[i] * 30) / 255.0).abs() < 0.02, "red encodes the label");
        assert!((plane(2) - 5.0 / 255.0).abs() < 0.02, "blue encodes the seed");
    }
    assert!(b.labels.iter().all(|&l| l == 1 || l == 3));
}

#[test]
fn each_epoch_visits_every_example_once() {
    let dir = tempfile::tempdir().unwrap();
    tfds(dir.path(), &[Shape::Tet, Shape::Icosa, Shape::CylO], 4); // 12 examples
    let batches = take(symsol_source(dir.path(), &Shape::ALL), config(4, 12, 9), 6); // two epochs
    let all: Vec<(u8, [u32; 9])> = batches.iter().flat_map(keys).collect();
    let (e1, e2) = all.split_at(12);
    let count = |xs: &[(u8, [u32; 9])]| {
        xs.iter().fold(BTreeMap::new(), |mut m, k| {
            *m.entry(*k).or_insert(0) += 1;
            m
        })
    };
    assert_eq!(count(e1).len(), 12);
    assert_eq!(count(e1), count(e2));
    assert_ne!(e1, e2, "each epoch has a fresh order");
}

#[test]
fn label_repeats_visit_a_shapes_examples_that_many_times_per_epoch() {
    let dir = tempfile::tempdir().unwrap();
    tfds(dir.path(), &[Shape::Tet, Shape::Icosa, Shape::Cone], 4); // 12 examples
    let src = || symsol_source(dir.path(), &Shape::ALL);
    let mut repeats = vec![1; usize::from(Shape::Icosa.label()) + 1];
    repeats[usize::from(Shape::Icosa.label())] = 3;
    let weighted = LoaderConfig { label_repeats: repeats.clone(), ..config(4, 12, 9) };
    let loader = Loader::new(src(), weighted.clone()).unwrap();
    assert_eq!(loader.epoch_len(), Some(4 + 3 * 4 + 4));
    let batches: Vec<Batch> = loader.take(10).collect::<Result<_, _>>().unwrap(); // two epochs of 20
    let all: Vec<(u8, [u32; 9])> = batches.iter().flat_map(keys).collect();
    let (e1, e2) = all.split_at(20);
    let count = |xs: &[(u8, [u32; 9])]| {
        xs.iter().fold(BTreeMap::new(), |mut m, k| {
            *m.entry(*k).or_insert(0) += 1;
            m
        })
    };
    let c1 = count(e1);
    assert_eq!(c1.len(), 12, "every example is still visited");
    for (&(label, _), &n) in &c1 {
        assert_eq!(n, if label == Shape::Icosa.label() { 3 } else { 1 }, "label {label}");
    }
    assert_eq!(c1, count(e2));
    // Resuming stays exact with repeats.
    let resumed = take(src(), LoaderConfig { start_batch: 7, ..weighted.clone() }, 3);
    assert_eq!(resumed, batches[7..10]);
    // All repeats 1 is the unweighted stream itself, batch for batch.
    let ones = LoaderConfig { label_repeats: vec![1; 8], ..config(4, 12, 9) };
    assert_eq!(take(src(), ones, 6), take(src(), config(4, 12, 9), 6));
    // A repeat above the limit, or of 0, is refused with the label named.
    repeats[usize::from(Shape::Icosa.label())] = hyperpose_data::loader::MAX_LABEL_REPEAT + 1;
    let err = Loader::new(src(), LoaderConfig { label_repeats: repeats.clone(), ..config(4, 12, 9) }).err().unwrap();
    assert!(err.to_string().contains(&format!("label_repeats[{}] is 1001", Shape::Icosa.label())), "{err}");
    repeats[usize::from(Shape::Icosa.label())] = 3;
    repeats[usize::from(Shape::Tet.label())] = 0;
    let err = Loader::new(src(), LoaderConfig { label_repeats: repeats, ..config(4, 12, 9) }).err().unwrap();
    assert!(err.to_string().contains(&format!("label_repeats[{}] is 0", Shape::Tet.label())), "{err}");
}

#[test]
fn label_repeats_lengthen_the_synthetic_shape_cycle() {
    let mut repeats = vec![1; 8];
    repeats[usize::from(Shape::Cube.label())] = 2;
    let src = DataSource::Synthetic { shapes: vec![Shape::Tet, Shape::Cube, Shape::Cone], seed: 3 };
    let b = &take(src, LoaderConfig { label_repeats: repeats, ..config(8, 32, 0) }, 1)[0];
    let names: Vec<u8> = b.labels.clone();
    let (t, c, k) = (Shape::Tet.label(), Shape::Cube.label(), Shape::Cone.label());
    assert_eq!(names, vec![t, c, c, k, t, c, c, k]);
}

#[test]
fn seed_and_resume_are_deterministic() {
    let dir = tempfile::tempdir().unwrap();
    tfds(dir.path(), &[Shape::Tet, Shape::Cube], 5);
    let src = || symsol_source(dir.path(), &Shape::ALL);
    let run = take(src(), config(3, 12, 1), 8);
    assert_eq!(run, take(src(), config(3, 12, 1), 8));
    let resumed = take(src(), LoaderConfig { start_batch: 5, ..config(3, 12, 1) }, 3);
    assert_eq!(resumed, run[5..8]);
    let other = take(src(), config(3, 12, 2), 8);
    assert_ne!(run.iter().flat_map(keys).collect::<Vec<_>>(), other.iter().flat_map(keys).collect::<Vec<_>>());
    // Worker count does not change the data.
    assert_eq!(run[..4], take(src(), LoaderConfig { workers: 1, ..config(3, 12, 1) }, 4)[..]);
}

#[test]
fn no_shuffle_is_file_order() {
    let dir = tempfile::tempdir().unwrap();
    tfds(dir.path(), &[Shape::Cube], 6);
    let b = take(symsol_source(dir.path(), &[Shape::Cube]), LoaderConfig { shuffle_buffer: 0, ..config(6, 12, 0) }, 1);
    let file_order: Vec<(u8, [u32; 9])> = symsol::examples(dir.path(), Split::Train, &[Shape::Cube])
        .unwrap()
        .map(|e| (1, so3_grid::to_row_major_f32(&e.unwrap().rotation).map(f32::to_bits)))
        .collect();
    assert_eq!(keys(&b[0]), file_order);
}

#[test]
fn shape_filter_applies() {
    let dir = tempfile::tempdir().unwrap();
    tfds(dir.path(), &[Shape::Tet, Shape::Cube, Shape::SphereX], 3);
    let batches = take(symsol_source(dir.path(), &Shape::SYMSOL2), config(2, 12, 0), 5);
    assert!(batches.iter().flat_map(|b| b.labels.clone()).all(|l| l == 7));
    let loader = Loader::new(symsol_source(dir.path(), &Shape::SYMSOL2), config(2, 12, 0)).unwrap();
    assert_eq!(loader.epoch_len(), Some(3));
    let err = Loader::new(symsol_source(dir.path(), &[Shape::Cyl]), config(2, 12, 0)).err().unwrap();
    assert!(err.to_string().contains("no examples"), "{err}");
}

#[test]
fn raw_folder_and_zip_sources_load() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("symsol_dataset");
    write_raw_layout(&root, &[Shape::Cube, Shape::Cyl], 3);
    let zip = dir.path().join("symsol.zip");
    zip_dir(&root, &zip, "");
    let from_folder = take(symsol_source(&root, &Shape::ALL), config(4, 16, 3), 3);
    let from_zip = take(symsol_source(&zip, &Shape::ALL), config(4, 16, 3), 3);
    assert_eq!(from_folder, from_zip);
    let shapes: std::collections::BTreeSet<u8> = from_folder.iter().flat_map(|b| b.labels.clone()).collect();
    assert_eq!(shapes.into_iter().collect::<Vec<_>>(), [1, 4]);
}

#[test]
fn synthetic_source_is_deterministic_and_cycles_shapes() {
    let src = || DataSource::Synthetic { shapes: vec![Shape::Cube, Shape::Cone], seed: 11 };
    let a = take(src(), config(3, 16, 0), 2);
    assert_eq!(a, take(src(), config(3, 16, 0), 2));
    assert_eq!(a[0].labels, [1, 3, 1]);
    assert_eq!(a[1].labels, [3, 1, 3]);
    assert_eq!(a[1], take(src(), LoaderConfig { start_batch: 1, ..config(3, 16, 0) }, 1)[0]);
    // Item p is synthetic_example(shape, seed', p, size).
    let ex = hyperpose_data::render::synthetic_example(Shape::Cone, 11, 1, 16);
    assert_eq!(a[0].rotations[1], so3_grid::to_row_major_f32(&ex.rotation));
    assert_ne!(a[0], take(src(), config(3, 16, 1), 1)[0], "config.seed changes the stream");
}

#[test]
fn bad_requests_and_bad_data_are_errors() {
    let src = DataSource::Synthetic { shapes: vec![Shape::Cube], seed: 0 };
    assert!(matches!(Loader::new(src.clone(), config(0, 8, 0)), Err(DataError::Config(_))));
    assert!(matches!(Loader::new(src.clone(), config(1, 0, 0)), Err(DataError::Config(_))));
    assert!(open_examples(&src).is_err());
    let dir = tempfile::tempdir().unwrap();
    tfds(dir.path(), &[Shape::Cube], 3);
    let shard = dir.path().join("symmetric_solids/1.0.0/symmetric_solids-train.tfrecord-00000-of-00001");
    let mut bytes = std::fs::read(&shard).unwrap();
    bytes[100] ^= 0xff;
    std::fs::write(&shard, bytes).unwrap();
    let err = Loader::new(symsol_source(dir.path(), &Shape::ALL), config(2, 8, 0)).err().unwrap();
    assert!(matches!(err, DataError::Crc { .. }), "{err}");
    let missing = DataSource::Symsol { path: dir.path().into(), split: Split::Test, shapes: vec![Shape::Tet] };
    assert!(Loader::new(missing, config(1, 8, 0)).is_err());
}

#[test]
fn mirrors_are_refused_for_renders_that_hyperpose_did_not_write() {
    let mirrored = LoaderConfig { mirror: Mirror::Light, ..config(2, 12, 0) };
    let dir = tempfile::tempdir().unwrap();
    tfds(dir.path(), &[Shape::CylO, Shape::Cube], 3);
    // Our own writer's folder: its mirrors are exact.
    let batch = take(symsol_source(dir.path(), &Shape::ALL), mirrored.clone(), 1);
    assert_eq!(batch[0].batch_size, 2);
    // The same records described as TFDS describes the published renders.
    let info_path = dir.path().join("symmetric_solids/1.0.0/dataset_info.json");
    let mut info: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&info_path).unwrap()).unwrap();
    info["description"] = "This is a pose estimation dataset, consisting of symmetric 3D shapes where multiple \
                           orientations are visually indistinguishable."
        .into();
    std::fs::write(&info_path, serde_json::to_string(&info).unwrap()).unwrap();
    let err = Loader::new(symsol_source(dir.path(), &Shape::ALL), mirrored.clone()).err().unwrap();
    let msg = err.to_string();
    assert!(matches!(err, DataError::Config(_)), "{msg}");
    assert!(msg.contains("HyperPose's own SYMSOL renders") && msg.contains(&dir.path().display().to_string()), "{msg}");
    // Without mirrors the folder loads, and a raw layout (never ours) is refused alike.
    assert_eq!(take(symsol_source(dir.path(), &Shape::ALL), config(2, 12, 0), 1)[0].batch_size, 2);
    let raw = tempfile::tempdir().unwrap();
    write_raw_layout(raw.path(), &[Shape::Cube], 2);
    let err = Loader::new(symsol_source(raw.path(), &Shape::ALL), mirrored).err().unwrap();
    assert!(err.to_string().contains("HyperPose's own SYMSOL renders"), "{err}");
}

#[test]
fn open_examples_reads_symsol_in_file_order() {
    let dir = tempfile::tempdir().unwrap();
    tfds(dir.path(), &[Shape::Tet, Shape::Cube], 2);
    let src = DataSource::Symsol { path: dir.path().into(), split: Split::Test, shapes: vec![Shape::Cube] };
    let all: Vec<_> = open_examples(&src).unwrap().collect::<Result<_, _>>().unwrap();
    assert_eq!(all.len(), 1);
    assert_eq!(all[0].shape, Shape::Cube);
    assert_eq!(all[0].equivalent.len(), 2);
}
