//! CLIP's image encoder, the ModifiedResNet: a 3-convolution stem with an average pool,
//! Bottleneck blocks that downsample with an average pool (anti-aliasing) instead of a strided
//! convolution, and an attention pool whose query is the mean of the final feature map.
//! Keys and layout follow CLIP (`visual.conv1.weight`, `visual.layer1.0.downsample.0.weight`,
//! `visual.attnpool.q_proj.weight`, ...).

use super::config::VisionConfig;
use crate::error::{Error, Result};
use crate::nn::{BatchNorm2d, Conv2d, Linear, Module, Weights, join};
use crate::ops::Conv2dOptions;
use crate::ops::attention::{AttentionOptions, attention_token_major};
use crate::tensor::Tensor;

/// Channel expansion of a Bottleneck's last convolution.
pub const EXPANSION: usize = 4;

/// conv -> BN, optionally followed by ReLU (fused into the norm, or in eval mode all into the
/// convolution).
fn conv_bn(conv: &Conv2d, bn: &BatchNorm2d, x: &Tensor, relu: bool) -> Result<Tensor> {
    bn.forward_conv(conv, x, None, relu)
}

/// conv -> BN -> ReLU -> AvgPool(stride); in train mode with stride 2, the norm, its ReLU and the
/// pool in the norm's passes.
fn conv_bn_relu_pool(conv: &Conv2d, bn: &BatchNorm2d, x: &Tensor, stride: usize) -> Result<Tensor> {
    match stride {
        1 => conv_bn(conv, bn, x, true),
        2 if bn.training => bn.forward_conv_relu_pool2(conv, x),
        _ => conv_bn(conv, bn, x, true)?.avg_pool2d(stride),
    }
}

/// A residual block: 1x1 -> 3x3 -> AvgPool(stride) -> 1x1 (x4 channels), plus the identity or
/// a downsample branch AvgPool(stride) -> 1x1 -> BN.
pub struct Bottleneck {
    conv1: Conv2d,
    bn1: BatchNorm2d,
    conv2: Conv2d,
    bn2: BatchNorm2d,
    conv3: Conv2d,
    bn3: BatchNorm2d,
    downsample: Option<(Conv2d, BatchNorm2d)>,
    stride: usize,
}

impl Bottleneck {
    pub fn load(
        w: &mut dyn Weights,
        name: &str,
        inplanes: usize,
        planes: usize,
        stride: usize,
    ) -> Result<Self> {
        let one = Conv2dOptions::new(1, 0);
        let out = planes * EXPANSION;
        let conv1 = Conv2d::load(w, &join(name, "conv1"), inplanes, planes, 1, one, false)?;
        let bn1 = BatchNorm2d::load(w, &join(name, "bn1"), planes)?;
        let conv2 =
            Conv2d::load(w, &join(name, "conv2"), planes, planes, 3, Conv2dOptions::new(1, 1), false)?;
        let bn2 = BatchNorm2d::load(w, &join(name, "bn2"), planes)?;
        let conv3 = Conv2d::load(w, &join(name, "conv3"), planes, out, 1, one, false)?;
        let bn3 = BatchNorm2d::load(w, &join(name, "bn3"), out)?;
        let downsample = if stride > 1 || inplanes != out {
            let conv = Conv2d::load(w, &join(name, "downsample.0"), inplanes, out, 1, one, false)?;
            let bn = BatchNorm2d::load(w, &join(name, "downsample.1"), out)?;
            Some((conv, bn))
        } else {
            None
        };
        Ok(Self { conv1, bn1, conv2, bn2, conv3, bn3, downsample, stride })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut out = conv_bn(&self.conv1, &self.bn1, x, true)?;
        out = conv_bn_relu_pool(&self.conv2, &self.bn2, &out, self.stride)?;
        let identity = match &self.downsample {
            Some((conv, bn)) => {
                let pooled = if self.stride > 1 { x.avg_pool2d(self.stride)? } else { x.clone() };
                // Train mode: the branch's norm runs inside bn3's passes, its output never stored.
                if self.bn3.training && bn.training {
                    return self.bn3.forward_conv_sum_relu(&self.conv3, &out, bn, conv, &pooled);
                }
                conv_bn(conv, bn, &pooled, false)?
            }
            None => x.clone(),
        };
        // relu(bn3(conv3(out)) + identity) in one conv or in bn3's passes.
        self.bn3.forward_conv(&self.conv3, &out, Some(&identity), true)
    }

    fn norms_mut(&mut self) -> Vec<&mut BatchNorm2d> {
        let mut v = vec![&mut self.bn1, &mut self.bn2, &mut self.bn3];
        if let Some((_, bn)) = &mut self.downsample {
            v.push(bn);
        }
        v
    }
    fn modules(&self) -> Vec<&dyn Module> {
        let mut v: Vec<&dyn Module> =
            vec![&self.conv1, &self.bn1, &self.conv2, &self.bn2, &self.conv3, &self.bn3];
        if let Some((conv, bn)) = &self.downsample {
            v.push(conv);
            v.push(bn);
        }
        v
    }
}

/// CLIP's attention pool: the feature map's positions as tokens after their mean, plus a
/// positional embedding; multi-head attention of the mean token over all tokens; `c_proj` of
/// the result. Only the mean token's query is computed, which is all CLIP returns.
pub struct AttentionPool2d {
    name: String,
    pub positional_embedding: Tensor,
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    c_proj: Linear,
    heads: usize,
}

impl AttentionPool2d {
    pub fn load(
        w: &mut dyn Weights,
        name: &str,
        grid: usize,
        embed: usize,
        heads: usize,
        output: usize,
    ) -> Result<Self> {
        if heads == 0 || !embed.is_multiple_of(heads) {
            return Err(Error::invalid(
                "attention pool",
                format!("{embed} channels do not split into {heads} heads"),
            ));
        }
        let positional_embedding =
            w.parameter(&join(name, "positional_embedding"), &[grid * grid + 1, embed])?;
        let k_proj = Linear::load(w, &join(name, "k_proj"), embed, embed, true)?;
        let q_proj = Linear::load(w, &join(name, "q_proj"), embed, embed, true)?;
        let v_proj = Linear::load(w, &join(name, "v_proj"), embed, embed, true)?;
        let c_proj = Linear::load(w, &join(name, "c_proj"), embed, output, true)?;
        Ok(Self { name: name.to_string(), positional_embedding, q_proj, k_proj, v_proj, c_proj, heads })
    }

    /// x [N, C, H, W] -> [N, output].
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let [n, c, h, w] = <[usize; 4]>::try_from(x.shape()).map_err(|_| {
            Error::shape("attention pool", format!("input must be [N, C, H, W], got {:?}", x.shape()))
        })?;
        let l = h * w + 1;
        let pos = self.positional_embedding.shape();
        if pos != [l, c] {
            return Err(Error::shape(
                "attention pool",
                format!(
                    "{}: a {h}x{w} feature map of {c} channels needs a positional embedding [{l}, {c}], the model has {pos:?}",
                    self.name
                ),
            ));
        }
        let seq = x.pool_tokens(&self.positional_embedding)?;
        let (heads, d) = (self.heads, c / self.heads);
        // Token-major, as the projections leave them: q the mean token only, [N, 1, heads, d];
        // k and v every token, [N, L, heads, d].
        let q = self.q_proj.forward(&seq.narrow(1, 0, 1)?)?.reshape(&[n, 1, heads, d])?;
        let k = self.k_proj.forward(&seq)?.reshape(&[n, l, heads, d])?;
        let v = self.v_proj.forward(&seq)?.reshape(&[n, l, heads, d])?;
        let out = attention_token_major(&q, &k, &v, AttentionOptions::default())?.reshape(&[n, c])?;
        self.c_proj.forward(&out)
    }
}

impl Module for AttentionPool2d {
    fn parameters(&self) -> Vec<(String, Tensor)> {
        let mut out = vec![(join(&self.name, "positional_embedding"), self.positional_embedding.clone())];
        for l in [&self.k_proj, &self.q_proj, &self.v_proj, &self.c_proj] {
            out.extend(l.parameters());
        }
        out
    }
}

/// The ModifiedResNet image encoder.
pub struct ModifiedResNet {
    config: VisionConfig,
    stem: Vec<(Conv2d, BatchNorm2d)>,
    layers: Vec<Vec<Bottleneck>>,
    pub attnpool: AttentionPool2d,
}

impl ModifiedResNet {
    /// Takes the tower's tensors under `prefix` (`visual` in CLIP's state dicts).
    pub fn load(w: &mut dyn Weights, prefix: &str, config: &VisionConfig) -> Result<Self> {
        let width = config.width;
        let half = width / 2;
        let mut stem = Vec::with_capacity(3);
        for (i, (cin, cout, stride)) in
            [(3, half, 2), (half, half, 1), (half, width, 1)].into_iter().enumerate()
        {
            let opts = Conv2dOptions::new(stride, 1);
            let conv = Conv2d::load(w, &join(prefix, &format!("conv{}", i + 1)), cin, cout, 3, opts, false)?;
            let bn = BatchNorm2d::load(w, &join(prefix, &format!("bn{}", i + 1)), cout)?;
            stem.push((conv, bn));
        }
        let mut inplanes = width;
        let mut layers = Vec::with_capacity(4);
        for (l, &blocks) in config.layers.iter().enumerate() {
            let planes = width << l;
            let mut layer = Vec::with_capacity(blocks);
            for b in 0..blocks {
                let stride = if l > 0 && b == 0 { 2 } else { 1 };
                let name = join(prefix, &format!("layer{}.{b}", l + 1));
                layer.push(Bottleneck::load(w, &name, inplanes, planes, stride)?);
                inplanes = planes * EXPANSION;
            }
            layers.push(layer);
        }
        let attnpool = AttentionPool2d::load(
            w,
            &join(prefix, "attnpool"),
            config.grid(),
            config.embed_dim(),
            config.heads,
            config.output_dim,
        )?;
        Ok(Self { config: config.clone(), stem, layers, attnpool })
    }

    pub fn config(&self) -> &VisionConfig {
        &self.config
    }

    /// Normalise with batch statistics (and update the running ones) or with the running ones.
    pub fn set_train(&mut self, train: bool) {
        for (_, bn) in &mut self.stem {
            bn.training = train;
        }
        for block in self.layers.iter_mut().flatten() {
            for bn in block.norms_mut() {
                bn.training = train;
            }
        }
    }

    /// The feature map before the attention pool: [N, 3, R, R] -> [N, width * 32, R / 32, R / 32].
    pub fn trunk(&self, pixels: &Tensor) -> Result<Tensor> {
        let r = self.config.image_resolution;
        if pixels.rank() != 4 || pixels.shape()[1] != 3 || pixels.shape()[2] != r || pixels.shape()[3] != r {
            return Err(Error::shape(
                "encode_image",
                format!("pixels must be [N, 3, {r}, {r}] for this model, got {:?}", pixels.shape()),
            ));
        }
        let mut x = pixels.clone();
        let last = self.stem.len().saturating_sub(1);
        for (i, (conv, bn)) in self.stem.iter().enumerate() {
            x = if i == last { conv_bn_relu_pool(conv, bn, &x, 2)? } else { conv_bn(conv, bn, &x, true)? };
        }
        for block in self.layers.iter().flatten() {
            x = block.forward(&x)?;
        }
        Ok(x)
    }

    /// Image features [N, output_dim] (unnormalised, as CLIP's `encode_image`).
    pub fn forward(&self, pixels: &Tensor) -> Result<Tensor> {
        self.attnpool.forward(&self.trunk(pixels)?)
    }

    fn modules(&self) -> Vec<&dyn Module> {
        let mut v: Vec<&dyn Module> = Vec::new();
        for (conv, bn) in &self.stem {
            v.push(conv);
            v.push(bn);
        }
        for block in self.layers.iter().flatten() {
            v.extend(block.modules());
        }
        v.push(&self.attnpool);
        v
    }
}

impl Module for ModifiedResNet {
    fn parameters(&self) -> Vec<(String, Tensor)> {
        self.modules().iter().flat_map(|m| m.parameters()).collect()
    }
    fn buffers(&self) -> Vec<(String, Tensor)> {
        self.modules().iter().flat_map(|m| m.buffers()).collect()
    }
    fn counters(&self) -> Vec<(String, i64)> {
        self.modules().iter().flat_map(|m| m.counters()).collect()
    }
}
