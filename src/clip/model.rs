//! A whole CLIP model (ModifiedResNet image tower and text transformer) on the device, built
//! from a state dict with the configuration read off its shapes, and saved back to one.

use super::config::ClipConfig;
use super::text_tower::TextTransformer;
use super::vision::ModifiedResNet;
use crate::dtype::Dtype;
use crate::error::Result;
use crate::gpu::Gpu;
use crate::io::{DType, HostTensor, StateDict};
use crate::nn::{Module, Weights};
use crate::tensor::Tensor;
use std::path::Path;

/// Uploads tensors out of a host state dict as layers ask for them.
pub struct StateDictWeights<'a> {
    gpu: &'a Gpu,
    sd: &'a StateDict,
}

impl<'a> StateDictWeights<'a> {
    pub fn new(gpu: &'a Gpu, sd: &'a StateDict) -> Self {
        Self { gpu, sd }
    }
}

impl Weights for StateDictWeights<'_> {
    fn parameter(&mut self, name: &str, shape: &[usize]) -> Result<Tensor> {
        self.sd.require_shape(name, shape)?.upload_parameter(self.gpu)
    }
    fn buffer(&mut self, name: &str, shape: &[usize]) -> Result<Tensor> {
        self.sd.require_shape(name, shape)?.upload(self.gpu)
    }
    fn counter(&mut self, name: &str) -> Result<Option<i64>> {
        Ok(self.sd.get(name).and_then(|t| t.data.first()).map(|&v| v as i64))
    }
}

/// CLIP with a ModifiedResNet image encoder. Starts in eval mode (BatchNorm with running
/// statistics), as PyTorch models are after `model.eval()`.
pub struct ClipModel {
    config: ClipConfig,
    pub visual: ModifiedResNet,
    pub text: TextTransformer,
    /// CLIP's learned temperature (log scale), when the checkpoint has one.
    pub logit_scale: Option<Tensor>,
    /// Trainable tensors an objective keeps with the model under their own names (R3M's
    /// reward head, `lang_rew.*`): trained, saved and resumed with it, unused by the encoders.
    pub extra: Vec<(String, Tensor)>,
    /// How the encoders store their activations ([`ClipModel::set_precision`]).
    precision: Dtype,
}

/// The name prefixes of [`ClipModel::extra`] tensors, kept when a state dict is loaded.
pub const EXTRA_PREFIXES: [&str; 1] = ["lang_rew."];

impl ClipModel {
    /// Reads a checkpoint (safetensors or `.pth`, plain or nested as DecisionNCE releases are)
    /// and builds the model on `gpu`.
    pub fn load(gpu: &Gpu, path: impl AsRef<Path>) -> Result<Self> {
        Self::from_state_dict(gpu, &StateDict::load(path)?)
    }

    /// Builds the model from CLIP-named tensors; the configuration (layers, widths, heads,
    /// resolution, context length, vocabulary) comes from their shapes, so RN50, RN101 and small
    /// models need no config file. Every missing or mis-shaped tensor is named in the error.
    /// Tensors the model does not use are ignored.
    pub fn from_state_dict(gpu: &Gpu, sd: &StateDict) -> Result<Self> {
        let config = ClipConfig::from_state_dict(sd)?;
        config.check(sd)?;
        let logit_scale = match sd.get("logit_scale") {
            Some(t) if t.numel() == 1 => Some(Tensor::parameter(gpu, &t.data, &[])?),
            _ => None,
        };
        let mut model = Self::from_weights(&mut StateDictWeights::new(gpu, sd), &config)?;
        model.logit_scale = logit_scale;
        for name in sd.names().filter(|n| EXTRA_PREFIXES.iter().any(|p| n.starts_with(p))) {
            let t = sd.require(name)?;
            model.extra.push((name.to_string(), t.upload_parameter(gpu)?));
        }
        Ok(model)
    }

    /// Builds a model of `config` with tensors from `w` (e.g. [`RandomWeights`] for
    /// benchmarks).
    ///
    /// [`RandomWeights`]: crate::nn::RandomWeights
    pub fn from_weights(w: &mut dyn Weights, config: &ClipConfig) -> Result<Self> {
        let visual = ModifiedResNet::load(w, "visual", &config.vision)?;
        let text = TextTransformer::load(w, &config.text, config.embed_dim)?;
        Ok(Self {
            config: config.clone(),
            visual,
            text,
            logit_scale: None,
            extra: Vec::new(),
            precision: Dtype::F32,
        })
    }

    /// A model of `config` to train from scratch, initialised as CLIP initialises one
    /// ([`ClipInit`](crate::clip::ClipInit)).
    pub fn init(gpu: &Gpu, config: &ClipConfig, seed: u64) -> Result<Self> {
        Self::from_weights(&mut super::init::ClipInit::new(gpu, seed, config), config)
    }

    /// The device the model's tensors live on.
    pub fn gpu(&self) -> Gpu {
        let (_, first) = self.text.parameters().into_iter().next().expect("the text tower has parameters");
        first.gpu().clone()
    }

    pub fn config(&self) -> &ClipConfig {
        &self.config
    }

    /// BatchNorm in train mode (batch statistics; running statistics updated) or eval mode.
    pub fn set_train(&mut self, train: bool) {
        self.visual.set_train(train);
    }

    /// Mixed precision: with f16 the encoders store activations (and the copies of the weights
    /// their kernels read) as f16, accumulating in f32; the parameters, BatchNorm's statistics
    /// and the features handed out stay f32, so the optimizer, the loss and checkpoints are
    /// unchanged. An error when the adapter has no f16 kernels (SHADER_F16).
    pub fn set_precision(&mut self, precision: Dtype) -> Result<()> {
        if precision == Dtype::F16 {
            self.gpu().require_f16("--precision f16")?;
        }
        self.precision = precision;
        Ok(())
    }

    pub fn precision(&self) -> Dtype {
        self.precision
    }

    /// Image features [N, embed_dim] of preprocessed pixels [N, 3, R, R] (unnormalised, as
    /// CLIP's `encode_image`), in f32 whatever the [precision](Self::set_precision).
    pub fn encode_image(&self, pixels: &Tensor) -> Result<Tensor> {
        let features = self.visual.forward(&pixels.to_dtype(self.precision)?)?;
        features.to_dtype(Dtype::F32)
    }

    /// Text features [N, embed_dim] of N sequences of `context_length` token ids (unnormalised,
    /// as CLIP's `encode_text`), in f32 whatever the [precision](Self::set_precision).
    pub fn encode_text(&self, ids: &[u32]) -> Result<Tensor> {
        self.text.forward_as(ids, self.precision)?.to_dtype(Dtype::F32)
    }

    /// Every tensor copied to the host under CLIP's key names (parameters, running statistics,
    /// `num_batches_tracked` as I64), ready for [`StateDict::save_safetensors`].
    pub fn state_dict(&self) -> Result<StateDict> {
        let mut sd = StateDict::new("model");
        for (name, t) in self.parameters().into_iter().chain(self.buffers()) {
            sd.insert(name, HostTensor::new(t.shape(), t.to_vec()?)?);
        }
        for (name, count) in self.counters() {
            let mut t = HostTensor::new(&[], vec![count as f32])?;
            t.dtype = DType::I64;
            sd.insert(name, t);
        }
        Ok(sd)
    }
}

impl Module for ClipModel {
    /// Every trainable tensor by CLIP key name: the image tower, the text tower,
    /// `logit_scale` when present, then the [`ClipModel::extra`] tensors.
    fn parameters(&self) -> Vec<(String, Tensor)> {
        let mut out = self.visual.parameters();
        out.extend(self.text.parameters());
        if let Some(s) = &self.logit_scale {
            out.push(("logit_scale".to_string(), s.clone()));
        }
        out.extend(self.extra.iter().cloned());
        out
    }
    fn buffers(&self) -> Vec<(String, Tensor)> {
        self.visual.buffers()
    }
    fn counters(&self) -> Vec<(String, i64)> {
        self.visual.counters()
    }
}
