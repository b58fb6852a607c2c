//! LayerNorm over the last dimension (CLIP's eps 1e-5).

use super::{Module, Weights, join};
use crate::error::Result;
use crate::tensor::Tensor;

pub struct LayerNorm {
    name: String,
    pub weight: Tensor,
    pub bias: Tensor,
}

impl LayerNorm {
    /// Takes `name.weight` and `name.bias` `[width]`.
    pub fn load(w: &mut dyn Weights, name: &str, width: usize) -> Result<Self> {
        let weight = w.parameter(&join(name, "weight"), &[width])?;
        let bias = w.parameter(&join(name, "bias"), &[width])?;
        Ok(Self { name: name.to_string(), weight, bias })
    }

    /// x [.., width] -> same shape.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        x.layer_norm(&self.weight, &self.bias)
    }

    /// (x + delta, this norm of it) in one pass ([`Tensor::add_layer_norm`]).
    pub fn add_forward(&self, x: &Tensor, delta: &Tensor) -> Result<(Tensor, Tensor)> {
        x.add_layer_norm(delta, &self.weight, &self.bias)
    }
}

impl Module for LayerNorm {
    fn parameters(&self) -> Vec<(String, Tensor)> {
        vec![(join(&self.name, "weight"), self.weight.clone()), (join(&self.name, "bias"), self.bias.clone())]
    }
}
