//! PLY (Stanford) meshes, read with `ply-rs-bw`.
//!
//! Supported: `format ascii 1.0`, `binary_little_endian 1.0` and `binary_big_endian 1.0`; every
//! scalar type spelling (`char`/`int8`, `uchar`/`uint8`, …, `float`/`float32`, `double`/`float64`).
//!
//! - `element vertex`: `x y z` (any numeric type) are required; optional `nx ny nz` → normals;
//!   `red green blue [alpha]` (also `r g b`, `diffuse_red …`) → colours, integers divided by 255
//!   (`ushort`/`short` by 65535), floats taken as they are (`[0, 1]`), alpha ignored;
//!   `s t`, `texture_u texture_v`, `texture_s texture_t` or `u v` → texture coordinates.
//! - `element face`: a `vertex_indices` or `vertex_index` list of any integer type; polygons are
//!   fanned from their first corner. Optional face `red green blue` → one [`Material`] per distinct
//!   colour and `triangle_materials`. MeshLab's per-face `texcoord` lists (two floats per corner)
//!   are turned into per-vertex coordinates by duplicating the corners that need it; MeshLab's
//!   `texnumber` picks among several `TextureFile`s.
//! - `comment TextureFile NAME` (BOP, MeshLab): the image, relative to the PLY's folder, becomes
//!   the material's texture; a named texture that cannot be read is an error.
//! - Other elements (`edge`, `material`, …) and properties are read past and ignored.
//!
//! Errors are one line naming the file: an empty file, a missing `ply` magic, an unknown format
//! or property type (with the header line), a binary payload shorter than the header promises, an
//! ASCII line that does not match its element, a face with fewer than 3 corners or an index past
//! the vertices, a missing texture.

use std::collections::HashMap;
use std::io::{Cursor, ErrorKind};
use std::path::Path;
use std::sync::Arc;

use ply_rs_bw::parser::{ParseError, Parser, Reader};
use ply_rs_bw::ply::{
    ElementDef, Encoding, Header, Property, PropertyAccess, PropertyAccessResult, PropertyType, ScalarType,
};

use crate::{Material, Mesh, MeshError};

/// Reads a PLY file: positions, optional normals, colours and texture coordinates, faces of any
/// size (fanned into triangles), face colours and a `comment TextureFile` texture. The mesh is
/// not validated (see [`crate::read_mesh`]).
pub fn read_ply(path: &Path) -> Result<Mesh, MeshError> {
    let bytes = std::fs::read(path).map_err(|e| MeshError::io(path, &e))?;
    // ply-rs-bw is careful, but a corrupt file must never take the program down with it.
    crate::quietly(|| parse(path, &bytes)).unwrap_or_else(|_| {
        Err(MeshError::format(path, "the PLY parser failed on this file (it panicked); the file is probably corrupt"))
    })
}

/// Where the vertex properties we read are, by their names in the file.
const COLOR_NAMES: [[&str; 3]; 3] =
    [["red", "green", "blue"], ["r", "g", "b"], ["diffuse_red", "diffuse_green", "diffuse_blue"]];
const UV_NAMES: [[&str; 2]; 4] = [["s", "t"], ["texture_u", "texture_v"], ["texture_s", "texture_t"], ["u", "v"]];

/// One vertex, keeping only what the mesh uses (the other properties are dropped as they are read).
#[derive(Debug, Default, Clone, Copy)]
struct Vertex {
    position: [f64; 3],
    normal: [f32; 3],
    color: [f32; 3],
    uv: [f32; 2],
}

impl PropertyAccess for Vertex {
    fn new() -> Self {
        Vertex::default()
    }

    fn set_property(&mut self, name: &str, property: Property) -> PropertyAccessResult {
        match name {
            "x" => self.position[0] = scalar(&property),
            "y" => self.position[1] = scalar(&property),
            "z" => self.position[2] = scalar(&property),
            "nx" => self.normal[0] = scalar(&property) as f32,
            "ny" => self.normal[1] = scalar(&property) as f32,
            "nz" => self.normal[2] = scalar(&property) as f32,
            "red" | "r" | "diffuse_red" => self.color[0] = color(&property),
            "green" | "g" | "diffuse_green" => self.color[1] = color(&property),
            "blue" | "b" | "diffuse_blue" => self.color[2] = color(&property),
            "s" | "texture_u" | "texture_s" | "u" => self.uv[0] = scalar(&property) as f32,
            "t" | "texture_v" | "texture_t" | "v" => self.uv[1] = scalar(&property) as f32,
            _ => return PropertyAccessResult::Ignored,
        }
        PropertyAccessResult::Set
    }
}

/// One face: its corner indices (signed, so that a negative index can be reported), optional
/// colour, per-corner texture coordinates and texture number.
#[derive(Debug, Default, Clone)]
struct Face {
    indices: Vec<i64>,
    color: [f32; 3],
    texcoord: Vec<f32>,
    texnumber: i64,
}

impl PropertyAccess for Face {
    fn new() -> Self {
        Face::default()
    }

    fn set_property(&mut self, name: &str, property: Property) -> PropertyAccessResult {
        match name {
            "vertex_indices" | "vertex_index" => self.indices = int_list(&property),
            "texcoord" => self.texcoord = float_list(&property),
            "red" | "r" | "diffuse_red" => self.color[0] = color(&property),
            "green" | "g" | "diffuse_green" => self.color[1] = color(&property),
            "blue" | "b" | "diffuse_blue" => self.color[2] = color(&property),
            "texnumber" => self.texnumber = scalar(&property) as i64,
            _ => return PropertyAccessResult::Ignored,
        }
        PropertyAccessResult::Set
    }
}

/// An element we do not use: read past, nothing kept.
#[derive(Debug, Clone, Copy)]
struct Skip;

impl PropertyAccess for Skip {
    fn new() -> Self {
        Skip
    }
}

/// A scalar property as `f64` (lists, which the header checks rule out here, read as 0).
fn scalar(p: &Property) -> f64 {
    match *p {
        Property::Char(v) => f64::from(v),
        Property::UChar(v) => f64::from(v),
        Property::Short(v) => f64::from(v),
        Property::UShort(v) => f64::from(v),
        Property::Int(v) => f64::from(v),
        Property::UInt(v) => f64::from(v),
        Property::Float(v) => f64::from(v),
        Property::Double(v) => v,
        _ => 0.0,
    }
}

/// A colour channel in `[0, 1]`: 8-bit (and wider) integers are out of 255, 16-bit ones out of
/// 65535, floats already in `[0, 1]`.
fn color(p: &Property) -> f32 {
    match *p {
        Property::Float(v) => v,
        Property::Double(v) => v as f32,
        Property::Short(_) | Property::UShort(_) => (scalar(p) / 65535.0) as f32,
        _ => (scalar(p) / 255.0) as f32,
    }
}

fn int_list(p: &Property) -> Vec<i64> {
    match p {
        Property::ListChar(v) => v.iter().map(|&i| i64::from(i)).collect(),
        Property::ListUChar(v) => v.iter().map(|&i| i64::from(i)).collect(),
        Property::ListShort(v) => v.iter().map(|&i| i64::from(i)).collect(),
        Property::ListUShort(v) => v.iter().map(|&i| i64::from(i)).collect(),
        Property::ListInt(v) => v.iter().map(|&i| i64::from(i)).collect(),
        Property::ListUInt(v) => v.iter().map(|&i| i64::from(i)).collect(),
        _ => Vec::new(),
    }
}

fn float_list(p: &Property) -> Vec<f32> {
    match p {
        Property::ListFloat(v) => v.clone(),
        Property::ListDouble(v) => v.iter().map(|&x| x as f32).collect(),
        _ => Vec::new(),
    }
}

/// The bytes of one scalar in a binary payload.
fn scalar_size(t: &ScalarType) -> u128 {
    match t {
        ScalarType::Char | ScalarType::UChar => 1,
        ScalarType::Short | ScalarType::UShort => 2,
        ScalarType::Int | ScalarType::UInt | ScalarType::Float => 4,
        ScalarType::Double => 8,
    }
}

fn is_integer(t: &ScalarType) -> bool {
    !matches!(t, ScalarType::Float | ScalarType::Double)
}

fn parse(path: &Path, bytes: &[u8]) -> Result<Mesh, MeshError> {
    let err = |detail: String| MeshError::format(path, detail);
    if bytes.is_empty() {
        return Err(err("the file is empty".into()));
    }
    let first_line = bytes.split(|&b| b == b'\n').next().unwrap_or_default();
    if String::from_utf8_lossy(first_line).trim_end() != "ply" {
        return Err(err(format!(
            "not a PLY file: it does not start with the line 'ply' (it starts with {})",
            snippet(&String::from_utf8_lossy(&bytes[..bytes.len().min(24)]))
        )));
    }

    let mut reader = Reader::new(Cursor::new(bytes));
    let header = Parser::<Skip>::new().read_header(&mut reader).map_err(|e| err(header_error(bytes, &e)))?;
    let payload_start = usize::try_from(reader.get_ref().position()).unwrap_or(bytes.len());

    let layout = Layout::of(&header).map_err(err)?;
    if header.encoding != Encoding::Ascii {
        check_binary_size(&header, bytes.len().saturating_sub(payload_start)).map_err(err)?;
    }

    let (mut vertices, mut faces) = (Vec::new(), Vec::new());
    for (name, def) in &header.elements {
        if def.properties.is_empty() && header.encoding != Encoding::Ascii {
            continue; // zero bytes each: reading a huge count of them would only spin
        }
        let result = match name.as_str() {
            "vertex" => Parser::<Vertex>::new().read_payload_for_element(&mut reader, def, &header).map(|v| {
                vertices = v;
            }),
            "face" => Parser::<Face>::new().read_payload_for_element(&mut reader, def, &header).map(|f| {
                faces = f;
            }),
            _ => Parser::<Skip>::new().read_payload_for_element(&mut reader, def, &header).map(drop),
        };
        result.map_err(|e| err(payload_error(bytes, &header, def, &e)))?;
    }

    let textures = header
        .comments
        .iter()
        .filter_map(|c| {
            let (key, name) = c.trim().split_once(char::is_whitespace)?;
            key.eq_ignore_ascii_case("TextureFile").then(|| name.trim().to_string())
        })
        .map(|name| {
            let file = path.parent().unwrap_or(Path::new("")).join(&name);
            match load_texture(&file) {
                Ok(t) => Ok((name, t)),
                Err(e) => Err(err(format!(
                    "cannot read the texture {} named by 'comment TextureFile {name}': {e}",
                    file.display()
                ))),
            }
        })
        .collect::<Result<Vec<_>, _>>()?;

    assemble(&layout, vertices, faces, textures).map_err(err)
}

/// What the header says the elements hold, checked before any data is read.
struct Layout {
    normals: bool,
    colors: bool,
    uvs: bool,
    face_colors: bool,
    face_texcoords: bool,
}

impl Layout {
    fn of(header: &Header) -> Result<Layout, String> {
        let vertex = header.elements.get("vertex").ok_or("the header declares no 'vertex' element")?;
        let scalar = |e: &ElementDef, name: &str| {
            e.properties.get(name).is_some_and(|p| matches!(p.data_type, PropertyType::Scalar(_)))
        };
        if let Some(missing) = ["x", "y", "z"].into_iter().find(|n| !scalar(vertex, n)) {
            return Err(format!("the 'vertex' element has no scalar property '{missing}'"));
        }
        let face = match header.elements.get("face") {
            Some(f) if f.count > 0 => f,
            _ => return Err("has no faces (no 'face' element, or an empty one; a point cloud is not a surface)".into()),
        };
        match face.properties.get("vertex_indices").or_else(|| face.properties.get("vertex_index")) {
            Some(p) => match &p.data_type {
                PropertyType::List(count, item) if is_integer(count) && is_integer(item) => {}
                _ => return Err(format!("the 'face' element's '{}' is not a list of integers", p.name)),
            },
            None => return Err("the 'face' element has no 'vertex_indices' (or 'vertex_index') list".into()),
        }
        let all = |e: &ElementDef, names: &[&str]| names.iter().all(|n| scalar(e, n));
        Ok(Layout {
            normals: all(vertex, &["nx", "ny", "nz"]),
            colors: COLOR_NAMES.iter().any(|names| all(vertex, names)),
            uvs: UV_NAMES.iter().any(|names| all(vertex, names)),
            face_colors: COLOR_NAMES.iter().any(|names| all(face, names)),
            face_texcoords: matches!(
                face.properties.get("texcoord").map(|p| &p.data_type),
                Some(PropertyType::List(c, ScalarType::Float | ScalarType::Double)) if is_integer(c)
            ),
        })
    }
}

/// A binary payload must hold at least what the header promises (exactly that without lists);
/// checking it up front gives the numbers a user needs to see that the file was cut short.
fn check_binary_size(header: &Header, available: usize) -> Result<(), String> {
    let mut needed: u128 = 0;
    for def in header.elements.values() {
        let per: u128 = def
            .properties
            .values()
            .map(|p| match &p.data_type {
                PropertyType::Scalar(t) | PropertyType::List(t, _) => scalar_size(t),
            })
            .sum();
        needed = needed.saturating_add(per.saturating_mul(def.count as u128));
    }
    if (available as u128) < needed {
        let promised: Vec<String> = header.elements.values().map(|e| format!("{} '{}'", e.count, e.name)).collect();
        return Err(format!(
            "truncated: the header promises {} elements, at least {needed} bytes of data, \
             but only {available} bytes follow it",
            promised.join(" and ")
        ));
    }
    Ok(())
}

/// One line for a header that ply-rs-bw rejected, naming the line and, where it can tell, the
/// specific problem (its own messages span several lines and quote parser internals).
fn header_error(bytes: &[u8], e: &ParseError) -> String {
    let message = e.to_string();
    if message.contains("missing 'end_header'") {
        return "the header has no 'end_header' line (the file ends inside the header)".into();
    }
    if message.contains("No format line") {
        return "the header has no 'format' line".into();
    }
    if e.kind() == ErrorKind::InvalidData {
        return "the header is not text (a PLY header is ASCII)".into();
    }
    let Some(n) = e.line() else { return format!("cannot read the header: {}", first_line(&message)) };
    let line = line_text(bytes, n);
    let words: Vec<&str> = line.split_whitespace().collect();
    match words.first().copied() {
        Some("format") => format!(
            "unknown format line {} in header line {n} (expected 'format ascii 1.0', \
             'format binary_little_endian 1.0' or 'format binary_big_endian 1.0')",
            snippet(&line)
        ),
        Some("property") => {
            const TYPES: [&str; 16] = [
                "char", "uchar", "short", "ushort", "int", "uint", "float", "double", "int8", "uint8", "int16",
                "uint16", "int32", "uint32", "float32", "float64",
            ];
            let types: &[&str] = if words.get(1) == Some(&"list") {
                words.get(2..4).unwrap_or(&[])
            } else {
                words.get(1..2).unwrap_or(&[])
            };
            match types.iter().find(|t| !TYPES.contains(t)) {
                Some(t) => format!(
                    "unknown property type '{t}' in header line {n} {} \
                     (known: char uchar short ushort int uint float double, or int8 … float64)",
                    snippet(&line)
                ),
                None => format!("cannot read the property in header line {n} {}", snippet(&line)),
            }
        }
        Some("element") => format!("header line {n} {} is not 'element NAME COUNT'", snippet(&line)),
        Some("ply") => format!("header line {n} repeats the 'ply' magic"),
        _ => format!("header line {n} {} is not a PLY header line", snippet(&line)),
    }
}

/// One line for an element that could not be read.
fn payload_error(bytes: &[u8], header: &Header, def: &ElementDef, e: &ParseError) -> String {
    let message = e.to_string();
    if e.kind() == ErrorKind::UnexpectedEof {
        let read = message
            .split("got ")
            .nth(1)
            .and_then(|s| s.split(|c: char| !c.is_ascii_digit()).next()?.parse::<usize>().ok());
        let read = read.map(|r| format!(" after {r} of them")).unwrap_or_default();
        return format!(
            "truncated: the file ends inside the {} '{}' elements the header promises{read}",
            def.count, def.name
        );
    }
    if header.encoding == Encoding::Ascii {
        if let Some(n) = e.line() {
            let line = line_text(bytes, n);
            return format!(
                "line {n}: cannot read a '{}' element from {} ({})",
                def.name,
                snippet(&line),
                ascii_reason(&line, def)
            );
        }
    }
    let inner = message.rsplit("Error: ").next().unwrap_or(&message);
    format!("cannot read the '{}' elements: {}", def.name, first_line(inner).trim_end_matches([',', ' ']))
}

/// Why an ASCII line does not match its element: a token that is not a number, or a count.
fn ascii_reason(line: &str, def: &ElementDef) -> String {
    let tokens: Vec<&str> = line.split_whitespace().collect();
    for t in &tokens {
        match t.parse::<f64>() {
            Err(_) => return format!("'{t}' is not a number"),
            Ok(v) if !v.is_finite() => return format!("'{t}' is not a finite number"),
            Ok(_) => {}
        }
    }
    let names: Vec<&str> = def.properties.keys().map(String::as_str).collect();
    if def.properties.values().all(|p| matches!(p.data_type, PropertyType::Scalar(_))) {
        format!("expected {} values ({}), found {}", names.len(), names.join(" "), tokens.len())
    } else {
        format!("the values do not match the properties {}", names.join(" "))
    }
}

/// Line `n` (1-based) of the file, as text.
fn line_text(bytes: &[u8], n: usize) -> String {
    let line = bytes.split(|&b| b == b'\n').nth(n.saturating_sub(1)).unwrap_or_default();
    String::from_utf8_lossy(line).trim_end().to_string()
}

fn first_line(s: &str) -> &str {
    s.lines().next().unwrap_or("").trim()
}

/// A short, printable quotation of file contents for an error message.
fn snippet(s: &str) -> String {
    let short: String = s.chars().take(60).collect();
    let quoted = format!("{short:?}");
    if s.chars().count() > 60 {
        format!("{}…\"", &quoted[..quoted.len() - 1])
    } else {
        quoted
    }
}

/// Reads a texture image as 8-bit RGB. Shared with the OBJ reader; the caller names the mesh file
/// and how it named the texture.
pub(crate) fn load_texture(file: &Path) -> Result<Arc<image::RgbImage>, image::ImageError> {
    Ok(Arc::new(image::open(file)?.to_rgb8()))
}

/// Builds the mesh from the elements read: fans the faces, turns per-face texture coordinates
/// into per-vertex ones and face colours (and texture numbers) into materials.
fn assemble(
    layout: &Layout,
    vertices: Vec<Vertex>,
    faces: Vec<Face>,
    textures: Vec<(String, Arc<image::RgbImage>)>,
) -> Result<Mesh, String> {
    let n = vertices.len();
    // With per-face texture coordinates, a vertex is a (file vertex, texture coordinate) pair;
    // otherwise the file's vertices are kept as they are.
    let mut corners: HashMap<(u32, [u32; 2]), u32> = HashMap::new();
    let mut out_vertices: Vec<(u32, [f32; 2])> = Vec::new();
    let mut triangles = Vec::new();
    let mut keys = Vec::new();
    for (f, face) in faces.iter().enumerate() {
        if face.indices.len() < 3 {
            return Err(format!("face {f} has {} corners (a face needs at least 3)", face.indices.len()));
        }
        if let Some(&i) = face.indices.iter().find(|&&i| i < 0 || i as u64 >= n as u64) {
            return Err(format!("face {f} uses vertex {i}, but the file has only {n} vertices"));
        }
        let mut ids: Vec<u32> = face.indices.iter().map(|&i| i as u32).collect();
        if layout.face_texcoords {
            if face.texcoord.len() != 2 * ids.len() {
                return Err(format!(
                    "face {f} has {} corners but {} texture coordinate values (expected {})",
                    ids.len(),
                    face.texcoord.len(),
                    2 * ids.len()
                ));
            }
            for (k, id) in ids.iter_mut().enumerate() {
                let uv = [face.texcoord[2 * k], face.texcoord[2 * k + 1]];
                let next = out_vertices.len() as u32;
                *id = *corners.entry((*id, uv.map(f32::to_bits))).or_insert_with(|| {
                    out_vertices.push((*id, uv));
                    next
                });
            }
        }
        let key = (layout.face_colors.then(|| face.color.map(f32::to_bits)), face.texnumber);
        for k in 1..ids.len() - 1 {
            triangles.push([ids[0], ids[k], ids[k + 1]]);
            keys.push(key);
        }
    }

    let mut mesh = Mesh { triangles, ..Mesh::default() };
    if layout.face_texcoords {
        let pick = |v: &(u32, [f32; 2])| vertices[v.0 as usize];
        mesh.positions = out_vertices.iter().map(|v| pick(v).position).collect();
        mesh.normals = layout.normals.then(|| out_vertices.iter().map(|v| pick(v).normal).collect());
        mesh.colors = layout.colors.then(|| out_vertices.iter().map(|v| pick(v).color).collect());
        mesh.uvs = Some(out_vertices.iter().map(|v| v.1).collect());
    } else {
        mesh.positions = vertices.iter().map(|v| v.position).collect();
        mesh.normals = layout.normals.then(|| vertices.iter().map(|v| v.normal).collect());
        mesh.colors = layout.colors.then(|| vertices.iter().map(|v| v.color).collect());
        mesh.uvs = layout.uvs.then(|| vertices.iter().map(|v| v.uv).collect());
    }

    let texture = |number: i64| usize::try_from(number).ok().and_then(|i| textures.get(i));
    if !layout.face_colors && textures.len() <= 1 {
        // The common case (BOP, MeshLab with one texture): a single material, or none.
        mesh.materials = textures
            .first()
            .map(|(name, t)| Material { name: name.clone(), texture: Some(t.clone()), ..Material::default() })
            .into_iter()
            .collect();
        return Ok(mesh);
    }
    let mut index: HashMap<(Option<[u32; 3]>, i64), u32> = HashMap::new();
    let mut materials = Vec::new();
    let triangle_materials = keys
        .iter()
        .map(|&key| {
            *index.entry(key).or_insert_with(|| {
                let tex = texture(key.1);
                materials.push(Material {
                    name: match (key.0, tex) {
                        (Some(c), _) => format!("face colour {:?}", c.map(f32::from_bits)),
                        (None, Some((name, _))) => name.clone(),
                        (None, None) => String::new(),
                    },
                    diffuse: key.0.map_or([1.0; 3], |c| c.map(f32::from_bits)),
                    texture: tex.map(|(_, t)| t.clone()),
                });
                materials.len() as u32 - 1
            })
        })
        .collect();
    mesh.materials = materials;
    mesh.triangle_materials = Some(triangle_materials);
    Ok(mesh)
}
