//! The crate's error type: every failure names the file (and record) it came from.

use std::fmt;
use std::path::{Path, PathBuf};

/// Where in the input a problem was found: a file, and optionally a record or entry in it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Location {
    /// The file (for an archive member: `archive.zip/member/path`).
    pub path: PathBuf,
    /// The 0-based record index inside the file, for record-structured files.
    pub record: Option<u64>,
    /// The 1-based line number, for line-structured files (`annotations.jsonl`).
    pub line: Option<u64>,
}

impl Location {
    /// A whole file.
    pub fn file(path: impl Into<PathBuf>) -> Location {
        Location { path: path.into(), record: None, line: None }
    }

    /// One record of a file.
    pub fn record(path: impl Into<PathBuf>, record: u64) -> Location {
        Location { path: path.into(), record: Some(record), line: None }
    }

    /// One line (1-based) of a text file.
    pub fn line(path: impl Into<PathBuf>, line: u64) -> Location {
        Location { path: path.into(), record: None, line: Some(line) }
    }
}

impl fmt::Display for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.path.display())?;
        if let Some(r) = self.record {
            write!(f, ": record {r}")?;
        }
        if let Some(l) = self.line {
            write!(f, ": line {l}")?;
        }
        Ok(())
    }
}

/// Everything that can go wrong reading or writing a dataset.
///
/// Each variant carries a [`Location`] (or a path) so the message tells the user which file,
/// and which record in it, is at fault.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// The operating system refused a read or write.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// A TFRecord's length or data CRC does not match: the shard is corrupt.
    #[error("{at}: {what} CRC mismatch (stored {stored:#010x}, computed {computed:#010x}); the shard is corrupt")]
    Crc {
        /// Shard and record index.
        at: Location,
        /// `"length"` or `"data"`.
        what: &'static str,
        /// The masked CRC stored in the file.
        stored: u32,
        /// The masked CRC of the bytes actually read.
        computed: u32,
    },
    /// A file ends in the middle of a record.
    #[error("{at}: truncated: {detail}")]
    Truncated {
        /// File and record index.
        at: Location,
        /// What was being read when the bytes ran out.
        detail: String,
    },
    /// A record or file is well framed but its content is not what the dataset promises
    /// (bad protobuf, missing or mistyped feature, wrong array shape, bad .mat layout).
    #[error("{at}: {detail}")]
    Format {
        /// File and record index.
        at: Location,
        /// What is wrong.
        detail: String,
    },
    /// An image could not be decoded.
    #[error("{at}: image does not decode: {detail}")]
    Image {
        /// The image file, or the shard and record that held it.
        at: Location,
        /// The decoder's message.
        detail: String,
    },
    /// A matrix that should be a rotation is not one.
    #[error("{at}: not a rotation: {detail}")]
    NotRotation {
        /// Where the matrix came from.
        at: Location,
        /// Why (determinant, orthogonality error, non-finite entries).
        detail: String,
    },
    /// The requested split has no files under the dataset directory.
    #[error("{}: split '{split}' not found ({detail})", path.display())]
    MissingSplit {
        /// The dataset directory.
        path: PathBuf,
        /// `train` or `test`.
        split: String,
        /// What was looked for.
        detail: String,
    },
    /// A request that cannot be satisfied (empty shape list, zero batch size, …).
    #[error("invalid request: {0}")]
    Config(String),
}

impl DataError {
    /// An I/O error on `path`.
    pub fn io(path: &Path, source: std::io::Error) -> DataError {
        DataError::Io { path: path.to_path_buf(), source }
    }

    /// A content error at `at`.
    pub fn format(at: Location, detail: impl Into<String>) -> DataError {
        DataError::Format { at, detail: detail.into() }
    }
}

/// A failed atomic write ([`hyperpose_io::write_atomic`]) is an I/O error naming its file.
impl From<hyperpose_io::WriteError> for DataError {
    fn from(e: hyperpose_io::WriteError) -> Self {
        DataError::Io { path: e.path, source: e.source }
    }
}
