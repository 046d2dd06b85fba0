//! `hyperpose render`.

use hyperpose_workflows::render::{render, RenderFormat, RenderRequest};
use std::path::PathBuf;

/// Render SYMSOL solids from uniformly random rotations and write them in the layout
/// `tfds build symmetric_solids` produces (`OUT/symmetric_solids/1.0.0/`: TFRecord shards,
/// dataset_info.json, features.json, label_shape.labels.txt), or with `--format folder` as a
/// folder dataset (PNG images, annotations.jsonl, objects.json with each solid's symmetry).
/// TensorFlow Datasets opens the first with `tfds.builder_from_directory`; every HyperPose
/// command reads both like real data, and the same seed gives the same examples in the same order.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Output layout: tfds or folder.
    #[arg(long, value_enum, default_value_t = RenderFormat::Tfds)]
    pub format: RenderFormat,
    /// Shapes: `symsol1` (tet, cube, icosa, cone, cyl), `symsol2` (tetX, cylO, sphereX), `all`,
    /// or a comma-separated list of names such as `cube,cone`.
    #[arg(long, default_value = "all")]
    pub shapes: String,
    /// Training examples per shape (SYMSOL has 45 000).
    #[arg(long, default_value_t = 45_000)]
    pub train: usize,
    /// Test examples per shape (SYMSOL has 5 000).
    #[arg(long, default_value_t = 5_000)]
    pub test: usize,
    /// Image side in pixels (SYMSOL: 224).
    #[arg(long, default_value_t = 224)]
    pub size: u32,
    /// Seed: example i of a shape is a pure function of (shape, seed, i).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output data dir; `symmetric_solids/1.0.0` is created inside it and must not exist yet
    /// (tfds), or the dataset folder itself, which must not exist yet (folder).
    #[arg(long)]
    pub out: PathBuf,
    /// Print nothing but errors (no progress bar).
    #[arg(long, short)]
    pub quiet: bool,
}

/// Renders the dataset.
pub fn run(a: Args) -> anyhow::Result<()> {
    render(&RenderRequest {
        format: a.format,
        shapes: a.shapes,
        train: a.train,
        test: a.test,
        size: a.size,
        seed: a.seed,
        out: a.out,
        progress: !a.quiet,
    })
}
