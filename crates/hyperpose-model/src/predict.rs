//! Inference from a trained run, as a library: [`Predictor`] loads a run folder and turns
//! images into log densities over SO(3), preprocessing each image exactly as training did.
//! `hyperpose eval`, `predict`, `plot` and `demo` all go through it, and so can your code.
//!
//! ```
//! use hyperpose_model::predict::Predictor;
//! use hyperpose_model::train::Trainer;
//! use hyperpose_model::{HeadConfig, ModelConfig, TrainConfig};
//! use so3_grid::HopfGrid;
//!
//! // A run folder (here an untrained model; normally `hyperpose train`'s --out).
//! let dir = tempfile::tempdir()?;
//! let cfg = TrainConfig {
//!     image_size: 32,
//!     model: ModelConfig { head: HeadConfig::Hyper { hidden: 8 }, ..ModelConfig::default() },
//!     ..TrainConfig::default()
//! };
//! Trainer::new(cfg)?.checkpoint(dir.path())?;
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
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::path::Path;
use std::sync::{Arc, Mutex};

use candle_core::{Device, Tensor};
use hyperpose_data::objects::fit_image;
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
    let mut buf = vec![0f32; 3 * size * size];
    hyperpose_data::loader::write_planar(&img, &mut buf);
    let t = model.images_tensor(&buf, 1, size, size)?;
    model.features(&t)
}

/// ln π², the log volume of SO(3).
const LN_PI2: f64 = 2.0 * 1.144_729_885_849_400_2;

/// A grid level and its rotations as float32 rows.
type GridRows = (u32, Arc<Vec<[f32; 9]>>);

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
            return Err(ModelError::Invalid(format!(
                "checkpoint {} is not a folder (pass the run folder of `hyperpose train`)",
                run_dir.display()
            )));
        }
        for file in [crate::checkpoint::STATE_FILE, crate::checkpoint::WEIGHTS_FILE] {
            if !run_dir.join(file).is_file() {
                return Err(ModelError::Invalid(format!(
                    "checkpoint folder {} has no {file}: is it a finished `hyperpose train` run?",
                    run_dir.display()
                )));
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
        let (_, mut l, shift) = self.on_grid(image, grid)?;
        l.iter_mut().for_each(|v| *v = (f64::from(*v) + shift) as f32);
        Ok(l)
    }

    /// Log densities of one image at any rotations, normalised over `grid` (so that at grid
    /// points they equal [`Predictor::log_density`]'s).
    pub fn log_density_at(
        &self,
        image: &image::RgbImage,
        rotations: &[Rotation3<f64>],
        grid: &HopfGrid,
    ) -> Result<Vec<f32>> {
        let (prepared, _, shift) = self.on_grid(image, grid)?;
        let queries: Vec<[f32; 9]> = rotations.iter().map(so3_grid::to_row_major_f32).collect();
        let at = self.model.prepared_logits_at(&prepared, &queries)?;
        Ok(at.into_iter().map(|v| (f64::from(v) + shift) as f32).collect())
    }

    /// `grid`'s rotations as float32 rows, built once per grid level.
    fn grid_rows(&self, grid: &HopfGrid) -> Arc<Vec<[f32; 9]>> {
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

    /// The prepared image, its logits on `grid` and the shift `ln N − ln π² − logsumexp` that
    /// turns a logit into a log density.
    fn on_grid(&self, image: &image::RgbImage, grid: &HopfGrid) -> Result<(PreparedImage, Vec<f32>, f64)> {
        let prepared = self.prepare(image)?;
        let l = self.model.prepared_logits_on_grid(&prepared, grid, &self.grid_rows(grid))?;
        let shift = (l.len() as f64).ln() - LN_PI2 - crate::density::logsumexp(&l);
        Ok((prepared, l, shift))
    }
}
