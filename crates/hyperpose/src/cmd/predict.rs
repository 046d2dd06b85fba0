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
