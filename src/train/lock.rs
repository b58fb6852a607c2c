//! One training run per folder: [`RunLock`] holds an exclusive lock on `OUT/train.lock` for as long
//! as a run lives, so a second run started on the same folder is refused instead of interleaving
//! its metrics and overwriting checkpoints.
//!
//! The lock is the operating system's advisory file lock (`File::try_lock`: `flock` on Unix,
//! `LockFileEx` on Windows), so the system releases it when the holder exits in any way, a crash
//! or SIGKILL included: there is never a stale lock to detect or break. The file holds the holder's
//! process id, for the message the refused run prints, and is removed when the lock is dropped.

use crate::error::{Error, Result};
use std::fs::{File, OpenOptions, TryLockError};
use std::io::Write;
use std::path::{Path, PathBuf};

/// The lock file's name inside the run folder.
pub const LOCK_FILE: &str = "train.lock";

/// An exclusive lock on a run folder, released (and its file removed) on drop.
#[derive(Debug)]
pub struct RunLock {
    dir: PathBuf,
    path: PathBuf,
    file: Option<File>,
}

fn io_err(path: &Path, source: std::io::Error) -> Error {
    Error::Io { path: path.display().to_string(), source }
}

/// Whether `path` still names the file `file` is open on (it may have been removed and made anew
/// by a holder that released it in between).
#[cfg(unix)]
fn same_file(file: &File, path: &Path) -> bool {
    use std::os::unix::fs::MetadataExt;
    match (file.metadata(), std::fs::metadata(path)) {
        (Ok(a), Ok(b)) => a.dev() == b.dev() && a.ino() == b.ino(),
        _ => false,
    }
}
#[cfg(not(unix))]
fn same_file(_: &File, path: &Path) -> bool {
    path.exists()
}

impl RunLock {
    /// Creates `dir` if needed and locks it, or says which process holds it.
    pub fn acquire(dir: &Path) -> Result<RunLock> {
        std::fs::create_dir_all(dir).map_err(|e| io_err(dir, e))?;
        let path = dir.join(LOCK_FILE);
        for _ in 0..16 {
            let file = OpenOptions::new()
                .read(true)
                .write(true)
                .create(true)
                .truncate(false)
                .open(&path)
                .map_err(|e| io_err(&path, e))?;
            match file.try_lock() {
                Ok(()) => {}
                Err(TryLockError::WouldBlock) => {
                    let holder = std::fs::read_to_string(&path).unwrap_or_default();
                    let holder = match holder.trim() {
                        "" => "another process".to_string(),
                        pid => format!("process {pid}"),
                    };
                    return Err(Error::invalid(
                        "train",
                        format!(
                            "{} is in use by another training run ({holder} holds {}); wait for it to end \
                             or choose another --out",
                            dir.display(),
                            path.display()
                        ),
                    ));
                }
                Err(TryLockError::Error(e)) => return Err(io_err(&path, e)),
            }
            if !same_file(&file, &path) {
                // The holder released and removed the file between our open and our lock.
                continue;
            }
            file.set_len(0).map_err(|e| io_err(&path, e))?;
            (&file)
                .write_all(format!("{}\n", std::process::id()).as_bytes())
                .map_err(|e| io_err(&path, e))?;
            let dir = std::fs::canonicalize(dir).map_err(|e| io_err(dir, e))?;
            return Ok(RunLock { dir, path, file: Some(file) });
        }
        Err(Error::invalid("train", format!("{}: could not take the lock in 16 tries", path.display())))
    }

    /// The folder another process of the same data-parallel run has locked (rank 0 holds the
    /// lock for every rank; this one neither takes nor removes it).
    pub fn follow(dir: &Path) -> Result<RunLock> {
        let path = dir.join(LOCK_FILE);
        if !path.exists() {
            return Err(Error::invalid(
                "train",
                format!(
                    "{} is not locked by rank 0 of this run ({} is missing)",
                    dir.display(),
                    path.display()
                ),
            ));
        }
        let dir = std::fs::canonicalize(dir).map_err(|e| io_err(dir, e))?;
        Ok(RunLock { dir, path, file: None })
    }

    /// The locked folder (canonical path).
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Whether this lock is on `dir`.
    pub fn covers(&self, dir: &Path) -> bool {
        std::fs::canonicalize(dir).is_ok_and(|d| d == self.dir)
    }
}

impl Drop for RunLock {
    fn drop(&mut self) {
        // Removed while still held, so a run that opens the file after this sees a new one
        // (by the holder only: a follower holds nothing).
        if let Some(file) = self.file.take() {
            let _ = std::fs::remove_file(&self.path);
            drop(file);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_lock_on_a_folder_is_refused_until_the_first_is_dropped() {
        let dir = std::env::temp_dir().join(format!("decisionnce-lock-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let first = RunLock::acquire(&dir).unwrap();
        assert!(first.covers(&dir));
        let held = std::fs::read_to_string(dir.join(LOCK_FILE)).unwrap();
        assert_eq!(held.trim(), std::process::id().to_string());
        let err = RunLock::acquire(&dir).unwrap_err().to_string();
        assert!(err.contains(&dir.display().to_string()), "{err}");
        assert!(err.contains(&format!("process {}", std::process::id())), "{err}");
        drop(first);
        assert!(!dir.join(LOCK_FILE).exists(), "the lock file goes with the lock");
        let again = RunLock::acquire(&dir).unwrap();
        drop(again);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
