//! Concatenation along a dimension and its inverse, `narrow` (a slice along a dimension); each
//! is the other's backward. Kernel: shaders/concat.wgsl (a block copy between [outer, *, inner]
//! views). f32 or f16 storage: every operand of one call has the same dtype.

use super::pool::rows_grid;
use crate::error::{Error, Result};
use crate::gpu::ShaderSource;
use crate::tensor::{Tensor, numel};

/// Every generated concat program (for shader validation tests).
pub fn all_variants() -> Vec<ShaderSource> {
    vec![super::f16_program("concat")]
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    block: u32,
    src_stride: u32,
    src_off: u32,
    dst_stride: u32,
    dst_off: u32,
    outer: u32,
    gy: u32,
    _pad: u32,
}

/// Copies `len` of src's `src_len` entries along the axis (from `src_start`) into dst's `dst_len`
/// entries (from `dst_start`), for tensors viewed as [outer, axis, inner].
#[allow(clippy::too_many_arguments)]
fn copy_slice(
    src: &Tensor,
    dst: &Tensor,
    outer: usize,
    inner: usize,
    len: usize,
    src_len: usize,
    src_start: usize,
    dst_len: usize,
    dst_start: usize,
) -> Result<()> {
    let block = len * inner;
    if block == 0 || outer == 0 {
        return Ok(());
    }
    let (groups, gy) = rows_grid(block.div_ceil(256).min(1024), outer);
    let p = Params {
        block: block as u32,
        src_stride: (src_len * inner) as u32,
        src_off: (src_start * inner) as u32,
        dst_stride: (dst_len * inner) as u32,
        dst_off: (dst_start * inner) as u32,
        outer: outer as u32,
        gy,
        _pad: 0,
    };
    let gpu = src.gpu();
    let kernel = super::storage_kernel(gpu, "concat", "copy_block", dst.dtype(), "cat and narrow")?;
    gpu.dispatch(&kernel, bytemuck::bytes_of(&p), &[src.bind(1), dst.bind(2)], groups)
}

fn narrow_raw(x: &Tensor, axis: usize, start: usize, len: usize) -> Result<Tensor> {
    let shape = x.shape();
    let mut out_shape = shape.to_vec();
    out_shape[axis] = len;
    let out = Tensor::empty_dtype(x.gpu(), &out_shape, x.dtype())?;
    let (outer, inner) = (numel(&shape[..axis]), numel(&shape[axis + 1..]));
    copy_slice(x, &out, outer, inner, len, shape[axis], start, len, 0)?;
    Ok(out)
}

fn check_size(op: &'static str, shape: &[usize]) -> Result<()> {
    if numel(shape) > u32::MAX as usize / 2 {
        return Err(Error::invalid(op, format!("shape {shape:?} is too large for one launch")));
    }
    Ok(())
}

impl Tensor {
    /// Concatenates `tensors` along `dim` (negative counts from the end); every other
    /// dimension must agree.
    pub fn cat(tensors: &[&Tensor], dim: isize) -> Result<Tensor> {
        let op = "cat";
        let first = tensors.first().ok_or_else(|| Error::invalid(op, "needs at least one tensor"))?;
        let axis = first.axis(dim, op)?;
        let base = first.shape();
        let mut total = 0;
        for t in tensors {
            let s = t.shape();
            if s.len() != base.len() || (0..s.len()).any(|d| d != axis && s[d] != base[d]) {
                return Err(Error::shape(
                    op,
                    format!("{s:?} does not match {base:?} outside dimension {axis}"),
                ));
            }
            if t.dtype() != first.dtype() {
                return Err(Error::invalid(
                    op,
                    format!(
                        "needs one dtype, got {} and {} (convert with to_dtype)",
                        first.dtype(),
                        t.dtype()
                    ),
                ));
            }
            total += s[axis];
        }
        let mut out_shape = base.to_vec();
        out_shape[axis] = total;
        check_size(op, &out_shape)?;
        let out = Tensor::empty_dtype(first.gpu(), &out_shape, first.dtype())?;
        let (outer, inner) = (numel(&base[..axis]), numel(&base[axis + 1..]));
        let mut starts = Vec::with_capacity(tensors.len());
        let mut start = 0;
        for t in tensors {
            let len = t.shape()[axis];
            copy_slice(t, &out, outer, inner, len, len, 0, total, start)?;
            starts.push((start, len));
            start += len;
        }
        Ok(out.record(
            "cat",
            tensors,
            Box::new(move |g, needs| {
                starts
                    .iter()
                    .zip(needs)
                    .map(|(&(start, len), &need)| need.then(|| narrow_raw(g, axis, start, len)).transpose())
                    .collect()
            }),
        ))
    }

    /// The slice `start .. start + len` along `dim` (a copy), as PyTorch's `narrow`.
    pub fn narrow(&self, dim: isize, start: usize, len: usize) -> Result<Tensor> {
        let op = "narrow";
        let axis = self.axis(dim, op)?;
        let size = self.shape()[axis];
        if start + len > size {
            return Err(Error::invalid(
                op,
                format!("slice {start}..{} is outside dimension {axis} of {:?}", start + len, self.shape()),
            ));
        }
        check_size(op, self.shape())?;
        let out = narrow_raw(self, axis, start, len)?;
        let shape = self.shape().to_vec();
        Ok(out.record(
            "narrow",
            &[self],
            Box::new(move |g, _| {
                let full = Tensor::empty_dtype(g.gpu(), &shape, g.dtype())?;
                full.fill_(0.0)?;
                let (outer, inner) = (numel(&shape[..axis]), numel(&shape[axis + 1..]));
                copy_slice(g, &full, outer, inner, len, len, 0, shape[axis], start)?;
                Ok(vec![Some(full)])
            }),
        ))
    }
}

/// Plain-CPU references for row-major tensors.
pub mod cpu {
    use crate::tensor::numel;

    pub fn cat(parts: &[(&[f32], &[usize])], axis: usize) -> Vec<f32> {
        let base = parts[0].1;
        let (outer, inner) = (numel(&base[..axis]), numel(&base[axis + 1..]));
        let mut out = Vec::new();
        for o in 0..outer {
            for (data, shape) in parts {
                let block = shape[axis] * inner;
                out.extend_from_slice(&data[o * block..(o + 1) * block]);
            }
        }
        out
    }

    pub fn narrow(x: &[f32], shape: &[usize], axis: usize, start: usize, len: usize) -> Vec<f32> {
        let (outer, inner) = (numel(&shape[..axis]), numel(&shape[axis + 1..]));
        let mut out = Vec::new();
        for o in 0..outer {
            let row = &x[o * shape[axis] * inner..(o + 1) * shape[axis] * inner];
            out.extend_from_slice(&row[start * inner..(start + len) * inner]);
        }
        out
    }
}
