//! Benchmark of whole training steps (`decisionnce bench train`, `cargo bench --bench train`):
//! the gradient-cached DecisionNCE step and the Adam update of `decisionnce train`, on random
//! weights and random pixels, so the data loader (benchmarked on its own) is not in the way.
//!
//! Steps are pipelined as `train` runs them: the host records step i while the device runs step
//! i-1. Each step is split into the host time spent recording its dispatches and the time then
//! spent waiting for the step before (the readback of its loss, the only sync). On a GPU a step
//! whose recording share is near one is bound by the host; on the software adapter the "device"
//! is the same CPU cores, so recording and running compete for them.

use super::median;
use super::profile::{ProfileConfig, StepProfile, profile_steps};
use crate::clip::config::ClipConfig;
use crate::clip::model::ClipModel;
use crate::clip::tokenizer::Tokenizer;
use crate::data::augment::CropBox;
use crate::data::loader::Batch;
use crate::data::synthetic::Task;
use crate::decisionnce::{Baseline, Loss, Objective, Variant};
use crate::dtype::Dtype;
use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::nn::RandomWeights;
use crate::train::run::{add_objective_tensors, train_step, trainable_parameters};
use crate::train::{Adam, AdamConfig, LossScale};
use rand::{Rng, SeedableRng};
use std::time::Instant;

/// What to run.
#[derive(Clone, Debug)]
pub struct TrainBenchConfig {
    /// A built-in architecture ([`ClipConfig::by_name`]): `tiny` (the synthetic run's), `rn50`.
    pub model: String,
    pub batch: usize,
    pub micro_batch: usize,
    pub frames: usize,
    pub variant: Variant,
    /// A baseline's objective instead of `variant`'s (`frames` must be its frames).
    pub baseline: Option<Baseline>,
    /// Untimed steps first (pipeline compilation, pool warm-up).
    pub warmup: usize,
    pub steps: usize,
    /// Loss scaling, as `train --loss-scale` (its non-finite check and device-side decision).
    pub loss_scale: LossScale,
    /// The encoders' activations, as `train --precision`.
    pub precision: Dtype,
}

impl TrainBenchConfig {
    fn shape(&self) -> String {
        let loss = self.baseline.map_or(self.variant.name(), |b| b.kind.name());
        let scaled =
            if self.loss_scale.is_on() { format!(" loss-scale {}", self.loss_scale) } else { String::new() };
        let precision =
            if self.precision == Dtype::F32 { String::new() } else { format!(" {}", self.precision) };
        format!(
            "{} b{} micro{} f{} {loss}{scaled}{precision}",
            self.model, self.batch, self.micro_batch, self.frames
        )
    }
}

/// Medians over the timed steps.
#[derive(Clone, Debug)]
pub struct TrainBench {
    pub config: TrainBenchConfig,
    pub adapter: String,
    pub step_ms: f64,
    pub record_ms: f64,
    pub wait_ms: f64,
    pub dispatches_per_step: f64,
    pub submits_per_step: f64,
}

impl TrainBench {
    pub fn steps_per_s(&self) -> f64 {
        1e3 / self.step_ms
    }
    pub fn frames_per_s(&self) -> f64 {
        (self.config.batch * self.config.frames) as f64 * self.steps_per_s()
    }
    pub fn record_share(&self) -> f64 {
        self.record_ms / self.step_ms
    }
    pub fn wait_share(&self) -> f64 {
        self.wait_ms / self.step_ms
    }
    fn shape(&self) -> String {
        self.config.shape()
    }

    /// One JSON object (the same keys as the kernel benches where they apply).
    pub fn to_json(&self) -> String {
        serde_json::json!({
            "kernel": "train_step",
            "shape": self.shape(),
            "median_ms": self.step_ms,
            "runs": self.config.steps,
            "adapter": self.adapter,
            "timing": "wall",
            "steps_per_s": self.steps_per_s(),
            "frames_per_s": self.frames_per_s(),
            "record_ms": self.record_ms,
            "wait_ms": self.wait_ms,
            "record_share": self.record_share(),
            "wait_share": self.wait_share(),
            "dispatches_per_step": self.dispatches_per_step,
            "submits_per_step": self.submits_per_step,
        })
        .to_string()
    }

    pub fn to_line(&self) -> String {
        format!(
            "{:<24} {:<28} median {:>10.1} ms  {:6.2} steps/s  {:8.1} frames/s  recording {:4.1}% / waiting {:4.1}%  \
             ({:.0} dispatches, {:.1} submits per step, {} steps, wall clock)",
            "train_step",
            self.shape(),
            self.step_ms,
            self.steps_per_s(),
            self.frames_per_s(),
            100.0 * self.record_share(),
            100.0 * self.wait_share(),
            self.dispatches_per_step,
            self.submits_per_step,
            self.config.steps
        )
    }
}

/// A batch of random pixels with instructions of the synthetic grammar (repeated when the batch
/// is larger than the grammar: the step's cost does not depend on it).
fn random_batch(batch: usize, frames: usize, res: usize, seed: u64) -> Batch {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let n = batch * frames * 3 * res * res;
    let tasks = Task::all();
    Batch {
        epoch: 0,
        index: 0,
        pixels: (0..n).map(|_| rng.random_range(-1.5f32..1.5)).collect(),
        shape: [batch, frames, 3, res, res],
        instructions: (0..batch).map(|i| i % tasks.len()).collect(),
        texts: (0..batch).map(|i| tasks[i % tasks.len()].instruction()).collect(),
        clips: (0..batch).collect(),
        frames: vec![(0..frames as u32).collect(); batch],
        crops: vec![CropBox::full(res as u32, res as u32); batch],
    }
}

/// The model, objective, optimiser and two random batches a benchmarked step runs on.
struct Setup {
    model: ClipModel,
    tokenizer: Tokenizer,
    objective: Loss,
    opt: Adam,
    batches: [Batch; 2],
}

impl Setup {
    fn new(gpu: &Gpu, cfg: &TrainBenchConfig) -> Result<Self> {
        if cfg.batch == 0 || cfg.micro_batch == 0 || cfg.steps == 0 {
            return Err(Error::invalid("bench train", "batch, micro-batch and steps must be at least 1"));
        }
        let config = ClipConfig::by_name(&cfg.model)?;
        let mut model = ClipModel::from_weights(&mut RandomWeights::new(gpu, 0), &config)?;
        model.set_train(true);
        model.set_precision(cfg.precision)?;
        let objective = match cfg.baseline {
            Some(b) if b.kind.frames() != cfg.frames => {
                return Err(Error::invalid(
                    "bench train",
                    format!("{} reads {} frames per clip", b.kind, b.kind.frames()),
                ));
            }
            Some(b) => {
                b.validate()?;
                Loss::Baseline(b)
            }
            None => {
                let o = Objective::new(cfg.variant).with_frames(cfg.frames);
                o.validate()?;
                Loss::Nce(o)
            }
        };
        add_objective_tensors(&mut model, &objective, 0)?;
        let tokenizer = Tokenizer::new()?;
        let mut opt = Adam::new(trainable_parameters(&model), AdamConfig::default())?;
        opt.set_loss_scale(cfg.loss_scale)?;
        let res = config.vision.image_resolution;
        let batches =
            [random_batch(cfg.batch, cfg.frames, res, 1), random_batch(cfg.batch, cfg.frames, res, 2)];
        Ok(Self { model, tokenizer, objective, opt, batches })
    }

    /// Records step `i` (on one of the two batches, alternately); returns the loss unread.
    fn step(&mut self, cfg: &TrainBenchConfig, i: usize) -> Result<crate::tensor::Tensor> {
        let batch = &self.batches[i % 2];
        train_step(&self.model, &self.tokenizer, self.objective, &mut self.opt, batch, cfg.micro_batch, 1e-5)
    }
}

/// Runs `cfg.warmup` untimed and `cfg.steps` timed training steps, pipelined as `train` runs
/// them: step i is recorded while the device runs step i-1, whose loss is read after that. A
/// step's time is the interval between two steps' completions; its recording and waiting are
/// the host's time recording it and then waiting for the step before.
pub fn train_steps(gpu: &Gpu, cfg: &TrainBenchConfig) -> Result<TrainBench> {
    let mut setup = Setup::new(gpu, cfg)?;
    let (mut step, mut record, mut wait, mut dispatches, mut submits) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut in_flight: Option<crate::tensor::PendingValues> = None;
    let mut last_done: Option<Instant> = None;
    for i in 0..=cfg.warmup + cfg.steps {
        let before = gpu.dispatch_stats();
        let t0 = Instant::now();
        // One more iteration than steps, which only waits for the last one.
        let loss = if i < cfg.warmup + cfg.steps { Some(setup.step(cfg, i)?) } else { None };
        let t1 = Instant::now();
        if let Some(previous) = in_flight.take() {
            previous.item()?;
        }
        let t2 = Instant::now();
        // Step i-1 is done at t2.
        if i > cfg.warmup
            && let Some(done) = last_done
        {
            step.push((t2 - done).as_secs_f64() * 1e3);
        }
        last_done = Some(t2);
        let Some(loss) = loss else { break };
        in_flight = Some(loss.read_later()?);
        let after = gpu.dispatch_stats();
        if i >= cfg.warmup {
            record.push((t1 - t0).as_secs_f64() * 1e3);
            wait.push((t2 - t1).as_secs_f64() * 1e3);
            dispatches.push((after.dispatches - before.dispatches) as f64);
            submits.push((after.submits - before.submits) as f64);
        }
    }
    Ok(TrainBench {
        config: cfg.clone(),
        adapter: gpu.adapter_description(),
        step_ms: median(step),
        record_ms: median(record),
        wait_ms: median(wait),
        dispatches_per_step: median(dispatches),
        submits_per_step: median(submits),
    })
}

/// The same steps as [`train_steps`] (`cfg.warmup` untimed first), `cfg.steps` of them under a
/// per-family (or per-kernel) profile ([`super::profile`]); `how.wall_clock` times them on the
/// host even where the adapter has timestamps.
pub fn profile_train_steps(gpu: &Gpu, cfg: &TrainBenchConfig, how: ProfileConfig) -> Result<StepProfile> {
    let mut setup = Setup::new(gpu, cfg)?;
    let mut i = 0;
    profile_steps(gpu, "train_step", &cfg.shape(), cfg.warmup, cfg.steps, how, || {
        let loss = setup.step(cfg, i)?;
        i += 1;
        loss.item().map(drop)
    })
}
