//! `hyperpose data`.

use hyperpose_workflows::data::{list, stats, Dataset, ListRequest, SplitArg};
use std::path::PathBuf;

/// Output format of `data list`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    /// One JSON object per line.
    Jsonl,
}

/// Inspect a dataset the way training and evaluation read it.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// What to do.
    #[command(subcommand)]
    pub command: DataCommand,
}

/// `data` subcommands.
#[derive(clap::Subcommand, Debug)]
pub enum DataCommand {
    /// Print one JSON object per example. Every format has {"object" (shape, class or object
    /// name), "image" (the file, or null inside TFDS records), "bbox" (null without one),
    /// "rotation" (9 floats, row-major, object to camera), "num_equivalent"}. SYMSOL adds
    /// "label", "shape", "equivalent_sum" and "image_sha256" (of the decoded RGB8 pixels,
    /// row-major HWC); Pascal3D+ adds "class", "azimuth", "elevation", "theta" and "easy", and
    /// its bbox is the annotation's own (1-based pixels [x1, y1, x2, y2]); folder and BOP boxes
    /// are [x0, y0, x1, y1] in pixel edges.
    List(ListArgs),
    /// Print the number of examples per split and shape (SYMSOL), class (Pascal3D+) or object
    /// (folder, BOP), as JSON.
    Stats(StatsArgs),
}

/// Arguments of `data list`.
#[derive(clap::Args, Debug)]
pub struct ListArgs {
    /// Dataset kind.
    #[arg(long, value_enum)]
    pub dataset: Dataset,
    /// Dataset path.
    pub path: PathBuf,
    /// Split to list.
    #[arg(long, value_enum, default_value_t = SplitArg::Test)]
    pub split: SplitArg,
    /// SYMSOL shapes: `symsol1`, `symsol2`, `all`, or names like `cube,cone`.
    #[arg(long, default_value = "all")]
    pub shapes: String,
    /// Pascal3D+ classes: `all` or names like `car,chair`.
    #[arg(long, default_value = "all")]
    pub classes: String,
    /// Folder or BOP objects: names (folder) or ids such as `1,5` (BOP). Default: all.
    #[arg(long)]
    pub objects: Option<String>,
    /// BOP: keep object instances with at least this visible fraction.
    #[arg(long, value_name = "FRACTION", default_value_t = hyperpose_model::config::DEFAULT_MIN_VISIB_FRACT)]
    pub min_visib: f64,
    /// BOP: the split folder to list (test, train_pbr, test_primesense, …), overriding --split.
    #[arg(long)]
    pub bop_split: Option<String>,
    /// Output format.
    #[arg(long, value_enum, default_value_t = Format::Jsonl)]
    pub format: Format,
    /// Stop after this many examples (default: all).
    #[arg(long)]
    pub limit: Option<usize>,
}

/// Arguments of `data stats`.
#[derive(clap::Args, Debug)]
pub struct StatsArgs {
    /// Dataset kind.
    #[arg(long, value_enum)]
    pub dataset: Dataset,
    /// Dataset path.
    pub path: PathBuf,
    /// Pascal3D+ classes: `all` or names like `car,chair`.
    #[arg(long, default_value = "all")]
    pub classes: String,
    /// BOP: keep object instances with at least this visible fraction.
    #[arg(long, value_name = "FRACTION", default_value_t = hyperpose_model::config::DEFAULT_MIN_VISIB_FRACT)]
    pub min_visib: f64,
}

/// Runs a `data` subcommand.
pub fn run(args: Args) -> anyhow::Result<()> {
    match args.command {
        DataCommand::List(a) => {
            let Format::Jsonl = a.format;
            let request = ListRequest {
                dataset: a.dataset,
                path: a.path,
                split: a.split,
                shapes: a.shapes,
                classes: a.classes,
                objects: a.objects,
                min_visib: a.min_visib,
                bop_split: a.bop_split,
                limit: a.limit,
            };
            list(&request, std::io::stdout().lock())
        }
        DataCommand::Stats(a) => {
            let report = stats(a.dataset, &a.path, &a.classes, a.min_visib)?;
            println!("{}", serde_json::to_string_pretty(&report)?);
            Ok(())
        }
    }
}
