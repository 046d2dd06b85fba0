//! How far IPDF's training loss sees a trained model's density: for SYMSOL images, the
//! loss's estimate of the log density at the ground truth with N random queries,
//! `log softmax_gt + ln N − ln π²`, against the exact log density normalised on the level-4
//! grid. The estimate cannot exceed `ln(N/π²)` (the ground truth's own term), so where it
//! falls short of the exact value the loss's gradient has faded (docs/experiments.md, #40).
//!
//! ```sh
//! cargo run --release -p hyperpose-model --example loss_estimate -- RUN_DIR DATA_DIR [test|train] [IMAGES_PER_SHAPE]
//! ```

mod common;

use hyperpose_data::Shape;
use hyperpose_model::{density::logsumexp, predict::image_tensor, queries::make_queries};
use so3_grid::HopfGrid;
use std::error::Error;

/// Query counts the estimate is taken at.
const QUERIES: [usize; 4] = [256, 1024, 4096, 16384];
/// Independent query draws averaged per image and count.
const DRAWS: u64 = 4;

fn main() -> Result<(), Box<dyn Error>> {
    let common::RunArgs { model, data, split, per_shape } = common::run_args("loss_estimate", 20)?;
    let grid = HopfGrid::new(4)?;
    let ln_pi2 = std::f64::consts::PI.powi(2).ln();
    println!("shape  exact | estimate (softmax_gt) at N = {QUERIES:?}");
    for shape in Shape::SYMSOL1 {
        let (mut estimate, mut share) = ([0f64; QUERIES.len()], [0f64; QUERIES.len()]);
        let (mut exact, mut n) = (0f64, 0u64);
        for ex in common::shape_examples(&data, split, shape, per_shape)? {
            let image = image_tensor(&model, &ex.image)?;
            let features = model.features(&image)?;
            let gt = so3_grid::to_row_major_f32(&ex.rotation);
            for (k, &q) in QUERIES.iter().enumerate() {
                for draw in 0..DRAWS {
                    let queries = make_queries(7, n * DRAWS + draw, 0, q, &gt, None);
                    let logits = model.logits_at(&features, &queries)?.swap_remove(0);
                    let log_share = logits[q - 1] as f64 - logsumexp(&logits);
                    estimate[k] += log_share + (q as f64).ln() - ln_pi2;
                    share[k] += log_share.exp();
                }
            }
            exact += model.log_density_at(&image, &[ex.rotation], &grid)?[0] as f64;
            n += 1;
        }
        let draws = (n * DRAWS) as f64;
        print!("{:6} {:5.2} |", shape.name(), exact / n as f64);
        for k in 0..QUERIES.len() {
            print!(" {:5.2} ({:.2})", estimate[k] / draws, share[k] / draws);
        }
        println!();
    }
    Ok(())
}
