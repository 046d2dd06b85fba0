//! Datasets for HyperPose, yielded as plain arrays (no tensors).
//!
//! - [`symsol`]: SYMSOL (`symmetric_solids`) from a TFDS-prepared folder (TFRecord shards with
//!   both CRCs verified, `tf.train.Example` decoded by [`example`]) or from the raw
//!   `symsol_dataset.zip` layout (zip or extracted folder, rotations from [`npy`]); and a writer
//!   of the TFDS layout for synthetic renders.
//! - [`pascal3d`]: Pascal3D+ 1.1 annotations (MATLAB `.mat`), the common train/test split,
//!   box crops, and RenderForCNN synthetic images.
//! - [`folder`]: the plain folder format for your own objects (`annotations.jsonl`, optional
//!   `objects.json` with symmetries), and its writer for synthetic renders.
//! - [`bop`]: the BOP benchmark format (T-LESS, LM-O, YCB-V, …): scenes, `visib_fract`
//!   filtering, `models_info.json` symmetries.
//! - [`objects`]: what the boxed formats share: the annotated instance, the box crop, symmetry
//!   specifications, paths that must stay inside the dataset.
//! - [`render`]: the synthetic SYMSOL renderer.
//! - [`augment`]: in-plane rotation of training images, their labels turned with them.
//! - [`loader`]: seeded, shuffled, resumable batching on worker threads into [`Batch`]es, for
//!   every [`DataSource`], and [`open_samples`], one evaluation pass over any of them.
//!
//! Every reader streams (a split is never held in memory) and every bad input — a corrupt or
//! truncated record, a missing split, an image that does not decode, a matrix that is not a
//! rotation — is a [`DataError`] naming the file and record.
//!
//! ```
//! use hyperpose_data::example::{Feature, TfExample};
//! use hyperpose_data::tfrecord::{frame, RecordReader};
//! use std::path::Path;
//!
//! // A tf.train.Example, framed as one TFRecord, read back with both CRCs checked.
//! let ex = TfExample::default().with("label_shape", Feature::Int64(vec![1]));
//! let shard = frame(&ex.encode());
//! let mut records = RecordReader::new(&shard[..], Path::new("in-memory"));
//! let back = TfExample::decode(&records.next().unwrap().unwrap()).unwrap();
//! assert_eq!(back.int64s("label_shape").unwrap(), &[1]);
//! assert!(records.next().is_none());
//! assert_eq!(hyperpose_data::symsol::parse_shapes("symsol2").unwrap().len(), 3);
//! ```

pub mod augment;
pub mod bop;
pub mod error;
pub mod example;
pub mod folder;
pub mod image_file;
pub mod loader;
pub mod npy;
pub mod objects;
pub mod pascal3d;
pub mod render;
pub mod symsol;
pub mod tfrecord;

pub use error::{DataError, Location};
pub use loader::{open_examples, open_samples, DataSource, Loader, LoaderConfig, Sample};

use nalgebra::Rotation3;

/// The eight SYMSOL solids, with their TFDS `label_shape` values.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Shape {
    /// Tetrahedron, label 0 (12 symmetries).
    Tet = 0,
    /// Cube, label 1 (24 symmetries).
    Cube = 1,
    /// Icosahedron, label 2 (60 symmetries).
    Icosa = 2,
    /// Cone, label 3 (continuous symmetry about z).
    Cone = 3,
    /// Cylinder, label 4 (continuous about z, plus the flip).
    Cyl = 4,
    /// Tetrahedron with one red face, label 5.
    TetX = 5,
    /// Cylinder with an off-centre dot, label 6.
    CylO = 6,
    /// Sphere with an X capped by a dot, label 7.
    SphereX = 7,
}

impl Shape {
    /// All shapes in label order.
    pub const ALL: [Shape; 8] =
        [Shape::Tet, Shape::Cube, Shape::Icosa, Shape::Cone, Shape::Cyl, Shape::TetX, Shape::CylO, Shape::SphereX];
    /// SYMSOL I: the five symmetric solids.
    pub const SYMSOL1: [Shape; 5] = [Shape::Tet, Shape::Cube, Shape::Icosa, Shape::Cone, Shape::Cyl];
    /// SYMSOL II: the three marked solids.
    pub const SYMSOL2: [Shape; 3] = [Shape::TetX, Shape::CylO, Shape::SphereX];

    /// The TFDS name (`tet`, `cube`, `icosa`, `cone`, `cyl`, `tetX`, `cylO`, `sphereX`).
    pub fn name(self) -> &'static str {
        ["tet", "cube", "icosa", "cone", "cyl", "tetX", "cylO", "sphereX"][self as usize]
    }

    /// The TFDS `label_shape` value.
    pub fn label(self) -> u8 {
        self as u8
    }

    /// The shape with this TFDS label, if any.
    pub fn from_label(label: i64) -> Option<Shape> {
        usize::try_from(label).ok().and_then(|i| Shape::ALL.get(i).copied())
    }

    /// The shape with this TFDS name, if any.
    pub fn from_name(name: &str) -> Option<Shape> {
        Shape::ALL.into_iter().find(|s| s.name() == name)
    }
}

/// One SYMSOL example: what a reader or the renderer yields.
#[derive(Debug, Clone)]
pub struct Example {
    /// Which solid.
    pub shape: Shape,
    /// The RGB image.
    pub image: image::RgbImage,
    /// The rendering rotation (the training label).
    pub rotation: Rotation3<f64>,
    /// All rotations that render the same image, the rendering rotation first.
    pub equivalent: Vec<Rotation3<f64>>,
}

/// A training batch as plain arrays, ready for the model crate to turn into tensors.
#[derive(Debug, Clone, PartialEq)]
pub struct Batch {
    /// Images in `[batch, 3, height, width]` (NCHW) order, values in `[0, 1]`.
    pub images: Vec<f32>,
    /// Number of images.
    pub batch_size: usize,
    /// Image height in pixels.
    pub height: usize,
    /// Image width in pixels.
    pub width: usize,
    /// One rotation per image, row-major 3×3.
    pub rotations: Vec<[f32; 9]>,
    /// One TFDS shape label per image.
    pub labels: Vec<u8>,
}

/// A dataset split.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Split {
    /// The training split.
    Train,
    /// The test split.
    Test,
}

impl Split {
    /// `train` or `test`, as in file names.
    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Test => "test",
        }
    }
}

impl std::str::FromStr for Split {
    type Err = DataError;

    fn from_str(s: &str) -> Result<Split, DataError> {
        match s {
            "train" => Ok(Split::Train),
            "test" => Ok(Split::Test),
            _ => Err(DataError::Config(format!("unknown split '{s}' (expected train or test)"))),
        }
    }
}
