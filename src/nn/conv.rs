//! Conv2d and BatchNorm2d over NCHW tensors.

use super::{Module, Weights, join, like, like_opt};
use crate::error::{Error, Result};
use crate::ops::{BatchNormOptions, ChannelMoments, Conv2dOptions, NormParams};
use crate::tensor::Tensor;
use std::cell::Cell;
use std::sync::atomic::{AtomicI64, Ordering};

thread_local! {
    static RUNNING_STATS_FROZEN: Cell<bool> = const { Cell::new(false) };
}

/// While alive, BatchNorm layers in train mode on this thread still normalise with the batch
/// statistics but leave their running statistics (and batch counters) alone. For a forward pass
/// that repeats one already made, as gradient caching's second pass does: the running
/// statistics then see each batch once, as they would without the cache.
pub struct FrozenRunningStats {
    previous: bool,
}

impl Drop for FrozenRunningStats {
    fn drop(&mut self) {
        RUNNING_STATS_FROZEN.with(|f| f.set(self.previous));
    }
}

pub fn freeze_running_stats() -> FrozenRunningStats {
    FrozenRunningStats { previous: RUNNING_STATS_FROZEN.with(|f| f.replace(true)) }
}

fn running_stats_frozen() -> bool {
    RUNNING_STATS_FROZEN.with(|f| f.get())
}

/// A square-kernel convolution with weight [out, in, k, k] and an optional bias `[out]`.
pub struct Conv2d {
    name: String,
    pub weight: Tensor,
    pub bias: Option<Tensor>,
    pub opts: Conv2dOptions,
}

impl Conv2d {
    /// Takes `name.weight` [outputs, inputs, kernel, kernel] (and `name.bias`).
    #[allow(clippy::too_many_arguments)]
    pub fn load(
        w: &mut dyn Weights,
        name: &str,
        inputs: usize,
        outputs: usize,
        kernel: usize,
        opts: Conv2dOptions,
        bias: bool,
    ) -> Result<Self> {
        let weight = w.parameter(&join(name, "weight"), &[outputs, inputs, kernel, kernel])?;
        let bias = if bias { Some(w.parameter(&join(name, "bias"), &[outputs])?) } else { None };
        Ok(Self { name: name.to_string(), weight, bias, opts })
    }

    pub fn out_channels(&self) -> usize {
        self.weight.shape()[0]
    }

    /// x [N, in, H, W] -> [N, out, H', W'].
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (w, b) = (like(&self.weight, x)?, like_opt(self.bias.as_ref(), x)?);
        x.conv2d(&w, b.as_ref(), self.opts).map_err(|e| context(&self.name, e))
    }

    /// [`Conv2d::forward`] and, without a bias, the output's moments where the convolution's
    /// stores sum them ([`Tensor::conv2d_moments`]), for a train-mode norm that follows.
    pub fn forward_moments(&self, x: &Tensor) -> Result<(Tensor, Option<ChannelMoments>)> {
        if self.bias.is_some() {
            return Ok((self.forward(x)?, None));
        }
        x.conv2d_moments(&like(&self.weight, x)?, self.opts).map_err(|e| context(&self.name, e))
    }
}

impl Module for Conv2d {
    fn parameters(&self) -> Vec<(String, Tensor)> {
        let mut out = vec![(join(&self.name, "weight"), self.weight.clone())];
        if let Some(b) = &self.bias {
            out.push((join(&self.name, "bias"), b.clone()));
        }
        out
    }
}

/// Prefixes a shape error with the layer it happened in.
fn context(layer: &str, e: Error) -> Error {
    match e {
        Error::Shape { op, detail } => Error::Shape { op, detail: format!("{layer}: {detail}") },
        Error::Invalid { op, detail } => Error::Invalid { op, detail: format!("{layer}: {detail}") },
        other => other,
    }
}

/// Batch normalisation over channels with affine parameters and running statistics, PyTorch's
/// defaults (momentum 0.1, eps 1e-5). In train mode it normalises with the batch statistics and
/// updates the running ones on the device; in eval mode it uses the running ones.
pub struct BatchNorm2d {
    name: String,
    pub weight: Tensor,
    pub bias: Tensor,
    pub running_mean: Tensor,
    pub running_var: Tensor,
    /// Train-mode forwards seen, as PyTorch counts them (saved, never used: momentum is fixed).
    num_batches_tracked: AtomicI64,
    pub training: bool,
}

impl BatchNorm2d {
    /// Takes `name.{weight,bias,running_mean,running_var}` `[channels]` (and
    /// `name.num_batches_tracked` when the checkpoint has it). Starts in eval mode.
    pub fn load(w: &mut dyn Weights, name: &str, channels: usize) -> Result<Self> {
        let weight = w.parameter(&join(name, "weight"), &[channels])?;
        let bias = w.parameter(&join(name, "bias"), &[channels])?;
        let running_mean = w.buffer(&join(name, "running_mean"), &[channels])?;
        let running_var = w.buffer(&join(name, "running_var"), &[channels])?;
        let tracked = w.counter(&join(name, "num_batches_tracked"))?.unwrap_or(0);
        Ok(Self {
            name: name.to_string(),
            weight,
            bias,
            running_mean,
            running_var,
            num_batches_tracked: AtomicI64::new(tracked),
            training: false,
        })
    }

    pub fn options(&self) -> BatchNormOptions {
        if self.training { BatchNormOptions::default() } else { BatchNormOptions::eval() }
    }

    /// x [N, C, H, W] -> same shape.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_act(x, None, false)
    }

    /// relu(bn(conv(x)) + residual), each part optional. In eval mode with nothing to
    /// differentiate (features and rewards from a frozen model) the norm is folded into the
    /// convolution's weights and bias and the rest into its stores, so the activations are
    /// written once ([`Tensor::conv2d_epilogue`]); otherwise the convolution, then
    /// [`BatchNorm2d::forward_act`].
    pub fn forward_conv(
        &self,
        conv: &Conv2d,
        x: &Tensor,
        residual: Option<&Tensor>,
        relu: bool,
    ) -> Result<Tensor> {
        let wants_grad = crate::autograd::is_grad_enabled()
            && [x, &conv.weight, &self.weight, &self.bias]
                .into_iter()
                .chain(residual)
                .any(Tensor::requires_grad);
        if !self.training && conv.bias.is_none() && !wants_grad && crate::ops::fusion::enabled() {
            let (w, b) = crate::ops::batchnorm::fold_into_conv(
                &conv.weight,
                &self.weight,
                &self.bias,
                (&self.running_mean, &self.running_var),
                &self.options(),
            )
            .map_err(|e| context(&self.name, e))?;
            // Folded in f32, then stored as the activations are.
            let (w, b) = (like(&w, x)?, like(&b, x)?);
            return x
                .conv2d_epilogue(&w, Some(&b), conv.opts, residual, relu)
                .map_err(|e| context(&conv.name, e));
        }
        let (y, moments) = self.conv_for_norm(conv, x)?;
        self.forward_act_measured(&y, moments.as_ref(), residual, relu)
    }

    /// relu(bn(x) + residual), each part optional, in the norm's own passes
    /// ([`Tensor::batch_norm_act`]).
    pub fn forward_act(&self, x: &Tensor, residual: Option<&Tensor>, relu: bool) -> Result<Tensor> {
        self.forward_act_measured(x, None, residual, relu)
    }

    /// [`BatchNorm2d::forward_act`] of an input whose moments its convolution summed.
    fn forward_act_measured(
        &self,
        x: &Tensor,
        moments: Option<&ChannelMoments>,
        residual: Option<&Tensor>,
        relu: bool,
    ) -> Result<Tensor> {
        let norm = NormParams { moments, ..self.norm_params() };
        let y = x
            .batch_norm_params_act(norm, self.options(), residual, relu)
            .map_err(|e| context(&self.name, e))?;
        self.count_batch(&norm);
        Ok(y)
    }

    /// `conv`'s output for this norm, with its moments where the norm will use them (train
    /// mode: the statistics are the batch's).
    fn conv_for_norm(&self, conv: &Conv2d, x: &Tensor) -> Result<(Tensor, Option<ChannelMoments>)> {
        if self.training { conv.forward_moments(x) } else { Ok((conv.forward(x)?, None)) }
    }
}

impl BatchNorm2d {
    /// The parameters and running statistics of one forward: eval mode reads the running
    /// statistics; train mode updates them unless frozen.
    fn norm_params(&self) -> NormParams<'_> {
        let update = !self.training || !running_stats_frozen();
        NormParams {
            weight: &self.weight,
            bias: &self.bias,
            running: update.then_some((&self.running_mean, &self.running_var)),
            moments: None,
        }
    }

    /// A train-mode forward that updated the running statistics counts one batch, as PyTorch's
    /// `num_batches_tracked`.
    fn count_batch(&self, norm: &NormParams) {
        if self.training && norm.running.is_some() {
            self.num_batches_tracked.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// avg_pool2d(relu(self(x)), 2): a stem's last norm or a stride-2 block's middle one, in the
    /// norm's own passes in train mode ([`Tensor::batch_norm_relu_avg_pool2`]).
    pub fn forward_relu_pool2(&self, x: &Tensor) -> Result<Tensor> {
        self.relu_pool2_measured(x, None)
    }

    /// avg_pool2d(relu(self(conv(x))), 2), the norm given the convolution's moments of its
    /// output in train mode.
    pub fn forward_conv_relu_pool2(&self, conv: &Conv2d, x: &Tensor) -> Result<Tensor> {
        let (y, moments) = self.conv_for_norm(conv, x)?;
        self.relu_pool2_measured(&y, moments.as_ref())
    }

    fn relu_pool2_measured(&self, x: &Tensor, moments: Option<&ChannelMoments>) -> Result<Tensor> {
        let norm = NormParams { moments, ..self.norm_params() };
        let y = x.batch_norm_relu_avg_pool2(norm, self.options()).map_err(|e| context(&self.name, e))?;
        self.count_batch(&norm);
        Ok(y)
    }

    /// relu(self(x) + other(x2)): a residual block's last norm and its downsample branch's, the
    /// two in one pair of passes each way in train mode ([`Tensor::batch_norm_sum_relu`]). Both
    /// norms must be in the same mode.
    pub fn forward_sum_relu(&self, x: &Tensor, other: &BatchNorm2d, x2: &Tensor) -> Result<Tensor> {
        self.sum_relu_measured((x, None), other, (x2, None))
    }

    /// relu(self(conv(x)) + other(other_conv(x2))), each norm given its convolution's moments
    /// of its input in train mode ([`BatchNorm2d::forward_sum_relu`]).
    pub fn forward_conv_sum_relu(
        &self,
        conv: &Conv2d,
        x: &Tensor,
        other: &BatchNorm2d,
        other_conv: &Conv2d,
        x2: &Tensor,
    ) -> Result<Tensor> {
        let (y, moments) = self.conv_for_norm(conv, x)?;
        let (y2, moments2) = other.conv_for_norm(other_conv, x2)?;
        self.sum_relu_measured((&y, moments.as_ref()), other, (&y2, moments2.as_ref()))
    }

    fn sum_relu_measured(
        &self,
        (x, moments): (&Tensor, Option<&ChannelMoments>),
        other: &BatchNorm2d,
        (x2, moments2): (&Tensor, Option<&ChannelMoments>),
    ) -> Result<Tensor> {
        if self.training != other.training {
            return Err(Error::invalid(
                "batch_norm",
                format!("{} and {} must both be in train mode or both in eval mode", self.name, other.name),
            ));
        }
        let first = NormParams { moments, ..self.norm_params() };
        let second = NormParams { moments: moments2, ..other.norm_params() };
        let y = x
            .batch_norm_sum_relu(first, x2, second, self.options())
            .map_err(|e| context(&format!("{} + {}", self.name, other.name), e))?;
        self.count_batch(&first);
        other.count_batch(&second);
        Ok(y)
    }
}

impl Module for BatchNorm2d {
    fn parameters(&self) -> Vec<(String, Tensor)> {
        vec![(join(&self.name, "weight"), self.weight.clone()), (join(&self.name, "bias"), self.bias.clone())]
    }
    fn buffers(&self) -> Vec<(String, Tensor)> {
        vec![
            (join(&self.name, "running_mean"), self.running_mean.clone()),
            (join(&self.name, "running_var"), self.running_var.clone()),
        ]
    }
    fn counters(&self) -> Vec<(String, i64)> {
        vec![(join(&self.name, "num_batches_tracked"), self.num_batches_tracked.load(Ordering::Relaxed))]
    }
}
