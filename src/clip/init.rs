//! CLIP's own initialisation of a model trained from scratch (`initialize_parameters` in OpenAI's
//! model.py, on top of PyTorch's layer defaults), for `decisionnce train --model tiny|rn50`.
//!
//! What matters for training from random weights: every bottleneck block's last BatchNorm starts
//! with weight 0, so each residual block starts as the identity; the transformer's output
//! projections are scaled down by sqrt(2 * layers), so the residual stream does not grow with
//! depth; embeddings start small.

use super::config::ClipConfig;
use crate::error::Result;
use crate::gpu::Gpu;
use crate::nn::Weights;
use crate::tensor::Tensor;
use rand::{Rng, SeedableRng, rngs::StdRng};

/// The value CLIP's `logit_scale` starts from: ln(1 / 0.07), a temperature of 0.07.
pub fn initial_logit_scale() -> f32 {
    (1.0f32 / 0.07).ln()
}

/// Seeded CLIP initialisation by tensor name (CLIP's key names), uploaded to `gpu`.
pub struct ClipInit {
    gpu: Gpu,
    rules: InitRules,
}

/// The values each tensor starts with (host side).
pub struct InitRules {
    rng: StdRng,
    text_width: usize,
    text_layers: usize,
    /// Input features of the attention pool's output projection (the vision embedding width).
    pool_width: usize,
}

/// How one tensor starts.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Init {
    Normal(f32),
    /// Uniform in [-a, a].
    Uniform(f32),
    Constant(f32),
}

impl ClipInit {
    pub fn new(gpu: &Gpu, seed: u64, config: &ClipConfig) -> Self {
        Self { gpu: gpu.clone(), rules: InitRules::new(seed, config) }
    }
}

impl InitRules {
    pub fn new(seed: u64, config: &ClipConfig) -> Self {
        Self {
            rng: StdRng::seed_from_u64(seed),
            text_width: config.text.width,
            text_layers: config.text.layers,
            pool_width: config.vision.embed_dim(),
        }
    }

    fn rule(&self, name: &str, shape: &[usize]) -> Init {
        let leaf = name.rsplit('.').next().unwrap_or(name);
        let (w, layers) = (self.text_width as f32, self.text_layers.max(1) as f32);
        let proj_std = w.powf(-0.5) * (2.0 * layers).powf(-0.5);
        let in_block = name.starts_with("visual.layer");
        // CLIP's explicit choices first.
        match name {
            "token_embedding.weight" => return Init::Normal(0.02),
            "positional_embedding" => return Init::Normal(0.01),
            "text_projection" => return Init::Normal(w.powf(-0.5)),
            "logit_scale" => return Init::Constant(initial_logit_scale()),
            "visual.attnpool.positional_embedding" => {
                return Init::Normal((shape.get(1).copied().unwrap_or(1) as f32).powf(-0.5));
            }
            _ => {}
        }
        if name.starts_with("visual.attnpool.") && leaf == "weight" {
            return Init::Normal((self.pool_width as f32).powf(-0.5));
        }
        if in_block && name.ends_with(".bn3.weight") {
            return Init::Constant(0.0);
        }
        if name.starts_with("transformer.resblocks.") {
            if leaf == "in_proj_weight" {
                return Init::Normal(w.powf(-0.5));
            }
            if name.ends_with("attn.out_proj.weight") || name.ends_with("mlp.c_proj.weight") {
                return Init::Normal(proj_std);
            }
            if name.ends_with("mlp.c_fc.weight") {
                return Init::Normal((2.0 * w).powf(-0.5));
            }
            if leaf == "in_proj_bias" || name.ends_with("attn.out_proj.bias") {
                return Init::Constant(0.0);
            }
        }
        // PyTorch's layer defaults for everything else.
        match (leaf, shape.len()) {
            ("running_var", _) => Init::Constant(1.0),
            ("running_mean", _) => Init::Constant(0.0),
            // BatchNorm and LayerNorm.
            ("weight", 1) => Init::Constant(1.0),
            // Conv2d and Linear weights: kaiming_uniform(a = sqrt(5)) is uniform(+-1/sqrt(fan_in)).
            ("weight", _) => Init::Uniform(fan_in(shape).powf(-0.5)),
            // Linear biases: uniform(+-1/sqrt(fan_in)) of their layer; norm biases 0. Only the
            // attention pool's projections and the MLPs' have Linear biases here.
            ("bias", _) if name.starts_with("visual.attnpool.") => {
                Init::Uniform((self.pool_width as f32).powf(-0.5))
            }
            ("bias", _) if name.contains(".mlp.c_fc.") => Init::Uniform(w.powf(-0.5)),
            ("bias", _) if name.contains(".mlp.c_proj.") => Init::Uniform((4.0 * w).powf(-0.5)),
            _ => Init::Constant(0.0),
        }
    }

    /// The values `name` of `shape` starts with.
    pub fn values(&mut self, name: &str, shape: &[usize]) -> Vec<f32> {
        let n: usize = shape.iter().product();
        match self.rule(name, shape) {
            Init::Constant(c) => vec![c; n],
            Init::Uniform(a) => (0..n).map(|_| self.rng.random_range(-a..=a)).collect(),
            Init::Normal(std) => (0..n).map(|_| std * standard_normal(&mut self.rng)).collect(),
        }
    }
}

fn fan_in(shape: &[usize]) -> f32 {
    shape[1..].iter().product::<usize>().max(1) as f32
}

/// One standard normal sample (Box-Muller).
fn standard_normal(rng: &mut StdRng) -> f32 {
    let u1: f64 = rng.random_range(f64::EPSILON..1.0);
    let u2: f64 = rng.random_range(0.0..1.0);
    ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
}

impl Weights for ClipInit {
    fn parameter(&mut self, name: &str, shape: &[usize]) -> Result<Tensor> {
        Ok(self.buffer(name, shape)?.requires_grad_())
    }
    fn buffer(&mut self, name: &str, shape: &[usize]) -> Result<Tensor> {
        let v = self.rules.values(name, shape);
        Tensor::from_slice(&self.gpu, &v, shape)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn std_of(v: &[f32]) -> f32 {
        let m = v.iter().sum::<f32>() / v.len() as f32;
        (v.iter().map(|x| (x - m).powi(2)).sum::<f32>() / v.len() as f32).sqrt()
    }

    #[test]
    fn follows_clips_initialize_parameters() {
        let mut w = InitRules::new(1, &ClipConfig::tiny());
        assert!(w.values("visual.layer2.0.bn3.weight", &[64]).iter().all(|&x| x == 0.0));
        assert!(
            w.values("visual.bn3.weight", &[8]).iter().all(|&x| x == 1.0),
            "the stem's bn3 is not zeroed"
        );
        assert!(w.values("visual.layer1.0.bn1.bias", &[8]).iter().all(|&x| x == 0.0));
        assert!(w.values("visual.layer1.0.bn1.running_var", &[8]).iter().all(|&x| x == 1.0));
        let tok = w.values("token_embedding.weight", &[4096, 64]);
        assert!((std_of(&tok) - 0.02).abs() < 0.001, "{}", std_of(&tok));
        // width 64, 2 layers: proj_std = 64^-0.5 * 4^-0.5 = 0.0625.
        let out = w.values("transformer.resblocks.1.attn.out_proj.weight", &[64, 64]);
        assert!((std_of(&out) - 0.0625).abs() < 0.004, "{}", std_of(&out));
        let fc = w.values("transformer.resblocks.0.mlp.c_fc.weight", &[256, 64]);
        assert!((std_of(&fc) - 128f32.powf(-0.5)).abs() < 0.004, "{}", std_of(&fc));
        // Conv weights: uniform(+-1/sqrt(fan_in)), fan_in 4 * 3 * 3 = 36.
        let conv = w.values("visual.conv2.weight", &[4, 4, 3, 3]);
        assert!(conv.iter().all(|x| x.abs() <= 1.0 / 6.0) && conv.iter().any(|x| x.abs() > 0.1));
        assert!(w.values("transformer.resblocks.0.attn.in_proj_bias", &[192]).iter().all(|&x| x == 0.0));
        assert_eq!(w.values("logit_scale", &[]), vec![(1.0f32 / 0.07).ln()]);
    }
}
