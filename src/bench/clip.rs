//! Benchmarks of CLIP's encoders with random weights: the ModifiedResNet image tower (images/s)
//! and the text transformer (sequences/s), forward, or forward and backward.

use super::profile::{ProfileConfig, StepProfile, profile_steps};
use super::{BenchConfig, BenchResult, measure, random_tensor};
use crate::autograd::no_grad;
use crate::clip::text_tower::TextTransformer;
use crate::clip::{ClipConfig, ModifiedResNet, TextConfig, VisionConfig};
use crate::dtype::Dtype;
use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::gpu::ProfileGrain;
use crate::nn::RandomWeights;

/// The model shapes `decisionnce bench clip` knows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ClipShape {
    /// The synthetic training run's model ([`ClipConfig::tiny`]).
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
            Self::Tiny => ClipConfig::tiny(),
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

/// One step of a tower benchmark as the measuring side sees it: its kernel name, shape label,
/// floating-point work, and the body that records the step's work.
type Measurer<'a, R> = &'a mut dyn FnMut(&str, &str, f64, &mut dyn FnMut() -> Result<()>) -> Result<R>;

/// What a tower benchmark runs: which model, how many inputs, whether the backward too, and
/// how activations are stored.
#[derive(Clone, Copy, Debug)]
pub struct TowerRun {
    pub shape: ClipShape,
    /// Images, or text sequences, per run.
    pub batch: usize,
    pub backward: bool,
    /// The activations' storage (f16: the weights read as f16 copies, as `train --precision`).
    pub precision: Dtype,
}

impl TowerRun {
    /// The forward alone, in f32.
    pub fn forward(shape: ClipShape, batch: usize) -> Self {
        Self { shape, batch, backward: false, precision: Dtype::F32 }
    }
}

/// Times the image tower on `batch` random images: the forward in eval mode, or with
/// `backward` a train-mode forward (batch statistics, as DecisionNCE trains) and the backward of
/// a weighted sum of the features to every parameter.
pub fn vision(gpu: &Gpu, run: TowerRun, cfg: BenchConfig) -> Result<BenchResult> {
    vision_with(gpu, run, &mut |kernel, label, flops, body| {
        Ok(measure(gpu, kernel, label, Some(flops), None, cfg, body)?.with_items(run.batch, "images"))
    })
}

/// The step of [`vision`], `cfg.warmup` times untimed and then `cfg.runs` times under a
/// per-family (or per-kernel) profile ([`super::profile`]).
pub fn vision_profile(
    gpu: &Gpu,
    run: TowerRun,
    cfg: BenchConfig,
    grain: ProfileGrain,
) -> Result<StepProfile> {
    vision_with(gpu, run, &mut profiler(gpu, cfg, grain))
}

/// A [`Measurer`] that profiles the step, each step ending with a sync.
fn profiler(
    gpu: &Gpu,
    cfg: BenchConfig,
    grain: ProfileGrain,
) -> impl FnMut(&str, &str, f64, &mut dyn FnMut() -> Result<()>) -> Result<StepProfile> + '_ {
    move |kernel, label, _flops, body| {
        let how = ProfileConfig { wall_clock: cfg.wall_clock, grain };
        profile_steps(gpu, kernel, label, cfg.warmup, cfg.runs, how, || {
            body()?;
            gpu.sync()
        })
    }
}

fn vision_with<R>(gpu: &Gpu, run: TowerRun, measurer: Measurer<'_, R>) -> Result<R> {
    let TowerRun { shape, batch, backward, precision } = run;
    let config = shape.config().vision;
    let mut model = ModifiedResNet::load(&mut RandomWeights::new(gpu, 1), "visual", &config)?;
    let r = config.image_resolution;
    // The tower follows its input's dtype (ClipModel::encode_image casts the pixels so).
    let pixels = random_tensor(gpu, &[batch, 3, r, r], 2)?.to_dtype(precision)?;
    let macs = vision_macs(&config) * batch as f64;
    let label = format!("{} B={batch} {r}x{r}", shape.name());
    if backward {
        model.set_train(true);
    }
    let params = crate::nn::Module::parameters(&model);
    time_tower(
        gpu,
        &super::with_precision("clip/vision".into(), precision),
        &label,
        macs,
        backward,
        &params,
        [batch, config.output_dim],
        3,
        measurer,
        || model.forward(&pixels),
    )
}

/// Measures `forward` (`features` = [batch, D] out, `macs` multiply-adds) with `measurer`: with
/// the tape off, or with `backward` the forward and the backward of a fixed random weighting of
/// the features to every one of `params`.
#[allow(clippy::too_many_arguments)]
fn time_tower<R>(
    gpu: &Gpu,
    kernel: &str,
    label: &str,
    macs: f64,
    backward: bool,
    params: &[(String, crate::tensor::Tensor)],
    features: [usize; 2],
    seed: u64,
    measurer: Measurer<'_, R>,
    forward: impl Fn() -> Result<crate::tensor::Tensor>,
) -> Result<R> {
    if !backward {
        return measurer(&format!("{kernel} fwd"), label, 2.0 * macs, &mut || {
            let _ng = no_grad();
            forward().map(drop)
        });
    }
    let weights = random_tensor(gpu, &features, seed)?;
    measurer(&format!("{kernel} fwd+bwd"), label, 6.0 * macs, &mut || {
        for (_, p) in params {
            p.zero_grad();
        }
        forward()?.mul(&weights)?.sum_all()?.backward()
    })
}

/// Multiply-adds of the text tower for one sequence of `len` tokens (projections, MLP, the
/// causal attention's half of the score and value products, and the final projection).
pub fn text_macs(t: &TextConfig, len: usize, embed_dim: usize) -> f64 {
    let (w, l) = (t.width as f64, len as f64);
    t.layers as f64 * (12.0 * l * w * w + l * (l + 1.0) * w) + w * embed_dim as f64
}

/// Times the text tower on `batch` sequences that fill the whole context (the worst case:
/// shorter texts compute only up to their end token).
pub fn text(gpu: &Gpu, run: TowerRun, cfg: BenchConfig) -> Result<BenchResult> {
    text_with(gpu, run, &mut |kernel, label, flops, body| {
        Ok(measure(gpu, kernel, label, Some(flops), None, cfg, body)?.with_items(run.batch, "sequences"))
    })
}

/// The step of [`text`] under a per-family (or per-kernel) profile, as [`vision_profile`].
pub fn text_profile(gpu: &Gpu, run: TowerRun, cfg: BenchConfig, grain: ProfileGrain) -> Result<StepProfile> {
    text_with(gpu, run, &mut profiler(gpu, cfg, grain))
}

fn text_with<R>(gpu: &Gpu, run: TowerRun, measurer: Measurer<'_, R>) -> Result<R> {
    let TowerRun { shape, batch, backward, precision } = run;
    let config = shape.config();
    let t = &config.text;
    let tower = TextTransformer::load(&mut RandomWeights::new(gpu, 4), t, config.embed_dim)?;
    let ctx = t.context_length;
    // Start token, random ids, end token last (the largest id, as CLIP's tokenizer makes it).
    let mut ids = Vec::with_capacity(batch * ctx);
    let mut seed = 5u64;
    for _ in 0..batch {
        ids.push((t.vocab_size - 2) as u32);
        for _ in 1..ctx - 1 {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ids.push(((seed >> 33) % (t.vocab_size as u64 - 2)) as u32);
        }
        ids.push((t.vocab_size - 1) as u32);
    }
    let macs = text_macs(t, ctx, config.embed_dim) * batch as f64;
    let label = format!("{} B={batch} L={ctx}", shape.name());
    let params = crate::nn::Module::parameters(&tower);
    time_tower(
        gpu,
        &super::with_precision("clip/text".into(), precision),
        &label,
        macs,
        backward,
        &params,
        [batch, config.embed_dim],
        6,
        measurer,
        || tower.forward_as(&ids, precision),
    )
}
