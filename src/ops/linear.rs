//! A linear layer, y = act(x W^T + b), as one GEMM with the bias and the activation applied in
//! its stores (shaders/matmul_params.wgsl's epilogue): one pass over the output where the
//! composition matmul, add, QuickGELU takes three. The backward multiplies by the activation's
//! derivative at the kept pre-activation, then runs the two GEMMs and the bias sum.
//! With `fusion::enabled()` off, the composition of single ops instead (the reference).

use super::elementwise::unary_backward_raw;
use super::matmul::{Problem, matmul_epilogue_raw, matmul_raw};
use super::reduce::sum_axis_raw;
use super::{MatmulKernel, MatmulOptions, Unary};
use crate::error::{Error, Result};
use crate::tensor::{Tensor, numel};

/// The activation after a linear layer.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Activation {
    #[default]
    None,
    /// x * sigmoid(1.702 x), CLIP's.
    QuickGelu,
}

impl Tensor {
    /// act(x W^T + b) for x [.., in], `weight` [out, in] (PyTorch's layout) and `bias` `[out]`.
    pub fn linear(&self, weight: &Tensor, bias: Option<&Tensor>, act: Activation) -> Result<Tensor> {
        let (inputs, _) = check(self, weight, bias)?;
        if super::fusion::enabled() && inputs > 0 {
            return self.linear_fused(weight, bias, act, MatmulKernel::for_gpu(self.gpu()));
        }
        let mut y = self.matmul_t(weight, MatmulOptions { trans_a: false, trans_b: true })?;
        if let Some(b) = bias {
            y = y.add(b)?;
        }
        match act {
            Activation::None => Ok(y),
            Activation::QuickGelu => y.quick_gelu(),
        }
    }

    /// The fused kernels of [`Tensor::linear`] on a chosen matmul family, whatever
    /// `fusion::enabled()` says (for tests and benchmarks).
    pub fn linear_fused(
        &self,
        weight: &Tensor,
        bias: Option<&Tensor>,
        act: Activation,
        kernel: MatmulKernel,
    ) -> Result<Tensor> {
        let (inputs, outputs) = check(self, weight, bias)?;
        if inputs == 0 {
            return Err(Error::invalid("linear", "the fused kernel needs at least one input feature"));
        }
        let rows = numel(&self.shape()[..self.rank() - 1]);
        let nt = MatmulOptions { trans_a: false, trans_b: true };
        let pr = Problem { m: rows, n: outputs, k: inputs, batch: 1, batch_a: 0, batch_b: 0, opts: nt };
        let gelu = act == Activation::QuickGelu;
        let (y, pre) = matmul_epilogue_raw(self, weight, pr, kernel, 1.0, bias, gelu)?;
        let mut out_shape = self.shape().to_vec();
        *out_shape.last_mut().expect("rank checked") = outputs;
        let y = y.reshape(&out_shape)?;
        // Keep only what some gradient will use.
        let x = weight.requires_grad().then(|| self.detach());
        let w = self.requires_grad().then(|| weight.detach());
        let mut inputs_on_tape = vec![self, weight];
        inputs_on_tape.extend(bias);
        Ok(y.record(
            "linear",
            &inputs_on_tape,
            Box::new(move |gy, needs| {
                let gz = match &pre {
                    Some(z) => unary_backward_raw(z, &gy.reshape(&[rows, outputs])?, Unary::QuickGelu)?,
                    None => gy.reshape(&[rows, outputs])?,
                };
                let dx = match (needs[0], &w) {
                    (true, Some(w)) => {
                        let pr = Problem {
                            m: rows,
                            n: inputs,
                            k: outputs,
                            batch: 1,
                            batch_a: 0,
                            batch_b: 0,
                            opts: MatmulOptions::default(),
                        };
                        let mut shape = out_shape.clone();
                        *shape.last_mut().expect("rank checked") = inputs;
                        Some(matmul_raw(&gz, w, pr, kernel, 1.0)?.reshape(&shape)?)
                    }
                    _ => None,
                };
                let dw = match (needs[1], &x) {
                    (true, Some(x)) => {
                        let tn = MatmulOptions { trans_a: true, trans_b: false };
                        let pr = Problem {
                            m: outputs,
                            n: inputs,
                            k: rows,
                            batch: 1,
                            batch_a: 0,
                            batch_b: 0,
                            opts: tn,
                        };
                        Some(
                            matmul_raw(&gz, &x.reshape(&[rows, inputs])?, pr, kernel, 1.0)?
                                .reshape(&[outputs, inputs])?,
                        )
                    }
                    _ => None,
                };
                let mut grads = vec![dx, dw];
                if needs.len() > 2 {
                    grads.push(if needs[2] {
                        Some(sum_axis_raw(&gz, 1, rows, outputs, 1.0)?.reshape(&[outputs])?)
                    } else {
                        None
                    });
                }
                Ok(grads)
            }),
        ))
    }
}

/// (in, out) features of a linear layer of `x` with `weight` and `bias`, or the shape error.
fn check(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Result<(usize, usize)> {
    let [outputs, inputs] = <[usize; 2]>::try_from(weight.shape()).map_err(|_| {
        Error::shape("linear", format!("the weight must be [out, in], got {:?}", weight.shape()))
    })?;
    if x.rank() == 0 || x.shape()[x.rank() - 1] != inputs {
        return Err(Error::shape("linear", format!("the input must be [.., {inputs}], got {:?}", x.shape())));
    }
    if let Some(b) = bias
        && b.shape() != [outputs]
    {
        return Err(Error::shape("linear", format!("the bias must be [{outputs}], got {:?}", b.shape())));
    }
    Ok((inputs, outputs))
}
