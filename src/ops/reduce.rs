//! Reductions: sum and mean over an axis, over everything, and back to a broadcast operand's
//! shape (the backward of broadcasting). Kernel: shaders/reduce.wgsl.

use super::cast::cast_raw;
use super::{WG, row_threads, shader};
use crate::dtype::Dtype;
use crate::error::{Error, Result};
use crate::gpu::{ShaderSource, Template, grid_1d};
use crate::tensor::{Tensor, numel};

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    outer: u32,
    len: u32,
    inner: u32,
    chunk: u32,
    chunks: u32,
    n: u32,
    row: u32,
    scale: f32,
}

/// Below this many threads a pass splits the axis into chunks so enough run.
const PARALLEL_OUTPUTS: usize = 8192;
const CHUNK: usize = 64;
/// On a CPU adapter an axis of up to this many entries is summed in one pass whatever the
/// number of outputs: its few cores are as busy with one workgroup per core as with many, and
/// each further pass costs a launch (~45 us on lavapipe, `bench dispatch`) for a few
/// microseconds of sums. The tiny step's bias and layer-norm gradients (224-640 rows, 64-256
/// columns) took two passes each before.
const SOFTWARE_ONE_PASS_LEN: usize = 1024;

const VEC4_KEY: &str = "reduce[vec4]";

/// shaders/reduce.wgsl on four adjacent inner columns a thread.
fn vec4_source() -> ShaderSource {
    Template::new(shader("reduce"), VEC4_KEY).set("V", "vec4<f32>").build()
}

/// Every generated reduce program (for shader validation tests).
pub fn all_variants() -> Vec<ShaderSource> {
    vec![vec4_source()]
}

/// Sums `x` viewed as [outer, len, inner] over the middle axis, times `scale`: [outer, inner].
/// f16 input sums an f32 copy and stores the sum back as f16: reductions accumulate in f32.
pub(crate) fn sum_axis_raw(x: &Tensor, outer: usize, len: usize, inner: usize, scale: f32) -> Result<Tensor> {
    if x.dtype() != Dtype::F32 {
        let sum = sum_axis_raw(&cast_raw(x, Dtype::F32)?, outer, len, inner, scale)?;
        return cast_raw(&sum, x.dtype());
    }
    let gpu = x.gpu();
    // Columns in fours where they come in fours (bias gradients: a layer's width): on lavapipe a
    // [640, 256] column sum (the attention pool's k_proj bias gradient) took 0.7 ms a launch in
    // scalar loads, one workgroup on one core.
    let vec4 = inner > 0 && inner.is_multiple_of(4);
    let kernel = if vec4 {
        gpu.generated_kernel(VEC4_KEY, "sum_chunks", vec4_source)?
    } else {
        gpu.kernel(shader("reduce"), "sum_chunks")?
    };
    // Threads a pass runs per chunk of the axis.
    let elements = if vec4 { inner / 4 } else { inner };
    let one_pass_len = if gpu.is_software() { SOFTWARE_ONE_PASS_LEN } else { CHUNK };
    let mut current = x.clone();
    let mut len = len;
    loop {
        let chunk =
            if outer * elements >= PARALLEL_OUTPUTS || len <= one_pass_len { len.max(1) } else { CHUNK };
        let chunks = len.div_ceil(chunk).max(1);
        let last = chunks == 1;
        let n = outer * chunks * elements;
        let out = Tensor::empty(gpu, &[outer * chunks * inner])?;
        let groups = grid_1d(n, WG);
        let p = Params {
            outer: outer as u32,
            len: len as u32,
            inner: elements as u32,
            chunk: chunk as u32,
            chunks: chunks as u32,
            n: n as u32,
            row: row_threads(groups),
            scale: if last { scale } else { 1.0 },
        };
        // The profile's shape: [outer, len, inner] summed over len.
        let shape = || format!("{outer}x{len}x{inner} over {len}");
        gpu.dispatch_shaped(
            &kernel,
            bytemuck::bytes_of(&p),
            &[current.bind(1), out.bind(2)],
            groups,
            0,
            &shape,
        )?;
        current = out;
        if last {
            return Ok(current);
        }
        len = chunks;
    }
}

impl Tensor {
    fn reduce_axis(&self, axis: isize, keepdim: bool, mean: bool) -> Result<Tensor> {
        let a = self.axis(axis, if mean { "mean" } else { "sum" })?;
        let shape = self.shape().to_vec();
        let (outer, len, inner) = (numel(&shape[..a]), shape[a], numel(&shape[a + 1..]));
        let scale = if mean { 1.0 / len.max(1) as f32 } else { 1.0 };
        let mut out_shape = shape.clone();
        if keepdim {
            out_shape[a] = 1;
        } else {
            out_shape.remove(a);
        }
        let out = sum_axis_raw(self, outer, len, inner, scale)?.reshape(&out_shape)?;
        let mut kept = shape.clone();
        kept[a] = 1;
        Ok(out.record(
            if mean { "mean" } else { "sum" },
            &[self],
            Box::new(move |g, _| {
                let g = g.reshape(&kept)?;
                let strides = super::elementwise::broadcast_strides(&kept, &shape);
                Ok(vec![Some(super::elementwise::strided_copy(&g, &shape, &strides, scale)?)])
            }),
        ))
    }

    /// Sum over `axis` (negative counts from the end).
    pub fn sum(&self, axis: isize, keepdim: bool) -> Result<Tensor> {
        self.reduce_axis(axis, keepdim, false)
    }
    /// Mean over `axis` (negative counts from the end).
    pub fn mean(&self, axis: isize, keepdim: bool) -> Result<Tensor> {
        self.reduce_axis(axis, keepdim, true)
    }
    /// Sum of every element, as a tensor of shape `[1]`.
    pub fn sum_all(&self) -> Result<Tensor> {
        self.reshape(&[1, self.numel(), 1])?.sum(1, false)?.reshape(&[1])
    }
    /// Mean of every element, as a tensor of shape `[1]`.
    pub fn mean_all(&self) -> Result<Tensor> {
        self.reshape(&[1, self.numel(), 1])?.mean(1, false)?.reshape(&[1])
    }

    /// Sums a tensor of a broadcast result's shape back to `shape`, the shape of one operand
    /// (the backward of broadcasting). Adjacent reduced dimensions are merged into one pass.
    pub fn sum_to_shape(&self, shape: &[usize]) -> Result<Tensor> {
        if self.shape() == shape {
            return Ok(self.clone());
        }
        let out_shape = self.shape();
        let broadcast = super::elementwise::broadcast_shape("sum_to_shape", shape, out_shape)?;
        if broadcast != out_shape {
            return Err(Error::shape("sum_to_shape", format!("{out_shape:?} cannot be summed to {shape:?}")));
        }
        let offset = out_shape.len() - shape.len();
        // Runs of (size, reduced?) with neighbours of the same kind merged.
        let mut runs: Vec<(usize, bool)> = Vec::new();
        for (d, &size) in out_shape.iter().enumerate() {
            let reduced = size != 1 && (d < offset || shape[d - offset] == 1);
            match runs.last_mut() {
                Some((s, r)) if *r == reduced => *s *= size,
                _ => runs.push((size, reduced)),
            }
        }
        let mut t = self.detach();
        for j in 0..runs.len() {
            if runs[j].1 && runs[j].0 > 1 {
                let outer = numel(&runs[..j].iter().map(|r| r.0).collect::<Vec<_>>());
                let inner = numel(&runs[j + 1..].iter().map(|r| r.0).collect::<Vec<_>>());
                t = sum_axis_raw(&t, outer, runs[j].0, inner, 1.0)?;
                runs[j].0 = 1;
            }
        }
        let out = t.reshape(shape)?;
        let (from, to) = (shape.to_vec(), out_shape.to_vec());
        Ok(out.record(
            "sum_to_shape",
            &[self],
            Box::new(move |g, _| {
                let strides = super::elementwise::broadcast_strides(&from, &to);
                Ok(vec![Some(super::elementwise::strided_copy(g, &to, &strides, 1.0)?)])
            }),
        ))
    }
}

/// Plain-CPU references for the tests.
pub mod cpu {
    /// Sum of x viewed as [outer, len, inner] over the middle axis, in f64.
    pub fn sum_axis(x: &[f32], outer: usize, len: usize, inner: usize) -> Vec<f32> {
        let mut out = vec![0.0; outer * inner];
        for o in 0..outer {
            for i in 0..inner {
                let s: f64 = (0..len).map(|l| x[(o * len + l) * inner + i] as f64).sum();
                out[o * inner + i] = s as f32;
            }
        }
        out
    }
}
