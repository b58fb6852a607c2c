//! Writing files so that a failure never leaves a truncated file where a good one was: the bytes go
//! to a temporary file in the same folder, are flushed to disk, and are renamed over the target
//! (atomic on POSIX file systems). On any failure the temporary file is removed and the target is
//! untouched.

use crate::error::{Error, Result};
use std::io::Write;
use std::path::{Path, PathBuf};

fn io_err(path: &Path, source: std::io::Error) -> Error {
    Error::Io { path: path.display().to_string(), source }
}

/// An error naming `path` unless it is an existing file ("no such file", or "not a file" for a
/// folder).
pub fn require_file(path: &Path) -> Result<()> {
    if path.is_file() {
        return Ok(());
    }
    let kind = if path.exists() { std::io::ErrorKind::Other } else { std::io::ErrorKind::NotFound };
    let reason = if path.exists() { "not a file" } else { "no such file" };
    Err(io_err(path, std::io::Error::new(kind, reason)))
}

/// The temporary name `path` is written under first: `.NAME.tmp` beside it.
pub fn temporary_path(path: &Path) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    path.with_file_name(format!(".{name}.tmp"))
}

/// Writes `bytes` to `path` atomically (see the module comment).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    if path.is_dir() {
        return Err(io_err(path, std::io::Error::other("is a folder, not a file")));
    }
    let tmp = temporary_path(path);
    let written = (|| -> std::io::Result<()> {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()
    })();
    if let Err(e) = written {
        let _ = std::fs::remove_file(&tmp);
        return Err(io_err(&tmp, e));
    }
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        io_err(path, e)
    })
}

/// Refuses an output path that names one of `inputs`, so writing the output cannot replace an
/// input: the same path string, or (when both exist) the same file reached another way (after
/// canonicalisation, or as a hard link on Unix). `op` names the command in the error.
pub fn refuse_overwrite_input(out: &Path, inputs: &[&Path], op: &'static str) -> Result<()> {
    for &input in inputs {
        if out == input || same_existing_file(out, input) {
            return Err(Error::invalid(
                op,
                format!(
                    "the output {} is the input {}: refusing to overwrite an input, choose another output path",
                    out.display(),
                    input.display()
                ),
            ));
        }
    }
    Ok(())
}

/// Whether both paths exist and are the same file.
fn same_existing_file(a: &Path, b: &Path) -> bool {
    if let (Ok(ca), Ok(cb)) = (a.canonicalize(), b.canonicalize())
        && ca == cb
    {
        return true;
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        if let (Ok(ma), Ok(mb)) = (std::fs::metadata(a), std::fs::metadata(b)) {
            return ma.dev() == mb.dev() && ma.ino() == mb.ino();
        }
    }
    false
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_failed_write_keeps_the_old_file_and_leaves_no_temporary() {
        let dir = std::env::temp_dir().join(format!("decisionnce-atomic-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("out.bin");
        write_atomic(&path, b"first").unwrap();
        write_atomic(&path, b"second").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"second");
        // A temporary that cannot be created (a folder is in its way) fails the write cleanly.
        std::fs::create_dir_all(temporary_path(&path)).unwrap();
        assert!(write_atomic(&path, b"third").is_err());
        assert_eq!(std::fs::read(&path).unwrap(), b"second");
        std::fs::remove_dir_all(temporary_path(&path)).unwrap();
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1, "only the target is left");
        // A folder as the target is refused before anything is written.
        assert!(write_atomic(&dir, b"x").is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_output_may_not_be_an_input() {
        let dir = std::env::temp_dir().join(format!("decisionnce-refuse-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let input = dir.join("in.safetensors");
        std::fs::write(&input, b"x").unwrap();
        let other = dir.join("out.safetensors");
        assert!(refuse_overwrite_input(&other, &[&input], "t").is_ok());
        assert!(refuse_overwrite_input(&input, &[&input], "t").is_err());
        // The same file reached through another path.
        let roundabout = dir.join(".").join("in.safetensors");
        let e = refuse_overwrite_input(&roundabout, &[&input], "t").unwrap_err().to_string();
        assert!(e.contains("refusing to overwrite"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
