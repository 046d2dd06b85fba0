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
//! assert!(failed.is_err());
//! assert_eq!(std::fs::read(&out)?, b"{}");
//! assert_eq!(std::fs::read_dir(dir.path())?.count(), 1);
//! // A folder that does not exist is refused before any work.
//! assert!(hyperpose_io::check_output_path(&dir.path().join("no/such/file.json")).is_err());
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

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

/// Writes `path` atomically: `write` fills a temporary file beside it ([`temp_path`]), which
/// is then fsynced and renamed over `path`, and the folder fsynced. Readers see the old file
/// or the whole new one; on any error the temporary file is removed and `path` is untouched.
pub fn write_atomic_with(path: &Path, write: impl FnOnce(&Path) -> io::Result<()>) -> io::Result<()> {
    let tmp = temp_path(path);
    let result = write(&tmp).and_then(|()| {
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
    });
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Writes `bytes` to `path` atomically ([`write_atomic_with`]), in one write.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> io::Result<()> {
    write_atomic_with(path, |tmp| File::create(tmp)?.write_all(bytes))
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
        assert!(write_atomic(&p, b"x").is_err());
        let msg = check_output_path(&p).unwrap_err();
        assert!(msg.contains("does not exist") && msg.contains("missing"), "{msg}");
        assert!(check_output_path(dir.path()).unwrap_err().contains("is a folder"));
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
