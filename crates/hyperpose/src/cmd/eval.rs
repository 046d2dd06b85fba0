//! `hyperpose eval`.

use anyhow::{bail, Context, Result};
use hyperpose_workflows::eval::{evaluate, EvalRequest, Likelihood};
use std::path::PathBuf;

/// Evaluate a trained run: log likelihood, spread, Acc@15, Acc@30 and median error per shape.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Run folder written by `hyperpose train` (config, state.json, weights.safetensors).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Dataset: SYMSOL (TFDS folder, raw folder or zip), a Pascal3D+ root, a folder with
    /// annotations.jsonl, or a BOP dataset (say which with --data-format). Without it:
    /// held-out synthetic renders.
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// What --data holds: symsol, pascal3d, folder or bop. [default: folder when --data holds
    /// annotations.jsonl, else the run's data_format]
    #[arg(long)]
    pub data_format: Option<String>,
    /// Dataset split: train or test; for BOP also a split folder's name (test_primesense, …).
    /// Pascal3D+'s test split is the common protocol's: VOC2012 val, easy objects only.
    #[arg(long, default_value = "test")]
    pub split: String,
    /// Pascal3D+ classes: `all` or names such as `car,chair`. [default: the run's, else all]
    #[arg(long)]
    pub classes: Option<String>,
    /// Folder or BOP objects: names (folder) or ids such as `1,5` (BOP). [default: the run's,
    /// else all]
    #[arg(long)]
    pub objects: Option<String>,
    /// BOP: keep object instances with at least this visible fraction. [default: the run's,
    /// else 0.1]
    #[arg(long, value_name = "FRACTION")]
    pub min_visib: Option<f64>,
    /// Evaluation grid level, 0 to 6 (5: 2 359 296 rotations, the SYMSOL protocol).
    #[arg(long, default_value_t = 5)]
    pub grid_level: u32,
    /// Shapes to evaluate (`symsol1`, `symsol2`, `all` or names such as `cube,cone`);
    /// default: the shapes the run was trained on.
    #[arg(long)]
    pub shapes: Option<String>,
    /// Evaluate at most this many images (in dataset order).
    #[arg(long)]
    pub limit: Option<usize>,
    /// Held-out synthetic renders per shape when no --data is given.
    #[arg(long, default_value_t = 20)]
    pub synthetic_per_shape: usize,
    /// Log likelihood at the annotations themselves or at their nearest grid points.
    #[arg(long, value_enum, default_value_t = Likelihood::Exact)]
    pub likelihood: Likelihood,
    /// Refine the grid argmax by gradient ascent on the logit (IPDF: 100 steps of 1e-4).
    #[arg(long)]
    pub refine: bool,
    /// Draw the first N evaluated images with their densities and annotations into DIR
    /// (`DIR/0000-cube.png`, …): `--plots DIR N`.
    #[arg(long, num_args = 2, value_names = ["DIR", "N"])]
    pub plots: Vec<String>,
    /// Device for the model: cpu or cuda (a `cuda` build; the grid's logsumexp and the
    /// metrics stay on the CPU).
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Output JSON file (written atomically at the end).
    #[arg(long)]
    pub out: PathBuf,
    /// No progress bar and no table.
    #[arg(long, short)]
    pub quiet: bool,
}

/// `--plots DIR N`: the folder and how many images to draw.
fn parse_plots(values: &[String]) -> Result<Option<(PathBuf, usize)>> {
    match values {
        [] => Ok(None),
        [dir, n] => {
            let n: usize = n.parse().with_context(|| format!("--plots DIR N: N must be a whole number, got `{n}`"))?;
            Ok(Some((PathBuf::from(dir), n)))
        }
        _ => bail!("--plots takes a folder and a count: --plots DIR N"),
    }
}

/// Evaluates, then prints the table unless quiet.
pub fn run(a: Args) -> Result<()> {
    let request = EvalRequest {
        plots: parse_plots(&a.plots)?,
        checkpoint: a.checkpoint,
        data: a.data,
        data_format: a.data_format,
        split: a.split,
        classes: a.classes,
        objects: a.objects,
        min_visib: a.min_visib,
        grid_level: a.grid_level,
        shapes: a.shapes,
        limit: a.limit,
        synthetic_per_shape: a.synthetic_per_shape,
        likelihood: a.likelihood,
        refine: a.refine,
        device: a.device,
        out: a.out,
        quiet: a.quiet,
    };
    let e = evaluate(&request)?;
    if !request.quiet {
        print!("{}", e.report.markdown());
        println!(
            "\n{} images, grid level {} ({} rotations), log likelihood: {}; {:.1} s; wrote {}",
            e.images,
            request.grid_level,
            e.grid_size,
            hyperpose_metrics::LikelihoodMode::from(request.likelihood),
            e.seconds,
            request.out.display()
        );
    }
    Ok(())
}
