//! `hyperpose render`: write synthetic SYMSOL renders as a TFDS `symmetric_solids` folder or
//! as a folder dataset.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use hyperpose_data::{render, symsol};

/// How `render` writes its examples.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum RenderFormat {
    /// The TFDS layout (`OUT/symmetric_solids/1.0.0/`).
    Tfds,
    /// HyperPose's folder format (`OUT/annotations.jsonl`, `OUT/objects.json`, `OUT/images/`).
    Folder,
}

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

/// Renders on all cores and writes the folder atomically (built beside, then renamed).
pub fn run(args: Args) -> Result<()> {
    let shapes = symsol::parse_shapes(&args.shapes)?;
    let spec = symsol::WriteSpec {
        shapes,
        train_per_shape: args.train,
        test_per_shape: args.test,
        size: args.size,
        seed: args.seed,
        progress: !args.quiet,
    };
    let start = Instant::now();
    if args.format == RenderFormat::Folder {
        let summary = hyperpose_data::folder::write_folder(&args.out, &spec, render::synthetic_example)
            .with_context(|| format!("writing the folder dataset {}", args.out.display()))?;
        if !args.quiet {
            for (name, n, bytes) in &summary.splits {
                eprintln!("{name}: {n} examples, {:.1} MB of PNG", *bytes as f64 / 1e6);
            }
            eprintln!("wrote {} in {:.1} s", summary.dir.display(), start.elapsed().as_secs_f64());
        }
        return Ok(());
    }
    let summary = symsol::write_tfds(&args.out, &spec, render::synthetic_example)
        .with_context(|| format!("writing the TFDS folder under {}", args.out.display()))?;
    if !args.quiet {
        for (name, lengths, bytes) in &summary.splits {
            let n: u64 = lengths.iter().sum();
            eprintln!("{name}: {n} examples in {} shards, {:.1} MB", lengths.len(), *bytes as f64 / 1e6);
        }
        eprintln!("wrote {} in {:.1} s", summary.dir.display(), start.elapsed().as_secs_f64());
    }
    Ok(())
}
