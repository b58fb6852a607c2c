//! State dicts on the host: named f32 tensors read from safetensors or PyTorch `.pth` files, and
//! written back as safetensors.
//!
//! Model code takes tensors out by CLIP key name with the shape it expects
//! ([`StateDict::take`], [`StateDict::upload`]); a missing tensor or a wrong shape is an error
//! naming the tensor and the file. Every floating-point type is converted to f32 on load (f16,
//! bf16, f64); integer buffers such as BatchNorm's `num_batches_tracked` are converted too and keep
//! their original type in [`HostTensor::dtype`].

use super::pickle::{self, Obj, Pickle, TensorRef};
use crate::{Error, Gpu, Result, Tensor};
use std::collections::{BTreeMap, HashMap};
use std::io::{Read, Seek};
use std::path::Path;

pub use super::pickle::DType;

/// A tensor on the host: shape, f32 values (row-major, contiguous) and the type it was stored as.
#[derive(Clone, Debug, PartialEq)]
pub struct HostTensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
    /// The element type in the file the tensor came from (F32 for tensors made in memory).
    pub dtype: DType,
}

impl HostTensor {
    /// An f32 tensor; `data` must hold exactly the product of `shape` values.
    pub fn new(shape: &[usize], data: Vec<f32>) -> Result<Self> {
        let n: usize = shape.iter().product();
        if n != data.len() {
            return Err(Error::shape(
                "HostTensor::new",
                format!("shape {shape:?} needs {n} values, got {}", data.len()),
            ));
        }
        Ok(HostTensor { shape: shape.to_vec(), data, dtype: DType::F32 })
    }

    pub fn numel(&self) -> usize {
        self.data.len()
    }

    /// Copies the values to the device as a constant tensor.
    pub fn upload(&self, gpu: &Gpu) -> Result<Tensor> {
        Tensor::from_slice(gpu, &self.data, &self.shape)
    }

    /// Copies the values to the device as a trainable parameter.
    pub fn upload_parameter(&self, gpu: &Gpu) -> Result<Tensor> {
        Tensor::parameter(gpu, &self.data, &self.shape)
    }
}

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
        let st = safetensors::SafeTensors::deserialize(bytes)
            .map_err(|e| Error::invalid(OP, format!("{source}: not a valid safetensors file: {e}")))?;
        let mut sd = StateDict::new(source);
        for (name, view) in st.tensors() {
            let dtype = match view.dtype() {
                safetensors::Dtype::F32 => DType::F32,
                safetensors::Dtype::F16 => DType::F16,
                safetensors::Dtype::BF16 => DType::BF16,
                safetensors::Dtype::F64 => DType::F64,
                safetensors::Dtype::I64 => DType::I64,
                safetensors::Dtype::I32 => DType::I32,
                safetensors::Dtype::I16 => DType::I16,
                safetensors::Dtype::I8 => DType::I8,
                safetensors::Dtype::U8 => DType::U8,
                safetensors::Dtype::BOOL => DType::Bool,
                other => {
                    return Err(Error::invalid(
                        OP,
                        format!("{source}: tensor '{name}' has unsupported type {other:?}"),
                    ));
                }
            };
            let shape = view.shape().to_vec();
            let n: usize = shape.iter().product();
            let raw = view.data();
            let data = (0..n).map(|i| element(raw, dtype, i, false)).collect();
            sd.insert_stripped(name, HostTensor { shape, data, dtype })?;
        }
        Ok(sd)
    }

    fn read_pth<R: Read + Seek>(reader: R, source: &str) -> Result<Self> {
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

        let mut sd = StateDict::new(source);
        let mut storages: HashMap<String, Vec<u8>> = HashMap::new();
        for (name, t) in entries {
            if !storages.contains_key(&t.key) {
                let bytes = read_entry(&mut zip, &format!("{root}data/{}", t.key), source)?;
                storages.insert(t.key.clone(), bytes);
            }
            let tensor = materialize(&t, &storages[&t.key], big_endian).map_err(|detail| {
                Error::invalid(OP, format!("{source}: tensor '{place}{name}': {detail}"))
            })?;
            sd.insert_stripped(name, tensor)?;
        }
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

    /// The safetensors encoding: float tensors as F32, integer buffers in their own integer type
    /// (I64 for `num_batches_tracked`), metadata `format: pt` as PyTorch's writers do.
    pub fn to_safetensors_bytes(&self) -> Result<Vec<u8>> {
        let mut buffers = Vec::with_capacity(self.tensors.len());
        for (name, t) in &self.tensors {
            let integral = t.data.iter().all(|v| v.fract() == 0.0);
            let (dtype, bytes): (safetensors::Dtype, Vec<u8>) = match t.dtype {
                DType::I64 if integral => {
                    (safetensors::Dtype::I64, t.data.iter().flat_map(|&v| (v as i64).to_le_bytes()).collect())
                }
                DType::I32 if integral => {
                    (safetensors::Dtype::I32, t.data.iter().flat_map(|&v| (v as i32).to_le_bytes()).collect())
                }
                _ => (safetensors::Dtype::F32, t.data.iter().flat_map(|v| v.to_le_bytes()).collect()),
            };
            buffers.push((name.clone(), dtype, t.shape.clone(), bytes));
        }
        let mut views = Vec::with_capacity(buffers.len());
        for (name, dtype, shape, bytes) in &buffers {
            let view = safetensors::tensor::TensorView::new(*dtype, shape.clone(), bytes)
                .map_err(|e| Error::invalid(OP, format!("tensor '{name}': {e}")))?;
            views.push((name.as_str(), view));
        }
        let meta = HashMap::from([("format".to_string(), "pt".to_string())]);
        safetensors::serialize(views, Some(meta)).map_err(|e| Error::invalid(OP, format!("safetensors: {e}")))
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
                let bad = t.data.iter().filter(|v| !v.is_finite()).count();
                (bad > 0).then_some((name, bad))
            })
            .collect()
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

/// Reads element `i` of a raw little- (or big-) endian buffer as f32.
fn element(raw: &[u8], dtype: DType, i: usize, big_endian: bool) -> f32 {
    let n = dtype.size();
    let mut b = [0u8; 8];
    b[..n].copy_from_slice(&raw[i * n..i * n + n]);
    if big_endian {
        b[..n].reverse();
    }
    match dtype {
        DType::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]),
        DType::F16 => f16_to_f32(u16::from_le_bytes([b[0], b[1]])),
        DType::BF16 => f32::from_bits((u16::from_le_bytes([b[0], b[1]]) as u32) << 16),
        DType::F64 => f64::from_le_bytes(b) as f32,
        DType::I64 => i64::from_le_bytes(b) as f32,
        DType::I32 => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f32,
        DType::I16 => i16::from_le_bytes([b[0], b[1]]) as f32,
        DType::I8 => b[0] as i8 as f32,
        DType::U8 => b[0] as f32,
        DType::Bool => (b[0] != 0) as u8 as f32,
    }
}

/// IEEE half to single precision, exact for every value (subnormals, infinities, NaN).
pub fn f16_to_f32(h: u16) -> f32 {
    let sign = ((h >> 15) as u32) << 31;
    let exp = ((h >> 10) & 0x1f) as u32;
    let man = (h & 0x3ff) as u32;
    let bits = match exp {
        0 if man == 0 => sign,
        0 => {
            // Subnormal: man * 2^-24, exact in f32.
            let v = man as f32 / 16_777_216.0;
            return if sign != 0 { -v } else { v };
        }
        31 => sign | 0x7f80_0000 | (man << 13),
        _ => sign | ((exp + 112) << 23) | (man << 13),
    };
    f32::from_bits(bits)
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

    #[test]
    fn half_precision() {
        assert_eq!(f16_to_f32(0x3c00), 1.0);
        assert_eq!(f16_to_f32(0xc000), -2.0);
        assert_eq!(f16_to_f32(0x7bff), 65504.0);
        assert_eq!(f16_to_f32(0x0001), 2f32.powi(-24));
        assert_eq!(f16_to_f32(0x8000).to_bits(), 0x8000_0000);
        assert_eq!(f16_to_f32(0x7c00), f32::INFINITY);
        assert!(f16_to_f32(0x7e00).is_nan());
        assert_eq!(f16_to_f32(0x3555), 0.333_251_95);
    }

    #[test]
    fn prefixes() {
        assert_eq!(strip_prefixes("module.model.visual.conv1.weight"), "visual.conv1.weight");
        assert_eq!(strip_prefixes("model.module.x"), "x");
        assert_eq!(strip_prefixes("modelx.y"), "modelx.y");
    }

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
