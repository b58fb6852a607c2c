//! Adam and AdamW on the device (shaders/optim.wgsl). Every parameter, moment and gradient stays
//! on the GPU; a step records one dispatch per parameter tensor.
//!
//! Weight decay follows the official DecisionNCE run (timm's `create_optimizer('adam')`): L2 decay
//! added to the gradient, only for weights of rank >= 2 whose name does not end in `.bias`
//! (biases, norm parameters and scalars are not decayed). AdamW decays the weight instead.

use crate::error::{Error, Result};
use crate::gpu::grid_1d;
use crate::ops::{WG, row_threads, shader};
use crate::tensor::Tensor;

/// Hyper-parameters; the defaults are the official run's.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamConfig {
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    pub weight_decay: f32,
    /// AdamW's decoupled decay instead of L2 in the gradient.
    pub decoupled: bool,
    /// Clip the global gradient norm to this value.
    pub max_grad_norm: Option<f32>,
}

impl Default for AdamConfig {
    fn default() -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-6,
            weight_decay: 1e-3,
            decoupled: false,
            max_grad_norm: None,
        }
    }
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    n: u32,
    row: u32,
    decoupled: u32,
    _pad0: u32,
    lr: f32,
    beta1: f32,
    beta2: f32,
    eps: f32,
    weight_decay: f32,
    bias_correction1: f32,
    bias_correction2_sqrt: f32,
    max_norm: f32,
}

/// One trainable tensor and its moments.
pub struct ParamState {
    pub name: String,
    pub param: Tensor,
    pub exp_avg: Tensor,
    pub exp_avg_sq: Tensor,
    pub decay: bool,
    /// This parameter's learning rate over the step's (1 unless [`Adam::scale_lr`] set it).
    pub lr_scale: f32,
}

pub struct Adam {
    pub config: AdamConfig,
    pub params: Vec<ParamState>,
    /// Steps taken so far (the bias corrections use step + 1 for the next one).
    pub step: u64,
    unit_scale: Tensor,
}

/// Whether the official run decays this parameter.
pub fn decays(name: &str, shape: &[usize]) -> bool {
    shape.len() >= 2 && !name.ends_with(".bias")
}

impl Adam {
    /// Optimises `params` (name, tensor requiring grad).
    pub fn new(params: Vec<(String, Tensor)>, config: AdamConfig) -> Result<Self> {
        let Some((_, first)) = params.first() else {
            return Err(Error::invalid("adam", "no parameters to optimise"));
        };
        let gpu = first.gpu().clone();
        let mut states = Vec::with_capacity(params.len());
        for (name, param) in params {
            if !param.requires_grad() {
                return Err(Error::invalid("adam", format!("parameter '{name}' does not require grad")));
            }
            states.push(ParamState {
                decay: decays(&name, param.shape()),
                exp_avg: Tensor::zeros(&gpu, param.shape())?,
                exp_avg_sq: Tensor::zeros(&gpu, param.shape())?,
                lr_scale: 1.0,
                name,
                param,
            });
        }
        Ok(Self { config, params: states, step: 0, unit_scale: Tensor::ones(&gpu, &[1])? })
    }

    /// Gives the parameters whose name `which` accepts `factor` times the learning rate of each
    /// step (a learning rate of their own that follows the same schedule).
    pub fn scale_lr(&mut self, which: impl Fn(&str) -> bool, factor: f32) {
        for s in self.params.iter_mut().filter(|s| which(&s.name)) {
            s.lr_scale = factor;
        }
    }

    /// Forgets every parameter's gradient.
    pub fn zero_grad(&self) {
        for s in &self.params {
            s.param.zero_grad();
        }
    }

    /// The gradient-scale tensor for this step: 1, or the global-norm clipping coefficient.
    fn grad_scale(&self, max_norm: f32) -> Result<Tensor> {
        let gpu = self.unit_scale.gpu();
        let mut total: Option<Tensor> = None;
        for s in &self.params {
            if let Some(g) = s.param.grad() {
                let sq = g.square()?.sum_all()?;
                total = Some(match total {
                    Some(t) => t.add(&sq)?,
                    None => sq,
                });
            }
        }
        let Some(total) = total else { return Ok(self.unit_scale.clone()) };
        let scale = Tensor::empty(gpu, &[1])?;
        let p = Params { max_norm, ..self.params_for(1, 0.0, [1, 1, 1]) };
        let kernel = gpu.kernel(shader("optim"), "clip_scale")?;
        gpu.dispatch(&kernel, bytemuck::bytes_of(&p), &[total.bind(6), scale.bind(7)], [1, 1, 1])?;
        Ok(scale)
    }

    fn params_for(&self, n: usize, lr: f32, groups: [u32; 3]) -> Params {
        let c = &self.config;
        let t = (self.step + 1) as i32;
        Params {
            n: n as u32,
            row: row_threads(groups),
            decoupled: c.decoupled as u32,
            _pad0: 0,
            lr,
            beta1: c.beta1,
            beta2: c.beta2,
            eps: c.eps,
            weight_decay: c.weight_decay,
            bias_correction1: 1.0 - c.beta1.powi(t),
            bias_correction2_sqrt: (1.0 - c.beta2.powi(t)).sqrt(),
            max_norm: 0.0,
        }
    }

    /// One update at learning rate `lr` from the gradients accumulated by `backward()`.
    /// Parameters without a gradient are left untouched (their moments too).
    pub fn step(&mut self, lr: f32) -> Result<()> {
        let _no_grad = crate::autograd::no_grad();
        let scale = match self.config.max_grad_norm {
            Some(max) => self.grad_scale(max)?,
            None => self.unit_scale.clone(),
        };
        let gpu = self.unit_scale.gpu().clone();
        let kernel = gpu.kernel(shader("optim"), "adam_step")?;
        for s in &self.params {
            let Some(grad) = s.param.grad() else { continue };
            let groups = grid_1d(s.param.numel(), WG);
            let mut p = self.params_for(s.param.numel(), lr * s.lr_scale, groups);
            if !s.decay {
                p.weight_decay = 0.0;
            }
            gpu.dispatch(
                &kernel,
                bytemuck::bytes_of(&p),
                &[s.param.bind(1), grad.bind(2), s.exp_avg.bind(3), s.exp_avg_sq.bind(4), scale.bind(5)],
                groups,
            )?;
        }
        self.step += 1;
        Ok(())
    }
}
