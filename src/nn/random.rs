//! Random weights for any layer, for benchmarks and tests that need a model of a given shape
//! without a checkpoint.

use super::Weights;
use crate::error::Result;
use crate::gpu::Gpu;
use crate::tensor::Tensor;
use rand::{Rng, SeedableRng, rngs::StdRng};

/// Seeded values by name and shape, in the ranges a trained network keeps its activations in:
/// matrices and kernels uniform with variance 1 / fan-in, norm weights near 1, biases and
/// running means near 0, running variances in [0.5, 1.5], embeddings small.
pub struct RandomWeights {
    gpu: Gpu,
    rng: StdRng,
}

impl RandomWeights {
    pub fn new(gpu: &Gpu, seed: u64) -> Self {
        Self { gpu: gpu.clone(), rng: StdRng::seed_from_u64(seed) }
    }

    /// The values `name` of `shape` gets.
    pub fn values(&mut self, name: &str, shape: &[usize]) -> Vec<f32> {
        let n: usize = shape.iter().product();
        let leaf = name.rsplit('.').next().unwrap_or(name);
        let (lo, hi) = if leaf == "running_var" {
            (0.5, 1.5)
        } else if leaf == "weight" && shape.len() == 1 {
            (0.8, 1.2)
        } else if shape.len() <= 1 || name.contains("embedding") {
            (-0.05, 0.05)
        } else {
            let fan_in: usize = shape[1..].iter().product();
            let a = (3.0 / fan_in as f32).sqrt();
            (-a, a)
        };
        (0..n).map(|_| self.rng.random_range(lo..hi)).collect()
    }
}

impl Weights for RandomWeights {
    fn parameter(&mut self, name: &str, shape: &[usize]) -> Result<Tensor> {
        Ok(self.buffer(name, shape)?.requires_grad_())
    }
    fn buffer(&mut self, name: &str, shape: &[usize]) -> Result<Tensor> {
        let v = self.values(name, shape);
        Tensor::from_slice(&self.gpu, &v, shape)
    }
}
