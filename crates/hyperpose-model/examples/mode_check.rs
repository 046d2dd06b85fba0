//! Where a trained model's density peaks when it misses: for each SYMSOL test image of one
//! shape, the highest rotation of the level-3 grid against the image's equivalent rotations.
//! Each miss beyond 15° prints the turn `Δ = R_peak · R_nearestᵀ` in world coordinates: an
//! axis in the image plane (z ≈ 0) is a tilt towards or away from the camera, the depth
//! ambiguity of docs/experiments.md #44; an axis along z is an in-plane turn.
//!
//! ```sh
//! cargo run --release -p hyperpose-model --example mode_check -- RUN_DIR DATA_DIR SHAPE [IMAGES (50)]
//! ```

use hyperpose_data::{symsol, Shape, Split};
use hyperpose_model::{predict::image_tensor, Model};
use so3_grid::{geodesic_distance, HopfGrid};
use std::error::Error;
use std::path::Path;

/// Misses are counted beyond this many degrees (the benchmark's Acc@15).
const MISS_DEG: f64 = 15.0;

fn main() -> Result<(), Box<dyn Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 3 {
        return Err("usage: mode_check RUN_DIR DATA_DIR SHAPE [IMAGES (50)]".into());
    }
    let shape = Shape::from_name(&args[2]).ok_or_else(|| format!("unknown shape `{}`", args[2]))?;
    let limit: usize = match args.get(3) {
        Some(s) => s.parse().map_err(|e| format!("IMAGES `{s}`: {e}"))?,
        None => 50,
    };
    let (model, _) = Model::load(Path::new(&args[0]))?;
    let grid = HopfGrid::new(3)?;
    let rotations = grid.rotations();
    let queries = grid.rotations_row_major_f32();
    let (mut seen, mut misses) = (0, 0);
    for (i, ex) in symsol::examples(Path::new(&args[1]), Split::Test, &[shape])?.take(limit).enumerate() {
        let ex = ex?;
        let image = image_tensor(&model, &ex.image)?;
        let logits = model.logits_at(&model.features(&image)?, &queries)?.swap_remove(0);
        let peak = logits.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).map_or(0, |(k, _)| k);
        let top = rotations[peak];
        let Some((near, error)) =
            ex.equivalent.iter().map(|e| (*e, geodesic_distance(&top, e))).min_by(|a, b| a.1.total_cmp(&b.1))
        else {
            return Err(format!("test image {i} of {} has no annotated rotation", shape.name()).into());
        };
        seen += 1;
        if error.to_degrees() > MISS_DEG {
            misses += 1;
            let axis = (top * near.inverse()).axis_angle().map_or(nalgebra::Vector3::z(), |(a, _)| a.into_inner());
            println!(
                "image {i:3}: peak {:5.1}° from the nearest of {} modes, Δ axis (world) [{:5.2} {:5.2} {:5.2}]",
                error.to_degrees(),
                ex.equivalent.len(),
                axis.x,
                axis.y,
                axis.z
            );
        }
    }
    if seen == 0 {
        return Err(format!("no {} images in the test split of {}", shape.name(), args[1]).into());
    }
    println!("{misses} of {seen} {} images peak more than {MISS_DEG}° from every equivalent rotation", shape.name());
    Ok(())
}
