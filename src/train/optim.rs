//! Adam and AdamW on the device (shaders/optim.wgsl). Every parameter, moment and gradient stays
//! on the GPU; a step records one dispatch per group of tensors ([`super::optim_group`]), or per
//! tensor on the reference path.
//!
//! Weight decay follows the official DecisionNCE run (timm's `create_optimizer('adam')`): L2 decay
//! added to the gradient, only for weights of rank >= 2 whose name does not end in `.bias`
//! (biases, norm parameters and scalars are not decayed). AdamW decays the weight instead.
//!
//! With a loss scaler ([`Adam::set_loss_scale`]) the step also checks every gradient, unscales
//! them and skips the update on a non-finite one, all on the device (see [`super::scaler`]).

use super::optim_group::{self, Member, Pass, Shared};
use super::scaler::{LossScale, LossScaler};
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
    clip: u32,
    lr: f32,
    beta1: f32,
    beta2: f32,
    eps: f32,
    weight_decay: f32,
    bias_correction1: f32,
    bias_correction2_sqrt: f32,
    max_norm: f32,
    growth: f32,
    backoff: f32,
    growth_interval: u32,
    corrections: u32,
    /// find_non_finite: the lengths of the gradients checked (the last unused).
    checked: [u32; 8],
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
    /// Steps taken so far (the bias corrections use step + 1 for the next one). With a loss
    /// scaler, the steps recorded, skipped ones included: the device counts the updates applied.
    pub step: u64,
    unit_scale: Tensor,
    scaler: Option<LossScaler>,
    /// Whether a step updates groups of tensors per dispatch ([`super::optim_group`]).
    grouped: bool,
}

/// The first bias-correction table of a scaled run covers this many steps; it doubles as needed.
const FIRST_CORRECTIONS: usize = 1024;
/// Gradients one launch of shaders/optim.wgsl's `find_non_finite` checks.
const CHECKED_PER_LAUNCH: usize = 7;
/// Gradients of this many elements or more are checked a launch each.
const CHECKED_ALONE: usize = 1 << 14;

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
        Ok(Self {
            config,
            params: states,
            step: 0,
            unit_scale: Tensor::ones(&gpu, &[1])?,
            scaler: None,
            grouped: crate::ops::fusion::enabled(),
        })
    }

    /// Updates groups of tensors per dispatch (the default where fusion is on) or one tensor per
    /// dispatch, the reference (for tests and benchmarks).
    pub fn set_grouped(&mut self, on: bool) {
        self.grouped = on;
    }

    /// The group members of the tensors that have a gradient, at learning rate `lr`.
    fn members<'a>(&self, grads: &'a [(&'a ParamState, Tensor)], lr: f32) -> Vec<Member<'a>> {
        grads
            .iter()
            .map(|(s, grad)| Member {
                param: &s.param,
                grad,
                exp_avg: &s.exp_avg,
                exp_avg_sq: &s.exp_avg_sq,
                lr: lr * s.lr_scale,
                weight_decay: if s.decay { self.config.weight_decay } else { 0.0 },
            })
            .collect()
    }

    fn shared(&self) -> Shared {
        let c = &self.config;
        let (bias_correction1, bias_correction2_sqrt) = self.bias_corrections(self.step + 1);
        Shared {
            decoupled: c.decoupled,
            beta1: c.beta1,
            beta2: c.beta2,
            eps: c.eps,
            bias_correction1,
            bias_correction2_sqrt,
        }
    }

    /// `pass` over every member: tensors of [`optim_group::GROUPED_BELOW`] elements or more a
    /// dispatch each, the smaller ones [`optim_group::slots_for`] a dispatch.
    fn grouped_pass(&self, members: &[Member<'_>], pass: Pass<'_>) -> Result<()> {
        let gpu = self.unit_scale.gpu();
        let per = optim_group::slots_for(gpu);
        let (large, small): (Vec<&Member<'_>>, Vec<&Member<'_>>) =
            members.iter().partition(|m| m.param.numel() >= optim_group::GROUPED_BELOW);
        let alone = large.chunks(1);
        alone
            .chain(small.chunks(per))
            .try_for_each(|group| optim_group::dispatch(gpu, pass, self.shared(), group))
    }

    /// Scales the loss as `scale` says from the next step on (at its first scale, no step
    /// skipped); [`LossScale::None`] turns scaling off. The backward of each step must then start
    /// from [`Adam::loss_seed`].
    pub fn set_loss_scale(&mut self, scale: LossScale) -> Result<()> {
        self.scaler = LossScaler::new(self.unit_scale.gpu(), scale)?;
        Ok(())
    }

    /// The loss scaler, when the loss is scaled.
    pub fn loss_scaler(&self) -> Option<&LossScaler> {
        self.scaler.as_ref()
    }

    /// Restores a scaler's counters (a resumed run's), `applied` being the updates taken so far;
    /// nothing without a scaler.
    pub fn restore_loss_scaler(&mut self, state: super::scaler::ScalerState, applied: u64) -> Result<()> {
        match &mut self.scaler {
            Some(s) => s.restore(state, applied),
            None => Ok(()),
        }
    }

    /// The gradient the next backward starts from: the loss scale, or `None` (1) unscaled.
    pub fn loss_seed(&self) -> Result<Option<Tensor>> {
        self.scaler.as_ref().map(LossScaler::seed).transpose()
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

    /// The sum of the squares of every gradient, as one [1] tensor (`None`: no gradients).
    fn sum_squares(&self) -> Result<Option<Tensor>> {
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
        Ok(total)
    }

    /// The gradient-scale tensor for this step: 1, or the global-norm clipping coefficient.
    fn grad_scale(&self, max_norm: f32) -> Result<Tensor> {
        let gpu = self.unit_scale.gpu();
        let Some(total) = self.sum_squares()? else { return Ok(self.unit_scale.clone()) };
        let scale = Tensor::empty(gpu, &[1])?;
        let p = Params { max_norm, ..self.params_for(1, 0.0, [1, 1, 1]) };
        let kernel = gpu.kernel(shader("optim"), "clip_scale")?;
        gpu.dispatch(&kernel, bytemuck::bytes_of(&p), &[total.bind(6), scale.bind(7)], [1, 1, 1])?;
        Ok(scale)
    }

    /// Adam's bias corrections at step `t` (from 1): 1 - beta1^t and sqrt(1 - beta2^t).
    fn bias_corrections(&self, t: u64) -> (f32, f32) {
        let c = &self.config;
        let t = t.min(i32::MAX as u64) as i32;
        (1.0 - c.beta1.powi(t), (1.0 - c.beta2.powi(t)).sqrt())
    }

    fn params_for(&self, n: usize, lr: f32, groups: [u32; 3]) -> Params {
        let c = &self.config;
        let (bias_correction1, bias_correction2_sqrt) = self.bias_corrections(self.step + 1);
        Params {
            n: n as u32,
            row: row_threads(groups),
            decoupled: c.decoupled as u32,
            clip: 0,
            lr,
            beta1: c.beta1,
            beta2: c.beta2,
            eps: c.eps,
            weight_decay: c.weight_decay,
            bias_correction1,
            bias_correction2_sqrt,
            max_norm: 0.0,
            growth: 1.0,
            backoff: 1.0,
            growth_interval: 0,
            corrections: 0,
            checked: [0; 8],
        }
    }

    /// The parameters that have a gradient this step, with it.
    fn with_grads(&self) -> Vec<(&ParamState, Tensor)> {
        self.params.iter().filter_map(|s| Some((s, s.param.grad()?))).collect()
    }

    /// One update at learning rate `lr` from the gradients accumulated by `backward()`.
    /// Parameters without a gradient are left untouched (their moments too).
    ///
    /// With a loss scaler the gradients are the scaled loss's: they are checked, unscaled and
    /// applied, or the whole update is skipped, as the device decides (see [`super::scaler`]).
    pub fn step(&mut self, lr: f32) -> Result<()> {
        let _no_grad = crate::autograd::no_grad();
        if self.scaler.is_some() {
            return self.scaled_step(lr);
        }
        let scale = match self.config.max_grad_norm {
            Some(max) => self.grad_scale(max)?,
            None => self.unit_scale.clone(),
        };
        let grads = self.with_grads();
        if self.grouped {
            self.grouped_pass(&self.members(&grads, lr), Pass::Adam { grad_scale: &scale })?;
        } else {
            self.per_tensor_pass(&grads, lr, "adam_step", scale.bind(5))?;
        }
        self.step += 1;
        Ok(())
    }

    /// One dispatch of `entry` (shaders/optim.wgsl) per tensor, with `shared` (the gradient
    /// factor or the scaler's state) bound beside its weight, gradient and moments: the
    /// reference the grouped path is tested against.
    fn per_tensor_pass(
        &self,
        grads: &[(&ParamState, Tensor)],
        lr: f32,
        entry: &str,
        shared: crate::gpu::Binding<'_>,
    ) -> Result<()> {
        let gpu = self.unit_scale.gpu();
        let kernel = gpu.kernel(shader("optim"), entry)?;
        for (s, grad) in grads {
            let groups = grid_1d(s.param.numel(), WG);
            let mut p = self.params_for(s.param.numel(), lr * s.lr_scale, groups);
            if !s.decay {
                p.weight_decay = 0.0;
            }
            let b = [s.param.bind(1), grad.bind(2), s.exp_avg.bind(3), s.exp_avg_sq.bind(4), shared.clone()];
            gpu.dispatch(&kernel, bytemuck::bytes_of(&p), &b, groups)?;
        }
        Ok(())
    }

    /// [`Adam::step`] under loss scaling: every gradient checked for inf and NaN into the
    /// scaler's flag, then one thread turns the flag into this step's factor, bias corrections
    /// and skip bit (and moves the scale on), then every tensor's update reads those. Recorded
    /// in order in one batch: no value comes to the host.
    fn scaled_step(&mut self, lr: f32) -> Result<()> {
        let gpu = self.unit_scale.gpu().clone();
        // The device's t is at most the host's count of steps recorded, so a table that covers
        // that covers whatever the device reaches.
        let needed = (self.step + 1) as usize;
        let have = self.scaler.as_ref().map_or(0, |s| s.corrections);
        if needed > have {
            let entries = needed.max(2 * have).max(FIRST_CORRECTIONS);
            let table: Vec<f32> = (1..=entries as u64)
                .flat_map(|t| {
                    let (bc1, bc2) = self.bias_corrections(t);
                    [bc1, bc2]
                })
                .collect();
            let table = Tensor::from_slice(&gpu, &table, &[2 * entries])?;
            if let Some(s) = self.scaler.as_mut() {
                s.table = Some(table);
                s.corrections = entries;
            }
        }
        let Some(scaler) = self.scaler.as_ref() else { return Ok(()) };
        let Some(table) = scaler.table.as_ref() else { return Ok(()) };
        let grads = self.with_grads();
        // Large gradients a launch each, by a kernel that tests one length a thread (the
        // seven-way one tests seven, which costs as much as Adam's update of the token embedding
        // on lavapipe); the small ones seven a launch, of similar sizes.
        let mut by_size: Vec<&Tensor> = grads.iter().map(|(_, g)| g).collect();
        by_size.sort_by_key(|g| std::cmp::Reverse(g.numel()));
        let large = by_size.iter().take_while(|g| g.numel() >= CHECKED_ALONE).count();
        let launches = by_size[..large].chunks(1).chain(by_size[large..].chunks(CHECKED_PER_LAUNCH));
        let (one, seven) = (
            gpu.kernel(shader("optim"), "find_non_finite_one")?,
            gpu.kernel(shader("optim"), "find_non_finite")?,
        );
        for group in launches {
            let longest = group[0].numel();
            let groups = grid_1d(longest, WG);
            let mut p = self.params_for(longest, 0.0, groups);
            let mut bindings = vec![scaler.flag.bind(8)];
            let (check, slots) =
                if group[0].numel() >= CHECKED_ALONE { (&one, 1) } else { (&seven, CHECKED_PER_LAUNCH) };
            for k in 0..slots {
                // A launch with fewer binds one again for the slots left, with nothing to read.
                let (g, len) = match group.get(k) {
                    Some(g) => (g, g.numel()),
                    None => (&group[0], 0),
                };
                p.checked[k] = len as u32;
                bindings.push(g.bind(12 + k as u32));
            }
            gpu.dispatch(check, bytemuck::bytes_of(&p), &bindings, groups)?;
        }
        // The norm of the scaled gradients; the update kernel divides it by the scale.
        let sum_squares = match self.config.max_grad_norm {
            Some(_) => self.sum_squares()?,
            None => None,
        };
        let (growth, backoff, growth_interval) = scaler.factors();
        let p = Params {
            clip: sum_squares.is_some() as u32,
            max_norm: self.config.max_grad_norm.unwrap_or(0.0),
            growth,
            backoff,
            growth_interval,
            corrections: scaler.corrections as u32,
            ..self.params_for(1, 0.0, [1, 1, 1])
        };
        let update = gpu.kernel(shader("optim"), "scaler_update")?;
        let norm = sum_squares.as_ref().unwrap_or(&self.unit_scale);
        gpu.dispatch(
            &update,
            bytemuck::bytes_of(&p),
            &[norm.bind(6), scaler.flag.bind(8), scaler.state.bind(9), table.bind(10)],
            [1, 1, 1],
        )?;
        if self.grouped {
            self.grouped_pass(&self.members(&grads, lr), Pass::AdamScaled { scaler: &scaler.state })?;
        } else {
            self.per_tensor_pass(&grads, lr, "adam_step_scaled", scaler.state.bind(11))?;
        }
        self.step += 1;
        Ok(())
    }
}
