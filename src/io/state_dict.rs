//! State dicts: named host tensors read from safetensors or PyTorch `.pth` files (told apart by
//! their first bytes), and written back as safetensors.
//!
//! Model code takes tensors out by key name with the shape it expects
//! ([`StateDict::take`], [`StateDict::upload`]); a missing tensor or a wrong shape is an error
//! naming the tensor and the file. Every floating-point type is converted to f32 on load (f16,
//! bf16, f64); integer buffers such as BatchNorm's `num_batches_tracked` are converted too and keep
//! their original type in [`HostTensor::dtype`].

use super::host_tensor::HostTensor;
use super::{pth, safetensors};
use crate::{Error, Gpu, Result, Tensor};
use std::collections::BTreeMap;
use std::io::{Read, Seek};
use std::path::Path;

/// The file formats a state dict can be read from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    Safetensors,
    /// The zip archive `torch.save` writes (PyTorch 1.6 and later).
    Pth,
}

/// Named tensors, with the file they came from for error messages.
///
/// Keys are CLIP's own names (`visual.conv1.weight`, `transformer.resblocks.0.ln_1.weight`, ...):
/// on load the wrapper prefixes `module.` (DataParallel / DistributedDataParallel) and `model.`
/// (DecisionNCE's wrapper around CLIP) are removed.
#[derive(Clone, Debug, Default)]
pub struct StateDict {
    source: String,
    tensors: BTreeMap<String, HostTensor>,
}

const OP: &str = "checkpoint";

impl StateDict {
    /// An empty state dict; `source` names it in error messages.
    pub fn new(source: impl Into<String>) -> Self {
        StateDict { source: source.into(), tensors: BTreeMap::new() }
    }

    /// Reads a safetensors or `.pth` file, telling them apart by their first bytes.
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let name = path.display().to_string();
        let mut file =
            std::fs::File::open(path).map_err(|source| Error::Io { path: name.clone(), source })?;
        let mut head = [0u8; 16];
        let n =
            read_up_to(&mut file, &mut head).map_err(|source| Error::Io { path: name.clone(), source })?;
        file.rewind().map_err(|source| Error::Io { path: name.clone(), source })?;
        match sniff(&head[..n]) {
            Some(Format::Pth) => Self::read_pth(file, &name),
            Some(Format::Safetensors) => {
                let bytes = std::fs::read(path).map_err(|source| Error::Io { path: name.clone(), source })?;
                Self::from_safetensors_bytes(&bytes, &name)
            }
            None => Err(not_a_checkpoint(&head[..n], &name)),
        }
    }

    /// Reads a checkpoint held in memory; `source` names it in errors.
    pub fn from_bytes(bytes: &[u8], source: &str) -> Result<Self> {
        match sniff(bytes) {
            Some(Format::Pth) => Self::from_pth_bytes(bytes, source),
            Some(Format::Safetensors) => Self::from_safetensors_bytes(bytes, source),
            None => Err(not_a_checkpoint(bytes, source)),
        }
    }

    /// Reads a `.pth` archive held in memory.
    pub fn from_pth_bytes(bytes: &[u8], source: &str) -> Result<Self> {
        Self::read_pth(std::io::Cursor::new(bytes), source)
    }

    /// Reads a safetensors file held in memory.
    pub fn from_safetensors_bytes(bytes: &[u8], source: &str) -> Result<Self> {
        let st = ::safetensors::SafeTensors::deserialize(bytes)
            .map_err(|e| Error::invalid(OP, format!("{source}: not a valid safetensors file: {e}")))?;
        let mut sd = StateDict::new(source);
        for (name, view) in st.tensors() {
            let tensor = safetensors::host_tensor(&name, &view)
                .map_err(|detail| Error::invalid(OP, format!("{source}: {detail}")))?;
            sd.insert_stripped(name, tensor)?;
        }
        Ok(sd)
    }

    fn read_pth<R: Read + Seek>(reader: R, source: &str) -> Result<Self> {
        let mut sd = StateDict::new(source);
        pth::read(reader, source, |name, tensor| sd.insert_stripped(name, tensor))?;
        Ok(sd)
    }

    /// Where the tensors came from.
    pub fn source(&self) -> &str {
        &self.source
    }

    pub fn len(&self) -> usize {
        self.tensors.len()
    }

    pub fn is_empty(&self) -> bool {
        self.tensors.is_empty()
    }

    /// Tensor names in sorted order.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.tensors.keys().map(String::as_str)
    }

    /// (name, tensor) pairs in sorted order.
    pub fn iter(&self) -> impl Iterator<Item = (&str, &HostTensor)> {
        self.tensors.iter().map(|(k, v)| (k.as_str(), v))
    }

    pub fn contains(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }

    pub fn get(&self, name: &str) -> Option<&HostTensor> {
        self.tensors.get(name)
    }

    pub fn shape(&self, name: &str) -> Option<&[usize]> {
        self.tensors.get(name).map(|t| t.shape.as_slice())
    }

    /// The tensor `name`, or an error naming it.
    pub fn require(&self, name: &str) -> Result<&HostTensor> {
        self.tensors.get(name).ok_or_else(|| self.missing(name, None))
    }

    /// The tensor `name` checked against `shape`, left in place.
    pub fn require_shape(&self, name: &str, shape: &[usize]) -> Result<&HostTensor> {
        let t = self.tensors.get(name).ok_or_else(|| self.missing(name, Some(shape)))?;
        self.check_shape(name, t, shape)?;
        Ok(t)
    }

    /// Removes and returns the tensor `name`, which must have exactly `shape`.
    pub fn take(&mut self, name: &str, shape: &[usize]) -> Result<HostTensor> {
        self.require_shape(name, shape)?;
        Ok(self.tensors.remove(name).unwrap())
    }

    /// Removes and returns the tensor `name` whatever its shape.
    pub fn take_any(&mut self, name: &str) -> Result<HostTensor> {
        self.tensors.remove(name).ok_or_else(|| self.missing(name, None))
    }

    /// [`take`](Self::take) and copy to the device as a constant tensor.
    pub fn upload(&mut self, gpu: &Gpu, name: &str, shape: &[usize]) -> Result<Tensor> {
        self.take(name, shape)?.upload(gpu)
    }

    /// [`take`](Self::take) and copy to the device as a trainable parameter.
    pub fn upload_parameter(&mut self, gpu: &Gpu, name: &str, shape: &[usize]) -> Result<Tensor> {
        self.take(name, shape)?.upload_parameter(gpu)
    }

    /// Adds or replaces a tensor, returning the one it replaced.
    pub fn insert(&mut self, name: impl Into<String>, tensor: HostTensor) -> Option<HostTensor> {
        self.tensors.insert(name.into(), tensor)
    }

    pub fn remove(&mut self, name: &str) -> Option<HostTensor> {
        self.tensors.remove(name)
    }

    /// Errors when tensors are left that nobody took, except names ending in one of
    /// `ignored_suffixes` (e.g. `num_batches_tracked`): the strict check of `load_state_dict`.
    pub fn ensure_consumed(&self, ignored_suffixes: &[&str]) -> Result<()> {
        let left: Vec<&str> =
            self.names().filter(|n| !ignored_suffixes.iter().any(|s| n.ends_with(s))).collect();
        if left.is_empty() {
            return Ok(());
        }
        let shown: Vec<&str> = left.iter().take(8).copied().collect();
        let more = if left.len() > 8 { format!(" and {} more", left.len() - 8) } else { String::new() };
        Err(Error::invalid(OP, format!("{}: unexpected tensors {}{more}", self.source, shown.join(", "))))
    }

    /// The safetensors encoding ([`safetensors::serialize`]): float tensors as F32, integer buffers
    /// in their own integer type (I64 for `num_batches_tracked`), metadata `format: pt` as
    /// PyTorch's writers do.
    pub fn to_safetensors_bytes(&self) -> Result<Vec<u8>> {
        let tensors = self.iter().map(|(name, t)| (name, t.shape.as_slice(), t.data.as_slice(), t.dtype));
        safetensors::serialize(tensors, &[("format", "pt")])
    }

    /// Writes the tensors as a safetensors file under their CLIP names, atomically: a failed write
    /// leaves whatever was at `path` before.
    pub fn save_safetensors(&self, path: impl AsRef<Path>) -> Result<()> {
        crate::io::write_atomic(path.as_ref(), &self.to_safetensors_bytes()?)
    }

    /// The tensors holding NaN or an infinity, with how many of their values are.
    pub fn non_finite(&self) -> Vec<(&str, usize)> {
        self.iter()
            .filter_map(|(name, t)| {
                let bad = t.non_finite();
                (bad > 0).then_some((name, bad))
            })
            .collect()
    }

    /// When tensors hold NaN or infinities (a diverged run's weights): one line naming the first
    /// few, for a warning.
    pub fn non_finite_warning(&self) -> Option<String> {
        let bad = self.non_finite();
        (!bad.is_empty()).then(|| non_finite_line(self.source(), &bad))
    }

    fn insert_stripped(&mut self, name: String, tensor: HostTensor) -> Result<()> {
        let key = strip_prefixes(&name).to_string();
        if self.tensors.contains_key(&key) {
            return Err(Error::invalid(
                OP,
                format!("{}: tensor '{name}' collides with another tensor named '{key}'", self.source),
            ));
        }
        self.tensors.insert(key, tensor);
        Ok(())
    }

    fn missing(&self, name: &str, shape: Option<&[usize]>) -> Error {
        let expect = shape.map(|s| format!(" (expected shape {s:?})")).unwrap_or_default();
        Error::invalid(OP, format!("{}: missing tensor '{name}'{expect}", self.source))
    }

    fn check_shape(&self, name: &str, t: &HostTensor, shape: &[usize]) -> Result<()> {
        if t.shape != shape {
            return Err(Error::shape(
                OP,
                format!("{}: tensor '{name}' has shape {:?}, expected {shape:?}", self.source, t.shape),
            ));
        }
        Ok(())
    }
}

/// The (name, tensor) pairs, in sorted order.
impl IntoIterator for StateDict {
    type Item = (String, HostTensor);
    type IntoIter = std::collections::btree_map::IntoIter<String, HostTensor>;

    fn into_iter(self) -> Self::IntoIter {
        self.tensors.into_iter()
    }
}

/// Removes the wrapper prefixes `module.` and `model.`, in any order and number.
pub fn strip_prefixes(mut name: &str) -> &str {
    loop {
        if let Some(rest) = name.strip_prefix("module.") {
            name = rest;
        } else if let Some(rest) = name.strip_prefix("model.") {
            name = rest;
        } else {
            return name;
        }
    }
}

/// Tells the formats apart by their first bytes.
pub fn sniff(head: &[u8]) -> Option<Format> {
    if head.starts_with(b"PK\x03\x04") || head.starts_with(b"PK\x05\x06") {
        return Some(Format::Pth);
    }
    // safetensors: an 8-byte little-endian header length, then the JSON header.
    if head.len() >= 9 && head[8] == b'{' {
        return Some(Format::Safetensors);
    }
    None
}

fn not_a_checkpoint(head: &[u8], source: &str) -> Error {
    if head.starts_with(&[0x80, 0x02, 0x8a, 0x0a]) {
        return Error::invalid(
            OP,
            format!(
                "{source}: a PyTorch file in the legacy (pre-1.6) format, which is not supported: \
                 re-save it with torch.save from PyTorch 1.6 or later"
            ),
        );
    }
    Error::invalid(OP, format!("{source}: neither a safetensors file nor a PyTorch .pth (zip) archive"))
}

fn read_up_to(r: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..])? {
            0 => break,
            k => n += k,
        }
    }
    Ok(n)
}

/// The warning for tensors of `source` holding NaN or infinities (`bad`: from
/// [`StateDict::non_finite`], not empty): how many, and the first few with their counts.
pub fn non_finite_line(source: &str, bad: &[(&str, usize)]) -> String {
    let names: Vec<String> = bad.iter().take(5).map(|(n, c)| format!("{n} ({c} values)")).collect();
    let more = if bad.len() > 5 { format!(" and {} more", bad.len() - 5) } else { String::new() };
    format!("{source}: {} tensors hold NaN or infinite values: {}{more}", bad.len(), names.join(", "))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn formats_are_told_apart_by_their_first_bytes() {
        assert_eq!(sniff(b"PK\x03\x04\x14\x00"), Some(Format::Pth));
        assert_eq!(sniff(b"PK\x05\x06"), Some(Format::Pth));
        let empty = StateDict::new("empty").to_safetensors_bytes().unwrap();
        assert_eq!(sniff(&empty), Some(Format::Safetensors));
        assert_eq!(StateDict::from_bytes(&empty, "empty").unwrap().len(), 0);
        let legacy = not_a_checkpoint(&[0x80, 0x02, 0x8a, 0x0a], "old.pth").to_string();
        assert!(sniff(&[0x80, 0x02, 0x8a, 0x0a]).is_none() && legacy.contains("legacy"), "{legacy}");
    }

    #[test]
    fn prefixes() {
        assert_eq!(strip_prefixes("module.model.visual.conv1.weight"), "visual.conv1.weight");
        assert_eq!(strip_prefixes("model.module.x"), "x");
        assert_eq!(strip_prefixes("modelx.y"), "modelx.y");
    }
}
