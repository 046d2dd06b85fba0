//! # hyperpose-metrics
//!
//! Evaluation of predicted densities on SO(3), independent of any deep-learning framework
//! and of any data set format: it works on a model's logits over an equivolumetric grid
//! ([`so3_grid::HopfGrid`]) and on annotated rotations. This is what `hyperpose eval` and
//! `hyperpose predict` compute; any other model can be scored the same way.
//!
//! * [`GridDensity`]: logits → normalised density, `log p = logit − logsumexp + ln N − ln π²`
//!   (volume of SO(3) = π²; uniform = −2.2894), probabilities, entropy, argmax.
//! * Log likelihood ([`likelihood`]): mean over all annotations, either exact (the model's
//!   logit at the annotation) or IPDF's nearest-grid lookup.
//! * Spread ([`spread()`]): `Σ pᵢ · min_k d(Rᵢ, A_k)` to within 1e-6° (cells of negligible
//!   total mass are skipped, [`spread_with_tolerance`]), with the exact nearest annotation
//!   and without an N × M brute force ([`AnnotationSet`] exploits Rz circles and the
//!   triangle inequality).
//! * Single estimates ([`estimate`]): gradient-ascent [`refine`]ment on any closure, errors
//!   as the minimum over annotations, Acc@15 / Acc@30 / median.
//! * Modes ([`modes`]): non-maximum suppression on the grid and a mode count.
//! * Sampling ([`sample`]): rotations drawn from a grid density (a cell by its mass, then a
//!   uniform point inside it), and the coarse-to-fine density that reaches levels 6 and 7 by
//!   scoring only the cells that hold the mass ([`coarse_to_fine`]).
//! * [`Report`]: per-class tables (serde JSON) and Markdown in the paper's layout.
//! * [`GridEvaluator`]: all of the above for any [`DensityModel`] (a trait with one
//!   method: logits at rotations), as `hyperpose eval` uses it.
//!
//! ```
//! use hyperpose_metrics::{
//!     evaluate_image, AnnotationLikelihood, AnnotationSet, GridDensity, ReportBuilder,
//! };
//! use so3_grid::{HopfGrid, SymmetryGroup};
//!
//! let grid = HopfGrid::new(1)?;
//! // A uniform prediction for a cube whose rendering rotation is the identity.
//! let density = GridDensity::from_logits(vec![0.0; grid.len()])?;
//! let annotations = AnnotationSet::new(SymmetryGroup::Octahedral.elements())?;
//! let estimate = grid.rotation(density.argmax());
//! let m = evaluate_image(
//!     &grid, &density, &annotations, AnnotationLikelihood::NearestGrid, &estimate,
//! )?;
//! assert!((m.log_likelihood - (-(std::f64::consts::PI.powi(2)).ln())).abs() < 1e-12);
//!
//! let mut report = ReportBuilder::new();
//! report.add("cube", m);
//! let report = report.finish()?;
//! assert_eq!(report.per_class["cube"].count, 1);
//! assert!(report.markdown().contains("| SYMSOL I | cube | avg. |"));
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

#![warn(missing_docs)]

pub mod annotations;
pub mod density;
pub mod driver;
pub mod error;
pub mod estimate;
pub mod image;
pub mod likelihood;
pub mod modes;
pub mod report;
pub mod sample;
pub mod spread;

pub use annotations::{error_deg, rotations_from_row_major, AnnotationSet, IndexKind};
pub use density::GridDensity;
pub use driver::{refine_estimate, DensityModel, EvalError, EvalOptions, GridEvaluator};
pub use error::MetricsError;
pub use estimate::{
    median, refine, refine_batched, refine_with_gradient, summarize_errors, ErrorSummary, RefineOptions, Refined,
};
pub use image::{evaluate_image, AnnotationLikelihood};
pub use likelihood::{log_likelihood_exact, log_likelihood_nearest, mean_log_likelihood, LikelihoodMode};
pub use modes::{estimate_mode_count, top_modes, Mode, ModeCountOptions};
pub use report::{ClassMetrics, ImageMetrics, Report, ReportBuilder};
pub use sample::{coarse_to_fine, sample_grid, Cell, CoarseToFine, SparseDensity, MAX_FINE_LEVEL};
pub use spread::{spread, spread_deg, spread_with_tolerance, RotationSource, SPREAD_TOLERANCE};
