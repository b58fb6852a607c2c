//! Layer normalisation over the last dimension with an affine weight and bias (CLIP's
//! LayerNorm, eps 1e-5). Kernels: shaders/layernorm.wgsl. The forward saves the mean and rstd of
//! each row; the backward gives the input gradient per row and the weight and bias gradients as
//! column sums reduced on the device (chunked partials, then `sum_axis_raw`).

use super::reduce::sum_axis_raw;
use super::rows::RowKernel;
use super::{WG, row_threads, shader};
use crate::error::{Error, Result};
use crate::gpu::grid_1d;
use crate::tensor::Tensor;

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
    /// shape [width] of that dimension.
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
    let gpu = x.gpu();
    let rows = x.numel().checked_div(width).unwrap_or(0);
    let out = Tensor::empty(gpu, &shape)?;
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
    let entry = layout.entry("layernorm_forward");
    let mut bindings = vec![weight.bind(2), bias.bind(3), out.bind(5), mean.bind(6), rstd.bind(7)];
    let sum = match delta {
        Some(d) => {
            let sum = Tensor::empty(gpu, &shape)?;
            let kernel = gpu.generated_kernel(ADD_KEY, &entry, add_variant)?;
            bindings.extend([x.bind(1), d.bind(10), sum.bind(11)]);
            gpu.dispatch(&kernel, bytemuck::bytes_of(&p), &bindings, groups)?;
            Some(sum)
        }
        None => {
            let kernel = gpu.kernel(shader("layernorm"), &entry)?;
            bindings.push(x.bind(1));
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
                let dx = Tensor::empty(gpu, g.shape())?;
                let kernel = gpu.kernel(shader("layernorm"), &layout.entry("layernorm_backward"))?;
                gpu.dispatch(
                    &kernel,
                    bytemuck::bytes_of(&p),
                    &[saved.bind(1), w.bind(2), g.bind(4), dx.bind(5), mean.bind(6), rstd.bind(7)],
                    groups,
                )?;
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

/// The pipeline-cache name of the layer norm with the residual add.
const ADD_KEY: &str = "layernorm[add]";

/// shaders/layernorm.wgsl whose forward normalises x + delta and writes that sum.
fn add_variant() -> crate::gpu::ShaderSource {
    crate::gpu::Template::new(shader("layernorm"), ADD_KEY)
        .fill(
            "INPUT",
            "@group(0) @binding(10) var<storage, read> delta: array<f32>;
@group(0) @binding(11) var<storage, read_write> sum: array<f32>;

fn first_x(i: u32) -> f32 {
    let v = x[i] + delta[i];
    sum[i] = v;
    return v;
}
fn again_x(i: u32) -> f32 {
    return sum[i];
}
",
        )
        .build()
}

/// Every generated layer-norm program (for shader validation tests).
pub fn all_variants() -> Vec<crate::gpu::ShaderSource> {
    vec![add_variant()]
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
    let groups = grid_1d(chunks * width, WG);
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
    let kernel = gpu.kernel(shader("layernorm"), "layernorm_params_partial")?;
    gpu.dispatch(
        &kernel,
        bytemuck::bytes_of(&p),
        &[x.bind(1), g.bind(4), mean.bind(6), rstd.bind(7), dw.bind(8), db.bind(9)],
        groups,
    )?;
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
