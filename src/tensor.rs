//! Tensor: a contiguous, row-major array on the device (f32, or f16 storage: see [`Dtype`]), with
//! its autograd identity.

use crate::autograd::{self, BackwardFn, Meta};
use crate::dtype::Dtype;
use crate::error::{Error, Result};
use crate::gpu::{Binding, Gpu, PooledBuffer};
use std::fmt;
use std::sync::Arc;

/// A device tensor. Clones share the same storage and autograd identity.
#[derive(Clone)]
pub struct Tensor {
    gpu: Gpu,
    shape: Arc<[usize]>,
    dtype: Dtype,
    storage: Arc<PooledBuffer>,
    meta: Option<Arc<Meta>>,
}

impl fmt::Debug for Tensor {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Tensor{:?}", self.shape)?;
        if self.dtype != Dtype::F32 {
            write!(f, " {}", self.dtype)?;
        }
        if self.requires_grad() {
            f.write_str(" (requires grad)")?;
        }
        Ok(())
    }
}

/// Number of elements of a shape (1 for a scalar of rank 0).
pub fn numel(shape: &[usize]) -> usize {
    shape.iter().product()
}

/// A shape as the benchmarks write it: `128x32x16x16` (`scalar` for rank 0).
pub fn shape_label(shape: &[usize]) -> String {
    if shape.is_empty() {
        return "scalar".to_string();
    }
    shape.iter().map(usize::to_string).collect::<Vec<_>>().join("x")
}

impl Tensor {
    /// An uninitialised f32 tensor for a kernel to write.
    pub(crate) fn empty(gpu: &Gpu, shape: &[usize]) -> Result<Self> {
        Self::empty_dtype(gpu, shape, Dtype::F32)
    }

    /// An uninitialised tensor of `dtype` for a kernel to write.
    pub(crate) fn empty_dtype(gpu: &Gpu, shape: &[usize], dtype: Dtype) -> Result<Self> {
        let bytes = dtype.buffer_bytes(numel(shape));
        let storage = gpu.alloc(bytes, &|| format!("a {dtype} tensor of shape {shape:?}"))?;
        Ok(Self { gpu: gpu.clone(), shape: shape.into(), dtype, storage: Arc::new(storage), meta: None })
    }

    /// Uploads `data` as a tensor of `shape`.
    pub fn from_slice(gpu: &Gpu, data: &[f32], shape: &[usize]) -> Result<Self> {
        Self::from_slice_dtype(gpu, data, shape, Dtype::F32)
    }

    /// Uploads `data` as a tensor of `shape` stored as `dtype` (converted on the host; f16
    /// rounds to nearest even).
    pub fn from_slice_dtype(gpu: &Gpu, data: &[f32], shape: &[usize], dtype: Dtype) -> Result<Self> {
        if data.len() != numel(shape) {
            return Err(Error::shape(
                "from_slice",
                format!("{} values cannot fill shape {shape:?} ({} elements)", data.len(), numel(shape)),
            ));
        }
        let t = Self::empty_dtype(gpu, shape, dtype)?;
        match dtype {
            Dtype::F32 => gpu.upload(t.buffer(), bytemuck::cast_slice(data))?,
            _ => gpu.upload(t.buffer(), &dtype.encode(data))?,
        }
        Ok(t)
    }

    /// A tensor of `shape` filled with `value`.
    pub fn full(gpu: &Gpu, shape: &[usize], value: f32) -> Result<Self> {
        let t = Self::empty(gpu, shape)?;
        crate::ops::elementwise::fill_into(&t, value)?;
        Ok(t)
    }
    pub fn zeros(gpu: &Gpu, shape: &[usize]) -> Result<Self> {
        Self::full(gpu, shape, 0.0)
    }
    pub fn ones(gpu: &Gpu, shape: &[usize]) -> Result<Self> {
        Self::full(gpu, shape, 1.0)
    }

    /// Overwrites every element with `value` (recorded like any kernel; not on the tape).
    pub fn fill_(&self, value: f32) -> Result<()> {
        crate::ops::elementwise::fill_into(self, value)
    }

    /// A trainable leaf: uploads `data` and marks it as requiring a gradient.
    pub fn parameter(gpu: &Gpu, data: &[f32], shape: &[usize]) -> Result<Self> {
        Ok(Self::from_slice(gpu, data, shape)?.requires_grad_())
    }

    /// This tensor as a leaf that requires a gradient (shares the storage).
    pub fn requires_grad_(self) -> Self {
        let meta = Some(Meta::leaf(&self.shape, self.dtype));
        Self { meta, ..self }
    }

    /// The same storage, cut from the tape.
    pub fn detach(&self) -> Self {
        Self { meta: None, ..self.clone() }
    }

    pub fn gpu(&self) -> &Gpu {
        &self.gpu
    }
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }
    /// What one element of the storage is.
    pub fn dtype(&self) -> Dtype {
        self.dtype
    }
    pub fn rank(&self) -> usize {
        self.shape.len()
    }
    pub fn numel(&self) -> usize {
        numel(&self.shape)
    }
    /// Size of dimension `d`, counting from the end when negative.
    pub fn dim(&self, d: isize) -> Result<usize> {
        let axis = self.axis(d, "dim")?;
        Ok(self.shape[axis])
    }
    pub(crate) fn axis(&self, d: isize, op: &'static str) -> Result<usize> {
        let r = self.rank() as isize;
        let a = if d < 0 { d + r } else { d };
        if a < 0 || a >= r {
            return Err(Error::invalid(op, format!("axis {d} is out of range for shape {:?}", self.shape)));
        }
        Ok(a as usize)
    }

    pub fn requires_grad(&self) -> bool {
        self.meta.is_some()
    }
    pub(crate) fn meta(&self) -> Option<&Arc<Meta>> {
        self.meta.as_ref()
    }
    /// Whether this tensor is a leaf (a parameter or a plain value), not an op output on the tape.
    pub fn is_leaf(&self) -> bool {
        self.meta.as_ref().is_none_or(|m| m.node.is_none())
    }

    /// The gradient accumulated into this leaf by `backward()`.
    pub fn grad(&self) -> Option<Tensor> {
        let meta = self.meta.as_ref()?;
        meta.grad.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }
    /// Forgets the accumulated gradient (the next backward starts from zero).
    pub fn zero_grad(&self) {
        if let Some(meta) = &self.meta {
            *meta.grad.lock().unwrap_or_else(|e| e.into_inner()) = None;
        }
    }
    /// Replaces the accumulated gradient (used by gradient caching and optimisers).
    pub fn set_grad(&self, grad: Option<Tensor>) -> Result<()> {
        let Some(meta) = &self.meta else {
            return Err(Error::Autograd("set_grad on a tensor that does not require grad".into()));
        };
        if let Some(g) = &grad
            && g.shape() != self.shape()
        {
            return Err(Error::shape(
                "set_grad",
                format!("gradient {:?} for tensor {:?}", g.shape(), self.shape()),
            ));
        }
        if let Some(g) = &grad
            && g.dtype() != self.dtype()
        {
            return Err(Error::invalid(
                "set_grad",
                format!("an {} gradient for an {} tensor", g.dtype(), self.dtype()),
            ));
        }
        *meta.grad.lock().unwrap_or_else(|e| e.into_inner()) = grad.map(|g| g.detach());
        Ok(())
    }

    /// Back-propagates from this scalar to every leaf that requires a gradient.
    pub fn backward(&self) -> Result<()> {
        if self.numel() != 1 {
            return Err(Error::Autograd(format!(
                "backward() needs a scalar, got shape {:?}; use backward_with to seed a gradient",
                self.shape
            )));
        }
        let seed = {
            let _g = autograd::no_grad();
            Tensor::ones(&self.gpu, &self.shape)?.to_dtype(self.dtype)?
        };
        autograd::backward(self, seed)
    }

    /// Back-propagates `grad` (d loss / d self) to every leaf.
    pub fn backward_with(&self, grad: &Tensor) -> Result<()> {
        if grad.shape() != self.shape() {
            return Err(Error::shape(
                "backward_with",
                format!("seed gradient {:?} for tensor {:?}", grad.shape(), self.shape()),
            ));
        }
        if grad.dtype() != self.dtype() {
            return Err(Error::invalid(
                "backward_with",
                format!("an {} seed gradient for an {} tensor", grad.dtype(), self.dtype()),
            ));
        }
        autograd::backward(self, grad.detach())
    }

    /// Downloads the values (submits pending work and waits for it).
    pub fn to_vec(&self) -> Result<Vec<f32>> {
        self.read_later()?.wait()
    }

    /// The single value of a one-element tensor.
    pub fn item(&self) -> Result<f32> {
        if self.numel() != 1 {
            return Err(Error::shape(
                "item",
                format!("needs one element, tensor has shape {:?}", self.shape),
            ));
        }
        self.read_later()?.item()
    }

    /// Submits the work recorded so far with a copy of the values to the host, and returns
    /// without waiting: ops recorded after this are not submitted, so the host can record the
    /// next training step while the device runs this one, and read this one's loss after.
    pub fn read_later(&self) -> Result<PendingValues> {
        let bytes = (self.dtype.size() * self.numel()) as u64;
        let read = self.gpu.read_later(self.buffer(), bytes)?;
        Ok(PendingValues { read, shape: self.shape.to_vec(), dtype: self.dtype })
    }

    /// Same data, new shape (no copy).
    pub fn reshape(&self, shape: &[usize]) -> Result<Tensor> {
        if numel(shape) != self.numel() {
            return Err(Error::shape(
                "reshape",
                format!(
                    "cannot view {:?} ({} elements) as {shape:?} ({} elements)",
                    self.shape,
                    self.numel(),
                    numel(shape)
                ),
            ));
        }
        let from = self.shape.to_vec();
        let out = Tensor { shape: shape.into(), meta: None, ..self.clone() };
        Ok(out.record("reshape", &[self], Box::new(move |g, _| Ok(vec![Some(g.reshape(&from)?)]))))
    }

    /// Attaches the tape node for an op whose inputs are `inputs` (no-op when none needs a grad).
    /// Which storage this tensor views (clones and detached handles share it).
    pub(crate) fn storage_id(&self) -> usize {
        Arc::as_ptr(&self.storage) as usize
    }

    pub(crate) fn record(mut self, name: &'static str, inputs: &[&Tensor], backward: BackwardFn) -> Tensor {
        self.meta = autograd::record(name, &self.shape, self.dtype, inputs, backward);
        self
    }

    pub(crate) fn buffer(&self) -> &wgpu::Buffer {
        self.storage.buffer()
    }
    /// This tensor bound at `slot` of a kernel. The dispatch checks its dtype against what the
    /// kernel declares there, so an op that has no variant for a dtype refuses it in one place.
    pub(crate) fn bind(&self, slot: u32) -> Binding<'_> {
        Binding {
            slot,
            buffer: self.buffer(),
            size: self.dtype.buffer_bytes(self.numel()),
            offset: 0,
            dtype: Some(self.dtype),
        }
    }
    /// Whether two tensors share storage.
    pub fn same_storage(&self, other: &Tensor) -> bool {
        Arc::ptr_eq(&self.storage, &other.storage)
    }
}

/// A tensor's values on their way to the host ([`Tensor::read_later`]).
pub struct PendingValues {
    read: crate::gpu::PendingRead,
    shape: Vec<usize>,
    dtype: Dtype,
}

impl PendingValues {
    /// Waits for the submission that holds the copy (not for later ones) and returns the values.
    pub fn wait(self) -> Result<Vec<f32>> {
        let n = self.shape.iter().product();
        Ok(self.dtype.decode(&self.read.wait()?, n))
    }

    /// The single value of a one-element tensor.
    pub fn item(self) -> Result<f32> {
        if self.shape.iter().product::<usize>() != 1 {
            return Err(Error::shape(
                "item",
                format!("needs one element, tensor has shape {:?}", self.shape),
            ));
        }
        Ok(self.wait()?[0])
    }
}
