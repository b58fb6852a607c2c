//! The pretraining loop behind `decisionnce train`: data loader -> gradient-cached DecisionNCE
//! step -> Adam on the device -> metrics, checkpoints and exact resume.
//!
//! One step: the loader's next batch (B segments of distinct instructions, augmentation already
//! drawn), tokenised instructions, the full-batch loss and gradient by gradient caching over
//! micro-batches (`gradcache`), one Adam update at the schedule's learning rate. The loss is read
//! back once per step (for the log and the non-finite check); nothing else leaves the device.
//!
//! BatchNorm runs in train mode with statistics per micro-batch, as they are per GPU in the
//! official 4-GPU run. Gradient caching runs each micro-batch's forward twice (once without the
//! tape, once with it); the running statistics are updated in the first pass only.

use super::checkpoint::{self, HostTensor};
use super::gradcache::{self, Embeddings};
use super::{Adam, AdamConfig, CosineSchedule};
use crate::clip::model::ClipModel;
use crate::clip::tokenizer::Tokenizer;
use crate::data::augment::Augment;
use crate::data::loader::{Batch, Loader, LoaderConfig, LoaderPosition};
use crate::data::{Dataset, sampling::SamplingMode};
use crate::decisionnce::{Objective, Variant};
use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::nn::Module;
use crate::tensor::Tensor;
use std::io::Write;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

/// Everything a run is configured with (saved in its checkpoints).
#[derive(Clone, Debug)]
pub struct TrainConfig {
    pub variant: Variant,
    pub batch_size: usize,
    pub micro_batch: usize,
    pub steps: u64,
    pub lr: f32,
    pub min_lr: f32,
    pub warmup: u64,
    pub adam: AdamConfig,
    pub frames: usize,
    pub sampling: SamplingMode,
    pub logit_scale: f32,
    /// Crop and brightness jitter; its resolution is the model's input side.
    pub augment: Augment,
    pub out: PathBuf,
    pub save_every: u64,
    pub seed: u64,
    pub loader_threads: usize,
}

/// What the loop reports after each step.
#[derive(Clone, Copy, Debug)]
pub struct StepReport {
    pub step: u64,
    pub steps: u64,
    pub loss: f32,
    pub lr: f32,
    pub seconds: f64,
    pub steps_per_s: f64,
    pub frames_per_s: f64,
}

/// How a run ended.
#[derive(Clone, Debug)]
pub struct TrainSummary {
    pub steps_done: u64,
    pub last_loss: Option<f32>,
    pub checkpoint: Option<PathBuf>,
    pub interrupted: bool,
}

fn micro_batches(batch: usize, micro: usize) -> Vec<std::ops::Range<usize>> {
    let micro = micro.clamp(1, batch.max(1));
    (0..batch.div_ceil(micro)).map(|i| i * micro..((i + 1) * micro).min(batch)).collect()
}

/// Embeds segments `rows` of `batch`: frames through the image tower, instructions through the
/// text tower.
fn embed(
    model: &ClipModel,
    gpu: &Gpu,
    batch: &Batch,
    ids: &[u32],
    context: usize,
    rows: std::ops::Range<usize>,
) -> Result<Embeddings> {
    let [_, f, c, h, w] = batch.shape;
    let per_segment = f * c * h * w;
    let m = rows.len();
    let pixels = Tensor::from_slice(
        gpu,
        &batch.pixels[rows.start * per_segment..rows.end * per_segment],
        &[m * f, c, h, w],
    )?;
    let visual = model.encode_image(&pixels)?;
    let d = visual.shape()[1];
    let visual = visual.reshape(&[m, f, d])?;
    let text = model.encode_text(&ids[rows.start * context..rows.end * context])?;
    Ok(Embeddings { visual, text })
}

/// The full-batch loss and gradients for one batch (gradient cache over micro-batches).
pub fn batch_loss_and_grads(
    model: &ClipModel,
    tokenizer: &Tokenizer,
    objective: &Objective,
    batch: &Batch,
    micro_batch: usize,
) -> Result<Tensor> {
    let ids = tokenizer.encode_batch(&batch.texts, true)?;
    loss_and_grads_for_ids(model, objective, batch, &ids, tokenizer.context_length(), micro_batch)
}

/// [`batch_loss_and_grads`] with the instructions already tokenised: `ids` holds `context` ids
/// per segment of `batch` (its texts are not read).
pub fn loss_and_grads_for_ids(
    model: &ClipModel,
    objective: &Objective,
    batch: &Batch,
    ids: &[u32],
    context: usize,
    micro_batch: usize,
) -> Result<Tensor> {
    let b = batch.shape[0];
    if ids.len() != b * context {
        return Err(Error::shape(
            "train step",
            format!("{} token ids for {b} segments of {context} ids", ids.len()),
        ));
    }
    let gpu = model.gpu();
    let parts = micro_batches(b, micro_batch);
    gradcache::backward(
        parts.len(),
        |i| embed(model, &gpu, batch, ids, context, parts[i].clone()),
        |v, t| Ok(objective.forward(v, t)?.loss),
    )
}

/// The parameters training updates: all but CLIP's `logit_scale` (the loss uses a fixed scale,
/// as the official run does).
pub fn trainable_parameters(model: &ClipModel) -> Vec<(String, Tensor)> {
    model.parameters().into_iter().filter(|(n, _)| n != "logit_scale").collect()
}

/// Records one optimisation step: the full-batch loss and gradients, then the Adam update at
/// `lr`, with the gradients cleared for the next step. Nothing is read back, so the whole step is
/// one batch of device work; reading the returned loss waits for it.
pub fn train_step(
    model: &ClipModel,
    tokenizer: &Tokenizer,
    objective: &Objective,
    opt: &mut Adam,
    batch: &Batch,
    micro_batch: usize,
    lr: f32,
) -> Result<Tensor> {
    let loss = batch_loss_and_grads(model, tokenizer, objective, batch, micro_batch)?;
    opt.step(lr)?;
    opt.zero_grad();
    Ok(loss)
}

fn host(name: String, t: &Tensor) -> Result<(String, HostTensor)> {
    Ok((name, HostTensor::new(t.shape(), t.to_vec()?)?))
}

/// The tensors a checkpoint holds: the model under CLIP names, BatchNorm counters, Adam moments.
fn checkpoint_tensors(model: &ClipModel, opt: &Adam) -> Result<Vec<(String, HostTensor)>> {
    let mut out = Vec::new();
    for (name, t) in model.parameters().into_iter().chain(model.buffers()) {
        out.push(host(name, &t)?);
    }
    for (name, count) in model.counters() {
        out.push((name, HostTensor::new(&[], vec![count as f32])?));
    }
    for s in &opt.params {
        out.push(host(format!("optimizer.exp_avg.{}", s.name), &s.exp_avg)?);
        out.push(host(format!("optimizer.exp_avg_sq.{}", s.name), &s.exp_avg_sq)?);
    }
    Ok(out)
}

/// Restores Adam's moments and step from a checkpoint's tensors and state.
fn restore_optimizer(opt: &mut Adam, tensors: &[(String, HostTensor)], step: u64) -> Result<()> {
    let find = |name: &str| tensors.iter().find(|(n, _)| n == name).map(|(_, t)| t);
    for s in &opt.params {
        for (which, target) in [("exp_avg", &s.exp_avg), ("exp_avg_sq", &s.exp_avg_sq)] {
            let key = format!("optimizer.{which}.{}", s.name);
            let t =
                find(&key).ok_or_else(|| Error::invalid("resume", format!("checkpoint has no '{key}'")))?;
            target.assign_(&t.upload(target.gpu())?)?;
        }
    }
    opt.step = step;
    Ok(())
}

/// Runs (or resumes) training. `resume_from` is a checkpoint written by an earlier run with the
/// same configuration. `stop` is polled between steps (Ctrl-C); `on_step` sees every step.
pub fn train(
    mut model: ClipModel,
    dataset: Arc<Dataset>,
    cfg: &TrainConfig,
    resume_from: Option<PathBuf>,
    stop: &AtomicBool,
    mut on_step: impl FnMut(&StepReport),
) -> Result<(ClipModel, TrainSummary)> {
    let objective = Objective::new(cfg.variant).with_frames(cfg.frames).with_logit_scale(cfg.logit_scale);
    objective.validate()?;
    dataset.require_instructions(cfg.batch_size)?;
    let tokenizer = Tokenizer::new()?;
    let loader_cfg = LoaderConfig {
        batch_size: cfg.batch_size,
        frames: cfg.frames,
        mode: cfg.sampling,
        augment: cfg.augment.clone(),
        threads: cfg.loader_threads.max(1),
        prefetch: 2,
        seed: cfg.seed,
    };
    model.set_train(true);
    let mut opt = Adam::new(trainable_parameters(&model), cfg.adam)?;
    let mut start = 0u64;
    let mut loader = match &resume_from {
        Some(path) => {
            let (tensors, state) = checkpoint::load(path)?;
            start = state["step"]
                .as_u64()
                .ok_or_else(|| Error::invalid("resume", "checkpoint state has no step"))?;
            let position: LoaderPosition = serde_json::from_value(state["loader"].clone())
                .map_err(|e| Error::invalid("resume", format!("loader position: {e}")))?;
            restore_optimizer(&mut opt, &tensors, start)?;
            Loader::resume(Arc::clone(&dataset), loader_cfg, position)?
        }
        None => Loader::new(Arc::clone(&dataset), loader_cfg)?,
    };
    let schedule = CosineSchedule { base: cfg.lr, min_lr: cfg.min_lr, warmup: cfg.warmup, total: cfg.steps };
    std::fs::create_dir_all(&cfg.out)
        .map_err(|e| Error::Io { path: cfg.out.display().to_string(), source: e })?;
    let metrics_path = cfg.out.join("metrics.jsonl");
    let mut metrics = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&metrics_path)
        .map_err(|e| Error::Io { path: metrics_path.display().to_string(), source: e })?;
    let save = |model: &ClipModel, opt: &Adam, step: u64, loader: &Loader| -> Result<PathBuf> {
        let state = serde_json::json!({
            "step": step,
            "loader": loader.position(),
            "variant": cfg.variant.name(),
            "frames": cfg.frames,
            "batch_size": cfg.batch_size,
            "lr": cfg.lr,
            "warmup": cfg.warmup,
            "steps": cfg.steps,
            "seed": cfg.seed,
            "logit_scale": cfg.logit_scale,
            "resolution": cfg.augment.resolution,
            "crop_scale": cfg.augment.scale.0,
            "brightness": cfg.augment.brightness,
        });
        checkpoint::save(&cfg.out, step, &checkpoint_tensors(model, opt)?, &state)
    };
    let began = Instant::now();
    let mut summary = TrainSummary {
        steps_done: start,
        last_loss: None,
        checkpoint: resume_from.clone(),
        interrupted: false,
    };
    for step in start..cfg.steps {
        if stop.load(Ordering::SeqCst) {
            summary.interrupted = true;
            break;
        }
        let t0 = Instant::now();
        let batch = loader.next_batch()?;
        let lr = schedule.lr(step);
        let value =
            train_step(&model, &tokenizer, &objective, &mut opt, &batch, cfg.micro_batch, lr)?.item()?;
        if !value.is_finite() {
            // The update of this step is already recorded, so the model in memory is spoiled; the
            // checkpoint on disk is from before it.
            return Err(Error::invalid(
                "train",
                format!(
                    "the loss became {value} at step {}; stopping. The last good checkpoint is {}",
                    step + 1,
                    summary
                        .checkpoint
                        .as_ref()
                        .map(|p| p.display().to_string())
                        .unwrap_or_else(|| "none".into())
                ),
            ));
        }
        let seconds = t0.elapsed().as_secs_f64();
        let done = step + 1;
        let elapsed = began.elapsed().as_secs_f64();
        let report = StepReport {
            step: done,
            steps: cfg.steps,
            loss: value,
            lr,
            seconds,
            steps_per_s: (done - start) as f64 / elapsed,
            frames_per_s: (batch.shape[0] * batch.shape[1]) as f64 / seconds,
        };
        let line = serde_json::json!({
            "step": done, "loss": value, "lr": lr, "time": elapsed, "step_seconds": seconds,
            "frames_per_s": report.frames_per_s,
        });
        writeln!(metrics, "{line}")
            .map_err(|e| Error::Io { path: metrics_path.display().to_string(), source: e })?;
        on_step(&report);
        summary.steps_done = done;
        summary.last_loss = Some(value);
        if cfg.save_every > 0 && done % cfg.save_every == 0 && done < cfg.steps {
            summary.checkpoint = Some(save(&model, &opt, done, &loader)?);
        }
    }
    if summary.steps_done > start || summary.interrupted || resume_from.is_none() {
        summary.checkpoint = Some(save(&model, &opt, summary.steps_done, &loader)?);
    }
    model.set_train(false);
    Ok((model, summary))
}
