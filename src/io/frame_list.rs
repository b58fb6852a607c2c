//! Frame sequences named on a command line or by a caller: image files, folders (their image
//! files sorted by name) or `*` / `?` patterns in the file name (`reward --frames`, the Python
//! package's `reward_curve`).

use super::file::require_file;
use crate::error::{Error, Result};
use std::path::{Path, PathBuf};

const OP: &str = "frames";

fn is_image(p: &Path) -> bool {
    let ext = p.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase);
    matches!(ext.as_deref(), Some("png" | "jpg" | "jpeg"))
}

/// `*` and `?` wildcard match of a whole name.
fn wildcard(pattern: &[u8], name: &[u8]) -> bool {
    match (pattern.first(), name.first()) {
        (None, None) => true,
        (Some(b'*'), _) => {
            wildcard(&pattern[1..], name) || (!name.is_empty() && wildcard(pattern, &name[1..]))
        }
        (Some(b'?'), Some(_)) => wildcard(&pattern[1..], &name[1..]),
        (Some(a), Some(b)) if a == b => wildcard(&pattern[1..], &name[1..]),
        _ => false,
    }
}

fn sorted_dir(dir: &Path, keep: impl Fn(&Path) -> bool) -> Result<Vec<PathBuf>> {
    let io = |source| Error::Io { path: dir.display().to_string(), source };
    let mut files = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(io)? {
        let p = entry.map_err(io)?.path();
        if p.is_file() && keep(&p) {
            files.push(p);
        }
    }
    files.sort();
    Ok(files)
}

/// The frame files `arg` names, in order: the file itself, a folder's `.png` / `.jpg` / `.jpeg`
/// files sorted by name, or the files whose names match a pattern with `*` and `?`. A folder
/// without images, a pattern that matches nothing and a missing file are errors naming `arg`.
pub fn expand_frames(arg: &str) -> Result<Vec<PathBuf>> {
    let path = Path::new(arg);
    if path.is_dir() {
        let files = sorted_dir(path, is_image)?;
        if files.is_empty() {
            return Err(Error::invalid(OP, format!("{arg}: no .png or .jpg files in this directory")));
        }
        return Ok(files);
    }
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
    if name.contains(['*', '?']) {
        let parent = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
        let files = sorted_dir(parent, |p| {
            p.file_name().and_then(|n| n.to_str()).is_some_and(|n| wildcard(name.as_bytes(), n.as_bytes()))
        })?;
        if files.is_empty() {
            return Err(Error::invalid(OP, format!("{arg}: no file matches")));
        }
        return Ok(files);
    }
    require_file(path)?;
    Ok(vec![path.to_path_buf()])
}

#[cfg(test)]
mod tests {
    use super::wildcard;

    #[test]
    fn wildcards_match_whole_names() {
        assert!(wildcard(b"frame_*.png", b"frame_001.png"));
        assert!(wildcard(b"f?.jpg", b"f1.jpg"));
        assert!(!wildcard(b"f?.jpg", b"f12.jpg"));
        assert!(!wildcard(b"*.png", b"a.png.bak"));
        assert!(wildcard(b"*", b""));
    }
}
