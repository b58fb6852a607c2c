//! Training checkpoints: one safetensors file per save holding the model under its own tensor names
//! (so `decisionnce embed` and any CLIP loader read it directly), the optimizer moments under
//! `optimizer.exp_avg.<name>` / `optimizer.exp_avg_sq.<name>`, and everything else a resume needs
//! (step, schedule, loader position, RNG state, run configuration) as JSON in the file's metadata.
//!
//! Files are written to a temporary name, flushed and renamed, so a crash mid-write never leaves a
//! truncated checkpoint where the newest one is looked for.

pub use crate::clip::checkpoint::HostTensor;
use crate::error::{Error, Result};
use crate::io::safetensors::{self, TensorFile};
use std::io::Write;
use std::path::{Path, PathBuf};

/// Metadata key under which the JSON training state is stored.
pub const STATE_KEY: &str = "decisionnce.train_state";

fn io_err(path: &Path, source: std::io::Error) -> Error {
    Error::Io { path: path.display().to_string(), source }
}

/// The file name of the checkpoint written at `step`.
pub fn file_name(step: u64) -> String {
    format!("step-{step:08}.safetensors")
}

/// Writes `tensors` and `state` to `dir/step-XXXXXXXX.safetensors` atomically; returns its path.
pub fn save(
    dir: &Path,
    step: u64,
    tensors: &[(String, HostTensor)],
    state: &serde_json::Value,
) -> Result<PathBuf> {
    std::fs::create_dir_all(dir).map_err(|e| io_err(dir, e))?;
    let views: Vec<(&str, &[usize], &[f32])> =
        tensors.iter().map(|(n, t)| (n.as_str(), t.shape.as_slice(), t.data.as_slice())).collect();
    let state_text = state.to_string();
    let bytes = safetensors::serialize_f32(&views, &[(STATE_KEY, &state_text)])?;
    let path = dir.join(file_name(step));
    let tmp = dir.join(format!(".{}.tmp", file_name(step)));
    {
        let mut f = std::fs::File::create(&tmp).map_err(|e| io_err(&tmp, e))?;
        f.write_all(&bytes).map_err(|e| io_err(&tmp, e))?;
        f.sync_all().map_err(|e| io_err(&tmp, e))?;
    }
    std::fs::rename(&tmp, &path).map_err(|e| io_err(&path, e))?;
    Ok(path)
}

/// The newest checkpoint in `dir` (highest step), if any.
pub fn latest(dir: &Path) -> Result<Option<PathBuf>> {
    if !dir.exists() {
        return Ok(None);
    }
    let mut best: Option<(u64, PathBuf)> = None;
    for entry in std::fs::read_dir(dir).map_err(|e| io_err(dir, e))? {
        let path = entry.map_err(|e| io_err(dir, e))?.path();
        let Some(name) = path.file_name().and_then(|n| n.to_str()) else { continue };
        let Some(step) = name.strip_prefix("step-").and_then(|s| s.strip_suffix(".safetensors")) else {
            continue;
        };
        if let Ok(step) = step.parse::<u64>() {
            if best.as_ref().is_none_or(|(b, _)| step > *b) {
                best = Some((step, path));
            }
        }
    }
    Ok(best.map(|(_, p)| p))
}

/// Reads a checkpoint written by [`save`]: its tensors (sorted by name) and its JSON state.
pub fn load(path: &Path) -> Result<(Vec<(String, HostTensor)>, serde_json::Value)> {
    let file = TensorFile::open(path)?;
    let bad = |detail: String| Error::invalid("checkpoint", format!("{}: {detail}", path.display()));
    let state_text = file
        .metadata(STATE_KEY)
        .ok_or_else(|| bad(format!("no '{STATE_KEY}' metadata: not a training checkpoint")))?;
    let state: serde_json::Value = serde_json::from_str(&state_text).map_err(|e| bad(e.to_string()))?;
    let mut tensors = Vec::new();
    for name in file.names() {
        let (data, shape) = file.f32(&name)?;
        tensors.push((name, HostTensor::new(&shape, data)?));
    }
    Ok((tensors, state))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn save_load_latest_roundtrip() {
        let dir = std::env::temp_dir().join(format!("decisionnce-ckpt-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        assert!(latest(&dir).unwrap().is_none());
        let t = HostTensor::new(&[2, 3], vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]).unwrap();
        let state = serde_json::json!({"step": 7, "loader": {"epoch": 1, "batch": 3}});
        save(&dir, 7, &[("w".into(), t.clone())], &state).unwrap();
        save(&dir, 12, &[("w".into(), t.clone())], &serde_json::json!({"step": 12})).unwrap();
        let newest = latest(&dir).unwrap().unwrap();
        assert!(newest.ends_with(file_name(12)));
        let (tensors, st) = load(&dir.join(file_name(7))).unwrap();
        assert_eq!(tensors, vec![("w".to_string(), t)]);
        assert_eq!(st, state);
        // A file that is not a checkpoint is an error naming it.
        let junk = dir.join("step-00000099.safetensors");
        std::fs::write(&junk, b"not a checkpoint").unwrap();
        assert!(load(&junk).unwrap_err().to_string().contains("step-00000099"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
