//! One image's density averaged over views of it turned about the camera axis:
//! `p(R) = (1/K) Σ_k p_k(Rz(α_k)·R)`, where `p_k` is the density the model predicts for the
//! image turned counter-clockwise by `α_k` (whose rotation turns with it on the left, as
//! training's in-plane turns label it, [`hyperpose_data::augment::camera_roll`]).
//!
//! Why: a trained model gives the equivalent modes of a symmetric solid unequal heights, and
//! which modes it favours changes with the view; averaging a few turned views evens them out
//! (docs/experiments.md, #132: +0.45 to +0.51 of log likelihood on SYMSOL I-lite's validation
//! split with 8 views, +0.33 to +0.43 with 4), at K times the cost. A turn about the optical axis is exact for an orthographic
//! camera, and for a pinhole camera about its principal point; for an off-centre crop of a
//! photo it is an approximation. Each `p_k` is a normalised density and a left turn keeps the
//! Haar measure, so `p` is normalised too.
//!
//! ```
//! use hyperpose_metrics::{AnnotationSet, EvalOptions, GridEvaluator};
//! use hyperpose_model::predict::Predictor;
//! use hyperpose_model::turned_views::{view_angles, TurnedViewsDensity};
//! use hyperpose_model::{HeadConfig, Model, ModelConfig, TrainConfig};
//! use so3_grid::HopfGrid;
//!
//! let cfg = TrainConfig {
//!     image_size: 32,
//!     in_plane_rotation: hyperpose_data::augment::InPlaneRotation::Uniform { max_deg: 60.0 },
//!     model: ModelConfig { head: HeadConfig::Hyper { hidden: 8 }, ..ModelConfig::default() },
//!     ..TrainConfig::default()
//! };
//! let model = Model::new(&cfg.model, &candle_core::Device::Cpu, cfg.seed)?;
//! let predictor = Predictor::new(model, cfg);
//! // Four views at ±15° and ±45°: inside the ±60° the run was trained with.
//! let angles = view_angles(predictor.config(), 4)?;
//! assert_eq!(angles, vec![-45.0, -15.0, 15.0, 45.0]);
//! let grid = HopfGrid::new(1)?;
//! let image = image::RgbImage::from_pixel(32, 32, image::Rgb([120, 120, 120]));
//! let views = TurnedViewsDensity::prepare(&predictor, &image, &angles, &grid)?;
//! // Scored as any density model is.
//! let evaluator = GridEvaluator::new(grid, EvalOptions::default());
//! let truth = AnnotationSet::new(vec![nalgebra::Rotation3::identity()])?;
//! let m = evaluator.evaluate(&TurnedViewsDensity(predictor.model()), &views, &truth)?;
//! assert!(m.log_likelihood.is_finite());
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use hyperpose_data::augment::{self, InPlaneRotation};
use hyperpose_metrics::DensityModel;
use so3_grid::HopfGrid;

use crate::density::{logsumexp, PreparedImage};
use crate::error::{ModelError, Result};
use crate::predict::{prediction_with, PredictOptions, Prediction, Predictor};
use crate::{Model, TrainConfig};

/// The `views` turns, in degrees, that suit a run trained with `cfg`'s in-plane turns: the
/// midpoints of `views` equal parts of `[−D, D]` for `uniform:D` (so one view is the image
/// itself), `views` equal steps round the circle for `uniform`, and multiples of 90° for
/// `quarter-turns` (1, 2 or 4 views). An error names the setting when it has no such views:
/// a run trained without turns has never seen a turned image.
pub fn view_angles(cfg: &TrainConfig, views: usize) -> Result<Vec<f64>> {
    if views == 0 {
        return Err(ModelError::Invalid("turned views: at least one view".into()));
    }
    if views == 1 {
        return Ok(vec![0.0]);
    }
    let k = views as f64;
    match cfg.in_plane_rotation {
        InPlaneRotation::None => Err(ModelError::Invalid(format!(
            "turned views: the run was trained without in-plane turns (in_plane_rotation = \"none\"), \
             so it has never seen a turned image; use 1 view, or a run trained with turns ({} views asked)",
            views
        ))),
        InPlaneRotation::QuarterTurns if 4 % views == 0 => Ok((0..views).map(|j| j as f64 * 360.0 / k).collect()),
        InPlaneRotation::QuarterTurns => Err(ModelError::Invalid(format!(
            "turned views: a run trained with quarter turns takes 1, 2 or 4 views, not {views}"
        ))),
        InPlaneRotation::Uniform { max_deg } if max_deg >= 180.0 => {
            Ok((0..views).map(|j| j as f64 * 360.0 / k).collect())
        }
        InPlaneRotation::Uniform { max_deg } => {
            Ok((0..views).map(|j| -max_deg + (j as f64 + 0.5) * 2.0 * max_deg / k).collect())
        }
    }
}

/// One turned view of an image: its turn and what the model prepared of it.
struct View {
    /// The turn, radians.
    angle: f64,
    /// The turned image's features and generated MLP.
    image: PreparedImage,
    /// `logsumexp` of its logits over the turned grid, minus `ln N − ln π²`: its logits
    /// minus this are its log density.
    log_z: f64,
}

/// An image prepared in several turned views ([`TurnedViewsDensity::prepare`]): each view's
/// generated MLP and normaliser, and the averaged log density on the grid it was prepared on.
pub struct TurnedViews {
    views: Vec<View>,
    grid_level: u32,
    grid_log_density: Vec<f32>,
}

impl TurnedViews {
    /// The turns, in degrees.
    pub fn angles_deg(&self) -> Vec<f64> {
        self.views.iter().map(|v| v.angle.to_degrees()).collect()
    }

    /// The averaged log density on every rotation of the grid it was prepared on, in grid
    /// index order.
    pub fn grid_log_density(&self) -> &[f32] {
        &self.grid_log_density
    }
}

/// The model's density averaged over turned views, as a [`DensityModel`] of the metrics
/// crate: its "logits" are the averaged log density itself (already normalised), so every
/// metric, the nearest-grid likelihood and refinement score the averaged density.
pub struct TurnedViewsDensity<'a>(pub &'a Model);

/// `rotations` (row-major f32) turned on the left by the camera roll `angle` (radians).
fn turned(rotations: &[[f32; 9]], angle: f64) -> Vec<[f32; 9]> {
    rotations.iter().map(|r| augment::roll_label(r, angle)).collect()
}

/// `log(exp(a) + exp(b))` (either may be −∞).
fn log_add_exp(a: f64, b: f64) -> f64 {
    let (hi, lo) = if a >= b { (a, b) } else { (b, a) };
    if lo == f64::NEG_INFINITY {
        return hi;
    }
    hi + (lo - hi).exp().ln_1p()
}

/// `log((1/K) Σ_k exp(x_k))` of the values `x` (finite or −∞).
fn log_mean_exp(x: &[f64]) -> f64 {
    let m = x.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if m == f64::NEG_INFINITY {
        return m;
    }
    m + (x.iter().map(|v| (v - m).exp()).sum::<f64>() / x.len() as f64).ln()
}

impl TurnedViewsDensity<'_> {
    /// `image` (resized as [`Predictor::preprocess`] without a box) in the views turned by
    /// `angles_deg` (degrees, counter-clockwise on screen; [`view_angles`] chooses them), each
    /// normalised over `grid`, their average taken on `grid`: one grid pass per view.
    pub fn prepare(
        predictor: &Predictor,
        image: &image::RgbImage,
        angles_deg: &[f64],
        grid: &HopfGrid,
    ) -> Result<TurnedViews> {
        if angles_deg.is_empty() {
            return Err(ModelError::Invalid("turned views: no turns given".into()));
        }
        if let Some(a) = angles_deg.iter().find(|a| !a.is_finite()) {
            return Err(ModelError::Invalid(format!("turned views: the turn {a}° is not a finite angle")));
        }
        if image.width() == 0 || image.height() == 0 {
            return Err(ModelError::Invalid(format!("image is empty ({}×{})", image.width(), image.height())));
        }
        let model = predictor.model();
        let base = predictor.preprocess(image, None);
        let rows = predictor.grid_rows(grid);
        let shift = (grid.len() as f64).ln() - std::f64::consts::PI.powi(2).ln();
        let mut views = Vec::with_capacity(angles_deg.len());
        // log Σ_k p_k on the grid, summed view by view so that only one view's logits are held.
        let mut log_sum = vec![f64::NEG_INFINITY; rows.len()];
        for &deg in angles_deg {
            let angle = deg.to_radians();
            let prepared = predictor.prepare(&augment::rotate_image(&base, angle))?;
            // A left turn keeps the grid's structure (each sphere pixel's tilts share their
            // first column, and Rz(π) commutes with the turn), so the grid's sign-orbit path
            // applies with orbits of two.
            let logits = model.prepared_logits_on_grid(&prepared, grid, &turned(&rows, angle))?;
            let log_z = logsumexp(&logits) - shift;
            for (acc, &l) in log_sum.iter_mut().zip(&logits) {
                *acc = log_add_exp(*acc, f64::from(l) - log_z);
            }
            views.push(View { angle, image: prepared, log_z });
        }
        let ln_k = (views.len() as f64).ln();
        let grid_log_density = log_sum.into_iter().map(|v| (v - ln_k) as f32).collect();
        Ok(TurnedViews { views, grid_level: grid.level(), grid_log_density })
    }
}

/// [`Predictor::predict`] of the density averaged over views of `image` turned by `angles_deg`
/// ([`view_angles`] chooses them): every mode, the refinement and the entropy are the averaged
/// density's.
pub fn predict(
    predictor: &Predictor,
    image: &image::RgbImage,
    grid: &HopfGrid,
    angles_deg: &[f64],
    opts: &PredictOptions,
) -> Result<Prediction> {
    let views = TurnedViewsDensity::prepare(predictor, image, angles_deg, grid)?;
    let density = hyperpose_metrics::GridDensity::from_logits(views.grid_log_density().to_vec())
        .map_err(|e| ModelError::Invalid(e.to_string()))?;
    prediction_with(&TurnedViewsDensity(predictor.model()), &views, grid, density, opts)
}

impl DensityModel for TurnedViewsDensity<'_> {
    type Input = TurnedViews;
    type Error = ModelError;

    fn logits(&self, input: &TurnedViews, rotations: &[[f32; 9]]) -> Result<Vec<f32>> {
        let mut per_view = Vec::with_capacity(input.views.len());
        for v in &input.views {
            let l = self.0.prepared_logits_at(&v.image, &turned(rotations, v.angle))?;
            per_view.push(l.into_iter().map(|l| f64::from(l) - v.log_z).collect::<Vec<f64>>());
        }
        let mut buf = vec![0f64; per_view.len()];
        Ok((0..rotations.len())
            .map(|i| {
                buf.iter_mut().zip(&per_view).for_each(|(b, v)| *b = v[i]);
                log_mean_exp(&buf) as f32
            })
            .collect())
    }

    fn grid_logits(&self, input: &TurnedViews, grid: &HopfGrid, rotations: &[[f32; 9]]) -> Result<Vec<f32>> {
        if grid.level() != input.grid_level || rotations.len() != input.grid_log_density.len() {
            return Err(ModelError::Invalid(format!(
                "turned views were prepared on the level-{} grid, not on level {} ({} rotations)",
                input.grid_level,
                grid.level(),
                rotations.len()
            )));
        }
        Ok(input.grid_log_density.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{HeadConfig, ModelConfig};
    use hyperpose_metrics::{AnnotationSet, EvalOptions, GridEvaluator};
    use nalgebra::Rotation3;

    fn predictor(turns: InPlaneRotation) -> Predictor {
        let cfg = TrainConfig {
            image_size: 32,
            in_plane_rotation: turns,
            model: ModelConfig { head: HeadConfig::Hyper { hidden: 16 }, ..ModelConfig::default() },
            ..TrainConfig::default()
        };
        let model = Model::new(&cfg.model, &candle_core::Device::Cpu, 7).unwrap();
        Predictor::new(model, cfg)
    }

    /// A picture with no symmetry, so that turned views differ.
    fn picture() -> image::RgbImage {
        image::RgbImage::from_fn(32, 32, |x, y| image::Rgb([(x * 8) as u8, (y * 5 + x) as u8, ((x * y) % 251) as u8]))
    }

    #[test]
    fn angles_follow_the_training_turns() {
        let uniform = |d| predictor(InPlaneRotation::Uniform { max_deg: d });
        assert_eq!(view_angles(uniform(60.0).config(), 1).unwrap(), vec![0.0]);
        assert_eq!(view_angles(uniform(60.0).config(), 3).unwrap(), vec![-40.0, 0.0, 40.0]);
        assert_eq!(view_angles(uniform(180.0).config(), 4).unwrap(), vec![0.0, 90.0, 180.0, 270.0]);
        let quarter = predictor(InPlaneRotation::QuarterTurns);
        assert_eq!(view_angles(quarter.config(), 2).unwrap(), vec![0.0, 180.0]);
        let e = view_angles(quarter.config(), 3).unwrap_err().to_string();
        assert!(e.contains("1, 2 or 4"), "{e}");
        let e = view_angles(predictor(InPlaneRotation::None).config(), 4).unwrap_err().to_string();
        assert!(e.contains("without in-plane turns"), "{e}");
        assert!(view_angles(quarter.config(), 0).is_err());
    }

    #[test]
    fn one_view_is_the_plain_density_and_the_average_is_normalised() {
        let p = predictor(InPlaneRotation::Uniform { max_deg: 60.0 });
        let grid = HopfGrid::new(2).unwrap();
        let img = picture();
        let plain = p.log_density(&img, &grid).unwrap();
        let one = TurnedViewsDensity::prepare(&p, &img, &[0.0], &grid).unwrap();
        for (a, b) in one.grid_log_density().iter().zip(&plain) {
            assert!((a - b).abs() < 1e-4, "{a} against {b}");
        }
        let four = TurnedViewsDensity::prepare(&p, &img, &[-45.0, -15.0, 15.0, 45.0], &grid).unwrap();
        assert_eq!(four.angles_deg().len(), 4);
        // Σ p·(π²/N) = 1 on the grid.
        let n = grid.len() as f64;
        let lse = logsumexp(four.grid_log_density());
        assert!((lse - (n.ln() - std::f64::consts::PI.powi(2).ln())).abs() < 1e-3, "{lse}");
        // The views differ, so the average is not the plain density.
        let diff = four.grid_log_density().iter().zip(&plain).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        assert!(diff > 1e-3, "{diff}");
    }

    #[test]
    fn the_average_is_the_mean_of_the_turned_views_densities() {
        let p = predictor(InPlaneRotation::Uniform { max_deg: 60.0 });
        let grid = HopfGrid::new(2).unwrap();
        let img = picture();
        let angles = [-30.0, 20.0];
        let views = TurnedViewsDensity::prepare(&p, &img, &angles, &grid).unwrap();
        let density = TurnedViewsDensity(p.model());
        // At grid points the exact path agrees with the grid pass (the fast path on turned
        // grids against the MLP at each rotation).
        let rows = grid.rotations_row_major_f32();
        let at = density.logits(&views, &rows[..500]).unwrap();
        for (a, b) in at.iter().zip(views.grid_log_density()) {
            assert!((a - b).abs() < 2e-3, "{a} against {b}");
        }
        // Against each turned image's own plain density at the turned rotation.
        let r = Rotation3::from_euler_angles(0.3, -1.1, 2.0);
        let mut dens = 0.0;
        for &deg in &angles {
            let a = f64::to_radians(deg);
            let turned_img = augment::rotate_image(&img, a);
            let lp = p.log_density_at(&turned_img, &[augment::camera_roll(a) * r], &grid).unwrap()[0];
            dens += f64::from(lp).exp() / angles.len() as f64;
        }
        let got = density.logits(&views, &[so3_grid::to_row_major_f32(&r)]).unwrap()[0];
        assert!((f64::from(got) - dens.ln()).abs() < 1e-3, "{got} against {}", dens.ln());
    }

    #[test]
    fn evaluation_scores_the_average_and_refuses_another_grid() {
        let p = predictor(InPlaneRotation::Uniform { max_deg: 60.0 });
        let grid = HopfGrid::new(2).unwrap();
        let views = TurnedViewsDensity::prepare(&p, &picture(), &[-20.0, 20.0], &grid).unwrap();
        let truth = AnnotationSet::new(vec![grid.rotation(11)]).unwrap();
        let m = GridEvaluator::new(grid.clone(), EvalOptions::default())
            .evaluate(&TurnedViewsDensity(p.model()), &views, &truth)
            .unwrap();
        assert!((m.log_likelihood - f64::from(views.grid_log_density()[11])).abs() < 2e-3);
        let e = GridEvaluator::new(HopfGrid::new(1).unwrap(), EvalOptions::default())
            .evaluate(&TurnedViewsDensity(p.model()), &views, &truth)
            .unwrap_err()
            .to_string();
        assert!(e.contains("level-2"), "{e}");
        assert!(TurnedViewsDensity::prepare(&p, &picture(), &[], &grid).is_err());
        assert!(TurnedViewsDensity::prepare(&p, &picture(), &[f64::NAN], &grid).is_err());
    }
}
