//! Atomic file writes and the training checkpoint format.
//!
//! A checkpoint in a run folder is three files, each written atomically (temp file in the
//! same folder, fsync, rename, fsync of the folder), `state.json` last so that it only ever
//! points at complete weight files:
//!
//! - `weights.safetensors`: every model parameter and batch-norm buffer;
//! - `optimizer.safetensors`: Adam's moments `m.<param>`, `v.<param>`;
//! - `state.json`: [`CheckpointState`] (effective config, step, Adam step, RNG state).
//!
//! A checkpoint is committed by the rename of `state.json`: [`write_checkpoint`] first
//! writes the weight files completely under step-stamped names (`.weights.safetensors.step-K`),
//! then `state.json`, then renames the stamped files into place. [`CheckpointState::read`]
//! finishes those renames when a process was killed between them (the stamped files of the
//! committed step are complete), and stamped files of an uncommitted step are leftovers that
//! [`remove_leftovers`] deletes. A process killed at any moment (SIGKILL; power loss after
//! the fsyncs) therefore leaves a folder that reads as exactly one complete checkpoint, with
//! weights, optimiser moments and step from the same iteration.
//!
//! [`RunLock`] keeps two processes from writing one run folder at once.

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::config::TrainConfig;
use crate::error::{ModelError, Result};

/// File name of the model weights in a run folder.
pub const WEIGHTS_FILE: &str = "weights.safetensors";
/// File name of the optimiser moments in a run folder.
pub const OPTIMIZER_FILE: &str = "optimizer.safetensors";
/// File name of the checkpoint state in a run folder.
pub const STATE_FILE: &str = "state.json";
/// File name of the effective configuration in a run folder.
pub const CONFIG_FILE: &str = "config.toml";
/// File name of the metrics log in a run folder.
pub const METRICS_FILE: &str = "metrics.jsonl";

/// What `state.json` holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckpointState {
    /// Format version (1).
    pub version: u32,
    /// The effective training configuration.
    pub config: TrainConfig,
    /// Number of completed training iterations.
    pub step: u64,
    /// Adam's step count.
    pub adam_step: u64,
    /// RNG state: every random draw of step k is a pure function of (seed, k), so the seed
    /// and the step are the whole state; both are recorded for clarity.
    pub rng_seed: u64,
    /// Wall-clock seconds spent training up to this checkpoint.
    pub seconds: f64,
    /// Sum of the losses since the last metrics line (a checkpoint between two lines), so
    /// that a resumed run logs the same means as an uninterrupted one.
    #[serde(default)]
    pub log_loss_sum: f64,
    /// How many losses that sum holds.
    #[serde(default)]
    pub log_loss_count: u64,
}

/// Files a checkpoint writes before `state.json`, in the order written.
pub const CHECKPOINT_FILES: [&str; 2] = [WEIGHTS_FILE, OPTIMIZER_FILE];

/// Writes one checkpoint file, atomically, at the path it is given.
pub type FileWriter<'a> = &'a dyn Fn(&Path) -> Result<()>;

/// Where checkpoint file `name` of step `step` waits for the commit.
fn stamped(run_dir: &Path, name: &str, step: u64) -> PathBuf {
    run_dir.join(format!(".{name}.step-{step}"))
}

/// Writes a complete checkpoint: each of `files` (a name from [`CHECKPOINT_FILES`] and a
/// writer that writes the given path atomically, e.g. with [`hyperpose_io::write_atomic_with`]) under a
/// step-stamped name, then `state` (the commit), then the stamped files are renamed into
/// place.
pub fn write_checkpoint(run_dir: &Path, state: &CheckpointState, files: &[(&str, FileWriter<'_>)]) -> Result<()> {
    for (name, write) in files {
        write(&stamped(run_dir, name, state.step))?;
    }
    state.write(run_dir)?;
    finish_commit(run_dir, state.step)
}

/// Renames the stamped files of committed step `step` into place (a no-op when a previous
/// call, or another process, already did).
fn finish_commit(run_dir: &Path, step: u64) -> Result<()> {
    let mut renamed = false;
    for name in CHECKPOINT_FILES {
        let from = stamped(run_dir, name, step);
        match std::fs::rename(&from, run_dir.join(name)) {
            Ok(()) => renamed = true,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(ModelError::io(&from, e)),
        }
    }
    if renamed {
        sync_dir(run_dir);
    }
    Ok(())
}

/// Deletes what an interrupted process may have left in a run folder: temporary files of
/// atomic writes and stamped checkpoint files of a step that was never committed. Call it
/// only while holding the folder's [`RunLock`] (a live writer's files look the same).
pub fn remove_leftovers(run_dir: &Path) -> Result<()> {
    let entries = std::fs::read_dir(run_dir).map_err(|e| ModelError::io(run_dir, e))?;
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        // `.NAME.tmpPID`, `.NAME.step-K` and `..NAME.step-K.tmpPID`, and the `.tmpXXXXXX` of
        // the `tempfile` crate, through which the safetensors writer writes.
        let bare = name.trim_start_matches('.');
        let tempfile_crate = name.len() == 10 && name.starts_with(".tmp");
        let ours = tempfile_crate
            || name.starts_with('.')
                && [METRICS_FILE, STATE_FILE, CONFIG_FILE, WEIGHTS_FILE, OPTIMIZER_FILE, "run.json"]
                    .iter()
                    .any(|f| bare.starts_with(&format!("{f}.tmp")) || bare.starts_with(&format!("{f}.step-")));
        if ours {
            let path = entry.path();
            std::fs::remove_file(&path).map_err(|e| ModelError::io(&path, e))?;
        }
    }
    Ok(())
}

fn sync_dir(dir: &Path) {
    // Persist renames; not every platform can open a folder, so best effort.
    if let Ok(d) = File::open(dir) {
        let _ = d.sync_all();
    }
}

impl CheckpointState {
    /// Reads `state.json` of a run folder, first finishing a commit that an interrupted
    /// process left half done (see the module documentation), so that the weight files
    /// beside it are those of its step.
    pub fn read(run_dir: &Path) -> Result<Self> {
        let path = run_dir.join(STATE_FILE);
        let text = std::fs::read_to_string(&path).map_err(|e| ModelError::io(&path, e))?;
        let state: CheckpointState =
            serde_json::from_str(&text).map_err(|e| ModelError::Json { path: path.clone(), message: e.to_string() })?;
        finish_commit(run_dir, state.step)?;
        Ok(state)
    }

    /// Writes `state.json` into a run folder atomically.
    pub fn write(&self, run_dir: &Path) -> Result<()> {
        let path = run_dir.join(STATE_FILE);
        let text = serde_json::to_string_pretty(self)
            .map_err(|e| ModelError::Json { path: path.clone(), message: e.to_string() })?;
        Ok(hyperpose_io::write_atomic(&path, text.as_bytes())?)
    }
}

/// File name of the lock a training process holds on its run folder.
pub const LOCK_FILE: &str = "train.lock";

/// Exclusive use of a run folder by one training process: an advisory `flock` on
/// `RUN_DIR/train.lock`, which the kernel releases when the process ends however it ends, so a
/// killed run leaves no lock behind that blocks the next one (the file may stay; it is locked
/// again, not trusted). Dropping the lock deletes the file. On platforms without `flock` the
/// lock is not enforced.
#[derive(Debug)]
pub struct RunLock {
    dir: PathBuf,
    path: PathBuf,
    _file: File,
}

impl RunLock {
    /// Takes the lock of `run_dir` (created if needed), or fails naming the process that
    /// holds it.
    pub fn acquire(run_dir: &Path) -> Result<RunLock> {
        std::fs::create_dir_all(run_dir).map_err(|e| ModelError::io(run_dir, e))?;
        let path = run_dir.join(LOCK_FILE);
        // A holder deletes the file before unlocking, so a lock taken on a file that is no
        // longer at the path is a lock on nothing: take it again.
        for _ in 0..16 {
            let file = std::fs::OpenOptions::new()
                .read(true)
                .write(true)
                .create(true)
                .truncate(false)
                .open(&path)
                .map_err(|e| ModelError::io(&path, e))?;
            if !try_lock(&file).map_err(|e| ModelError::io(&path, e))? {
                let holder = std::fs::read_to_string(&path).unwrap_or_default();
                let holder = holder.trim();
                let who = if holder.is_empty() { String::new() } else { format!(" (pid {holder})") };
                return Err(ModelError::Invalid(format!(
                    "{} is in use by another training process{who}: two runs cannot write one run folder; \
                     wait for it to end or stop it (lock file {})",
                    run_dir.display(),
                    path.display()
                )));
            }
            if same_file(&file, &path) {
                let mut f = &file;
                let _ = f.set_len(0);
                let _ = write!(f, "{}", std::process::id());
                return Ok(RunLock { dir: run_dir.to_path_buf(), path, _file: file });
            }
        }
        Err(ModelError::Invalid(format!("{}: could not take the run folder's lock", path.display())))
    }
}

impl RunLock {
    /// The run folder this lock is for.
    pub fn dir(&self) -> &Path {
        &self.dir
    }
}

impl Drop for RunLock {
    fn drop(&mut self) {
        // Delete while still locked (the file closes after this), so nobody locks a file
        // that is about to vanish without noticing (see `acquire`).
        let _ = std::fs::remove_file(&self.path);
    }
}

#[cfg(unix)]
fn try_lock(file: &File) -> std::io::Result<bool> {
    use std::os::unix::io::AsRawFd;
    // SAFETY: flock on a file descriptor this function borrows for the call's duration.
    let rc = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
    if rc == 0 {
        return Ok(true);
    }
    let err = std::io::Error::last_os_error();
    if err.raw_os_error() == Some(libc::EWOULDBLOCK) {
        Ok(false)
    } else {
        Err(err)
    }
}

#[cfg(not(unix))]
fn try_lock(_file: &File) -> std::io::Result<bool> {
    Ok(true)
}

#[cfg(unix)]
fn same_file(file: &File, path: &Path) -> bool {
    use std::os::unix::fs::MetadataExt;
    match (file.metadata(), std::fs::metadata(path)) {
        (Ok(a), Ok(b)) => a.dev() == b.dev() && a.ino() == b.ino(),
        _ => false,
    }
}

#[cfg(not(unix))]
fn same_file(_file: &File, path: &Path) -> bool {
    path.exists()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("hyperpose-ckpt-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn a_second_lock_is_refused_and_a_released_one_is_free() {
        let d = dir("lock");
        let first = RunLock::acquire(&d).unwrap();
        // flock locks belong to open file descriptions, so a second open in this process
        // conflicts just as another process would.
        let e = RunLock::acquire(&d).unwrap_err().to_string();
        assert!(e.contains("in use by another training process") && e.contains(&std::process::id().to_string()), "{e}");
        drop(first);
        assert!(!d.join(LOCK_FILE).exists(), "the lock file is removed on release");
        // A stale lock file (left by a killed process) holds no lock.
        std::fs::write(d.join(LOCK_FILE), "999999").unwrap();
        let again = RunLock::acquire(&d).unwrap();
        drop(again);
        std::fs::remove_dir_all(d).unwrap();
    }

    fn state(step: u64) -> CheckpointState {
        CheckpointState {
            version: 1,
            config: TrainConfig::default(),
            step,
            adam_step: step,
            rng_seed: 0,
            seconds: 0.0,
            log_loss_sum: 0.0,
            log_loss_count: 0,
        }
    }

    /// A process killed after the commit but before the renames: reading finishes them; a
    /// process killed before the commit: its stamped files are leftovers, the old checkpoint
    /// stands.
    #[test]
    fn half_done_commits_are_finished_and_uncommitted_files_ignored() {
        let d = dir("commit");
        let w = |text: &'static str| move |p: &Path| Ok(hyperpose_io::write_atomic(p, text.as_bytes())?);
        let (w1, o1) = (w("weights 1"), w("moments 1"));
        write_checkpoint(&d, &state(1), &[(WEIGHTS_FILE, &w1), (OPTIMIZER_FILE, &o1)]).unwrap();
        assert_eq!(std::fs::read_to_string(d.join(WEIGHTS_FILE)).unwrap(), "weights 1");
        // Killed after the commit of step 2, before any rename.
        hyperpose_io::write_atomic(&stamped(&d, WEIGHTS_FILE, 2), b"weights 2").unwrap();
        hyperpose_io::write_atomic(&stamped(&d, OPTIMIZER_FILE, 2), b"moments 2").unwrap();
        state(2).write(&d).unwrap();
        assert_eq!(CheckpointState::read(&d).unwrap().step, 2);
        assert_eq!(std::fs::read_to_string(d.join(WEIGHTS_FILE)).unwrap(), "weights 2");
        assert_eq!(std::fs::read_to_string(d.join(OPTIMIZER_FILE)).unwrap(), "moments 2");
        // Killed while writing step 3, before its commit.
        hyperpose_io::write_atomic(&stamped(&d, WEIGHTS_FILE, 3), b"weights 3").unwrap();
        std::fs::write(d.join(format!(".{OPTIMIZER_FILE}.tmp12345")), b"half").unwrap();
        std::fs::write(d.join(format!("..{OPTIMIZER_FILE}.step-3.tmp12345")), b"half").unwrap();
        std::fs::write(d.join(".tmpAb12Cd"), b"half").unwrap();
        assert_eq!(CheckpointState::read(&d).unwrap().step, 2);
        assert_eq!(std::fs::read_to_string(d.join(WEIGHTS_FILE)).unwrap(), "weights 2");
        remove_leftovers(&d).unwrap();
        let mut left: Vec<String> =
            std::fs::read_dir(&d).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
        left.sort();
        assert_eq!(left, [OPTIMIZER_FILE, STATE_FILE, WEIGHTS_FILE]);
        std::fs::remove_dir_all(d).unwrap();
    }
}
