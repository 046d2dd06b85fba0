//! Image files as RGB8: upright by their EXIF orientation, or in the pixel order they store,
//! with errors that name the file. Every dataset reader and `hyperpose predict` load images here.
//!
//! ```
//! let dir = tempfile::tempdir()?;
//! let path = dir.path().join("red.png");
//! image::RgbImage::from_pixel(4, 3, image::Rgb([200, 0, 0])).save(&path)?;
//! let img = hyperpose_data::image_file::load_image(&path)?;
//! assert_eq!(img.dimensions(), (4, 3));
//! let missing = hyperpose_data::image_file::load_image(&dir.path().join("none.png")).unwrap_err();
//! assert!(missing.to_string().contains("none.png"));
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::fs;
use std::path::Path;

use crate::error::{DataError, Location};

/// Load an image file as RGB8, upright by its EXIF orientation ([`crate::symsol::decode_image`]),
/// naming the file if it does not decode.
pub fn load_image(path: &Path) -> Result<image::RgbImage, DataError> {
    let bytes = fs::read(path).map_err(|e| DataError::io(path, e))?;
    crate::symsol::decode_image(&bytes, &Location::file(path))
}

/// Load an image file as RGB8 in the pixel order it stores, ignoring any EXIF orientation
/// ([`crate::symsol::decode_image_as_stored`]): the frame of Pascal3D+'s annotations, which
/// were made on MATLAB's `imread` (as IPDF reads them with TensorFlow's `decode_jpeg`), so a box
/// and viewpoint fit the stored pixels even where a camera tagged the photo as turned.
pub fn load_stored_image(path: &Path) -> Result<image::RgbImage, DataError> {
    let bytes = fs::read(path).map_err(|e| DataError::io(path, e))?;
    crate::symsol::decode_image_as_stored(&bytes, &Location::file(path))
}
