//! CLIP's model configuration, read from the shapes in a state dict the way CLIP's own
//! `build_model` reads it, so RN50, RN101 and small test models load without a config file.

use crate::io::StateDict;
use crate::{Error, Result};
use std::collections::{BTreeMap, BTreeSet};

/// What configuration inference reads: tensor names and shapes, and a name for errors.
pub trait ShapeSource {
    fn source(&self) -> &str;
    fn shape(&self, name: &str) -> Option<&[usize]>;
    fn names(&self) -> Box<dyn Iterator<Item = &str> + '_>;
    fn contains(&self, name: &str) -> bool {
        self.shape(name).is_some()
    }
}

impl ShapeSource for StateDict {
    fn source(&self) -> &str {
        StateDict::source(self)
    }
    fn shape(&self, name: &str) -> Option<&[usize]> {
        StateDict::shape(self, name)
    }
    fn names(&self) -> Box<dyn Iterator<Item = &str> + '_> {
        Box::new(StateDict::names(self))
    }
}

/// Tensor shapes without values (e.g. a configuration's [`ClipConfig::tensors`]).
#[derive(Clone, Debug, Default)]
pub struct Shapes {
    pub source: String,
    pub shapes: BTreeMap<String, Vec<usize>>,
}

impl Shapes {
    pub fn from_specs(source: &str, specs: &[TensorSpec]) -> Self {
        Shapes {
            source: source.into(),
            shapes: specs.iter().map(|s| (s.name.clone(), s.shape.clone())).collect(),
        }
    }
}

impl ShapeSource for Shapes {
    fn source(&self) -> &str {
        &self.source
    }
    fn shape(&self, name: &str) -> Option<&[usize]> {
        self.shapes.get(name).map(Vec::as_slice)
    }
    fn names(&self) -> Box<dyn Iterator<Item = &str> + '_> {
        Box::new(self.shapes.keys().map(String::as_str))
    }
}

const OP: &str = "clip config";

/// The ModifiedResNet vision tower.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct VisionConfig {
    /// Bottleneck blocks in `layer1` .. `layer4`.
    pub layers: [usize; 4],
    /// Channels of `layer1` (the stem has `width / 2`; `layer4` outputs `width * 32`).
    pub width: usize,
    /// Attention-pool heads: `width * 32 / 64`.
    pub heads: usize,
    /// Input size in pixels (square): 32 times the attention pool's grid side.
    pub image_resolution: usize,
    /// Output features of the attention pool's `c_proj`.
    pub output_dim: usize,
}

/// The text transformer.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TextConfig {
    pub context_length: usize,
    pub vocab_size: usize,
    pub width: usize,
    /// `width / 64`.
    pub heads: usize,
    pub layers: usize,
}

/// A CLIP model with a ModifiedResNet image encoder.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ClipConfig {
    /// The joint embedding size (`text_projection`'s columns).
    pub embed_dim: usize,
    pub vision: VisionConfig,
    pub text: TextConfig,
}

/// One tensor a CLIP state dict holds.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TensorSpec {
    pub name: String,
    pub shape: Vec<usize>,
    /// Buffers that checkpoints may leave out (`num_batches_tracked`, `logit_scale`).
    pub optional: bool,
}

fn shape_of<'a>(sd: &'a dyn ShapeSource, name: &str, what: &str) -> Result<&'a [usize]> {
    sd.shape(name).ok_or_else(|| {
        Error::invalid(OP, format!("{}: missing tensor '{name}', needed for {what}", sd.source()))
    })
}

fn dim(sd: &dyn ShapeSource, name: &str, shape: &[usize], rank: usize, axis: usize) -> Result<usize> {
    if shape.len() != rank {
        return Err(Error::shape(
            OP,
            format!("{}: tensor '{name}' has shape {shape:?}, expected {rank} dimensions", sd.source()),
        ));
    }
    Ok(shape[axis])
}

/// The distinct block indices `prefix<i>.` in the state dict's keys; they must be 0..n.
fn count_blocks(sd: &dyn ShapeSource, prefix: &str) -> Result<usize> {
    let mut seen = BTreeSet::new();
    for name in sd.names() {
        if let Some(rest) = name.strip_prefix(prefix) {
            let idx = rest.split('.').next().unwrap_or("");
            match idx.parse::<usize>() {
                Ok(i) => {
                    seen.insert(i);
                }
                Err(_) => {
                    return Err(Error::invalid(OP, format!("{}: unexpected tensor '{name}'", sd.source())));
                }
            }
        }
    }
    let n = seen.len();
    if let Some(gap) = (0..n).find(|i| !seen.contains(i)) {
        return Err(Error::invalid(
            OP,
            format!("{}: block {prefix}{gap} is missing (found {seen:?})", sd.source()),
        ));
    }
    Ok(n)
}

impl VisionConfig {
    /// Reads the vision tower's configuration from `visual.*` shapes.
    pub fn from_state_dict(sd: &dyn ShapeSource) -> Result<Self> {
        if sd.contains("visual.proj") || sd.contains("visual.class_embedding") {
            return Err(Error::invalid(
                OP,
                format!(
                    "{}: a ViT vision tower; only CLIP's ModifiedResNet (RN50, RN101, ...) is supported",
                    sd.source()
                ),
            ));
        }
        let mut layers = [0; 4];
        for (b, l) in layers.iter_mut().enumerate() {
            *l = count_blocks(sd, &format!("visual.layer{}.", b + 1))?;
            if *l == 0 {
                return Err(Error::invalid(
                    OP,
                    format!(
                        "{}: no tensors 'visual.layer{}.*': not a CLIP ModifiedResNet state dict",
                        sd.source(),
                        b + 1
                    ),
                ));
            }
        }
        let name = "visual.layer1.0.conv1.weight";
        let width = dim(sd, name, shape_of(sd, name, "the vision width")?, 4, 0)?;
        let stem = "visual.conv1.weight";
        let stem_out = dim(sd, stem, shape_of(sd, stem, "the vision stem")?, 4, 0)?;
        if stem_out * 2 != width {
            return Err(Error::shape(
                OP,
                format!(
                    "{}: '{stem}' has {stem_out} output channels, expected half of the width {width}",
                    sd.source()
                ),
            ));
        }
        let name = "visual.attnpool.positional_embedding";
        let pos = shape_of(sd, name, "the image resolution")?;
        let tokens = dim(sd, name, pos, 2, 0)?;
        let grid = ((tokens.saturating_sub(1)) as f64).sqrt().round() as usize;
        if grid * grid + 1 != tokens || grid == 0 {
            return Err(Error::shape(
                OP,
                format!("{}: '{name}' has {tokens} rows, expected a square grid plus one", sd.source()),
            ));
        }
        if pos[1] != width * 32 {
            return Err(Error::shape(
                OP,
                format!(
                    "{}: '{name}' has {} columns, expected width * 32 = {}",
                    sd.source(),
                    pos[1],
                    width * 32
                ),
            ));
        }
        let name = "visual.attnpool.c_proj.weight";
        let output_dim = dim(sd, name, shape_of(sd, name, "the vision output size")?, 2, 0)?;
        Ok(VisionConfig { layers, width, heads: width * 32 / 64, image_resolution: grid * 32, output_dim })
    }

    /// Side of the attention pool's grid (`image_resolution / 32`).
    pub fn grid(&self) -> usize {
        self.image_resolution / 32
    }

    /// Channels the attention pool sees (`layer4`'s output).
    pub fn embed_dim(&self) -> usize {
        self.width * 32
    }

    /// Every tensor of the vision tower with its shape.
    pub fn tensors(&self) -> Vec<TensorSpec> {
        let mut out = Vec::new();
        let w = self.width;
        conv_bn(&mut out, "visual.conv1", "visual.bn1", [w / 2, 3, 3, 3]);
        conv_bn(&mut out, "visual.conv2", "visual.bn2", [w / 2, w / 2, 3, 3]);
        conv_bn(&mut out, "visual.conv3", "visual.bn3", [w, w / 2, 3, 3]);
        let mut inplanes = w;
        for (l, &blocks) in self.layers.iter().enumerate() {
            let planes = w << l;
            let stride = if l == 0 { 1 } else { 2 };
            for b in 0..blocks {
                let p = format!("visual.layer{}.{b}", l + 1);
                conv_bn(&mut out, &format!("{p}.conv1"), &format!("{p}.bn1"), [planes, inplanes, 1, 1]);
                conv_bn(&mut out, &format!("{p}.conv2"), &format!("{p}.bn2"), [planes, planes, 3, 3]);
                conv_bn(&mut out, &format!("{p}.conv3"), &format!("{p}.bn3"), [planes * 4, planes, 1, 1]);
                if b == 0 && (stride > 1 || inplanes != planes * 4) {
                    conv_bn(
                        &mut out,
                        &format!("{p}.downsample.0"),
                        &format!("{p}.downsample.1"),
                        [planes * 4, inplanes, 1, 1],
                    );
                }
                inplanes = planes * 4;
            }
        }
        let e = self.embed_dim();
        let g = self.grid();
        push(&mut out, "visual.attnpool.positional_embedding", &[g * g + 1, e]);
        for proj in ["q_proj", "k_proj", "v_proj"] {
            push(&mut out, &format!("visual.attnpool.{proj}.weight"), &[e, e]);
            push(&mut out, &format!("visual.attnpool.{proj}.bias"), &[e]);
        }
        push(&mut out, "visual.attnpool.c_proj.weight", &[self.output_dim, e]);
        push(&mut out, "visual.attnpool.c_proj.bias", &[self.output_dim]);
        out
    }
}

fn push(out: &mut Vec<TensorSpec>, name: &str, shape: &[usize]) {
    out.push(TensorSpec { name: name.to_string(), shape: shape.to_vec(), optional: false });
}

/// A bias-free convolution and its BatchNorm2d (affine parameters, running statistics).
fn conv_bn(out: &mut Vec<TensorSpec>, conv: &str, bn: &str, shape: [usize; 4]) {
    push(out, &format!("{conv}.weight"), &shape);
    for p in ["weight", "bias", "running_mean", "running_var"] {
        push(out, &format!("{bn}.{p}"), &[shape[0]]);
    }
    out.push(TensorSpec { name: format!("{bn}.num_batches_tracked"), shape: vec![], optional: true });
}

impl TextConfig {
    /// Reads the text tower's configuration from the token embedding, positional embedding,
    /// final LayerNorm and the `transformer.resblocks.*` keys.
    pub fn from_state_dict(sd: &dyn ShapeSource) -> Result<Self> {
        let name = "positional_embedding";
        let context_length = dim(sd, name, shape_of(sd, name, "the context length")?, 2, 0)?;
        let name = "token_embedding.weight";
        let vocab_size = dim(sd, name, shape_of(sd, name, "the vocabulary size")?, 2, 0)?;
        let name = "ln_final.weight";
        let width = dim(sd, name, shape_of(sd, name, "the text width")?, 1, 0)?;
        let heads = width / 64;
        if heads == 0 {
            return Err(Error::shape(
                OP,
                format!(
                    "{}: text width {width} is under 64, which gives CLIP no attention heads",
                    sd.source()
                ),
            ));
        }
        let layers = count_blocks(sd, "transformer.resblocks.")?;
        if layers == 0 {
            return Err(Error::invalid(OP, format!("{}: no tensors 'transformer.resblocks.*'", sd.source())));
        }
        Ok(TextConfig { context_length, vocab_size, width, heads, layers })
    }

    /// Every tensor of the text tower (without `text_projection`) with its shape.
    pub fn tensors(&self) -> Vec<TensorSpec> {
        let mut out = Vec::new();
        let w = self.width;
        push(&mut out, "token_embedding.weight", &[self.vocab_size, w]);
        push(&mut out, "positional_embedding", &[self.context_length, w]);
        for i in 0..self.layers {
            let p = format!("transformer.resblocks.{i}");
            push(&mut out, &format!("{p}.attn.in_proj_weight"), &[3 * w, w]);
            push(&mut out, &format!("{p}.attn.in_proj_bias"), &[3 * w]);
            push(&mut out, &format!("{p}.attn.out_proj.weight"), &[w, w]);
            push(&mut out, &format!("{p}.attn.out_proj.bias"), &[w]);
            push(&mut out, &format!("{p}.ln_1.weight"), &[w]);
            push(&mut out, &format!("{p}.ln_1.bias"), &[w]);
            push(&mut out, &format!("{p}.mlp.c_fc.weight"), &[4 * w, w]);
            push(&mut out, &format!("{p}.mlp.c_fc.bias"), &[4 * w]);
            push(&mut out, &format!("{p}.mlp.c_proj.weight"), &[w, 4 * w]);
            push(&mut out, &format!("{p}.mlp.c_proj.bias"), &[w]);
            push(&mut out, &format!("{p}.ln_2.weight"), &[w]);
            push(&mut out, &format!("{p}.ln_2.bias"), &[w]);
        }
        push(&mut out, "ln_final.weight", &[w]);
        push(&mut out, "ln_final.bias", &[w]);
        out
    }
}

impl ClipConfig {
    /// Reads the whole configuration, as CLIP's `build_model` does.
    pub fn from_state_dict(sd: &dyn ShapeSource) -> Result<Self> {
        let vision = VisionConfig::from_state_dict(sd)?;
        let text = TextConfig::from_state_dict(sd)?;
        let name = "text_projection";
        let proj = shape_of(sd, name, "the embedding size")?;
        let embed_dim = dim(sd, name, proj, 2, 1)?;
        if proj[0] != text.width {
            return Err(Error::shape(
                OP,
                format!(
                    "{}: '{name}' has shape {proj:?}, expected [{}, _] (the text width)",
                    sd.source(),
                    text.width
                ),
            ));
        }
        if vision.output_dim != embed_dim {
            return Err(Error::shape(
                OP,
                format!(
                    "{}: the vision tower outputs {} features but text_projection gives {embed_dim}",
                    sd.source(),
                    vision.output_dim
                ),
            ));
        }
        Ok(ClipConfig { embed_dim, vision, text })
    }

    /// The small model `decisionnce train` trains from random weights on the built-in synthetic
    /// videos: a ModifiedResNet of width 8 at 64 px and a two-layer text transformer of width 64
    /// over CLIP's full vocabulary. Head counts follow CLIP's rule (vision width * 32 / 64, text
    /// width / 64), so a checkpoint's configuration is recovered from its shapes.
    pub fn tiny() -> Self {
        ClipConfig {
            embed_dim: 64,
            vision: VisionConfig {
                layers: [1, 1, 1, 1],
                width: 8,
                heads: 4,
                image_resolution: 64,
                output_dim: 64,
            },
            text: TextConfig { context_length: 77, vocab_size: 49408, width: 64, heads: 1, layers: 2 },
        }
    }

    /// This architecture at another input side: `resolution` pixels, a multiple of 32 (the
    /// ResNet downsamples by 32 and its attention pool sees the resolution / 32 grid).
    pub fn with_resolution(mut self, resolution: usize) -> Result<Self> {
        const MAX: usize = 2048;
        if resolution < 32 || !resolution.is_multiple_of(32) || resolution > MAX {
            return Err(Error::invalid(
                "resolution",
                format!("--resolution must be a multiple of 32 from 32 to {MAX} pixels, got {resolution}"),
            ));
        }
        self.vision.image_resolution = resolution;
        Ok(self)
    }

    /// This architecture with a text transformer of `layers` residual blocks (1 to 48), the
    /// rest unchanged.
    pub fn with_text_layers(mut self, layers: usize) -> Result<Self> {
        const MAX: usize = 48;
        if !(1..=MAX).contains(&layers) {
            return Err(Error::invalid(
                "text layers",
                format!("--text-layers must be from 1 to {MAX}, got {layers}"),
            ));
        }
        self.text.layers = layers;
        Ok(self)
    }

    /// A built-in architecture by name: `tiny`, `rn50` or `rn101`.
    pub fn by_name(name: &str) -> Result<Self> {
        match name.trim().to_ascii_lowercase().as_str() {
            "tiny" => Ok(Self::tiny()),
            "rn50" => Ok(Self::rn50()),
            "rn101" => Ok(Self::rn101()),
            other => {
                Err(Error::invalid("model", format!("unknown model '{other}': expected tiny, rn50 or rn101")))
            }
        }
    }

    /// OpenAI's RN50.
    pub fn rn50() -> Self {
        Self::resnet([3, 4, 6, 3], 1024)
    }

    /// OpenAI's RN101.
    pub fn rn101() -> Self {
        Self::resnet([3, 4, 23, 3], 512)
    }

    fn resnet(layers: [usize; 4], embed_dim: usize) -> Self {
        ClipConfig {
            embed_dim,
            vision: VisionConfig {
                layers,
                width: 64,
                heads: 32,
                image_resolution: 224,
                output_dim: embed_dim,
            },
            text: TextConfig { context_length: 77, vocab_size: 49408, width: 512, heads: 8, layers: 12 },
        }
    }

    /// Every tensor of the model, CLIP's key names, with its shape.
    pub fn tensors(&self) -> Vec<TensorSpec> {
        let mut out = self.vision.tensors();
        out.extend(self.text.tensors());
        push(&mut out, "text_projection", &[self.text.width, self.embed_dim]);
        out.push(TensorSpec { name: "logit_scale".into(), shape: vec![], optional: true });
        out
    }

    /// Checks that the state dict holds every tensor of this model with the right shape; the error
    /// names the missing and mis-shaped ones.
    pub fn check(&self, sd: &dyn ShapeSource) -> Result<()> {
        let mut missing = Vec::new();
        let mut wrong = Vec::new();
        for spec in self.tensors() {
            match sd.shape(&spec.name) {
                None if spec.optional => {}
                None => missing.push(format!("'{}' {:?}", spec.name, spec.shape)),
                Some(s) if s != spec.shape.as_slice() => {
                    wrong.push(format!("'{}' is {s:?}, expected {:?}", spec.name, spec.shape))
                }
                Some(_) => {}
            }
        }
        if missing.is_empty() && wrong.is_empty() {
            return Ok(());
        }
        let list = |v: &[String]| {
            let more = if v.len() > 6 { format!(" and {} more", v.len() - 6) } else { String::new() };
            format!("{}{more}", v.iter().take(6).cloned().collect::<Vec<_>>().join(", "))
        };
        let mut parts = Vec::new();
        if !missing.is_empty() {
            parts.push(format!("missing tensors {}", list(&missing)));
        }
        if !wrong.is_empty() {
            parts.push(format!("mis-shaped tensors {}", list(&wrong)));
        }
        Err(Error::invalid(OP, format!("{}: {}", sd.source(), parts.join("; "))))
    }

    /// A name for well-known configurations (`RN50`, `RN101`), else `custom`.
    pub fn name(&self) -> &'static str {
        if *self == Self::rn50() {
            "RN50"
        } else if *self == Self::rn101() {
            "RN101"
        } else {
            "custom"
        }
    }
}
