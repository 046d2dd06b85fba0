//! What the diagnostic examples that read `RUN_DIR DATA_DIR [test|train] [IMAGES_PER_SHAPE]`
//! share: their command line and the examples of one shape.

use hyperpose_data::{symsol, Example, Shape, Split};
use hyperpose_model::Model;
use std::error::Error;
use std::path::{Path, PathBuf};

/// `RUN_DIR DATA_DIR [test|train] [IMAGES_PER_SHAPE]`, read.
pub struct RunArgs {
    /// The trained run's model.
    pub model: Model,
    /// The SYMSOL folder.
    pub data: PathBuf,
    /// Which split of it (test unless given).
    pub split: Split,
    /// Images per shape.
    pub per_shape: usize,
}

/// Reads `RUN_DIR DATA_DIR [test|train] [IMAGES_PER_SHAPE]` for the example `name`, whose
/// usage line says the count defaults to `default_per_shape`, and loads the run.
pub fn run_args(name: &str, default_per_shape: usize) -> Result<RunArgs, Box<dyn Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 2 {
        return Err(
            format!("usage: {name} RUN_DIR DATA_DIR [test|train] [IMAGES_PER_SHAPE ({default_per_shape})]").into()
        );
    }
    let split: Split = args.get(2).map_or("test", String::as_str).parse()?;
    let per_shape: usize = match args.get(3) {
        Some(s) => s.parse().map_err(|e| format!("IMAGES_PER_SHAPE `{s}`: {e}"))?,
        None => default_per_shape,
    };
    let (model, _) = Model::load(Path::new(&args[0]))?;
    Ok(RunArgs { model, data: PathBuf::from(&args[1]), split, per_shape })
}

/// The first `per_shape` examples of `shape` in `split` of the SYMSOL folder `data`, decoded; an
/// error naming the shape, split and folder when it holds none.
pub fn shape_examples(
    data: &Path,
    split: Split,
    shape: Shape,
    per_shape: usize,
) -> Result<Vec<Example>, Box<dyn Error>> {
    let examples = symsol::examples(data, split, &[shape])?.take(per_shape).collect::<Result<Vec<_>, _>>()?;
    if examples.is_empty() {
        return Err(format!("no {} images in the {} split of {}", shape.name(), split.name(), data.display()).into());
    }
    Ok(examples)
}
