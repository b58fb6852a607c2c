//! Casts between storage dtypes (shaders/elementwise_cast.wgsl), and their backward: the
//! gradient cast back to the input's dtype.

use super::{WG, row_threads, shader};
use crate::dtype::Dtype;
use crate::error::{Error, Result};
use crate::gpu::grid_1d;
use crate::tensor::Tensor;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    n: u32,
    row: u32,
    _pad: [u32; 2],
}

/// `x` stored as `dtype`, off the tape.
pub(crate) fn cast_raw(x: &Tensor, dtype: Dtype) -> Result<Tensor> {
    if x.dtype() == dtype {
        return Ok(x.detach());
    }
    let out = Tensor::empty_dtype(x.gpu(), x.shape(), dtype)?;
    cast_into(x, &out)?;
    Ok(out)
}

/// Writes `x` cast to `out`'s dtype into `out` (same element count, dtypes that differ).
pub(crate) fn cast_into(x: &Tensor, out: &Tensor) -> Result<()> {
    let n = x.numel();
    if out.numel() != n {
        return Err(Error::shape("to_dtype", format!("{:?} into {:?}", x.shape(), out.shape())));
    }
    // One thread per word of the f16 side: two elements.
    let groups = grid_1d(n.div_ceil(2), WG);
    let p = Params { n: n as u32, row: row_threads(groups), _pad: [0; 2] };
    let (entry, bindings) = match (x.dtype(), out.dtype()) {
        (Dtype::F32, Dtype::F16) => ("to_f16", [x.bind(1), out.bind(3)]),
        (Dtype::F16, Dtype::F32) => ("to_f32", [x.bind(2), out.bind(4)]),
        (from, to) => return Err(Error::invalid("to_dtype", format!("no cast from {from} to {to}"))),
    };
    let kernel = x.gpu().kernel(shader("elementwise_cast"), entry)?;
    x.gpu().dispatch(&kernel, bytemuck::bytes_of(&p), &bindings, groups)
}

/// `copy` (`src` already cast to another dtype, off the tape) recorded as `src.to_dtype(...)`:
/// its gradient is cast back to `src`'s dtype.
pub(crate) fn as_cast_of(copy: &Tensor, src: &Tensor) -> Tensor {
    let from = src.dtype();
    copy.detach().record("to_dtype", &[src], Box::new(move |g, _| Ok(vec![Some(cast_raw(g, from)?)])))
}

impl Tensor {
    /// This tensor stored as `dtype` (itself when it already is). f32 to f16 rounds to nearest
    /// even, with overflow to infinity; f16 to f32 is exact. The gradient is cast back.
    pub fn to_dtype(&self, dtype: Dtype) -> Result<Tensor> {
        if dtype == self.dtype() {
            return Ok(self.clone());
        }
        Ok(as_cast_of(&cast_raw(self, dtype)?, self))
    }
}
