//! Triangle meshes as users have them: [`read_mesh`] reads PLY (ASCII, binary little and big
//! endian) and Wavefront OBJ (+ MTL colours and diffuse textures) into one [`Mesh`] type, and
//! [`symmetry::find_symmetry`] finds the mesh's proper rotation group from its geometry and
//! colours. It knows nothing of images beyond textures, of datasets or of models.
//!
//! Conventions: positions are in the file's units and frame; colours are sRGB in `[0, 1]`; a
//! rotation `S` is a symmetry when it maps the surface (with its colours) onto itself about the
//! surface's area centroid, `p ↦ c + S·(p − c)`.
//!
//! ```
//! use hyperpose_mesh::{symmetry, Mesh};
//!
//! // A unit cube from its 8 corners and 12 triangles.
//! let mesh = Mesh::cube();
//! mesh.validate().unwrap();
//! let found = symmetry::find_symmetry(&mesh, &symmetry::SymmetryOptions::default()).unwrap();
//! assert_eq!(found.kind, symmetry::SymmetryKind::Octahedral);
//! assert_eq!(found.elements.len(), 24);
//! ```

#![warn(missing_docs)]

mod mesh;
pub mod obj;
pub mod ply;
pub mod primitives;
pub mod symmetry;
pub mod write;

pub use mesh::{Material, Mesh};

use std::path::{Path, PathBuf};

/// Why a mesh could not be read or used; every variant names the file when there is one.
#[derive(Debug, thiserror::Error)]
pub enum MeshError {
    /// The file could not be opened or read.
    #[error("{}: {cause}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// What the OS said (kept as the message, not as a source, so that it prints once).
        cause: String,
    },
    /// The file is not a mesh this reader understands, or its contents are invalid.
    #[error("{}: {detail}", path.display())]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong, in one line.
        detail: String,
    },
    /// A mesh given in memory is unusable (see [`Mesh::validate`]).
    #[error("{0}")]
    Invalid(String),
}

impl MeshError {
    /// A format error in `path`.
    pub fn format(path: &Path, detail: impl Into<String>) -> MeshError {
        MeshError::Format { path: path.to_path_buf(), detail: detail.into() }
    }

    /// An I/O error on `path`.
    pub fn io(path: &Path, e: &std::io::Error) -> MeshError {
        MeshError::Io { path: path.to_path_buf(), cause: e.to_string() }
    }
}

/// Runs a parser that may panic on malformed input (ply-rs-bw, tobj) with the panic caught
/// and the default hook's message silenced, so that a bad file is one line of error, not a
/// panic report. The hook is process-wide: readers run before any parallel work.
pub(crate) fn quietly<T>(f: impl FnOnce() -> T) -> std::thread::Result<T> {
    let hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(|_| {}));
    let out = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f));
    std::panic::set_hook(hook);
    out
}

/// Reads a mesh by its extension (`.ply` or `.obj`, any case) and checks it
/// ([`Mesh::validate`]); the error names the file.
pub fn read_mesh(path: &Path) -> Result<Mesh, MeshError> {
    let ext = path.extension().map(|e| e.to_string_lossy().to_ascii_lowercase()).unwrap_or_default();
    let mesh = match ext.as_str() {
        "ply" => ply::read_ply(path)?,
        "obj" => obj::read_obj(path)?,
        _ => return Err(MeshError::format(path, format!("unknown mesh extension '{ext}' (expected .ply or .obj)"))),
    };
    mesh.validate().map_err(|detail| MeshError::format(path, detail))?;
    Ok(mesh)
}
