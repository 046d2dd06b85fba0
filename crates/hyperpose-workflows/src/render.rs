//! `hyperpose render`: write synthetic SYMSOL renders as a TFDS `symmetric_solids` folder or
//! as a folder dataset.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use hyperpose_data::{render, symsol};

/// How `render` writes its examples.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum RenderFormat {
    /// The TFDS layout (`OUT/symmetric_solids/1.0.0/`).
    #[default]
    Tfds,
    /// HyperPose's folder format (`OUT/annotations.jsonl`, `OUT/objects.json`, `OUT/images/`).
    Folder,
}

/// What `hyperpose render` writes ([`RenderRequest::new`] gives its defaults).
#[derive(Debug, Clone)]
pub struct RenderRequest {
    /// The layout.
    pub format: RenderFormat,
    /// Shapes: `symsol1`, `symsol2`, `all` or names such as `cube,cone`.
    pub shapes: String,
    /// Training examples per shape.
    pub train: usize,
    /// Test examples per shape.
    pub test: usize,
    /// Image side in pixels.
    pub size: u32,
    /// Example i of a shape is a pure function of (shape, seed, i).
    pub seed: u64,
    /// The data dir (tfds: `symmetric_solids/1.0.0` is made inside it) or the dataset folder
    /// (folder); it must not exist yet.
    pub out: PathBuf,
    /// Progress bar and per-split lines on stderr.
    pub progress: bool,
}

impl RenderRequest {
    /// SYMSOL's own sizes (45 000 training and 5 000 test examples per shape, 224²), all
    /// eight shapes, seed 0, TFDS layout.
    pub fn new(out: impl Into<PathBuf>) -> RenderRequest {
        RenderRequest {
            format: RenderFormat::Tfds,
            shapes: "all".into(),
            train: 45_000,
            test: 5_000,
            size: 224,
            seed: 0,
            out: out.into(),
            progress: false,
        }
    }
}

/// Renders on all cores and writes the folder atomically (built beside, then renamed), in
/// the layout `tfds build symmetric_solids` produces or as a folder dataset.
pub fn render(args: &RenderRequest) -> Result<()> {
    let shapes = symsol::parse_shapes(&args.shapes)?;
    let spec = symsol::WriteSpec {
        shapes,
        train_per_shape: args.train,
        test_per_shape: args.test,
        size: args.size,
        seed: args.seed,
        progress: args.progress,
    };
    let start = Instant::now();
    if args.format == RenderFormat::Folder {
        let summary = hyperpose_data::folder::write_folder(&args.out, &spec, render::synthetic_example)
            .with_context(|| format!("writing the folder dataset {}", args.out.display()))?;
        if args.progress {
            for (name, n, bytes) in &summary.splits {
                eprintln!("{name}: {n} examples, {:.1} MB of PNG", *bytes as f64 / 1e6);
            }
            eprintln!("wrote {} in {:.1} s", summary.dir.display(), start.elapsed().as_secs_f64());
        }
        return Ok(());
    }
    let summary = symsol::write_tfds(&args.out, &spec, render::synthetic_example)
        .with_context(|| format!("writing the TFDS folder under {}", args.out.display()))?;
    if args.progress {
        for (name, lengths, bytes) in &summary.splits {
            let n: u64 = lengths.iter().sum();
            eprintln!("{name}: {n} examples in {} shards, {:.1} MB", lengths.len(), *bytes as f64 / 1e6);
        }
        eprintln!("wrote {} in {:.1} s", summary.dir.display(), start.elapsed().as_secs_f64());
    }
    Ok(())
}
