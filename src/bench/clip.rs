//! Benchmarks of CLIP's encoders with random weights: the ModifiedResNet image tower (images/s)
//! and the text transformer (sequences/s), forward, or forward and backward.

use super::{BenchConfig, BenchResult, measure, random_tensor};
use crate::autograd::no_grad;
use crate::clip::{ClipConfig, ModifiedResNet, TextConfig, VisionConfig};
use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::nn::RandomWeights;

/// The model shapes `decisionnce bench clip` knows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ClipShape {
    /// The test fixture's shape: width 4, layers (2, 1, 1, 1), 64 px; text width 64, 2 layers.
    Tiny,
    /// OpenAI's RN50.
    Rn50,
}

impl ClipShape {
    pub fn parse(s: &str) -> Result<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "tiny" => Ok(Self::Tiny),
            "rn50" => Ok(Self::Rn50),
            other => {
                Err(Error::invalid("bench clip", format!("unknown model '{other}': expected tiny or rn50")))
            }
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Self::Tiny => "tiny",
            Self::Rn50 => "RN50",
        }
    }
    pub fn config(self) -> ClipConfig {
        match self {
            Self::Rn50 => ClipConfig::rn50(),
            Self::Tiny => ClipConfig {
                embed_dim: 32,
                vision: VisionConfig {
                    layers: [2, 1, 1, 1],
                    width: 4,
                    heads: 2,
                    image_resolution: 64,
                    output_dim: 32,
                },
                text: TextConfig { context_length: 77, vocab_size: 256, width: 64, heads: 1, layers: 2 },
            },
        }
    }
}

/// Multiply-adds of the vision tower's convolutions and projections for one image (BatchNorm,
/// ReLU and pooling are not counted).
pub fn vision_macs(v: &VisionConfig) -> f64 {
    let r = v.image_resolution;
    let (w, half) = (v.width, v.width / 2);
    let s = (r / 2) as f64;
    let mut macs = s * s * 9.0 * (3 * half + half * half + half * w) as f64;
    let mut hw = (r / 4) as f64;
    let mut inplanes = w;
    for (l, &blocks) in v.layers.iter().enumerate() {
        let planes = w << l;
        for b in 0..blocks {
            let stride = if l > 0 && b == 0 { 2.0 } else { 1.0 };
            macs += hw * hw * (inplanes * planes + 9 * planes * planes) as f64;
            let out = hw / stride;
            macs += out * out * (planes * planes * 4) as f64;
            if b == 0 {
                macs += out * out * (inplanes * planes * 4) as f64;
            }
            hw = out;
            inplanes = planes * 4;
        }
    }
    let e = v.embed_dim() as f64;
    let l = (v.grid() * v.grid() + 1) as f64;
    macs + 2.0 * l * e * e + e * e + 2.0 * l * e + e * v.output_dim as f64
}

/// Times the image tower on `batch` random images: the forward in eval mode, or with
/// `backward` a train-mode forward (batch statistics, as DecisionNCE trains) and the backward of
/// a weighted sum of the features to every parameter.
pub fn vision(
    gpu: &Gpu,
    shape: ClipShape,
    batch: usize,
    backward: bool,
    cfg: BenchConfig,
) -> Result<BenchResult> {
    let config = shape.config().vision;
    let mut model = ModifiedResNet::load(&mut RandomWeights::new(gpu, 1), "visual", &config)?;
    let r = config.image_resolution;
    let pixels = random_tensor(gpu, &[batch, 3, r, r], 2)?;
    let macs = vision_macs(&config) * batch as f64;
    let label = format!("{} B={batch} {r}x{r}", shape.name());
    let result = if backward {
        model.set_train(true);
        let params = crate::nn::Module::parameters(&model);
        let weights = random_tensor(gpu, &[batch, config.output_dim], 3)?;
        measure(gpu, "clip/vision fwd+bwd", &label, Some(6.0 * macs), None, cfg, || {
            for (_, p) in &params {
                p.zero_grad();
            }
            model.forward(&pixels)?.mul(&weights)?.sum_all()?.backward()
        })?
    } else {
        measure(gpu, "clip/vision fwd", &label, Some(2.0 * macs), None, cfg, || {
            let _ng = no_grad();
            model.forward(&pixels).map(drop)
        })?
    };
    Ok(result.with_items(batch, "images"))
}

/// Times the text tower (to come with the transformer layers).
pub fn text(
    _gpu: &Gpu,
    _shape: ClipShape,
    _batch: usize,
    _backward: bool,
    _cfg: BenchConfig,
) -> Result<BenchResult> {
    Err(Error::invalid("bench clip", "the text tower is not built yet"))
}
