//! How much of a trained model's SYMSOL log likelihood is lost to unequal modes. The
//! benchmark scores the mean over an image's equivalent rotations of the log density; the
//! same mass spread evenly over them would score the log of the mean density instead. The
//! difference (Jensen's gap) is what a symmetric model would gain without any sharper modes
//! (docs/experiments.md, #43 and #76).
//!
//! ```sh
//! cargo run --release -p hyperpose-model --example mode_balance -- RUN_DIR DATA_DIR [test|train] [IMAGES_PER_SHAPE (50)]
//! ```
//!
//! Prints one JSON line per shape: `mean_log_p` (the benchmark's figure), `log_mean_p` (the
//! same mass spread evenly), `gap`, `rendered_log_p` (at the rotation the image was rendered
//! and labelled with: above `mean_log_p` on training images means the labels are
//! remembered), and the weakest and strongest mode's log density, each averaged over images.

mod common;

use hyperpose_data::Shape;
use hyperpose_model::{density::logsumexp, predict::image_tensor};
use so3_grid::HopfGrid;
use std::error::Error;

fn main() -> Result<(), Box<dyn Error>> {
    let common::RunArgs { model, data, split, per_shape } = common::run_args("mode_balance", 50)?;
    let grid = HopfGrid::new(4)?;
    for shape in Shape::SYMSOL1 {
        let (mut metric, mut balanced, mut rendered, mut lo, mut hi, mut n) = (0f64, 0f64, 0f64, 0f64, 0f64, 0u64);
        for ex in common::shape_examples(&data, split, shape, per_shape)? {
            let image = image_tensor(&model, &ex.image)?;
            if ex.equivalent.is_empty() {
                return Err(format!("a {} image has no annotated rotations", shape.name()).into());
            }
            // The rendering rotation last, so that the grid is normalised over once per image.
            let mut at = ex.equivalent.clone();
            at.push(ex.rotation);
            let mut log_p = model.log_density_at(&image, &at, &grid)?;
            rendered += log_p.pop().map_or(0.0, f64::from);
            let k = log_p.len() as f64;
            metric += log_p.iter().map(|&m| f64::from(m)).sum::<f64>() / k;
            balanced += logsumexp(&log_p) - k.ln();
            lo += log_p.iter().copied().fold(f32::INFINITY, f32::min) as f64;
            hi += log_p.iter().copied().fold(f32::NEG_INFINITY, f32::max) as f64;
            n += 1;
        }
        let n = n as f64;
        let line = serde_json::json!({
            "shape": shape.name(),
            "split": split.name(),
            "images": n,
            "mean_log_p": metric / n,
            "log_mean_p": balanced / n,
            "gap": (balanced - metric) / n,
            "rendered_log_p": rendered / n,
            "weakest_mode_log_p": lo / n,
            "strongest_mode_log_p": hi / n,
        });
        println!("{line}");
    }
    Ok(())
}
