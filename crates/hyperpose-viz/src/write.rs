//! Atomic output: a temporary file in the destination folder, then a rename.

use crate::error::{Result, VizError};
use std::path::Path;

/// The output formats a plot can be written as.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    /// PNG raster.
    Png,
    /// SVG vector graphics.
    Svg,
}

impl Format {
    /// The format a file name asks for (`.png` / `.svg`, any case).
    pub fn from_path(path: &Path) -> Result<Format> {
        match path.extension().and_then(|e| e.to_str()).map(|e| e.to_ascii_lowercase()).as_deref() {
            Some("png") => Ok(Format::Png),
            Some("svg") => Ok(Format::Svg),
            _ => Err(VizError::UnknownFormat(path.to_path_buf())),
        }
    }
}

/// Encodes an RGBA image as an (opaque, RGB) PNG and writes it atomically.
pub fn write_png(path: &Path, image: &image::RgbaImage) -> Result<()> {
    let rgb = image::DynamicImage::ImageRgba8(image.clone()).to_rgb8();
    let mut bytes = Vec::new();
    let encoder = image::codecs::png::PngEncoder::new_with_quality(
        &mut bytes,
        image::codecs::png::CompressionType::Best,
        image::codecs::png::FilterType::Adaptive,
    );
    rgb.write_with_encoder(encoder)
        .map_err(|e| VizError::Encode { path: path.to_path_buf(), message: e.to_string() })?;
    Ok(hyperpose_io::write_atomic(path, &bytes)?)
}

/// A figure drawn from one display list, so that its PNG and SVG always agree.
pub trait Figure {
    /// The display list.
    fn display_list(&self) -> crate::scene::Scene;

    /// The figure as an RGBA image.
    fn render_rgba(&self) -> image::RgbaImage {
        self.display_list().render()
    }

    /// The figure as an SVG document.
    fn to_svg_string(&self) -> String {
        self.display_list().to_svg()
    }

    /// Writes a PNG (atomically).
    fn to_png(&self, path: &Path) -> Result<()> {
        write_png(path, &self.render_rgba())
    }

    /// Writes an SVG (atomically).
    fn to_svg(&self, path: &Path) -> Result<()> {
        Ok(hyperpose_io::write_atomic(path, self.to_svg_string().as_bytes())?)
    }

    /// Writes a PNG or an SVG, as the file name's extension says.
    fn save(&self, path: &Path) -> Result<()> {
        match Format::from_path(path)? {
            Format::Png => self.to_png(path),
            Format::Svg => self.to_svg(path),
        }
    }
}
