//! Pascal3D+ 1.1: `.mat` annotations (MATLAB level 5, compressed or not, read with `matrw`),
//! the common train/test split, box crops, and RenderForCNN synthetic images.
//!
//! - Split (the protocol of Mahendran et al. and IPDF): train = ImageNet train+val + VOC2012
//!   train; test = VOC2012 val, easy objects only (not truncated, occluded or difficult).
//!   Objects with `viewpoint.distance == 0` carry only coarse labels and are skipped.
//! - Rotation: **R = Rz(θ) · Rx(e − π/2) · Rz(−a)** with the file's degrees converted to
//!   radians (IPDF's convention; others' matrices differ by a fixed diag(1,−1,−1), which leaves
//!   geodesic errors unchanged).
//! - Crop: the box enlarged by [`CROP_SCALE`] about its centre, clipped to the image, resized to
//!   a square (aspect ratio is not kept, as in the common protocol).
//! - Synthetic (RenderForCNN): files named `…_a{az}_e{el}_t{tilt}_d{dist}.png`; the tilt is
//!   negated to match the real annotations' θ.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};

use nalgebra::{Rotation3, Vector3};
use serde_json::{json, Value};

use crate::error::{DataError, Location};
use crate::Split;

/// The 12 Pascal3D+ classes, in label order.
pub const CLASSES: [&str; 12] = [
    "aeroplane",
    "bicycle",
    "boat",
    "bottle",
    "bus",
    "car",
    "chair",
    "diningtable",
    "motorbike",
    "sofa",
    "train",
    "tvmonitor",
];

/// ShapeNet synset ids of the classes, as RenderForCNN names its folders.
pub const SYNSETS: [&str; 12] = [
    "02691156", "02834778", "02858304", "02876657", "02924116", "02958343", "03001627", "04379243", "03790512",
    "04256520", "04468005", "03211117",
];

/// The box is enlarged by this factor about its centre before cropping.
pub const CROP_SCALE: f64 = 1.1667;

/// The label (index in [`CLASSES`]) of a class name.
pub fn class_label(name: &str) -> Option<u8> {
    CLASSES.iter().position(|c| *c == name).map(|i| i as u8)
}

/// Parse a class list: `all` or comma-separated class names.
pub fn parse_classes(spec: &str) -> Result<Vec<String>, DataError> {
    let mut out = Vec::new();
    for part in spec.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        if part == "all" {
            out.extend(CLASSES.iter().map(|c| c.to_string()));
        } else if class_label(part).is_some() {
            out.push(part.to_string());
        } else {
            return Err(DataError::Config(format!(
                "unknown Pascal3D+ class '{part}' (expected all or some of {})",
                CLASSES.join(", ")
            )));
        }
    }
    out.sort_by_key(|c| class_label(c));
    out.dedup();
    if out.is_empty() {
        return Err(DataError::Config(format!("class list '{spec}' names no class")));
    }
    Ok(out)
}

/// R = Rz(θ) · Rx(e − π/2) · Rz(−a), angles in degrees.
pub fn pascal_rotation(azimuth_deg: f64, elevation_deg: f64, theta_deg: f64) -> Rotation3<f64> {
    let (a, e, t) = (azimuth_deg.to_radians(), elevation_deg.to_radians(), theta_deg.to_radians());
    Rotation3::from_axis_angle(&Vector3::z_axis(), t)
        * Rotation3::from_axis_angle(&Vector3::x_axis(), e - std::f64::consts::FRAC_PI_2)
        * Rotation3::from_axis_angle(&Vector3::z_axis(), -a)
}

/// Which half of Pascal3D+ an image comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    /// `{cls}_imagenet`.
    ImageNet,
    /// `{cls}_pascal` (VOC2012).
    Pascal,
}

/// One annotated object as read from a `.mat` file.
#[derive(Debug, Clone, PartialEq)]
pub struct MatObject {
    /// Object class name.
    pub class: String,
    /// Box `[x1, y1, x2, y2]`, 1-based pixel coordinates.
    pub bbox: [f64; 4],
    /// Truncated flag.
    pub truncated: bool,
    /// Occluded flag.
    pub occluded: bool,
    /// Difficult flag.
    pub difficult: bool,
    /// Viewpoint azimuth, degrees (`None` when the object has no viewpoint).
    pub azimuth: f64,
    /// Viewpoint elevation, degrees.
    pub elevation: f64,
    /// In-plane rotation, degrees.
    pub theta: f64,
    /// Camera distance; 0 means only coarse labels.
    pub distance: f64,
}

/// The contents of one annotation file that matter here.
#[derive(Debug, Clone, PartialEq)]
pub struct MatRecord {
    /// `record.filename`, the image file name.
    pub filename: Option<String>,
    /// All objects, in file order (including ones without a fine viewpoint).
    pub objects: Vec<MatObject>,
}

/// One object of the split, ready to crop.
#[derive(Debug, Clone, PartialEq)]
pub struct Annotation {
    /// Class name.
    pub class: String,
    /// Image file.
    pub image: PathBuf,
    /// The annotation file and the object's 0-based index in `record.objects`.
    pub mat: PathBuf,
    /// Index in `record.objects`.
    pub object_index: usize,
    /// ImageNet or VOC.
    pub source: Source,
    /// The object's annotation.
    pub object: MatObject,
    /// Not truncated, occluded or difficult.
    pub easy: bool,
    /// R = Rz(θ)·Rx(e − π/2)·Rz(−a).
    pub rotation: Rotation3<f64>,
}

impl Annotation {
    /// The `hyperpose data list` JSON object.
    pub fn list_record(&self) -> Value {
        json!({
            "class": self.class,
            "image": self.image.display().to_string(),
            "bbox": self.object.bbox,
            "azimuth": self.object.azimuth,
            "elevation": self.object.elevation,
            "theta": self.object.theta,
            "easy": self.easy,
            "rotation": so3_grid::to_row_major(&self.rotation),
        })
    }
}

// ---------------------------------------------------------------------------------------------
// .mat access

fn numbers(var: &matrw::MatVariable) -> Option<Vec<f64>> {
    use matrw::MatlabType as T;
    Some(match var.numeric_type()? {
        T::U8(v) => v.iter().map(|&x| x as f64).collect(),
        T::I8(v) => v.iter().map(|&x| x as f64).collect(),
        T::U16(v) => v.iter().map(|&x| x as f64).collect(),
        T::I16(v) => v.iter().map(|&x| x as f64).collect(),
        T::U32(v) => v.iter().map(|&x| x as f64).collect(),
        T::I32(v) => v.iter().map(|&x| x as f64).collect(),
        T::U64(v) => v.iter().map(|&x| x as f64).collect(),
        T::I64(v) => v.iter().map(|&x| x as f64).collect(),
        T::F32(v) => v.iter().map(|&x| x as f64).collect(),
        T::F64(v) => v.clone(),
        T::BOOL(v) => v.iter().map(|&x| if x { 1.0 } else { 0.0 }).collect(),
        T::UTF8(_) | T::UTF16(_) => return None,
    })
}

fn text(var: &matrw::MatVariable) -> Option<String> {
    match var.numeric_type()? {
        matrw::MatlabType::UTF8(v) | matrw::MatlabType::UTF16(v) => {
            Some(v.iter().collect::<String>().trim_end_matches('\0').to_string())
        }
        _ => None,
    }
}

/// The scalar structs of a struct or struct array, in storage (column-major) order.
fn structs(var: &matrw::MatVariable) -> Vec<&matrw::MatVariable> {
    match var {
        matrw::MatVariable::Structure(_) => vec![var],
        matrw::MatVariable::StructureArray(a) => a.value.iter().collect(),
        _ => Vec::new(),
    }
}

fn field<'a>(s: &'a matrw::MatVariable, name: &str) -> Option<&'a matrw::MatVariable> {
    match s {
        matrw::MatVariable::Structure(st) => st.get(name),
        matrw::MatVariable::StructureArray(a) if a.value.len() == 1 => field(&a.value[0], name),
        _ => None,
    }
}

fn scalar(s: &matrw::MatVariable, name: &str) -> Option<f64> {
    field(s, name).and_then(numbers).and_then(|v| v.first().copied())
}

fn flag(s: &matrw::MatVariable, name: &str) -> bool {
    scalar(s, name).is_some_and(|v| v != 0.0)
}

/// Parse the bytes of a Pascal3D+ annotation file.
pub fn parse_mat(bytes: &[u8], path: &Path) -> Result<MatRecord, DataError> {
    let at = || Location::file(path);
    // Text stored as miUINT16 (MATLAB's older encoding) is relabelled miUTF16, which has the same
    // bytes and which matrw reads; a file the pass cannot walk goes to matrw unchanged.
    let normalised = normalise_char_data(bytes);
    let bytes = normalised.as_deref().unwrap_or(bytes);
    // matrw has panicking paths on malformed input; contain them so bad files are errors.
    quiet_matrw_panics();
    IN_MATRW.with(|f| f.set(true));
    let parsed = std::panic::catch_unwind(|| matrw::load_matfile_from_u8(bytes));
    IN_MATRW.with(|f| f.set(false));
    let file = match parsed {
        Ok(Ok(f)) => f,
        Ok(Err(e)) => return Err(DataError::format(at(), format!("not a readable MATLAB level-5 file: {e}"))),
        Err(_) => return Err(DataError::format(at(), "not a readable MATLAB level-5 file (parser failed)")),
    };
    if !file.contains("record") {
        let names: Vec<&String> = file.iter().map(|(k, _)| k).collect();
        return Err(DataError::format(at(), format!("no 'record' variable (variables: {names:?})")));
    }
    let record = &file["record"];
    let record =
        structs(record).into_iter().next().ok_or_else(|| DataError::format(at(), "'record' is not a struct"))?;
    let filename = field(record, "filename").and_then(text);
    let objects_var =
        field(record, "objects").ok_or_else(|| DataError::format(at(), "record has no 'objects' field"))?;
    let mut objects = Vec::new();
    for (i, obj) in structs(objects_var).into_iter().enumerate() {
        let bad =
            |d: &str| DataError::format(Location::record(path, i as u64), format!("record.objects({}): {d}", i + 1));
        let class = field(obj, "class").and_then(text).ok_or_else(|| bad("no class string"))?;
        let bbox = field(obj, "bbox").and_then(numbers).unwrap_or_default();
        let bbox: [f64; 4] = match bbox.as_slice() {
            [a, b, c, d] => [*a, *b, *c, *d],
            // Objects of classes outside the 12 may lack boxes; they are never used.
            _ => [f64::NAN; 4],
        };
        let vp = field(obj, "viewpoint").and_then(|v| structs(v).into_iter().next());
        let get = |n: &str| vp.and_then(|v| scalar(v, n)).unwrap_or(0.0);
        objects.push(MatObject {
            class,
            bbox,
            truncated: flag(obj, "truncated"),
            occluded: flag(obj, "occluded"),
            difficult: flag(obj, "difficult"),
            azimuth: get("azimuth"),
            elevation: get("elevation"),
            theta: get("theta"),
            distance: get("distance"),
        });
    }
    Ok(MatRecord { filename, objects })
}

const MI_UINT16: u32 = 4;
const MI_MATRIX: u32 = 14;
const MI_COMPRESSED: u32 = 15;
const MI_UTF16: u32 = 17;
const MX_CELL: u8 = 1;
const MX_STRUCT: u8 = 2;
const MX_OBJECT: u8 = 3;
const MX_CHAR: u8 = 4;

/// A level-5 data element's (type, data range, end) at `p`, or `None` if it does not fit.
fn mat_element(buf: &[u8], p: usize, pad: bool) -> Option<(u32, std::ops::Range<usize>, usize)> {
    let w0 = u32::from_le_bytes(buf.get(p..p + 4)?.try_into().ok()?);
    if w0 >> 16 != 0 {
        // Small data element: type and size share the first word, data in the second.
        let n = (w0 >> 16) as usize;
        return (n <= 4 && p + 8 <= buf.len()).then(|| (w0 & 0xffff, p + 4..p + 4 + n, p + 8));
    }
    let n = u32::from_le_bytes(buf.get(p + 4..p + 8)?.try_into().ok()?) as usize;
    let end = p.checked_add(8)?.checked_add(n)?;
    if end > buf.len() {
        return None;
    }
    let next = if pad { end.div_ceil(8) * 8 } else { end };
    Some((w0 & 0xffff, p + 8..end, next.min(buf.len())))
}

/// Relabel miUINT16 char data as miUTF16 inside the miMATRIX body `body` of `buf`, recursing
/// into struct, cell and object fields.
fn patch_matrix(buf: &mut [u8], body: std::ops::Range<usize>, depth: u32) -> Option<()> {
    if depth > 64 {
        return None;
    }
    let mut subs = Vec::new();
    let mut p = body.start;
    while p + 8 <= body.end {
        let (ty, data, next) = mat_element(&buf[..body.end], p, true)?;
        subs.push((p, ty, data));
        p = next;
    }
    let (_, _, flags) = subs.first()?.clone();
    let class = *buf.get(flags.start)?;
    // Subelements before the children: flags, dims, name (+ class name for objects, + field
    // name length and names for structs and objects).
    let children_from = match class {
        MX_CHAR => {
            let &(p, ty, _) = subs.get(3)?;
            if ty == MI_UINT16 {
                if u32::from_le_bytes(buf[p..p + 4].try_into().ok()?) >> 16 != 0 {
                    buf[p..p + 2].copy_from_slice(&(MI_UTF16 as u16).to_le_bytes());
                } else {
                    buf[p..p + 4].copy_from_slice(&MI_UTF16.to_le_bytes());
                }
            }
            return Some(());
        }
        MX_CELL => 3,
        MX_STRUCT => 5,
        MX_OBJECT => 6,
        _ => return Some(()),
    };
    for (_, ty, data) in subs.into_iter().skip(children_from) {
        if ty == MI_MATRIX {
            patch_matrix(buf, data, depth + 1)?;
        }
    }
    Some(())
}

/// The file with every compressed variable inflated and char data relabelled (see
/// [`parse_mat`]); `None` if the file is not a little-endian level-5 file this walk can follow.
fn normalise_char_data(bytes: &[u8]) -> Option<Vec<u8>> {
    use std::io::Read;
    if bytes.len() < 128 || &bytes[126..128] != b"IM" {
        return None;
    }
    let mut out = bytes[..128].to_vec();
    let mut p = 128;
    while p + 8 <= bytes.len() {
        let (ty, data, _) = mat_element(bytes, p, false)?;
        let (mut element, next) = if ty == MI_COMPRESSED {
            let mut inflated = Vec::new();
            flate2::read::ZlibDecoder::new(&bytes[data.clone()]).read_to_end(&mut inflated).ok()?;
            (inflated, data.end)
        } else {
            let (_, _, next) = mat_element(bytes, p, true)?;
            (bytes[p..next].to_vec(), next)
        };
        let (inner_ty, inner, _) = mat_element(&element, 0, true)?;
        if inner_ty == MI_MATRIX {
            patch_matrix(&mut element, inner, 0)?;
        }
        element.resize(element.len().div_ceil(8) * 8, 0);
        out.extend_from_slice(&element);
        p = next;
    }
    Some(out)
}

thread_local! {
    /// Set while this thread runs matrw inside `parse_mat`'s `catch_unwind`: every panic then
    /// is matrw's, wherever it is raised (an arithmetic overflow reports a location in `core`;
    /// found by `fuzz/`), and becomes an error.
    static IN_MATRW: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Keep the panic messages of matrw's internal assertions (caught in [`parse_mat`] and turned
/// into errors) off stderr; every other panic still reaches the previous hook.
fn quiet_matrw_panics() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            let from_matrw = IN_MATRW.with(|f| f.get()) || info.location().is_some_and(|l| l.file().contains("matrw"));
            if !from_matrw {
                previous(info);
            }
        }));
    });
}

/// Read and parse a Pascal3D+ annotation file.
pub fn read_mat(path: &Path) -> Result<MatRecord, DataError> {
    let bytes = fs::read(path).map_err(|e| DataError::io(path, e))?;
    parse_mat(&bytes, path)
}

// ---------------------------------------------------------------------------------------------
// split

fn read_ids(path: &Path, voc: bool) -> Result<Vec<String>, DataError> {
    let text = fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
    Ok(text
        .lines()
        .filter_map(|l| {
            let mut parts = l.split_whitespace();
            let id = parts.next()?;
            // VOC class lists mark images without the class with -1.
            if voc && parts.next() == Some("-1") {
                return None;
            }
            Some(id.to_string())
        })
        .collect())
}

/// The objects of `split` for `classes` under the Pascal3D+ root `root`.
///
/// VOC images listed for a class but without an annotation file are skipped (Pascal3D+ does
/// not annotate every VOC image); a missing ImageNet annotation is an error.
pub fn annotations(root: &Path, split: Split, classes: &[String]) -> Result<Vec<Annotation>, DataError> {
    if !root.join("Annotations").is_dir() {
        return Err(DataError::format(Location::file(root), "not a Pascal3D+ root (no Annotations/ folder)"));
    }
    let mut out = Vec::new();
    for cls in classes {
        let voc_sets = root.join("PASCAL/VOCdevkit/VOC2012/ImageSets/Main");
        let mut lists: Vec<(Source, PathBuf)> = Vec::new();
        match split {
            Split::Train => {
                lists.push((Source::ImageNet, root.join(format!("Image_sets/{cls}_imagenet_train.txt"))));
                lists.push((Source::ImageNet, root.join(format!("Image_sets/{cls}_imagenet_val.txt"))));
                lists.push((Source::Pascal, voc_sets.join(format!("{cls}_train.txt"))));
            }
            Split::Test => lists.push((Source::Pascal, voc_sets.join(format!("{cls}_val.txt")))),
        }
        for (source, list) in lists {
            if !list.is_file() {
                return Err(DataError::MissingSplit {
                    path: root.to_path_buf(),
                    split: split.name().into(),
                    detail: format!("image list {} not found", list.display()),
                });
            }
            let (sub, ext) = match source {
                Source::ImageNet => (format!("{cls}_imagenet"), "JPEG"),
                Source::Pascal => (format!("{cls}_pascal"), "jpg"),
            };
            for id in read_ids(&list, source == Source::Pascal)? {
                let mat = root.join("Annotations").join(&sub).join(format!("{id}.mat"));
                if source == Source::Pascal && !mat.is_file() {
                    continue;
                }
                let record = read_mat(&mat)?;
                let image_name = record.filename.clone().filter(|f| !f.is_empty()).unwrap_or(format!("{id}.{ext}"));
                let image = root.join("Images").join(&sub).join(image_name);
                for (i, object) in record.objects.into_iter().enumerate() {
                    if object.class != *cls || object.distance == 0.0 || object.bbox.iter().any(|v| !v.is_finite()) {
                        continue;
                    }
                    let easy = !object.truncated && !object.occluded && !object.difficult;
                    if split == Split::Test && !easy {
                        continue;
                    }
                    let rotation = pascal_rotation(object.azimuth, object.elevation, object.theta);
                    out.push(Annotation {
                        class: cls.clone(),
                        image: image.clone(),
                        mat: mat.clone(),
                        object_index: i,
                        source,
                        object,
                        easy,
                        rotation,
                    });
                }
            }
        }
    }
    Ok(out)
}

/// Counts per class of the objects of a split.
pub fn count_classes(root: &Path, split: Split, classes: &[String]) -> Result<BTreeMap<String, u64>, DataError> {
    let mut counts = BTreeMap::new();
    for a in annotations(root, split, classes)? {
        *counts.entry(a.class).or_insert(0) += 1;
    }
    Ok(counts)
}

/// Crop `bbox` (1-based `[x1, y1, x2, y2]`) enlarged by [`CROP_SCALE`] about its centre,
/// clipped to the image, and resize it to `size`×`size`.
pub fn crop(image: &image::RgbImage, bbox: [f64; 4], size: u32) -> image::RgbImage {
    let (w, h) = (image.width() as f64, image.height() as f64);
    // 1-based inclusive pixel coordinates to 0-based continuous ones.
    let (x1, y1, x2, y2) = (bbox[0] - 1.0, bbox[1] - 1.0, bbox[2], bbox[3]);
    let (cx, cy) = ((x1 + x2) / 2.0, (y1 + y2) / 2.0);
    let (hw, hh) = ((x2 - x1).abs() * CROP_SCALE / 2.0, (y2 - y1).abs() * CROP_SCALE / 2.0);
    let left = (cx - hw).floor().clamp(0.0, w - 1.0);
    let top = (cy - hh).floor().clamp(0.0, h - 1.0);
    let right = (cx + hw).ceil().clamp(left + 1.0, w);
    let bottom = (cy + hh).ceil().clamp(top + 1.0, h);
    let view = image::imageops::crop_imm(image, left as u32, top as u32, (right - left) as u32, (bottom - top) as u32);
    image::imageops::resize(&view.to_image(), size, size, image::imageops::FilterType::Triangle)
}

/// Load an image file as RGB8, naming the file if it does not decode.
pub fn load_image(path: &Path) -> Result<image::RgbImage, DataError> {
    let bytes = fs::read(path).map_err(|e| DataError::io(path, e))?;
    crate::symsol::decode_image(&bytes, &Location::file(path))
}

/// The crop of an annotated object at `size`.
pub fn load_crop(a: &Annotation, size: u32) -> Result<image::RgbImage, DataError> {
    Ok(crop(&load_image(&a.image)?, a.object.bbox, size))
}

// ---------------------------------------------------------------------------------------------
// RenderForCNN synthetic images

/// A synthetic RenderForCNN image.
#[derive(Debug, Clone, PartialEq)]
pub struct SyntheticImage {
    /// The image file.
    pub path: PathBuf,
    /// Class name.
    pub class: String,
    /// R from the file name's angles, with the tilt negated.
    pub rotation: Rotation3<f64>,
}

/// Parse `…_a{az}_e{el}_t{tilt}_d{dist}.png` into (azimuth, elevation, tilt, distance).
pub fn parse_synthetic_name(name: &str) -> Option<(f64, f64, f64, f64)> {
    let stem = name.strip_suffix(".png").or_else(|| name.strip_suffix(".jpg"))?;
    let mut parts = stem.rsplit('_');
    let d = parts.next()?.strip_prefix('d')?.parse().ok()?;
    let t = parts.next()?.strip_prefix('t')?.parse().ok()?;
    let e = parts.next()?.strip_prefix('e')?.parse().ok()?;
    let a = parts.next()?.strip_prefix('a')?.parse().ok()?;
    Some((a, e, t, d))
}

fn walk_images(dir: &Path, out: &mut Vec<PathBuf>) -> Result<(), DataError> {
    let mut entries: Vec<_> =
        fs::read_dir(dir).map_err(|e| DataError::io(dir, e))?.filter_map(Result::ok).map(|e| e.path()).collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            walk_images(&p, out)?;
        } else if p.file_name().and_then(|n| n.to_str()).and_then(parse_synthetic_name).is_some() {
            out.push(p);
        }
    }
    Ok(())
}

/// The synthetic images of `classes` under `root`, whose subfolders are named by class name or
/// by ShapeNet synset id (RenderForCNN's layout), in sorted path order.
pub fn synthetic_images(root: &Path, classes: &[String]) -> Result<Vec<SyntheticImage>, DataError> {
    let mut out = Vec::new();
    for cls in classes {
        let label = class_label(cls).ok_or_else(|| DataError::Config(format!("unknown class '{cls}'")))? as usize;
        let dir = [root.join(cls), root.join(SYNSETS[label])].into_iter().find(|d| d.is_dir());
        let Some(dir) = dir else { continue };
        let mut paths = Vec::new();
        walk_images(&dir, &mut paths)?;
        for path in paths {
            let name = path.file_name().and_then(|n| n.to_str()).unwrap_or_default();
            let (a, e, t, _) = parse_synthetic_name(name).expect("filtered by walk_images");
            out.push(SyntheticImage { path: path.clone(), class: cls.clone(), rotation: pascal_rotation(a, e, -t) });
        }
    }
    if out.is_empty() {
        return Err(DataError::format(
            Location::file(root),
            format!("no RenderForCNN images (…_a*_e*_t*_d*.png) for {classes:?}"),
        ));
    }
    Ok(out)
}
