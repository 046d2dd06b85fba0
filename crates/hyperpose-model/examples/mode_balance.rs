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

use hyperpose_data::{loader::write_planar, symsol, Shape, Split};
use hyperpose_model::{density::logsumexp, Model};
use so3_grid::HopfGrid;
use std::error::Error;
use std::path::Path;

fn main() -> Result<(), Box<dyn Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 2 {
        return Err("usage: mode_balance RUN_DIR DATA_DIR [test|train] [IMAGES_PER_SHAPE (50)]".into());
    }
    let split: Split = args.get(2).map_or("test", String::as_str).parse()?;
    let per_shape: usize = match args.get(3) {
        Some(s) => s.parse().map_err(|e| format!("IMAGES_PER_SHAPE `{s}`: {e}"))?,
        None => 50,
    };
    let (model, _) = Model::load(Path::new(&args[0]))?;
    let grid = HopfGrid::new(4)?;
    for shape in Shape::SYMSOL1 {
        let (mut metric, mut balanced, mut rendered, mut lo, mut hi, mut n) = (0f64, 0f64, 0f64, 0f64, 0f64, 0u64);
        for ex in symsol::examples(Path::new(&args[1]), split, &[shape])?.take(per_shape) {
            let ex = ex?;
            let (w, h) = ex.image.dimensions();
            let mut planar = vec![0f32; 3 * (w * h) as usize];
            write_planar(&ex.image, &mut planar);
            let image = model.images_tensor(&planar, 1, h as usize, w as usize)?;
            let modes: Vec<f64> =
                model.log_density_at(&image, &ex.equivalent, &grid)?.into_iter().map(f64::from).collect();
            if modes.is_empty() {
                return Err(format!("a {} image has no annotated rotations", shape.name()).into());
            }
            let k = modes.len() as f64;
            metric += modes.iter().sum::<f64>() / k;
            balanced += logsumexp(&modes.iter().map(|&m| m as f32).collect::<Vec<_>>()) - k.ln();
            lo += modes.iter().copied().fold(f64::INFINITY, f64::min);
            hi += modes.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            rendered += model.log_density_at(&image, &[ex.rotation], &grid)?[0] as f64;
            n += 1;
        }
        if n == 0 {
            return Err(format!("no {} images in the {} split of {}", shape.name(), split.name(), args[1]).into());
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
