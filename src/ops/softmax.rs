//! Softmax over the last dimension, optionally scaled and causally masked (attention scores).
//! Kernels: shaders/softmax.wgsl, one workgroup per row. The forward saves its output, which
//! is all the backward needs: dx = scale * y * (g - sum(g * y)). Runs on f32 or f16 storage
//! (the input's dtype; the maths is f32).

use super::rows::RowKernel;
use crate::error::{Error, Result};
use crate::gpu::ShaderSource;
use crate::tensor::Tensor;

/// Every generated softmax program (for shader validation tests).
pub fn all_variants() -> Vec<ShaderSource> {
    vec![super::f16_program("softmax")]
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    rows: u32,
    width: u32,
    groups_x: u32,
    causal_len: u32,
    scale: f32,
    _pad: [u32; 3],
}

/// What the softmax applies before normalising.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SoftmaxOptions {
    /// Multiplies the input first (1/sqrt(d) for attention scores).
    pub scale: f32,
    /// Treats the input as [.., L, width] scores of L queries and masks column j of query i
    /// when j > i (those outputs are 0).
    pub causal: bool,
}

impl Default for SoftmaxOptions {
    fn default() -> Self {
        Self { scale: 1.0, causal: false }
    }
}

fn launch(
    entry: &'static str,
    layout: RowKernel,
    p: Params,
    inputs: &[(u32, &Tensor)],
    out: &Tensor,
) -> Result<()> {
    let gpu = out.gpu();
    let kernel = super::storage_kernel(gpu, "softmax", &layout.entry(entry), out.dtype(), "softmax")?;
    let groups = layout.grid(p.rows as usize);
    let p = Params { groups_x: groups[0], ..p };
    let mut bindings: Vec<_> = inputs.iter().map(|(slot, t)| t.bind(*slot)).collect();
    bindings.push(out.bind(4));
    gpu.dispatch(&kernel, bytemuck::bytes_of(&p), &bindings, groups)
}

impl Tensor {
    /// Softmax over the last dimension.
    pub fn softmax(&self) -> Result<Tensor> {
        self.softmax_with(SoftmaxOptions::default())
    }

    /// Softmax over the last dimension of `scale * self`, causally masked when asked.
    pub fn softmax_with(&self, opts: SoftmaxOptions) -> Result<Tensor> {
        self.softmax_with_kernel(opts, RowKernel::for_gpu(self.gpu()))
    }

    /// As [`Tensor::softmax_with`] on a chosen thread layout (for tests and benchmarks).
    pub fn softmax_with_kernel(&self, opts: SoftmaxOptions, layout: RowKernel) -> Result<Tensor> {
        let shape = self.shape().to_vec();
        let Some(&width) = shape.last() else {
            return Err(Error::shape("softmax", "needs at least one dimension, got a scalar"));
        };
        let causal_len = if opts.causal {
            if shape.len() < 2 {
                return Err(Error::shape(
                    "softmax",
                    format!("a causal mask needs [.., queries, keys] scores, got {shape:?}"),
                ));
            }
            shape[shape.len() - 2]
        } else {
            0
        };
        let rows = self.numel().checked_div(width).unwrap_or(0);
        let out = Tensor::empty_dtype(self.gpu(), &shape, self.dtype())?;
        let p = Params {
            rows: rows as u32,
            width: width as u32,
            groups_x: 0,
            causal_len: causal_len as u32,
            scale: opts.scale,
            _pad: [0; 3],
        };
        launch("softmax_forward", layout, p, &[(1, self)], &out)?;
        let y = out.clone();
        Ok(out.record(
            "softmax",
            &[self],
            Box::new(move |g, _| {
                let dx = Tensor::empty_dtype(g.gpu(), g.shape(), y.dtype())?;
                launch("softmax_backward", layout, p, &[(2, &y), (3, g)], &dx)?;
                Ok(vec![Some(dx)])
            }),
        ))
    }
}

/// Plain-CPU reference.
pub mod cpu {
    use super::SoftmaxOptions;

    /// Softmax of each `width`-long row of `scale * x` (in f64), masked as `opts` says, where
    /// `queries` is the length of the second-to-last dimension (used by the causal mask).
    pub fn softmax(x: &[f32], width: usize, queries: usize, opts: SoftmaxOptions) -> Vec<f32> {
        let mut y = vec![0.0; x.len()];
        for (r, (row, out)) in x.chunks(width).zip(y.chunks_mut(width)).enumerate() {
            let end = if opts.causal { (r % queries + 1).min(width) } else { width };
            let m = row[..end].iter().map(|&v| opts.scale as f64 * v as f64).fold(f64::MIN, f64::max);
            let e: Vec<f64> = row[..end].iter().map(|&v| (opts.scale as f64 * v as f64 - m).exp()).collect();
            let s: f64 = e.iter().sum();
            for (o, v) in out.iter_mut().zip(&e) {
                *o = (v / s) as f32;
            }
        }
        y
    }
}
