//! The log likelihood a trained model would score with its logits divided by a temperature
//! `T`: `log p_T(R) = ℓ(R)/T − logsumexp_grid(ℓ/T) + ln N − ln π²`. A diagnostic for
//! calibration (docs/experiments.md): `T < 1` sharpens the density, `T > 1` widens it.
//!
//! ```sh
//! cargo run --release -p hyperpose-model --example temperature -- RUN_DIR DATA_DIR [test|train] [IMAGES_PER_SHAPE (50)]
//! ```
//!
//! Prints one JSON line per shape and temperature with the mean over images of the mean
//! over the annotated equivalent rotations of `log p_T` (level-4 grid, exact likelihood).

mod common;

use hyperpose_data::Shape;
use hyperpose_model::{density::logsumexp, predict::image_tensor};
use so3_grid::HopfGrid;
use std::error::Error;

const TEMPERATURES: [f64; 9] = [0.6, 0.7, 0.8, 0.9, 1.0, 1.1, 1.2, 1.35, 1.5];

fn main() -> Result<(), Box<dyn Error>> {
    let common::RunArgs { model, data, split, per_shape } = common::run_args("temperature", 50)?;
    let grid = HopfGrid::new(4)?;
    let norm = (grid.len() as f64).ln() - std::f64::consts::PI.powi(2).ln();
    let mut all = vec![0f64; TEMPERATURES.len()];
    for shape in Shape::SYMSOL1 {
        let mut sums = vec![0f64; TEMPERATURES.len()];
        let examples = common::shape_examples(&data, split, shape, per_shape)?;
        for ex in &examples {
            if ex.equivalent.is_empty() {
                return Err(format!("a {} image has no annotated rotations", shape.name()).into());
            }
            let image = image_tensor(&model, &ex.image)?;
            let (g, at) =
                model.log_density_on_grid_and_at(&image, &grid, std::slice::from_ref(&ex.equivalent))?.swap_remove(0);
            for (s, &t) in sums.iter_mut().zip(&TEMPERATURES) {
                let scaled: Vec<f32> = g.iter().map(|&v| (f64::from(v) / t) as f32).collect();
                let lse = logsumexp(&scaled);
                let mean = at.iter().map(|&v| f64::from(v) / t - lse + norm).sum::<f64>() / at.len() as f64;
                *s += mean;
            }
        }
        let n = examples.len();
        for ((s, &t), a) in sums.iter().zip(&TEMPERATURES).zip(all.iter_mut()) {
            *a += s / n as f64 / Shape::SYMSOL1.len() as f64;
            println!(
                "{}",
                serde_json::json!({"shape": shape.name(), "temperature": t, "log_likelihood": s / n as f64, "images": n})
            );
        }
    }
    for (a, &t) in all.iter().zip(&TEMPERATURES) {
        println!("{}", serde_json::json!({"shape": "average", "temperature": t, "log_likelihood": a}));
    }
    Ok(())
}
