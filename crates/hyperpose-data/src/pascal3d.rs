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
pub use crate::image_file::{load_image, load_stored_image};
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
pub use crate::objects::CROP_SCALE;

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
            "object": self.class,
            "class": self.class,
            "num_equivalent": 1,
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
///
/// Any level-5 header whose text starts with `MATLAB 5.0 MAT-file` is accepted (MATLAB's,
/// Octave's and `scipy.io.savemat`'s differ after it), with version 0x0100 and endian indicator
/// `IM` or `MI`; every error is one line naming `path`.
pub fn parse_mat(bytes: &[u8], path: &Path) -> Result<MatRecord, DataError> {
    let at = || Location::file(path);
    check_header(bytes, path)?;
    check_top_level(bytes, path)?;
    // Text stored as miUINT16 (MATLAB's older encoding) is relabelled miUTF16, which has the same
    // bytes and which matrw reads; a file the pass cannot walk goes to matrw unchanged.
    let (mut buf, inflated) = match normalise_char_data(bytes) {
        Ok(Some(n)) => n,
        Ok(None) => (bytes.to_vec(), false),
        Err(detail) => return Err(DataError::format(at(), detail)),
    };
    // matrw matches MATLAB's header text literally; only its first 19 bytes mean anything.
    buf[..MAT_HEADER_TEXT].copy_from_slice(&matrw_header_text());
    // matrw has panicking paths on malformed input; contain them so bad files are errors.
    quiet_matrw_panics();
    IN_MATRW.with(|f| f.set(true));
    let parsed = std::panic::catch_unwind(|| matrw::load_matfile_from_u8(&buf));
    IN_MATRW.with(|f| f.set(false));
    let file = match parsed {
        Ok(Ok(f)) => f,
        Ok(Err(e)) => {
            return Err(DataError::format(
                at(),
                format!("not a readable MATLAB level-5 file: {}", matrw_message(&e, inflated)),
            ))
        }
        Err(_) => return Err(DataError::format(at(), "not a readable MATLAB level-5 file (parser failed)")),
    };
    if file.iter().next().is_none() {
        return Err(DataError::format(at(), "no 'record' variable (the file holds no variables)"));
    }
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

/// Bytes of a level-5 header's free text (then the subsystem offset, version and endian
/// indicator, 128 bytes in all).
const MAT_HEADER_TEXT: usize = 116;
const MAT_HEADER: usize = 128;
/// What every level-5 header text starts with, whoever wrote it (reference §11).
const MAT_LEVEL5_PREFIX: &[u8] = b"MATLAB 5.0 MAT-file";

/// The header text matrw accepts: it matches `MATLAB 5.0 MAT-file, ` literally (MATLAB's form),
/// padded with spaces to the 116 bytes of the field.
fn matrw_header_text() -> [u8; MAT_HEADER_TEXT] {
    let mut text = [b' '; MAT_HEADER_TEXT];
    let form = b"MATLAB 5.0 MAT-file, ";
    text[..form.len()].copy_from_slice(form);
    text
}

/// Check the 128-byte level-5 header: text starting with `MATLAB 5.0 MAT-file` (MATLAB writes
/// `MATLAB 5.0 MAT-file, Platform: …`, Octave `MATLAB 5.0 MAT-file, written by Octave …`,
/// `scipy.io.savemat` `MATLAB 5.0 MAT-file Platform: …` without the comma; the rest of the text
/// is free), an endian indicator `IM` or `MI`, and version 0x0100 in that byte order.
fn check_header(bytes: &[u8], path: &Path) -> Result<(), DataError> {
    let at = || Location::file(path);
    if bytes.is_empty() {
        return Err(DataError::format(at(), "empty file (0 bytes), not a MATLAB MAT-file"));
    }
    if bytes.len() < MAT_HEADER {
        if !bytes.starts_with(&MAT_LEVEL5_PREFIX[..MAT_LEVEL5_PREFIX.len().min(bytes.len())]) {
            return Err(DataError::format(
                at(),
                format!("not a MATLAB level-5 MAT-file ({} bytes, and no 'MATLAB 5.0 MAT-file' header)", bytes.len()),
            ));
        }
        return Err(DataError::Truncated {
            at: at(),
            detail: format!("{} bytes, shorter than the {MAT_HEADER}-byte MAT-file header", bytes.len()),
        });
    }
    if !bytes.starts_with(MAT_LEVEL5_PREFIX) {
        let detail = if bytes.starts_with(b"MATLAB 7.3 MAT-file") {
            "a MATLAB 7.3 (HDF5) MAT-file, which is not supported: save it with save(..., '-v7')".to_string()
        } else {
            format!(
                "not a MATLAB level-5 MAT-file (the header does not start with 'MATLAB 5.0 MAT-file' but with {})",
                printable(&bytes[..19])
            )
        };
        return Err(DataError::format(at(), detail));
    }
    let version = match &bytes[126..128] {
        b"IM" => u16::from_le_bytes([bytes[124], bytes[125]]),
        b"MI" => u16::from_be_bytes([bytes[124], bytes[125]]),
        other => {
            return Err(DataError::format(
                at(),
                format!(
                    "bad endian indicator {} at bytes 126..128 of the header (expected 'IM' or 'MI')",
                    printable(other)
                ),
            ))
        }
    };
    if version != 0x0100 {
        return Err(DataError::format(
            at(),
            format!("unsupported MAT-file version 0x{version:04x} in the header (expected 0x0100, level 5)"),
        ));
    }
    Ok(())
}

/// `bytes` quoted, with anything but printable ASCII as `\xNN`, for messages.
fn printable(bytes: &[u8]) -> String {
    let mut out = String::from("'");
    for &b in bytes {
        if (0x20..0x7f).contains(&b) && b != b'\'' && b != b'\\' {
            out.push(b as char);
        } else {
            out.push_str(&format!("\\x{b:02x}"));
        }
    }
    out.push('\'');
    out
}

/// A one-line account of matrw's error: binrw's root cause, not its backtrace (which spans many
/// lines, with colour codes and paths into the cargo registry), cleaned by [`one_line`].
/// `inflated`: the bytes matrw saw had compressed variables inflated, so offsets are into those.
fn matrw_message(e: &matrw::MatrwError, inflated: bool) -> String {
    let msg = match e {
        matrw::MatrwError::BinrwError(b) if b.is_eof() => {
            return "the file ends inside a data element (truncated?)".to_string();
        }
        matrw::MatrwError::BinrwError(b) => {
            let m = one_line(&b.root_cause().to_string());
            match m.strip_prefix("no variants matched at ") {
                Some(pos) => format!("no known data element at {pos}"),
                None => m,
            }
        }
        matrw::MatrwError::IoError(io) => one_line(&io.to_string()),
        matrw::MatrwError::MatFile73Error => return "a MATLAB 7.3 (HDF5) MAT-file, which is not supported".into(),
        other => one_line(&other.to_string()),
    };
    if inflated && msg.contains(" at 0x") {
        format!("{msg} (offset into the decompressed data)")
    } else {
        msg
    }
}

/// The first meaningful line of a third-party message: ANSI escape sequences and other control
/// characters removed, words that are source paths (`…/.cargo/registry/…`, `file.rs:12`)
/// dropped, at most 160 characters.
fn one_line(msg: &str) -> String {
    let mut clean = String::with_capacity(msg.len());
    let mut chars = msg.chars().peekable();
    while let Some(c) = chars.next() {
        if c == '\u{1b}' {
            // CSI `ESC [ params final` (final byte in @..~), or a two-character escape.
            if chars.next_if_eq(&'[').is_some() {
                for p in chars.by_ref() {
                    if ('@'..='~').contains(&p) {
                        break;
                    }
                }
            } else {
                chars.next();
            }
        } else if c == '\n' || !c.is_control() {
            clean.push(c);
        } else {
            clean.push(' ');
        }
    }
    let is_path = |w: &str| w.contains(".cargo") || w.contains("registry/src") || w.contains(".rs:");
    // Box-drawing characters are binrw's backtrace bars, whose only word is "Backtrace".
    let clean: String = clean.chars().filter(|c| !('\u{2500}'..='\u{257f}').contains(c)).collect();
    let line = clean
        .lines()
        .map(|l| l.split_whitespace().filter(|w| !is_path(w)).collect::<Vec<_>>().join(" "))
        .find(|l| l.chars().any(char::is_alphanumeric) && l != "Backtrace")
        .unwrap_or_default();
    let line = line.trim_end_matches([':', ' ']);
    let mut out: String = line.chars().take(160).collect();
    if line.chars().count() > 160 {
        out.push('…');
    }
    if out.is_empty() {
        out.push_str("unrecognised content");
    }
    out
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

/// Most bytes one compressed variable may inflate to (Pascal3D+ annotations are a few KB; this
/// keeps a malicious file from exhausting memory).
const MAX_INFLATED: u64 = 256 << 20;

/// The file with every compressed variable inflated and char data relabelled (see
/// [`parse_mat`]), and whether any variable was inflated; `Ok(None)` if the file is not a
/// little-endian level-5 file this walk can follow; an error (its detail) when a compressed
/// variable does not inflate.
fn normalise_char_data(bytes: &[u8]) -> Result<Option<(Vec<u8>, bool)>, String> {
    use std::io::Read;
    if bytes.len() < 128 || &bytes[126..128] != b"IM" {
        return Ok(None);
    }
    let mut out = bytes[..128].to_vec();
    let mut inflated_any = false;
    let mut p = 128;
    while p + 8 <= bytes.len() {
        let Some((ty, data, _)) = mat_element(bytes, p, false) else { return Ok(None) };
        let (mut element, next) = if ty == MI_COMPRESSED {
            let mut inflated = Vec::new();
            let mut z = flate2::read::ZlibDecoder::new(&bytes[data.clone()]).take(MAX_INFLATED + 1);
            if let Err(e) = z.read_to_end(&mut inflated) {
                return Err(format!(
                    "the compressed variable at byte {p} does not inflate ({})",
                    one_line(&e.to_string())
                ));
            }
            if inflated.len() as u64 > MAX_INFLATED {
                return Err(format!("the compressed variable at byte {p} inflates to more than {MAX_INFLATED} bytes"));
            }
            inflated_any = true;
            (inflated, data.end)
        } else {
            let Some((_, _, next)) = mat_element(bytes, p, true) else { return Ok(None) };
            (bytes[p..next].to_vec(), next)
        };
        let Some((inner_ty, inner, _)) = mat_element(&element, 0, true) else { return Ok(None) };
        if inner_ty == MI_MATRIX && patch_matrix(&mut element, inner, 0).is_none() {
            return Ok(None);
        }
        element.resize(element.len().div_ceil(8) * 8, 0);
        out.extend_from_slice(&element);
        p = next;
    }
    Ok(Some((out, inflated_any)))
}

/// Check that every top-level data element's declared size fits in the file, so a cut-off
/// download is reported as truncated in our words rather than by the parser.
fn check_top_level(bytes: &[u8], path: &Path) -> Result<(), DataError> {
    let word = |p: usize| -> u32 {
        let w: [u8; 4] = bytes[p..p + 4].try_into().expect("4 bytes");
        if &bytes[126..128] == b"MI" {
            u32::from_be_bytes(w)
        } else {
            u32::from_le_bytes(w)
        }
    };
    let mut p = MAT_HEADER;
    while p + 8 <= bytes.len() {
        let (w0, n) = (word(p), word(p + 4) as u64);
        if w0 >> 16 != 0 {
            // A small data element is not a variable; leave it to the parser.
            return Ok(());
        }
        let end = p as u64 + 8 + n;
        if end > bytes.len() as u64 {
            return Err(DataError::Truncated {
                at: Location::file(path),
                detail: format!(
                    "the variable at byte {p} declares {n} bytes, but only {} follow its tag",
                    bytes.len() - p - 8
                ),
            });
        }
        // Compressed elements are not padded; the others are, to 8 bytes.
        p = if w0 == MI_COMPRESSED { end as usize } else { (end as usize).div_ceil(8) * 8 };
    }
    if p < bytes.len() && bytes.len() - p >= 4 && bytes[p..].iter().any(|&b| b != 0) {
        return Err(DataError::Truncated {
            at: Location::file(path),
            detail: format!("the file ends inside the tag of a variable at byte {p}"),
        });
    }
    Ok(())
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

/// The image ids of a list file with their 1-based line numbers.
fn read_ids(path: &Path, voc: bool) -> Result<Vec<(u64, String)>, DataError> {
    let text = fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
    Ok(text
        .lines()
        .enumerate()
        .filter_map(|(i, l)| {
            let mut parts = l.split_whitespace();
            let id = parts.next()?;
            // VOC class lists mark images without the class with -1.
            if voc && parts.next() == Some("-1") {
                return None;
            }
            Some((i as u64 + 1, id.to_string()))
        })
        .collect())
}

/// `dir/name` for a `name` read from one of the dataset's own files (`at`), refused when it
/// could leave `dir` ([`crate::objects::contained_path`]) or holds control characters (which
/// would break the one-line error messages that name it).
fn dataset_path(dir: &Path, name: &str, at: &Location) -> Result<PathBuf, DataError> {
    if name.chars().any(char::is_control) {
        return Err(DataError::format(at.clone(), format!("path {name:?} holds control characters")));
    }
    crate::objects::contained_path(dir, name, at)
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
            let images = root.join("Images").join(&sub);
            for (line, id) in read_ids(&list, source == Source::Pascal)? {
                // Ids and `record.filename` come from the dataset's files: keep them inside it.
                let listed = Location::line(&list, line);
                let mat = dataset_path(&root.join("Annotations").join(&sub), &format!("{id}.mat"), &listed)?;
                if source == Source::Pascal && !mat.is_file() {
                    continue;
                }
                let record = read_mat(&mat)?;
                let image = match record.filename.as_deref().filter(|f| !f.is_empty()) {
                    Some(name) => dataset_path(&images, name, &Location::file(&mat))
                        .map_err(|e| prefixed(e, "record.filename: "))?,
                    None => dataset_path(&images, &format!("{id}.{ext}"), &listed)?,
                };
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

/// `e` with `prefix` before its detail (for a [`DataError::Format`]).
fn prefixed(e: DataError, prefix: &str) -> DataError {
    match e {
        DataError::Format { at, detail } => DataError::Format { at, detail: format!("{prefix}{detail}") },
        other => other,
    }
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
/// clipped to the image, and resize it to `size`×`size` ([`crate::objects::crop_box`] after
/// turning the 1-based inclusive pixels into pixel edges).
pub fn crop(image: &image::RgbImage, bbox: [f64; 4], size: u32) -> image::RgbImage {
    crate::objects::crop_box(image, [bbox[0] - 1.0, bbox[1] - 1.0, bbox[2], bbox[3]], CROP_SCALE, size)
}

/// The crop of an annotated object at `size`, from the image as stored ([`load_stored_image`]).
pub fn load_crop(a: &Annotation, size: u32) -> Result<image::RgbImage, DataError> {
    Ok(crop(&load_stored_image(&a.image)?, a.object.bbox, size))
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

/// Folders deeper than this below a class folder are refused: a symbolic link to a parent
/// folder would otherwise recurse without end.
const MAX_SYNTHETIC_DEPTH: u32 = 16;

fn walk_images(dir: &Path, out: &mut Vec<PathBuf>, depth: u32) -> Result<(), DataError> {
    if depth > MAX_SYNTHETIC_DEPTH {
        return Err(DataError::format(
            Location::file(dir),
            format!("folders nest more than {MAX_SYNTHETIC_DEPTH} deep (a symbolic link loop?)"),
        ));
    }
    let mut entries: Vec<_> =
        fs::read_dir(dir).map_err(|e| DataError::io(dir, e))?.filter_map(Result::ok).map(|e| e.path()).collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            walk_images(&p, out, depth + 1)?;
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
        walk_images(&dir, &mut paths, 0)?;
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

#[cfg(test)]
mod tests {
    use super::*;

    /// A header in `text`'s form followed by `rest`.
    fn file(text: &[u8], rest: &[u8]) -> Vec<u8> {
        let mut out = text.to_vec();
        out.resize(MAT_HEADER_TEXT, b' ');
        out.extend([0u8; 8]);
        out.extend(0x0100u16.to_le_bytes());
        out.extend(b"IM");
        out.extend(rest);
        out
    }

    #[test]
    fn header_texts_of_every_writer_pass() {
        let p = Path::new("h.mat");
        for text in [
            &b"MATLAB 5.0 MAT-file, Platform: GLNXA64, Created on: Mon Jan  1 00:00:00 2024"[..],
            b"MATLAB 5.0 MAT-file, written by Octave 8.4.0, 2024-01-01 00:00:00 UTC",
            b"MATLAB 5.0 MAT-file Platform: posix, Created on: Mon Jan  1 00:00:00 2024",
        ] {
            assert!(check_header(&file(text, &[]), p).is_ok(), "{}", String::from_utf8_lossy(text));
        }
        // Big-endian files store the version big-endian too.
        let mut be = file(b"MATLAB 5.0 MAT-file", &[]);
        be[124..128].copy_from_slice(&[0x01, 0x00, b'M', b'I']);
        assert!(check_header(&be, p).is_ok());
        be[124..126].copy_from_slice(&[0x00, 0x01]);
        assert!(check_header(&be, p).unwrap_err().to_string().contains("version 0x0001"));
        assert!(check_header(&file(b"MATLAB 5.0 MAT-fil", &[]), p).is_err());
        // The rewritten text is what matrw matches, at the field's full length.
        let t = matrw_header_text();
        assert!(t.starts_with(b"MATLAB 5.0 MAT-file, ") && t[21..].iter().all(|&b| b == b' '));
    }

    #[test]
    fn matrw_messages_become_one_line() {
        // What matrw itself says about garbage after a valid header: binrw's error, whose
        // backtrace form spans lines (with colour codes when enabled).
        let bytes = file(b"MATLAB 5.0 MAT-file, ", &[0x37; 64]);
        let Err(err) = matrw::load_matfile_from_u8(&bytes) else { panic!("garbage is refused") };
        let msg = matrw_message(&err, false);
        assert!(!msg.contains('\n') && !msg.contains('\x1b') && !msg.contains(".cargo"), "{msg:?}");
        assert!(msg.starts_with("no known data element at 0x"), "{msg}");
        // The cleaner on a message in binrw's backtrace style.
        let raw = "\n \u{1b}[1m╺━━━━┅ Backtrace ┅━━━━╸\u{1b}[0m\n\n\u{1b}[31mbad magic at 0x80: [1, 2]\u{1b}[0m\n \
                   0: While parsing field 'x' in MatFile7\n     at /root/.cargo/registry/src/index/matrw-0.1.4/src/parser/v7/matfile7.rs:12\n";
        assert_eq!(one_line(raw), "bad magic at 0x80: [1, 2]");
        let raw = "\u{1b}[31mbad magic at 0x80: [1, 2]\u{1b}[0m\n at /root/.cargo/registry/src/x/y.rs:3";
        assert_eq!(one_line(raw), "bad magic at 0x80: [1, 2]");
        assert_eq!(one_line("see /home/u/.cargo/registry/src/a.rs:3 for why\nmore"), "see for why");
        assert_eq!(one_line("\u{1b}[0m\n\n"), "unrecognised content");
        assert!(one_line(&"x".repeat(500)).chars().count() <= 161);
    }

    #[test]
    fn names_with_control_characters_are_refused() {
        let at = Location::file("a.mat");
        assert!(dataset_path(Path::new("/d"), "x.jpg", &at).is_ok());
        let e = dataset_path(Path::new("/d"), "x\u{1b}[2J.jpg", &at).unwrap_err().to_string();
        assert!(e.starts_with("a.mat: ") && !e.contains('\u{1b}'), "{e:?}");
        assert!(dataset_path(Path::new("/d"), "../x.jpg", &at).is_err());
    }
}
