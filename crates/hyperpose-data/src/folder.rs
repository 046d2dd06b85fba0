//! The plain folder format, for your own objects: images, one `annotations.jsonl` line per
//! object instance, and an optional `objects.json` with each object's symmetry.
//!
//! ```text
//! my-dataset/
//!   annotations.jsonl
//!   objects.json          (optional)
//!   images/0001.jpg …     (any layout below the folder)
//! ```
//!
//! Each line of `annotations.jsonl` is a JSON object:
//! - `image` (required): the image's path relative to the folder (it must stay inside it);
//! - `rotation` (required), object to camera (`x_cam = R·x_obj`, the camera looking along +z
//!   with x right and y down, as OpenCV, BOP and the rest of HyperPose), in one of three forms:
//!   `{"quaternion_wxyz": [w, x, y, z]}` (unit norm within 1e-3),
//!   `{"matrix": [9 numbers, row-major]}`, or
//!   `{"euler_deg": [a, b, c], "order": "ZYX", "extrinsic": false}` (any of the 12 orders;
//!   intrinsic by default: `"ZYX"` is `Rz(a)·Ry(b)·Rx(c)`, SciPy's `from_euler("ZYX", …)`;
//!   extrinsic applies the same axes about fixed axes, SciPy's lowercase `"zyx"`);
//! - `bbox` (optional): `[x0, y0, x1, y1]` in pixel edges (`[0, 0, W, H]` is the whole image);
//!   the crop is the box enlarged by [`crate::objects::CROP_SCALE`], as for Pascal3D+;
//! - `object` (optional, default `"object"`): the object's name;
//! - `split` (optional): `train` or `test`; without it an image is in the test split when a
//!   seeded hash of its path says so (one in ten, [`default_split`]), so every object of an
//!   image lands in the same split and adding lines never moves the others;
//! - `equivalent` (optional): this instance's own list of equivalent rotations (row-major
//!   matrices, the rotation itself included or not), for annotations that depend on what is
//!   visible (SYMSOL II); it replaces the object's symmetry for this line.
//!
//! `objects.json` maps object names to symmetries: `{"mug": "cyl", "box": "cyl:2", "bolt":
//! {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}}` (names, explicit
//! rotation lists, or BOP's form: [`crate::objects::parse_symmetry`]). When it exists, every
//! object of `annotations.jsonl` must be listed. Evaluation then scores against every
//! equivalent rotation `R·S`, as for SYMSOL.
//!
//! ```
//! use hyperpose_data::folder;
//! use hyperpose_data::Split;
//!
//! let dir = tempfile::tempdir().unwrap();
//! image::RgbImage::new(40, 30).save(dir.path().join("a.png")).unwrap();
//! std::fs::write(dir.path().join("objects.json"), r#"{"mug": "cyl"}"#).unwrap();
//! std::fs::write(
//!     dir.path().join("annotations.jsonl"),
//!     r#"{"image": "a.png", "object": "mug", "split": "test", "bbox": [5, 5, 25, 20], "rotation": {"quaternion_wxyz": [1, 0, 0, 0]}}"#,
//! )
//! .unwrap();
//! let objects = folder::instances(dir.path(), Split::Test, &[]).unwrap();
//! assert_eq!(objects.len(), 1);
//! assert_eq!(objects[0].equivalent().len(), 720); // the cylinder's group at 1°
//! assert_eq!(objects[0].load(16).unwrap().dimensions(), (16, 16));
//! ```

use std::collections::{BTreeMap, BTreeSet};
use std::fs;
use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use nalgebra::Rotation3;
use rayon::prelude::*;
use serde_json::{json, Map, Value};
use sha2::Digest;
use so3_grid::{EulerConvention, EulerOrder};

use crate::error::{DataError, Location};
use crate::objects::{self, ObjectInstance};
use crate::{Example, Shape, Split};

/// The annotation file of a folder dataset.
pub const ANNOTATIONS: &str = "annotations.jsonl";
/// The optional symmetry file of a folder dataset.
pub const OBJECTS: &str = "objects.json";
/// The object name of a line without `object`.
pub const DEFAULT_OBJECT: &str = "object";

/// The keys a line may have.
const KEYS: [&str; 6] = ["image", "rotation", "bbox", "object", "split", "equivalent"];

/// Whether `path` is a folder dataset (it holds `annotations.jsonl`).
pub fn is_folder_dataset(path: &Path) -> bool {
    path.join(ANNOTATIONS).is_file()
}

/// The split of an image without a `split` field: test when the first 8 bytes of
/// SHA-256(`"hyperpose-split:" + image`) are 0 modulo 10 (one image in ten), train otherwise.
pub fn default_split(image: &str) -> Split {
    let digest = sha2::Sha256::digest(format!("hyperpose-split:{image}").as_bytes());
    let head = u64::from_le_bytes(digest[..8].try_into().expect("8 bytes"));
    if head % 10 == 0 {
        Split::Test
    } else {
        Split::Train
    }
}

/// A rotation from the `rotation` field of a line (see the module docs for the forms).
pub fn parse_rotation(value: &Value, at: &Location) -> Result<Rotation3<f64>, DataError> {
    let bad = |d: String| DataError::format(at.clone(), d);
    let map = value.as_object().ok_or_else(|| {
        bad("rotation must be an object: {\"quaternion_wxyz\": [...]}, {\"matrix\": [...]} or {\"euler_deg\": [...], \"order\": ...}".into())
    })?;
    let forms: Vec<&str> =
        ["quaternion_wxyz", "matrix", "euler_deg"].into_iter().filter(|k| map.contains_key(*k)).collect();
    match forms.as_slice() {
        ["quaternion_wxyz"] => {
            let q = objects::numbers::<4>(&map["quaternion_wxyz"])
                .ok_or_else(|| bad("quaternion_wxyz must be 4 numbers [w, x, y, z]".into()))?;
            let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
            if !norm.is_finite() || (norm - 1.0).abs() > 1e-3 {
                return Err(DataError::NotRotation {
                    at: at.clone(),
                    detail: format!("quaternion_wxyz {q:?} has norm {norm} (expected a unit quaternion)"),
                });
            }
            Ok(so3_grid::rotation::from_quaternion_wxyz(q))
        }
        ["matrix"] => {
            let m = objects::numbers::<9>(&map["matrix"])
                .ok_or_else(|| bad("matrix must be 9 numbers (a row-major 3×3)".into()))?;
            objects::rotation_from_rows(&m, at)
        }
        ["euler_deg"] => {
            let angles = objects::numbers::<3>(&map["euler_deg"])
                .ok_or_else(|| bad("euler_deg must be 3 numbers (degrees)".into()))?;
            if angles.iter().any(|a| !a.is_finite()) {
                return Err(bad(format!("euler_deg {angles:?} is not finite")));
            }
            let order_name = map
                .get("order")
                .and_then(Value::as_str)
                .ok_or_else(|| bad("euler_deg needs \"order\", e.g. \"ZYX\" (one of the 12 orders)".into()))?;
            let order = EulerOrder::from_name(order_name)
                .ok_or_else(|| bad(format!("unknown Euler order '{order_name}' (e.g. ZYX, XYZ, ZXZ)")))?;
            let extrinsic = match map.get("extrinsic") {
                None => false,
                Some(Value::Bool(b)) => *b,
                Some(_) => return Err(bad("extrinsic must be true or false".into())),
            };
            let convention = if extrinsic { EulerConvention::Extrinsic } else { EulerConvention::Intrinsic };
            Ok(so3_grid::euler_to_rotation(order, convention, angles.map(f64::to_radians)))
        }
        [] => Err(bad("rotation needs one of quaternion_wxyz, matrix or euler_deg".into())),
        many => Err(bad(format!("rotation has {} forms ({}); give one", many.len(), many.join(", ")))),
    }
}

/// Each object's symmetry group (identity first), by object name.
pub type Symmetries = BTreeMap<String, Vec<Rotation3<f64>>>;

/// `objects.json`: each object's symmetry group (identity first); `None` when the file is absent.
pub fn read_objects(root: &Path) -> Result<Option<Symmetries>, DataError> {
    let path = root.join(OBJECTS);
    if !path.exists() {
        return Ok(None);
    }
    let text = fs::read_to_string(&path).map_err(|e| DataError::io(&path, e))?;
    let value: Value = serde_json::from_str(&text)
        .map_err(|e| DataError::format(Location::file(&path), format!("not valid JSON: {e}")))?;
    let map = value.as_object().ok_or_else(|| {
        DataError::format(Location::file(&path), "must be a JSON object mapping object names to symmetries")
    })?;
    let mut out = BTreeMap::new();
    for (name, spec) in map {
        let at = Location::file(path.join(name));
        let spec = match spec {
            Value::Object(m) if m.contains_key("symmetry") => &m["symmetry"],
            other => other,
        };
        let group = objects::parse_symmetry(spec, &at).map_err(|e| match e {
            DataError::Format { detail, .. } => {
                DataError::format(Location::file(&path), format!("object '{name}': {detail}"))
            }
            DataError::NotRotation { detail, .. } => {
                DataError::NotRotation { at: Location::file(&path), detail: format!("object '{name}': {detail}") }
            }
            other => other,
        })?;
        out.insert(name.clone(), group);
    }
    Ok(Some(out))
}

/// One parsed line, before its image is looked at.
struct Line {
    image: PathBuf,
    bbox: Option<[f64; 4]>,
    object: String,
    split: Split,
    rotation: Rotation3<f64>,
    equivalent: Option<Vec<Rotation3<f64>>>,
    at: Location,
}

fn parse_line(root: &Path, text: &str, at: &Location) -> Result<Line, DataError> {
    let bad = |d: String| DataError::format(at.clone(), d);
    let value: Value = serde_json::from_str(text).map_err(|e| bad(format!("not valid JSON: {e}")))?;
    let map = value.as_object().ok_or_else(|| bad("a line must be a JSON object".into()))?;
    if let Some(k) = map.keys().find(|k| !KEYS.contains(&k.as_str())) {
        return Err(bad(format!("unknown key '{k}' (a line has {})", KEYS.join(", "))));
    }
    let image_rel = map
        .get("image")
        .and_then(Value::as_str)
        .ok_or_else(|| bad("missing \"image\" (the image's path relative to the dataset folder)".into()))?
        .to_string();
    let image = objects::contained_path(root, &image_rel, at)?;
    let rotation = parse_rotation(map.get("rotation").ok_or_else(|| bad("missing \"rotation\"".into()))?, at)?;
    let bbox = match map.get("bbox") {
        None | Some(Value::Null) => None,
        Some(v) => Some(objects::numbers::<4>(v).ok_or_else(|| bad("bbox must be 4 numbers [x0, y0, x1, y1]".into()))?),
    };
    let object = match map.get("object") {
        None => DEFAULT_OBJECT.to_string(),
        Some(Value::String(s)) if !s.is_empty() => s.clone(),
        Some(_) => return Err(bad("object must be a non-empty string".into())),
    };
    let split = match map.get("split") {
        None | Some(Value::Null) => default_split(&image_rel),
        Some(Value::String(s)) => s.parse::<Split>().map_err(|_| bad(format!("split '{s}' is not train or test")))?,
        Some(_) => return Err(bad("split must be \"train\" or \"test\"".into())),
    };
    let equivalent = match map.get("equivalent") {
        None | Some(Value::Null) => None,
        Some(Value::Array(list)) => {
            let mut eq = vec![rotation];
            for (i, v) in list.iter().enumerate() {
                let m = objects::numbers::<9>(v)
                    .ok_or_else(|| bad(format!("equivalent[{i}] is not 9 numbers (a row-major 3×3)")))?;
                let r = objects::rotation_from_rows(&m, at)?;
                if (r.matrix() - rotation.matrix()).norm() > 1e-9 {
                    eq.push(r);
                }
            }
            Some(eq)
        }
        Some(_) => return Err(bad("equivalent must be a list of row-major 3×3 matrices".into())),
    };
    Ok(Line { image, bbox, object, split, rotation, equivalent, at: at.clone() })
}

/// Reads every line of `annotations.jsonl` (all splits), checked except for the images.
fn read_lines(root: &Path) -> Result<Vec<Line>, DataError> {
    let path = root.join(ANNOTATIONS);
    if !root.is_dir() {
        return Err(DataError::format(Location::file(root), "not a folder"));
    }
    let file = fs::File::open(&path).map_err(|e| DataError::io(&path, e))?;
    let mut out = Vec::new();
    for (i, line) in std::io::BufReader::new(file).lines().enumerate() {
        let at = Location::line(&path, i as u64 + 1);
        let line = line.map_err(|e| DataError::format(at.clone(), format!("cannot read the line: {e}")))?;
        if line.trim().is_empty() {
            continue;
        }
        out.push(parse_line(root, &line, &at)?);
    }
    Ok(out)
}

/// Every object name of the dataset, sorted: `objects.json`'s keys when it exists, else the
/// names of `annotations.jsonl`. A name's index in this list is its training label.
pub fn object_names(root: &Path) -> Result<Vec<String>, DataError> {
    match read_objects(root)? {
        Some(map) => Ok(map.into_keys().collect()),
        None => {
            let names: BTreeSet<String> = read_lines(root)?.into_iter().map(|l| l.object).collect();
            Ok(names.into_iter().collect())
        }
    }
}

/// The object instances of `split`, in file order, keeping the objects named in `objects`
/// (empty: all). Every line of the file is checked, whatever its split: a bad line is an error
/// naming the file and line (not valid JSON, an unknown key, a matrix that is not a rotation, an
/// image that is missing or does not decode, a box outside the image, an object that
/// `objects.json` does not list). Images are opened only to read their size.
pub fn instances(root: &Path, split: Split, objects: &[String]) -> Result<Vec<ObjectInstance>, DataError> {
    Ok(index(root, split, objects)?.0)
}

/// [`instances`] and [`object_names`] from one reading of the dataset's files, as the loader
/// wants them (the names give the labels).
pub fn index(root: &Path, split: Split, objects: &[String]) -> Result<(Vec<ObjectInstance>, Vec<String>), DataError> {
    let groups = read_objects(root)?;
    let lines = read_lines(root)?;
    let ann = root.join(ANNOTATIONS);
    if lines.is_empty() {
        return Err(DataError::format(Location::file(&ann), "no annotations (the file is empty)"));
    }
    let known: BTreeSet<&str> = match &groups {
        Some(g) => g.keys().map(String::as_str).collect(),
        None => lines.iter().map(|l| l.object.as_str()).collect(),
    };
    if let Some(name) = objects.iter().find(|o| !known.contains(o.as_str())) {
        let list: Vec<&str> = known.iter().copied().collect();
        return Err(DataError::Config(format!(
            "{}: no object '{name}' (objects: {})",
            root.display(),
            list.join(", ")
        )));
    }
    if let Some(groups) = &groups {
        if let Some(l) = lines.iter().find(|l| !groups.contains_key(&l.object)) {
            return Err(DataError::format(
                l.at.clone(),
                format!("object '{}' is not listed in {}", l.object, root.join(OBJECTS).display()),
            ));
        }
    }
    // Image sizes, read from the headers in parallel: the box check needs them.
    let sizes: Vec<(u32, u32)> = lines
        .par_iter()
        .map(|l| {
            let not_found = |e: std::io::Error| {
                DataError::format(l.at.clone(), format!("image {} cannot be opened: {e}", l.image.display()))
            };
            image::ImageReader::open(&l.image)
                .map_err(not_found)?
                .with_guessed_format()
                .map_err(not_found)?
                .into_dimensions()
                .map_err(|e| DataError::Image { at: l.at.clone(), detail: format!("{}: {e}", l.image.display()) })
        })
        .collect::<Result<_, _>>()?;
    let names: Vec<String> = known.iter().map(|n| n.to_string()).collect();
    let identity: Arc<[Rotation3<f64>]> = Arc::from(vec![Rotation3::identity()]);
    let shared: BTreeMap<String, Arc<[Rotation3<f64>]>> =
        groups.into_iter().flatten().map(|(name, g)| (name, Arc::from(g))).collect();
    let mut out = Vec::new();
    for (l, (w, h)) in lines.into_iter().zip(sizes) {
        if let Some(b) = l.bbox {
            objects::check_bbox(b, w, h).map_err(|d| DataError::format(l.at.clone(), d))?;
        }
        if l.split != split || !(objects.is_empty() || objects.contains(&l.object)) {
            continue;
        }
        let symmetry = shared.get(&l.object).cloned().unwrap_or_else(|| identity.clone());
        out.push(ObjectInstance {
            image: l.image,
            bbox: l.bbox,
            object: l.object,
            rotation: l.rotation,
            symmetry,
            own_equivalent: l.equivalent,
            at: l.at,
        });
    }
    Ok((out, names))
}

/// Counts per object of one split.
pub fn count_objects(root: &Path, split: Split) -> Result<BTreeMap<String, u64>, DataError> {
    let mut counts = BTreeMap::new();
    for i in instances(root, split, &[])? {
        *counts.entry(i.object).or_insert(0) += 1;
    }
    Ok(counts)
}

// ---------------------------------------------------------------------------------------------
// writer

/// The `objects.json` symmetry of a SYMSOL solid: its group's name, or `none` for the marked
/// solids (whose equivalents depend on what is visible and go on each line instead).
fn symsol_symmetry(shape: Shape) -> &'static str {
    match shape {
        Shape::Tet | Shape::Cube | Shape::Icosa | Shape::Cone | Shape::Cyl => shape.name(),
        Shape::TetX | Shape::CylO | Shape::SphereX => "none",
    }
}

/// The `annotations.jsonl` line of a rendered example. Rotations are written as the f32 values a
/// TFDS record stores, so that both formats give the same batches.
fn example_line(ex: &Example, image: &str, split: Split) -> Value {
    let f32s =
        |r: &Rotation3<f64>| -> Vec<f64> { so3_grid::to_row_major_f32(r).iter().map(|&v| f64::from(v)).collect() };
    let mut line = Map::new();
    line.insert("image".into(), json!(image));
    line.insert("object".into(), json!(ex.shape.name()));
    line.insert("split".into(), json!(split.name()));
    line.insert("rotation".into(), json!({ "matrix": f32s(&ex.rotation) }));
    if symsol_symmetry(ex.shape) == "none" {
        let eq: Vec<Vec<f64>> = ex.equivalent.iter().skip(1).map(f32s).collect();
        line.insert("equivalent".into(), json!(eq));
    }
    Value::Object(line)
}

/// What [`write_folder`] wrote.
#[derive(Debug, Clone)]
pub struct FolderSummary {
    /// The dataset folder.
    pub dir: PathBuf,
    /// Per split: (name, examples, bytes of images).
    pub splits: Vec<(String, u64, u64)>,
}

/// Writes rendered examples as a folder dataset at `out` (which must not exist): PNGs under
/// `images/{split}/`, `annotations.jsonl` with the lines in the order [`crate::symsol::write_tfds`]
/// writes its records (so training on either gives the same batches), and `objects.json` with
/// each solid's SYMSOL group (the marked solids' visibility-aware equivalents go on their lines).
/// The folder is built beside `out` and renamed when complete.
pub fn write_folder<G>(out: &Path, spec: &crate::symsol::WriteSpec, generate: G) -> Result<FolderSummary, DataError>
where
    G: Fn(Shape, u64, u64, u32) -> Example + Sync,
{
    spec.validate()?;
    if out.exists() {
        return Err(DataError::io(
            out,
            std::io::Error::new(std::io::ErrorKind::AlreadyExists, "already exists; remove it or choose another --out"),
        ));
    }
    let parent = out.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    fs::create_dir_all(parent).map_err(|e| DataError::io(parent, e))?;
    let name = out.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "dataset".into());
    let tmp = tempfile::Builder::new()
        .prefix(&format!(".{name}-partial-"))
        .tempdir_in(parent)
        .map_err(|e| DataError::io(parent, e))?;

    let total = (spec.train_per_shape + spec.test_per_shape) as u64 * spec.shapes.len() as u64;
    let progress = crate::symsol::Progress::new(total, spec.progress);
    let mut jsonl = String::new();
    let mut splits = Vec::new();
    for (split, per_shape, offset) in
        [(Split::Test, spec.test_per_shape, crate::symsol::TEST_INDEX_OFFSET), (Split::Train, spec.train_per_shape, 0)]
    {
        if per_shape == 0 {
            continue;
        }
        let dir = tmp.path().join("images").join(split.name());
        fs::create_dir_all(&dir).map_err(|e| DataError::io(&dir, e))?;
        let items = crate::symsol::split_items(spec, per_shape, offset);
        let mut bytes = 0u64;
        for block in items.chunks(256) {
            let lines: Vec<(String, u64)> = block
                .par_iter()
                .map(|&(shape, index)| {
                    let ex = generate(shape, spec.seed, index, spec.size);
                    let rel = format!("images/{}/{}_{:05}.png", split.name(), shape.name(), index - offset);
                    let png = crate::symsol::encode_png(&ex.image);
                    let path = tmp.path().join(&rel);
                    fs::write(&path, &png).map_err(|e| DataError::io(&path, e))?;
                    progress.add(1);
                    Ok((example_line(&ex, &rel, split).to_string(), png.len() as u64))
                })
                .collect::<Result<_, DataError>>()?;
            for (line, n) in lines {
                jsonl.push_str(&line);
                jsonl.push('\n');
                bytes += n;
            }
        }
        splits.push((split.name().to_string(), items.len() as u64, bytes));
    }
    progress.finish();
    let objects: Map<String, Value> =
        spec.shapes.iter().map(|&s| (s.name().to_string(), json!(symsol_symmetry(s)))).collect();
    let objects = serde_json::to_string_pretty(&Value::Object(objects)).expect("JSON");
    hyperpose_io::write_atomic(&tmp.path().join(OBJECTS), objects.as_bytes())?;
    hyperpose_io::write_atomic(&tmp.path().join(ANNOTATIONS), jsonl.as_bytes())?;
    let tmp_path = tmp.keep();
    fs::rename(&tmp_path, out).map_err(|e| DataError::io(out, e))?;
    Ok(FolderSummary { dir: out.to_path_buf(), splits })
}
