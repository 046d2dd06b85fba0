//! SYMSOL (`symmetric_solids`): the TFDS-prepared folder, the raw `symsol_dataset.zip` layout
//! (zip or extracted folder), and a writer of the TFDS layout that TensorFlow Datasets itself
//! opens with `tfds.builder_from_directory`.
//!
//! Reading is streaming: one record (or one image and its rotation row) at a time, so the
//! 3.8 GB train split is never held in memory. Records are self-contained, so nothing depends
//! on the order of records in the shards.

use std::collections::BTreeMap;
use std::fs::{self, File};
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Rotation3};
use serde_json::{json, Value};
use sha2::{Digest, Sha256};

use crate::error::{DataError, Location};
use crate::example::{Feature, TfExample};
use crate::npy::{self, RotationRows, SendRead};
use crate::tfrecord::RecordReader;
use crate::{Example, Shape, Split};

/// The TFDS dataset name.
pub const DATASET_NAME: &str = "symmetric_solids";
/// The TFDS dataset version.
pub const VERSION: &str = "1.0.0";
/// Largest deviation from orthonormality (and of the determinant from 1) accepted for a stored
/// rotation: the files hold float32, whose rounding is ~1e-7.
pub const ROTATION_TOL: f64 = 1e-4;
/// Examples per shard the TFDS writer aims for (the real train split: 360 000 in 32 shards).
pub const EXAMPLES_PER_SHARD: usize = 11_250;

/// Parse a shape list: `symsol1`, `symsol2`, `all`, or comma-separated names (`cube,cone`);
/// groups and names may be mixed. The result is in label order without duplicates.
pub fn parse_shapes(spec: &str) -> Result<Vec<Shape>, DataError> {
    let mut out = Vec::new();
    for part in spec.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let group: &[Shape] = match part.to_ascii_lowercase().as_str() {
            "all" => &Shape::ALL,
            "symsol1" | "symsol-i" | "symsoli" => &Shape::SYMSOL1,
            "symsol2" | "symsol-ii" | "symsolii" => &Shape::SYMSOL2,
            _ => match Shape::from_name(part) {
                Some(s) => {
                    out.push(s);
                    continue;
                }
                None => {
                    let names: Vec<&str> = Shape::ALL.iter().map(|s| s.name()).collect();
                    return Err(DataError::Config(format!(
                        "unknown shape '{part}' (expected symsol1, symsol2, all or some of {})",
                        names.join(", ")
                    )));
                }
            },
        };
        out.extend_from_slice(group);
    }
    if out.is_empty() {
        return Err(DataError::Config(format!("shape list '{spec}' names no shape")));
    }
    out.sort();
    out.dedup();
    Ok(out)
}

/// One SYMSOL example before its image is decoded: cheap to read sequentially, decoded on a
/// worker thread with [`RawExample::decode`].
#[derive(Debug, Clone)]
pub struct RawExample {
    /// Where it came from (shard and record, or image file).
    pub at: Location,
    /// The solid.
    pub shape: Shape,
    /// The encoded image (PNG).
    pub image: Vec<u8>,
    /// The rendering rotation, row-major.
    pub rotation: [f64; 9],
    /// All equivalent rotations, row-major, 9 values each (the rendering rotation included).
    pub equivalent: Vec<[f64; 9]>,
}

/// Check a row-major matrix is a rotation, naming `at` if not. The stored values are kept as
/// they are (not re-orthonormalised), so what a reader yields is exactly what the file holds.
pub fn check_rotation(m: &[f64; 9], at: &Location) -> Result<Rotation3<f64>, DataError> {
    let m = Matrix3::from_row_slice(m);
    so3_grid::check_rotation(&m, ROTATION_TOL)
        .map_err(|e| DataError::NotRotation { at: at.clone(), detail: e.to_string() })?;
    Ok(Rotation3::from_matrix_unchecked(m))
}

/// Decode an encoded image (PNG or JPEG) to RGB8, naming `at` if it does not decode.
///
/// - The EXIF orientation (JPEG, or a PNG's `eXIf` chunk) is applied, so a photograph taken
///   in portrait comes out upright, as image viewers show it; an unreadable EXIF block is
///   ignored (the image is used as stored). [`decode_image_as_stored`] skips this step.
/// - Greyscale is repeated into the three channels; 16-bit samples become 8-bit by the `image`
///   crate's rounding (`(v + 128) / 257`).
/// - An alpha channel is composited onto white (SYMSOL is rendered on white), not dropped, so
///   transparent pixels read as background.
/// - Images whose decoded pixels would exceed the `image` crate's default 512 MiB allocation
///   limit are refused rather than allocated.
pub fn decode_image(bytes: &[u8], at: &Location) -> Result<image::RgbImage, DataError> {
    decode(bytes, at, true)
}

/// [`decode_image`] without the EXIF orientation: the pixels in the order the file stores them,
/// as MATLAB's `imread`, TensorFlow's `decode_jpeg` and Pillow's `Image.open` read them. For
/// annotations made in that frame (Pascal3D+'s boxes and viewpoints).
pub fn decode_image_as_stored(bytes: &[u8], at: &Location) -> Result<image::RgbImage, DataError> {
    decode(bytes, at, false)
}

fn decode(bytes: &[u8], at: &Location, orient: bool) -> Result<image::RgbImage, DataError> {
    use image::ImageDecoder;
    let err = |e: image::ImageError| DataError::Image { at: at.clone(), detail: one_line(&e.to_string()) };
    let reader = image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| DataError::Image { at: at.clone(), detail: one_line(&e.to_string()) })?;
    let mut decoder = reader.into_decoder().map_err(err)?;
    image::Limits::default().reserve(decoder.total_bytes()).map_err(err)?;
    let orientation = match orient {
        true => decoder.orientation().unwrap_or(image::metadata::Orientation::NoTransforms),
        false => image::metadata::Orientation::NoTransforms,
    };
    let mut img = image::DynamicImage::from_decoder(decoder).map_err(err)?;
    img.apply_orientation(orientation);
    Ok(if img.color().has_alpha() { composite_on_white(&img) } else { img.into_rgb8() })
}

/// `img` (with alpha) over a white background, computed at 16 bits and rounded to 8 as the
/// `image` crate converts 16-bit samples.
fn composite_on_white(img: &image::DynamicImage) -> image::RgbImage {
    let rgba = img.to_rgba16();
    let (w, h) = rgba.dimensions();
    let over = |c: u16, a: u16| -> u16 {
        let (c, a) = (u32::from(c), u32::from(a));
        ((c * a + 65535 * (65535 - a) + 32767) / 65535) as u16
    };
    let rgb = image::ImageBuffer::<image::Rgb<u16>, Vec<u16>>::from_fn(w, h, |x, y| {
        let [r, g, b, a] = rgba.get_pixel(x, y).0;
        image::Rgb([over(r, a), over(g, a), over(b, a)])
    });
    image::DynamicImage::ImageRgb16(rgb).into_rgb8()
}

/// A decoder's message on one line: control characters become spaces, only the first line
/// is kept.
fn one_line(msg: &str) -> String {
    let first = msg.lines().map(str::trim).find(|l| !l.is_empty()).unwrap_or("unknown error");
    first.chars().map(|c| if c.is_control() { ' ' } else { c }).collect()
}

impl RawExample {
    /// Decode the image and check every matrix is a rotation.
    pub fn decode(self) -> Result<Example, DataError> {
        let image = decode_image(&self.image, &self.at)?;
        let rotation = check_rotation(&self.rotation, &self.at)?;
        let equivalent = self.equivalent.iter().map(|m| check_rotation(m, &self.at)).collect::<Result<Vec<_>, _>>()?;
        Ok(Example { shape: self.shape, image, rotation, equivalent })
    }

    /// Decode only what training needs (image and rendering rotation).
    pub fn decode_for_training(&self) -> Result<(image::RgbImage, Rotation3<f64>), DataError> {
        Ok((decode_image(&self.image, &self.at)?, check_rotation(&self.rotation, &self.at)?))
    }
}

fn to9(values: &[f32]) -> [f64; 9] {
    std::array::from_fn(|i| f64::from(values[i]))
}

/// The shape label of a serialized SYMSOL `tf.train.Example` (for filtering before decoding).
pub fn record_label(ex: &TfExample, at: &Location) -> Result<Shape, DataError> {
    let labels = ex.int64s("label_shape").map_err(|d| DataError::format(at.clone(), d))?;
    let [label] = labels else {
        return Err(DataError::format(at.clone(), format!("label_shape has {} values, expected 1", labels.len())));
    };
    Shape::from_label(*label)
        .ok_or_else(|| DataError::format(at.clone(), format!("label_shape {label} is not in 0..=7")))
}

/// Turn a decoded SYMSOL `tf.train.Example` into a [`RawExample`].
pub fn parse_example(ex: &TfExample, at: Location) -> Result<RawExample, DataError> {
    let shape = record_label(ex, &at)?;
    let bad = |d: String| DataError::format(at.clone(), d);
    let images = ex.bytes("image").map_err(bad)?;
    let [image] = images else {
        return Err(bad(format!("image has {} values, expected 1", images.len())));
    };
    let rotation = ex.floats("rotation").map_err(bad)?;
    if rotation.len() != 9 {
        return Err(bad(format!("rotation has {} values, expected 9", rotation.len())));
    }
    let eq = ex.floats("rotations_equivalent").map_err(bad)?;
    if eq.is_empty() || eq.len() % 9 != 0 {
        return Err(bad(format!("rotations_equivalent has {} values, expected a positive multiple of 9", eq.len())));
    }
    Ok(RawExample {
        at: at.clone(),
        shape,
        image: image.clone(),
        rotation: to9(rotation),
        equivalent: eq.chunks_exact(9).map(to9).collect(),
    })
}

/// Decode a TFRecord payload into a [`RawExample`].
pub fn parse_record(bytes: &[u8], at: Location) -> Result<RawExample, DataError> {
    let ex = TfExample::decode(bytes).map_err(|e| DataError::format(at.clone(), e.to_string()))?;
    parse_example(&ex, at)
}

/// Encode an RGB image as PNG.
pub fn encode_png(image: &image::RgbImage) -> Vec<u8> {
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new(&mut out)
        .write_image(image.as_raw(), image.width(), image.height(), image::ExtendedColorType::Rgb8)
        .expect("encoding an in-memory RGB8 image as PNG cannot fail");
    out
}
use image::ImageEncoder;

/// Serialize an [`Example`] as the `tf.train.Example` TFDS writes for `symmetric_solids`.
pub fn encode_example(example: &Example) -> Vec<u8> {
    let rot = so3_grid::to_row_major_f32(&example.rotation).to_vec();
    let eq: Vec<f32> = example.equivalent.iter().flat_map(so3_grid::to_row_major_f32).collect();
    TfExample::default()
        .with("image", Feature::Bytes(vec![encode_png(&example.image)]))
        .with("label_shape", Feature::Int64(vec![i64::from(example.shape.label())]))
        .with("rotation", Feature::Float(rot))
        .with("rotations_equivalent", Feature::Float(eq))
        .encode()
}

/// The SHA-256 (hex) of an image's decoded RGB8 pixels, row-major HWC.
pub fn image_sha256(image: &image::RgbImage) -> String {
    let digest = Sha256::digest(image.as_raw());
    digest.iter().map(|b| format!("{b:02x}")).collect()
}

/// The `hyperpose data list` JSON object of an example: label, shape, rotation (row-major),
/// number of equivalents, the sum of all equivalent matrices' entries, and the pixel hash.
pub fn list_record(example: &Example) -> Value {
    let rotation = so3_grid::to_row_major(&example.rotation);
    let sum: f64 = example.equivalent.iter().map(|r| r.matrix().sum()).sum();
    json!({
        "object": example.shape.name(),
        "image": Value::Null,
        "bbox": Value::Null,
        "label": example.shape.label(),
        "shape": example.shape.name(),
        "rotation": rotation,
        "num_equivalent": example.equivalent.len(),
        "equivalent_sum": sum,
        "image_sha256": image_sha256(&example.image),
    })
}

// ---------------------------------------------------------------------------------------------
// TFDS folder

/// One TFRecord shard of a split.
#[derive(Debug, Clone)]
pub struct Shard {
    /// The shard file.
    pub path: PathBuf,
    /// Its record count according to `dataset_info.json`, when that file lists it.
    pub expected_len: Option<u64>,
}

/// The `description` that [`write_tfds`] puts in `dataset_info.json`. It is how a folder says
/// that its images are HyperPose's renders, whose solids' frames and light the mirror
/// augmentation relies on ([`TfdsDir::written_by_hyperpose`]).
pub const HYPERPOSE_DESCRIPTION: &str = "Synthetic renders of the SYMSOL solids (tet, cube, icosa, cone, cyl, tetX, cylO, sphereX) written by HyperPose in the symmetric_solids layout: image, shape label, rendering rotation and all equivalent rotations.";

/// A TFDS-prepared `symmetric_solids/1.0.0/` folder.
#[derive(Debug, Clone)]
pub struct TfdsDir {
    /// The version folder holding the shards.
    pub dir: PathBuf,
    info: Option<Value>,
    /// The image shape declared in `features.json`, if present.
    pub image_shape: Option<Vec<i64>>,
}

fn read_json(path: &Path) -> Result<Value, DataError> {
    let text = fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| DataError::format(Location::file(path), format!("bad JSON: {e}")))
}

/// The version folder for a TFDS path given as the data dir, the dataset folder or the
/// version folder itself.
pub fn find_tfds_dir(path: &Path) -> Option<PathBuf> {
    [path.to_path_buf(), path.join(VERSION), path.join(DATASET_NAME).join(VERSION)].into_iter().find(|d| {
        d.join("dataset_info.json").is_file()
            || fs::read_dir(d)
                .map(|mut it| it.any(|e| e.is_ok_and(|e| is_shard_name(&e.file_name().to_string_lossy(), None))))
                .unwrap_or(false)
    })
}

fn is_shard_name(name: &str, split: Option<&str>) -> bool {
    let prefix = match split {
        Some(s) => format!("{DATASET_NAME}-{s}.tfrecord-"),
        None => format!("{DATASET_NAME}-"),
    };
    name.starts_with(&prefix) && name.contains(".tfrecord-") && name.contains("-of-")
}

impl TfdsDir {
    /// Open the folder at `path` (data dir, dataset folder or version folder), reading
    /// `dataset_info.json` and checking `features.json` when present.
    pub fn open(path: &Path) -> Result<TfdsDir, DataError> {
        let dir = find_tfds_dir(path).ok_or_else(|| {
            DataError::format(
                Location::file(path),
                format!("no TFDS {DATASET_NAME}/{VERSION} folder here (no dataset_info.json or shards)"),
            )
        })?;
        let info_path = dir.join("dataset_info.json");
        let info = if info_path.is_file() { Some(read_json(&info_path)?) } else { None };
        if let Some(name) = info.as_ref().and_then(|i| i.get("name")).and_then(Value::as_str) {
            if name != DATASET_NAME {
                return Err(DataError::format(
                    Location::file(&info_path),
                    format!("dataset is '{name}', expected '{DATASET_NAME}'"),
                ));
            }
        }
        let features_path = dir.join("features.json");
        let mut image_shape = None;
        if features_path.is_file() {
            let features = read_json(&features_path)?;
            let dict = &features["featuresDict"]["features"];
            for key in ["image", "label_shape", "rotation", "rotations_equivalent"] {
                if dict.get(key).is_none() {
                    return Err(DataError::format(
                        Location::file(&features_path),
                        format!("feature '{key}' is not declared"),
                    ));
                }
            }
            image_shape = dict["image"]["image"]["shape"]["dimensions"]
                .as_array()
                .map(|d| d.iter().filter_map(|v| v.as_str().and_then(|s| s.parse().ok()).or(v.as_i64())).collect());
        }
        Ok(TfdsDir { dir, info, image_shape })
    }

    /// Whether `dataset_info.json` carries [`HYPERPOSE_DESCRIPTION`]: the folder was written by
    /// [`write_tfds`], not by TFDS from the published renders.
    pub fn written_by_hyperpose(&self) -> bool {
        self.info.as_ref().and_then(|i| i.get("description")).and_then(Value::as_str) == Some(HYPERPOSE_DESCRIPTION)
    }

    /// The shards of `split`, in shard order, checked to exist.
    pub fn shards(&self, split: Split) -> Result<Vec<Shard>, DataError> {
        let name = split.name();
        if let Some(info) = &self.info {
            let splits = info["splits"].as_array().cloned().unwrap_or_default();
            let Some(entry) = splits.iter().find(|s| s["name"] == name) else {
                let have: Vec<String> = splits.iter().filter_map(|s| s["name"].as_str().map(String::from)).collect();
                return Err(DataError::MissingSplit {
                    path: self.dir.clone(),
                    split: name.into(),
                    detail: format!("dataset_info.json lists splits [{}]", have.join(", ")),
                });
            };
            let lengths: Vec<u64> = entry["shardLengths"]
                .as_array()
                .map(|a| a.iter().filter_map(|v| v.as_str().and_then(|s| s.parse().ok()).or(v.as_u64())).collect())
                .unwrap_or_default();
            if !lengths.is_empty() {
                let n = lengths.len();
                let shards: Vec<Shard> = lengths
                    .iter()
                    .enumerate()
                    .map(|(i, &len)| Shard {
                        path: self.dir.join(format!("{DATASET_NAME}-{name}.tfrecord-{i:05}-of-{n:05}")),
                        expected_len: Some(len),
                    })
                    .collect();
                if let Some(missing) = shards.iter().find(|s| !s.path.is_file()) {
                    return Err(DataError::MissingSplit {
                        path: self.dir.clone(),
                        split: name.into(),
                        detail: format!("shard {} listed in dataset_info.json is missing", missing.path.display()),
                    });
                }
                return Ok(shards);
            }
        }
        // No shard list: take the files that look like shards of this split.
        let mut paths: Vec<PathBuf> = fs::read_dir(&self.dir)
            .map_err(|e| DataError::io(&self.dir, e))?
            .filter_map(Result::ok)
            .filter(|e| is_shard_name(&e.file_name().to_string_lossy(), Some(name)))
            .map(|e| e.path())
            .collect();
        paths.sort();
        if paths.is_empty() {
            return Err(DataError::MissingSplit {
                path: self.dir.clone(),
                split: name.into(),
                detail: format!("no {DATASET_NAME}-{name}.tfrecord-* files"),
            });
        }
        Ok(paths.into_iter().map(|path| Shard { path, expected_len: None }).collect())
    }

    /// The number of examples of `split` declared in `dataset_info.json`.
    pub fn declared_len(&self, split: Split) -> Option<u64> {
        let shards = self.shards(split).ok()?;
        shards.iter().map(|s| s.expected_len).sum()
    }
}

/// Streams the [`RawExample`]s of a split of a TFDS folder, shard after shard, keeping only
/// `shapes` (filtered on the label before anything else is copied).
pub struct TfdsRecords {
    shards: std::vec::IntoIter<Shard>,
    current: Option<(Shard, RecordReader<BufReader<File>>)>,
    shapes: Vec<Shape>,
    failed: bool,
}

impl TfdsRecords {
    /// Open `split` of the TFDS folder at `path`.
    pub fn open(path: &Path, split: Split, shapes: &[Shape]) -> Result<TfdsRecords, DataError> {
        let dir = TfdsDir::open(path)?;
        Ok(TfdsRecords {
            shards: dir.shards(split)?.into_iter(),
            current: None,
            shapes: shapes.to_vec(),
            failed: false,
        })
    }

    fn step(&mut self) -> Result<Option<RawExample>, DataError> {
        loop {
            if self.current.is_none() {
                let Some(shard) = self.shards.next() else { return Ok(None) };
                let reader = RecordReader::open(&shard.path)?;
                self.current = Some((shard, reader));
            }
            let (shard, reader) = self.current.as_mut().expect("set above");
            let index = reader.next_index();
            match reader.next() {
                Some(record) => {
                    let at = Location::record(&shard.path, index);
                    let ex = TfExample::decode(&record?).map_err(|e| DataError::format(at.clone(), e.to_string()))?;
                    if self.shapes.contains(&record_label(&ex, &at)?) {
                        return Ok(Some(parse_example(&ex, at)?));
                    }
                }
                None => {
                    if let Some(expected) = shard.expected_len {
                        if expected != index {
                            return Err(DataError::Truncated {
                                at: Location::file(&shard.path),
                                detail: format!("{index} records, dataset_info.json says {expected}"),
                            });
                        }
                    }
                    self.current = None;
                }
            }
        }
    }
}

impl Iterator for TfdsRecords {
    type Item = Result<RawExample, DataError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.failed {
            return None;
        }
        let r = self.step().transpose();
        if matches!(r, Some(Err(_))) {
            self.failed = true;
        }
        r
    }
}

// ---------------------------------------------------------------------------------------------
// Raw layout (symsol_dataset.zip or its extracted folder)

/// Where the raw layout lives.
#[derive(Debug, Clone)]
enum RawRoot {
    /// `{dir}/{split}/images/…`, `{dir}/{split}/rotations.npz`.
    Folder(PathBuf),
    /// Members `{prefix}{split}/…` of a zip.
    Zip { zip: PathBuf, prefix: String },
}

/// The raw SYMSOL layout: `{split}/images/{shape}_{index:05}.png` and `{split}/rotations.npz`,
/// as an extracted folder or the `symsol_dataset.zip` itself.
#[derive(Debug, Clone)]
pub struct RawLayout {
    root: RawRoot,
}

impl RawLayout {
    /// Recognise the raw layout at `path`: a folder with `train/` or `test/` (possibly one level
    /// down, as the zip extracts), or a zip file with such members.
    pub fn open(path: &Path) -> Result<RawLayout, DataError> {
        if path.is_file() {
            let names = npy::zip_member_names(path)?;
            // Members are `{prefix}{split}/rotations.npz`; the zip usually has one top folder.
            let prefix = names
                .iter()
                .find_map(|n| {
                    ["train/rotations.npz", "test/rotations.npz"]
                        .iter()
                        .find_map(|tail| n.strip_suffix(tail))
                        .filter(|p| p.is_empty() || p.ends_with('/'))
                        .map(str::to_owned)
                })
                .ok_or_else(|| {
                    DataError::format(Location::file(path), "zip has no {train,test}/rotations.npz member")
                })?;
            return Ok(RawLayout { root: RawRoot::Zip { zip: path.to_path_buf(), prefix } });
        }
        let has_split = |d: &Path| d.join("train/rotations.npz").is_file() || d.join("test/rotations.npz").is_file();
        if has_split(path) {
            return Ok(RawLayout { root: RawRoot::Folder(path.to_path_buf()) });
        }
        if let Ok(entries) = fs::read_dir(path) {
            for e in entries.flatten() {
                if e.path().is_dir() && has_split(&e.path()) {
                    return Ok(RawLayout { root: RawRoot::Folder(e.path()) });
                }
            }
        }
        Err(DataError::format(Location::file(path), "not a raw SYMSOL layout (no {train,test}/rotations.npz)"))
    }

    /// Whether `path` looks like the raw layout rather than a TFDS folder.
    pub fn detect(path: &Path) -> bool {
        RawLayout::open(path).is_ok()
    }

    /// Stream `split`, shape by shape (label order) and index by index, keeping `shapes`.
    pub fn records(&self, split: Split, shapes: &[Shape]) -> Result<RawRecords, DataError> {
        let s = split.name();
        let (npz_path, display, temp, images) = match &self.root {
            RawRoot::Folder(dir) => {
                let p = dir.join(s).join("rotations.npz");
                if !p.is_file() {
                    return Err(DataError::MissingSplit {
                        path: dir.clone(),
                        split: s.into(),
                        detail: format!("{} not found", p.display()),
                    });
                }
                (p.clone(), p, None, ImageSource::Folder(dir.join(s).join("images")))
            }
            RawRoot::Zip { zip, prefix } => {
                let member = format!("{prefix}{s}/rotations.npz");
                let names = npy::zip_member_names(zip)?;
                if !names.contains(&member) {
                    return Err(DataError::MissingSplit {
                        path: zip.clone(),
                        split: s.into(),
                        detail: format!("member {member} not found"),
                    });
                }
                // The npz is a zip inside the zip; it needs random access, so copy it out.
                let mut tmp = tempfile::NamedTempFile::new().map_err(|e| DataError::io(&std::env::temp_dir(), e))?;
                let mut src = npy::open_zip_member(zip, &member)?;
                std::io::copy(&mut src, tmp.as_file_mut()).map_err(|e| DataError::io(zip, e))?;
                let tmp_path = tmp.into_temp_path();
                let archive = zip::ZipArchive::new(File::open(zip).map_err(|e| DataError::io(zip, e))?)
                    .map_err(|e| DataError::format(Location::file(zip), e.to_string()))?;
                (
                    tmp_path.to_path_buf(),
                    zip.join(&member),
                    Some(tmp_path),
                    ImageSource::Zip {
                        zip: zip.clone(),
                        archive: Box::new(archive),
                        prefix: format!("{prefix}{s}/images/"),
                    },
                )
            }
        };
        let names = npy::zip_member_names(&npz_path)?;
        let mut arrays = Vec::new();
        for &shape in shapes {
            let member = format!("{}.npy", shape.name());
            if names.contains(&member) {
                arrays.push(shape);
            }
        }
        if arrays.is_empty() {
            return Err(DataError::format(Location::file(&display), format!("no arrays for the shapes {:?}", shapes)));
        }
        Ok(RawRecords {
            npz: npz_path,
            display,
            _temp: temp,
            images,
            shapes: arrays.into_iter(),
            current: None,
            failed: false,
            read_images: true,
        })
    }

    /// Like [`RawLayout::records`] but without reading images: yields, per example, the image
    /// file (for a zip: the member name), the rendering rotation and the shape.
    pub fn records_rotations_only(
        &self,
        split: Split,
        shapes: &[Shape],
    ) -> Result<impl Iterator<Item = Result<RawLocation, DataError>> + use<>, DataError> {
        let mut records = self.records(split, shapes)?;
        records.read_images = false;
        Ok(records.map(|r| r.map(|e| (e.at.path, e.rotation, e.shape))))
    }
}

/// A raw example without its image: the image file (for a zip: the member name), the rendering
/// rotation (row-major) and the shape.
pub type RawLocation = (PathBuf, [f64; 9], Shape);

/// Where raw images are read from.
enum ImageSource {
    Folder(PathBuf),
    Zip { zip: PathBuf, archive: Box<zip::ZipArchive<File>>, prefix: String },
}

impl ImageSource {
    /// The image's path (folder) or member name (zip).
    fn locate(&self, name: &str) -> PathBuf {
        match self {
            ImageSource::Folder(dir) => dir.join(name),
            ImageSource::Zip { prefix, .. } => PathBuf::from(format!("{prefix}{name}")),
        }
    }

    fn read(&mut self, name: &str) -> Result<(Vec<u8>, Location), DataError> {
        match self {
            ImageSource::Folder(dir) => {
                let p = dir.join(name);
                let bytes = fs::read(&p).map_err(|e| DataError::io(&p, e))?;
                Ok((bytes, Location::file(p)))
            }
            ImageSource::Zip { zip, archive, prefix } => {
                let member = format!("{prefix}{name}");
                let at = Location::file(zip.join(&member));
                let mut f = archive
                    .by_name(&member)
                    .map_err(|e| DataError::format(at.clone(), format!("image member missing: {e}")))?;
                let mut bytes = Vec::with_capacity(f.size() as usize);
                f.read_to_end(&mut bytes).map_err(|e| DataError::io(&at.path, e))?;
                Ok((bytes, at))
            }
        }
    }
}

/// Streams the [`RawExample`]s of a raw split.
pub struct RawRecords {
    npz: PathBuf,
    display: PathBuf,
    /// The temporary copy of a zipped `rotations.npz`, deleted on drop.
    _temp: Option<tempfile::TempPath>,
    images: ImageSource,
    shapes: std::vec::IntoIter<Shape>,
    current: Option<(Shape, RotationRows, u64)>,
    failed: bool,
    read_images: bool,
}

impl RawRecords {
    fn step(&mut self) -> Result<Option<RawExample>, DataError> {
        loop {
            if self.current.is_none() {
                let Some(shape) = self.shapes.next() else { return Ok(None) };
                let member = format!("{}.npy", shape.name());
                let reader: SendRead = npy::open_zip_member(&self.npz, &member)?;
                let rows = RotationRows::open(reader, &self.display.join(&member))?;
                self.current = Some((shape, rows, 0));
            }
            let (shape, rows, index) = self.current.as_mut().expect("set above");
            let shape = *shape;
            match rows.next_row()? {
                Some(row) => {
                    let i = *index;
                    *index += 1;
                    let name = format!("{}_{i:05}.png", shape.name());
                    let (image, at) = if self.read_images {
                        self.images.read(&name)?
                    } else {
                        (Vec::new(), Location::file(self.images.locate(&name)))
                    };
                    let flat = |m: &Matrix3<f64>| -> [f64; 9] { std::array::from_fn(|k| m[(k / 3, k % 3)]) };
                    return Ok(Some(RawExample {
                        at,
                        shape,
                        image,
                        rotation: flat(&row[0]),
                        equivalent: row.iter().map(flat).collect(),
                    }));
                }
                None => self.current = None,
            }
        }
    }
}

impl Iterator for RawRecords {
    type Item = Result<RawExample, DataError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.failed {
            return None;
        }
        let r = self.step().transpose();
        if matches!(r, Some(Err(_))) {
            self.failed = true;
        }
        r
    }
}

/// Stream the raw examples of `split` from a SYMSOL path in either layout (TFDS folder, raw
/// folder or raw zip), keeping `shapes`.
pub fn raw_examples(
    path: &Path,
    split: Split,
    shapes: &[Shape],
) -> Result<Box<dyn Iterator<Item = Result<RawExample, DataError>> + Send>, DataError> {
    if !path.exists() {
        return Err(DataError::format(Location::file(path), "does not exist"));
    }
    if find_tfds_dir(path).is_some() {
        return Ok(Box::new(TfdsRecords::open(path, split, shapes)?));
    }
    let raw = RawLayout::open(path).map_err(|_| {
        DataError::format(
            Location::file(path),
            "neither a TFDS symmetric_solids folder nor the raw symsol_dataset layout (zip or folder)",
        )
    })?;
    Ok(Box::new(raw.records(split, shapes)?))
}

/// Stream decoded [`Example`]s of `split` (one pass, file order).
pub fn examples(
    path: &Path,
    split: Split,
    shapes: &[Shape],
) -> Result<Box<dyn Iterator<Item = Result<Example, DataError>> + Send>, DataError> {
    Ok(Box::new(raw_examples(path, split, shapes)?.map(|r| r.and_then(RawExample::decode))))
}

/// Counts per shape of a split, from one pass over its records (images are not decoded).
pub fn count_shapes(path: &Path, split: Split) -> Result<BTreeMap<Shape, u64>, DataError> {
    let mut counts = BTreeMap::new();
    for r in raw_examples(path, split, &Shape::ALL)? {
        *counts.entry(r?.shape).or_insert(0) += 1;
    }
    Ok(counts)
}

// ---------------------------------------------------------------------------------------------
// TFDS writer

/// What to write with [`write_tfds`].
#[derive(Debug, Clone)]
pub struct WriteSpec {
    /// Shapes to include.
    pub shapes: Vec<Shape>,
    /// Train examples per shape.
    pub train_per_shape: usize,
    /// Test examples per shape.
    pub test_per_shape: usize,
    /// Image side in pixels (declared in features.json).
    pub size: u32,
    /// Seed for the example generator and the shard assignment.
    pub seed: u64,
    /// Show a progress bar (plain lines when stderr is not a terminal).
    pub progress: bool,
}

impl WriteSpec {
    /// Refuses a spec that would write nothing useful: no shapes, or images of side 0.
    pub fn validate(&self) -> Result<(), DataError> {
        if self.shapes.is_empty() {
            return Err(DataError::Config("no shapes to render".into()));
        }
        if self.size == 0 {
            return Err(DataError::Config("image size must be positive".into()));
        }
        Ok(())
    }
}

/// What [`write_tfds`] wrote.
#[derive(Debug, Clone)]
pub struct WriteSummary {
    /// The version folder (`…/symmetric_solids/1.0.0`).
    pub dir: PathBuf,
    /// Per split: (name, shard lengths, bytes).
    pub splits: Vec<(String, Vec<u64>, u64)>,
}

/// The index offset of test examples: the generator is called with `index` for train example
/// `index` and `TEST_INDEX_OFFSET + index` for test ones, so the splits never share a render.
pub const TEST_INDEX_OFFSET: u64 = 1 << 40;

/// The `features.json` TFDS 4.x writes for `symmetric_solids` (image side `size`).
pub fn features_json(size: u32) -> Value {
    let tensor = |dims: &[&str]| {
        json!({
            "pythonClassName": "tensorflow_datasets.core.features.tensor_feature.Tensor",
            "tensor": {"shape": {"dimensions": dims}, "dtype": "float32", "encoding": "none"}
        })
    };
    let side = size.to_string();
    json!({
        "pythonClassName": "tensorflow_datasets.core.features.features_dict.FeaturesDict",
        "featuresDict": {"features": {
            "image": {
                "pythonClassName": "tensorflow_datasets.core.features.image_feature.Image",
                "image": {"shape": {"dimensions": [side, side, "3"]}, "dtype": "uint8", "encodingFormat": "png"}
            },
            "label_shape": {
                "pythonClassName": "tensorflow_datasets.core.features.class_label_feature.ClassLabel",
                "classLabel": {"numClasses": "8"}
            },
            "rotation": tensor(&["3", "3"]),
            "rotations_equivalent": tensor(&["-1", "3", "3"]),
        }}
    })
}

/// The `dataset_info.json` for the given splits `(name, shard lengths, bytes)`.
pub fn dataset_info_json(splits: &[(String, Vec<u64>, u64)]) -> Value {
    let splits: Vec<Value> = splits
        .iter()
        .map(|(name, lengths, bytes)| {
            json!({
                "filepathTemplate": "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}",
                "name": name,
                "numBytes": bytes.to_string(),
                "shardLengths": lengths.iter().map(u64::to_string).collect::<Vec<_>>(),
            })
        })
        .collect();
    json!({
        "citation": "@inproceedings{implicitpdf2021,\n  title = {Implicit Representation of Probability Distributions on the Rotation Manifold},\n  author = {Murphy, Kieran and Esteves, Carlos and Jampani, Varun and Ramalingam, Srikumar and Makadia, Ameesh},\n  booktitle = {International Conference on Machine Learning},\n  year = {2021}\n}",
        "description": HYPERPOSE_DESCRIPTION,
        "fileFormat": "tfrecord",
        "location": {"urls": ["https://implicit-pdf.github.io"]},
        "moduleName": "tensorflow_datasets.datasets.symmetric_solids.symmetric_solids_dataset_builder",
        "name": DATASET_NAME,
        "releaseNotes": {VERSION: "Initial release."},
        "splits": splits,
        "supervisedKeys": {"tuple": {"items": [{"featureKey": "image"}, {"featureKey": "rotation"}]}},
        "version": VERSION,
    })
}

/// A progress reporter: an indicatif bar on a terminal, a line per ~10 % otherwise.
pub(crate) struct Progress {
    bar: Option<indicatif::ProgressBar>,
    total: u64,
    done: std::sync::atomic::AtomicU64,
    plain: bool,
}

impl Progress {
    pub(crate) fn new(total: u64, enabled: bool) -> Progress {
        use std::io::IsTerminal;
        let terminal = std::io::stderr().is_terminal();
        let bar = (enabled && terminal).then(|| {
            let b = indicatif::ProgressBar::new(total);
            b.set_style(
                indicatif::ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} ({per_sec}, eta {eta})")
                    .expect("valid template")
                    .progress_chars("=> "),
            );
            b.set_message("rendering");
            b
        });
        Progress { bar, total, done: 0.into(), plain: enabled && !terminal }
    }

    pub(crate) fn add(&self, n: u64) {
        let before = self.done.fetch_add(n, std::sync::atomic::Ordering::Relaxed);
        let after = before + n;
        if let Some(b) = &self.bar {
            b.inc(n);
        } else if self.plain {
            let step = (self.total / 10).max(1);
            if before / step != after / step || after == self.total {
                eprintln!("rendered {after}/{} examples", self.total);
            }
        }
    }

    pub(crate) fn finish(&self) {
        if let Some(b) = &self.bar {
            b.finish();
        }
    }
}

/// The `(shape, index)` pairs of one split in the order [`write_tfds`] writes them (a seeded
/// shuffle, as TFDS shuffles), which is also the order a reader of the folder sees them in;
/// [`crate::folder::write_folder`] writes its lines in the same order.
pub fn split_items(spec: &WriteSpec, per_shape: usize, offset: u64) -> Vec<(Shape, u64)> {
    use rand::seq::SliceRandom;
    use rand::SeedableRng;
    let mut items: Vec<(Shape, u64)> =
        (0..per_shape as u64).flat_map(|i| spec.shapes.iter().map(move |&s| (s, offset + i))).collect();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(spec.seed ^ offset ^ 0x5348_4152_4453);
    items.shuffle(&mut rng);
    items
}

/// Write a TFDS `symmetric_solids/1.0.0/` folder under `out` with examples from `generate`
/// (called as `generate(shape, seed, index, size)`; test indices are offset by
/// [`TEST_INDEX_OFFSET`]). Examples are spread over shards by a seeded shuffle (as TFDS
/// shuffles), rendered in parallel, and the folder appears only when complete (written beside
/// it, then renamed).
pub fn write_tfds<G>(out: &Path, spec: &WriteSpec, generate: G) -> Result<WriteSummary, DataError>
where
    G: Fn(Shape, u64, u64, u32) -> Example + Sync,
{
    use rayon::prelude::*;

    spec.validate()?;
    let parent = out.join(DATASET_NAME);
    let final_dir = parent.join(VERSION);
    if final_dir.exists() {
        return Err(DataError::io(
            &final_dir,
            std::io::Error::new(std::io::ErrorKind::AlreadyExists, "already exists; remove it or choose another --out"),
        ));
    }
    fs::create_dir_all(&parent).map_err(|e| DataError::io(&parent, e))?;
    let tmp = tempfile::Builder::new()
        .prefix(".1.0.0-partial-")
        .tempdir_in(&parent)
        .map_err(|e| DataError::io(&parent, e))?;

    let total = (spec.train_per_shape + spec.test_per_shape) as u64 * spec.shapes.len() as u64;
    let progress = Progress::new(total, spec.progress);
    let mut splits = Vec::new();
    // Test first, as TFDS lists splits alphabetically.
    for (split, per_shape, offset) in
        [("test", spec.test_per_shape, TEST_INDEX_OFFSET), ("train", spec.train_per_shape, 0)]
    {
        // A split with no examples is left out, as TFDS would not list it.
        if per_shape == 0 {
            continue;
        }
        let items = split_items(spec, per_shape, offset);
        let n_shards = items.len().div_ceil(EXAMPLES_PER_SHARD).max(1);
        let per_shard = items.len().div_ceil(n_shards).max(1);
        let mut lengths = Vec::new();
        let mut bytes = 0;
        for i in 0..n_shards {
            let chunk = &items[(i * per_shard).min(items.len())..((i + 1) * per_shard).min(items.len())];
            let path = tmp.path().join(format!("{DATASET_NAME}-{split}.tfrecord-{i:05}-of-{n_shards:05}"));
            let mut writer = crate::tfrecord::RecordWriter::create(&path)?;
            // Render in parallel batches, write in order, so memory stays bounded.
            for block in chunk.chunks(256) {
                let records: Vec<Vec<u8>> = block
                    .par_iter()
                    .map(|&(shape, index)| {
                        let r = encode_example(&generate(shape, spec.seed, index, spec.size));
                        progress.add(1);
                        r
                    })
                    .collect();
                for r in &records {
                    writer.write(r)?;
                }
            }
            let (n, b) = writer.finish()?;
            lengths.push(n);
            bytes += b;
        }
        splits.push((split.to_string(), lengths, bytes));
    }
    progress.finish();

    let info = serde_json::to_string_pretty(&dataset_info_json(&splits)).expect("JSON");
    hyperpose_io::write_atomic(&tmp.path().join("dataset_info.json"), info.as_bytes())?;
    let features = serde_json::to_string_pretty(&features_json(spec.size)).expect("JSON");
    hyperpose_io::write_atomic(&tmp.path().join("features.json"), features.as_bytes())?;
    let labels: String = Shape::ALL.iter().map(|s| format!("{}\n", s.name())).collect();
    hyperpose_io::write_atomic(&tmp.path().join("label_shape.labels.txt"), labels.as_bytes())?;

    let tmp_path = tmp.keep();
    fs::rename(&tmp_path, &final_dir).map_err(|e| DataError::io(&final_dir, e))?;
    Ok(WriteSummary { dir: final_dir, splits })
}
