//! `decisionnce train`: DecisionNCE pretraining (on the built-in synthetic videos when no data is
//! given).

use crate::output::Progress;
use crate::ranks::Ranks;
use clap::Args;
use decisionnce::clip::config::ClipConfig;
use decisionnce::clip::tokenizer::Tokenizer;
use decisionnce::data::Dataset;
use decisionnce::data::sampling::SamplingMode;
use decisionnce::data::synthetic::SynthConfig;
use decisionnce::decisionnce::baselines::{DEFAULT_GAMMA, DEFAULT_HIDDEN, DEFAULT_NEGATIVES};
use decisionnce::decisionnce::{Baseline, DEFAULT_LOGIT_SCALE, LogitScale, LossName, Variant};
use decisionnce::dist::{BUCKET_FLOATS, Negatives, Parallel};
use decisionnce::eval::{EvalConfig, EvalReport, Mirrors};
use decisionnce::plot::pictures::{EVAL_PNG, LOSS_PNG, StepPoint, evaluation_history, training_curves};
use decisionnce::train::start::{
    Recipe, RunStart, SYNTHETIC_TRAIN_VIDEOS, StartRequest, auto_micro_batch, describe_settings,
};
use decisionnce::train::{LossScale, run};
use decisionnce::{AdapterChoice, Dtype, Error, Result};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

#[derive(Args)]
pub struct TrainArgs {
    /// Frames root in the EPIC-KITCHENS layout; without it, the built-in synthetic videos.
    #[arg(long, requires = "annotations")]
    data_root: Option<PathBuf>,
    /// Annotation CSV (with --data-root).
    #[arg(long, requires = "data_root")]
    annotations: Option<PathBuf>,
    /// decisionnce-t, decisionnce-p or clip, or one of the paper's baselines: vip, liv, r3m (each
    /// with its own frames and sampling; see --gamma, --baseline-negatives, --l1-weight, --l2-weight).
    /// Default: the recipe's (decisionnce-p from scratch, decisionnce-t with --init).
    #[arg(long, value_parser = LossName::parse)]
    loss: Option<LossName>,
    #[command(flatten)]
    baseline: BaselineArgs,
    /// Start from this CLIP-format checkpoint (.pth or .safetensors); the defaults are then the
    /// official recipe's, without it the from-scratch recipe's.
    #[arg(long, conflicts_with = "model")]
    init: Option<PathBuf>,
    /// Random initialisation of this architecture: tiny, rn50 or rn101 (default: tiny on synthetic data,
    /// rn50 with --data-root).
    #[arg(long)]
    model: Option<String>,
    /// Input side in pixels of a model trained from random weights: a multiple of 32 (the
    /// ResNet's downsampling; its attention pool sees an R/32 x R/32 grid). Default: the recipe's,
    /// 96 for the tiny model from scratch with data (on real robot video it retrieved and told
    /// mirrored instructions apart better than at 64 on 3 of 4 seeds), else the model's own (tiny
    /// 64, rn50 and rn101 224). With --init, the checkpoint's.
    #[arg(long, conflicts_with = "init")]
    resolution: Option<usize>,
    /// Residual blocks of the text transformer of a model trained from random weights (default:
    /// the model's own, tiny 2, rn50 and rn101 12). With --init, the checkpoint's.
    #[arg(long, value_name = "N", conflicts_with = "init")]
    text_layers: Option<usize>,
    /// Segments per step, each of a distinct instruction (default 1024 with data, 32 synthetic).
    #[arg(long)]
    batch_size: Option<usize>,
    /// Segments per forward pass (gradient caching), or `auto`.
    #[arg(long, default_value = "auto")]
    micro_batch: String,
    /// Optimizer steps (default 20000 with data, 1800 synthetic).
    #[arg(long)]
    steps: Option<u64>,
    /// Peak learning rate (default: from scratch 1e-3 synthetic, 5e-4 with data; with --init 1e-5).
    #[arg(long)]
    lr: Option<f32>,
    /// Peak learning rate of the text tower, on the same schedule (default: 3e-4 from scratch on
    /// the synthetic videos, otherwise --lr's).
    #[arg(long)]
    text_lr: Option<f32>,
    /// Linear warmup steps (default 1000 with data, 10 synthetic).
    #[arg(long)]
    warmup: Option<u64>,
    /// L2 weight decay on weights of rank >= 2 that are not biases.
    #[arg(long, default_value_t = 1e-3)]
    weight_decay: f32,
    /// AdamW (decoupled decay) instead of Adam with L2.
    #[arg(long)]
    adamw: bool,
    /// Clip the global gradient norm to this value.
    #[arg(long)]
    clip_grad: Option<f32>,
    /// Frames per segment.
    #[arg(long, default_value_t = 2)]
    frames: usize,
    /// Frame sampling: official or paper.
    #[arg(long, default_value = "official", value_parser = SamplingMode::parse)]
    sampling: SamplingMode,
    /// Logit scale (1 / temperature) of the contrastive loss: a fixed number, or `learn` (CLIP's:
    /// exp of a trained parameter starting at ln(1 / 0.07), clamped at 100). Default: with --init
    /// 100, the official value; from scratch learn.
    #[arg(long, value_parser = LogitScale::parse)]
    logit_scale: Option<LogitScale>,
    /// Smallest crop area fraction of the RandomResizedCrop shared by a segment's frames
    /// (default: with --init 0.2, the official value; from scratch 0.8).
    #[arg(long)]
    crop_scale: Option<f64>,
    /// Per-frame brightness jitter: factors uniform in [1 - b, 1 + b] (default: with --init 0.5,
    /// the official value; from scratch 0.1).
    #[arg(long)]
    brightness: Option<f32>,
    /// Also contrast every segment played backwards, as a negative of every instruction, so an
    /// instruction must prefer its segment's direction of change over the opposite one (p and t).
    /// `--reversed-negatives` alone turns it on; `false` turns it off.
    #[arg(long, num_args = 0..=1, default_missing_value = "true", value_name = "BOOL")]
    reversed_negatives: Option<bool>,
    /// Weight of an auxiliary CLIP loss (the goal frame against its instruction) added to
    /// decisionnce-t's or -p's loss; 0 for none. Default: the recipe's (1 from scratch on the
    /// synthetic videos, else 0; 0 for the other losses).
    #[arg(long, value_name = "W")]
    aux_clip: Option<f32>,
    /// Mirrored instruction pairs ("open X","close X" per line, as `eval --mirrors` reads) that
    /// the sampler keeps in one batch, so each is a negative of the other; `none` for plain
    /// shuffling. Default: from scratch on the synthetic videos the grammar's own pairs, else none.
    #[arg(long, value_name = "CSV|none")]
    mirror_pairs: Option<PathBuf>,
    /// Pack each batch with clusters of instructions one word apart ("open the red box" with "open
    /// the blue box" and "close the red box"), so each is a negative of the others.
    /// `--hard-negatives` alone turns it on; `false` turns it off. Default: the recipe's.
    #[arg(long, num_args = 0..=1, default_missing_value = "true", value_name = "BOOL")]
    hard_negatives: Option<bool>,
    /// Without --data-root: how many built-in synthetic videos to train on (16 frames of 64 px,
    /// generated from --seed; about 0.2 MB each in memory) [default: 1920]
    #[arg(long, value_name = "N")]
    synthetic_videos: Option<usize>,
    /// Where checkpoints and metrics.jsonl go.
    #[arg(long, default_value = "runs/decisionnce")]
    out: PathBuf,
    /// Continue from the newest checkpoint in --out.
    #[arg(long)]
    resume: bool,
    /// With --resume: continue although settings differ from those the checkpoint records (each
    /// change is printed).
    #[arg(long, requires = "resume")]
    resume_override: bool,
    /// Cut instructions longer than the text context (77 tokens) instead of refusing the data.
    #[arg(long)]
    truncate: bool,
    /// Write a checkpoint every N steps (and always at the end).
    #[arg(long, default_value_t = 500)]
    save_every: u64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Held-out clips scored before, during (--eval-every) and after training: without data,
    /// synthetic videos made with another seed (default 120); with --eval-annotations, that many
    /// of its clips drawn at random (default all). 0 skips the evaluation.
    #[arg(long)]
    eval_videos: Option<usize>,
    /// Held-out annotation CSV over --data-root, scored as `eval` scores a dataset.
    #[arg(long, requires = "data_root")]
    eval_annotations: Option<PathBuf>,
    /// Mirrored instruction pairs of the held-out clips (as `eval --mirrors`; default: the
    /// --mirror-pairs file, when one is given).
    #[arg(long, requires = "eval_annotations")]
    eval_mirrors: Option<PathBuf>,
    /// Also score the held-out clips every N steps (eval.jsonl, eval.png).
    #[arg(long, value_parser = crate::flags::at_least_one)]
    eval_every: Option<usize>,
    /// Data loader threads (default: the number of cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Under MPI, what each rank's loss contrasts against: `local`, its own share of the batch
    /// (the official DDP run), or `global`, the whole batch (the embeddings all-gathered).
    #[arg(long, default_value = "local", value_parser = Negatives::parse)]
    negatives: Negatives,
    /// Loss scaling: `dynamic` (PyTorch's GradScaler: from 65536, halved and the update skipped on
    /// an inf or NaN gradient, doubled after 2000 good steps), a fixed scale > 0 (non-finite steps
    /// still skipped), or `none`. Default: none in f32, which needs no scaling; dynamic with
    /// `--precision f16`.
    #[arg(long, value_name = "dynamic|none|S", value_parser = LossScale::parse)]
    loss_scale: Option<LossScale>,
    /// The encoders' activations: f32, or f16 (mixed precision: f16 activations and weight
    /// copies, accumulation in f32; master weights, Adam's moments, BatchNorm's statistics, the
    /// loss and checkpoints in f32). f16 needs SHADER_F16 (see `info`).
    #[arg(long, default_value = "f32", value_parser = Dtype::parse)]
    precision: Dtype,
}

/// The baselines' settings, with the official values by default.
#[derive(Args)]
pub struct BaselineArgs {
    /// vip, liv: the discount.
    #[arg(long, default_value_t = DEFAULT_GAMMA)]
    gamma: f32,
    /// vip, liv, r3m: negatives from other clips (clip i meets clips i + 1 .. i + N of the batch).
    /// (`loss --variant` calls it --negatives; `train` keeps that name for the data-parallel choice.)
    #[arg(long, default_value_t = DEFAULT_NEGATIVES, value_name = "N")]
    baseline_negatives: usize,
    /// vip, r3m: weight of the mean L1 norm of the frame embeddings (default: vip 1e-3, its Ego4D
    /// config; r3m 1e-5; liv 0).
    #[arg(long)]
    l1_weight: Option<f32>,
    /// vip, r3m: weight of the mean L2 norm of the frame embeddings (defaults as --l1-weight's).
    #[arg(long)]
    l2_weight: Option<f32>,
    /// r3m: width of the language-reward head.
    #[arg(long, default_value_t = DEFAULT_HIDDEN)]
    r3m_hidden: usize,
}

impl BaselineArgs {
    /// The baseline of `--loss`, or `None` for the DecisionNCE losses and CLIP.
    pub fn baseline(&self, loss: LossName) -> Option<Baseline> {
        let LossName::Baseline(kind) = loss else { return None };
        let official = Baseline::official(kind);
        Some(Baseline {
            gamma: self.gamma,
            negatives: self.baseline_negatives,
            l1: self.l1_weight.unwrap_or(official.l1),
            l2: self.l2_weight.unwrap_or(official.l2),
            hidden: self.r3m_hidden,
            ..official
        })
    }
}

/// Sets `cfg` to train `loss`: its variant, or the baseline with its frames and sampling (then
/// --frames and --sampling must be left at their defaults, and the logit scale, which no
/// baseline uses, is fixed so that nothing is learned for it). The recipe's auxiliary CLIP loss
/// is dropped for the CLIP loss and the baselines, which refuse one.
pub fn set_loss(
    cfg: &mut run::TrainConfig,
    loss: LossName,
    baseline: &BaselineArgs,
    frames: usize,
    sampling: SamplingMode,
) -> Result<()> {
    cfg.frames = frames;
    cfg.sampling = sampling;
    cfg.baseline = baseline.baseline(loss);
    match (loss, cfg.baseline) {
        (LossName::Nce(v), _) => {
            cfg.variant = v;
            // The recipe's auxiliary CLIP loss goes with DecisionNCE's objectives only.
            if v == Variant::Clip {
                cfg.aux_clip = 0.0;
            }
        }
        (_, Some(b)) => {
            if frames != 2 || sampling != SamplingMode::Official {
                return Err(Error::invalid(
                    "train",
                    format!(
                        "--loss {} draws its own {} frames per clip ({}): leave --frames and --sampling out",
                        b.kind,
                        b.kind.frames(),
                        b.order()
                    ),
                ));
            }
            cfg.frames = b.kind.frames();
            cfg.sampling = b.kind.sampling();
            cfg.logit_scale = LogitScale::Fixed(DEFAULT_LOGIT_SCALE);
            cfg.aux_clip = 0.0;
        }
        (_, None) => {}
    }
    Ok(())
}

static STOP: AtomicBool = AtomicBool::new(false);

/// The held-out scores' log in a run's folder: one JSON line per evaluation, `step` and `report`.
pub const EVAL_LOG: &str = "eval.jsonl";
/// The folder in a run's folder that the last held-out evaluation's results go to.
pub const EVAL_DIR: &str = "eval";
/// Held-out synthetic videos by default, and the seed offset that keeps them apart from training.
const HELD_OUT_VIDEOS: usize = 120;
const HELD_OUT_SEED: u64 = 1_000_003;

/// The clips a run is scored on, and how.
struct HeldOut {
    dataset: Dataset,
    mirrors: Mirrors,
    config: EvalConfig,
    /// Synthetic videos of their own seed: their ids repeat the training videos' but not their
    /// frames, so they share nothing with the training clips.
    generated: bool,
}

/// The held-out flags make sense together: with data, held-out clips come only from
/// --eval-annotations; --eval-every needs held-out clips.
fn check_eval_flags(args: &TrainArgs) -> Result<()> {
    let asked = args.eval_videos.is_none_or(|n| n > 0);
    if args.data_root.is_some() && args.eval_annotations.is_none() && args.eval_videos.is_some_and(|n| n > 0)
    {
        return Err(Error::invalid(
            "train",
            "--eval-videos with --data-root counts held-out clips of --eval-annotations, which is missing",
        ));
    }
    let held_out = asked && (args.data_root.is_none() || args.eval_annotations.is_some());
    if args.eval_every.is_some() && !held_out {
        return Err(Error::invalid(
            "train",
            "--eval-every needs held-out clips: --eval-annotations with --data-root, --eval-videos above 0 without",
        ));
    }
    Ok(())
}

/// The --mirror-pairs file, unless the flag is absent or `none`.
fn mirror_pairs_file(args: &TrainArgs) -> Option<&PathBuf> {
    args.mirror_pairs.as_ref().filter(|p| !p.as_os_str().eq_ignore_ascii_case("none"))
}

/// The pairs the sampler keeps together: the --mirror-pairs file's, none for `none`, else the
/// recipe's.
fn mirror_pairs(args: &TrainArgs, recipe: Mirrors) -> Result<Mirrors> {
    match (&args.mirror_pairs, mirror_pairs_file(args)) {
        (_, Some(file)) => {
            crate::embed::exists(file)?;
            Mirrors::read(file)
        }
        (Some(_), None) => Ok(Mirrors::none()),
        (None, _) => Ok(recipe),
    }
}

fn held_out(args: &TrainArgs) -> Result<Option<HeldOut>> {
    let config = EvalConfig { seed: args.seed, truncate: args.truncate, ..EvalConfig::default() };
    match (&args.data_root, &args.eval_annotations) {
        _ if args.eval_videos == Some(0) => Ok(None),
        (Some(root), Some(csv)) => {
            let dataset = Dataset::open_epic(root, csv)?;
            let mirrors = match args.eval_mirrors.as_ref().or(mirror_pairs_file(args)) {
                Some(file) => {
                    crate::embed::exists(file)?;
                    crate::eval::read_mirrors(file, &dataset)?
                }
                None => Mirrors::none(),
            };
            Ok(Some(HeldOut {
                dataset,
                mirrors,
                config: EvalConfig { max_clips: args.eval_videos, ..config },
                generated: false,
            }))
        }
        (Some(_), None) => Ok(None),
        (None, _) => {
            let videos = args.eval_videos.unwrap_or(HELD_OUT_VIDEOS);
            let synth = SynthConfig { videos, frames: 16, size: 64, seed: args.seed + HELD_OUT_SEED };
            let dataset = Dataset::synthetic(&synth)?;
            let texts: Vec<&str> = dataset.instructions().iter().map(|i| i.text.as_str()).collect();
            let mirrors = Mirrors::synthetic(&texts)?;
            Ok(Some(HeldOut { dataset, mirrors, config, generated: true }))
        }
    }
}

/// A warning when held-out clips overlap training clips' frames (same video, overlapping frame
/// range): their scores then measure memory rather than generalisation. None without overlap.
fn shared_frames_note(train: &Dataset, held_out: &Dataset) -> Option<String> {
    let mut ranges: std::collections::HashMap<&str, Vec<(u32, u32)>> = std::collections::HashMap::new();
    for c in train.clips() {
        ranges.entry(c.video_id.as_str()).or_default().push((c.start_frame, c.stop_frame));
    }
    let overlapping: Vec<&str> = held_out
        .clips()
        .iter()
        .filter(|c| {
            ranges
                .get(c.video_id.as_str())
                .is_some_and(|rs| rs.iter().any(|&(a, b)| a <= c.stop_frame && c.start_frame <= b))
        })
        .map(|c| c.narration_id.as_str())
        .collect();
    let first = overlapping.first()?;
    Some(format!(
        "warning: {} of the {} held-out clips share frames with training clips (the first: {}): \
         their scores measure what was trained on, not what generalises; give held-out clips of \
         other videos",
        overlapping.len(),
        held_out.clips().len(),
        decisionnce::data::printable(first)
    ))
}

/// Appends a held-out evaluation to the log and redraws `eval.png` beside it.
fn record_eval(
    log: &Path,
    history: &mut Vec<(u64, EvalReport)>,
    step: u64,
    report: EvalReport,
) -> Result<()> {
    use std::io::Write;
    let line = serde_json::json!({ "step": step, "report": &report });
    let io = |source| Error::Io { path: log.display().to_string(), source };
    let mut f = std::fs::OpenOptions::new().create(true).append(true).open(log).map_err(io)?;
    writeln!(f, "{line}").map_err(io)?;
    history.push((step, report));
    evaluation_history(&log.with_file_name(EVAL_PNG), history)
}

/// Redraws `loss.png` from the run's `metrics.jsonl`.
fn plot_losses(dir: &Path) -> Result<()> {
    let points: Vec<StepPoint> = run::read_step_lines(&dir.join(run::METRICS_FILE))?
        .iter()
        .filter_map(|v| {
            Some(StepPoint { step: v["step"].as_u64()?, loss: v["loss"].as_f64()?, lr: v["lr"].as_f64()? })
        })
        .collect();
    if points.is_empty() {
        return Ok(());
    }
    training_curves(&dir.join(LOSS_PNG), &points)
}

/// A held-out report on one line, for the evaluations during training.
fn one_line(r: &EvalReport) -> String {
    let mirror = r.mirror_accuracy.map_or(String::new(), |m| format!(", beats its mirror {:.1}%", 100.0 * m));
    let twins = r.mirror_text_cosine.map_or(String::new(), |c| format!(", cos(psi(l), psi(twin)) {c:.3}"));
    format!(
        "corr(t, c_t) Pearson {:+.3} Spearman {:+.3}{mirror}{twins}, retrieval top-1 {:.1}% top-5 {:.1}% mean rank {:.2}",
        r.pearson,
        r.spearman,
        100.0 * r.top1,
        100.0 * r.top5,
        r.mean_rank
    )
}

/// Prints notes from the library on stderr.
fn notes(lines: Vec<String>) {
    for line in lines {
        eprintln!("note: {line}");
    }
}

/// The recipe of the run: the official one with --init, the from-scratch one with --model; on
/// --resume with neither, the one the newest checkpoint records (a checkpoint that cannot be read
/// is reported when the run opens).
fn choose_recipe(args: &TrainArgs) -> Recipe {
    let recorded = || {
        let (_, _, state) = run::resume_point(&args.out).ok()??;
        Recipe::by_name(state["recipe"].as_str()?)
    };
    match (&args.init, &args.model) {
        (None, None) if args.resume => recorded().unwrap_or(Recipe::Scratch),
        (init, _) => Recipe::for_start(init.is_some()),
    }
}

/// Runs `train`; an interrupted run exits 130 after its checkpoint, as interrupted programs do.
/// Under MPI every rank runs it; an error on one stops them all.
pub fn run(choice: AdapterChoice, args: TrainArgs) -> Result<ExitCode> {
    let ranks = Ranks::start()?;
    let result = run_ranked(&ranks, choice, args);
    ranks.finish(result)
}

fn run_ranked(ranks: &Ranks, choice: AdapterChoice, args: TrainArgs) -> Result<ExitCode> {
    let lead = ranks.lead();
    let group = ranks.group();
    let synthetic = args.data_root.is_none();
    let recipe = choose_recipe(&args);
    // The recipe's settings, then what the flags change.
    let mut cfg = recipe.config(args.out.clone(), !synthetic);
    let auto = args.micro_batch == "auto";
    cfg.batch_size = args.batch_size.unwrap_or(cfg.batch_size);
    cfg.micro_batch = match args.micro_batch.as_str() {
        "auto" => cfg.batch_size,
        m => m.parse::<usize>().ok().filter(|&m| m > 0).ok_or_else(|| {
            Error::invalid("train", format!("--micro-batch must be a positive number or auto, got '{m}'"))
        })?,
    };
    let model_name = args.model.as_deref().unwrap_or(Recipe::model_name(!synthetic));
    // The architecture --model names (with --init, the file's; known once it is read).
    let named_model = match &args.init {
        None => {
            let mut c = ClipConfig::by_name(model_name)?;
            if let Some(layers) = args.text_layers {
                c = c.with_text_layers(layers)?;
            }
            let resolution = args.resolution.or_else(|| recipe.resolution(&c, !synthetic));
            Some(match resolution {
                Some(r) => c.with_resolution(r)?,
                None => c,
            })
        }
        Some(_) => None,
    };
    if let Some(c) = &named_model {
        cfg.augment.resolution = c.vision.image_resolution;
    }
    cfg.steps = args.steps.unwrap_or(cfg.steps);
    cfg.lr = args.lr.unwrap_or(cfg.lr);
    cfg.text_lr = args.text_lr.or(cfg.text_lr);
    cfg.warmup = args.warmup.unwrap_or(cfg.warmup);
    cfg.adam.weight_decay = args.weight_decay;
    cfg.adam.decoupled = args.adamw;
    cfg.adam.max_grad_norm = args.clip_grad;
    if let Some(scale) = args.logit_scale {
        cfg.logit_scale = scale;
    }
    let loss = args.loss.unwrap_or(LossName::Nce(cfg.variant));
    set_loss(&mut cfg, loss, &args.baseline, args.frames, args.sampling)?;
    if args.logit_scale.is_some() && cfg.baseline.is_some() {
        return Err(Error::invalid("train", format!("--logit-scale is not used by --loss {loss}")));
    }
    cfg.augment.scale.0 = args.crop_scale.unwrap_or(cfg.augment.scale.0);
    cfg.augment.brightness = args.brightness.unwrap_or(cfg.augment.brightness);
    cfg.save_every = args.save_every;
    cfg.seed = args.seed;
    cfg.loader_threads = args.threads.unwrap_or(cfg.loader_threads);
    cfg.truncate = args.truncate;
    cfg.reversed_negatives = args.reversed_negatives.unwrap_or(cfg.reversed_negatives);
    cfg.hard_negatives = args.hard_negatives.unwrap_or(cfg.hard_negatives);
    cfg.negatives = args.negatives;
    cfg.aux_clip = args.aux_clip.unwrap_or(cfg.aux_clip);
    if let Some(n) = args.synthetic_videos {
        if !synthetic {
            return Err(Error::invalid(
                "train",
                "--synthetic-videos sizes the built-in videos; with --data-root the data is yours",
            ));
        }
        cfg.synthetic_videos = Some(n);
    }
    cfg.precision = args.precision;
    // f16 gradients underflow without scaling; f32 ones do not need it.
    let default_scale = if cfg.precision == Dtype::F16 { LossScale::dynamic() } else { cfg.loss_scale };
    cfg.loss_scale = args.loss_scale.unwrap_or(default_scale);
    cfg.mirror_pairs = mirror_pairs(&args, std::mem::take(&mut cfg.mirror_pairs))?;
    // Bad settings are reported before any work, and before the folder is touched.
    cfg.validate()?;
    check_eval_flags(&args)?;
    if let Some(w) = args.warmup.filter(|&w| w > cfg.steps) {
        // A warmup past the end never reaches the peak lr: a slip when asked for (the default
        // warmup on a short trial run is left alone).
        return Err(Error::invalid(
            "train",
            format!("warmup (--warmup) must be at most the number of steps {}, got {w}", cfg.steps),
        ));
    }
    // One run per folder, from here to the end of the process.
    // Rank 0 locks the folder, then the others follow it.
    let request = |follow_lock| StartRequest {
        resume: args.resume,
        allow_changes: args.resume_override,
        auto_micro_batch: auto,
        follow_lock,
    };
    let opened =
        if lead { Some(RunStart::open(&mut cfg, named_model.as_ref(), request(false))?) } else { None };
    group.barrier()?;
    let (start, start_notes) = match opened {
        Some(o) => o,
        None => RunStart::open(&mut cfg, named_model.as_ref(), request(true))?,
    };
    group.barrier()?;
    if lead {
        notes(start_notes);
    }

    // Data next: a bad dataset is reported before any GPU work.
    let dataset = Arc::new(match (&args.data_root, &args.annotations) {
        (Some(root), Some(csv)) => Dataset::open_epic(root, csv)?,
        _ => Dataset::synthetic(&SynthConfig {
            videos: cfg.synthetic_videos.unwrap_or(SYNTHETIC_TRAIN_VIDEOS),
            frames: 16,
            size: 64,
            seed: args.seed,
        })?,
    });
    dataset.require_instructions(cfg.batch_size)?;
    let tokenizer = Tokenizer::new()?;
    let truncated = run::check_instruction_lengths(&dataset, &tokenizer, args.truncate)?;
    if truncated > 0 && lead {
        eprintln!(
            "note: --truncate: {truncated} of {} instructions are longer than the text context and are cut",
            dataset.instructions().len()
        );
    }
    // The held-out clips too, before any GPU work (scored by rank 0 alone).
    let held_out = if lead { held_out(&args)? } else { None };
    if let Some(h) = &held_out {
        run::check_instruction_lengths(&h.dataset, &tokenizer, args.truncate)?;
        if let Some(note) = shared_frames_note(&dataset, &h.dataset).filter(|_| !h.generated) {
            eprintln!("{note}");
        }
    }
    let gpu = crate::open_gpu(ranks.adapter(choice))?;
    let config = match named_model {
        Some(c) => c,
        None => ClipConfig::by_name(model_name)?,
    };
    let (model, model_notes) = start.model(&gpu, args.init.as_deref(), &config, args.seed)?;
    if lead {
        notes(model_notes);
    }
    cfg.augment.resolution = model.config().vision.image_resolution;
    if start.needs_micro_batch() {
        cfg.micro_batch = auto_micro_batch(&gpu, &model.config().vision, cfg.frames, cfg.batch_size);
    }
    cfg.validate()?;
    ctrlc::set_handler(|| {
        if STOP.swap(true, Ordering::SeqCst) {
            std::process::exit(130);
        }
        eprintln!(
            "\ninterrupted: finishing the current step and writing a checkpoint (a second Ctrl-C or SIGTERM quits now)"
        );
    })
    .map_err(|e| Error::invalid("train", format!("installing the Ctrl-C handler: {e}")))?;

    let mut model = model;
    // The held-out scores so far (step 0: before training), from eval.jsonl on a resume.
    let eval_log = cfg.out.join(EVAL_LOG);
    let first = start.checkpoint.as_ref().map_or(0, |(step, _, _)| *step);
    let mut history: Vec<(u64, EvalReport)> = Vec::new();
    if let Some(h) = &held_out {
        if start.resume_from().is_some() {
            run::truncate_metrics(&eval_log, first)?;
            for line in run::read_step_lines(&eval_log)? {
                if let (Some(step), Ok(report)) =
                    (line["step"].as_u64(), serde_json::from_value(line["report"].clone()))
                {
                    history.push((step, report));
                }
            }
        } else {
            model.set_train(false);
            let scores = crate::eval::score(&model, &h.dataset, &h.config, &h.mirrors)?;
            std::fs::create_dir_all(&cfg.out)
                .map_err(|source| Error::Io { path: cfg.out.display().to_string(), source })?;
            record_eval(&eval_log, &mut history, 0, scores.report())?;
        }
    }
    if group.size() > 1 {
        // Every rank names its adapter: a wrong GPU assignment shows at once.
        eprintln!("{}: {}", group.describe(), gpu.adapter_description());
    }
    if lead {
        eprintln!(
            "training {} on {} ({} clips, {} instructions): batch {} in micro-batches of {}, {} steps, output {}",
            cfg.loss_name(),
            dataset.name(),
            dataset.clips().len(),
            dataset.instructions().len(),
            cfg.batch_size,
            cfg.micro_batch,
            cfg.steps,
            cfg.out.display()
        );
        eprintln!("recipe {} ({}): {}", cfg.recipe.name(), cfg.recipe.about(), describe_settings(&cfg));
        eprintln!("model {}", run::architecture(model.config()));
        if group.size() > 1 {
            eprintln!(
                "data-parallel over {} ranks: {} segments each, {} negatives",
                group.size(),
                cfg.batch_size / group.size(),
                args.negatives.name()
            );
        }
    }
    let resume = start.resume();
    // A bar on a terminal; in a log, one line every 10 steps.
    let mut progress = Progress::new("step", cfg.steps as usize).log_every(10).starting_at(first as usize);
    let steps = cfg.steps;
    let out = cfg.out.clone();
    // The steps after which the held-out set is scored (the hook below uses the model there).
    let evaluates = |step: u64| {
        held_out.is_some()
            && args.eval_every.is_some_and(|every| step.is_multiple_of(every as u64) && step < steps)
    };
    let par = Parallel { group, negatives: cfg.negatives, bucket_floats: BUCKET_FLOATS };
    let lock = &start.lock;
    let train = run::train_parallel(
        model,
        dataset,
        &cfg,
        lock,
        resume.as_ref(),
        &STOP,
        &par,
        evaluates,
        |r, model| {
            if !lead {
                return Ok(());
            }
            // Steps/s and the ETA come with the progress itself.
            progress
                .set_message(format!("loss {:.4}  lr {:.2e}  {:.0} frames/s", r.loss, r.lr, r.frames_per_s));
            progress.set(r.step as usize);
            if r.saved {
                plot_losses(&out)?;
            }
            if let Some(h) = &held_out
                && evaluates(r.step)
            {
                model.set_train(false);
                let report =
                    decisionnce::eval::evaluate(model, &h.dataset, &h.config, &h.mirrors, |_, _| {})?
                        .report();
                progress.suspend(|| outln!("step {}: held-out {}", r.step, one_line(&report)))?;
                record_eval(&eval_log, &mut history, r.step, report)?;
            }
            Ok(())
        },
    );
    let (mut model, summary) = train?;
    if !lead {
        return Ok(if summary.interrupted { ExitCode::from(130) } else { ExitCode::SUCCESS });
    }
    progress.finish();
    if summary.steps_done > 0 {
        plot_losses(&cfg.out)?;
    }
    if let Some(path) = &summary.checkpoint {
        outln!("checkpoint: {}", path.display())?;
    }
    if summary.interrupted {
        outln!("stopped at step {} by Ctrl-C; continue with --resume", summary.steps_done)?;
        // An interrupted program exits 130 (128 + SIGINT), after its checkpoint and its lock.
        return Ok(ExitCode::from(130));
    }
    if let Some(loss) = summary.last_loss {
        outln!("final loss: {loss:.4} after {} steps", summary.steps_done)?;
    }
    if let Some(scale) = summary.logit_scale {
        outln!("learned logit scale: {scale:.2}")?;
    }
    if let Some(s) = summary.loss_scaler {
        outln!(
            "loss scale: {} at the end, {} of {} steps skipped for a non-finite gradient",
            s.scale,
            s.skipped_steps,
            summary.steps_done
        )?;
    }
    if let Some(h) = &held_out {
        model.set_train(false);
        let scores = crate::eval::score(&model, &h.dataset, &h.config, &h.mirrors)?;
        let after = scores.report();
        let dir = cfg.out.join(EVAL_DIR);
        let about = serde_json::json!({
            "checkpoint": summary.checkpoint.as_ref().map(|p| p.display().to_string()),
            "step": summary.steps_done,
            "model": model.config().name(),
            "held_out": h.dataset.name(),
            "mirrors": match &args.eval_mirrors {
                Some(p) => p.display().to_string(),
                None if synthetic => "the synthetic grammar's pairs".to_string(),
                None => "none".to_string(),
            },
            "settings": {
                "videos": h.config.max_clips,
                "frames_per_video": h.config.frames_per_clip,
                "seed": h.config.seed,
                "batch_size": h.config.batch_size,
                "truncate": h.config.truncate,
            },
        });
        crate::eval::write_results(&dir, &scores, about)?;
        if history.last().is_none_or(|(step, _)| *step < summary.steps_done) {
            record_eval(&eval_log, &mut history, summary.steps_done, after.clone())?;
        }
        outln!("held-out {}:", h.dataset.name())?;
        let mut columns = Vec::new();
        if let Some((_, before)) = history.iter().find(|(step, _)| *step == 0) {
            columns.push(("before training", before));
        }
        columns.push(("after training", &after));
        crate::eval::print_table(&columns)?;
        outln!(
            "evaluation: {} (eval.json, per_clip.csv, pictures); {}",
            dir.display(),
            cfg.out.join(EVAL_PNG).display()
        )?;
    }
    Ok(ExitCode::SUCCESS)
}
