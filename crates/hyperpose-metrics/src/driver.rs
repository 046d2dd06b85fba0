//! Evaluating any density model on a grid, framework-free.
//!
//! A model only has to give logits (unnormalised log densities) of one prepared input at a
//! list of row-major rotations ([`DensityModel`]). [`GridEvaluator`] keeps the grid's
//! rotations once (N×9 float32, 85 MB at level 5), and per image computes the grid
//! density, the single estimate (argmax, optionally refined by gradient ascent on the
//! logit), the log likelihood (exact or nearest-grid), the spread and the error. Feeding the
//! results to a [`crate::ReportBuilder`] gives the per-class tables. `hyperpose eval`
//! implements [`DensityModel`] for the candle model.

use crate::annotations::AnnotationSet;
use crate::density::GridDensity;
use crate::error::MetricsError;
use crate::estimate::{refine_batched, RefineOptions};
use crate::image::{evaluate_image, AnnotationLikelihood};
use crate::likelihood::LikelihoodMode;
use crate::report::ImageMetrics;
use nalgebra::Rotation3;
use so3_grid::{to_row_major_f32, HopfGrid};
use std::fmt;

/// A model of `log p(R | input)` up to a constant.
pub trait DensityModel {
    /// What the model needs per image (an image tensor, a feature vector, …).
    type Input;
    /// The model's error type.
    type Error: std::error::Error + Send + Sync + 'static;

    /// Logits of `input` at each row-major rotation, in order.
    fn logits(&self, input: &Self::Input, rotations: &[[f32; 9]]) -> Result<Vec<f32>, Self::Error>;

    /// Logits of `input` over the whole of `grid`, whose rotations (row-major, in index order)
    /// are `rotations`. The default is [`DensityModel::logits`]; models with a faster path for
    /// the grid's structure override it.
    fn grid_logits(
        &self,
        input: &Self::Input,
        grid: &HopfGrid,
        rotations: &[[f32; 9]],
    ) -> Result<Vec<f32>, Self::Error> {
        let _ = grid;
        self.logits(input, rotations)
    }
}

/// Either the model failed or a metric could not be computed.
#[derive(Debug)]
pub enum EvalError<E> {
    /// The model's own error.
    Model(E),
    /// Bad metric input (for instance a logit vector of the wrong length or with NaN).
    Metrics(MetricsError),
}

impl<E: fmt::Display> fmt::Display for EvalError<E> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            EvalError::Model(e) => write!(f, "model: {e}"),
            EvalError::Metrics(e) => write!(f, "metrics: {e}"),
        }
    }
}

impl<E: std::error::Error + 'static> std::error::Error for EvalError<E> {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            EvalError::Model(e) => Some(e),
            EvalError::Metrics(e) => Some(e),
        }
    }
}

impl<E> From<MetricsError> for EvalError<E> {
    fn from(e: MetricsError) -> Self {
        EvalError::Metrics(e)
    }
}

/// How [`GridEvaluator`] scores an image.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct EvalOptions {
    /// Exact density at the annotations or IPDF's nearest-grid lookup.
    pub likelihood: LikelihoodMode,
    /// Refine the grid argmax by gradient ascent on the logit (`None`: the argmax itself).
    pub refine: Option<RefineOptions>,
}

/// The per-image part of an evaluation, with the grid's rotations cached.
#[derive(Debug, Clone)]
pub struct GridEvaluator {
    grid: HopfGrid,
    rows: Vec<[f32; 9]>,
    options: EvalOptions,
}

impl GridEvaluator {
    /// Caches the rotations of `grid` (N×9 float32).
    pub fn new(grid: HopfGrid, options: EvalOptions) -> GridEvaluator {
        let rows = grid.rotations_row_major_f32();
        GridEvaluator { grid, rows, options }
    }

    /// The grid.
    pub fn grid(&self) -> &HopfGrid {
        &self.grid
    }

    /// The options.
    pub fn options(&self) -> &EvalOptions {
        &self.options
    }

    /// The grid's rotations as row-major float32, in grid index order.
    pub fn rows(&self) -> &[[f32; 9]] {
        &self.rows
    }

    /// The density of `input` over the grid.
    pub fn density<M: DensityModel>(&self, model: &M, input: &M::Input) -> Result<GridDensity, EvalError<M::Error>> {
        let logits = model.grid_logits(input, &self.grid, &self.rows).map_err(EvalError::Model)?;
        if logits.len() != self.rows.len() {
            return Err(MetricsError::LengthMismatch {
                what: "model logits vs grid",
                expected: self.rows.len(),
                got: logits.len(),
            }
            .into());
        }
        Ok(GridDensity::from_logits(logits)?)
    }

    /// The single estimate: the grid argmax, refined if the options say so.
    pub fn estimate<M: DensityModel>(
        &self,
        model: &M,
        input: &M::Input,
        density: &GridDensity,
    ) -> Result<Rotation3<f64>, EvalError<M::Error>> {
        let start = self.grid.rotation(density.argmax());
        match self.options.refine {
            None => Ok(start),
            Some(opts) => refine_estimate(model, input, &start, &opts),
        }
    }

    /// All metrics of one image with annotated equivalent rotations `annotations`.
    pub fn evaluate<M: DensityModel>(
        &self,
        model: &M,
        input: &M::Input,
        annotations: &AnnotationSet,
    ) -> Result<ImageMetrics, EvalError<M::Error>> {
        Ok(self.evaluate_with_density(model, input, annotations)?.0)
    }

    /// [`GridEvaluator::evaluate`], also returning the grid density it computed (for plots,
    /// without a second grid pass).
    pub fn evaluate_with_density<M: DensityModel>(
        &self,
        model: &M,
        input: &M::Input,
        annotations: &AnnotationSet,
    ) -> Result<(ImageMetrics, GridDensity), EvalError<M::Error>> {
        let density = self.density(model, input)?;
        let estimate = self.estimate(model, input, &density)?;
        let metrics = match self.options.likelihood {
            LikelihoodMode::Exact => {
                let rows: Vec<[f32; 9]> = annotations.rotations().iter().map(to_row_major_f32).collect();
                let logits: Vec<f64> =
                    model.logits(input, &rows).map_err(EvalError::Model)?.into_iter().map(f64::from).collect();
                evaluate_image(&self.grid, &density, annotations, AnnotationLikelihood::Exact(&logits), &estimate)?
            }
            LikelihoodMode::NearestGrid => {
                evaluate_image(&self.grid, &density, annotations, AnnotationLikelihood::NearestGrid, &estimate)?
            }
        };
        Ok((metrics, density))
    }
}

/// `start` (a grid argmax) refined by gradient ascent on `model`'s logit of `input`
/// ([`refine_batched`]): the single estimate of [`GridEvaluator::estimate`], for callers that
/// keep the grid's rotations themselves.
pub fn refine_estimate<M: DensityModel>(
    model: &M,
    input: &M::Input,
    start: &Rotation3<f64>,
    opts: &RefineOptions,
) -> Result<Rotation3<f64>, EvalError<M::Error>> {
    // The closure cannot return errors: remember the first and stop the ascent with NaN.
    let failure = std::cell::RefCell::new(None);
    let f = |rs: &[Rotation3<f64>]| -> Vec<f64> {
        let rows: Vec<[f32; 9]> = rs.iter().map(to_row_major_f32).collect();
        match model.logits(input, &rows) {
            Ok(v) if v.len() == rows.len() => v.into_iter().map(f64::from).collect(),
            Ok(v) => {
                failure.borrow_mut().get_or_insert(EvalError::Metrics(MetricsError::LengthMismatch {
                    what: "model logits for the refinement rotations",
                    expected: rows.len(),
                    got: v.len(),
                }));
                Vec::new()
            }
            Err(e) => {
                failure.borrow_mut().get_or_insert(EvalError::Model(e));
                Vec::new()
            }
        }
    };
    let refined = refine_batched(start, f, opts);
    if let Some(e) = failure.into_inner() {
        return Err(e);
    }
    Ok(refined?.rotation)
}
