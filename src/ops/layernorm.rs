//! Layer normalisation over the last dimension with an affine weight and bias (CLIP's
//! LayerNorm, eps 1e-5). Kernels: shaders/layernorm.wgsl. The forward saves the mean and rstd of
//! each row; the backward gives the input gradient per row and the weight and bias gradients as
//! column sums reduced on the device (chunked partials, then `sum_axis_raw`).
//! The activations (x, delta, y, the sum and their gradients) may be stored as f16; weight,
//! bias, their gradients, mean, rstd and every reduction stay f32.

use super::reduce::sum_axis_raw;
use super::rows::RowKernel;
use super::{WG, row_threads, shader};
use crate::dtype::Dtype;
use crate::error::{Error, Result};
use crate::gpu::{Gpu, Kernel, ShaderSource, Template, grid_1d};
use crate::tensor::Tensor;
use std::sync::Arc;

/// The epsilon CLIP's (and PyTorch's default) LayerNorm adds to the variance.
pub const LAYER_NORM_EPS: f32 = 1e-5;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    rows: u32,
    width: u32,
    groups_x: u32,
    eps: f32,
    chunk: u32,
    chunks: u32,
    row: u32,
    _pad: u32,
}

/// Enough (chunk, column) threads to fill a device: chunks of rows for the parameter gradients.
const PARAM_THREADS: usize = 16384;

impl Tensor {
    /// Layer normalisation over the last dimension with eps 1e-5: `weight` and `bias` have the
    /// shape `[width]` of that dimension.
    pub fn layer_norm(&self, weight: &Tensor, bias: &Tensor) -> Result<Tensor> {
        self.layer_norm_eps(weight, bias, LAYER_NORM_EPS)
    }

    /// As [`Tensor::layer_norm`] with a chosen epsilon.
    pub fn layer_norm_eps(&self, weight: &Tensor, bias: &Tensor, eps: f32) -> Result<Tensor> {
        self.layer_norm_with_kernel(weight, bias, eps, RowKernel::for_gpu(self.gpu()))
    }

    /// As [`Tensor::layer_norm_eps`] on a chosen thread layout (for tests and benchmarks).
    pub fn layer_norm_with_kernel(
        &self,
        weight: &Tensor,
        bias: &Tensor,
        eps: f32,
        layout: RowKernel,
    ) -> Result<Tensor> {
        Ok(layer_norm_raw(self, None, weight, bias, eps, layout)?.1)
    }

    /// (x + delta, layer_norm(x + delta)) in one pass: a pre-norm transformer block's residual
    /// add and the norm after it. With `fusion::enabled()` off, the add and then the norm.
    pub fn add_layer_norm(&self, delta: &Tensor, weight: &Tensor, bias: &Tensor) -> Result<(Tensor, Tensor)> {
        let layout = RowKernel::for_gpu(self.gpu());
        if !super::fusion::enabled() {
            let sum = self.add(delta)?;
            let normed = sum.layer_norm_with_kernel(weight, bias, LAYER_NORM_EPS, layout)?;
            return Ok((sum, normed));
        }
        self.add_layer_norm_with_kernel(delta, weight, bias, layout)
    }

    /// The fused kernel of [`Tensor::add_layer_norm`] on a chosen thread layout, whatever
    /// `fusion::enabled()` says (for tests).
    pub fn add_layer_norm_with_kernel(
        &self,
        delta: &Tensor,
        weight: &Tensor,
        bias: &Tensor,
        layout: RowKernel,
    ) -> Result<(Tensor, Tensor)> {
        if delta.shape() != self.shape() {
            return Err(Error::shape(
                "layer_norm",
                format!("the residual add needs equal shapes, got {:?} + {:?}", self.shape(), delta.shape()),
            ));
        }
        let (sum, normed) = layer_norm_raw(self, Some(delta), weight, bias, LAYER_NORM_EPS, layout)?;
        let sum = sum.expect("a sum with a delta");
        let sum =
            sum.record("add", &[self, delta], Box::new(|g, _| Ok(vec![Some(g.clone()), Some(g.clone())])));
        Ok((sum, normed))
    }
}

/// The forward of a layer norm of `x` (of `x + delta` when given, also returned): the
/// normalised tensor with its backward recorded against x (and delta), weight and bias.
fn layer_norm_raw(
    x: &Tensor,
    delta: Option<&Tensor>,
    weight: &Tensor,
    bias: &Tensor,
    eps: f32,
    layout: RowKernel,
) -> Result<(Option<Tensor>, Tensor)> {
    let shape = x.shape().to_vec();
    let Some(&width) = shape.last() else {
        return Err(Error::shape("layer_norm", "needs at least one dimension, got a scalar"));
    };
    for (what, t) in [("weight", weight), ("bias", bias)] {
        if t.shape() != [width] {
            return Err(Error::shape(
                "layer_norm",
                format!("{what} must have shape [{width}] for input {shape:?}, got {:?}", t.shape()),
            ));
        }
    }
    if eps.is_nan() || eps <= 0.0 {
        return Err(Error::invalid("layer_norm", format!("eps must be positive, got {eps}")));
    }
    let dtype = x.dtype();
    if let Some(d) = delta.filter(|d| d.dtype() != dtype) {
        return Err(Error::invalid(
            "layer_norm",
            format!("the residual add needs one dtype, got {dtype} + {}", d.dtype()),
        ));
    }
    let gpu = x.gpu();
    let rows = x.numel().checked_div(width).unwrap_or(0);
    let out = Tensor::empty_dtype(gpu, &shape, dtype)?;
    let mean = Tensor::empty(gpu, &[rows])?;
    let rstd = Tensor::empty(gpu, &[rows])?;
    let groups = layout.grid(rows);
    let p = Params {
        rows: rows as u32,
        width: width as u32,
        groups_x: groups[0],
        eps,
        chunk: 0,
        chunks: 0,
        row: 0,
        _pad: 0,
    };
    let forward = entry(layout, "layernorm_forward", width);
    // Each tensor at its scalar slot and its slot of fours (a kernel binds the ones it reads).
    let mut bindings = vec![weight.bind(2), bias.bind(3), out.bind(5), mean.bind(6), rstd.bind(7)];
    bindings.extend([weight.bind(13), bias.bind(14), out.bind(16)]);
    let sum = match delta {
        Some(d) => {
            let sum = Tensor::empty_dtype(gpu, &shape, dtype)?;
            let kernel = program(gpu, true, &forward, dtype)?;
            bindings.extend([x.bind(1), d.bind(10), sum.bind(11), x.bind(12), d.bind(17), sum.bind(18)]);
            gpu.dispatch(&kernel, bytemuck::bytes_of(&p), &bindings, groups)?;
            Some(sum)
        }
        None => {
            let kernel = program(gpu, false, &forward, dtype)?;
            bindings.extend([x.bind(1), x.bind(12)]);
            gpu.dispatch(&kernel, bytemuck::bytes_of(&p), &bindings, groups)?;
            None
        }
    };
    // The backward reads the normalised input: x, or the sum just written.
    let (saved, w) = (sum.clone().unwrap_or_else(|| x.clone()).detach(), weight.clone());
    let mut inputs = vec![x];
    inputs.extend(delta);
    inputs.extend([weight, bias]);
    let params_at = inputs.len() - 2;
    let normed = out.record(
        "layer_norm",
        &inputs,
        Box::new(move |g, needs| {
            let gpu = g.gpu();
            let input_grad = needs[..params_at].iter().any(|&n| n);
            let dx = if input_grad {
                let dx = Tensor::empty_dtype(gpu, g.shape(), dtype)?;
                let kernel = program(gpu, false, &entry(layout, "layernorm_backward", width), dtype)?;
                let mut bindings =
                    vec![saved.bind(1), w.bind(2), g.bind(4), dx.bind(5), mean.bind(6), rstd.bind(7)];
                bindings.extend([saved.bind(12), w.bind(13), g.bind(15), dx.bind(16)]);
                gpu.dispatch(&kernel, bytemuck::bytes_of(&p), &bindings, groups)?;
                Some(dx)
            } else {
                None
            };
            let (need_w, need_b) = (needs[params_at], needs[params_at + 1]);
            let (dw, db) = if (need_w || need_b) && rows > 0 {
                let (dw, db) = param_grads(&saved, g, &mean, &rstd, rows, width)?;
                (need_w.then_some(dw), need_b.then_some(db))
            } else if need_w || need_b {
                (
                    need_w.then(|| Tensor::zeros(gpu, &[width])).transpose()?,
                    need_b.then(|| Tensor::zeros(gpu, &[width])).transpose()?,
                )
            } else {
                (None, None)
            };
            // x and delta enter as their sum: the same gradient for each.
            let mut grads: Vec<Option<Tensor>> =
                needs[..params_at].iter().map(|&n| dx.clone().filter(|_| n)).collect();
            grads.extend([dw, db]);
            Ok(grads)
        }),
    );
    Ok((sum, normed))
}

/// The entry point of `base` for `layout` on rows of `width`: one thread per row reads fours
/// where the width is a multiple of 4.
fn entry(layout: RowKernel, base: &'static str, width: usize) -> String {
    match layout {
        RowKernel::Thread if width.is_multiple_of(4) => format!("{base}_rows4"),
        layout => layout.entry(base),
    }
}

/// The layer-norm program on `dtype` storage, with the residual add when `add`.
fn program(gpu: &Gpu, add: bool, entry: &str, dtype: Dtype) -> Result<Arc<Kernel>> {
    if dtype == Dtype::F16 {
        gpu.require_f16("layer_norm")?;
    }
    if !add && dtype == Dtype::F32 {
        return gpu.kernel(shader("layernorm"), entry);
    }
    gpu.generated_kernel(&key(add, dtype), entry, || variant(add, dtype))
}

fn key(add: bool, dtype: Dtype) -> String {
    match (add, dtype) {
        (true, Dtype::F32) => "layernorm[add]".into(),
        (add, dtype) => format!("layernorm[{}{dtype}]", if add { "add " } else { "" }),
    }
}

/// shaders/layernorm.wgsl on `dtype` storage; with `add`, its forward normalises x + delta
/// and writes that sum (rounded to the storage type first, so that the norm is the norm of
/// the stored sum, which the backward reads).
fn variant(add: bool, dtype: Dtype) -> ShaderSource {
    let mut t = Template::new(shader("layernorm"), key(add, dtype)).storage(dtype);
    if add {
        t = t.fill(
            "INPUT",
            "@group(0) @binding(10) var<storage, read> delta: array<S>;
@group(0) @binding(11) var<storage, read_write> sum: array<S>;

fn first_x(i: u32) -> f32 {
    let v = S(f32(x[i]) + f32(delta[i]));
    sum[i] = v;
    return f32(v);
}
fn again_x(i: u32) -> f32 {
    return f32(sum[i]);
}
@group(0) @binding(17) var<storage, read> delta4: array<vec4<S>>;
@group(0) @binding(18) var<storage, read_write> sum4: array<vec4<S>>;

fn first_x4(i: u32) -> vec4<f32> {
    let v = vec4<S>(vec4<f32>(x4[i]) + vec4<f32>(delta4[i]));
    sum4[i] = v;
    return vec4<f32>(v);
}
fn again_x4(i: u32) -> vec4<f32> {
    return vec4<f32>(sum4[i]);
}
",
        );
    }
    t.build()
}

/// Every generated layer-norm program (for shader validation tests).
pub fn all_variants() -> Vec<ShaderSource> {
    vec![variant(true, Dtype::F32), variant(false, Dtype::F16), variant(true, Dtype::F16)]
}

/// Column sums of g * xhat and g over all rows, as [width] tensors.
fn param_grads(
    x: &Tensor,
    g: &Tensor,
    mean: &Tensor,
    rstd: &Tensor,
    rows: usize,
    width: usize,
) -> Result<(Tensor, Tensor)> {
    let gpu = g.gpu();
    let chunks = (PARAM_THREADS / width.max(1)).clamp(1, rows);
    let chunk = rows.div_ceil(chunks);
    let chunks = rows.div_ceil(chunk);
    let dw = Tensor::empty(gpu, &[chunks, width])?;
    let db = Tensor::empty(gpu, &[chunks, width])?;
    // Rows of whole fours: a thread sums four columns, read as vec4s.
    let fours = width.is_multiple_of(4);
    let groups = grid_1d(chunks * if fours { width / 4 } else { width }, WG);
    let p = Params {
        rows: rows as u32,
        width: width as u32,
        groups_x: 0,
        eps: 0.0,
        chunk: chunk as u32,
        chunks: chunks as u32,
        row: row_threads(groups),
        _pad: 0,
    };
    let entry = if fours { "layernorm_params_partial4" } else { "layernorm_params_partial" };
    let kernel = program(gpu, false, entry, g.dtype())?;
    let mut bindings = vec![x.bind(1), g.bind(4), mean.bind(6), rstd.bind(7), dw.bind(8), db.bind(9)];
    bindings.extend([x.bind(12), g.bind(15), dw.bind(19), db.bind(20)]);
    gpu.dispatch(&kernel, bytemuck::bytes_of(&p), &bindings, groups)?;
    if chunks == 1 {
        return Ok((dw.reshape(&[width])?, db.reshape(&[width])?));
    }
    Ok((
        sum_axis_raw(&dw, 1, chunks, width, 1.0)?.reshape(&[width])?,
        sum_axis_raw(&db, 1, chunks, width, 1.0)?.reshape(&[width])?,
    ))
}

/// Plain-CPU reference.
pub mod cpu {
    /// Layer norm of each `width`-long row (in f64): returns (y, mean, rstd).
    pub fn layer_norm(x: &[f32], weight: &[f32], bias: &[f32], eps: f32) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let width = weight.len();
        let mut y = vec![0.0; x.len()];
        let (mut means, mut rstds) = (Vec::new(), Vec::new());
        for (row, out) in x.chunks(width).zip(y.chunks_mut(width)) {
            let n = width as f64;
            let mean = row.iter().map(|&v| v as f64).sum::<f64>() / n;
            let var = row.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
            let rstd = 1.0 / (var + eps as f64).sqrt();
            for (i, o) in out.iter_mut().enumerate() {
                *o = ((row[i] as f64 - mean) * rstd * weight[i] as f64 + bias[i] as f64) as f32;
            }
            means.push(mean as f32);
            rstds.push(rstd as f32);
        }
        (y, means, rstds)
    }
}
