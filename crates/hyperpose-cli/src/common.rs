//! What the subcommands share: loading a run, choosing a dataset from the flags, checking
//! and writing outputs (through `hyperpose-io`, which the library crates use too), progress.

use anyhow::{anyhow, bail, Context, Result};
use candle_core::Tensor;
use hyperpose_data::{DataSource, Shape};
use hyperpose_metrics::DensityModel;
use hyperpose_model::density::PreparedImage;
use hyperpose_model::predict::Predictor;
use hyperpose_model::{DataFormat, Model, ModelError, TrainConfig};
use so3_grid::{HopfGrid, MAX_LEVEL};
use std::path::Path;

/// A comma-separated object list (`--objects mug,bowl` or `--objects 1,5`), empty parts dropped.
pub fn parse_objects(spec: &str) -> Result<Vec<String>> {
    let list: Vec<String> = spec.split(',').map(str::trim).filter(|p| !p.is_empty()).map(String::from).collect();
    if list.is_empty() {
        bail!("--objects '{spec}' names no object");
    }
    Ok(list)
}

/// The data format of `--data PATH`: `--data-format` when given, else folder when the path
/// holds annotations.jsonl, else `fallback` (the run's own format).
pub fn data_format(flag: Option<&str>, path: &Path, fallback: DataFormat) -> Result<DataFormat> {
    match flag {
        Some(f) => {
            DataFormat::from_name(f).with_context(|| format!("--data-format {f}: expected {}", DataFormat::NAMES))
        }
        None if hyperpose_data::folder::is_folder_dataset(path) => Ok(DataFormat::Folder),
        None => Ok(fallback),
    }
}

/// What to read from a dataset: everything but the path and format.
pub struct Selection<'a> {
    /// `train`, `test`, or a BOP split folder's name.
    pub split: &'a str,
    /// SYMSOL shapes.
    pub shapes: Vec<Shape>,
    /// Pascal3D+ classes.
    pub classes: Vec<String>,
    /// Folder object names or BOP object ids.
    pub objects: Vec<String>,
    /// BOP's visibility threshold.
    pub min_visib_fract: f64,
}

/// The [`DataSource`] of a dataset path in a format, for evaluation and listing.
pub fn data_source(path: &Path, format: DataFormat, sel: &Selection) -> Result<DataSource> {
    let split = || -> Result<hyperpose_data::Split> {
        sel.split.parse().map_err(|_| anyhow!("--split {}: expected train or test", sel.split))
    };
    if !path.exists() {
        bail!("the dataset {} does not exist", path.display());
    }
    Ok(match format {
        DataFormat::Symsol => DataSource::Symsol { path: path.into(), split: split()?, shapes: sel.shapes.clone() },
        DataFormat::Pascal3d => DataSource::Pascal3d {
            path: path.into(),
            split: split()?,
            classes: sel.classes.clone(),
            synthetic: None,
            real_fraction: 1.0,
        },
        DataFormat::Folder => DataSource::Folder { path: path.into(), split: split()?, objects: sel.objects.clone() },
        DataFormat::Bop => DataSource::Bop {
            path: path.into(),
            split: sel.split.to_string(),
            objects: sel
                .objects
                .iter()
                .map(|o| {
                    o.parse::<u32>().with_context(|| format!("--objects: BOP objects are ids such as 5, got '{o}'"))
                })
                .collect::<Result<_>>()?,
            min_visib_fract: sel.min_visib_fract,
        },
    })
}

/// The candle model as a [`DensityModel`] whose input is one prepared image (its feature
/// vector and generated MLP, see [`CandleDensity::prepare`]).
pub struct CandleDensity<'a>(pub &'a Model);

impl CandleDensity<'_> {
    /// Prepares one image's features `[1, F]` for the many queries of an evaluation (the
    /// hypernetwork's MLP is generated once, not per call).
    pub fn prepare(&self, features: &Tensor) -> Result<PreparedImage> {
        Ok(self.0.prepare(features)?)
    }
}

impl DensityModel for CandleDensity<'_> {
    type Input = PreparedImage;
    type Error = ModelError;

    fn logits(&self, image: &PreparedImage, rotations: &[[f32; 9]]) -> Result<Vec<f32>, ModelError> {
        self.0.prepared_logits_at(image, rotations)
    }

    fn grid_logits(
        &self,
        image: &PreparedImage,
        grid: &HopfGrid,
        rotations: &[[f32; 9]],
    ) -> Result<Vec<f32>, ModelError> {
        self.0.prepared_logits_on_grid(image, grid, rotations)
    }
}

/// Loads a run folder onto the CPU ([`hyperpose_model::predict::Predictor::load`], whose
/// messages say what is missing).
pub fn load_checkpoint(dir: &Path) -> Result<(Model, TrainConfig)> {
    load_checkpoint_on(dir, "cpu")
}

/// [`load_checkpoint`] onto the device named `device` (`cpu` or `cuda`).
pub fn load_checkpoint_on(dir: &Path, device: &str) -> Result<(Model, TrainConfig)> {
    let device = hyperpose_model::train::device_for(device)?;
    let p = Predictor::load(dir, &device).with_context(|| format!("cannot load the checkpoint {}", dir.display()))?;
    Ok(p.into_parts())
}

/// Checks a grid level.
pub fn check_grid_level(level: u32) -> Result<()> {
    if level > MAX_LEVEL {
        bail!("grid level {level} is out of range: use --grid-level 0 to {MAX_LEVEL}");
    }
    Ok(())
}

/// The feature vector of one image, resized as the training loader does
/// ([`hyperpose_model::predict::image_features`]).
pub fn image_features(model: &Model, image: &image::RgbImage, size: usize) -> Result<Tensor> {
    Ok(hyperpose_model::predict::image_features(model, image, size)?)
}

/// Writes `bytes` to `path` through a sibling temporary file (fsynced, then renamed).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    hyperpose_io::write_atomic(path, bytes).with_context(|| format!("cannot write {}", path.display()))
}

/// Fails early (before a long evaluation) if `path` cannot be written
/// ([`hyperpose_io::check_output_path`]).
pub fn check_output_path(path: &Path) -> Result<()> {
    hyperpose_io::check_output_path(path).map_err(anyhow::Error::msg)
}

/// A bar with ETA when the count of images is known, a counter with rate otherwise; hidden
/// when quiet ([`hyperpose_io::progress_bar`]).
pub fn progress_bar(total: Option<usize>, quiet: bool) -> indicatif::ProgressBar {
    hyperpose_io::progress_bar(total, "images", quiet)
}
