//! PyTorch `.pth` files: the zip archive `torch.save` writes, its pickle run by the pickle machine
//! ([`super::pickle`], which never calls anything in the file), and the tensors' storages read as
//! (possibly strided) views into contiguous host tensors.

use super::host_tensor::{HostTensor, element};
use super::pickle::{self, Obj, Pickle, TensorRef};
use crate::{Error, Result};
use std::collections::HashMap;
use std::io::{Read, Seek};

const OP: &str = "checkpoint";

/// Reads the tensors of a `torch.save` zip archive (PyTorch 1.6 and later) with the names its state
/// dict gives them: the top-level dict of tensors, or the one under `state_dict` / `model` /
/// `model_state_dict` / `module`, each tensor handed to `add` as soon as it is read (an error from
/// `add` stops the read). `source` names the archive in errors.
pub fn read<R: Read + Seek>(
    reader: R,
    source: &str,
    mut add: impl FnMut(String, HostTensor) -> Result<()>,
) -> Result<()> {
    let mut zip = zip::ZipArchive::new(reader).map_err(|e| {
        Error::invalid(
            OP,
            format!("{source}: not a readable PyTorch zip archive (truncated or corrupt?): {e}"),
        )
    })?;
    let names: Vec<String> = zip.file_names().map(str::to_owned).collect();
    // torch.save writes `<root>/data.pkl` with `<root>` "archive" (or the file's stem in older
    // versions); storages are `<root>/data/<key>`.
    let Some(pkl) = names
        .iter()
        .filter(|n| n.ends_with("data.pkl") && n.matches('/').count() <= 1)
        .min_by_key(|n| n.len())
        .cloned()
    else {
        return Err(Error::invalid(
            OP,
            format!("{source}: zip archive without data.pkl: not a torch.save file"),
        ));
    };
    let root = &pkl[..pkl.len() - "data.pkl".len()];
    let big_endian = match read_entry(&mut zip, &format!("{root}byteorder"), source) {
        Ok(b) => match b.as_slice() {
            b"little" => false,
            b"big" => true,
            other => {
                let s = String::from_utf8_lossy(other);
                return Err(Error::invalid(OP, format!("{source}: unknown byte order '{s}'")));
            }
        },
        Err(_) => false,
    };
    let pickled = read_entry(&mut zip, &pkl, source)?;
    let what = format!("{source}: {pkl}");
    let p = pickle::unpickle(&pickled, &what)?;
    let is_script = names.iter().any(|n| n.starts_with(&format!("{root}code/")));
    let (entries, place) = find_state_dict(&p, source, is_script)?;

    let mut storages: HashMap<String, Vec<u8>> = HashMap::new();
    for (name, t) in entries {
        if !storages.contains_key(&t.key) {
            let bytes = read_entry(&mut zip, &format!("{root}data/{}", t.key), source)?;
            storages.insert(t.key.clone(), bytes);
        }
        let tensor = materialize(&t, &storages[&t.key], big_endian)
            .map_err(|detail| Error::invalid(OP, format!("{source}: tensor '{place}{name}': {detail}")))?;
        add(name, tensor)?;
    }
    Ok(())
}

fn read_entry<R: Read + Seek>(zip: &mut zip::ZipArchive<R>, name: &str, source: &str) -> Result<Vec<u8>> {
    let mut entry =
        zip.by_name(name).map_err(|e| Error::invalid(OP, format!("{source}: archive entry {name}: {e}")))?;
    // Sizes come from the archive: cap the reservation, let the read itself grow the buffer.
    let mut out = Vec::with_capacity(entry.size().min(1 << 26) as usize);
    entry.read_to_end(&mut out).map_err(|e| {
        Error::invalid(OP, format!("{source}: archive entry {name} cannot be read (truncated?): {e}"))
    })?;
    Ok(out)
}

/// Looks for the state dict: the top-level dict, or one under `state_dict` / `model` /
/// `model_state_dict` / `module` (nested up to a few levels, as training checkpoints do).
/// Returns the tensors with their keys and the path that led there (for error messages).
fn find_state_dict(p: &Pickle, source: &str, is_script: bool) -> Result<(Vec<(String, TensorRef)>, String)> {
    const WRAPPERS: [&str; 4] = ["state_dict", "model", "model_state_dict", "module"];
    let mut at = p.root;
    let mut place = String::new();
    for _depth in 0..6 {
        match p.get(at) {
            Obj::Dict(items) => {
                let tensors: Vec<(String, TensorRef)> = items
                    .iter()
                    .filter_map(|&(k, v)| match (p.get(k), p.get(v)) {
                        (Obj::Str(k), Obj::Tensor(t)) => Some((k.clone(), t.clone())),
                        _ => None,
                    })
                    .collect();
                if !tensors.is_empty() {
                    return Ok((tensors, place));
                }
                let next = WRAPPERS.iter().find_map(|w| {
                    items.iter().find(|&&(k, v)| p.as_str(k) == Some(w) && matches!(p.get(v), Obj::Dict(_)))
                });
                match next {
                    Some(&(k, v)) => {
                        place.push_str(&format!("['{}'] ", p.as_str(k).unwrap_or("")));
                        at = v;
                    }
                    None => {
                        let keys: Vec<String> = items
                            .iter()
                            .take(12)
                            .map(|&(k, v)| match p.get(k) {
                                Obj::Str(s) => format!("'{s}': {}", p.type_name(v)),
                                _ => format!("{}: {}", p.type_name(k), p.type_name(v)),
                            })
                            .collect();
                        return Err(Error::invalid(
                            OP,
                            format!(
                                "{source}: no state dict found {place}(a dict of tensors, at top level or under \
                                 'state_dict' / 'model'); keys: {{{}}}",
                                keys.join(", ")
                            ),
                        ));
                    }
                }
            }
            Obj::Opaque { class, .. } => {
                let hint = if is_script {
                    "a TorchScript archive (torch.jit.save); load it in Python and save \
                     torch.save(model.state_dict(), path)"
                        .to_string()
                } else {
                    "a pickled object; save torch.save(model.state_dict(), path) instead".to_string()
                };
                return Err(Error::invalid(
                    OP,
                    format!("{source}: {place}holds an object of class {class}: {hint}"),
                ));
            }
            _ => {
                return Err(Error::invalid(
                    OP,
                    format!("{source}: {place}holds a {}, not a state dict", p.type_name(at)),
                ));
            }
        }
    }
    Err(Error::invalid(OP, format!("{source}: no state dict found within {place}")))
}

/// Copies a (possibly strided, offset) view of a storage into a contiguous f32 tensor.
fn materialize(t: &TensorRef, raw: &[u8], big_endian: bool) -> std::result::Result<HostTensor, String> {
    let esize = t.dtype.size() as u64;
    let stored = raw.len() as u64 / esize;
    if stored < t.storage_numel {
        return Err(format!(
            "storage data/{} holds {} bytes, but {} elements of {} need {} (truncated file?)",
            t.key,
            raw.len(),
            t.storage_numel,
            t.dtype.torch_name(),
            t.storage_numel * esize
        ));
    }
    let to_usize = |v: u64| usize::try_from(v).map_err(|_| format!("size {v} is too large"));
    let shape: Vec<usize> = t.size.iter().map(|&v| to_usize(v)).collect::<std::result::Result<_, _>>()?;
    let numel = shape.iter().try_fold(1usize, |a, &b| a.checked_mul(b)).ok_or("element count overflows")?;
    if numel > 0 {
        // The last element a view reaches must lie inside the storage.
        let mut last = t.offset as u128;
        for (&s, &st) in t.size.iter().zip(&t.stride) {
            last += (s as u128 - 1) * st as u128;
        }
        if last >= t.storage_numel as u128 {
            return Err(format!(
                "view (offset {}, size {:?}, stride {:?}) reaches past its storage of {} elements",
                t.offset, t.size, t.stride, t.storage_numel
            ));
        }
        // Broadcast views (stride 0) could ask for far more memory than the file holds.
        if numel as u128 > (t.storage_numel as u128).max(1) * 64 && numel > 1 << 24 {
            return Err(format!("view of {numel} elements on a storage of {} elements", t.storage_numel));
        }
    }
    let offset = to_usize(t.offset)?;
    // A dimension of size 1 never steps, whatever its stride says.
    let stride: Vec<usize> = t
        .stride
        .iter()
        .zip(&shape)
        .map(|(&v, &n)| if n == 1 { Ok(0) } else { to_usize(v) })
        .collect::<std::result::Result<_, _>>()?;
    let mut contiguous = vec![1usize; shape.len()];
    for d in (0..shape.len().saturating_sub(1)).rev() {
        contiguous[d] = contiguous[d + 1] * shape[d + 1];
    }
    let is_contiguous =
        shape.iter().zip(stride.iter().zip(&contiguous)).all(|(&n, (&s, &c))| n == 1 || s == c);
    let mut data = Vec::with_capacity(numel);
    if is_contiguous {
        data.extend((offset..offset + numel).map(|i| element(raw, t.dtype, i, big_endian)));
    } else if numel > 0 {
        // Walk the index like an odometer; `pos` follows the storage position.
        let mut idx = vec![0usize; shape.len()];
        let mut pos = offset;
        for _ in 0..numel {
            data.push(element(raw, t.dtype, pos, big_endian));
            for d in (0..shape.len()).rev() {
                idx[d] += 1;
                pos += stride[d];
                if idx[d] < shape[d] {
                    break;
                }
                pos -= stride[d] * shape[d];
                idx[d] = 0;
            }
        }
    }
    Ok(HostTensor { shape, data, dtype: t.dtype })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::DType;

    #[test]
    fn strided_view() {
        // A 2x3 view transposed out of a 3x2 storage starting at element 1.
        let raw: Vec<u8> = (0..8).flat_map(|v| (v as f32).to_le_bytes()).collect();
        let t = TensorRef {
            key: "0".into(),
            dtype: DType::F32,
            storage_numel: 8,
            offset: 1,
            size: vec![2, 3],
            stride: vec![1, 2],
        };
        let h = materialize(&t, &raw, false).unwrap();
        assert_eq!(h.shape, vec![2, 3]);
        assert_eq!(h.data, vec![1.0, 3.0, 5.0, 2.0, 4.0, 6.0]);
        let bad = TensorRef { offset: 3, ..t };
        assert!(materialize(&bad, &raw, false).is_err());
    }
}
