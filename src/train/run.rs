//! The pretraining loop behind `decisionnce train`: data loader -> gradient-cached DecisionNCE
//! step -> Adam on the device -> metrics, checkpoints and exact resume.
//!
//! One step: the loader's next batch (B segments of distinct instructions, augmentation already
//! drawn), tokenised instructions, the full-batch loss and gradient by gradient caching over
//! micro-batches (`gradcache`), one Adam update at the schedule's learning rate. The loss is read
//! back once per step (for the log and the non-finite check), with a learned logit scale and the
//! loss scaler's state when there are those; nothing else leaves the device.
//!
//! BatchNorm runs in train mode with statistics per micro-batch, as they are per GPU in the
//! official 4-GPU run. Gradient caching runs each micro-batch's forward twice (once without the
//! tape, once with it); the running statistics are updated in the first pass only.

use super::checkpoint::{self, HostTensor};
use super::gradcache::{self, Embeddings};
use super::lock::RunLock;
use super::scaler::{LossScale, PendingScaler, ScalerState};
use super::start::Recipe;
use super::{Adam, AdamConfig, CosineSchedule};
use crate::clip::config::ClipConfig;
use crate::clip::model::ClipModel;
use crate::clip::tokenizer::Tokenizer;
use crate::data::augment::Augment;
use crate::data::loader::{Batch, Loader, LoaderConfig, LoaderPosition};
use crate::data::{Dataset, sampling::SamplingMode};
use crate::decisionnce::{
    Baseline, BaselineKind, LogitScale, Loss, MAX_LOGIT_SCALE, Objective, RewardHead, Variant,
};
use crate::dist::{self, Parallel};
use crate::dtype::Dtype;
use crate::error::{Error, Result};
use crate::eval::Mirrors;
use crate::gpu::Gpu;
use crate::nn::Module;
use crate::tensor::Tensor;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

/// Everything a run is configured with (saved in its checkpoints).
#[derive(Clone, Debug)]
pub struct TrainConfig {
    /// The defaults the settings started from (recorded in checkpoints; the settings themselves
    /// are what a resume compares).
    pub recipe: Recipe,
    pub variant: Variant,
    /// Train a baseline's objective (VIP, LIV, R3M) instead of `variant`'s; `frames` and
    /// `sampling` must then be the baseline's.
    pub baseline: Option<Baseline>,
    pub batch_size: usize,
    pub micro_batch: usize,
    pub steps: u64,
    pub lr: f32,
    /// The text tower's peak learning rate, when it differs from `lr` (the same schedule, scaled).
    pub text_lr: Option<f32>,
    pub min_lr: f32,
    pub warmup: u64,
    pub adam: AdamConfig,
    pub frames: usize,
    pub sampling: SamplingMode,
    /// Fixed, or learned as CLIP learns it (the model's `logit_scale`, trained with the rest).
    pub logit_scale: LogitScale,
    /// Crop and brightness jitter; its resolution is the model's input side.
    pub augment: Augment,
    pub out: PathBuf,
    pub save_every: u64,
    pub seed: u64,
    pub loader_threads: usize,
    /// Cut instructions longer than the text context instead of refusing the dataset.
    pub truncate: bool,
    /// Every segment played backwards is also a negative of every instruction
    /// (`--reversed-negatives`; [`Objective::reversed_negatives`]).
    pub reversed_negatives: bool,
    /// Mirrored instruction pairs the sampler keeps in one batch (`--mirror-pairs`); none: plain
    /// shuffling.
    pub mirror_pairs: Mirrors,
    /// Batches packed with clusters of instructions one word apart (`--hard-negatives`;
    /// [`crate::data::sampling::one_word_neighbours`]), each the others' hardest negatives.
    pub hard_negatives: bool,
    /// Weight of an auxiliary CLIP loss on the goal frame (`--aux-clip`; 0: none).
    pub aux_clip: f32,
    /// How many built-in synthetic videos the run trains on (`--synthetic-videos`); none when the
    /// data is the user's. Recorded so a resume trains on the same videos.
    pub synthetic_videos: Option<usize>,
    /// Under MPI, each rank's share or the whole batch as negatives (`--negatives`; one process:
    /// the same either way). Recorded so a resume keeps the run's meaning.
    pub negatives: dist::Negatives,
    /// Loss scaling (`--loss-scale`): none for f32 (the default), dynamic for f16 training.
    pub loss_scale: LossScale,
    /// How the encoders store activations (`--precision`; [`ClipModel::set_precision`]): f32,
    /// or f16 with f32 master weights, moments, statistics and loss.
    pub precision: Dtype,
}

/// The most data loader threads a run may ask for.
pub const MAX_LOADER_THREADS: usize = 1024;

fn bad_setting(detail: String) -> Error {
    Error::invalid("train", detail)
}

impl TrainConfig {
    /// Checks every setting's range (names as the `train` command's flags). [`train`] calls it;
    /// callers can call it first, before any long work.
    pub fn validate(&self) -> Result<()> {
        let positive = |name: &str, flag: &str, x: f32| {
            if x.is_finite() && x > 0.0 {
                Ok(())
            } else {
                Err(bad_setting(format!("{name} ({flag}) must be a finite number > 0, got {x}")))
            }
        };
        if self.batch_size == 0 {
            return Err(bad_setting("batch size (--batch-size) must be at least 1, got 0".into()));
        }
        if self.micro_batch == 0 || self.micro_batch > self.batch_size {
            return Err(bad_setting(format!(
                "micro-batch (--micro-batch) must be between 1 and the batch size {}, got {}",
                self.batch_size, self.micro_batch
            )));
        }
        if self.steps == 0 {
            return Err(bad_setting("steps (--steps) must be at least 1, got 0".into()));
        }
        positive("learning rate", "--lr", self.lr)?;
        if let Some(text_lr) = self.text_lr {
            positive("text tower learning rate", "--text-lr", text_lr)?;
        }
        if !(self.min_lr.is_finite() && self.min_lr >= 0.0 && self.min_lr <= self.lr) {
            return Err(bad_setting(format!(
                "the final learning rate must be finite, >= 0 and at most the learning rate {}, got {}",
                self.lr, self.min_lr
            )));
        }
        let a = &self.adam;
        if !(a.weight_decay.is_finite() && a.weight_decay >= 0.0) {
            return Err(bad_setting(format!(
                "weight decay (--weight-decay) must be a finite number >= 0, got {}",
                a.weight_decay
            )));
        }
        if let Some(c) = a.max_grad_norm {
            positive("gradient clipping norm", "--clip-grad", c)?;
        }
        for (name, b) in [("beta1", a.beta1), ("beta2", a.beta2)] {
            if !(0.0..1.0).contains(&b) {
                return Err(bad_setting(format!("Adam's {name} must be in [0, 1), got {b}")));
            }
        }
        positive("Adam's eps", "eps", a.eps)?;
        if self.frames == 0 {
            return Err(bad_setting("frames per segment (--frames) must be at least 1, got 0".into()));
        }
        if let LogitScale::Fixed(scale) = self.logit_scale {
            positive("logit scale", "--logit-scale", scale)?;
        }
        let (s0, s1) = self.augment.scale;
        if !(s0 > 0.0 && s0 <= s1 && s1 <= 1.0) {
            return Err(bad_setting(format!(
                "crop scale (--crop-scale) must be in (0, 1] (the smallest crop area fraction, at most {s1}), got {s0}"
            )));
        }
        let b = self.augment.brightness;
        if !(0.0..=1.0).contains(&b) {
            return Err(bad_setting(format!(
                "brightness jitter (--brightness) must be in [0, 1] (factors in [1 - b, 1 + b]), got {b}"
            )));
        }
        if self.save_every == 0 {
            return Err(bad_setting(
                "checkpoint interval (--save-every) must be at least 1 (a value >= --steps saves only at the end), got 0"
                    .into(),
            ));
        }
        if self.loader_threads == 0 || self.loader_threads > MAX_LOADER_THREADS {
            return Err(bad_setting(format!(
                "loader threads (--threads) must be between 1 and {MAX_LOADER_THREADS}, got {}",
                self.loader_threads
            )));
        }
        self.augment.validate()?;
        if self.reversed_negatives && (self.variant == Variant::Clip || self.baseline.is_some()) {
            return Err(bad_setting(
                "--reversed-negatives needs DecisionNCE's direction of change: --loss decisionnce-t or decisionnce-p"
                    .into(),
            ));
        }
        if !self.aux_clip.is_finite() || self.aux_clip < 0.0 {
            return Err(bad_setting(format!(
                "--aux-clip must be a finite number >= 0, got {}",
                self.aux_clip
            )));
        }
        if self.aux_clip > 0.0 && (self.variant == Variant::Clip || self.baseline.is_some()) {
            return Err(bad_setting("--aux-clip adds a CLIP loss to decisionnce-t or decisionnce-p, not to clip (that loss already) or a baseline".into()));
        }
        if self.synthetic_videos == Some(0) {
            return Err(bad_setting("--synthetic-videos must be at least 1".into()));
        }
        self.loss_scale.validate()?;
        let Some(b) = self.baseline else { return self.objective().validate() };
        b.validate()?;
        if (self.frames, self.sampling) != (b.kind.frames(), b.kind.sampling()) {
            return Err(bad_setting(format!(
                "--loss {} reads {} frames per clip drawn by its own sampling, not --frames {} with {} sampling",
                b.kind,
                b.kind.frames(),
                self.frames,
                self.sampling
            )));
        }
        Ok(())
    }

    /// What the run minimises.
    pub fn loss(&self) -> Loss {
        self.baseline.map_or(Loss::Nce(self.objective()), Loss::Baseline)
    }

    /// The `--loss` name: the variant's or the baseline's.
    pub fn loss_name(&self) -> &'static str {
        self.baseline.map_or(self.variant.name(), |b| b.kind.name())
    }

    /// The objective of the run; with a learned scale its fixed factor is 1 and the learned
    /// scale multiplies the reward ([`Objective::forward_scaled`]).
    fn objective(&self) -> Objective {
        let scale = self.logit_scale.fixed().unwrap_or(1.0);
        Objective::new(self.variant)
            .with_frames(self.frames)
            .with_logit_scale(scale)
            .with_reversed_negatives(self.reversed_negatives)
            .with_aux_clip(self.aux_clip)
    }
}

/// A short description of a model's architecture, as checkpoints record it.
pub fn architecture(c: &ClipConfig) -> String {
    let (v, t) = (&c.vision, &c.text);
    format!(
        "{}: ModifiedResNet {:?} of width {} at {} px, text {} layers of width {}, embedding {}",
        c.name(),
        v.layers,
        v.width,
        v.image_resolution,
        t.layers,
        t.width,
        c.embed_dim
    )
}

/// The settings a checkpoint records and a resume must match: (state key, what it is called on
/// the command line, value).
fn settings(
    cfg: &TrainConfig,
    model: Option<&ClipConfig>,
) -> Vec<(&'static str, &'static str, serde_json::Value)> {
    use serde_json::json;
    let mut out = vec![
        ("variant", "--loss", json!(cfg.loss_name())),
        ("frames", "--frames", json!(cfg.frames)),
        ("batch_size", "--batch-size", json!(cfg.batch_size)),
        ("micro_batch", "--micro-batch", json!(cfg.micro_batch)),
        ("lr", "--lr", json!(cfg.lr)),
        ("text_lr", "--text-lr", json!(cfg.text_lr)),
        ("min_lr", "final learning rate", json!(cfg.min_lr)),
        ("warmup", "--warmup", json!(cfg.warmup)),
        ("weight_decay", "--weight-decay", json!(cfg.adam.weight_decay)),
        ("adamw", "--adamw", json!(cfg.adam.decoupled)),
        ("clip_grad", "--clip-grad", json!(cfg.adam.max_grad_norm)),
        ("sampling", "--sampling", json!(cfg.sampling.name())),
        ("seed", "--seed", json!(cfg.seed)),
        (
            "logit_scale",
            "--logit-scale",
            match cfg.logit_scale {
                LogitScale::Fixed(scale) => json!(scale),
                LogitScale::Learned => json!("learn"),
            },
        ),
        ("resolution", "input resolution", json!(cfg.augment.resolution)),
        ("crop_scale", "--crop-scale", json!(cfg.augment.scale.0)),
        ("brightness", "--brightness", json!(cfg.augment.brightness)),
        ("reversed_negatives", "--reversed-negatives", json!(cfg.reversed_negatives)),
        ("mirror_pairs", "--mirror-pairs", json!(cfg.mirror_pairs.pairs())),
        ("hard_negatives", "--hard-negatives", json!(cfg.hard_negatives)),
        ("aux_clip", "--aux-clip", json!(cfg.aux_clip)),
        ("synthetic_videos", "--synthetic-videos", json!(cfg.synthetic_videos)),
        ("parallel_negatives", "--negatives", json!(cfg.negatives.name())),
        ("loss_scale", "--loss-scale", cfg.loss_scale.setting()),
        ("precision", "--precision", json!(cfg.precision.name())),
    ];
    if let Some(m) = model {
        out.push(("model", "--model/--init", json!(architecture(m))));
    }
    if let Some(b) = &cfg.baseline {
        out.extend([
            ("gamma", "--gamma", json!(b.gamma)),
            ("negatives", "--baseline-negatives", json!(b.negatives)),
            ("l1_weight", "--l1-weight", json!(b.l1)),
            ("l2_weight", "--l2-weight", json!(b.l2)),
            ("r3m_hidden", "--r3m-hidden", json!(b.hidden)),
        ]);
    }
    out
}

/// Two recorded values agree: integers exactly, other numbers as f32 (how they are held), the
/// rest as JSON.
fn same_setting(a: &serde_json::Value, b: &serde_json::Value) -> bool {
    match (a.as_u64(), b.as_u64(), a.as_f64(), b.as_f64()) {
        (Some(x), Some(y), _, _) => x == y,
        (_, _, Some(x), Some(y)) => x as f32 == y as f32,
        _ => a == b,
    }
}

fn show_setting(v: &serde_json::Value) -> String {
    match v {
        serde_json::Value::String(s) => s.clone(),
        serde_json::Value::Null => "none".into(),
        serde_json::Value::Number(n) if n.as_u64().is_none() && n.as_i64().is_none() => {
            format!("{}", n.as_f64().unwrap_or(f64::NAN) as f32)
        }
        v => v.to_string(),
    }
}

/// A setting of this run that differs from the one recorded in the checkpoint it resumes.
#[derive(Clone, Debug, PartialEq)]
pub struct SettingChange {
    /// The setting as the command line names it (`--lr`).
    pub name: &'static str,
    pub recorded: String,
    pub now: String,
}

impl std::fmt::Display for SettingChange {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {} in the checkpoint, {} now", self.name, self.recorded, self.now)
    }
}

/// What a run recorded no value for before a setting existed, where that is known: it ran without
/// loss scaling, in f32.
fn recorded_before(key: &str) -> Option<serde_json::Value> {
    match key {
        "loss_scale" => Some(LossScale::None.setting()),
        "precision" => Some(serde_json::json!(Dtype::F32.name())),
        "hard_negatives" => Some(serde_json::json!(false)),
        _ => None,
    }
}

/// The settings of `cfg` (and the architecture of `model`, when given) that differ from those
/// recorded in a checkpoint's `state`. Settings an older checkpoint did not record are not
/// compared, unless what it ran with is known (`recorded_before`).
pub fn resume_changes(
    cfg: &TrainConfig,
    model: Option<&ClipConfig>,
    state: &serde_json::Value,
) -> Vec<SettingChange> {
    settings(cfg, model)
        .into_iter()
        .filter_map(|(key, name, now)| {
            let recorded = state.get(key).cloned().or_else(|| recorded_before(key))?;
            (!same_setting(&recorded, &now)).then(|| SettingChange {
                name,
                recorded: show_setting(&recorded),
                now: show_setting(&now),
            })
        })
        .collect()
}

/// Checks that `cfg` may resume the checkpoint `path` whose state is `state`: its step is not past
/// `--steps`, and no setting differs unless `allow_changes` (then the changes are returned, for
/// the caller to report).
pub fn check_resume(
    cfg: &TrainConfig,
    model: Option<&ClipConfig>,
    path: &Path,
    state: &serde_json::Value,
    allow_changes: bool,
) -> Result<Vec<SettingChange>> {
    let step = state["step"].as_u64().ok_or_else(|| {
        Error::invalid("resume", format!("{}: the checkpoint state has no step", path.display()))
    })?;
    if cfg.steps < step {
        return Err(Error::invalid(
            "resume",
            format!(
                "--steps {} is below the step {step} of the checkpoint {}; give --steps {step} or more",
                cfg.steps,
                path.display()
            ),
        ));
    }
    let changes = resume_changes(cfg, model, state);
    if !changes.is_empty() && !allow_changes {
        let list: Vec<String> = changes.iter().map(|c| c.to_string()).collect();
        return Err(Error::invalid(
            "resume",
            format!(
                "the settings differ from those of the run in {} ({}); resume with the recorded settings, or pass --resume-override to continue with the new ones",
                path.display(),
                list.join("; ")
            ),
        ));
    }
    Ok(changes)
}

/// The newest checkpoint in `dir` with its step and state, or `None` when there is none. A newest
/// checkpoint that cannot be read is an error naming the older ones that can, and how to use them.
pub fn resume_point(dir: &Path) -> Result<Option<(u64, PathBuf, serde_json::Value)>> {
    let mut all = checkpoint::list(dir)?;
    let Some((step, newest)) = all.pop() else { return Ok(None) };
    match checkpoint::read_state(&newest) {
        Ok(state) => Ok(Some((step, newest, state))),
        Err(e) => {
            let readable: Vec<&PathBuf> =
                all.iter().rev().map(|(_, p)| p).filter(|p| checkpoint::read_state(p).is_ok()).collect();
            let advice = match readable.first() {
                Some(older) => format!(
                    "older checkpoints that can be resumed: {}; move or delete {} (and any newer unreadable ones) and run again with --resume to continue from {}",
                    readable.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", "),
                    newest.display(),
                    older.display()
                ),
                None => format!(
                    "no older readable checkpoint in {}; start a new run in another --out",
                    dir.display()
                ),
            };
            Err(Error::invalid("resume", format!("the newest checkpoint cannot be read ({e}); {advice}")))
        }
    }
}

/// What in `dir` shows that it already holds a run (a checkpoint, or the metrics of a run that
/// stopped before its first checkpoint), if anything.
pub fn existing_run(dir: &Path) -> Result<Option<PathBuf>> {
    if let Some(newest) = checkpoint::latest(dir)? {
        return Ok(Some(newest));
    }
    let metrics = dir.join(METRICS_FILE);
    Ok(metrics.exists().then_some(metrics))
}

/// An error when `dir` already holds a run: starting another there would interleave two runs'
/// checkpoints and metrics.
pub fn refuse_existing_run(dir: &Path) -> Result<()> {
    match existing_run(dir)? {
        Some(existing) => Err(Error::invalid(
            "train",
            format!(
                "{} already holds a run ({} exists); continue it with --resume or choose another --out",
                dir.display(),
                existing.display()
            ),
        )),
        None => Ok(()),
    }
}

/// The metrics file a run appends to in its folder.
pub const METRICS_FILE: &str = "metrics.jsonl";

/// The JSON lines of a file the run appends to (`metrics.jsonl`, `eval.jsonl`) that have a
/// `step`, in file order; a line cut short by a crash is skipped. No file: no lines.
pub fn read_step_lines(path: &Path) -> Result<Vec<serde_json::Value>> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(Error::Io { path: path.display().to_string(), source: e }),
    };
    Ok(text
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["step"].as_u64().is_some())
        .collect())
}

/// Drops the lines of the metrics file `path` whose step is past `step` (steps run again after a
/// crash, or a line cut short by one), rewriting it atomically; returns how many were dropped.
pub fn truncate_metrics(path: &Path, step: u64) -> Result<usize> {
    let io = |e| Error::Io { path: path.display().to_string(), source: e };
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(0),
        Err(e) => return Err(io(e)),
    };
    let mut kept = String::new();
    let mut dropped = 0;
    for line in text.lines() {
        let line_step = serde_json::from_str::<serde_json::Value>(line).ok().and_then(|v| v["step"].as_u64());
        match line_step {
            Some(s) if s <= step => {
                kept.push_str(line);
                kept.push('\n');
            }
            _ => dropped += 1,
        }
    }
    if dropped > 0 || kept.len() != text.len() {
        let tmp = path.with_extension("jsonl.tmp");
        let written = std::fs::File::create(&tmp)
            .and_then(|mut f| f.write_all(kept.as_bytes()).and_then(|()| f.sync_all()))
            .and_then(|()| std::fs::rename(&tmp, path));
        if let Err(e) = written {
            let _ = std::fs::remove_file(&tmp);
            return Err(io(e));
        }
    }
    Ok(dropped)
}

/// How many of `dataset`'s instructions are longer than `tokenizer`'s context: an error unless
/// `truncate` (they are then cut, as `tokenize --truncate` cuts them).
pub fn check_instruction_lengths(dataset: &Dataset, tokenizer: &Tokenizer, truncate: bool) -> Result<usize> {
    let long = dataset.overlong_instructions(tokenizer)?;
    if let Some(&(first, tokens)) = long.first()
        && !truncate
    {
        let text = &dataset.instructions()[first].text;
        let shown: String = crate::data::printable(text).chars().take(40).collect();
        let dots = if text.chars().count() > 40 { "..." } else { "" };
        return Err(Error::invalid(
            "train",
            format!(
                "{}: {} of {} instructions are longer than the text context of {} tokens (the first, '{shown}{dots}', is {tokens}); --truncate cuts them to fit",
                dataset.name(),
                long.len(),
                dataset.instructions().len(),
                tokenizer.context_length()
            ),
        ));
    }
    Ok(long.len())
}

/// Where a run continues from: the checkpoint (`None`: the folder's run has none yet, start at
/// step 0), and whether settings that differ from the recorded ones are accepted.
#[derive(Clone, Debug, Default)]
pub struct Resume {
    pub checkpoint: Option<PathBuf>,
    pub allow_changes: bool,
}

/// A step recorded whose loss has not been read yet.
struct InFlight {
    /// Steps done when it ends.
    step: u64,
    lr: f32,
    /// When its recording began.
    t0: Instant,
    frames: usize,
    loss: StepLoss,
    /// The learned logit scale after its update.
    scale: Option<crate::tensor::PendingValues>,
    /// The loss scaler after it: the scale the next step uses, and the steps skipped so far.
    scaler: Option<PendingScaler>,
    saved: bool,
    /// A checkpoint or `on_step`'s evaluation follows it: the next step waits for those.
    hooks: bool,
}

/// A recorded step's loss: read later (one process, pipelined) or already known (across ranks,
/// where the exchange waited for the step).
enum StepLoss {
    Later(crate::tensor::PendingValues),
    Now(f32),
}

impl StepLoss {
    fn item(self) -> Result<f32> {
        match self {
            StepLoss::Later(p) => p.item(),
            StepLoss::Now(v) => Ok(v),
        }
    }
}

/// What the loop reports after each step.
#[derive(Clone, Copy, Debug)]
pub struct StepReport {
    pub step: u64,
    pub steps: u64,
    pub loss: f32,
    pub lr: f32,
    /// From the previous step's end to this one's (pipelined: the interval between two steps'
    /// ends; where the device's wait for a step also covers the next, as on CPU adapters, that
    /// next one's, the run's last, can read near 0).
    pub seconds: f64,
    pub steps_per_s: f64,
    /// Frames per second over the steps this process has run so far (steadier than one step's).
    pub frames_per_s: f64,
    /// A checkpoint was written after this step.
    pub saved: bool,
}

/// How a run ended.
#[derive(Clone, Debug)]
pub struct TrainSummary {
    pub steps_done: u64,
    pub last_loss: Option<f32>,
    pub checkpoint: Option<PathBuf>,
    pub interrupted: bool,
    /// The learned logit scale at the end (clamped as the loss uses it), when it is learned.
    pub logit_scale: Option<f32>,
    /// The loss scaler at the end (its scale, and the steps skipped over the whole run, resumed
    /// parts included), when the loss is scaled.
    pub loss_scaler: Option<ScalerState>,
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
    objective: impl Into<Loss>,
    batch: &Batch,
    micro_batch: usize,
) -> Result<Tensor> {
    scaled_batch_loss_and_grads(model, tokenizer, (&objective.into(), None), batch, micro_batch, None)
}

/// [`batch_loss_and_grads`] with a learned logit scale when a log-scale parameter is given, and
/// the backward started from `seed` when one is given.
fn scaled_batch_loss_and_grads(
    model: &ClipModel,
    tokenizer: &Tokenizer,
    objective: (&Loss, Option<&Tensor>),
    batch: &Batch,
    micro_batch: usize,
    seed: Option<&Tensor>,
) -> Result<Tensor> {
    let ids = tokenizer.encode_batch(&batch.texts, true)?;
    scaled_loss_and_grads(model, objective, batch, &ids, tokenizer.context_length(), micro_batch, None, seed)
}

/// [`batch_loss_and_grads`] with the instructions already tokenised: `ids` holds `context` ids
/// per segment of `batch` (its texts are not read).
pub fn loss_and_grads_for_ids(
    model: &ClipModel,
    objective: impl Into<Loss>,
    batch: &Batch,
    ids: &[u32],
    context: usize,
    micro_batch: usize,
) -> Result<Tensor> {
    scaled_loss_and_grads(model, (&objective.into(), None), batch, ids, context, micro_batch, None, None)
}

/// [`loss_and_grads_for_ids`] with the objective's reward also multiplied by the learned scale
/// of a log-scale parameter, when one is given (which then gets its gradient too), over the
/// embeddings of every rank when `gather` is given ([`gradcache::backward_gathered`]), and the
/// gradients those of the loss times `seed` when one is given (a loss scale, [`Adam::loss_seed`]).
#[allow(clippy::too_many_arguments)] // the step's inputs, the exchange and the seed
pub(crate) fn scaled_loss_and_grads(
    model: &ClipModel,
    (objective, log_scale): (&Loss, Option<&Tensor>),
    batch: &Batch,
    ids: &[u32],
    context: usize,
    micro_batch: usize,
    gather: Option<gradcache::Gather>,
    seed: Option<&Tensor>,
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
    // Each weight cast once for all the micro-batches' forwards (f16 runs; a no-op in f32).
    let _casts = crate::nn::cache_casts();
    gradcache::backward_gathered(
        parts.len(),
        |i| embed(model, &gpu, batch, ids, context, parts[i].clone()),
        gather,
        seed,
        |v, t| objective.forward(v, t, log_scale, &model.extra),
    )
}

/// The parameters training updates at a fixed logit scale: all but CLIP's `logit_scale` (the
/// loss uses a fixed scale, as the official run does).
pub fn trainable_parameters(model: &ClipModel) -> Vec<(String, Tensor)> {
    model.parameters().into_iter().filter(|(n, _)| n != "logit_scale").collect()
}

/// The model's `logit_scale` parameter for a run whose scale is learned: the model's own (from
/// the checkpoint resumed or the `--init` file, as CLIP fine-tuning continues it), else a new one
/// at CLIP's initial ln(1 / 0.07), given to the model so its checkpoints hold it. `None` at a
/// fixed scale (the model's own, if any, is kept as it is).
pub fn learned_log_scale(model: &mut ClipModel, scale: LogitScale) -> Result<Option<Tensor>> {
    if scale != LogitScale::Learned {
        return Ok(None);
    }
    if model.logit_scale.as_ref().is_none_or(|t| t.numel() != 1) {
        let start = crate::clip::init::initial_logit_scale();
        model.logit_scale = Some(Tensor::parameter(&model.gpu(), &[start], &[])?);
    }
    Ok(model.logit_scale.clone())
}

/// Gives the model the tensors `loss` trains besides the encoders, when it has none yet: R3M's
/// reward head, initialised from `seed` (a resumed run's comes with its checkpoint).
pub fn add_objective_tensors(model: &mut ClipModel, loss: &Loss, seed: u64) -> Result<()> {
    if let Loss::Baseline(b) = loss
        && b.kind == BaselineKind::R3m
        && RewardHead::from_tensors(&model.extra, model.config().embed_dim).is_err()
    {
        model.extra.retain(|(n, _)| !n.starts_with(crate::decisionnce::baselines::HEAD_PREFIX));
        let head = RewardHead::init(&model.gpu(), model.config().embed_dim, b.hidden, seed)?;
        model.extra.extend(head);
    }
    Ok(())
}

/// The scale the loss uses for a log-scale value: `min(exp(x), 100)`.
pub fn clamped_scale(log_scale: f32) -> f32 {
    log_scale.exp().min(MAX_LOGIT_SCALE)
}

/// Records one optimisation step: the full-batch loss and gradients (of the loss times the
/// scale, when `opt` has a loss scaler), then the Adam update at `lr`, with the gradients cleared
/// for the next step. Nothing is read back, so the whole step is one batch of device work;
/// reading the returned loss waits for it.
pub fn train_step(
    model: &ClipModel,
    tokenizer: &Tokenizer,
    objective: impl Into<Loss>,
    opt: &mut Adam,
    batch: &Batch,
    micro_batch: usize,
    lr: f32,
) -> Result<Tensor> {
    scaled_train_step(model, tokenizer, (&objective.into(), None), opt, batch, micro_batch, lr)
}

/// [`train_step`] with a learned logit scale when a log-scale parameter is given (it must be
/// among `opt`'s parameters to be trained).
fn scaled_train_step(
    model: &ClipModel,
    tokenizer: &Tokenizer,
    objective: (&Loss, Option<&Tensor>),
    opt: &mut Adam,
    batch: &Batch,
    micro_batch: usize,
    lr: f32,
) -> Result<Tensor> {
    let seed = opt.loss_seed()?;
    let loss = scaled_batch_loss_and_grads(model, tokenizer, objective, batch, micro_batch, seed.as_ref())?;
    opt.step(lr)?;
    opt.zero_grad();
    Ok(loss)
}

fn host(name: String, t: &Tensor) -> Result<(String, HostTensor)> {
    Ok((name, HostTensor::new(t.shape(), t.to_vec()?)?))
}

/// The tensors a checkpoint holds: the model's state dict (CLIP names, BatchNorm counters as I64),
/// then the Adam moments.
fn checkpoint_tensors(model: &ClipModel, opt: &Adam) -> Result<Vec<(String, HostTensor)>> {
    let mut out: Vec<(String, HostTensor)> = model.state_dict()?.into_iter().collect();
    for s in &opt.params {
        out.push(host(format!("optimizer.exp_avg.{}", s.name), &s.exp_avg)?);
        out.push(host(format!("optimizer.exp_avg_sq.{}", s.name), &s.exp_avg_sq)?);
    }
    Ok(out)
}

/// The key of a checkpoint's state under which the loss scaler's counters are.
const SCALER_KEY: &str = "loss_scaler";

/// Restores Adam's moments and step from a checkpoint's tensors and state, and the loss scaler's
/// counters when both the checkpoint and this run scale the loss (a checkpoint without them,
/// written unscaled or before scaling existed, starts the scaler afresh; its updates all count).
/// A learned `logit_scale` that the resumed run did not train (a fixed-scale run continued with
/// `--logit-scale learn` under `--resume-override`) starts with zero moments.
fn restore_optimizer(
    opt: &mut Adam,
    tensors: &[(String, HostTensor)],
    state: &serde_json::Value,
    step: u64,
) -> Result<()> {
    let find = |name: &str| tensors.iter().find(|(n, _)| n == name).map(|(_, t)| t);
    for s in &opt.params {
        for (which, target) in [("exp_avg", &s.exp_avg), ("exp_avg_sq", &s.exp_avg_sq)] {
            let key = format!("optimizer.{which}.{}", s.name);
            let found = find(&key);
            if found.is_none() && s.name == "logit_scale" {
                continue;
            }
            let t = found.ok_or_else(|| Error::invalid("resume", format!("checkpoint has no '{key}'")))?;
            target.assign_(&t.upload(target.gpu())?)?;
        }
    }
    let scaler = state.get(SCALER_KEY).map(ScalerState::from_json).transpose()?;
    // Skipped steps took no update: Adam's bias corrections continue from those applied.
    let skipped = scaler.map_or(0, |s| u64::from(s.skipped_steps));
    let applied = step.checked_sub(skipped).ok_or_else(|| {
        Error::invalid("resume", format!("the checkpoint of step {step} records {skipped} skipped steps"))
    })?;
    let fresh = opt.loss_scaler().and_then(|s| s.config.initial());
    if let Some(s) = scaler.or(fresh) {
        opt.restore_loss_scaler(s, applied)?;
    }
    opt.step = applied;
    Ok(())
}

/// Runs (or resumes) training in `cfg.out`, which `lock` must hold. Without `resume` the folder
/// must not hold a run yet; with it, the run continues from `resume.checkpoint` (written by an
/// earlier run with the same settings, unless `resume.allow_changes`), and the metrics of steps
/// after it are dropped. `model` is the model to train (on resume, the checkpoint's). `stop` is
/// polled between steps (Ctrl-C); `on_step` sees every step.
pub fn train(
    model: ClipModel,
    dataset: Arc<Dataset>,
    cfg: &TrainConfig,
    lock: &RunLock,
    resume: Option<&Resume>,
    stop: &AtomicBool,
    mut on_step: impl FnMut(&StepReport),
) -> Result<(ClipModel, TrainSummary)> {
    let observe = |r: &StepReport, _: &mut ClipModel| {
        on_step(r);
        Ok(())
    };
    train_observed(model, dataset, cfg, lock, resume, stop, |_| false, observe)
}

/// [`train`], with `on_step` given the model after each step (and after that step's checkpoint,
/// when one is written), so it can evaluate it: it may switch the model to eval mode (the loop
/// switches it back) but must leave its parameters alone. `observes(s)` says whether it uses the
/// model after step `s` (steps counted from 1): such a step ends before the next is recorded,
/// which otherwise is recorded while the device runs it. An error from `on_step` stops the run.
#[allow(clippy::too_many_arguments)]
pub fn train_observed(
    model: ClipModel,
    dataset: Arc<Dataset>,
    cfg: &TrainConfig,
    lock: &RunLock,
    resume: Option<&Resume>,
    stop: &AtomicBool,
    observes: impl Fn(u64) -> bool,
    on_step: impl FnMut(&StepReport, &mut ClipModel) -> Result<()>,
) -> Result<(ClipModel, TrainSummary)> {
    train_parallel(model, dataset, cfg, lock, resume, stop, &Parallel::single(), observes, on_step)
}

/// [`train_observed`] as one rank of a data-parallel run (`par`): every rank calls it with the
/// same settings and takes its slice of each global batch; rank 0 alone touches the folder
/// (which only its `lock` must hold), writing metrics and checkpoints.
#[allow(clippy::too_many_arguments)] // train_observed's arguments and the group
pub fn train_parallel(
    mut model: ClipModel,
    dataset: Arc<Dataset>,
    cfg: &TrainConfig,
    lock: &RunLock,
    resume: Option<&Resume>,
    stop: &AtomicBool,
    par: &Parallel,
    observes: impl Fn(u64) -> bool,
    mut on_step: impl FnMut(&StepReport, &mut ClipModel) -> Result<()>,
) -> Result<(ClipModel, TrainSummary)> {
    cfg.validate()?;
    let share = par.rows(cfg.batch_size)?;
    let lead = par.lead();
    if lead && !lock.covers(&cfg.out) {
        return Err(Error::invalid(
            "train",
            format!(
                "the run lock is on {}, not on the output folder {}",
                lock.dir().display(),
                cfg.out.display()
            ),
        ));
    }
    let objective = cfg.loss();
    dataset.require_instructions(cfg.batch_size)?;
    let tokenizer = Tokenizer::new()?;
    check_instruction_lengths(&dataset, &tokenizer, cfg.truncate)?;
    if lead && resume.is_none() {
        refuse_existing_run(&cfg.out)?;
    }
    if lead {
        // The lock is held, so no other run is writing here: what a killed save left can go.
        checkpoint::remove_temporaries(&cfg.out)?;
    }
    let resume_from = resume.and_then(|r| r.checkpoint.clone());
    let texts: Vec<&str> = dataset.instructions().iter().map(|i| i.text.as_str()).collect();
    let loader_cfg = LoaderConfig {
        batch_size: cfg.batch_size,
        frames: cfg.frames,
        mode: cfg.sampling,
        augment: cfg.augment.clone(),
        threads: cfg.loader_threads.max(1),
        prefetch: 2,
        seed: cfg.seed,
        pairs: cfg.mirror_pairs.index_pairs(&texts),
        neighbours: if cfg.hard_negatives {
            crate::data::sampling::one_word_neighbours(&texts)
        } else {
            Vec::new()
        },
        // Each rank decodes only its share (the whole batch when alone).
        rows: Some(share.clone()),
    };
    model.set_train(true);
    model.set_precision(cfg.precision)?;
    add_objective_tensors(&mut model, &objective, cfg.seed)?;
    let log_scale = learned_log_scale(&mut model, cfg.logit_scale)?;
    let mut params = trainable_parameters(&model);
    if let Some(t) = &log_scale {
        params.push(("logit_scale".to_string(), t.clone()));
    }
    let mut opt = Adam::new(params, cfg.adam)?;
    opt.set_loss_scale(cfg.loss_scale)?;
    if let Some(text_lr) = cfg.text_lr {
        let text: Vec<String> = model.text.parameters().into_iter().map(|(n, _)| n).collect();
        opt.scale_lr(|name| text.iter().any(|t| t == name), text_lr / cfg.lr);
    }
    let mut start = 0u64;
    let mut loader = match &resume_from {
        Some(path) => {
            let (tensors, state) = checkpoint::load(path)?;
            let allow = resume.is_some_and(|r| r.allow_changes);
            check_resume(cfg, Some(model.config()), path, &state, allow)?;
            let bad = checkpoint::non_finite(&tensors);
            if !bad.is_empty() {
                return Err(Error::invalid(
                    "resume",
                    format!(
                        "{}: {}; resume from an older checkpoint",
                        path.display(),
                        checkpoint::describe_non_finite(&bad, &tensors)
                    ),
                ));
            }
            start = state["step"].as_u64().unwrap_or(0);
            let position: LoaderPosition = serde_json::from_value(state["loader"].clone())
                .map_err(|e| Error::invalid("resume", format!("loader position: {e}")))?;
            restore_optimizer(&mut opt, &tensors, &state, start)?;
            Loader::resume(Arc::clone(&dataset), loader_cfg, position)?
        }
        None => Loader::new(Arc::clone(&dataset), loader_cfg)?,
    };
    // One set of initial weights: rank 0's.
    dist::broadcast_parameters(par.group, opt.params.iter().map(|s| &s.param), 0)?;
    let schedule = CosineSchedule { base: cfg.lr, min_lr: cfg.min_lr, warmup: cfg.warmup, total: cfg.steps };
    let metrics_path = cfg.out.join(METRICS_FILE);
    let mut metrics = if lead {
        std::fs::create_dir_all(&cfg.out)
            .map_err(|e| Error::Io { path: cfg.out.display().to_string(), source: e })?;
        if resume.is_some() {
            // Steps after the checkpoint are run again; their old lines go.
            truncate_metrics(&metrics_path, start)?;
        }
        Some(
            std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(&metrics_path)
                .map_err(|e| Error::Io { path: metrics_path.display().to_string(), source: e })?,
        )
    } else {
        None
    };
    let last_good =
        |p: &Option<PathBuf>| p.as_ref().map(|p| p.display().to_string()).unwrap_or_else(|| "none".into());
    let save = |model: &ClipModel,
                opt: &Adam,
                step: u64,
                loader: &Loader,
                good: &Option<PathBuf>|
     -> Result<PathBuf> {
        let mut state = serde_json::json!({
            "step": step,
            "loader": loader.position(),
            "steps": cfg.steps,
            "recipe": cfg.recipe.name(),
        });
        for (key, _, value) in settings(cfg, Some(model.config())) {
            state[key] = value;
        }
        if let Some(scaler) = opt.loss_scaler() {
            state[SCALER_KEY] = scaler.state()?.to_json();
        }
        // The tensors are read back for the file anyway, so checking them costs no extra transfer.
        let mut tensors = checkpoint_tensors(model, opt)?;
        dist::average_running_stats(par.group, &mut tensors)?;
        let bad = checkpoint::non_finite(&tensors);
        if !bad.is_empty() {
            return Err(Error::invalid(
                "train",
                format!(
                    "after step {step} {}; stopping without writing a checkpoint. The last good checkpoint is {}",
                    checkpoint::describe_non_finite(&bad, &tensors),
                    last_good(good)
                ),
            ));
        }
        if !lead {
            return Ok(cfg.out.join(checkpoint::file_name(step)));
        }
        checkpoint::save(&cfg.out, step, &tensors, &state)
    };
    let began = Instant::now();
    let mut summary = TrainSummary {
        steps_done: start,
        last_loss: None,
        checkpoint: resume_from.clone(),
        interrupted: false,
        logit_scale: None,
        loss_scaler: None,
    };
    // Pipelined as `bench train` is: the host records step N+1 (its batch, its dispatches) while
    // the device runs step N, whose loss is read after that. A step whose hooks need the model as
    // it leaves it (a checkpoint, an evaluation by `on_step`) finishes before the next is
    // recorded, so they never see a later step's update or loader position.
    // Across ranks a step ends before the next is recorded: its exchange reads the gradients
    // back anyway, and every rank must meet the same stop checks.
    let parallel = par.group.size() > 1;
    let mut in_flight: Option<InFlight> = None;
    let mut next = start;
    let mut last_done: Option<Instant> = None;
    let mut frames_done = 0u64;
    loop {
        let hooks_wait = in_flight.as_ref().is_some_and(|f| f.hooks);
        // Every rank stops at the same step, when any was asked to.
        let stopping = if parallel {
            dist::sum_scalar(par.group, stop.load(Ordering::SeqCst) as u8 as f32)? > 0.0
        } else {
            stop.load(Ordering::SeqCst)
        };
        let recorded = if next < cfg.steps && !stopping && !hooks_wait {
            let t0 = Instant::now();
            let batch = loader.next_batch()?;
            let lr = schedule.lr(next);
            let scaled = (&objective, log_scale.as_ref());
            let loss = if parallel {
                // The loader built this rank's share of the global batch alone.
                let value = dist::step::share_train_step(
                    par,
                    &model,
                    &tokenizer,
                    scaled,
                    &mut opt,
                    &batch,
                    share.start,
                    cfg.micro_batch,
                    lr,
                )?;
                StepLoss::Now(value)
            } else {
                let loss =
                    scaled_train_step(&model, &tokenizer, scaled, &mut opt, &batch, cfg.micro_batch, lr)?;
                StepLoss::Later(loss.read_later()?)
            };
            let done = next + 1;
            let saved = done.is_multiple_of(cfg.save_every) && done < cfg.steps;
            next = done;
            Some(InFlight {
                step: done,
                lr,
                t0,
                // Every rank's share: the global batch's frames.
                frames: cfg.batch_size * cfg.frames,
                loss,
                // Read with the loss, before the next step's update is submitted.
                scale: log_scale.as_ref().map(|t| t.read_later()).transpose()?,
                scaler: opt.loss_scaler().map(|s| s.read_later()).transpose()?,
                saved,
                hooks: parallel || saved || observes(done),
            })
        } else {
            None
        };
        let Some(f) = in_flight.take() else {
            match recorded {
                Some(r) => in_flight = Some(r),
                None => {
                    summary.interrupted = stopping && next < cfg.steps;
                    break;
                }
            }
            continue;
        };
        in_flight = recorded;
        let InFlight { step: done, lr, t0, frames, loss, scale, scaler, saved, .. } = f;
        let value = loss.item()?;
        if !value.is_finite() {
            // The update of this step (and maybe the next) is already recorded, so the model in
            // memory is spoiled; the checkpoint on disk is from before it. One readback, on the
            // way out, says how far.
            let tensors = checkpoint_tensors(&model, &opt)?;
            let bad = checkpoint::non_finite(&tensors);
            let state = if bad.is_empty() {
                "the parameters are still finite".to_string()
            } else {
                format!("after its update {}", checkpoint::describe_non_finite(&bad, &tensors))
            };
            return Err(Error::invalid(
                "train",
                format!(
                    "the loss became {value} at step {done} ({state}); stopping. The last good checkpoint (all \
                     its tensors finite) is {}",
                    last_good(&summary.checkpoint)
                ),
            ));
        }
        // From the later of its recording's start and the previous step's end: the interval
        // between two steps' ends while pipelined.
        let now = Instant::now();
        let seconds = (now - last_done.map_or(t0, |d| d.max(t0))).as_secs_f64();
        last_done = Some(now);
        let elapsed = began.elapsed().as_secs_f64();
        frames_done += frames as u64;
        let report = StepReport {
            step: done,
            steps: cfg.steps,
            loss: value,
            lr,
            seconds,
            steps_per_s: (done - start) as f64 / elapsed,
            frames_per_s: frames_done as f64 / elapsed,
            saved,
        };
        let mut line = serde_json::json!({
            "step": done, "loss": value, "lr": lr, "time": elapsed, "step_seconds": seconds,
            "frames_per_s": report.frames_per_s,
        });
        if let Some(scale) = scale {
            line["logit_scale"] = serde_json::json!(clamped_scale(scale.item()?));
        }
        if let Some(scaler) = scaler {
            let s = scaler.wait()?;
            line["loss_scale"] = serde_json::json!(s.scale);
            line["skipped_steps"] = serde_json::json!(s.skipped_steps);
            summary.loss_scaler = Some(s);
        }
        if let Some(metrics) = &mut metrics {
            writeln!(metrics, "{line}")
                .map_err(|e| Error::Io { path: metrics_path.display().to_string(), source: e })?;
        }
        summary.steps_done = done;
        summary.last_loss = Some(value);
        if report.saved {
            summary.checkpoint = Some(save(&model, &opt, done, &loader, &summary.checkpoint)?);
        }
        on_step(&report, &mut model)?;
        model.set_train(true);
    }
    if let Some(t) = &log_scale {
        summary.logit_scale = Some(clamped_scale(t.item()?));
    }
    if let Some(s) = opt.loss_scaler() {
        summary.loss_scaler = Some(s.state()?);
    }
    if summary.steps_done > start || summary.interrupted || resume_from.is_none() {
        summary.checkpoint = Some(save(&model, &opt, summary.steps_done, &loader, &summary.checkpoint)?);
    }
    model.set_train(false);
    Ok((model, summary))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn base() -> TrainConfig {
        TrainConfig {
            batch_size: 8,
            micro_batch: 4,
            steps: 10,
            warmup: 2,
            logit_scale: LogitScale::Fixed(100.0),
            augment: Augment::with_resolution(32),
            save_every: 2,
            seed: 5,
            loader_threads: 2,
            ..Recipe::Scratch.config(PathBuf::from("unused"), false)
        }
    }

    #[test]
    fn every_setting_out_of_range_is_refused_naming_its_flag() {
        base().validate().unwrap();
        type Spoil = Box<dyn Fn(&mut TrainConfig)>;
        let cases: Vec<(&str, Spoil)> = vec![
            ("--batch-size", Box::new(|c| c.batch_size = 0)),
            ("--micro-batch", Box::new(|c| c.micro_batch = 0)),
            ("--micro-batch", Box::new(|c| c.micro_batch = 9)),
            ("--steps", Box::new(|c| c.steps = 0)),
            ("--lr", Box::new(|c| c.lr = f32::NAN)),
            ("--lr", Box::new(|c| c.lr = f32::INFINITY)),
            ("--lr", Box::new(|c| c.lr = -1e-3)),
            ("--lr", Box::new(|c| c.lr = 0.0)),
            (
                "--reversed-negatives",
                Box::new(|c| {
                    c.reversed_negatives = true;
                    c.variant = Variant::Clip;
                }),
            ),
            ("--aux-clip", Box::new(|c| c.aux_clip = -1.0)),
            ("--synthetic-videos", Box::new(|c| c.synthetic_videos = Some(0))),
            ("--aux-clip", Box::new(|c| c.aux_clip = f32::NAN)),
            (
                "--aux-clip",
                Box::new(|c| {
                    c.aux_clip = 0.5;
                    c.variant = Variant::Clip;
                }),
            ),
            ("--text-lr", Box::new(|c| c.text_lr = Some(0.0))),
            ("--text-lr", Box::new(|c| c.text_lr = Some(f32::NAN))),
            ("--weight-decay", Box::new(|c| c.adam.weight_decay = -1.0)),
            ("--weight-decay", Box::new(|c| c.adam.weight_decay = f32::NAN)),
            ("--clip-grad", Box::new(|c| c.adam.max_grad_norm = Some(-1.0))),
            ("--clip-grad", Box::new(|c| c.adam.max_grad_norm = Some(f32::INFINITY))),
            ("--frames", Box::new(|c| c.frames = 0)),
            ("--logit-scale", Box::new(|c| c.logit_scale = LogitScale::Fixed(0.0))),
            ("--logit-scale", Box::new(|c| c.logit_scale = LogitScale::Fixed(f32::NAN))),
            ("--crop-scale", Box::new(|c| c.augment.scale.0 = 0.0)),
            ("--crop-scale", Box::new(|c| c.augment.scale.0 = 1.5)),
            ("--crop-scale", Box::new(|c| c.augment.scale.0 = f64::NAN)),
            ("--brightness", Box::new(|c| c.augment.brightness = 1.5)),
            ("--brightness", Box::new(|c| c.augment.brightness = -0.1)),
            ("--save-every", Box::new(|c| c.save_every = 0)),
            ("--threads", Box::new(|c| c.loader_threads = 0)),
            ("--threads", Box::new(|c| c.loader_threads = MAX_LOADER_THREADS + 1)),
            ("--loss-scale", Box::new(|c| c.loss_scale = LossScale::Fixed(0.0))),
            ("--loss-scale", Box::new(|c| c.loss_scale = LossScale::Fixed(-1.0))),
            ("--loss-scale", Box::new(|c| c.loss_scale = LossScale::Fixed(f32::NAN))),
        ];
        for (flag, change) in cases {
            let mut c = base();
            change(&mut c);
            let err = c.validate().expect_err(flag).to_string();
            assert!(err.contains(flag), "{flag}: {err}");
        }
        // The edges of the ranges are accepted.
        let mut c = base();
        c.micro_batch = 8;
        c.warmup = 20;
        c.augment.brightness = 1.0;
        c.augment.scale.0 = 1.0;
        c.adam.weight_decay = 0.0;
        c.validate().unwrap();
    }

    #[test]
    fn resume_names_each_changed_setting_with_both_values() {
        let cfg = base();
        let model = ClipConfig::tiny();
        let mut state = serde_json::json!({"step": 4, "steps": 10});
        for (key, _, value) in settings(&cfg, Some(&model)) {
            state[key] = value;
        }
        // Through the text a checkpoint holds.
        let state: serde_json::Value = serde_json::from_str(&state.to_string()).unwrap();
        let path = Path::new("step-00000004.safetensors");
        assert!(resume_changes(&cfg, Some(&model), &state).is_empty());
        assert!(check_resume(&cfg, Some(&model), path, &state, false).unwrap().is_empty());
        let mut other = cfg.clone();
        other.lr = 2e-3;
        // The other DecisionNCE variant than the recipe's.
        other.variant = if cfg.variant == Variant::P { Variant::T } else { Variant::P };
        other.seed = 6;
        other.augment.brightness = 0.25;
        other.reversed_negatives = true;
        other.negatives = dist::Negatives::Global;
        other.mirror_pairs = Mirrors::from_pairs([("open a", "close a")]).unwrap();
        other.hard_negatives = !cfg.hard_negatives;
        let err =
            check_resume(&other, Some(&ClipConfig::rn50()), path, &state, false).unwrap_err().to_string();
        let loss_change = format!("--loss: {} in the checkpoint, {} now", cfg.variant, other.variant);
        let hard_change = format!(
            "--hard-negatives: {} in the checkpoint, {} now",
            cfg.hard_negatives, other.hard_negatives
        );
        for needle in [
            "--lr: 0.001 in the checkpoint, 0.002 now",
            loss_change.as_str(),
            "--seed: 5 in the checkpoint, 6 now",
            "--brightness",
            "--reversed-negatives: false in the checkpoint, true now",
            "--negatives: local in the checkpoint, global now",
            "--mirror-pairs: 30 in the checkpoint, 1 now",
            hard_change.as_str(),
            "--model/--init",
            "--resume-override",
        ] {
            assert!(err.contains(needle), "{needle}: {err}");
        }
        let changes = check_resume(&other, None, path, &state, true).unwrap();
        assert_eq!(changes.len(), 8, "{changes:?}");
        // --steps may grow but not fall below the checkpoint's step.
        let mut short = cfg.clone();
        short.steps = 3;
        short.warmup = 0;
        let err = check_resume(&short, None, path, &state, true).unwrap_err().to_string();
        assert!(err.contains("--steps 3") && err.contains("step 4"), "{err}");
    }

    /// A checkpoint written before loss scaling existed ran without it: resumed without scaling
    /// nothing changed, with it the change is named.
    #[test]
    fn a_checkpoint_without_a_loss_scale_ran_unscaled() {
        let cfg = base();
        let mut state = serde_json::json!({"step": 4, "steps": 10});
        for (key, _, value) in settings(&cfg, None) {
            state[key] = value;
        }
        state.as_object_mut().unwrap().remove("loss_scale");
        assert!(resume_changes(&cfg, None, &state).is_empty());
        let scaled = TrainConfig { loss_scale: LossScale::dynamic(), ..cfg.clone() };
        let changes = resume_changes(&scaled, None, &state);
        assert_eq!(changes.len(), 1, "{changes:?}");
        assert_eq!(changes[0].to_string(), "--loss-scale: none in the checkpoint, dynamic now");
        state["loss_scale"] = LossScale::Fixed(1024.0).setting();
        let changes = resume_changes(&scaled, None, &state);
        assert_eq!(changes[0].to_string(), "--loss-scale: 1024 in the checkpoint, dynamic now");
    }

    /// A checkpoint written before `--hard-negatives` existed shuffled without it.
    #[test]
    fn a_checkpoint_without_hard_negatives_ran_without_them() {
        let cfg = TrainConfig { hard_negatives: false, ..base() };
        let mut state = serde_json::json!({"step": 4, "steps": 10});
        for (key, _, value) in settings(&cfg, None) {
            state[key] = value;
        }
        state.as_object_mut().unwrap().remove("hard_negatives");
        assert!(resume_changes(&cfg, None, &state).is_empty());
        let hard = TrainConfig { hard_negatives: true, ..cfg };
        let changes = resume_changes(&hard, None, &state);
        assert_eq!(changes.len(), 1, "{changes:?}");
        assert_eq!(changes[0].to_string(), "--hard-negatives: false in the checkpoint, true now");
    }

    /// Another number of synthetic videos is other training data: a resume names the change; a
    /// checkpoint from before the setting existed is not compared on it.
    #[test]
    fn a_resume_compares_the_synthetic_videos() {
        let cfg = base();
        assert_eq!(cfg.synthetic_videos, Some(crate::train::start::SYNTHETIC_TRAIN_VIDEOS));
        let mut state = serde_json::json!({"step": 4, "steps": 10});
        for (key, _, value) in settings(&cfg, None) {
            state[key] = value;
        }
        assert!(resume_changes(&cfg, None, &state).is_empty());
        let more = TrainConfig { synthetic_videos: Some(5000), ..cfg.clone() };
        let changes = resume_changes(&more, None, &state);
        assert_eq!(changes.len(), 1, "{changes:?}");
        let recorded = crate::train::start::SYNTHETIC_TRAIN_VIDEOS;
        assert_eq!(
            changes[0].to_string(),
            format!("--synthetic-videos: {recorded} in the checkpoint, 5000 now")
        );
        state.as_object_mut().unwrap().remove("synthetic_videos");
        assert!(resume_changes(&more, None, &state).is_empty());
    }

    #[test]
    fn metrics_past_the_checkpoint_are_dropped() {
        let dir = std::env::temp_dir().join(format!("decisionnce-metrics-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join(METRICS_FILE);
        assert_eq!(truncate_metrics(&path, 3).unwrap(), 0, "no file yet");
        let lines: Vec<String> = (1..=5).map(|s| format!("{{\"step\":{s},\"loss\":1.0}}")).collect();
        // A crash mid-line leaves a cut-off last line.
        std::fs::write(&path, format!("{}\n{{\"step\":6,\"lo", lines.join("\n"))).unwrap();
        assert_eq!(truncate_metrics(&path, 3).unwrap(), 3);
        assert_eq!(std::fs::read_to_string(&path).unwrap(), format!("{}\n", lines[..3].join("\n")));
        assert_eq!(truncate_metrics(&path, 3).unwrap(), 0);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
