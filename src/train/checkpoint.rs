//! Training checkpoints: one safetensors file per save holding the model's state dict under its own
//! tensor names, `num_batches_tracked` as I64 as in CLIP's own state dicts (so `decisionnce embed`
//! and any CLIP loader read it directly), the optimizer moments under
//! `optimizer.exp_avg.<name>` / `optimizer.exp_avg_sq.<name>`, and everything else a resume needs
//! (step, schedule, loader position, RNG state, run configuration) as JSON in the file's metadata.
//!
//! Files are written to a temporary name, flushed and renamed, so a crash mid-write never leaves a
//! truncated checkpoint where the newest one is looked for.

use crate::error::{Error, Result};
pub use crate::io::HostTensor;
use crate::io::safetensors::{self, TensorFile};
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

/// The tensors of `tensors` holding NaN or infinite values, with how many each holds, in order.
pub fn non_finite(tensors: &[(String, HostTensor)]) -> Vec<(String, usize)> {
    tensors
        .iter()
        .filter_map(|(name, t)| {
            let bad = t.non_finite();
            (bad > 0).then(|| (name.clone(), bad))
        })
        .collect()
}

/// "N of M tensors hold non-finite values (first: a (k of n values), ...)" for a [`non_finite`] list.
pub fn describe_non_finite(bad: &[(String, usize)], tensors: &[(String, HostTensor)]) -> String {
    let size = |name: &str| tensors.iter().find(|(n, _)| n == name).map_or(0, |(_, t)| t.data.len());
    let first: Vec<String> =
        bad.iter().take(5).map(|(n, k)| format!("{n} ({k} of {} values)", size(n))).collect();
    let more = if bad.len() > 5 { format!(" and {} more", bad.len() - 5) } else { String::new() };
    format!(
        "{} of {} tensors hold NaN or infinite values (first: {}{more})",
        bad.len(),
        tensors.len(),
        first.join(", ")
    )
}

/// Writes `tensors` (each stored in its [`HostTensor::dtype`] as [`safetensors::serialize`] does)
/// and `state` to `dir/step-XXXXXXXX.safetensors` atomically; returns its path.
/// Tensors with NaN or infinite values are refused (nothing is written): a checkpoint is only ever
/// a state worth resuming from. A failed write leaves no temporary file behind.
pub fn save(
    dir: &Path,
    step: u64,
    tensors: &[(String, HostTensor)],
    state: &serde_json::Value,
) -> Result<PathBuf> {
    let bad = non_finite(tensors);
    if !bad.is_empty() {
        return Err(Error::invalid(
            "checkpoint",
            format!("{} not written: {}", file_name(step), describe_non_finite(&bad, tensors)),
        ));
    }
    std::fs::create_dir_all(dir).map_err(|e| io_err(dir, e))?;
    let views = tensors.iter().map(|(n, t)| (n.as_str(), t.shape.as_slice(), t.data.as_slice(), t.dtype));
    let state_text = state.to_string();
    let bytes = safetensors::serialize(views, &[(STATE_KEY, &state_text)])?;
    let path = dir.join(file_name(step));
    // A temporary in the same folder, renamed into place; removed if anything fails.
    crate::io::write_atomic(&path, &bytes)?;
    Ok(path)
}

/// The checkpoints in `dir` (by file name), oldest first, with their steps.
pub fn list(dir: &Path) -> Result<Vec<(u64, PathBuf)>> {
    if !dir.exists() {
        return Ok(Vec::new());
    }
    let mut found = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(|e| io_err(dir, e))? {
        let path = entry.map_err(|e| io_err(dir, e))?.path();
        let Some(name) = path.file_name().and_then(|n| n.to_str()) else { continue };
        let Some(step) = name.strip_prefix("step-").and_then(|s| s.strip_suffix(".safetensors")) else {
            continue;
        };
        if let Ok(step) = step.parse::<u64>() {
            found.push((step, path));
        }
    }
    found.sort();
    Ok(found)
}

/// Removes the temporaries of checkpoint writes cut short (a crash or kill while saving) from
/// `dir`; returns how many there were. Only for the holder of the folder's run lock.
pub fn remove_temporaries(dir: &Path) -> Result<usize> {
    let mut removed = 0;
    if !dir.exists() {
        return Ok(0);
    }
    for entry in std::fs::read_dir(dir).map_err(|e| io_err(dir, e))? {
        let path = entry.map_err(|e| io_err(dir, e))?.path();
        let Some(name) = path.file_name().and_then(|n| n.to_str()) else { continue };
        if name.starts_with(".step-") && name.ends_with(".safetensors.tmp") {
            std::fs::remove_file(&path).map_err(|e| io_err(&path, e))?;
            removed += 1;
        }
    }
    Ok(removed)
}

/// The newest checkpoint in `dir` (highest step), if any.
pub fn latest(dir: &Path) -> Result<Option<PathBuf>> {
    Ok(list(dir)?.pop().map(|(_, p)| p))
}

/// The JSON state of a checkpoint written by [`save`], reading only the file's header, and checking
/// that the file is as long as its header says (a truncated or garbled file is an error naming it).
pub fn read_state(path: &Path) -> Result<serde_json::Value> {
    use std::io::Read;
    let bad = |detail: String| Error::invalid("checkpoint", format!("{}: {detail}", path.display()));
    let mut f = std::fs::File::open(path).map_err(|e| io_err(path, e))?;
    let len = f.metadata().map_err(|e| io_err(path, e))?.len();
    let mut n = [0u8; 8];
    f.read_exact(&mut n).map_err(|_| bad(format!("{len} bytes: too short to be a safetensors file")))?;
    let n = u64::from_le_bytes(n);
    if n > len.saturating_sub(8) || n > 100 << 20 {
        return Err(bad(format!(
            "header length {n} does not fit the file's {len} bytes: truncated or not a checkpoint"
        )));
    }
    let mut header = vec![0u8; n as usize];
    f.read_exact(&mut header).map_err(|e| io_err(path, e))?;
    let header: serde_json::Value =
        serde_json::from_slice(&header).map_err(|e| bad(format!("unreadable header: {e}")))?;
    let obj = header.as_object().ok_or_else(|| bad("the header is not a JSON object".into()))?;
    let mut end = 0u64;
    for (name, info) in obj.iter().filter(|(k, _)| k.as_str() != "__metadata__") {
        let stop = info["data_offsets"][1]
            .as_u64()
            .ok_or_else(|| bad(format!("tensor '{name}' has no data offsets")))?;
        end = end.max(stop);
    }
    if 8 + n + end != len {
        return Err(bad(format!(
            "the header describes {} bytes but the file has {len}: truncated or not a checkpoint",
            8 + n + end
        )));
    }
    let state_text = header["__metadata__"][STATE_KEY]
        .as_str()
        .ok_or_else(|| bad(format!("no '{STATE_KEY}' metadata: not a training checkpoint")))?;
    serde_json::from_str(state_text).map_err(|e| bad(e.to_string()))
}

/// Reads a checkpoint written by [`save`]: its tensors (sorted by name, values as f32, each with
/// the type it was stored as) and its JSON state. Checkpoints of earlier versions, which stored the
/// BatchNorm counters as F32, read the same way.
pub fn load(path: &Path) -> Result<(Vec<(String, HostTensor)>, serde_json::Value)> {
    let file = TensorFile::open(path)?;
    let bad = |detail: String| Error::invalid("checkpoint", format!("{}: {detail}", path.display()));
    let state_text = file
        .metadata(STATE_KEY)
        .ok_or_else(|| bad(format!("no '{STATE_KEY}' metadata: not a training checkpoint")))?;
    let state: serde_json::Value = serde_json::from_str(&state_text).map_err(|e| bad(e.to_string()))?;
    let mut tensors = Vec::new();
    for name in file.names() {
        let tensor = file.host(&name)?;
        tensors.push((name, tensor));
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
        assert!(read_state(&junk).unwrap_err().to_string().contains("step-00000099"));
        assert_eq!(read_state(&dir.join(file_name(7))).unwrap(), state);
        // A checkpoint cut short (a crash while copying it, a full disk) is found by its header.
        let whole = std::fs::read(dir.join(file_name(12))).unwrap();
        let cut = dir.join("step-00000013.safetensors");
        std::fs::write(&cut, &whole[..whole.len() - 4]).unwrap();
        let err = read_state(&cut).unwrap_err().to_string();
        assert!(err.contains("step-00000013") && err.contains("truncated"), "{err}");
        let steps: Vec<u64> = list(&dir).unwrap().into_iter().map(|(s, _)| s).collect();
        assert_eq!(steps, vec![7, 12, 13, 99]);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn counters_keep_their_integer_type_and_f32_counters_of_earlier_checkpoints_still_load() {
        use crate::io::{DType, TensorFile};
        let dir = std::env::temp_dir().join(format!("decisionnce-ckpt-i64-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut count = HostTensor::new(&[], vec![12.0]).unwrap();
        count.dtype = DType::I64;
        let w = HostTensor::new(&[2], vec![0.5, -1.0]).unwrap();
        let tensors = vec![("bn.num_batches_tracked".to_string(), count), ("w".to_string(), w.clone())];
        let path = save(&dir, 1, &tensors, &serde_json::json!({"step": 1})).unwrap();
        let file = TensorFile::open(&path).unwrap();
        assert!(file.f32("bn.num_batches_tracked").is_err(), "the counter is stored as I64, not F32");
        assert_eq!(file.host("bn.num_batches_tracked").unwrap().dtype, DType::I64);
        assert_eq!(load(&path).unwrap().0, tensors);
        // The format of earlier versions: every tensor F32, the counter included.
        let old = dir.join(file_name(2));
        crate::io::write_f32(
            &old,
            &[("bn.num_batches_tracked", &[], &[12.0]), ("w", &[2], &[0.5, -1.0])],
            &[(STATE_KEY, r#"{"step":2}"#)],
        )
        .unwrap();
        let (back, state) = load(&old).unwrap();
        assert_eq!(back[0].0, "bn.num_batches_tracked");
        assert_eq!((back[0].1.data.as_slice(), back[0].1.dtype), (&[12.0][..], DType::F32));
        assert_eq!(back[1], ("w".to_string(), w));
        assert_eq!(state["step"], 2);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn non_finite_tensors_are_never_written() {
        let dir = std::env::temp_dir().join(format!("decisionnce-ckpt-nan-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let good = HostTensor::new(&[2], vec![1.0, 2.0]).unwrap();
        let nan = HostTensor::new(&[3], vec![1.0, f32::NAN, f32::INFINITY]).unwrap();
        let tensors = vec![("a".to_string(), good), ("b".to_string(), nan)];
        assert_eq!(non_finite(&tensors), vec![("b".to_string(), 2)]);
        let err = save(&dir, 1, &tensors, &serde_json::json!({"step": 1})).unwrap_err().to_string();
        assert!(err.contains("b (2 of 3 values)") && err.contains("1 of 2 tensors"), "{err}");
        assert!(latest(&dir).unwrap().is_none(), "nothing was written");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_failed_write_leaves_no_temporary() {
        let dir = std::env::temp_dir().join(format!("decisionnce-ckpt-fail-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        // A folder where the checkpoint should go makes the final rename fail.
        std::fs::create_dir_all(dir.join(file_name(3)).join("inside")).unwrap();
        let t = HostTensor::new(&[1], vec![1.0]).unwrap();
        assert!(save(&dir, 3, &[("w".into(), t)], &serde_json::json!({"step": 3})).is_err());
        let names: Vec<String> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names, vec![file_name(3)], "only the blocking folder is left");
        // What a kill during a write leaves is cleared by the next run.
        std::fs::write(dir.join(format!(".{}.tmp", file_name(4))), b"cut").unwrap();
        assert_eq!(remove_temporaries(&dir).unwrap(), 1);
        assert!(!dir.join(format!(".{}.tmp", file_name(4))).exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
