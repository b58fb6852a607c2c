//! Starting or continuing a run, as `decisionnce train` does it, so every front end (the command
//! line, a program embedding the engine) gets the same recipes, checks and resume rules:
//!
//! - [`Recipe`]: the default settings of a run from scratch and of the official fine-tuning run;
//! - [`auto_micro_batch`]: the micro-batch that fits the adapter;
//! - [`RunStart::open`]: the run folder locked, a folder holding another run refused, and on
//!   `--resume` the newest checkpoint found and its recorded settings compared with the new ones;
//! - [`RunStart::model`]: the model to train (the checkpoint's on resume, else `--init`'s or a
//!   fresh initialisation).
//!
//! What the user should hear about (resuming from where, settings overridden) comes back as
//! notes for the caller to print.

use super::AdamConfig;
use super::lock::RunLock;
use super::run::{self, Resume, TrainConfig};
use crate::clip::config::{ClipConfig, VisionConfig};
use crate::clip::model::ClipModel;
use crate::data::augment::Augment;
use crate::data::sampling::SamplingMode;
use crate::data::synthetic::Task;
use crate::decisionnce::{DEFAULT_LOGIT_SCALE, LogitScale, Variant};
use crate::error::{Error, Result};
use crate::eval::Mirrors;
use crate::gpu::Gpu;
use std::path::{Path, PathBuf};

/// How many built-in synthetic videos a run trains on by default (16 frames of 64 px each, 32 an
/// instruction of the grammar's 60; 380 MB in memory). Measured (seed 0, the synthetic recipe):
/// 960 against 240, top-1 38.3% against 29.2% at 600 steps and 70.0% against 63.3% at 1200, with
/// a better correlation (at 240 the run fits its videos, final loss 0.81 at 2400 steps, before it
/// has learnt the colours); 1920 against 960, 74.2% against 70.0% at 1200 steps and 95.8%
/// against 87.5% at 1800, the colour confusions (orange and yellow, blue and purple) most of what
/// goes. `train --synthetic-videos` changes it.
pub const SYNTHETIC_TRAIN_VIDEOS: usize = 1920;

/// The two sets of defaults `train` knows, chosen by how the model starts; the data decides the
/// run's size (batch, steps, warmup, default architecture: the built-in synthetic videos get a run
/// of a few minutes on the software adapter, real video the official run's size).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Recipe {
    /// From random weights (CLIP's initialisation, `--model` or no `--init`): lr 1e-3 and 3e-4 for
    /// the text tower on the synthetic videos (5e-4 for both with data, CLIP's own rate for RN50
    /// from scratch), a learned logit scale, mild augmentation (RandomResizedCrop 0.8-1,
    /// brightness jitter 0.1).
    Scratch,
    /// Fine-tuning a CLIP-format checkpoint (`--init`), the official DecisionNCE run: lr 1e-5, logit
    /// scale 100, RandomResizedCrop 0.2-1 and brightness jitter 0.5.
    Official,
}

impl Recipe {
    /// Every recipe with its name, as checkpoints record it.
    pub const ALL: [Recipe; 2] = [Recipe::Scratch, Recipe::Official];

    /// The recipe for a model that starts from a checkpoint (`Official`) or from random weights
    /// (`Scratch`).
    pub fn for_start(from_checkpoint: bool) -> Recipe {
        if from_checkpoint { Recipe::Official } else { Recipe::Scratch }
    }

    pub fn name(self) -> &'static str {
        match self {
            Recipe::Scratch => "scratch",
            Recipe::Official => "official",
        }
    }

    /// The recipe named `name` (as [`Recipe::name`] gives it).
    pub fn by_name(name: &str) -> Option<Recipe> {
        Self::ALL.into_iter().find(|r| r.name() == name)
    }

    /// The architecture trained from scratch when none is given: the tiny model on the synthetic
    /// videos, RN50 on real data.
    pub fn model_name(has_data: bool) -> &'static str {
        if has_data { "rn50" } else { "tiny" }
    }

    /// The recipe's whole configuration for a run with data or on the synthetic videos, writing
    /// to `out`. The augmentation's resolution is the default model's input side;
    /// [`RunStart::model`]'s caller sets it to the model's.
    pub fn config(self, out: PathBuf, has_data: bool) -> TrainConfig {
        let scratch = self == Recipe::Scratch;
        let resolution =
            ClipConfig::by_name(Self::model_name(has_data)).map_or(224, |c| c.vision.image_resolution);
        let batch_size = if has_data { 1024 } else { 32 };
        TrainConfig {
            recipe: self,
            // From scratch P was the steadier on both sets. Real robot video (Meta-World, three
            // seeds, the same budget): 88.6% top-1 and 87.1% on the mirror test against T's
            // 77.0% and 85.8%, which ranged from 57.5% to 89.2% top-1. The synthetic videos at
            // 600 steps (seeds 0 and 1): the mirror test 100% and 95.0% against T's 98.3% and
            // 92.5%, the same correlation (+0.92-0.93) and a better top-5 (81-88% against 72%).
            variant: if scratch { Variant::P } else { Variant::T },
            baseline: None,
            batch_size,
            micro_batch: batch_size,
            // The synthetic run from random weights sits near chance for ~200 steps before it
            // learns the change (at 150 steps: correlation +0.31, mirror test 72.5%; at 600:
            // +0.92, 100%) and learns the colours last (seeds 0-2 with the CLIP loss and hard
            // negatives below, on 960 videos: top-1 38.3, 50.8, 25.8% at 600 steps; 70.0, 95.0,
            // 75.0% at 1200; 87.5, 98.3, 90.0% at 1800, the mirror test 98-100% on all three; on
            // the 1920 videos of the default, seed 0 74.2% at 1200 and 95.8% at 1800), so it runs
            // 1800, about ten minutes on the software adapter of a 2-core machine.
            steps: if has_data { 20_000 } else { 1800 },
            lr: match (self, has_data) {
                (Recipe::Official, _) => 1e-5,
                (Recipe::Scratch, true) => 5e-4,
                (Recipe::Scratch, false) => 1e-3,
            },
            // Measured on the synthetic videos only: a slower text tower follows progress better.
            text_lr: (scratch && !has_data).then_some(3e-4),
            min_lr: 0.0,
            warmup: if has_data { 1000 } else { 10 },
            adam: AdamConfig::default(),
            frames: 2,
            sampling: SamplingMode::Official,
            logit_scale: if scratch { LogitScale::Learned } else { LogitScale::Fixed(DEFAULT_LOGIT_SCALE) },
            augment: Augment {
                resolution,
                scale: (if scratch { 0.8 } else { 0.2 }, 1.0),
                brightness: if scratch { 0.1 } else { 0.5 },
                ..Augment::default()
            },
            out,
            save_every: 500,
            seed: 0,
            loader_threads: std::thread::available_parallelism().map(|n| n.get()).unwrap_or(2),
            truncate: false,
            reversed_negatives: false,
            // Measured on the synthetic videos (two seeds): the twin in every batch raises the
            // mirror test by 5 points; with data the pairs come from --mirror-pairs.
            mirror_pairs: if scratch && !has_data { synthetic_pairs() } else { Mirrors::none() },
            // Measured on the synthetic videos (P, 600 steps, seed 0): alone, neither moves the
            // colour (hard negatives 20.8% top-1 against 18.3%); together, on 960 videos, the CLIP
            // loss puts the colour into the frames' change and the hard negatives make the text
            // tell the colours apart: 38.3% top-1 at the same mirror test (the README's "What the
            // reward would need"). Real video keeps neither: the CLIP loss lost there, and its
            // batches of 12 hold every instruction already.
            hard_negatives: scratch && !has_data,
            aux_clip: if scratch && !has_data { 1.0 } else { 0.0 },
            synthetic_videos: (!has_data).then_some(SYNTHETIC_TRAIN_VIDEOS),
            negatives: crate::dist::Negatives::Local,
            // f32 needs no scaling (`train --precision f16` defaults to dynamic scaling).
            loss_scale: super::LossScale::None,
            precision: crate::dtype::Dtype::F32,
        }
    }

    /// The input side the recipe gives `model` trained from random weights, where it is not the
    /// model's own: 96 px for the tiny model from scratch with data. Measured on the Meta-World
    /// videos (96 px frames, DecisionNCE-P, 800 steps of 12, seeds 0-3): at 96 px a mean of
    /// 92.3% top-1 and 88.8% on the mirror test against 87.7% and 83.4% at 64 px, better on 3
    /// of the 4 seeds, for 1.5x the step time (the seeds' own spread, 76-100% on the mirror
    /// test, is larger than the gain).
    pub fn resolution(self, model: &ClipConfig, has_data: bool) -> Option<usize> {
        (self == Recipe::Scratch && has_data && *model == ClipConfig::tiny()).then_some(96)
    }

    /// What the recipe is for, in a few words (for the run's banner).
    pub fn about(self) -> &'static str {
        match self {
            Recipe::Scratch => "from random weights",
            Recipe::Official => "the official fine-tuning of a CLIP checkpoint",
        }
    }
}

/// The mirrored pairs of the built-in synthetic grammar.
fn synthetic_pairs() -> Mirrors {
    let texts: Vec<String> = Task::all().into_iter().map(|t| t.instruction()).collect();
    // The grammar pairs each instruction with one twin, so this cannot fail; none if it did.
    Mirrors::synthetic(&texts).unwrap_or_default()
}

/// The settings a recipe sets, as a run uses them (for the run's banner).
pub fn describe_settings(cfg: &TrainConfig) -> String {
    let text_lr = cfg.text_lr.map_or(String::new(), |t| format!(" (text tower {t:.1e})"));
    let mut extra = String::new();
    if cfg.reversed_negatives {
        extra.push_str(", reversed segments as negatives");
    }
    if cfg.aux_clip > 0.0 {
        extra.push_str(&format!(", auxiliary CLIP loss x{}", cfg.aux_clip));
    }
    if !cfg.mirror_pairs.is_empty() {
        extra.push_str(&format!(", {} mirrored pairs kept in one batch", cfg.mirror_pairs.pairs()));
    }
    if cfg.hard_negatives {
        extra.push_str(", batches packed with instructions one word apart");
    }
    extra.push_str(&format!(", loss scale {}, {} activations", cfg.loss_scale, cfg.precision));
    format!(
        "{} px input, lr {:.1e}{text_lr} after {} warmup steps, logit scale {}, crop scale {}-1, brightness {}, weight decay {}{extra}",
        cfg.augment.resolution,
        cfg.lr,
        cfg.warmup,
        cfg.logit_scale,
        cfg.augment.scale.0,
        cfg.augment.brightness,
        cfg.adam.weight_decay
    )
}

/// The stem activations a micro-batch may hold on the software adapter, whose device memory is
/// the host's: RN50 at 224 px with two frames gets 16 segments (3.2 MB each), the tiny model at 64
/// px its whole synthetic batch (32 KB each), so that one forward covers it instead of two.
const SOFTWARE_STEM_BYTES: u64 = 50 << 20;

/// The largest micro-batch whose biggest activation, the stem's [M*F, width/2, R/2, R/2], fits one
/// storage binding of `gpu` (on the software adapter also `SOFTWARE_STEM_BYTES`, to keep host
/// memory low), at most 256, and never more than the batch.
pub fn auto_micro_batch(gpu: &Gpu, vision: &VisionConfig, frames: usize, batch_size: usize) -> usize {
    let half = vision.image_resolution as u64 / 2;
    let per_segment = (4 * (vision.width / 2) as u64 * half * half * frames.max(1) as u64).max(1);
    let mut limit = gpu.limits().max_storage_buffer_binding_size;
    if gpu.is_software() {
        limit = limit.min(SOFTWARE_STEM_BYTES);
    }
    let fit = (limit / per_segment).max(1) as usize;
    fit.min(256).min(batch_size).max(1)
}

/// How a run is to start.
#[derive(Clone, Debug, Default)]
pub struct StartRequest {
    /// Continue the run in the folder (from its newest checkpoint, if it has one).
    pub resume: bool,
    /// Accept settings that differ from the checkpoint's (each is reported in the notes).
    pub allow_changes: bool,
    /// The micro-batch is `auto`: on resume, the run's recorded one is kept.
    pub auto_micro_batch: bool,
    /// Another process of this data-parallel run (rank 0) holds the folder's lock.
    pub follow_lock: bool,
}

/// A run folder opened for training: locked for this process, with the checkpoint to continue
/// from, if any.
pub struct RunStart {
    pub lock: RunLock,
    /// The checkpoint resumed from: its step, path and recorded state.
    pub checkpoint: Option<(u64, PathBuf, serde_json::Value)>,
    request: StartRequest,
    /// The micro-batch was recorded by the resumed run (so `auto` has been settled).
    micro_batch_recorded: bool,
}

impl RunStart {
    /// Locks `cfg.out` and finds where the run starts. Without `request.resume`, a folder that
    /// already holds a run is refused; with it, the newest checkpoint's settings must match `cfg`
    /// (and `model`, the architecture asked for, when known) unless changes are allowed. May
    /// adjust `cfg.micro_batch` (an `auto` micro-batch continues as recorded). Returns the
    /// notes to show the user.
    pub fn open(
        cfg: &mut TrainConfig,
        model: Option<&ClipConfig>,
        request: StartRequest,
    ) -> Result<(RunStart, Vec<String>)> {
        let lock = if request.follow_lock { RunLock::follow(&cfg.out)? } else { RunLock::acquire(&cfg.out)? };
        let mut notes = Vec::new();
        let point = if request.resume {
            run::resume_point(&cfg.out)?
        } else {
            run::refuse_existing_run(&cfg.out)?;
            None
        };
        let mut micro_batch_recorded = false;
        if let Some((step, path, state)) = &point {
            if request.auto_micro_batch
                && let Some(m) = state["micro_batch"].as_u64()
            {
                cfg.micro_batch = (m as usize).clamp(1, cfg.batch_size);
                micro_batch_recorded = true;
            }
            for change in run::check_resume(cfg, model, path, state, request.allow_changes)? {
                notes.push(format!("--resume-override: {change}"));
            }
            if let Some(recorded) = state["steps"].as_u64().filter(|&s| s != cfg.steps) {
                notes.push(format!(
                    "--steps {} where the run was started with {recorded}: the learning-rate schedule is \
                     spread over the new total from here on",
                    cfg.steps
                ));
            }
            notes.push(format!("resuming from step {step} (checkpoint {})", path.display()));
        } else if request.resume {
            notes.push(format!("--resume: no checkpoint in {} yet, starting from step 0", cfg.out.display()));
        }
        Ok((RunStart { lock, checkpoint: point, request, micro_batch_recorded }, notes))
    }

    /// The checkpoint to continue from.
    pub fn resume_from(&self) -> Option<&Path> {
        self.checkpoint.as_ref().map(|(_, p, _)| p.as_path())
    }

    /// What [`run::train`] needs to know about the resume.
    pub fn resume(&self) -> Option<Resume> {
        self.request.resume.then(|| Resume {
            checkpoint: self.resume_from().map(Path::to_path_buf),
            allow_changes: self.request.allow_changes,
        })
    }

    /// Whether `auto` still has to pick the micro-batch (nothing was recorded to continue with).
    pub fn needs_micro_batch(&self) -> bool {
        self.request.auto_micro_batch && !self.micro_batch_recorded
    }

    /// The model to train: the checkpoint's on resume (checked against `init`'s architecture when
    /// both are given), else `init`'s, else a fresh initialisation of `config` from `seed`.
    /// Returns the notes to show the user.
    pub fn model(
        &self,
        gpu: &Gpu,
        init: Option<&Path>,
        config: &ClipConfig,
        seed: u64,
    ) -> Result<(ClipModel, Vec<String>)> {
        let mut notes = Vec::new();
        let model = match (self.resume_from(), init) {
            // The newest checkpoint holds the model under CLIP names.
            (Some(path), None) => ClipModel::load(gpu, path)?,
            (Some(path), Some(init)) => {
                let (resumed, wanted) = (ClipModel::load(gpu, path)?, ClipModel::load(gpu, init)?);
                if resumed.config() != wanted.config() {
                    let change = format!(
                        "--init: {} in the checkpoint, {} in {}",
                        run::architecture(resumed.config()),
                        run::architecture(wanted.config()),
                        init.display()
                    );
                    if !self.request.allow_changes {
                        return Err(Error::invalid(
                            "resume",
                            format!(
                                "the model differs from the checkpoint's ({change}); pass --resume-override to continue anyway"
                            ),
                        ));
                    }
                    notes.push(format!("--resume-override: {change}"));
                }
                resumed
            }
            (None, Some(path)) => ClipModel::load(gpu, path)?,
            (None, None) => ClipModel::init(gpu, config, seed)?,
        };
        Ok((model, notes))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recipes_are_valid_and_differ_where_documented() {
        let scratch = Recipe::Scratch.config("a".into(), false);
        let official = Recipe::Official.config("b".into(), true);
        scratch.validate().unwrap();
        official.validate().unwrap();
        Recipe::Official.config("c".into(), false).validate().unwrap();
        Recipe::Scratch.config("d".into(), true).validate().unwrap();
        assert_eq!((scratch.batch_size, official.batch_size), (32, 1024));
        assert_eq!(
            (scratch.logit_scale, official.logit_scale),
            (LogitScale::Learned, LogitScale::Fixed(100.0))
        );
        assert_eq!((scratch.augment.scale.0, official.augment.scale.0), (0.8, 0.2));
        assert_eq!((scratch.lr, official.lr), (1e-3, 1e-5));
        assert_eq!((scratch.text_lr, official.text_lr), (Some(3e-4), None));
        assert_eq!(scratch.mirror_pairs.pairs(), 30, "the synthetic grammar's pairs");
        assert!(
            official.mirror_pairs.is_empty()
                && Recipe::Scratch.config("e".into(), true).mirror_pairs.is_empty()
        );
        assert!(!scratch.reversed_negatives && !official.reversed_negatives);
        // The synthetic run's hard negatives and auxiliary CLIP loss; neither with data.
        assert!(scratch.hard_negatives && !official.hard_negatives);
        assert_eq!((scratch.aux_clip, official.aux_clip), (1.0, 0.0));
        let real = Recipe::Scratch.config("f".into(), true);
        assert!(!real.hard_negatives && real.aux_clip == 0.0);
        assert_eq!((scratch.synthetic_videos, real.synthetic_videos), (Some(SYNTHETIC_TRAIN_VIDEOS), None));
        assert_eq!((scratch.variant, official.variant, real.variant), (Variant::P, Variant::T, Variant::P));
        assert_eq!((scratch.steps, official.steps, real.steps), (1800, 20_000, 20_000));
        assert_eq!(official.augment.resolution, 224, "RN50's input side");
        assert_eq!((Recipe::model_name(true), Recipe::model_name(false)), ("rn50", "tiny"));
        assert_eq!((Recipe::for_start(true), Recipe::for_start(false)), (Recipe::Official, Recipe::Scratch));
        for r in Recipe::ALL {
            assert_eq!(Recipe::by_name(r.name()), Some(r));
        }
        assert_eq!(Recipe::by_name("synthetic"), None);
    }

    #[test]
    fn the_tiny_model_from_scratch_with_data_sees_96_px() {
        let (tiny, rn50) = (ClipConfig::tiny(), ClipConfig::rn50());
        assert_eq!(Recipe::Scratch.resolution(&tiny, true), Some(96));
        assert_eq!(Recipe::Scratch.resolution(&tiny, false), None, "the synthetic videos are 64 px");
        assert_eq!(Recipe::Scratch.resolution(&rn50, true), None, "RN50 keeps its 224");
        assert_eq!(Recipe::Official.resolution(&tiny, true), None);
        let at96 = tiny.clone().with_resolution(96).unwrap();
        assert_eq!((at96.vision.image_resolution, at96.vision.grid()), (96, 3));
        assert_eq!(Recipe::Scratch.resolution(&at96, true), None, "only the stock tiny model gets it");
        for bad in [0, 16, 48, 100, 4096] {
            let e = tiny.clone().with_resolution(bad).unwrap_err().to_string();
            assert!(e.contains("--resolution") && e.contains(&bad.to_string()), "{bad}: {e}");
        }
    }

    #[test]
    fn text_layers_change_only_the_text_depth() {
        let tiny = ClipConfig::tiny();
        let deeper = tiny.clone().with_text_layers(4).unwrap();
        assert_eq!(deeper.text.layers, 4);
        assert_eq!(ClipConfig { text: tiny.text.clone(), ..deeper.clone() }, tiny);
        for bad in [0, 49] {
            let e = tiny.clone().with_text_layers(bad).unwrap_err().to_string();
            assert!(e.contains("--text-layers") && e.contains(&bad.to_string()), "{bad}: {e}");
        }
    }
}
