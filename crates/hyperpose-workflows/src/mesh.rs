//! `hyperpose render --mesh`: render your own objects from their CAD meshes into the folder
//! format (`annotations.jsonl`, `objects.json`, `images/`), with each object's symmetry found
//! from its geometry and colours or given, so that `train`, `eval`, `predict` and `data` read it
//! as any folder dataset and score against every equivalent rotation.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{anyhow, bail, Context, Result};
use hyperpose_data::objects::{named_symmetry, parse_symmetry, SYMMETRY_NAMES};
use hyperpose_data::Location;
use hyperpose_mesh::symmetry::{find_symmetry, MeshSymmetry, SymmetryKind, SymmetryOptions};
use hyperpose_mesh::Mesh;
use hyperpose_render::{example_rng, Background, MeshRenderer, Randomization, RenderOptions};
use nalgebra::Rotation3;
use rayon::prelude::*;
use serde_json::{json, Map, Value};

/// What `hyperpose render --mesh` writes ([`MeshRenderRequest::new`] gives its defaults).
#[derive(Debug, Clone)]
pub struct MeshRenderRequest {
    /// Mesh files (.ply, .obj); each is one object, named after its file stem.
    pub meshes: Vec<PathBuf>,
    /// A BOP dataset folder (or its `models/` folder): every `obj_XXXXXX.ply` with the symmetry
    /// its `models_info.json` declares (the found one is reported beside it).
    pub bop: Option<PathBuf>,
    /// `auto` (found from the mesh), `none`, a name (`cyclic:N`, `dihedral:N`, `tet`, `cube`,
    /// `icosa`, `cone`, `cyl`, … about the mesh's own z through its centroid) or a JSON file: one
    /// symmetry for every mesh, or an object mapping object names to symmetries.
    pub symmetry: String,
    /// Tolerance of the symmetry search, a fraction of the mesh's diameter.
    pub tolerance: f64,
    /// Training images per object.
    pub train: usize,
    /// Test images per object.
    pub test: usize,
    /// Image side in pixels (32 to 256).
    pub size: u32,
    /// Image i of an object is a pure function of (seed, object name, i).
    pub seed: u64,
    /// The dataset folder to create; it must not exist.
    pub out: PathBuf,
    /// Samples per pixel along each axis.
    pub supersample: u32,
    /// The per-image randomisation (background, light, placement, blur, noise).
    pub randomization: Randomization,
    /// Progress bar and summary on stderr.
    pub progress: bool,
}

impl MeshRenderRequest {
    /// SYMSOL's look and sizes for a folder of `out`: 1000 training and 100 test images per
    /// object at 64², the symmetry found, no randomisation.
    pub fn new(out: impl Into<PathBuf>) -> MeshRenderRequest {
        MeshRenderRequest {
            meshes: Vec::new(),
            bop: None,
            symmetry: "auto".into(),
            tolerance: SymmetryOptions::default().tolerance,
            train: 1000,
            test: 100,
            size: 64,
            seed: 0,
            out: out.into(),
            supersample: 3,
            randomization: Randomization::none(),
            progress: false,
        }
    }
}

/// One object as rendered: its name, file, group and where that came from.
#[derive(Debug, Clone)]
pub struct RenderedObject {
    /// The object's name (the file stem).
    pub name: String,
    /// The mesh file.
    pub mesh: PathBuf,
    /// Vertices and triangles.
    pub vertices: usize,
    /// Triangles after fanning polygons.
    pub triangles: usize,
    /// The group the annotations use, identity first.
    pub symmetry: Vec<Rotation3<f64>>,
    /// One line on it: `D6, 12 rotations (found)`.
    pub description: String,
    /// What the search found (also when the symmetry was given), and how long it took.
    pub found: (MeshSymmetry, f64),
    /// Where a declared (BOP) or given symmetry and the found one disagree, why.
    pub disagreement: Option<String>,
}

/// What [`render_meshes`] wrote.
#[derive(Debug, Clone)]
pub struct MeshRenderSummary {
    /// The dataset folder.
    pub dir: PathBuf,
    /// Each object.
    pub objects: Vec<RenderedObject>,
    /// Images written.
    pub images: u64,
    /// Seconds spent rendering and writing the images.
    pub seconds: f64,
}

/// Test image `i` of an object is example `TEST_OFFSET + i` of its generator, training image `i`
/// example `i`.
pub const TEST_OFFSET: u64 = 1_000_000;

/// The image sides `render --mesh` accepts.
pub const MESH_SIZES: std::ops::RangeInclusive<u32> = 32..=256;

/// Reads the meshes, settles each object's symmetry, renders on all cores and writes the folder
/// atomically (built beside `out`, renamed when complete; nothing is left in `out` on error).
pub fn render_meshes(req: &MeshRenderRequest) -> Result<MeshRenderSummary> {
    if !MESH_SIZES.contains(&req.size) {
        bail!("--size {}: must be between {} and {}", req.size, MESH_SIZES.start(), MESH_SIZES.end());
    }
    if req.train + req.test == 0 {
        bail!("--train and --test are both 0: nothing to render");
    }
    // Test image i draws from index TEST_OFFSET + i: more training images would repeat them.
    if req.train as u64 > TEST_OFFSET || req.test as u64 > TEST_OFFSET {
        bail!("--train {} / --test {}: at most {TEST_OFFSET} images per object and split", req.train, req.test);
    }
    req.randomization.validate()?;
    if req.out.exists() {
        bail!("{}: already exists; remove it or choose another --out", req.out.display());
    }
    let mut sources: Vec<(String, PathBuf, Option<Value>)> = Vec::new();
    for path in &req.meshes {
        let name = path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .filter(|s| !s.is_empty())
            .ok_or_else(|| anyhow!("{}: a mesh file needs a name", path.display()))?;
        sources.push((name, path.clone(), None));
    }
    if let Some(bop) = &req.bop {
        sources.extend(bop_models(bop)?);
    }
    if sources.is_empty() {
        bail!("no meshes: give --mesh FILE (one or more) or --bop DIR");
    }
    let mut seen = BTreeMap::new();
    for (name, path, _) in &sources {
        if let Some(other) = seen.insert(name.clone(), path.clone()) {
            bail!(
                "two meshes are both named '{name}' ({} and {}): object names come from file names",
                other.display(),
                path.display()
            );
        }
    }
    let given = given_symmetry(&req.symmetry)?;
    let options = SymmetryOptions { tolerance: req.tolerance, ..SymmetryOptions::default() };

    let mut objects = Vec::new();
    let mut renderers = Vec::new();
    for (name, path, declared) in sources {
        let mesh = hyperpose_mesh::read_mesh(&path)?;
        let object = settle_symmetry(&name, &path, &mesh, declared.as_ref(), &given, &options)?;
        if let (true, Some(d)) = (req.progress, &object.disagreement) {
            eprintln!("warning: {name}: {d}");
        }
        let renderer =
            MeshRenderer::new(&mesh, RenderOptions { supersample: req.supersample, ..RenderOptions::default() })
                .map_err(|e| anyhow!("{}: {e}", path.display()))?;
        renderers.push(renderer);
        objects.push(object);
    }

    let parent = req.out.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
    let stem = req.out.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "dataset".into());
    let tmp = tempfile::Builder::new()
        .prefix(&format!(".{stem}-partial-"))
        .tempdir_in(parent)
        .with_context(|| format!("creating a folder in {}", parent.display()))?;

    let start = Instant::now();
    let total = ((req.train + req.test) * objects.len()) as u64;
    let bar = hyperpose_io::progress_bar(Some(total as usize), "images", !req.progress);
    let done = AtomicU64::new(0);
    let mut jsonl = String::new();
    for (split, count, offset) in [("test", req.test, TEST_OFFSET), ("train", req.train, 0)] {
        if count == 0 {
            continue;
        }
        let dir = tmp.path().join("images").join(split);
        fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let items: Vec<(usize, u64)> =
            (0..objects.len()).flat_map(|o| (0..count as u64).map(move |i| (o, i))).collect();
        for block in items.chunks(256) {
            let lines: Vec<String> = block
                .par_iter()
                .map(|&(o, i)| -> Result<String> {
                    let name = &objects[o].name;
                    let mut rng = example_rng(req.seed, name, offset + i);
                    let rotation = so3_grid::uniform_rotation(&mut rng);
                    let view = req.randomization.draw(req.size, &mut rng);
                    let img = renderers[o].render(&rotation, &view);
                    let rel = format!("images/{split}/{name}_{i:05}.png");
                    let path = tmp.path().join(&rel);
                    img.save(&path).with_context(|| format!("writing {}", path.display()))?;
                    bar.inc(1);
                    done.fetch_add(1, Ordering::Relaxed);
                    let m = so3_grid::to_row_major(&rotation);
                    Ok(json!({"image": rel, "object": name, "split": split, "rotation": {"matrix": m}}).to_string())
                })
                .collect::<Result<_>>()?;
            for line in lines {
                jsonl.push_str(&line);
                jsonl.push('\n');
            }
        }
    }
    bar.finish_and_clear();
    let seconds = start.elapsed().as_secs_f64();

    let mut map = Map::new();
    for o in &objects {
        let mut entry = Map::new();
        entry.insert(
            "symmetry".into(),
            json!({ "rotations": o.symmetry.iter().map(so3_grid::to_row_major).collect::<Vec<_>>() }),
        );
        entry.insert("description".into(), json!(o.description));
        entry.insert("mesh".into(), json!(o.mesh.display().to_string()));
        entry.insert("found".into(), json!(o.found.0.describe()));
        entry.insert("search_seconds".into(), json!(o.found.1));
        if let Some(d) = &o.disagreement {
            entry.insert("disagreement".into(), json!(d));
        }
        map.insert(o.name.clone(), Value::Object(entry));
    }
    let objects_json = serde_json::to_string_pretty(&Value::Object(map))?;
    hyperpose_io::write_atomic(&tmp.path().join("objects.json"), objects_json.as_bytes())
        .with_context(|| "writing objects.json")?;
    hyperpose_io::write_atomic(&tmp.path().join("annotations.jsonl"), jsonl.as_bytes())
        .with_context(|| "writing annotations.jsonl")?;
    let kept = tmp.keep();
    fs::rename(&kept, &req.out).with_context(|| format!("moving the finished folder to {}", req.out.display()))?;
    if req.progress {
        eprintln!(
            "wrote {} images of {} objects to {} in {seconds:.1} s",
            done.load(Ordering::Relaxed),
            objects.len(),
            req.out.display()
        );
    }
    Ok(MeshRenderSummary { dir: req.out.clone(), objects, images: done.into_inner(), seconds })
}

/// `--symmetry` before any mesh is read: a value in `objects.json`'s forms, with where it came
/// from for error messages.
enum Given {
    Auto,
    All(Value, PathBuf),
    PerObject(Map<String, Value>, PathBuf),
}

/// An `objects.json` entry's symmetry: the value itself, or its `"symmetry"` field.
fn unwrap_symmetry(v: Value) -> Value {
    match v {
        Value::Object(mut m) if m.contains_key("symmetry") => m.remove("symmetry").unwrap_or(Value::Null),
        other => other,
    }
}

fn given_symmetry(spec: &str) -> Result<Given> {
    if spec == "auto" {
        return Ok(Given::Auto);
    }
    if spec.ends_with(".json") {
        let path = PathBuf::from(spec);
        let text = fs::read_to_string(&path).map_err(|e| anyhow!("--symmetry {spec}: {e}"))?;
        let value: Value =
            serde_json::from_str(&text).map_err(|e| anyhow!("--symmetry {spec}: not valid JSON: {e}"))?;
        let value = unwrap_symmetry(value);
        return Ok(match value {
            Value::Object(m)
                if !m.contains_key("rotations")
                    && !m.contains_key("symmetries_discrete")
                    && !m.contains_key("symmetries_continuous") =>
            {
                Given::PerObject(m, path)
            }
            v => Given::All(v, path),
        });
    }
    if named_symmetry(spec).is_none() {
        bail!("--symmetry {spec}: expected auto, a JSON file or one of {SYMMETRY_NAMES}");
    }
    Ok(Given::All(Value::String(spec.into()), PathBuf::from("--symmetry")))
}

/// The object's group: the given or declared one (checked against the search), or the found one.
fn settle_symmetry(
    name: &str,
    path: &Path,
    mesh: &Mesh,
    declared: Option<&Value>,
    given: &Given,
    options: &SymmetryOptions,
) -> Result<RenderedObject> {
    let (spec, source_file) =
        match given {
            Given::Auto => (declared.cloned(), path.to_path_buf()),
            Given::All(v, file) => (Some(v.clone()), file.clone()),
            Given::PerObject(m, file) => (
                Some(unwrap_symmetry(m.get(name).cloned().ok_or_else(|| {
                    anyhow!("{}: does not list object '{name}' ({})", file.display(), path.display())
                })?)),
                file.clone(),
            ),
        };
    let start = Instant::now();
    let found = find_symmetry(mesh, options).map_err(|e| anyhow!("{}: {e}", path.display()))?;
    let found = (found, start.elapsed().as_secs_f64());
    let source = if matches!(given, Given::Auto) { "declared" } else { "given" };
    let (symmetry, description, disagreement) = match spec {
        None => (found.0.elements.clone(), format!("{} (found)", found.0.describe()), None),
        Some(v) => {
            let group =
                parse_symmetry(&v, &Location::file(&source_file)).map_err(|e| anyhow!("object '{name}': {e}"))?;
            let disagreement = compare(&group, &found.0, source);
            let size = match group.len() {
                1 => "none".to_string(),
                n => format!("{n} rotations"),
            };
            (group.clone(), format!("{size} ({source})"), disagreement)
        }
    };
    Ok(RenderedObject {
        name: name.into(),
        mesh: path.to_path_buf(),
        vertices: mesh.positions.len(),
        triangles: mesh.triangles.len(),
        symmetry,
        description,
        found,
        disagreement,
    })
}

/// Why `group` and the found symmetry differ, if they do (orders, or an element of one more
/// than 2° from every element of the other).
fn compare(group: &[Rotation3<f64>], found: &MeshSymmetry, source: &str) -> Option<String> {
    let near = |a: &Rotation3<f64>, set: &[Rotation3<f64>]| {
        set.iter().any(|b| so3_grid::geodesic_distance(a, b) < 2f64.to_radians())
    };
    let continuous = matches!(found.kind, SymmetryKind::Revolution { .. });
    let same_order = group.len() == found.elements.len();
    let covered = group.iter().all(|g| near(g, &found.elements)) && found.elements.iter().all(|f| near(f, group));
    if same_order && covered {
        return None;
    }
    let extra = group.iter().filter(|g| !near(g, &found.elements)).count();
    let missing = found.elements.iter().filter(|f| !near(f, group)).count();
    Some(format!(
        "the {source} {} rotations and the found {} ({}) disagree: {extra} {source} not found, {missing} found not {source}{}",
        group.len(),
        found.elements.len(),
        found.describe(),
        if continuous { " (a continuous symmetry is listed at 1°)" } else { "" }
    ))
}

/// The meshes of a BOP dataset (`DIR/models/` or `DIR` itself) with the symmetries its
/// `models_info.json` declares, named `obj_XXXXXX`.
fn bop_models(dir: &Path) -> Result<Vec<(String, PathBuf, Option<Value>)>> {
    let models =
        if dir.join("models").join("models_info.json").exists() { dir.join("models") } else { dir.to_path_buf() };
    let info_path = models.join("models_info.json");
    let text = fs::read_to_string(&info_path).map_err(|e| anyhow!("{}: {e}", info_path.display()))?;
    let info: Value =
        serde_json::from_str(&text).map_err(|e| anyhow!("{}: not valid JSON: {e}", info_path.display()))?;
    let map = info.as_object().ok_or_else(|| anyhow!("{}: must map object ids to model info", info_path.display()))?;
    let mut ids: Vec<(u64, &Value)> = Vec::new();
    for (k, v) in map {
        let id = k.parse::<u64>().map_err(|_| anyhow!("{}: key '{k}' is not an object id", info_path.display()))?;
        ids.push((id, v));
    }
    ids.sort_by_key(|(id, _)| *id);
    let mut out = Vec::new();
    for (id, entry) in ids {
        let name = format!("obj_{id:06}");
        let path = models.join(format!("{name}.ply"));
        if !path.exists() {
            bail!("{}: lists object {id}, but {} does not exist", info_path.display(), path.display());
        }
        let declared = entry.as_object().map(|m| {
            let mut sym = Map::new();
            for key in ["symmetries_discrete", "symmetries_continuous"] {
                if let Some(v) = m.get(key) {
                    sym.insert(key.into(), v.clone());
                }
            }
            if sym.is_empty() {
                Value::String("none".into())
            } else {
                Value::Object(sym)
            }
        });
        out.push((name, path, declared));
    }
    Ok(out)
}

/// A background option from its flag: `white`, `noise`, `R,G,B`, or `#RRGGBB`; images from a
/// folder come through [`read_backgrounds`].
pub fn parse_background(spec: &str) -> Result<Background> {
    match spec {
        "white" => Ok(Background::Flat([255, 255, 255])),
        "black" => Ok(Background::Flat([0, 0, 0])),
        "noise" => Ok(Background::Noise),
        s => {
            let rgb: Option<[u8; 3]> = if let Some(hex) = s.strip_prefix('#') {
                (hex.len() == 6)
                    .then(|| u32::from_str_radix(hex, 16).ok())
                    .flatten()
                    .map(|v| [(v >> 16) as u8, (v >> 8) as u8, v as u8])
            } else {
                let parts: Vec<Option<u8>> = s.split(',').map(|p| p.trim().parse().ok()).collect();
                match parts.as_slice() {
                    [Some(r), Some(g), Some(b)] => Some([*r, *g, *b]),
                    _ => None,
                }
            };
            rgb.map(Background::Flat)
                .ok_or_else(|| anyhow!("--background {s}: expected white, black, noise, R,G,B or #RRGGBB"))
        }
    }
}

/// Every PNG/JPEG image under `dir` (sorted by path), decoded, for background crops.
pub fn read_backgrounds(dir: &Path) -> Result<Background> {
    let mut paths = Vec::new();
    let entries = fs::read_dir(dir).map_err(|e| anyhow!("--backgrounds {}: {e}", dir.display()))?;
    for entry in entries {
        let path = entry.map_err(|e| anyhow!("--backgrounds {}: {e}", dir.display()))?.path();
        let ext = path.extension().map(|e| e.to_string_lossy().to_ascii_lowercase()).unwrap_or_default();
        if ["png", "jpg", "jpeg"].contains(&ext.as_str()) {
            paths.push(path);
        }
    }
    paths.sort();
    if paths.is_empty() {
        bail!("--backgrounds {}: no .png or .jpg images in it", dir.display());
    }
    let images = paths
        .par_iter()
        .map(|p| image::open(p).map(|i| i.to_rgb8()).map_err(|e| anyhow!("--backgrounds: {}: {e}", p.display())))
        .collect::<Result<Vec<_>>>()?;
    Ok(Background::Images(Arc::new(images)))
}
