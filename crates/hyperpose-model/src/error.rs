//! Errors of the model crate.

use std::path::PathBuf;

/// Everything that can go wrong while building, loading, saving or training a model.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A tensor operation failed (shape bug or device problem).
    #[error("tensor operation failed: {0}")]
    Candle(#[from] candle_core::Error),
    /// Reading or writing a file failed.
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause (kept out of the error chain so that `{:#}` does not print it twice).
        error: std::io::Error,
    },
    /// A safetensors file could not be read.
    #[error("{path}: not a readable safetensors file: {message}")]
    Safetensors {
        /// The file.
        path: PathBuf,
        /// What the reader said.
        message: String,
    },
    /// A checkpoint or weights file lacks a tensor the model needs.
    #[error("{path}: tensor `{name}` is missing (the file holds {found} tensors; is it a checkpoint of another architecture?)")]
    MissingTensor {
        /// The file.
        path: PathBuf,
        /// The missing tensor's name.
        name: String,
        /// How many tensors the file has.
        found: usize,
    },
    /// A tensor in a file has a different shape than the model's.
    #[error("{path}: tensor `{name}` has shape {found:?}, the model expects {expected:?} (checkpoint of another architecture?)")]
    ShapeMismatch {
        /// The file.
        path: PathBuf,
        /// The tensor's name.
        name: String,
        /// Shape the model expects.
        expected: Vec<usize>,
        /// Shape in the file.
        found: Vec<usize>,
    },
    /// A file has a tensor the model does not know (strict loading of our own checkpoints).
    #[error("{path}: unexpected tensor `{name}` (checkpoint of another architecture?)")]
    UnexpectedTensor {
        /// The file.
        path: PathBuf,
        /// The tensor's name.
        name: String,
    },
    /// A configuration file is invalid.
    #[error("{path}: invalid configuration: {message}")]
    Config {
        /// The file (or `<flags>` for command-line values).
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A JSON file (checkpoint state, run metadata) is invalid.
    #[error("{path}: invalid JSON: {message}")]
    Json {
        /// The file.
        path: PathBuf,
        /// What the parser said.
        message: String,
    },
    /// A value given to the model is out of range (wrong image size, empty batch, …).
    #[error("invalid input: {0}")]
    Invalid(String),
    /// A run folder, or a file a run folder must hold, does not exist.
    #[error("{path}: {message}")]
    NotFound {
        /// The missing folder or file.
        path: PathBuf,
        /// What was expected there.
        message: String,
    },
    /// The data pipeline failed.
    #[error("data: {0}")]
    Data(String),
}

/// Shorthand for results of this crate.
pub type Result<T, E = ModelError> = std::result::Result<T, E>;

impl ModelError {
    /// An I/O error on `path`: every file error names its file.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        ModelError::Io { path: path.into(), error: source }
    }
}

/// A failed atomic write ([`hyperpose_io::write_atomic`]) is an I/O error naming its file.
impl From<hyperpose_io::WriteError> for ModelError {
    fn from(e: hyperpose_io::WriteError) -> Self {
        ModelError::io(e.path, e.source)
    }
}
