//! Linear: y = x W^T + b with W stored [out, in] as PyTorch stores it.

use super::{Module, Weights, join, like, like_opt};
use crate::error::{Error, Result};
use crate::ops::Activation;
use crate::tensor::Tensor;

pub struct Linear {
    name: String,
    pub weight: Tensor,
    pub bias: Option<Tensor>,
}

impl Linear {
    /// Takes `name.weight` [out, in] (and `name.bias` `[out]` when `bias`).
    pub fn load(w: &mut dyn Weights, name: &str, inputs: usize, outputs: usize, bias: bool) -> Result<Self> {
        let weight = w.parameter(&join(name, "weight"), &[outputs, inputs])?;
        let bias = if bias { Some(w.parameter(&join(name, "bias"), &[outputs])?) } else { None };
        Ok(Self { name: name.to_string(), weight, bias })
    }

    /// A layer from tensors already on the device (weight [out, in], bias `[out]`).
    pub fn new(name: &str, weight: Tensor, bias: Option<Tensor>) -> Result<Self> {
        if weight.rank() != 2 {
            return Err(Error::shape(
                "linear",
                format!("{name}.weight must be [out, in], got {:?}", weight.shape()),
            ));
        }
        if let Some(b) = &bias
            && b.shape() != [weight.shape()[0]]
        {
            return Err(Error::shape(
                "linear",
                format!("{name}.bias must be [{}], got {:?}", weight.shape()[0], b.shape()),
            ));
        }
        Ok(Self { name: name.to_string(), weight, bias })
    }

    pub fn in_features(&self) -> usize {
        self.weight.shape()[1]
    }
    pub fn out_features(&self) -> usize {
        self.weight.shape()[0]
    }

    /// x [.., in] -> [.., out].
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_act(x, Activation::None)
    }

    /// act(x W^T + b), the activation in the GEMM's stores ([`Tensor::linear`]).
    pub fn forward_act(&self, x: &Tensor, act: Activation) -> Result<Tensor> {
        if x.rank() == 0 || x.shape()[x.rank() - 1] != self.in_features() {
            return Err(Error::shape(
                "linear",
                format!("{} takes [.., {}], got {:?}", self.name, self.in_features(), x.shape()),
            ));
        }
        let (w, b) = (like(&self.weight, x)?, like_opt(self.bias.as_ref(), x)?);
        x.linear(&w, b.as_ref(), act)
    }
}

impl Module for Linear {
    fn parameters(&self) -> Vec<(String, Tensor)> {
        let mut out = vec![(join(&self.name, "weight"), self.weight.clone())];
        if let Some(b) = &self.bias {
            out.push((join(&self.name, "bias"), b.clone()));
        }
        out
    }
}
