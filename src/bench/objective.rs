//! Benchmark of the DecisionNCE objective: forward and backward of the whole loss.

use super::{BenchConfig, BenchResult, measure, random_tensor};
use crate::decisionnce::{Objective, Variant};
use crate::error::Result;
use crate::gpu::Gpu;
use crate::tensor::Tensor;

fn random_parameter(gpu: &Gpu, shape: &[usize], seed: u64) -> Result<Tensor> {
    Ok(random_tensor(gpu, shape, seed)?.requires_grad_())
}

/// Times loss and gradients for visual [batch, frames, dim] and text [batch, dim]. The rate
/// counts the similarity matmuls only: 2 B^2 D forward and twice that backward.
pub fn infonce(
    gpu: &Gpu,
    batch: usize,
    dim: usize,
    frames: usize,
    variant: Variant,
    cfg: BenchConfig,
) -> Result<BenchResult> {
    let obj = Objective::new(variant).with_frames(frames);
    obj.check_shapes(&[batch, frames, dim], &[batch, dim])?;
    let visual = random_parameter(gpu, &[batch, frames, dim], 1)?;
    let text = random_parameter(gpu, &[batch, dim], 2)?;
    let flops = 6.0 * (batch * batch * dim) as f64;
    let shape = format!("B={batch} F={frames} D={dim}");
    measure(gpu, &format!("infonce/{variant} fwd+bwd"), &shape, Some(flops), None, cfg, || {
        visual.zero_grad();
        text.zero_grad();
        obj.forward(&visual, &text)?.loss.backward()
    })
}
