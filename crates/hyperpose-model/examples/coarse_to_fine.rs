//! Coarse to fine against the full grid on a trained SYMSOL model: for held-out renders of each
//! SYMSOL I shape, the full level-5 and level-6 densities and coarse to fine down to levels 5, 6
//! and 7, timed; whether the top cell is the full grid's (or how far from it), the full grid's
//! mass outside the fine cells, and each method's error to the nearest equivalent rotation. One
//! JSON line per image and level, then one summary line per level.
//!
//! ```sh
//! cargo run --release -p hyperpose-model --example coarse_to_fine -- RUN_DIR [IMAGES_PER_SHAPE (10)] [KEEP (256)]
//! ```

use hyperpose_data::{render::synthetic_example, Shape};
use hyperpose_metrics::{CoarseToFine, GridDensity};
use hyperpose_model::predict::Predictor;
use serde_json::json;
use so3_grid::{geodesic_distance, HopfGrid, Rotation3};
use std::error::Error;
use std::path::Path;
use std::time::Instant;

/// The renders' seed, which no training run uses.
const SEED: u64 = 20_261_224;

fn error_deg(r: &Rotation3<f64>, truths: &[Rotation3<f64>]) -> f64 {
    truths.iter().map(|t| geodesic_distance(r, t)).fold(f64::INFINITY, f64::min).to_degrees()
}

fn main() -> Result<(), Box<dyn Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let run = args.first().ok_or("usage: coarse_to_fine RUN_DIR [IMAGES_PER_SHAPE (10)] [KEEP (256)]")?;
    let per_shape: u64 = args.get(1).map_or(Ok(10), |s| s.parse())?;
    let keep: usize = args.get(2).map_or(Ok(256), |s| s.parse())?;
    let predictor = Predictor::load(Path::new(run), &candle_core::Device::Cpu)?;
    let size = predictor.image_size() as u32;
    let grids = [HopfGrid::new(5)?, HopfGrid::new(6)?];
    let mut lines = Vec::new();
    for shape in [Shape::Cone, Shape::Cyl, Shape::Tet, Shape::Cube, Shape::Icosa] {
        for i in 0..per_shape {
            let ex = synthetic_example(shape, SEED, i, size);
            let mut full: Vec<(GridDensity, f64)> = Vec::new();
            for grid in &grids {
                let t = Instant::now();
                let d = predictor.density(&ex.image, grid)?;
                full.push((d, t.elapsed().as_secs_f64()));
            }
            for level in [5u32, 6, 7] {
                let t = Instant::now();
                let sparse =
                    predictor.coarse_to_fine(&ex.image, &CoarseToFine { level, keep, ..CoarseToFine::default() })?;
                let seconds = t.elapsed().as_secs_f64();
                let top = &sparse.top_modes(1, 0.0)?[0];
                // Level 7 is compared with the finest full grid, level 6.
                let k = (level.min(6) - 5) as usize;
                let (density, full_s) = &full[k];
                let full_top = grids[k].rotation(density.argmax());
                let missed = (level <= 6)
                    .then(|| 1.0 - sparse.fine_cells().iter().map(|&(c, _)| density.probability(c)).sum::<f64>());
                let line = json!({
                    "shape": shape.name(), "image": i, "level": level, "keep": keep,
                    "seconds": seconds, "evaluations": sparse.evaluations(),
                    "full_level": level.min(6), "full_seconds": full_s,
                    "same_cell": level <= 6 && top.index == density.argmax(),
                    "distance_to_full_top_deg": geodesic_distance(&top.rotation, &full_top).to_degrees(),
                    "missed_mass": missed,
                    "error_deg": error_deg(&top.rotation, &ex.equivalent),
                    "full_error_deg": error_deg(&full_top, &ex.equivalent),
                });
                println!("{line}");
                lines.push(line);
            }
        }
    }
    for level in [5u32, 6, 7] {
        let of: Vec<&serde_json::Value> = lines.iter().filter(|l| l["level"] == level).collect();
        let f = |key: &str| -> Vec<f64> { of.iter().filter_map(|l| l[key].as_f64()).collect() };
        let median = |mut v: Vec<f64>| {
            v.sort_by(f64::total_cmp);
            v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
        };
        let mean = |v: Vec<f64>| v.iter().sum::<f64>() / v.len().max(1) as f64;
        let step = 360.0 / (6u32 << level.min(6)) as f64;
        let near =
            of.iter().filter(|l| l["distance_to_full_top_deg"].as_f64().unwrap_or(f64::INFINITY) <= 2.0 * step).count();
        println!(
            "{}",
            json!({
                "summary": level, "images": of.len(), "keep": keep, "full_level": level.min(6),
                "same_cell": of.iter().filter(|l| l["same_cell"] == true).count() as f64 / of.len() as f64,
                "within_two_tilt_steps": near as f64 / of.len() as f64,
                "mean_missed_mass": if level <= 6 { mean(f("missed_mass")) } else { f64::NAN },
                "max_missed_mass": f("missed_mass").into_iter().fold(f64::NAN, f64::max),
                "median_seconds": median(f("seconds")), "median_full_seconds": median(f("full_seconds")),
                "median_evaluations": median(f("evaluations")),
                "median_error_deg": median(f("error_deg")), "median_full_error_deg": median(f("full_error_deg")),
            })
        );
    }
    Ok(())
}
