//! Benchmarks of the transformer kernels: fused and unfused attention, layer norm, softmax.
//! Shared by `decisionnce bench attention|layernorm|softmax`.

use super::{BenchConfig, BenchResult, measure, with_precision};
use crate::dtype::Dtype;
use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::ops::attention::{self, AttentionKernel, AttentionOptions};
use crate::ops::softmax::SoftmaxOptions;
use crate::tensor::Tensor;

fn random_tensor(gpu: &Gpu, shape: &[usize], seed: u64, lo: f32, hi: f32) -> Result<Tensor> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let n: usize = shape.iter().product();
    let data: Vec<f32> = (0..n).map(|_| rng.random_range(lo..hi)).collect();
    Tensor::from_slice(gpu, &data, shape)
}

/// One attention problem: Q [batch, heads, len, dim], K and V [batch, heads, keys, dim].
#[derive(Clone, Copy, Debug)]
pub struct AttentionShape {
    pub batch: usize,
    pub heads: usize,
    pub len: usize,
    /// Keys per query (equal to `len` except for the attention pool's single query).
    pub keys: usize,
    pub dim: usize,
    pub causal: bool,
}

impl AttentionShape {
    fn label(&self) -> String {
        let keys = if self.keys == self.len { String::new() } else { format!(" keys {}", self.keys) };
        format!(
            "b{} h{} L{}{keys} d{}{}",
            self.batch,
            self.heads,
            self.len,
            self.dim,
            if self.causal { " causal" } else { "" }
        )
    }
    /// Query-key pairs the mask lets through.
    fn pairs(&self) -> f64 {
        let bh = (self.batch * self.heads) as f64;
        if self.causal {
            bh * (self.len * (self.len + 1) / 2) as f64
        } else {
            bh * (self.len * self.keys) as f64
        }
    }
}

/// The shapes `bench attention` runs with no shape given: the text tower (8 sequences and the
/// issue's 64, 8 heads of 64, 77 tokens, causal) and the RN50 attention pool (32 heads of 64 over
/// 50 tokens: full self-attention over the grid, and the pool's single mean-token query).
pub fn attention_suite() -> Vec<AttentionShape> {
    let text = |batch| AttentionShape { batch, heads: 8, len: 77, keys: 77, dim: 64, causal: true };
    let pool_full = AttentionShape { batch: 8, heads: 32, len: 50, keys: 50, dim: 64, causal: false };
    let pool_query = AttentionShape { batch: 64, heads: 32, len: 1, keys: 50, dim: 64, causal: false };
    vec![text(8), text(64), AttentionShape { causal: false, ..text(64) }, pool_full, pool_query]
}

/// How a benchmark stores Q, K, V and O (the fused kernels read each through its strides).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum AttentionLayout {
    /// [batch, heads, len, dim] tensors ([`attention::attention`]).
    #[default]
    HeadsMajor,
    /// [batch, len, heads, dim] tensors, as projections leave them
    /// ([`attention::attention_token_major`]).
    TokenMajor,
    /// One [batch, len, 3, heads, dim] projection read in place, O token-major
    /// ([`attention::attention_packed`]; self-attention: keys = len).
    Packed,
}

impl AttentionLayout {
    pub const NAMES: &'static str = "heads-major, token-major or packed";
    pub fn name(self) -> &'static str {
        match self {
            AttentionLayout::HeadsMajor => "heads-major",
            AttentionLayout::TokenMajor => "token-major",
            AttentionLayout::Packed => "packed",
        }
    }
    pub fn parse(s: &str) -> std::result::Result<Self, String> {
        [AttentionLayout::HeadsMajor, AttentionLayout::TokenMajor, AttentionLayout::Packed]
            .into_iter()
            .find(|l| l.name() == s)
            .ok_or_else(|| format!("unknown layout '{s}': expected {}", Self::NAMES))
    }
}

/// Which implementation a benchmark runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AttentionImpl {
    Fused(AttentionKernel),
    /// matmul, scaled masked softmax, matmul.
    Unfused,
}

/// Times attention forward (or forward + backward) at one shape, its tensors stored as `layout`
/// says. GFLOP/s count the useful multiply-adds of Q K^T and P V over the unmasked pairs (4 *
/// pairs * dim for the forward; the backward's conventional 2.5 times that is added with
/// `backward`). The unfused composition runs heads-major only; packed needs keys = len.
pub fn attention_bench(
    gpu: &Gpu,
    s: AttentionShape,
    imp: AttentionImpl,
    layout: AttentionLayout,
    backward: bool,
    precision: Dtype,
    cfg: BenchConfig,
) -> Result<BenchResult> {
    let op = "bench attention";
    if layout != AttentionLayout::HeadsMajor && imp == AttentionImpl::Unfused {
        return Err(Error::invalid(op, "the unfused composition runs on the heads-major layout only"));
    }
    if layout == AttentionLayout::Packed && s.keys != s.len {
        return Err(Error::invalid(
            op,
            format!("the packed layout is self-attention: --keys must equal --len ({})", s.len),
        ));
    }
    let [q_shape, k_shape] = match layout {
        AttentionLayout::HeadsMajor => [[s.batch, s.heads, s.len, s.dim], [s.batch, s.heads, s.keys, s.dim]],
        _ => [[s.batch, s.len, s.heads, s.dim], [s.batch, s.keys, s.heads, s.dim]],
    };
    let input = |shape: &[usize], seed| random_tensor(gpu, shape, seed, -1.0, 1.0)?.to_dtype(precision);
    let (q, k, v, g) = (input(&q_shape, 1)?, input(&k_shape, 2)?, input(&k_shape, 3)?, input(&q_shape, 4)?);
    let qkv = if layout == AttentionLayout::Packed {
        input(&[s.batch, s.len, 3, s.heads, s.dim], 5)?
    } else {
        q.clone()
    };
    let forward_flops = 4.0 * s.pairs() * s.dim as f64;
    let flops = if backward { 3.5 * forward_flops } else { forward_flops };
    let name = match imp {
        AttentionImpl::Fused(k) => format!("attention/{}", k.name()),
        AttentionImpl::Unfused => "attention/unfused".to_string(),
    };
    let name = with_precision(if backward { format!("{name}+backward") } else { name }, precision);
    let (q, k, v, qkv) = if backward {
        (q.requires_grad_(), k.requires_grad_(), v.requires_grad_(), qkv.requires_grad_())
    } else {
        (q, k, v, qkv)
    };
    let label = match layout {
        AttentionLayout::HeadsMajor => s.label(),
        _ => format!("{} {}", s.label(), layout.name()),
    };
    measure(gpu, &name, &label, Some(flops), None, cfg, || {
        let o = match imp {
            AttentionImpl::Fused(kernel) => {
                let opts = AttentionOptions { causal: s.causal, kernel: Some(kernel), max_groups: None };
                match layout {
                    AttentionLayout::HeadsMajor => attention::attention_with_options(&q, &k, &v, opts)?,
                    AttentionLayout::TokenMajor => attention::attention_token_major(&q, &k, &v, opts)?,
                    AttentionLayout::Packed => attention::attention_packed_with(&qkv, opts)?,
                }
            }
            AttentionImpl::Unfused => attention::attention_unfused(&q, &k, &v, s.causal)?,
        };
        if backward {
            o.backward_with(&g)?;
            for t in [&q, &k, &v, &qkv] {
                t.zero_grad();
            }
        }
        Ok(())
    })
}

/// Times layer norm over [rows, width] (forward, or forward + backward). GB/s count one read of
/// the input and one write of the output (plus the gradient's read and write for the backward).
pub fn layernorm_bench(
    gpu: &Gpu,
    rows: usize,
    width: usize,
    backward: bool,
    precision: Dtype,
    cfg: BenchConfig,
) -> Result<BenchResult> {
    // Activations in `precision`; the weight and bias stay f32 parameters, as in the model.
    let x = random_tensor(gpu, &[rows, width], 1, -2.0, 2.0)?.to_dtype(precision)?;
    let w = random_tensor(gpu, &[width], 2, 0.5, 1.5)?;
    let b = random_tensor(gpu, &[width], 3, -0.5, 0.5)?;
    let g = random_tensor(gpu, &[rows, width], 4, -1.0, 1.0)?.to_dtype(precision)?;
    let (x, w, b) =
        if backward { (x.requires_grad_(), w.requires_grad_(), b.requires_grad_()) } else { (x, w, b) };
    let elems = (rows * width * precision.size()) as f64;
    let bytes = if backward { 4.0 * elems } else { 2.0 * elems };
    let name = with_precision((if backward { "layernorm+backward" } else { "layernorm" }).into(), precision);
    measure(gpu, &name, &format!("{rows}x{width}"), None, Some(bytes), cfg, || {
        let y = x.layer_norm(&w, &b)?;
        if backward {
            y.backward_with(&g)?;
            for t in [&x, &w, &b] {
                t.zero_grad();
            }
        }
        Ok(())
    })
}

/// Times softmax over the last dimension of [rows, width] (scaled and causally masked as
/// attention scores when `causal`, with `queries` rows per mask block).
pub fn softmax_bench(
    gpu: &Gpu,
    rows: usize,
    width: usize,
    causal: bool,
    backward: bool,
    precision: Dtype,
    cfg: BenchConfig,
) -> Result<BenchResult> {
    let shape = if causal { vec![rows / width.max(1), width, width] } else { vec![rows, width] };
    let x = random_tensor(gpu, &shape, 1, -4.0, 4.0)?.to_dtype(precision)?;
    let g = random_tensor(gpu, &shape, 2, -1.0, 1.0)?.to_dtype(precision)?;
    let x = if backward { x.requires_grad_() } else { x };
    let opts = SoftmaxOptions { scale: if causal { 0.125 } else { 1.0 }, causal };
    let elems = (x.numel() * precision.size()) as f64;
    let bytes = if backward { 4.0 * elems } else { 2.0 * elems };
    let name = with_precision((if backward { "softmax+backward" } else { "softmax" }).into(), precision);
    let label = format!("{}x{}{}", x.numel() / width.max(1), width, if causal { " causal" } else { "" });
    measure(gpu, &name, &label, None, Some(bytes), cfg, || {
        let y = x.softmax_with(opts)?;
        if backward {
            y.backward_with(&g)?;
            x.zero_grad();
        }
        Ok(())
    })
}
