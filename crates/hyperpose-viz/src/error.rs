//! The crate's error type.

use std::path::PathBuf;

/// Everything that can go wrong while building or writing a plot.
#[derive(Debug, thiserror::Error)]
pub enum VizError {
    /// Inputs that do not fit together (lengths, values out of range, non-rotations).
    #[error("invalid plot input: {0}")]
    Invalid(String),
    /// A file could not be read, written or renamed.
    #[error("{path}: {source}")]
    Io {
        /// The file concerned.
        path: PathBuf,
        /// What the operating system said.
        #[source]
        source: std::io::Error,
    },
    /// A line of a metrics log is not a JSON object of numbers.
    #[error("{path}:{line}: {message}")]
    Metrics {
        /// The metrics file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong with the line.
        message: String,
    },
    /// The output file name has no extension we can write.
    #[error("{0}: unknown output format (use a .png or .svg file name)")]
    UnknownFormat(PathBuf),
    /// Encoding the PNG failed.
    #[error("{path}: PNG encoding failed: {message}")]
    Encode {
        /// The output file.
        path: PathBuf,
        /// The encoder's message.
        message: String,
    },
}

/// Result with [`VizError`].
pub type Result<T, E = VizError> = std::result::Result<T, E>;

/// A failed atomic write ([`hyperpose_io::write_atomic`]) is an I/O error naming its file.
impl From<hyperpose_io::WriteError> for VizError {
    fn from(e: hyperpose_io::WriteError) -> Self {
        VizError::Io { path: e.path, source: e.source }
    }
}
