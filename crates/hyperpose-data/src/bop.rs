//! The BOP object-pose benchmark format (T-LESS, LM-O, YCB-V, ITODD, HB, …), read as
//! [`ObjectInstance`]s: one per annotated, sufficiently visible object in a split, with its box,
//! its rotation and the rotations its symmetries make equivalent.
//!
//! The layout, as the BOP toolkit (`bop_toolkit_lib/inout.py`) writes it:
//!
//! ```text
//! tless/                          the dataset root
//!   models/models_info.json       per obj_id: diameter, sizes, symmetries_discrete/continuous
//!   train_pbr/  test_primesense/  split folders
//!     000001/                     a scene (6-digit scene id)
//!       rgb/000000.png            image {im_id:06} (.png; .jpg in train_pbr; gray/ for ITODD)
//!       scene_gt.json             per image id: [{cam_R_m2c, cam_t_m2c, obj_id}, …]
//!       scene_gt_info.json        per image id, same order: [{bbox_visib, visib_fract, …}, …]
//!       scene_camera.json         per image id: {cam_K, depth_scale} (not read)
//! ```
//!
//! - Rotation: `cam_R_m2c` (row-major) as it is: it maps model to camera coordinates in OpenCV's
//!   camera, HyperPose's convention. It is checked to be a rotation within
//!   [`ROTATION_TOL`](crate::objects::ROTATION_TOL) and kept as written
//!   ([`rotation_from_rows`]).
//! - Box: `bbox_visib` `[x, y, w, h]` as `[x, y, x + w, y + h]`; instances with
//!   `visib_fract < min_visib_fract` ([`BopOptions`], default 0.1), an invisible box
//!   (`[-1, -1, -1, -1]`) or `w ≤ 0` or `h ≤ 0` are skipped.
//! - Symmetries: `models_info.json`'s, combined as the toolkit's `get_symmetry_transformations`
//!   does ([`bop_symmetries`]), continuous ones every `symmetry_step_deg` (default 1°).
//! - Which split folder a split name means: [`split_candidates`].
//! - Images are not decoded while indexing; only their headers are read, once per image that
//!   has a kept instance, to check the file exists and every box lies inside it.
//!
//! ```
//! use hyperpose_data::bop::{self, BopOptions};
//! use std::fs;
//!
//! let root = tempfile::tempdir().unwrap();
//! fs::create_dir_all(root.path().join("models")).unwrap();
//! fs::write(root.path().join("models/models_info.json"), r#"{
//!   "5": {"diameter": 100.0, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
//! }"#).unwrap();
//! let scene = root.path().join("test/000001");
//! fs::create_dir_all(scene.join("rgb")).unwrap();
//! image::RgbImage::new(64, 48).save(scene.join("rgb/000000.png")).unwrap();
//! fs::write(scene.join("scene_gt.json"), r#"{
//!   "0": [{"cam_R_m2c": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], "cam_t_m2c": [0.0, 0.0, 500.0], "obj_id": 5}]
//! }"#).unwrap();
//! fs::write(scene.join("scene_gt_info.json"), r#"{
//!   "0": [{"bbox_obj": [8, 4, 30, 20], "bbox_visib": [10, 4, 28, 20], "visib_fract": 0.9}]
//! }"#).unwrap();
//!
//! let found = bop::instances(root.path(), "test", &BopOptions::default()).unwrap();
//! assert_eq!(found.len(), 1);
//! assert_eq!(found[0].object, "obj_000005");
//! assert_eq!(found[0].bbox, Some([10.0, 4.0, 38.0, 24.0]));
//! assert_eq!(found[0].equivalent().len(), 360); // the circle about z, in 1° steps
//! assert_eq!(found[0].load(32).unwrap().dimensions(), (32, 32));
//! ```

use std::collections::{BTreeMap, BTreeSet};
use std::fs;
use std::io::ErrorKind;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use nalgebra::Rotation3;
use rayon::prelude::*;
use serde_json::Value;

use crate::error::{DataError, Location};
use crate::objects::{
    bop_symmetries, bop_symmetry_fields, check_bbox, contained_path, numbers, rotation_from_rows, ObjectInstance,
};

/// What to read of a BOP split.
#[derive(Debug, Clone, PartialEq)]
pub struct BopOptions {
    /// The object ids to keep; empty: all of them.
    pub objects: Vec<u32>,
    /// Instances whose `visib_fract` (visible fraction of the silhouette) is below this are
    /// skipped (default 0.1, the BOP challenge's threshold for a target to count).
    pub min_visib_fract: f64,
    /// The step, in degrees, at which continuous symmetries are sampled (default 1°, as SYMSOL).
    pub symmetry_step_deg: f64,
    /// `models_info.json` to read symmetries from; `None`: the dataset's own
    /// ([`models_info_path`]).
    pub models_info: Option<PathBuf>,
}

impl Default for BopOptions {
    fn default() -> BopOptions {
        BopOptions { objects: Vec::new(), min_visib_fract: 0.1, symmetry_step_deg: 1.0, models_info: None }
    }
}

/// The name of object `obj_id`: BOP's model file stem, `obj_000005` for 5.
pub fn object_name(obj_id: u32) -> String {
    format!("obj_{obj_id:06}")
}

/// The folders under the dataset root where `models_info.json` is looked for, in order (T-LESS
/// has no `models/`, only `models_cad/`, `models_eval/` and `models_reconst/`; their symmetries
/// are the same).
pub const MODELS_INFO_DIRS: [&str; 4] = ["models", "models_eval", "models_cad", "models_reconst"];

/// Which folders HyperPose's generic split names stand for, in order of preference:
/// `train` → `train_pbr`, `train_real`, `train`, `train_primesense`, `train_render_reconst`,
/// `train_synt`; `test` → `test`, `test_primesense`, `test_kinect`, `test_canon`. Any other
/// name (`train_pbr`, `val`, `test_primesense`, …) is the folder of that name.
pub fn split_candidates(split: &str) -> Vec<String> {
    let names: &[&str] = match split {
        "train" => &["train_pbr", "train_real", "train", "train_primesense", "train_render_reconst", "train_synt"],
        "test" => &["test", "test_primesense", "test_kinect", "test_canon"],
        other => return vec![other.to_string()],
    };
    names.iter().map(|s| s.to_string()).collect()
}

/// Whether `name` is a BOP scene folder name (6 decimal digits), and its id.
fn scene_id(name: &str) -> Option<u32> {
    (name.len() == 6 && name.bytes().all(|b| b.is_ascii_digit())).then(|| name.parse().ok()).flatten()
}

/// The scene folders of a split, by id.
fn scene_dirs(dir: &Path) -> Result<Vec<(u32, PathBuf)>, DataError> {
    let mut out = Vec::new();
    for entry in fs::read_dir(dir).map_err(|e| DataError::io(dir, e))? {
        let entry = entry.map_err(|e| DataError::io(dir, e))?;
        if let Some(id) = entry.file_name().to_str().and_then(scene_id) {
            if entry.path().is_dir() {
                out.push((id, entry.path()));
            }
        }
    }
    out.sort();
    Ok(out)
}

/// A split folder: one with a 6-digit scene folder holding `scene_gt.json` or `scene_camera.json`.
fn is_split_dir(dir: &Path) -> bool {
    scene_dirs(dir).is_ok_and(|scenes| {
        scenes.iter().any(|(_, s)| s.join("scene_gt.json").is_file() || s.join("scene_camera.json").is_file())
    })
}

/// The dataset root and the split folder for `split` ([`split_candidates`]) under `path`.
///
/// `path` is either the dataset root (`/data/tless`) or a split folder itself
/// (`/data/tless/test_primesense`: a folder of 6-digit scene folders with `scene_gt.json` or
/// `scene_camera.json`), whose parent is then the root and `split` is not consulted. When no
/// folder matches, the error lists the split folders that are there.
pub fn find_split(path: &Path, split: &str) -> Result<(PathBuf, PathBuf), DataError> {
    fs::metadata(path).map_err(|e| DataError::io(path, e))?;
    if is_split_dir(path) {
        let root = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
        return Ok((root.to_path_buf(), path.to_path_buf()));
    }
    let candidates = split_candidates(split);
    for name in &candidates {
        let dir = contained_path(path, name, &Location::file(path))
            .map_err(|_| DataError::Config(format!("split '{split}' is not a folder name")))?;
        if dir.is_dir() {
            return Ok((path.to_path_buf(), dir));
        }
    }
    let mut found = Vec::new();
    if let Ok(entries) = fs::read_dir(path) {
        for entry in entries.flatten() {
            if entry.path().is_dir() && is_split_dir(&entry.path()) {
                found.push(entry.file_name().to_string_lossy().into_owned());
            }
        }
    }
    found.sort();
    let found = if found.is_empty() {
        "no BOP split folders (folders of 6-digit scene folders) are there".to_string()
    } else {
        format!("split folders found: {}", found.join(", "))
    };
    Err(DataError::MissingSplit {
        path: path.to_path_buf(),
        split: split.to_string(),
        detail: format!("looked for {}; {found}", candidates.join(", ")),
    })
}

/// The `models_info.json` a dataset's symmetries come from: `options.models_info` when given,
/// else the first of [`MODELS_INFO_DIRS`] under `root` that has one.
pub fn models_info_path(root: &Path, options: &BopOptions) -> Result<PathBuf, DataError> {
    if let Some(p) = &options.models_info {
        return Ok(p.clone());
    }
    for dir in MODELS_INFO_DIRS {
        let p = root.join(dir).join("models_info.json");
        if p.is_file() {
            return Ok(p);
        }
    }
    Err(DataError::format(
        Location::file(root.join("models/models_info.json")),
        format!(
            "missing (also looked in {}/): BOP datasets list their objects and symmetries there; \
             give the file explicitly if it is elsewhere",
            MODELS_INFO_DIRS[1..].join("/, ")
        ),
    ))
}

/// A JSON file, parsed.
fn read_json(path: &Path) -> Result<Value, DataError> {
    let text = fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| DataError::format(Location::file(path), format!("invalid JSON: {e}")))
}

/// A JSON object keyed by ids written as decimal strings (`"0"`, `"12"`), by id.
fn read_keyed(path: &Path, what: &str) -> Result<BTreeMap<u32, Value>, DataError> {
    let Value::Object(map) = read_json(path)? else {
        return Err(DataError::format(Location::file(path), format!("expected an object keyed by {what}")));
    };
    let mut out = BTreeMap::new();
    for (k, v) in map {
        let id = k.trim().parse::<u32>().map_err(|_| {
            DataError::format(Location::file(path), format!("key '{k}' is not {what} (a non-negative integer)"))
        })?;
        if out.insert(id, v).is_some() {
            return Err(DataError::format(Location::file(path), format!("{what} {id} is listed twice")));
        }
    }
    Ok(out)
}

/// Prefixes an error's detail with `context` (`object 5`, `image 3, instance 1`).
fn within(e: DataError, context: &str) -> DataError {
    match e {
        DataError::Format { at, detail } => DataError::Format { at, detail: format!("{context}: {detail}") },
        DataError::NotRotation { at, detail } => DataError::NotRotation { at, detail: format!("{context}: {detail}") },
        other => other,
    }
}

/// The symmetry group of every object of a `models_info.json`, by object id, identity first:
/// `symmetries_discrete` as given and `symmetries_continuous` sampled every `step_deg` degrees,
/// combined as [`bop_symmetries`] describes. An object with neither has just the identity.
pub fn read_models_info(path: &Path, step_deg: f64) -> Result<BTreeMap<u32, Vec<Rotation3<f64>>>, DataError> {
    if !(step_deg > 0.0 && step_deg <= 180.0) {
        return Err(DataError::Config(format!("symmetry step {step_deg}° is not in (0, 180]")));
    }
    let at = Location::file(path);
    let mut out = BTreeMap::new();
    for (id, entry) in read_keyed(path, "an object id")? {
        let context = format!("object {id}");
        let Value::Object(map) = &entry else {
            return Err(DataError::format(at, format!("{context}: expected an object (diameter, symmetries, …)")));
        };
        let (discrete, continuous) = bop_symmetry_fields(map, &at).map_err(|e| within(e, &context))?;
        let group = bop_symmetries(&discrete, &continuous, step_deg, &at).map_err(|e| within(e, &context))?;
        out.insert(id, group);
    }
    if out.is_empty() {
        return Err(DataError::format(at, "lists no objects"));
    }
    Ok(out)
}

/// One kept instance of a BOP split, before its equivalent rotations are expanded (see
/// [`BopIndex`]).
#[derive(Debug, Clone, PartialEq)]
pub struct BopInstance {
    /// The image file (inside the split folder, checked to exist).
    pub image: PathBuf,
    /// The scene id (the scene folder's name).
    pub scene_id: u32,
    /// The image id (the key in `scene_gt.json`).
    pub image_id: u32,
    /// The position in the image's `scene_gt.json` list.
    pub index: usize,
    /// The object id (`obj_id`).
    pub obj_id: u32,
    /// `bbox_visib` as `[x0, y0, x1, y1]` in pixel edges, checked to lie inside the image.
    pub bbox: [f64; 4],
    /// `cam_R_m2c`: model to camera.
    pub rotation: Rotation3<f64>,
    /// `visib_fract`: the visible fraction of the object's silhouette.
    pub visib_fract: f64,
    /// The image's `scene_gt.json`.
    pub scene_gt: PathBuf,
}

/// The kept instances of a BOP split with the symmetry group of each object, kept apart so that
/// a large split does not hold every instance's equivalent rotations at once (360 per instance
/// of an object with a continuous symmetry at 1°, 72 bytes each).
#[derive(Debug, Clone)]
pub struct BopIndex {
    /// The dataset root.
    pub root: PathBuf,
    /// The split folder.
    pub split_dir: PathBuf,
    /// The `models_info.json` read.
    pub models_info: PathBuf,
    /// Every object's symmetry group (identity first), by object id, shared by its instances.
    pub groups: BTreeMap<u32, Arc<[Rotation3<f64>]>>,
    /// The kept instances: scenes in id order, images in id order, instances in list order.
    pub instances: Vec<BopInstance>,
}

impl BopIndex {
    /// `instance` as an [`ObjectInstance`]: named [`object_name`], its equivalents `R·S` for
    /// every `S` of its object's group, located at its `scene_gt.json` with the image id as the
    /// record.
    pub fn object_instance(&self, instance: &BopInstance) -> ObjectInstance {
        let symmetry = match self.groups.get(&instance.obj_id) {
            Some(g) => g.clone(),
            None => Arc::from(vec![Rotation3::identity()]),
        };
        ObjectInstance {
            image: instance.image.clone(),
            bbox: Some(instance.bbox),
            object: object_name(instance.obj_id),
            rotation: instance.rotation,
            symmetry,
            own_equivalent: None,
            at: Location::record(&instance.scene_gt, u64::from(instance.image_id)),
        }
    }

    /// Every kept instance as an [`ObjectInstance`], in index order.
    pub fn object_instances(&self) -> Vec<ObjectInstance> {
        self.instances.iter().map(|i| self.object_instance(i)).collect()
    }

    /// How many instances of each object were kept, by object name.
    pub fn counts(&self) -> BTreeMap<String, usize> {
        let mut out = BTreeMap::new();
        for i in &self.instances {
            *out.entry(object_name(i.obj_id)).or_insert(0) += 1;
        }
        out
    }
}

/// Indexes split `split` of the BOP dataset at `path` ([`find_split`]): reads
/// `models_info.json` ([`models_info_path`]) and every scene's `scene_gt.json` and
/// `scene_gt_info.json`, keeps the instances that pass `options` (module docs) and checks, for
/// every image with a kept instance, that its file exists (`rgb/` or else `gray/`,
/// `{im_id:06}` with `.png`, `.jpg`, `.jpeg` or `.tif`) and that each kept box lies inside it
/// (only the image header is read). Every annotation entry is checked, kept or not: `obj_id`
/// listed in `models_info.json`, `cam_R_m2c` a rotation, `visib_fract` and `bbox_visib` present,
/// and the two files listing the same images with the same number of instances each.
pub fn index(path: &Path, split: &str, options: &BopOptions) -> Result<BopIndex, DataError> {
    if !options.min_visib_fract.is_finite() {
        return Err(DataError::Config(format!("min_visib_fract {} is not a number", options.min_visib_fract)));
    }
    let (root, split_dir) = find_split(path, split)?;
    let models_info = models_info_path(&root, options)?;
    let groups = read_models_info(&models_info, options.symmetry_step_deg)?;
    for id in &options.objects {
        if !groups.contains_key(id) {
            let known: Vec<String> = groups.keys().map(u32::to_string).collect();
            return Err(DataError::Config(format!(
                "object {id} is not in {} (objects: {})",
                models_info.display(),
                known.join(", ")
            )));
        }
    }
    let scenes = scene_dirs(&split_dir)?;
    if scenes.is_empty() {
        return Err(DataError::MissingSplit {
            path: root,
            split: split.to_string(),
            detail: format!("{} has no scene folders (6-digit names)", split_dir.display()),
        });
    }
    let keep: BTreeSet<u32> = options.objects.iter().copied().collect();
    let ctx = SceneContext { split_dir: &split_dir, models_info: &models_info, groups: &groups, keep: &keep, options };
    let per_scene: Vec<Result<Vec<BopInstance>, DataError>> =
        scenes.par_iter().map(|(id, dir)| ctx.read_scene(*id, dir)).collect();
    let mut instances = Vec::new();
    for scene in per_scene {
        instances.extend(scene?);
    }
    let groups = groups.into_iter().map(|(id, g)| (id, Arc::from(g))).collect();
    Ok(BopIndex { root, split_dir, models_info, groups, instances })
}

/// Every kept instance of split `split` of the BOP dataset at `path` as an [`ObjectInstance`]
/// (scenes in id order, images in id order, instances in list order); see [`index`] for what is
/// read and checked. No pixels are decoded: [`ObjectInstance::load`] does that.
pub fn instances(path: &Path, split: &str, options: &BopOptions) -> Result<Vec<ObjectInstance>, DataError> {
    Ok(index(path, split, options)?.object_instances())
}

/// How many instances of each object [`instances`] would yield, by object name (for
/// `data stats`).
pub fn count_objects(path: &Path, split: &str, options: &BopOptions) -> Result<BTreeMap<String, usize>, DataError> {
    Ok(index(path, split, options)?.counts())
}

/// What every scene of a split is read against.
struct SceneContext<'a> {
    split_dir: &'a Path,
    models_info: &'a Path,
    groups: &'a BTreeMap<u32, Vec<Rotation3<f64>>>,
    keep: &'a BTreeSet<u32>,
    options: &'a BopOptions,
}

/// A parsed and checked annotation entry of one image.
struct Entry {
    obj_id: u32,
    rotation: Rotation3<f64>,
    visib_fract: f64,
    bbox: [f64; 4],
    bbox_xywh: [f64; 4],
}

impl SceneContext<'_> {
    fn read_scene(&self, scene_id: u32, dir: &Path) -> Result<Vec<BopInstance>, DataError> {
        let gt_path = dir.join("scene_gt.json");
        let info_path = dir.join("scene_gt_info.json");
        let require = |p: &Path, what: &str| match fs::metadata(p) {
            Ok(_) => Ok(()),
            Err(e) if e.kind() == ErrorKind::NotFound => {
                Err(DataError::format(Location::file(p), format!("missing: {what}")))
            }
            Err(e) => Err(DataError::io(p, e)),
        };
        require(&gt_path, "the scene has no ground truth (some BOP test splits are published without it)")?;
        require(
            &info_path,
            "it holds the boxes and visible fractions (the BOP toolkit's scripts/calc_gt_info.py writes it)",
        )?;
        let gt = read_keyed(&gt_path, "an image id")?;
        let info = read_keyed(&info_path, "an image id")?;
        if let Some(id) = gt.keys().find(|id| !info.contains_key(id)) {
            return Err(DataError::format(
                Location::file(&info_path),
                format!("image {id} of scene_gt.json is not listed"),
            ));
        }
        if let Some(id) = info.keys().find(|id| !gt.contains_key(id)) {
            return Err(DataError::format(
                Location::file(&gt_path),
                format!("image {id} of scene_gt_info.json is not listed"),
            ));
        }
        let mut images = ImageFiles { split_dir: self.split_dir, scene_id, scene_dir: dir, modality: None, ext: 0 };
        let mut out = Vec::new();
        for (&image_id, gts) in &gt {
            let entries = self.read_image(image_id, gts, &info[&image_id], &gt_path, &info_path)?;
            let kept: Vec<(usize, Entry)> = entries
                .into_iter()
                .enumerate()
                .filter(|(_, e)| {
                    (self.keep.is_empty() || self.keep.contains(&e.obj_id))
                        && e.visib_fract >= self.options.min_visib_fract
                        && e.bbox_xywh[2] > 0.0
                        && e.bbox_xywh[3] > 0.0
                })
                .collect();
            if kept.is_empty() {
                continue;
            }
            let (image, width, height) = images.find(image_id, &gt_path)?;
            for (index, e) in kept {
                check_bbox(e.bbox, width, height).map_err(|msg| {
                    DataError::format(
                        Location::file(&info_path),
                        format!(
                            "image {image_id}, instance {index}: bbox_visib {:?} as [x0, y0, x1, y1]: {msg}",
                            e.bbox_xywh
                        ),
                    )
                })?;
                out.push(BopInstance {
                    image: image.clone(),
                    scene_id,
                    image_id,
                    index,
                    obj_id: e.obj_id,
                    bbox: e.bbox,
                    rotation: e.rotation,
                    visib_fract: e.visib_fract,
                    scene_gt: gt_path.clone(),
                });
            }
        }
        Ok(out)
    }

    /// The checked entries of one image, from its `scene_gt.json` and `scene_gt_info.json` lists.
    fn read_image(
        &self,
        image_id: u32,
        gts: &Value,
        infos: &Value,
        gt_path: &Path,
        info_path: &Path,
    ) -> Result<Vec<Entry>, DataError> {
        let gt_at = Location::file(gt_path);
        let info_at = Location::file(info_path);
        let gts = gts.as_array().ok_or_else(|| {
            DataError::format(
                gt_at.clone(),
                format!("image {image_id}: expected a list of {{cam_R_m2c, cam_t_m2c, obj_id}}"),
            )
        })?;
        let infos = infos.as_array().ok_or_else(|| {
            DataError::format(
                info_at.clone(),
                format!("image {image_id}: expected a list of {{bbox_visib, visib_fract, …}}"),
            )
        })?;
        if gts.len() != infos.len() {
            return Err(DataError::format(
                info_at,
                format!("image {image_id}: {} entries, but scene_gt.json lists {} instances", infos.len(), gts.len()),
            ));
        }
        let mut out = Vec::with_capacity(gts.len());
        for (k, (g, i)) in gts.iter().zip(infos).enumerate() {
            let context = format!("image {image_id}, instance {k}");
            let obj_id =
                g.get("obj_id").and_then(Value::as_u64).and_then(|v| u32::try_from(v).ok()).ok_or_else(|| {
                    DataError::format(gt_at.clone(), format!("{context}: obj_id is not a non-negative integer"))
                })?;
            if !self.groups.contains_key(&obj_id) {
                return Err(DataError::format(
                    gt_at,
                    format!("{context}: obj_id {obj_id} is not in {}", self.models_info.display()),
                ));
            }
            let rows = g.get("cam_R_m2c").and_then(numbers::<9>).ok_or_else(|| {
                DataError::format(gt_at.clone(), format!("{context}: cam_R_m2c is not 9 numbers (a row-major 3×3)"))
            })?;
            let rotation =
                rotation_from_rows(&rows, &gt_at).map_err(|e| within(e, &format!("{context}: cam_R_m2c")))?;
            let visib_fract = i
                .get("visib_fract")
                .and_then(Value::as_f64)
                .ok_or_else(|| DataError::format(info_at.clone(), format!("{context}: visib_fract is not a number")))?;
            let bbox_xywh = i.get("bbox_visib").and_then(numbers::<4>).ok_or_else(|| {
                DataError::format(info_at.clone(), format!("{context}: bbox_visib is not 4 numbers [x, y, w, h]"))
            })?;
            let [x, y, w, h] = bbox_xywh;
            out.push(Entry { obj_id, rotation, visib_fract, bbox: [x, y, x + w, y + h], bbox_xywh });
        }
        Ok(out)
    }
}

/// The image files of one scene.
struct ImageFiles<'a> {
    split_dir: &'a Path,
    scene_id: u32,
    scene_dir: &'a Path,
    /// `rgb` or `gray`, once looked up.
    modality: Option<&'static str>,
    /// The index in [`IMAGE_EXTENSIONS`] found last (tried first next time).
    ext: usize,
}

/// The image file extensions tried, in order.
const IMAGE_EXTENSIONS: [&str; 4] = ["png", "jpg", "jpeg", "tif"];

impl ImageFiles<'_> {
    /// The file of image `image_id` and its width and height (from its header).
    fn find(&mut self, image_id: u32, gt_path: &Path) -> Result<(PathBuf, u32, u32), DataError> {
        let modality = match self.modality {
            Some(m) => m,
            None => {
                let m = ["rgb", "gray"].into_iter().find(|m| self.scene_dir.join(m).is_dir()).ok_or_else(|| {
                    DataError::format(
                        Location::file(self.scene_dir),
                        format!("image {image_id} of scene_gt.json: the scene has neither rgb/ nor gray/"),
                    )
                })?;
                self.modality = Some(m);
                m
            }
        };
        let order = std::iter::once(self.ext).chain((0..IMAGE_EXTENSIONS.len()).filter(|&i| i != self.ext));
        let mut first = None;
        for i in order {
            let relative = format!("{:06}/{modality}/{image_id:06}.{}", self.scene_id, IMAGE_EXTENSIONS[i]);
            let path = contained_path(self.split_dir, &relative, &Location::file(gt_path))?;
            let reader = match image::ImageReader::open(&path) {
                Ok(r) => r,
                Err(e) if e.kind() == ErrorKind::NotFound => {
                    first.get_or_insert(path);
                    continue;
                }
                Err(e) => return Err(DataError::io(&path, e)),
            };
            let reader = reader.with_guessed_format().map_err(|e| DataError::io(&path, e))?;
            let (w, h) = reader
                .into_dimensions()
                .map_err(|e| DataError::Image { at: Location::file(&path), detail: e.to_string() })?;
            self.ext = i;
            return Ok((path, w, h));
        }
        let path = first.unwrap_or_else(|| self.scene_dir.join(modality));
        Err(DataError::format(
            Location::file(path),
            format!(
                "missing: the image of image {image_id} in {} (also tried .{})",
                gt_path.display(),
                IMAGE_EXTENSIONS.iter().filter(|e| **e != "png").copied().collect::<Vec<_>>().join(", .")
            ),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_and_split_mapping() {
        assert_eq!(object_name(5), "obj_000005");
        assert_eq!(object_name(123456), "obj_123456");
        assert_eq!(split_candidates("train")[0], "train_pbr");
        assert_eq!(split_candidates("test")[1], "test_primesense");
        assert_eq!(split_candidates("val_kinect"), vec!["val_kinect".to_string()]);
        assert_eq!(scene_id("000012"), Some(12));
        assert_eq!(scene_id("00012"), None);
        assert_eq!(scene_id("00001a"), None);
        assert_eq!(scene_id("+00001"), None);
    }

    #[test]
    fn context_is_prefixed_to_content_errors_only() {
        let e = within(DataError::format(Location::file("a.json"), "bad"), "object 3");
        assert_eq!(e.to_string(), "a.json: object 3: bad");
        let e = within(DataError::NotRotation { at: Location::file("a.json"), detail: "det -1".into() }, "x");
        assert_eq!(e.to_string(), "a.json: not a rotation: x: det -1");
        let e = within(DataError::Config("c".into()), "x");
        assert_eq!(e.to_string(), "invalid request: c");
    }
}
