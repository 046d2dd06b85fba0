//! What the subcommands share: loading a run, choosing a dataset from the flags, checking
//! and writing outputs (through `hyperpose-io`, which the library crates use too), progress.

use anyhow::{anyhow, bail, Context, Result};
use hyperpose_data::{DataSource, Shape};
use hyperpose_model::predict::Predictor;
use hyperpose_model::{BackboneKind, DataFormat, HeadConfig};
use so3_grid::MAX_LEVEL;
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

/// Loads a run folder onto the device named `device` (`cpu` or `cuda`) as a [`Predictor`],
/// whose messages say what is missing.
pub fn load_predictor(dir: &Path, device: &str) -> Result<Predictor> {
    let device = hyperpose_model::device::device_for(device)?;
    Predictor::load(dir, &device).with_context(|| format!("cannot load the checkpoint {}", dir.display()))
}

/// A head by name with the default sizes: `hyper` (HyperPosePDF, hidden width 256) or `ipdf`
/// (Implicit-PDF, 4 × 256).
pub fn head_by_name(name: &str) -> Result<HeadConfig> {
    Ok(match name {
        "hyper" => HeadConfig::Hyper { hidden: 256 },
        "ipdf" => HeadConfig::Ipdf { width: 256, layers: 4 },
        other => bail!("--head {other}: expected hyper or ipdf"),
    })
}

/// A ResNet by name: resnet18, resnet34, resnet50 or resnet101.
pub fn backbone_by_name(name: &str) -> Result<BackboneKind> {
    BackboneKind::parse(name)
        .ok_or_else(|| anyhow!("--backbone {name}: expected resnet18, resnet34, resnet50 or resnet101"))
}

/// Checks a grid level.
pub fn check_grid_level(level: u32) -> Result<()> {
    if level > MAX_LEVEL {
        bail!("grid level {level} is out of range: use --grid-level 0 to {MAX_LEVEL}");
    }
    Ok(())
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
