//! `hyperpose plot`.

use anyhow::Result;
use hyperpose_workflows::plot::{plot_curves, plot_density, plot_distribution, plot_grid, MapStyle};
use std::path::PathBuf;

/// Draw figures: distributions over rotations (IPDF's Mollweide plot), the grid, training curves.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Which figure.
    #[command(subcommand)]
    pub command: PlotCommand,
}

/// The figures `hyperpose plot` draws.
#[derive(clap::Subcommand, Debug)]
pub enum PlotCommand {
    /// The Hopf grid itself: every rotation of a level with the same probability.
    Grid(GridArgs),
    /// Training loss, learning rate and evaluation log likelihood of a run.
    Curves(CurvesArgs),
    /// A model's predicted distribution for one image, beside the image.
    Distribution(DistributionArgs),
    /// A log density saved by `hyperpose predict --density-out` (no model needed).
    Density(DensityArgs),
}

/// Options every map plot shares.
#[derive(clap::Args, Debug)]
pub struct MapOptions {
    /// Output file, `.png` or `.svg`.
    #[arg(long)]
    pub out: PathBuf,
    /// Pixels per inch (the figure is 8×4 inches, 10.5×4 with an image).
    #[arg(long, default_value_t = 100.0)]
    pub dpi: f32,
    /// Title above the map.
    #[arg(long)]
    pub title: Option<String>,
    /// Draw rotations whose probability mass exceeds this (default: 0.01 / grid size).
    #[arg(long)]
    pub threshold: Option<f64>,
    /// Leave out the degree labels of the graticule.
    #[arg(long)]
    pub no_labels: bool,
}

impl MapOptions {
    fn style(&self) -> MapStyle {
        MapStyle { dpi: self.dpi, title: self.title.clone(), threshold: self.threshold, labels: !self.no_labels }
    }
}

/// `hyperpose plot grid`.
#[derive(clap::Args, Debug)]
pub struct GridArgs {
    /// Grid level, 0 to 6 (72·8^level rotations; 1: 576, 2: 4 608).
    #[arg(long, default_value_t = 1)]
    pub level: u32,
    /// The map's look.
    #[command(flatten)]
    pub map: MapOptions,
}

/// `hyperpose plot curves`.
#[derive(clap::Args, Debug)]
pub struct CurvesArgs {
    /// Run folder of `hyperpose train` (or a metrics .jsonl file).
    pub run_dir: PathBuf,
    /// Output file, `.png` or `.svg` [default: RUN_DIR/curves.png].
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Pixels per inch (the figure is 12×3.6 inches).
    #[arg(long, default_value_t = 100.0)]
    pub dpi: f32,
}

/// `hyperpose plot distribution`.
#[derive(clap::Args, Debug)]
pub struct DistributionArgs {
    /// Run folder written by `hyperpose train`.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// The image (PNG or JPEG, any size: resized as in training).
    pub image: PathBuf,
    /// Ground-truth rotations, .npy float32/float64 `[M, 3, 3]` or `[3, 3]`, drawn as rings.
    #[arg(long)]
    pub truth: Option<PathBuf>,
    /// Grid level of the evaluated density, 0 to 6 (4: 294 912 rotations).
    #[arg(long, default_value_t = 4)]
    pub grid_level: u32,
    /// The map's look.
    #[command(flatten)]
    pub map: MapOptions,
}

/// `hyperpose plot density`.
#[derive(clap::Args, Debug)]
pub struct DensityArgs {
    /// Log density over the grid, .npy float `[N]` in grid index order (`predict --density-out`).
    #[arg(long)]
    pub density: PathBuf,
    /// Grid level the density is on (default: the level of size N).
    #[arg(long)]
    pub level: Option<u32>,
    /// The input image, shown on the left.
    #[arg(long)]
    pub image: Option<PathBuf>,
    /// Ground-truth rotations, .npy float32/float64 `[M, 3, 3]` or `[3, 3]`, drawn as rings.
    #[arg(long)]
    pub truth: Option<PathBuf>,
    /// The map's look.
    #[command(flatten)]
    pub map: MapOptions,
}

/// Draws the figure and says where it went.
pub fn run(args: Args) -> Result<()> {
    let out = match args.command {
        PlotCommand::Grid(a) => plot_grid(a.level, &a.map.style(), &a.map.out).map(|()| a.map.out)?,
        PlotCommand::Curves(a) => plot_curves(&a.run_dir, a.out.as_deref(), a.dpi)?,
        PlotCommand::Distribution(a) => {
            let style = a.map.style();
            plot_distribution(&a.checkpoint, &a.image, a.truth.as_deref(), a.grid_level, &style, &a.map.out)?;
            a.map.out
        }
        PlotCommand::Density(a) => {
            let (image, truth) = (a.image.as_deref(), a.truth.as_deref());
            plot_density(&a.density, a.level, image, truth, &a.map.style(), &a.map.out)?;
            a.map.out
        }
    };
    eprintln!("wrote {}", out.display());
    Ok(())
}
