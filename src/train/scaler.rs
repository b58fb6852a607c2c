//! Loss scaling for mixed-precision training, as `torch.amp.GradScaler` does it, decided on the
//! device.
//!
//! The backward starts from the scale S instead of 1, so gradients too small for half precision
//! are not flushed to zero; [`Adam::step`](super::Adam::step) then checks every gradient for inf
//! and NaN, unscales them (g / S, before clipping and weight decay) and skips the whole update
//! (weights, moments and the step count of the bias corrections) when one is not finite. The
//! scale halves on such a step and doubles after `interval` good steps in a row.
//!
//! The scale and its counters live on the device and move there: the host records step N + 1
//! while the device runs step N, so it cannot know N's outcome when it seeds N + 1's backward
//! without waiting for it. On the device the step stays one batch of work with no round trip, and
//! the host learns what happened when it reads the step's loss (one small copy with it).

use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::tensor::{PendingValues, Tensor};
use std::fmt;

/// PyTorch's initial scale, 2^16.
pub const DEFAULT_INIT_SCALE: f32 = 65536.0;
/// PyTorch's good steps in a row before the scale grows.
pub const DEFAULT_GROWTH_INTERVAL: u32 = 2000;
/// The most good steps a growth interval may ask for (the counter is exact far beyond it).
pub const MAX_GROWTH_INTERVAL: u32 = 1 << 30;

/// GradScaler's dynamic rule.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DynamicScale {
    /// The scale of the first step.
    pub init: f32,
    /// Factor after `interval` good steps in a row (2).
    pub growth: f32,
    /// Factor after a step with a non-finite gradient (0.5).
    pub backoff: f32,
    /// Good steps in a row before the scale grows.
    pub interval: u32,
}

impl Default for DynamicScale {
    fn default() -> Self {
        Self { init: DEFAULT_INIT_SCALE, growth: 2.0, backoff: 0.5, interval: DEFAULT_GROWTH_INTERVAL }
    }
}

/// How a run scales its loss (`train --loss-scale`). f32 training needs none (the default);
/// f16 training (`train --precision f16`) defaults to [`LossScale::dynamic`].
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub enum LossScale {
    #[default]
    None,
    /// One scale for every step; a step with a non-finite gradient is still skipped.
    Fixed(f32),
    Dynamic(DynamicScale),
}

const FLAG: &str = "--loss-scale";

impl LossScale {
    /// GradScaler's defaults: 2^16, doubled after 2000 good steps, halved on an overflow.
    pub fn dynamic() -> Self {
        LossScale::Dynamic(DynamicScale::default())
    }

    /// `none`, `dynamic` or a number (a fixed scale; [`LossScale::validate`] checks its range).
    pub fn parse(s: &str) -> Result<Self> {
        let s = s.trim();
        if s.eq_ignore_ascii_case("none") {
            return Ok(LossScale::None);
        }
        if s.eq_ignore_ascii_case("dynamic") {
            return Ok(LossScale::dynamic());
        }
        s.parse::<f32>().map(LossScale::Fixed).map_err(|_| {
            Error::invalid("loss scale", format!("expected 'dynamic', 'none' or a number > 0, got '{s}'"))
        })
    }

    /// Whether the loss is scaled at all.
    pub fn is_on(&self) -> bool {
        *self != LossScale::None
    }

    /// A finite scale > 0; for the dynamic rule also growth >= 1, backoff in (0, 1] and an
    /// interval of at least one step.
    pub fn validate(&self) -> Result<()> {
        let bad = |detail: String| Err(Error::invalid("train", detail));
        match *self {
            LossScale::None => Ok(()),
            LossScale::Fixed(s) | LossScale::Dynamic(DynamicScale { init: s, .. })
                if !(s.is_finite() && s > 0.0) =>
            {
                bad(format!(
                    "the loss scale ({FLAG}) must be 'dynamic', 'none' or a finite number > 0, got {s}"
                ))
            }
            LossScale::Fixed(_) => Ok(()),
            LossScale::Dynamic(d) => {
                if !(d.growth.is_finite() && d.growth >= 1.0) {
                    return bad(format!(
                        "the loss scale's growth factor ({FLAG}) must be finite and >= 1, got {}",
                        d.growth
                    ));
                }
                if !(d.backoff > 0.0 && d.backoff <= 1.0) {
                    return bad(format!(
                        "the loss scale's backoff factor ({FLAG}) must be in (0, 1], got {}",
                        d.backoff
                    ));
                }
                if d.interval == 0 || d.interval > MAX_GROWTH_INTERVAL {
                    return bad(format!(
                        "the loss scale's growth interval ({FLAG}) must be between 1 and {MAX_GROWTH_INTERVAL} steps, got {}",
                        d.interval
                    ));
                }
                Ok(())
            }
        }
    }

    /// As checkpoints record it: `"none"`, the fixed scale, or the dynamic rule's description.
    pub fn setting(&self) -> serde_json::Value {
        match self {
            LossScale::Fixed(s) => serde_json::json!(s),
            other => serde_json::json!(other.to_string()),
        }
    }

    /// The state of a run's first step: its first scale, nothing counted yet; `None` without
    /// scaling.
    pub fn initial(&self) -> Option<ScalerState> {
        let (scale, ..) = self.rule()?;
        Some(ScalerState { scale, good_steps: 0, skipped_steps: 0 })
    }

    /// The scale of a run's first step, the factors it moves by and the growth interval (0:
    /// never grows); `None` without scaling.
    fn rule(&self) -> Option<(f32, f32, f32, u32)> {
        match *self {
            LossScale::None => None,
            LossScale::Fixed(s) => Some((s, 1.0, 1.0, 0)),
            LossScale::Dynamic(d) => Some((d.init, d.growth, d.backoff, d.interval)),
        }
    }
}

impl fmt::Display for LossScale {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            LossScale::None => f.write_str("none"),
            LossScale::Fixed(s) => write!(f, "{s}"),
            LossScale::Dynamic(d) if *d == DynamicScale::default() => f.write_str("dynamic"),
            LossScale::Dynamic(d) => write!(
                f,
                "dynamic (from {}, x{} after {} good steps, x{} on a non-finite gradient)",
                d.init, d.growth, d.interval, d.backoff
            ),
        }
    }
}

/// The scaler's counters as the host reads them (and checkpoints record them).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ScalerState {
    /// The scale the next step's backward starts from.
    pub scale: f32,
    /// Good steps in a row since the scale last changed.
    pub good_steps: u32,
    /// Steps skipped so far for a non-finite gradient.
    pub skipped_steps: u32,
}

/// Words of the device state (shaders/optim.wgsl's `Scaler`): scale, good_steps, skipped,
/// applied, then the current step's factor, bias corrections and skip bit.
const WORDS: usize = 8;

impl ScalerState {
    /// From the device state's words.
    fn decode(words: &[f32]) -> Result<Self> {
        if words.len() != WORDS {
            return Err(Error::shape(
                "loss scaler",
                format!("{} words of state, expected {WORDS}", words.len()),
            ));
        }
        Ok(Self { scale: words[0], good_steps: words[1].to_bits(), skipped_steps: words[2].to_bits() })
    }

    /// As a checkpoint's state records it.
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::json!({
            "scale": self.scale,
            "good_steps": self.good_steps,
            "skipped_steps": self.skipped_steps,
        })
    }

    /// From a checkpoint's record (as [`ScalerState::to_json`] writes it).
    pub fn from_json(v: &serde_json::Value) -> Result<Self> {
        let bad =
            || Error::invalid("resume", format!("the checkpoint's loss scaler state is malformed: {v}"));
        let count = |key: &str| v[key].as_u64().and_then(|n| u32::try_from(n).ok()).ok_or_else(bad);
        let scale = v["scale"].as_f64().ok_or_else(bad)? as f32;
        if !(scale.is_finite() && scale > 0.0) {
            return Err(bad());
        }
        Ok(Self { scale, good_steps: count("good_steps")?, skipped_steps: count("skipped_steps")? })
    }
}

/// A step's scaler state on its way to the host ([`LossScaler::read_later`]).
pub struct PendingScaler(PendingValues);

impl PendingScaler {
    pub fn wait(self) -> Result<ScalerState> {
        ScalerState::decode(&self.0.wait()?)
    }
}

/// The scaler's device buffers (kept by [`Adam`](super::Adam), which runs its kernels).
pub struct LossScaler {
    pub config: LossScale,
    /// shaders/optim.wgsl's `Scaler`.
    pub(crate) state: Tensor,
    /// One u32: raised when a gradient of the current step is not finite.
    pub(crate) flag: Tensor,
    /// (1 - beta1^t, sqrt(1 - beta2^t)) for t = 1 ..= `corrections`, grown as the run goes.
    pub(crate) table: Option<Tensor>,
    pub(crate) corrections: usize,
}

impl LossScaler {
    /// The device state of `config` at its first step, or `None` without scaling.
    pub(crate) fn new(gpu: &Gpu, config: LossScale) -> Result<Option<Self>> {
        config.validate()?;
        let Some(initial) = config.initial() else { return Ok(None) };
        let mut scaler = Self {
            config,
            state: Tensor::zeros(gpu, &[WORDS])?,
            flag: Tensor::zeros(gpu, &[1])?,
            table: None,
            corrections: 0,
        };
        scaler.restore(initial, 0)?;
        Ok(Some(scaler))
    }

    /// Sets the counters (a resumed run's), with `applied` updates taken so far.
    pub(crate) fn restore(&mut self, s: ScalerState, applied: u64) -> Result<()> {
        let applied = u32::try_from(applied)
            .map_err(|_| Error::invalid("loss scaler", format!("{applied} steps are more than it counts")))?;
        let words = [
            s.scale,
            f32::from_bits(s.good_steps),
            f32::from_bits(s.skipped_steps),
            f32::from_bits(applied),
            0.0,
            1.0,
            1.0,
            0.0,
        ];
        self.state = Tensor::from_slice(self.state.gpu(), &words, &[WORDS])?;
        Ok(())
    }

    /// The growth factor, backoff factor and growth interval the update kernel applies.
    pub(crate) fn factors(&self) -> (f32, f32, u32) {
        let (_, growth, backoff, interval) = self.config.rule().unwrap_or((1.0, 1.0, 1.0, 0));
        (growth, backoff, interval)
    }

    /// The seed of the next backward: the current scale as a `[1]` tensor of its own (the
    /// scaler's state moves on while the gradients computed from it are still in use).
    pub fn seed(&self) -> Result<Tensor> {
        let _off = crate::autograd::no_grad();
        self.state.narrow(0, 0, 1)
    }

    /// Submits the work recorded so far with a copy of the state; reading it waits for that.
    pub fn read_later(&self) -> Result<PendingScaler> {
        Ok(PendingScaler(self.state.read_later()?))
    }

    /// The state after the work recorded so far (waits for it).
    pub fn state(&self) -> Result<ScalerState> {
        self.read_later()?.wait()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_names_and_numbers_and_refuses_the_rest() {
        assert_eq!(LossScale::parse("none").unwrap(), LossScale::None);
        assert_eq!(LossScale::parse(" Dynamic ").unwrap(), LossScale::dynamic());
        assert_eq!(LossScale::parse("1024").unwrap(), LossScale::Fixed(1024.0));
        let err = LossScale::parse("fast").unwrap_err().to_string();
        assert!(err.contains("'dynamic', 'none' or a number") && err.contains("'fast'"), "{err}");
        for bad in [0.0, -2.0, f32::NAN, f32::INFINITY] {
            let err = LossScale::Fixed(bad).validate().unwrap_err().to_string();
            assert!(err.contains("--loss-scale"), "{bad}: {err}");
        }
        let d = DynamicScale::default();
        for bad in [
            DynamicScale { interval: 0, ..d },
            DynamicScale { growth: 0.5, ..d },
            DynamicScale { backoff: 0.0, ..d },
            DynamicScale { backoff: 1.5, ..d },
            DynamicScale { init: f32::INFINITY, ..d },
        ] {
            assert!(LossScale::Dynamic(bad).validate().is_err(), "{bad:?}");
        }
        LossScale::dynamic().validate().unwrap();
        LossScale::Fixed(3.0).validate().unwrap();
    }

    #[test]
    fn settings_read_back_as_written() {
        assert_eq!(LossScale::None.setting(), serde_json::json!("none"));
        assert_eq!(LossScale::dynamic().setting(), serde_json::json!("dynamic"));
        assert_eq!(LossScale::Fixed(128.0).setting(), serde_json::json!(128.0));
        let custom = LossScale::Dynamic(DynamicScale { interval: 5, ..DynamicScale::default() });
        assert!(custom.to_string().contains("after 5 good steps"), "{custom}");
        let s = ScalerState { scale: 0.5, good_steps: 3, skipped_steps: 7 };
        assert_eq!(ScalerState::from_json(&s.to_json()).unwrap(), s);
        assert!(ScalerState::from_json(&serde_json::json!({"scale": 0.0})).is_err());
    }
}
