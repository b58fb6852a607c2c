//! Multi-head self-attention as PyTorch's `nn.MultiheadAttention` stores it (CLIP's text
//! blocks): q, k and v projections stacked in `in_proj_weight` [3E, E] / `in_proj_bias` [3E],
//! then `out_proj`.

use super::{Linear, Module, Weights, join, like};
use crate::error::{Error, Result};
use crate::ops::Activation;
use crate::ops::attention::{attention, attention_packed};
use crate::tensor::Tensor;

pub struct MultiheadAttention {
    name: String,
    pub in_proj_weight: Tensor,
    pub in_proj_bias: Tensor,
    pub out_proj: Linear,
    heads: usize,
}

impl MultiheadAttention {
    /// Takes `name.in_proj_weight` [3 width, width], `name.in_proj_bias` [3 width] and
    /// `name.out_proj.{weight,bias}`.
    pub fn load(w: &mut dyn Weights, name: &str, width: usize, heads: usize) -> Result<Self> {
        if heads == 0 || !width.is_multiple_of(heads) {
            return Err(Error::invalid(
                "multi-head attention",
                format!("{name}: width {width} does not split into {heads} heads"),
            ));
        }
        let in_proj_weight = w.parameter(&join(name, "in_proj_weight"), &[3 * width, width])?;
        let in_proj_bias = w.parameter(&join(name, "in_proj_bias"), &[3 * width])?;
        let out_proj = Linear::load(w, &join(name, "out_proj"), width, width, true)?;
        Ok(Self { name: name.to_string(), in_proj_weight, in_proj_bias, out_proj, heads })
    }

    pub fn width(&self) -> usize {
        self.out_proj.out_features()
    }

    /// [N, L, E] -> [N, heads, L, E / heads].
    fn split_heads(&self, x: Tensor, n: usize, l: usize) -> Result<Tensor> {
        let d = self.width() / self.heads;
        let x = x.reshape(&[n, l, self.heads, d])?;
        // With one head the permute moves nothing.
        if self.heads == 1 { x.reshape(&[n, 1, l, d]) } else { x.permute(&[0, 2, 1, 3]) }
    }

    /// Self-attention of x [N, L, E] (each query sees keys up to itself when `causal`): the
    /// packed path where fusion is on, else the sliced one (the reference).
    pub fn forward(&self, x: &Tensor, causal: bool) -> Result<Tensor> {
        self.check(x)?;
        if crate::ops::fusion::enabled() {
            self.forward_packed(x, causal)
        } else {
            self.forward_sliced(x, causal)
        }
    }

    fn check(&self, x: &Tensor) -> Result<[usize; 3]> {
        let e = self.width();
        match *x.shape() {
            [n, l, width] if width == e => Ok([n, l, width]),
            _ => Err(Error::shape(
                "multi-head attention",
                format!("{}: input must be [N, L, {e}], got {:?}", self.name, x.shape()),
            )),
        }
    }

    /// One GEMM for the three projections, whose [N, L, 3, heads, d] output the attention reads
    /// in place and whose [N, L, heads, d] result feeds `out_proj` as it is: no slices of the
    /// stacked weight and no permutes either way (for tests and benchmarks; [`Self::forward`]
    /// picks).
    pub fn forward_packed(&self, x: &Tensor, causal: bool) -> Result<Tensor> {
        let [n, l, e] = self.check(x)?;
        let d = e / self.heads;
        let (w, b) = (like(&self.in_proj_weight, x)?, like(&self.in_proj_bias, x)?);
        let y = x.linear(&w, Some(&b), Activation::None)?;
        let o = attention_packed(&y.reshape(&[n, l, 3, self.heads, d])?, causal)?;
        self.out_proj.forward(&o.reshape(&[n, l, e])?)
    }

    /// One projection per row block of the stacked weight: slicing the [3E, E] weight copies
    /// E^2 values, slicing a [N, L, 3E] projection would copy 3 N L E (for tests and benchmarks;
    /// [`Self::forward`] picks).
    pub fn forward_sliced(&self, x: &Tensor, causal: bool) -> Result<Tensor> {
        let [n, l, e] = self.check(x)?;
        let project = |i: usize| -> Result<Tensor> {
            let w = like(&self.in_proj_weight.narrow(0, i * e, e)?, x)?;
            let b = like(&self.in_proj_bias.narrow(0, i * e, e)?, x)?;
            let y = x.linear(&w, Some(&b), Activation::None)?;
            self.split_heads(y, n, l)
        };
        let (q, k, v) = (project(0)?, project(1)?, project(2)?);
        self.merge_heads(attention(&q, &k, &v, causal)?, n, l)
    }

    /// [N, heads, L, d] -> out_proj of [N, L, E].
    fn merge_heads(&self, o: Tensor, n: usize, l: usize) -> Result<Tensor> {
        let o = if self.heads == 1 { o } else { o.permute(&[0, 2, 1, 3])? };
        self.out_proj.forward(&o.reshape(&[n, l, self.width()])?)
    }
}

impl Module for MultiheadAttention {
    fn parameters(&self) -> Vec<(String, Tensor)> {
        let mut out = vec![
            (join(&self.name, "in_proj_weight"), self.in_proj_weight.clone()),
            (join(&self.name, "in_proj_bias"), self.in_proj_bias.clone()),
        ];
        out.extend(self.out_proj.parameters());
        out
    }
}

/// CLIP's MLP: `c_fc` (width -> 4 width), QuickGELU, `c_proj` (back to width).
pub struct Mlp {
    pub c_fc: Linear,
    pub c_proj: Linear,
}

impl Mlp {
    pub fn load(w: &mut dyn Weights, name: &str, width: usize, hidden: usize) -> Result<Self> {
        let c_fc = Linear::load(w, &join(name, "c_fc"), width, hidden, true)?;
        let c_proj = Linear::load(w, &join(name, "c_proj"), hidden, width, true)?;
        Ok(Self { c_fc, c_proj })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.c_proj.forward(&self.c_fc.forward_act(x, Activation::QuickGelu)?)
    }
}

impl Module for Mlp {
    fn parameters(&self) -> Vec<(String, Tensor)> {
        let mut out = self.c_fc.parameters();
        out.extend(self.c_proj.parameters());
        out
    }
}
