//! Throw-away diagnostic: where the argmax lands on images whose argmax misses every mode.
use hyperpose_data::{loader::write_planar, symsol, Shape, Split};
use hyperpose_model::Model;
use nalgebra::Rotation3;
use so3_grid::{geodesic_distance, HopfGrid};
use std::error::Error;
use std::path::Path;

fn main() -> Result<(), Box<dyn Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (model, _) = Model::load(Path::new(&args[0]))?;
    let grid = HopfGrid::new(3)?;
    let rots = grid.rotations();
    let rf = grid.rotations_row_major_f32();
    let shape = Shape::from_name(&args[2]).unwrap();
    let mut fails = 0;
    for (i, ex) in symsol::examples(Path::new(&args[1]), Split::Test, &[shape])?.take(50).enumerate() {
        let ex = ex?;
        let (w, h) = ex.image.dimensions();
        let mut planar = vec![0f32; 3 * (w * h) as usize];
        write_planar(&ex.image, &mut planar);
        let image = model.images_tensor(&planar, 1, h as usize, w as usize)?;
        let f = model.features(&image)?;
        let l = model.logits_at(&f, &rf)?.swap_remove(0);
        let (k, _) = l.iter().enumerate().fold((0, f32::MIN), |a, (j, &v)| if v > a.1 { (j, v) } else { a });
        let top = rots[k];
        let (near, d) = ex
            .equivalent
            .iter()
            .map(|e| (*e, geodesic_distance(&top, e)))
            .fold((Rotation3::identity(), 9.0), |a, b| if b.1 < a.1 { b } else { a });
        if d.to_degrees() > 15.0 {
            fails += 1;
            let delta: Rotation3<f64> = top * near.inverse();
            let (axis, angle) = delta.axis_angle().map(|(a, t)| (a.into_inner(), t)).unwrap_or_default();
            // The object's symmetry axis (z) in the world, for the round solids.
            let ax = ex.rotation * nalgebra::Vector3::z();
            println!(
                "img {i:2}: error {:6.1}°, Δ (world) axis [{:5.2} {:5.2} {:5.2}] angle {:6.1}°, object z in world [{:5.2} {:5.2} {:5.2}]",
                d.to_degrees(), axis.x, axis.y, axis.z, angle.to_degrees(), ax.x, ax.y, ax.z
            );
        }
    }
    println!("{fails} of 50 beyond 15°");
    Ok(())
}
