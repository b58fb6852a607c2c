//! Reading and writing safetensors files (the format PyTorch, JAX and the Hugging Face hub use for
//! tensors): named, typed, shaped little-endian arrays after a JSON header. A malformed file, a
//! missing tensor or an unexpected dtype is an error that names the file and what was expected.
//!
//! [`serialize`] is the one writer: state dicts ([`StateDict::save_safetensors`]), training
//! checkpoints and the f32 outputs of the commands ([`write_f32`]) all go through it.
//!
//! [`StateDict::save_safetensors`]: super::StateDict::save_safetensors

use super::host_tensor::{DType, HostTensor, element};
use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::tensor::Tensor;
use ::safetensors::tensor::{Dtype, SafeTensors, TensorView};
use std::collections::HashMap;
use std::path::Path;

const OP: &str = "safetensors";

/// A safetensors file held in memory, its header checked on open.
pub struct TensorFile {
    path: String,
    bytes: Vec<u8>,
}

impl TensorFile {
    /// Reads and checks `path`.
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let bytes =
            std::fs::read(path).map_err(|source| Error::Io { path: path.display().to_string(), source })?;
        Self::from_bytes(path.display().to_string(), bytes)
    }

    /// Checks `bytes` as the contents of a file named `path` (the name is for messages).
    pub fn from_bytes(path: impl Into<String>, bytes: Vec<u8>) -> Result<Self> {
        let file = Self { path: path.into(), bytes };
        file.parse()?;
        Ok(file)
    }

    fn parse(&self) -> Result<SafeTensors<'_>> {
        SafeTensors::deserialize(&self.bytes)
            .map_err(|e| Error::invalid(OP, format!("{}: not a valid safetensors file: {e}", self.path)))
    }

    pub fn path(&self) -> &str {
        &self.path
    }

    /// The tensor names, sorted.
    pub fn names(&self) -> Vec<String> {
        let mut names: Vec<String> =
            self.parse().map(|st| st.names().into_iter().map(str::to_string).collect()).unwrap_or_default();
        names.sort();
        names
    }

    /// A string from the header's `__metadata__` table.
    pub fn metadata(&self, key: &str) -> Option<String> {
        let (_, meta) = SafeTensors::read_metadata(&self.bytes).ok()?;
        meta.metadata().as_ref()?.get(key).cloned()
    }

    fn view(&self, name: &str) -> Result<TensorView<'_>> {
        let st = self.parse()?;
        st.tensor(name).map_err(|_| {
            let names = self.names();
            Error::invalid(
                OP,
                format!(
                    "{}: no tensor named '{name}' (the file has {})",
                    self.path,
                    if names.is_empty() { "no tensors".to_string() } else { names.join(", ") }
                ),
            )
        })
    }

    /// The shape of tensor `name`.
    pub fn shape(&self, name: &str) -> Result<Vec<usize>> {
        Ok(self.view(name)?.shape().to_vec())
    }

    /// Tensor `name`, which must be stored as f32: its values and shape.
    pub fn f32(&self, name: &str) -> Result<(Vec<f32>, Vec<usize>)> {
        let view = self.view(name)?;
        if view.dtype() != Dtype::F32 {
            return Err(Error::invalid(
                OP,
                format!("{}: tensor '{name}' must be F32, found {:?}", self.path, view.dtype()),
            ));
        }
        let data =
            view.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
        Ok((data, view.shape().to_vec()))
    }

    /// Tensor `name` stored as f64 or f32, widened to f64: its values and shape.
    pub fn f64(&self, name: &str) -> Result<(Vec<f64>, Vec<usize>)> {
        let view = self.view(name)?;
        let data: Vec<f64> = match view.dtype() {
            Dtype::F64 => view
                .data()
                .chunks_exact(8)
                .map(|b| f64::from_le_bytes(b.try_into().expect("chunks of 8 bytes")))
                .collect(),
            Dtype::F32 => self.f32(name)?.0.into_iter().map(f64::from).collect(),
            other => {
                return Err(Error::invalid(
                    OP,
                    format!("{}: tensor '{name}' must be F64 or F32, found {other:?}", self.path),
                ));
            }
        };
        Ok((data, view.shape().to_vec()))
    }

    /// Tensor `name` stored as any float, integer or bool type, as f32 values with its stored
    /// type in [`HostTensor::dtype`].
    pub fn host(&self, name: &str) -> Result<HostTensor> {
        let view = self.view(name)?;
        host_tensor(name, &view).map_err(|detail| Error::invalid(OP, format!("{}: {detail}", self.path)))
    }

    /// Tensor `name` (f32) uploaded to `gpu`.
    pub fn tensor(&self, gpu: &Gpu, name: &str) -> Result<Tensor> {
        let (data, shape) = self.f32(name)?;
        Tensor::from_slice(gpu, &data, &shape)
    }
}

/// The engine's type for a stored safetensors type, or None for a type it does not read.
fn dtype_of(stored: Dtype) -> Option<DType> {
    Some(match stored {
        Dtype::F32 => DType::F32,
        Dtype::F16 => DType::F16,
        Dtype::BF16 => DType::BF16,
        Dtype::F64 => DType::F64,
        Dtype::I64 => DType::I64,
        Dtype::I32 => DType::I32,
        Dtype::I16 => DType::I16,
        Dtype::I8 => DType::I8,
        Dtype::U8 => DType::U8,
        Dtype::BOOL => DType::Bool,
        _ => return None,
    })
}

/// A stored tensor as a host tensor: its values converted to f32, its stored type kept in
/// [`HostTensor::dtype`]. A type the engine does not read is an error naming the tensor.
pub(crate) fn host_tensor(name: &str, view: &TensorView<'_>) -> std::result::Result<HostTensor, String> {
    let dtype = dtype_of(view.dtype())
        .ok_or_else(|| format!("tensor '{name}' has unsupported type {:?}", view.dtype()))?;
    let shape = view.shape().to_vec();
    let n: usize = shape.iter().product();
    let raw = view.data();
    let data = (0..n).map(|i| element(raw, dtype, i, false)).collect();
    Ok(HostTensor { shape, data, dtype })
}

/// Serialises tensors `(name, shape, values, type)` and string metadata (no metadata table when
/// `metadata` is empty) to safetensors bytes. Values are stored as F32, except those of a tensor
/// typed I64 or I32 whose values are all whole numbers, which keep that integer type (PyTorch's
/// state dicts hold BatchNorm's `num_batches_tracked` as I64).
pub fn serialize<'a>(
    tensors: impl IntoIterator<Item = (&'a str, &'a [usize], &'a [f32], DType)>,
    metadata: &[(&str, &str)],
) -> Result<Vec<u8>> {
    let mut buffers = Vec::new();
    for (name, shape, values, dtype) in tensors {
        let integral = || values.iter().all(|v| v.fract() == 0.0);
        let (stored, bytes): (Dtype, Vec<u8>) = match dtype {
            DType::I64 if integral() => {
                (Dtype::I64, values.iter().flat_map(|&v| (v as i64).to_le_bytes()).collect())
            }
            DType::I32 if integral() => {
                (Dtype::I32, values.iter().flat_map(|&v| (v as i32).to_le_bytes()).collect())
            }
            _ => (Dtype::F32, values.iter().flat_map(|v| v.to_le_bytes()).collect()),
        };
        buffers.push((name, shape, stored, bytes));
    }
    let mut views = Vec::with_capacity(buffers.len());
    for (name, shape, stored, bytes) in &buffers {
        let view = TensorView::new(*stored, shape.to_vec(), bytes)
            .map_err(|e| Error::invalid(OP, format!("tensor '{name}' of shape {shape:?}: {e}")))?;
        views.push((*name, view));
    }
    let meta = (!metadata.is_empty())
        .then(|| metadata.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect::<HashMap<_, _>>());
    ::safetensors::tensor::serialize(views, meta).map_err(|e| Error::invalid(OP, e.to_string()))
}

/// Writes f32 tensors `(name, shape, values)` and string metadata to `path`, atomically: a failed
/// write leaves whatever was at `path` before.
pub fn write_f32(
    path: impl AsRef<Path>,
    tensors: &[(&str, &[usize], &[f32])],
    metadata: &[(&str, &str)],
) -> Result<()> {
    let path = path.as_ref();
    let f32s = tensors.iter().map(|&(name, shape, values)| (name, shape, values, DType::F32));
    let out =
        serialize(f32s, metadata).map_err(|e| Error::invalid(OP, format!("{}: {e}", path.display())))?;
    super::file::write_atomic(path, &out)
}
