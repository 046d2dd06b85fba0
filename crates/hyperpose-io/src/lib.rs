//! Output that is never half written, and the other small pieces every HyperPose crate
//! shares: the data, model, visualisation and command crates all write their files through
//! [`write_atomic`] / [`write_atomic_with`], check output paths before long work with
//! [`check_output_path`], and show progress with [`progress_bar`]. It depends on nothing of
//! the rest, so any crate may use it.
//!
//! ```
//! let dir = tempfile::tempdir()?;
//! let out = dir.path().join("report.json");
//! hyperpose_io::check_output_path(&out)?;
//! hyperpose_io::write_atomic(&out, b"{}")?;
//! assert_eq!(std::fs::read(&out)?, b"{}");
//! // A failed write leaves the old file as it was and no temporary file behind.
//! let failed = hyperpose_io::write_atomic_with(&out, |_tmp| Err(std::io::Error::other("disk full")));
//! assert_eq!(failed.unwrap_err().to_string(), "disk full");
//! assert_eq!(std::fs::read(&out)?, b"{}");
//! assert_eq!(std::fs::read_dir(dir.path())?.count(), 1);
//! // A folder that does not exist is refused before any work.
//! assert!(hyperpose_io::check_output_path(&dir.path().join("no/such/file.json")).is_err());
//! // A write that fails names the file once, with the cause as its source.
//! let e = hyperpose_io::write_atomic(&dir.path().join("no/such/file.json"), b"{}").unwrap_err();
//! assert!(e.to_string().starts_with("cannot write ") && e.to_string().ends_with("no/such/file.json"));
//! assert_eq!(e.source.kind(), std::io::ErrorKind::NotFound);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::fmt;
use std::fs::File;
use std::io::{self, Write};
use std::path::{Path, PathBuf};

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// The temporary sibling that [`write_atomic_with`] fills before renaming it over `path`:
/// `.NAME.tmpPID` in the same folder, so that the rename never crosses file systems.
pub fn temp_path(path: &Path) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    path.with_file_name(format!(".{name}.tmp{}", std::process::id()))
}

/// A file that could not be written: the path, and the I/O error as the cause
/// ([`std::error::Error::source`]), so that an error chain names each once.
#[derive(Debug)]
pub struct WriteError {
    /// The file that was to be written.
    pub path: PathBuf,
    /// Why it was not.
    pub source: io::Error,
}

impl fmt::Display for WriteError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "cannot write {}", self.path.display())
    }
}

impl std::error::Error for WriteError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        Some(&self.source)
    }
}

impl From<WriteError> for io::Error {
    fn from(e: WriteError) -> io::Error {
        io::Error::new(e.source.kind(), e)
    }
}

/// Writes `path` atomically: `write` fills a temporary file beside it ([`temp_path`]), which
/// is then fsynced and renamed over `path`, and the folder fsynced. Readers see the old file
/// or the whole new one; on any error the temporary file is removed and `path` is untouched.
///
/// `write` fails with the caller's own error type `E`, which this function hands back as it
/// is; its own failures (a path without a file name, the sync, the rename) come as a
/// [`WriteError`] converted into `E`. Every crate's error type converts from it, so this is
/// the one atomic write of the workspace.
pub fn write_atomic_with<E: From<WriteError>>(
    path: &Path,
    write: impl FnOnce(&Path) -> Result<(), E>,
) -> Result<(), E> {
    let failed = |source: io::Error| E::from(WriteError { path: path.to_path_buf(), source });
    if path.file_name().is_none() {
        return Err(failed(io::Error::new(io::ErrorKind::InvalidInput, "not a file name")));
    }
    let tmp = temp_path(path);
    let result = write(&tmp).and_then(|()| {
        let finish = || -> io::Result<()> {
            File::open(&tmp)?.sync_all()?;
            std::fs::rename(&tmp, path)?;
            if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
                // Makes the rename itself durable; a file system that cannot sync folders
                // (some network mounts) still has the renamed file.
                if let Ok(d) = File::open(dir) {
                    let _ = d.sync_all();
                }
            }
            Ok(())
        };
        finish().map_err(failed)
    });
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Writes `bytes` to `path` atomically ([`write_atomic_with`]), in one write.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), WriteError> {
    write_atomic_with(path, |tmp| {
        File::create(tmp)
            .and_then(|mut f| f.write_all(bytes))
            .map_err(|source| WriteError { path: path.to_path_buf(), source })
    })
}

/// Checks before a long job that `path` can receive a file: it is not a folder and its
/// folder exists. The message names the path and the problem.
pub fn check_output_path(path: &Path) -> Result<(), String> {
    if path.is_dir() {
        return Err(format!("output {} is a folder; give a file name", path.display()));
    }
    let parent = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    if !parent.is_dir() {
        return Err(format!("cannot write {}: folder {} does not exist", path.display(), parent.display()));
    }
    Ok(())
}

/// A bar with the ETA when the count is known, a counter with the rate otherwise, counting
/// `unit` (for example "images"); hidden when `quiet`.
pub fn progress_bar(total: Option<usize>, unit: &str, quiet: bool) -> ProgressBar {
    let bar = match total {
        Some(n) => ProgressBar::new(n as u64).with_style(
            ProgressStyle::with_template(&format!(
                "{{bar:40}} {{pos}}/{{len}} {unit} [{{elapsed_precise}} < {{eta_precise}}, {{per_sec}}]"
            ))
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
        ),
        None => ProgressBar::new_spinner().with_style(
            ProgressStyle::with_template(&format!("{{spinner}} {{pos}} {unit} [{{elapsed_precise}}, {{per_sec}}]"))
                .unwrap_or_else(|_| ProgressStyle::default_spinner()),
        ),
    };
    if quiet {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    }
    bar
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replaces_an_existing_file_and_leaves_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.bin");
        std::fs::write(&p, b"old").unwrap();
        write_atomic(&p, b"new contents").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"new contents");
        assert!(!temp_path(&p).exists());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn an_error_after_a_partial_write_keeps_the_old_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.bin");
        std::fs::write(&p, b"old").unwrap();
        let e = write_atomic_with(&p, |tmp| {
            std::fs::write(tmp, b"half")?;
            Err(io::Error::other("interrupted"))
        })
        .unwrap_err();
        assert_eq!(e.to_string(), "interrupted");
        assert_eq!(std::fs::read(&p).unwrap(), b"old");
        assert!(!temp_path(&p).exists());
    }

    #[test]
    fn a_missing_folder_fails_and_writes_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("missing").join("a.bin");
        let e = write_atomic(&p, b"x").unwrap_err();
        assert_eq!((e.path.as_path(), e.source.kind()), (p.as_path(), io::ErrorKind::NotFound));
        let msg = check_output_path(&p).unwrap_err();
        assert!(msg.contains("does not exist") && msg.contains("missing"), "{msg}");
        assert!(check_output_path(dir.path()).unwrap_err().contains("is a folder"));
    }

    /// A caller's error type, as each crate has one.
    #[derive(Debug)]
    enum CallerError {
        Own(&'static str),
        Write(WriteError),
    }

    impl From<WriteError> for CallerError {
        fn from(e: WriteError) -> Self {
            CallerError::Write(e)
        }
    }

    #[test]
    fn the_callers_error_passes_through_and_a_failed_rename_names_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.bin");
        let own = write_atomic_with(&p, |_| Err(CallerError::Own("encoder failed"))).unwrap_err();
        assert!(matches!(own, CallerError::Own("encoder failed")));
        // A folder with a file in it cannot be replaced by a rename.
        let taken = dir.path().join("taken");
        std::fs::create_dir(&taken).unwrap();
        std::fs::write(taken.join("x"), b"x").unwrap();
        let e = write_atomic_with(&taken, |tmp| std::fs::write(tmp, b"new").map_err(|_| CallerError::Own("io")));
        match e.unwrap_err() {
            CallerError::Write(w) => {
                assert_eq!(w.path, taken);
                assert_eq!(w.to_string(), format!("cannot write {}", taken.display()));
                assert!(std::error::Error::source(&w).is_some());
            }
            other => panic!("expected a WriteError, got {other:?}"),
        }
        assert!(!temp_path(&taken).exists());
        // No file name at all.
        let e = write_atomic(Path::new("/"), b"x").unwrap_err();
        assert_eq!(e.source.kind(), io::ErrorKind::InvalidInput);
        assert_eq!(e.source.to_string(), "not a file name");
    }

    #[test]
    fn progress_bars_count_and_hide() {
        let bar = progress_bar(Some(10), "images", true);
        bar.inc(3);
        assert_eq!(bar.position(), 3);
        assert_eq!(bar.length(), Some(10));
        assert!(bar.is_hidden());
        assert_eq!(progress_bar(None, "images", true).length(), None);
    }
}
