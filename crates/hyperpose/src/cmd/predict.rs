//! `hyperpose predict`.

use anyhow::Result;
use hyperpose_metrics::RefineOptions;
use hyperpose_model::predict::PredictOptions;
use hyperpose_workflows::predict::{parse_bbox, predict, text, PredictRequest};
use std::path::PathBuf;

/// Predict the distribution over rotations of one or more images.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Run folder written by `hyperpose train`.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Image files (PNG or JPEG, any size: resized as in training).
    #[arg(required = true)]
    pub images: Vec<PathBuf>,
    /// Grid level, 0 to 6 (5: 2 359 296 rotations).
    #[arg(long, default_value_t = 5)]
    pub grid_level: u32,
    /// Number of separated modes to list.
    #[arg(long, default_value_t = 5)]
    pub top_k: usize,
    /// Modes closer than this many degrees are one mode.
    #[arg(long, default_value_t = 30.0)]
    pub min_separation_deg: f64,
    /// Refine the mode by gradient ascent on the logit (IPDF: 100 steps of 1e-4).
    #[arg(long)]
    pub refine: bool,
    /// Write the log density over the grid as float32 .npy `[N]`, in the index order of
    /// `hyperpose grid` (one image only).
    #[arg(long)]
    pub density_out: Option<PathBuf>,
    /// Draw the distribution beside the image (IPDF's Mollweide/Hopf plot) to this
    /// `.png` or `.svg` file (one image only).
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// One JSON object per image on stdout instead of text.
    #[arg(long)]
    pub json: bool,
    /// Device for the model: cpu or cuda (a `cuda` build).
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Crop each image to this object box first, exactly as training crops boxed datasets
    /// (Pascal3D+, folder, BOP): the box enlarged by 1.1667 about its centre, clipped to the
    /// image, resized to the model's input size. `X0,Y0,X1,Y1` in pixel edges (`0,0,W,H` is the
    /// whole image; a Pascal3D+ annotation's 1-based `[x1 y1 x2 y2]` is `x1-1,y1-1,x2,y2`).
    #[arg(long, value_name = "X0,Y0,X1,Y1", value_parser = parse_bbox, allow_hyphen_values = true)]
    pub bbox: Option<[f64; 4]>,
    /// Draw N rotations from each image's density (a cell by its mass, then a uniform rotation
    /// inside it: continuous, not grid points); the JSON lists them as quaternions
    /// (`samples_wxyz`).
    #[arg(long, value_name = "N", default_value_t = 0)]
    pub samples: usize,
    /// Write the samples as float64 .npy `[N, 3, 3]` (row-major matrices, as `hyperpose grid`
    /// writes rotations) to this file (one image only; needs --samples).
    #[arg(long)]
    pub samples_out: Option<PathBuf>,
    /// Seed of the samples.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Coarse to fine: score the level-2 grid, then only the children of its 256 most probable
    /// cells, level by level down to this level (3 to 7; 6 and 7 are finer than --grid-level can
    /// go), for the modes, entropy and samples. Much faster than the full grid and exact where
    /// the mass sits in the expanded cells; a mode narrower than a level-2 cell that scores low
    /// there can be missed (docs/sampling.md). Not with --density-out or --plot.
    #[arg(long, value_name = "LEVEL")]
    pub fast_level: Option<u32>,
    /// Average the density over this many views of the image turned about the camera axis,
    /// within the turns the run was trained with (4: ±15° and ±45° for `uniform:60`): evens out
    /// the heights of a symmetric object's modes, each view costing 4-5 plain ones. Not with
    /// --fast-level.
    #[arg(long, value_name = "N", default_value_t = 1)]
    pub turned_views: usize,
}

/// Predicts each image and prints its report (text, or one JSON object per line).
pub fn run(a: Args) -> Result<()> {
    let request = PredictRequest {
        checkpoint: a.checkpoint,
        images: a.images,
        grid_level: a.grid_level,
        options: PredictOptions {
            top_k: a.top_k,
            min_separation_deg: a.min_separation_deg,
            refine: a.refine.then(RefineOptions::default),
        },
        density_out: a.density_out,
        plot: a.plot,
        device: a.device,
        bbox: a.bbox,
        samples: a.samples,
        samples_out: a.samples_out,
        seed: a.seed,
        fast_level: a.fast_level,
        turned_views: a.turned_views,
    };
    predict(&request, |p| {
        if a.json {
            println!("{}", serde_json::to_string(p)?);
        } else {
            print!("{}", text(p));
        }
        Ok(())
    })
}
