//! Inference from a trained run, as a library: [`Predictor`] loads a run folder and turns
//! images into log densities over SO(3), preprocessing each image exactly as training did,
//! and into what `hyperpose predict` reports of them ([`Predictor::predict`]: the refined
//! mode, separated modes, entropy, a mode count). `hyperpose eval`, `predict`, `plot`,
//! `demo` and `bench quality` all go through it, and so can your code.
//!
//! ```
//! use hyperpose_model::predict::{PredictOptions, Predictor};
//! use hyperpose_model::{HeadConfig, Model, ModelConfig, TrainConfig};
//! use so3_grid::HopfGrid;
//!
//! // A run folder (here an untrained model; normally `hyperpose train`'s --out).
//! let dir = tempfile::tempdir()?;
//! let cfg = TrainConfig {
//!     image_size: 32,
//!     model: ModelConfig { head: HeadConfig::Hyper { hidden: 8 }, ..ModelConfig::default() },
//!     ..TrainConfig::default()
//! };
//! Model::new(&cfg.model, &candle_core::Device::Cpu, cfg.seed)?.save_run(dir.path(), &cfg)?;
//!
//! let predictor = Predictor::load(dir.path(), &candle_core::Device::Cpu)?;
//! let photo = image::RgbImage::from_pixel(120, 80, image::Rgb([200, 30, 30]));
//! // Crop an object's box as training crops boxed datasets, then score the level-1 grid.
//! let crop = predictor.preprocess(&photo, Some([10.0, 10.0, 60.0, 50.0]));
//! assert_eq!(crop.dimensions(), (32, 32));
//! let grid = HopfGrid::new(1)?;
//! let log_p = predictor.log_density(&crop, &grid)?;
//! assert_eq!(log_p.len(), grid.len());
//! // The same density at chosen rotations: the grid's own points give the grid's values.
//! let at = predictor.log_density_at(&crop, &[grid.rotation(7)], &grid)?;
//! assert!((at[0] - log_p[7]).abs() < 1e-4);
//! // What `hyperpose predict` prints: the mode, the top separated modes, the entropy.
//! let p = predictor.predict(&crop, &grid, &PredictOptions { top_k: 3, ..PredictOptions::default() })?;
//! assert_eq!(p.top_modes.len(), 3);
//! assert!(p.entropy <= 2.2895); // at most the uniform density's ln π²
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::path::Path;
use std::sync::{Arc, Mutex};

use candle_core::{Device, Tensor};
use hyperpose_data::objects::fit_image;
use hyperpose_metrics::{
    coarse_to_fine, estimate_mode_count, refine_estimate, top_modes, CoarseToFine, DensityModel, EvalError,
    GridDensity, Mode, ModeCountOptions, RefineOptions, SparseDensity,
};
use nalgebra::Rotation3;
use so3_grid::HopfGrid;

use crate::density::PreparedImage;
use crate::error::{ModelError, Result};
use crate::{Model, TrainConfig};

/// The feature vector `[1, F]` of one image for `model`, resized to `size`×`size` as the
/// training loader resizes (triangle filter, RGB scaled to [0, 1]).
pub fn image_features(model: &Model, image: &image::RgbImage, size: usize) -> Result<Tensor> {
    if image.width() == 0 || image.height() == 0 {
        return Err(ModelError::Invalid(format!("image is empty ({}×{})", image.width(), image.height())));
    }
    let img = fit_image(image, None, size as u32);
    model.features(&image_tensor(model, &img)?)
}

/// One image as `model`'s input `[1, 3, H, W]` at its own size, its channels planar as the
/// training loader writes them.
pub fn image_tensor(model: &Model, image: &image::RgbImage) -> Result<Tensor> {
    let (w, h) = (image.width() as usize, image.height() as usize);
    let mut buf = vec![0f32; 3 * w * h];
    hyperpose_data::loader::write_planar(image, &mut buf);
    model.images_tensor(&buf, 1, h, w)
}

/// A grid level and its rotations as float32 rows.
type GridRows = (u32, Arc<Vec<[f32; 9]>>);

/// The candle model as a [`DensityModel`] of the metrics crate, whose input is one prepared
/// image (its features and generated MLP, [`Predictor::prepare`]): what evaluation scores.
pub struct ModelDensity<'a>(pub &'a Model);

impl DensityModel for ModelDensity<'_> {
    type Input = PreparedImage;
    type Error = ModelError;

    fn logits(&self, image: &PreparedImage, rotations: &[[f32; 9]]) -> Result<Vec<f32>> {
        self.0.prepared_logits_at(image, rotations)
    }

    fn grid_logits(&self, image: &PreparedImage, grid: &HopfGrid, rotations: &[[f32; 9]]) -> Result<Vec<f32>> {
        self.0.prepared_logits_on_grid(image, grid, rotations)
    }
}

/// A metrics error as the model crate's.
fn eval_error(e: EvalError<ModelError>) -> ModelError {
    match e {
        EvalError::Model(e) => e,
        EvalError::Metrics(e) => ModelError::Invalid(e.to_string()),
    }
}

/// What [`Predictor::predict`] reports of one image beyond its density.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PredictOptions {
    /// Separated modes to list.
    pub top_k: usize,
    /// Modes closer than this many degrees are one mode (listing and counting).
    pub min_separation_deg: f64,
    /// Refine the grid argmax by gradient ascent on the logit (IPDF: 100 steps of 1e-4).
    pub refine: Option<RefineOptions>,
}

impl Default for PredictOptions {
    /// `hyperpose predict`'s defaults: 5 modes 30° apart, no refinement.
    fn default() -> Self {
        PredictOptions { top_k: 5, min_separation_deg: 30.0, refine: None }
    }
}

/// The distribution of one image and what it says ([`Predictor::predict`]).
#[derive(Debug, Clone)]
pub struct Prediction {
    /// The logits over the grid, in grid index order (log densities up to a constant).
    pub density: GridDensity,
    /// The single estimate: the grid argmax, refined when asked.
    pub mode: Rotation3<f64>,
    /// Log density (volume π²) at [`Prediction::mode`].
    pub mode_log_density: f64,
    /// The most probable grid cells, pairwise more than the separation apart.
    pub top_modes: Vec<Mode>,
    /// Differential entropy in nats (uniform: ln π² ≈ 2.29).
    pub entropy: f64,
    /// Separated modes within 10 % of the highest density ([`estimate_mode_count`]).
    pub num_modes: usize,
    /// The count hit its cap: a continuous symmetry or a flat density.
    pub num_modes_capped: bool,
}

/// What [`Predictor::predict_coarse_to_fine`] says of one image: [`Prediction`]'s fields over
/// the coarse-to-fine density.
#[derive(Debug, Clone)]
pub struct SparsePrediction {
    /// The cells coarse to fine ended with.
    pub density: SparseDensity,
    /// The single estimate: the densest cell's centre, refined when asked.
    pub mode: Rotation3<f64>,
    /// Log density (volume π²) at [`SparsePrediction::mode`].
    pub mode_log_density: f64,
    /// The densest cells, pairwise more than the separation apart.
    pub top_modes: Vec<Mode>,
    /// Differential entropy in nats of the piecewise-constant density.
    pub entropy: f64,
    /// Separated modes within 10 % of the highest density.
    pub num_modes: usize,
    /// The count hit its cap: a continuous symmetry or a flat density.
    pub num_modes_capped: bool,
}

/// Refuses a separation of modes that is negative or not a number.
fn check_separation(opts: &PredictOptions) -> Result<()> {
    if opts.min_separation_deg.is_finite() && opts.min_separation_deg >= 0.0 {
        return Ok(());
    }
    Err(ModelError::Invalid(format!(
        "the separation of modes must be a non-negative number of degrees, got {}",
        opts.min_separation_deg
    )))
}

/// A trained model with the configuration it was trained with.
pub struct Predictor {
    model: Model,
    config: TrainConfig,
    /// The float32 rotations of the last grid scored (85 MB at level 5), kept for the next
    /// image instead of being rebuilt per call.
    grid_rows: Mutex<Option<GridRows>>,
}

impl Predictor {
    /// Loads the run folder `run_dir` (`state.json` and `weights.safetensors`, as `hyperpose
    /// train` writes them) onto `device`, with messages that say what is missing.
    pub fn load(run_dir: &Path, device: &Device) -> Result<Predictor> {
        if !run_dir.is_dir() {
            return Err(ModelError::NotFound {
                path: run_dir.to_path_buf(),
                message: format!(
                    "{} (pass the --out folder of `hyperpose train`)",
                    if run_dir.exists() { "is not a folder" } else { "does not exist" }
                ),
            });
        }
        for file in [crate::checkpoint::STATE_FILE, crate::checkpoint::WEIGHTS_FILE] {
            if !run_dir.join(file).is_file() {
                return Err(ModelError::NotFound {
                    path: run_dir.to_path_buf(),
                    message: format!("the run folder has no {file}: is it a finished `hyperpose train` run?"),
                });
            }
        }
        let (model, config) = Model::load_on(run_dir, device)?;
        Ok(Predictor::new(model, config))
    }

    /// A predictor over a model already in memory.
    pub fn new(model: Model, config: TrainConfig) -> Predictor {
        Predictor { model, config, grid_rows: Mutex::new(None) }
    }

    /// The model.
    pub fn model(&self) -> &Model {
        &self.model
    }

    /// The run's configuration.
    pub fn config(&self) -> &TrainConfig {
        &self.config
    }

    /// The model's input side in pixels.
    pub fn image_size(&self) -> usize {
        self.config.image_size
    }

    /// `image` as the model sees it: with an object box (`[x0, y0, x1, y1]` in pixel edges) the
    /// box enlarged by 1.1667, cropped and resized, as training crops Pascal3D+, folder and BOP
    /// objects; without one the whole image resized (triangle filter), as training resizes
    /// SYMSOL.
    pub fn preprocess(&self, image: &image::RgbImage, bbox: Option<[f64; 4]>) -> image::RgbImage {
        fit_image(image, bbox, self.image_size() as u32)
    }

    /// The feature vector `[1, F]` of one image (resized as [`Predictor::preprocess`] without a
    /// box).
    pub fn features(&self, image: &image::RgbImage) -> Result<Tensor> {
        image_features(&self.model, image, self.image_size())
    }

    /// The model and the configuration, taken apart.
    pub fn into_parts(self) -> (Model, TrainConfig) {
        (self.model, self.config)
    }

    /// One image's features and generated MLP, for many queries of the same image.
    pub fn prepare(&self, image: &image::RgbImage) -> Result<PreparedImage> {
        self.model.prepare(&self.features(image)?)
    }

    /// Log densities of one image on every rotation of `grid`, in grid index order:
    /// `log p = logit − logsumexp(grid) + ln N − ln π²`.
    pub fn log_density(&self, image: &image::RgbImage, grid: &HopfGrid) -> Result<Vec<f32>> {
        Ok(self.density(image, grid)?.log_densities_f32())
    }

    /// Log densities of one image at any rotations, normalised over `grid` (so that at grid
    /// points they equal [`Predictor::log_density`]'s).
    pub fn log_density_at(
        &self,
        image: &image::RgbImage,
        rotations: &[Rotation3<f64>],
        grid: &HopfGrid,
    ) -> Result<Vec<f32>> {
        let (prepared, density) = self.on_grid(image, grid)?;
        let queries: Vec<[f32; 9]> = rotations.iter().map(so3_grid::to_row_major_f32).collect();
        let at = self.model.prepared_logits_at(&prepared, &queries)?;
        Ok(at.into_iter().map(|v| density.log_density_of_logit(f64::from(v)) as f32).collect())
    }

    /// The density of one image over `grid` (its logits, with the normaliser and entropy of
    /// the metrics crate).
    pub fn density(&self, image: &image::RgbImage, grid: &HopfGrid) -> Result<GridDensity> {
        Ok(self.on_grid(image, grid)?.1)
    }

    /// The `k` most probable cells of `grid` pairwise more than `min_separation_deg` apart
    /// (greedy non-maximum suppression, [`top_modes`]).
    pub fn modes(
        &self,
        image: &image::RgbImage,
        grid: &HopfGrid,
        k: usize,
        min_separation_deg: f64,
    ) -> Result<Vec<Mode>> {
        let density = self.density(image, grid)?;
        top_modes(grid, &density, k, min_separation_deg.to_radians(), f64::INFINITY)
            .map_err(|e| ModelError::Invalid(e.to_string()))
    }

    /// Everything `hyperpose predict` says of one image on `grid`: the density, the refined
    /// mode and its log density, the top separated modes, the entropy and a mode count.
    pub fn predict(&self, image: &image::RgbImage, grid: &HopfGrid, opts: &PredictOptions) -> Result<Prediction> {
        check_separation(opts)?;
        let (prepared, density) = self.on_grid(image, grid)?;
        self.prediction_from(&prepared, grid, density, opts)
    }

    /// What [`Predictor::predict`] reports, from an image already prepared and its density on
    /// `grid` (for callers that make those themselves, such as a server that batches the
    /// backbone's forward pass).
    pub fn prediction_from(
        &self,
        prepared: &PreparedImage,
        grid: &HopfGrid,
        density: GridDensity,
        opts: &PredictOptions,
    ) -> Result<Prediction> {
        prediction_with(&ModelDensity(&self.model), prepared, grid, density, opts)
    }

    /// `n` rotations drawn from the density of one image on `grid`, reproducibly from `seed`: a
    /// cell by its probability, then a uniform rotation inside the cell
    /// ([`hyperpose_metrics::sample_grid`]), so that samples are continuous, not grid points.
    pub fn sample(&self, image: &image::RgbImage, grid: &HopfGrid, n: usize, seed: u64) -> Result<Vec<Rotation3<f64>>> {
        use rand::SeedableRng;
        let density = self.density(image, grid)?;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        hyperpose_metrics::sample_grid(grid, &density, n, &mut rng).map_err(|e| ModelError::Invalid(e.to_string()))
    }

    /// The density of one image from a coarse level down to a fine one (up to 7), scoring only
    /// the children of the most probable cells of each level ([`hyperpose_metrics::coarse_to_fine`]):
    /// modes and samples at resolutions the full grid cannot reach, at a fraction of its cost.
    pub fn coarse_to_fine(&self, image: &image::RgbImage, opts: &CoarseToFine) -> Result<SparseDensity> {
        let prepared = self.prepare(image)?;
        coarse_to_fine(&ModelDensity(&self.model), &prepared, opts).map_err(eval_error)
    }

    /// [`Predictor::predict`] on the coarse-to-fine density instead of a full grid: the mode
    /// (refined when asked), the top separated modes, the entropy and a mode count, from
    /// `c2f.level`'s cells where they were expanded.
    pub fn predict_coarse_to_fine(
        &self,
        image: &image::RgbImage,
        c2f: &CoarseToFine,
        opts: &PredictOptions,
    ) -> Result<SparsePrediction> {
        check_separation(opts)?;
        let prepared = self.prepare(image)?;
        let model = ModelDensity(&self.model);
        let density = coarse_to_fine(&model, &prepared, c2f).map_err(eval_error)?;
        let invalid = |e: hyperpose_metrics::MetricsError| ModelError::Invalid(e.to_string());
        let separation = opts.min_separation_deg.to_radians();
        let top = density.top_modes(opts.top_k.max(1), separation).map_err(invalid)?;
        let start = top[0].rotation;
        let mode = match &opts.refine {
            None => start,
            Some(r) => refine_estimate(&model, &prepared, &start, r).map_err(eval_error)?,
        };
        let mode_logit = model.logits(&prepared, &[so3_grid::to_row_major_f32(&mode)])?[0];
        // The mode count of `estimate_mode_count`: separated modes within 10 % of the highest.
        let count = ModeCountOptions { min_separation: separation, ..ModeCountOptions::default() };
        let all = density.top_modes(count.max_modes, separation).map_err(invalid)?;
        let floor = all[0].log_density + count.relative_threshold.ln();
        let num_modes = all.iter().filter(|m| m.log_density >= floor).count();
        Ok(SparsePrediction {
            mode,
            mode_log_density: density.log_density_of_logit(f64::from(mode_logit)),
            top_modes: top.into_iter().take(opts.top_k).collect(),
            entropy: density.entropy(),
            num_modes,
            num_modes_capped: num_modes >= count.max_modes,
            density,
        })
    }

    /// `grid`'s rotations as float32 rows, built once per grid level.
    pub(crate) fn grid_rows(&self, grid: &HopfGrid) -> Arc<Vec<[f32; 9]>> {
        let mut slot = self.grid_rows.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        match &*slot {
            Some((level, rows)) if *level == grid.level() => Arc::clone(rows),
            _ => {
                let rows = Arc::new(grid.rotations_row_major_f32());
                *slot = Some((grid.level(), Arc::clone(&rows)));
                rows
            }
        }
    }

    /// The prepared image and its density on `grid` (whose normaliser turns any logit of the
    /// image into a log density).
    fn on_grid(&self, image: &image::RgbImage, grid: &HopfGrid) -> Result<(PreparedImage, GridDensity)> {
        let prepared = self.prepare(image)?;
        let logits = self.model.prepared_logits_on_grid(&prepared, grid, &self.grid_rows(grid))?;
        let density = GridDensity::from_logits(logits).map_err(|e| ModelError::Invalid(e.to_string()))?;
        Ok((prepared, density))
    }
}

/// What [`Predictor::predict`] reports of `density` (on `grid`), the density of `input`
/// under `model`, which also gives the refinement's and the mode's logits.
pub(crate) fn prediction_with<M: DensityModel<Error = ModelError>>(
    model: &M,
    input: &M::Input,
    grid: &HopfGrid,
    density: GridDensity,
    opts: &PredictOptions,
) -> Result<Prediction> {
    check_separation(opts)?;
    let start = grid.rotation(density.argmax());
    let mode = match &opts.refine {
        None => start,
        Some(r) => refine_estimate(model, input, &start, r).map_err(eval_error)?,
    };
    let mode_logit = model.logits(input, &[so3_grid::to_row_major_f32(&mode)])?[0];
    let separation = opts.min_separation_deg.to_radians();
    let invalid = |e: hyperpose_metrics::MetricsError| ModelError::Invalid(e.to_string());
    let top = top_modes(grid, &density, opts.top_k, separation, f64::INFINITY).map_err(invalid)?;
    let count = ModeCountOptions { min_separation: separation, ..ModeCountOptions::default() };
    let num_modes = estimate_mode_count(grid, &density, &count).map_err(invalid)?;
    Ok(Prediction {
        mode,
        mode_log_density: density.log_density_of_logit(f64::from(mode_logit)),
        top_modes: top,
        entropy: density.entropy(),
        num_modes,
        num_modes_capped: num_modes >= count.max_modes,
        density,
    })
}
