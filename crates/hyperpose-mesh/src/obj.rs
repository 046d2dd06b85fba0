//! Wavefront OBJ meshes with MTL materials, read with `tobj`.
//!
//! Supported: `v x y z` with optional `r g b` vertex colours (in `[0, 1]`; a file whose colours go
//! past 1 is taken to be in 0..255), `vt`, `vn`, `f` with `v`, `v/vt`, `v//vn`, `v/vt/vn` corners
//! (1-based or negative, relative), polygons fanned into triangles, `o`/`g` groups (all merged into
//! one mesh), `mtllib` (relative to the OBJ's folder) and `usemtl`. From the MTL: `Kd` → the
//! material's diffuse colour and `map_Kd` → its texture, relative to the MTL's folder (options such
//! as `-s 1 1 1` before the file name are skipped). Lines (`l`) and points (`p`) are ignored.
//!
//! Because `tobj` indexes every attribute with one index, a vertex used with two different
//! texture coordinates or normals becomes two vertices, and each group has its own vertices.
//!
//! Errors are one line naming the file: an empty file, a line that cannot be read (with its
//! number), a face index past the vertices, a material library or texture that cannot be read
//! (naming it), a file without faces.

use std::cell::RefCell;
use std::collections::HashMap;
use std::io::Cursor;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use tobj::LoadError;

use crate::{Material, Mesh, MeshError};

/// Reads an OBJ file and the MTL files it names (colours and diffuse textures) into one mesh:
/// every object and group is merged, each triangle keeping its material. The mesh is not validated
/// (see [`crate::read_mesh`]).
pub fn read_obj(path: &Path) -> Result<Mesh, MeshError> {
    let bytes = std::fs::read(path).map_err(|e| MeshError::io(path, &e))?;
    if bytes.is_empty() {
        return Err(MeshError::format(path, "the file is empty"));
    }
    // tobj stops at the first line that is not UTF-8; a Latin-1 comment should not lose the mesh.
    let text = String::from_utf8_lossy(&bytes);
    // tobj overflows on a relative index before the first texture coordinate or normal (a panic
    // in debug builds): that must be an error naming the face, not a crash.
    crate::quietly(|| parse(path, &text)).unwrap_or_else(|_| {
        let detail = out_of_bounds(&text)
            .unwrap_or_else(|| "the OBJ parser failed on this file (it panicked); the file is probably corrupt".into());
        Err(MeshError::format(path, detail))
    })
}

/// A material library the loader read, and how many materials it added (tobj appends them in
/// load order, so this tells which library, and so which folder, each material came from).
struct Library {
    file: PathBuf,
    count: usize,
}

fn parse(path: &Path, text: &str) -> Result<Mesh, MeshError> {
    let err = |detail: String| MeshError::format(path, detail);
    let folder = path.parent().unwrap_or(Path::new(""));
    let libraries = RefCell::new(Vec::<Library>::new());
    let failure = RefCell::new(None::<String>);
    let load_one = |file: PathBuf| {
        let result = std::fs::read(&file)
            .map_err(|e| format!("cannot read its material library {}: {e}", file.display()))
            .and_then(|mtl| {
                let mtl = String::from_utf8_lossy(&mtl).into_owned();
                tobj::load_mtl_buf(&mut Cursor::new(mtl))
                    .map_err(|e| format!("cannot read its material library {}: {e}", file.display()))
            });
        match result {
            Ok((materials, map)) => {
                libraries.borrow_mut().push(Library { file, count: materials.len() });
                Ok((materials, map))
            }
            Err(message) => {
                failure.borrow_mut().get_or_insert(message);
                Err(LoadError::OpenFileFailed)
            }
        }
    };
    let loader = |name: &Path| {
        let file = folder.join(name);
        let names = name.to_string_lossy();
        if file.exists() || !names.contains(char::is_whitespace) {
            return load_one(file);
        }
        // `mtllib a.mtl b.mtl` names several libraries; tobj takes the line as one file name.
        let (mut materials, mut map) = (Vec::new(), HashMap::new());
        for name in names.split_whitespace() {
            let (more, more_map) = load_one(folder.join(name))?;
            map.extend(more_map.into_iter().map(|(k, i)| (k, i + materials.len())));
            materials.extend(more);
        }
        Ok((materials, map))
    };
    // The struct update stays: tobj's `merging`/`reordering` features, which another crate could
    // turn on, add fields.
    #[allow(clippy::needless_update)]
    let options = tobj::LoadOptions {
        triangulate: true,
        single_index: true,
        ignore_points: true,
        ignore_lines: true,
        ..Default::default()
    };
    let loaded = tobj::load_obj_buf(&mut Cursor::new(text.as_bytes()), &options, loader);
    if let Some(message) = failure.into_inner() {
        return Err(err(message));
    }
    let (models, materials) = loaded.map_err(|e| err(locate(text, e)))?;
    let materials = materials.unwrap_or_default();

    let mut mesh = Mesh::default();
    let (mut normals, mut colors, mut uvs) = (Vec::new(), Vec::new(), Vec::new());
    let (mut all_normals, mut any_colors, mut any_uvs) = (true, false, false);
    let mut triangle_materials = Vec::new();
    let mut plain = None; // the index of a white material for groups without one, added on demand
    let mut material_count = materials.len();
    // Some writers put 0..255 colours on `v` lines; [0, 1] is the usual and the documented range.
    let scale = if models.iter().any(|m| m.mesh.vertex_color.iter().any(|&c| c > 1.0)) { 1.0 / 255.0 } else { 1.0 };
    for model in &models {
        let m = &model.mesh;
        let base = mesh.positions.len() as u32;
        let count = m.positions.len() / 3;
        mesh.positions.extend(m.positions.chunks_exact(3).map(|p| [f64::from(p[0]), f64::from(p[1]), f64::from(p[2])]));
        // tobj leaves an attribute short when some corners lack it; such a group gets none.
        if m.normals.len() == 3 * count {
            normals.extend(m.normals.chunks_exact(3).map(|n| [n[0], n[1], n[2]]));
        } else {
            all_normals &= count == 0;
        }
        if m.vertex_color.len() == 3 * count && count > 0 {
            any_colors = true;
            colors.extend(m.vertex_color.chunks_exact(3).map(|c| [c[0] * scale, c[1] * scale, c[2] * scale]));
        } else {
            colors.extend(std::iter::repeat_n([1.0; 3], count)); // white: neutral under the material
        }
        if m.texcoords.len() == 2 * count && count > 0 {
            any_uvs = true;
            uvs.extend(m.texcoords.chunks_exact(2).map(|t| [t[0], t[1]]));
        } else {
            uvs.extend(std::iter::repeat_n([0.0; 2], count));
        }
        let material = match m.material_id.filter(|&id| id < materials.len()) {
            Some(id) => id as u32,
            None => *plain.get_or_insert_with(|| {
                material_count += 1;
                material_count as u32 - 1
            }),
        };
        for t in m.indices.chunks_exact(3) {
            mesh.triangles.push([base + t[0], base + t[1], base + t[2]]);
            triangle_materials.push(material);
        }
    }
    if mesh.triangles.is_empty() {
        return Err(err(format!(
            "has no faces ({} vertices but no 'f' polygons; points and lines are not a surface)",
            text.lines().filter(|l| l.split_whitespace().next() == Some("v")).count()
        )));
    }
    mesh.normals = (all_normals && !normals.is_empty()).then_some(normals);
    mesh.colors = any_colors.then_some(colors);
    mesh.uvs = any_uvs.then_some(uvs);

    if !materials.is_empty() {
        mesh.materials = convert_materials(path, &materials, &libraries.into_inner())?;
        if plain.is_some() {
            mesh.materials.push(Material::default());
        }
        mesh.triangle_materials = Some(triangle_materials);
    }
    Ok(mesh)
}

/// MTL materials as the mesh's: `Kd` and `map_Kd`, each texture read once.
fn convert_materials(
    path: &Path,
    materials: &[tobj::Material],
    libraries: &[Library],
) -> Result<Vec<Material>, MeshError> {
    let mut textures: HashMap<PathBuf, Arc<image::RgbImage>> = HashMap::new();
    let mut library = libraries.iter().flat_map(|l| std::iter::repeat_n(l.file.as_path(), l.count));
    let mut out = Vec::with_capacity(materials.len());
    for m in materials {
        let mtl = library.next().unwrap_or(path);
        let texture = match m.diffuse_texture.as_deref().map(texture_name) {
            Some(name) if !name.is_empty() => {
                let folder = mtl.parent().unwrap_or(Path::new(""));
                let mut file = folder.join(name);
                if !file.exists() && name.contains('\\') {
                    file = folder.join(name.replace('\\', "/")); // written on Windows
                }
                if let Some(t) = textures.get(&file) {
                    Some(t.clone())
                } else {
                    let t = crate::ply::load_texture(&file).map_err(|e| {
                        MeshError::format(
                            path,
                            format!(
                                "cannot read the texture {} (map_Kd of material '{}' in {}): {e}",
                                file.display(),
                                m.name,
                                mtl.display()
                            ),
                        )
                    })?;
                    textures.insert(file, t.clone());
                    Some(t)
                }
            }
            _ => None,
        };
        out.push(Material { name: m.name.clone(), diffuse: m.diffuse.unwrap_or([1.0; 3]), texture });
    }
    Ok(out)
}

/// The file name of a `map_Kd` statement: options (`-s 1 1 1`, `-bm 0.5`, …) come before it, so
/// with options the name is the last word; without, the whole rest (names may have spaces).
fn texture_name(statement: &str) -> &str {
    let statement = statement.trim();
    if statement.starts_with('-') {
        statement.split_whitespace().last().unwrap_or("")
    } else {
        statement
    }
}

/// One line for a tobj error: tobj says what kind of line failed but not which, so find it.
fn locate(text: &str, e: LoadError) -> String {
    let keyword = match e {
        LoadError::PositionParseError | LoadError::ColorParseError | LoadError::ScalingByZeroError => "v",
        LoadError::NormalParseError => "vn",
        LoadError::TexcoordParseError => "vt",
        LoadError::FaceParseError => "f",
        LoadError::MaterialParseError => "usemtl",
        LoadError::InvalidObjectName => "o",
        LoadError::FaceVertexOutOfBounds
        | LoadError::FaceTexCoordOutOfBounds
        | LoadError::FaceNormalOutOfBounds
        | LoadError::FaceColorOutOfBounds => {
            return out_of_bounds(text).unwrap_or_else(|| format!("a face uses an index past the file's data ({e})"))
        }
        _ => return format!("cannot read the OBJ: {e}"),
    };
    let bad = |words: &[&str]| -> bool {
        let floats = |from: usize, n: usize| {
            words.len() >= from + n && words[from..from + n].iter().all(|w| w.parse::<f32>().is_ok())
        };
        match e {
            LoadError::PositionParseError => !floats(1, 3) || (words.len() == 5 && words[4].parse::<f32>().is_err()),
            LoadError::ColorParseError => words.len() == 6 || words.len() > 7,
            LoadError::ScalingByZeroError => words.len() == 5 && words[4].parse::<f32>() == Ok(0.0),
            LoadError::NormalParseError => !floats(1, 3),
            LoadError::TexcoordParseError => !floats(1, 2),
            LoadError::FaceParseError => words[1..].iter().any(|c| corner(c).is_none()),
            _ => words.len() < 2,
        }
    };
    let found = text.lines().enumerate().find(|(_, line)| {
        let words: Vec<&str> = line.split_whitespace().collect();
        words.first() == Some(&keyword) && bad(&words)
    });
    let what = match e {
        LoadError::ColorParseError => "a vertex needs x y z, optionally w or r g b".to_string(),
        LoadError::ScalingByZeroError => "a vertex has w = 0".to_string(),
        LoadError::MaterialParseError => "'usemtl' needs a material name".to_string(),
        _ => format!("cannot read the '{keyword}' line ({e})"),
    };
    match found {
        Some((n, line)) => format!("line {}: {what}: {}", n + 1, quote(line)),
        None => what,
    }
}

/// A face corner `v[/vt[/vn]]` as its three optional signed indices.
fn corner(s: &str) -> Option<[Option<i64>; 3]> {
    let mut out = [None; 3];
    for (k, part) in s.split('/').enumerate() {
        if k > 2 {
            return None;
        }
        if !part.is_empty() {
            out[k] = Some(part.parse().ok()?);
        }
    }
    out[0].map(|_| out)
}

/// The first face corner that points past the vertices (or texture coordinates, or normals),
/// as an error message.
fn out_of_bounds(text: &str) -> Option<String> {
    let count = |kw: &str| text.lines().filter(|l| l.split_whitespace().next() == Some(kw)).count() as i64;
    let totals = [count("v"), count("vt"), count("vn")];
    let names = [("vertex", "vertices"), ("texture coordinate", "texture coordinates"), ("normal", "normals")];
    let mut seen = [0i64; 3];
    for (n, line) in text.lines().enumerate() {
        let mut words = line.split_whitespace();
        match words.next() {
            Some("v") => seen[0] += 1,
            Some("vt") => seen[1] += 1,
            Some("vn") => seen[2] += 1,
            Some("f") => {
                for c in words.filter_map(corner) {
                    for k in 0..3 {
                        let Some(i) = c[k] else { continue };
                        if k > 0 && i == 0 {
                            continue; // tobj reads a 0 texture or normal index as "none"
                        }
                        // Relative indices count back from what is read so far; absolute ones
                        // are checked against the whole file, as tobj does.
                        let resolved = if i < 0 { seen[k] + i } else { i - 1 };
                        let limit = if i < 0 { seen[k] } else { totals[k] };
                        if resolved < 0 || resolved >= limit {
                            return Some(format!(
                                "line {}: face {} uses {} {i}, but the file has only {} {}{}",
                                n + 1,
                                quote(line),
                                names[k].0,
                                limit,
                                if limit == 1 { names[k].0 } else { names[k].1 },
                                if i == 0 { " (OBJ indices start at 1)" } else { "" }
                            ));
                        }
                    }
                }
            }
            _ => {}
        }
    }
    None
}

/// A line of the file, quoted and shortened for an error message.
fn quote(line: &str) -> String {
    let short: String = line.trim().chars().take(60).collect();
    if line.trim().chars().count() > 60 {
        format!("'{short}…'")
    } else {
        format!("'{short}'")
    }
}
