//! What every boxed dataset shares: an annotated object instance ([`ObjectInstance`]), the box
//! crop that training and prediction both apply ([`crop_box`]), object symmetries from names,
//! explicit lists or BOP's `models_info.json` form ([`parse_symmetry`], [`bop_symmetries`]), and
//! the check that keeps paths read from a dataset's own files inside the dataset
//! ([`contained_path`]).
//!
//! Conventions, as for SYMSOL: a rotation maps object coordinates to camera coordinates
//! (`x_cam = R·x_obj`, OpenCV's camera: x right, y down, z forward); an object symmetry `S` acts
//! in the object's frame, so the rotations equivalent to `R` are `R·S` for every `S` of the
//! object's group, `R` first. A box is `[x0, y0, x1, y1]` in pixel edges: `(0, 0)` is the top-left
//! corner of the top-left pixel and `x1`, `y1` are exclusive, so a box over a whole `W×H` image is
//! `[0, 0, W, H]`.
//!
//! ```
//! use hyperpose_data::objects::{contained_path, parse_symmetry};
//! use hyperpose_data::Location;
//! use std::path::Path;
//!
//! let at = Location::line("objects.json", 1);
//! assert_eq!(parse_symmetry(&serde_json::json!("cube"), &at).unwrap().len(), 24);
//! assert_eq!(parse_symmetry(&serde_json::json!("cyl:4"), &at).unwrap().len(), 8);
//! assert!(contained_path(Path::new("/data/mine"), "images/0001.png", &at).is_ok());
//! assert!(contained_path(Path::new("/data/mine"), "../../etc/passwd", &at).is_err());
//! ```

use std::f64::consts::PI;
use std::path::{Component, Path, PathBuf};
use std::sync::Arc;

use nalgebra::{Matrix3, Rotation3, Unit, Vector3};
use serde_json::Value;
use so3_grid::SymmetryGroup;

use crate::error::{DataError, Location};

/// How much a box is enlarged about its centre before cropping (the common Pascal3D+ protocol,
/// used for every boxed dataset so that a model sees the same context everywhere).
pub const CROP_SCALE: f64 = 1.1667;

/// One annotated object instance of a boxed dataset, before its image is read.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectInstance {
    /// The image file (already checked to lie inside the dataset folder).
    pub image: PathBuf,
    /// The object's box, `[x0, y0, x1, y1]` in pixel edges (module docs); `None`: the whole image.
    pub bbox: Option<[f64; 4]>,
    /// The object or class name.
    pub object: String,
    /// Object to camera.
    pub rotation: Rotation3<f64>,
    /// The object's symmetry group (identity first), shared by all its instances: an index of a
    /// million instances of an object with a continuous symmetry holds it once, not 360 times
    /// per instance.
    pub symmetry: Arc<[Rotation3<f64>]>,
    /// This instance's own equivalent rotations, `rotation` first, when they replace `R·S`
    /// (annotations that depend on what is visible, as SYMSOL II's).
    pub own_equivalent: Option<Vec<Rotation3<f64>>>,
    /// Where the instance was annotated (file and line or record), for error messages.
    pub at: Location,
}

impl ObjectInstance {
    /// Every rotation that shows the object the same way, `rotation` first: the instance's own
    /// list, or `R·S` for every `S` of the object's symmetry group.
    pub fn equivalent(&self) -> Vec<Rotation3<f64>> {
        match &self.own_equivalent {
            Some(eq) => eq.clone(),
            None => equivalents(&self.rotation, &self.symmetry),
        }
    }

    /// How many equivalent rotations [`ObjectInstance::equivalent`] gives, without making them.
    pub fn num_equivalent(&self) -> usize {
        self.own_equivalent.as_ref().map_or(self.symmetry.len().max(1), Vec::len)
    }

    /// The instance's image as the model sees it: decoded, cropped to the enlarged box (when it
    /// has one) and resized to `size`×`size`, exactly as the training loader does.
    pub fn load(&self, size: u32) -> Result<image::RgbImage, DataError> {
        let img = crate::image_file::load_image(&self.image)?;
        Ok(fit_image(&img, self.bbox, size))
    }
}

/// The `hyperpose data list` JSON object of an instance: the fields every format prints.
pub fn list_record(inst: &ObjectInstance) -> Value {
    serde_json::json!({
        "object": inst.object,
        "image": inst.image.display().to_string(),
        "bbox": inst.bbox,
        "rotation": so3_grid::to_row_major(&inst.rotation),
        "num_equivalent": inst.num_equivalent(),
    })
}

/// The image a model sees of `image` with an optional object box: the box enlarged by
/// [`CROP_SCALE`] and cropped ([`crop_box`]), or the whole image, resized to `size`×`size`
/// (triangle filter).
pub fn fit_image(image: &image::RgbImage, bbox: Option<[f64; 4]>, size: u32) -> image::RgbImage {
    match bbox {
        Some(b) => crop_box(image, b, CROP_SCALE, size),
        None if image.width() == size && image.height() == size => image.clone(),
        None => image::imageops::resize(image, size, size, image::imageops::FilterType::Triangle),
    }
}

/// Crops `bbox` (`[x0, y0, x1, y1]`, pixel edges) enlarged by `scale` about its centre,
/// clipped to the image, and resizes it to `size`×`size` (triangle filter). A box that lies
/// outside the image entirely still yields at least one pixel of it.
pub fn crop_box(image: &image::RgbImage, bbox: [f64; 4], scale: f64, size: u32) -> image::RgbImage {
    let (w, h) = (image.width() as f64, image.height() as f64);
    let [x0, y0, x1, y1] = bbox;
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    let (hw, hh) = ((x1 - x0).abs() * scale / 2.0, (y1 - y0).abs() * scale / 2.0);
    let left = (cx - hw).floor().clamp(0.0, w - 1.0);
    let top = (cy - hh).floor().clamp(0.0, h - 1.0);
    let right = (cx + hw).ceil().clamp(left + 1.0, w);
    let bottom = (cy + hh).ceil().clamp(top + 1.0, h);
    let view = image::imageops::crop_imm(image, left as u32, top as u32, (right - left) as u32, (bottom - top) as u32);
    image::imageops::resize(&view.to_image(), size, size, image::imageops::FilterType::Triangle)
}

/// Checks a box against an image of `width`×`height`: finite, `x0 < x1`, `y0 < y1`, and inside
/// the image (edges may touch its border).
pub fn check_bbox(bbox: [f64; 4], width: u32, height: u32) -> Result<(), String> {
    let [x0, y0, x1, y1] = bbox;
    if bbox.iter().any(|v| !v.is_finite()) {
        return Err(format!("bbox {bbox:?} is not finite"));
    }
    if x0 >= x1 || y0 >= y1 {
        return Err(format!("bbox {bbox:?} is empty or reversed (expected [x0, y0, x1, y1] with x0 < x1, y0 < y1)"));
    }
    if x0 < 0.0 || y0 < 0.0 || x1 > f64::from(width) || y1 > f64::from(height) {
        return Err(format!("bbox {bbox:?} lies outside the {width}×{height} image"));
    }
    Ok(())
}

/// `root/relative`, refusing a `relative` that could leave `root`: an absolute path, a `..`
/// component, or (on Windows) a drive prefix. Paths read from a dataset's own files go through
/// here, so a downloaded dataset cannot make HyperPose read files elsewhere on the machine.
pub fn contained_path(root: &Path, relative: &str, at: &Location) -> Result<PathBuf, DataError> {
    let rel = Path::new(relative);
    if relative.is_empty() {
        return Err(DataError::format(at.clone(), "empty path"));
    }
    for c in rel.components() {
        match c {
            Component::Normal(_) | Component::CurDir => {}
            Component::ParentDir => {
                return Err(DataError::format(
                    at.clone(),
                    format!("path '{relative}' has a '..' component: paths must stay inside the dataset folder"),
                ))
            }
            Component::RootDir | Component::Prefix(_) => {
                return Err(DataError::format(
                    at.clone(),
                    format!("path '{relative}' is absolute: paths must be relative to the dataset folder"),
                ))
            }
        }
    }
    Ok(root.join(rel))
}

/// The tolerance for matrices read from annotation files (as SYMSOL's).
pub const ROTATION_TOL: f64 = 1e-4;

/// A row-major 3×3 matrix checked to be a rotation (within [`ROTATION_TOL`], as SYMSOL's
/// annotations are), kept as written: a value read from a file reaches the training batch
/// bit for bit, whichever format it came in.
pub fn rotation_from_rows(m: &[f64; 9], at: &Location) -> Result<Rotation3<f64>, DataError> {
    crate::symsol::check_rotation(m, at)
}

/// The names [`parse_symmetry`] accepts, for messages and docs.
pub const SYMMETRY_NAMES: &str =
    "none, tet, cube, icosa, cone, cyl, cone:N, cyl:N (the circle in N steps), cyclic:N (N-fold about z), \
     dihedral:N (N-fold about z and the flip about x)";

/// An object's symmetry group from its `objects.json` description, identity first:
/// - a name (see [`SYMMETRY_NAMES`]): the SYMSOL groups in SYMSOL's frames, with the circle
///   of `cone`/`cyl` in 1° steps as SYMSOL annotates it;
/// - a list of row-major 3×3 matrices, or `{"rotations": [...]}` of them (the identity is added
///   first when missing);
/// - BOP's form, `{"symmetries_discrete": [[16 floats], …], "symmetries_continuous": [{"axis":
///   [3], "offset": [3]}, …]}` (see [`bop_symmetries`]).
pub fn parse_symmetry(value: &Value, at: &Location) -> Result<Vec<Rotation3<f64>>, DataError> {
    match value {
        Value::String(name) => named_symmetry(name).ok_or_else(|| {
            DataError::format(at.clone(), format!("unknown symmetry '{name}' (expected {SYMMETRY_NAMES})"))
        }),
        Value::Array(list) => explicit_rotations(list, at),
        Value::Object(map) if map.contains_key("rotations") => match &map["rotations"] {
            Value::Array(list) => explicit_rotations(list, at),
            _ => Err(DataError::format(at.clone(), "'rotations' must be a list of 9-number row-major matrices")),
        },
        Value::Object(map) if map.contains_key("symmetries_discrete") || map.contains_key("symmetries_continuous") => {
            let (discrete, continuous) = bop_symmetry_fields(map, at)?;
            bop_symmetries(&discrete, &continuous, 1.0, at)
        }
        Value::Null => Ok(vec![Rotation3::identity()]),
        _ => Err(DataError::format(
            at.clone(),
            format!(
                "a symmetry is a name ({SYMMETRY_NAMES}), a list of rotations, or BOP's symmetries_discrete / \
                 symmetries_continuous"
            ),
        )),
    }
}

/// A named group (see [`SYMMETRY_NAMES`]), identity first.
pub fn named_symmetry(name: &str) -> Option<Vec<Rotation3<f64>>> {
    let steps = |s: &str| s.parse::<usize>().ok().filter(|&n| (1..=3600).contains(&n));
    let group = match name.split_once(':') {
        None => match name {
            "none" | "identity" => SymmetryGroup::Identity,
            _ => SymmetryGroup::symsol(name).filter(|g| *g != SymmetryGroup::Identity)?,
        },
        Some(("cone", n)) | Some(("cyclic", n)) => SymmetryGroup::Cone { steps: steps(n)? },
        Some(("cyl", n)) | Some(("dihedral", n)) => SymmetryGroup::Cylinder { steps: steps(n)? },
        _ => return None,
    };
    Some(group.elements())
}

fn explicit_rotations(list: &[Value], at: &Location) -> Result<Vec<Rotation3<f64>>, DataError> {
    let mut out = vec![Rotation3::identity()];
    for (i, v) in list.iter().enumerate() {
        let m = numbers::<9>(v).ok_or_else(|| {
            DataError::format(at.clone(), format!("symmetry rotation {i} is not a list of 9 numbers (row-major 3×3)"))
        })?;
        let r = rotation_from_rows(&m, at)?;
        if (r.matrix() - Matrix3::identity()).norm() > 1e-9 {
            out.push(r);
        }
    }
    Ok(out)
}

/// `[f64; N]` from a JSON list of exactly `N` numbers.
pub fn numbers<const N: usize>(v: &Value) -> Option<[f64; N]> {
    let list = v.as_array().filter(|l| l.len() == N)?;
    let mut out = [0.0; N];
    for (o, x) in out.iter_mut().zip(list) {
        *o = x.as_f64()?;
    }
    Some(out)
}

/// A continuous symmetry of BOP's `models_info.json`: rotation by any angle about `axis`
/// through `offset` (mm; the offset only moves the translation, not the rotation).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ContinuousSymmetry {
    /// The axis, in model coordinates.
    pub axis: [f64; 3],
    /// A point on the axis, in model coordinates (mm).
    pub offset: [f64; 3],
}

/// The `symmetries_discrete` and `symmetries_continuous` fields of one `models_info.json`
/// entry (either may be absent).
pub fn bop_symmetry_fields(
    map: &serde_json::Map<String, Value>,
    at: &Location,
) -> Result<(Vec<[f64; 16]>, Vec<ContinuousSymmetry>), DataError> {
    let mut discrete = Vec::new();
    if let Some(v) = map.get("symmetries_discrete") {
        let list = v.as_array().ok_or_else(|| DataError::format(at.clone(), "symmetries_discrete is not a list"))?;
        for (i, m) in list.iter().enumerate() {
            discrete.push(numbers::<16>(m).ok_or_else(|| {
                DataError::format(at.clone(), format!("symmetries_discrete[{i}] is not 16 numbers (a row-major 4×4)"))
            })?);
        }
    }
    let mut continuous = Vec::new();
    if let Some(v) = map.get("symmetries_continuous") {
        let list = v.as_array().ok_or_else(|| DataError::format(at.clone(), "symmetries_continuous is not a list"))?;
        for (i, s) in list.iter().enumerate() {
            let axis = s.get("axis").and_then(numbers::<3>);
            let offset = s.get("offset").map_or(Some([0.0; 3]), numbers::<3>);
            match (axis, offset) {
                (Some(axis), Some(offset)) => continuous.push(ContinuousSymmetry { axis, offset }),
                _ => {
                    return Err(DataError::format(
                        at.clone(),
                        format!("symmetries_continuous[{i}] needs \"axis\": [3 numbers] and \"offset\": [3 numbers]"),
                    ))
                }
            }
        }
    }
    Ok((discrete, continuous))
}

/// The rotations of BOP's symmetry transformations, identity first, as the BOP toolkit's
/// `get_symmetry_transformations` combines them: every discrete symmetry (the identity
/// included, given first) composed on the left with every rotation of the continuous
/// symmetries, those sampled every `step_deg` degrees about each axis. Unlike the toolkit, the
/// continuous sampling includes the angle 0, so the discrete symmetries themselves are kept.
/// Translations (the 4×4 matrices' last column, and the offsets) do not change a rotation's
/// equivalence and are dropped.
pub fn bop_symmetries(
    discrete: &[[f64; 16]],
    continuous: &[ContinuousSymmetry],
    step_deg: f64,
    at: &Location,
) -> Result<Vec<Rotation3<f64>>, DataError> {
    if !(step_deg > 0.0 && step_deg <= 180.0) {
        return Err(DataError::Config(format!("symmetry step {step_deg}° is not in (0, 180]")));
    }
    let mut disc = vec![Rotation3::identity()];
    for (i, m) in discrete.iter().enumerate() {
        let rows = [m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]];
        let r = rotation_from_rows(&rows, at).map_err(|e| match e {
            DataError::NotRotation { at, detail } => {
                DataError::NotRotation { at, detail: format!("symmetries_discrete[{i}]: {detail}") }
            }
            other => other,
        })?;
        if (r.matrix() - Matrix3::identity()).norm() > 1e-9 {
            disc.push(r);
        }
    }
    if continuous.is_empty() {
        return Ok(disc);
    }
    let steps = (360.0 / step_deg).round().max(1.0) as usize;
    let mut cont = vec![Rotation3::identity()];
    for (i, c) in continuous.iter().enumerate() {
        let axis = Vector3::from(c.axis);
        if axis.iter().any(|v| !v.is_finite()) || axis.norm() <= 1e-9 {
            return Err(DataError::format(at.clone(), format!("symmetries_continuous[{i}] has a zero or bad axis")));
        }
        let axis = Unit::new_normalize(axis);
        cont.extend((1..steps).map(|k| Rotation3::from_axis_angle(&axis, 2.0 * PI * k as f64 / steps as f64)));
    }
    Ok(disc.iter().flat_map(|d| cont.iter().map(move |c| c * d)).collect())
}

/// The equivalent rotations `R·S` of `rotation` under `group` (identity first), `rotation` first.
pub fn equivalents(rotation: &Rotation3<f64>, group: &[Rotation3<f64>]) -> Vec<Rotation3<f64>> {
    if group.is_empty() {
        return vec![*rotation];
    }
    group.iter().map(|s| rotation * s).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at() -> Location {
        Location::line("test.json", 3)
    }

    #[test]
    fn named_groups_have_their_orders() {
        for (name, n) in [("none", 1), ("tet", 12), ("cube", 24), ("icosa", 60), ("cone", 360), ("cyl", 720)] {
            assert_eq!(named_symmetry(name).unwrap().len(), n, "{name}");
        }
        assert_eq!(named_symmetry("cyl:6").unwrap().len(), 12);
        assert_eq!(named_symmetry("cyclic:3").unwrap().len(), 3);
        assert!(named_symmetry("tetX").is_none(), "a marked solid is not a symmetry name");
        assert!(named_symmetry("cyl:0").is_none() && named_symmetry("cyl:x").is_none());
        let msg = parse_symmetry(&serde_json::json!("sphere"), &at()).unwrap_err().to_string();
        assert!(msg.contains("test.json: line 3") && msg.contains("unknown symmetry 'sphere'"), "{msg}");
    }

    #[test]
    fn explicit_lists_add_the_identity_and_check_rotations() {
        let rz180 = [-1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 1.0];
        let g = parse_symmetry(&serde_json::json!([rz180]), &at()).unwrap();
        assert_eq!(g.len(), 2);
        assert!((g[0].matrix() - Matrix3::identity()).norm() < 1e-12);
        let g2 =
            parse_symmetry(&serde_json::json!({"rotations": [[1, 0, 0, 0, 1, 0, 0, 0, 1], rz180]}), &at()).unwrap();
        assert_eq!(g2.len(), 2, "a listed identity is not repeated");
        let mirror = [-1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
        let e = parse_symmetry(&serde_json::json!([mirror]), &at()).unwrap_err();
        assert!(matches!(e, DataError::NotRotation { .. }), "{e}");
    }

    #[test]
    fn bop_discrete_and_continuous_combine() {
        // A 4×4 turn of 180° about x with a translation (mm), as BOP lists it.
        let flip = [1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 35.2, 0.0, 0.0, 0.0, 1.0];
        let cont = ContinuousSymmetry { axis: [0.0, 0.0, 1.0], offset: [0.0, 0.0, 0.0] };
        let g = bop_symmetries(&[flip], &[cont], 1.0, &at()).unwrap();
        assert_eq!(g.len(), 720, "two discrete × 360 about z");
        // Every element is a rotation about z, or one about z after the flip.
        for r in &g {
            let m = r.matrix();
            assert!((m[(2, 2)].abs() - 1.0).abs() < 1e-9, "{m}");
        }
        // The step size sets the count; discrete alone is just those.
        assert_eq!(bop_symmetries(&[flip], &[cont], 10.0, &at()).unwrap().len(), 72);
        assert_eq!(bop_symmetries(&[flip], &[], 1.0, &at()).unwrap().len(), 2);
        let map = serde_json::json!({"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]});
        assert_eq!(parse_symmetry(&map, &at()).unwrap().len(), 360);
        let bad = serde_json::json!({"symmetries_continuous": [{"axis": [0, 0]}]});
        assert!(parse_symmetry(&bad, &at()).unwrap_err().to_string().contains("axis"));
    }

    #[test]
    fn paths_stay_inside_the_dataset() {
        let root = Path::new("/data/set");
        assert_eq!(contained_path(root, "a/b.png", &at()).unwrap(), root.join("a/b.png"));
        assert_eq!(contained_path(root, "./a.png", &at()).unwrap(), root.join("./a.png"));
        for bad in ["/etc/passwd", "../x.png", "a/../../x.png", ""] {
            let e = contained_path(root, bad, &at()).unwrap_err().to_string();
            assert!(e.contains("test.json: line 3"), "{bad}: {e}");
        }
    }

    #[test]
    fn boxes_are_checked_and_cropped() {
        assert!(check_bbox([0.0, 0.0, 64.0, 48.0], 64, 48).is_ok());
        assert!(check_bbox([10.0, 0.0, 5.0, 48.0], 64, 48).unwrap_err().contains("reversed"));
        assert!(check_bbox([0.0, 0.0, 65.0, 48.0], 64, 48).unwrap_err().contains("outside the 64×48 image"));
        assert!(check_bbox([f64::NAN, 0.0, 5.0, 5.0], 64, 48).is_err());
        // A red square on white: its box, enlarged, is mostly red.
        let mut img = image::RgbImage::from_pixel(100, 80, image::Rgb([255, 255, 255]));
        for y in 20..40 {
            for x in 50..70 {
                img.put_pixel(x, y, image::Rgb([255, 0, 0]));
            }
        }
        let c = crop_box(&img, [50.0, 20.0, 70.0, 40.0], 1.0, 8);
        assert_eq!(c.dimensions(), (8, 8));
        assert!(c.pixels().all(|p| p[1] < 20), "the unenlarged box is all red");
        let c = crop_box(&img, [50.0, 20.0, 70.0, 40.0], CROP_SCALE, 32);
        assert!(c.get_pixel(0, 0)[1] > 200, "the enlarged box has a white border");
        assert!(c.get_pixel(16, 16)[1] < 20);
        assert_eq!(fit_image(&img, None, 16).dimensions(), (16, 16));
    }
}
