//! `decisionnce train`: DecisionNCE pretraining (on the built-in synthetic videos when no data is
//! given).

use crate::output::Progress;
use clap::Args;
use decisionnce::clip::config::ClipConfig;
use decisionnce::clip::model::ClipModel;
use decisionnce::clip::tokenizer::Tokenizer;
use decisionnce::data::Dataset;
use decisionnce::data::sampling::SamplingMode;
use decisionnce::data::synthetic::{SynthConfig, mirror_of};
use decisionnce::decisionnce::Variant;
use decisionnce::train::eval::{DEFAULT_FRAMES_PER_CLIP, VideoEval, evaluate_videos};
use decisionnce::train::run;
use decisionnce::train::start::{Recipe, RunStart, StartRequest, auto_micro_batch};
use decisionnce::{AdapterChoice, Error, Result};
use std::path::PathBuf;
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
    /// decisionnce-t, decisionnce-p or clip.
    #[arg(long, default_value = "decisionnce-t", value_parser = Variant::parse)]
    loss: Variant,
    /// Start from this CLIP-format checkpoint (.pth or .safetensors).
    #[arg(long, conflicts_with = "model")]
    init: Option<PathBuf>,
    /// Random initialisation of this architecture: tiny, rn50 or rn101 (default: tiny on synthetic data,
    /// rn50 with --data-root).
    #[arg(long)]
    model: Option<String>,
    /// Segments per step, each of a distinct instruction (default 1024 with data, 32 synthetic).
    #[arg(long)]
    batch_size: Option<usize>,
    /// Segments per forward pass (gradient caching), or `auto`.
    #[arg(long, default_value = "auto")]
    micro_batch: String,
    /// Optimizer steps (default 20000 with data, 150 synthetic).
    #[arg(long)]
    steps: Option<u64>,
    /// Peak learning rate (default 1e-5 with data, 1e-3 synthetic).
    #[arg(long)]
    lr: Option<f32>,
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
    /// Fixed logit scale (1 / temperature) of the contrastive loss (default 100 with data, the
    /// official value; 20 on synthetic data, where the encoders start from random weights).
    #[arg(long)]
    logit_scale: Option<f32>,
    /// Smallest crop area fraction of the RandomResizedCrop shared by a segment's frames
    /// (default 0.2 with data, the official value; 0.8 synthetic, whose objects are small).
    #[arg(long)]
    crop_scale: Option<f64>,
    /// Per-frame brightness jitter: factors uniform in [1 - b, 1 + b] (default 0.5 with data, the
    /// official value; 0.1 synthetic, where a lamp lighting the room is part of the task).
    #[arg(long)]
    brightness: Option<f32>,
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
    /// Held-out synthetic videos to evaluate on before and after training (without --data-root;
    /// 0 skips the evaluation).
    #[arg(long, default_value_t = 120)]
    eval_videos: usize,
    /// Data loader threads (default: the number of cores).
    #[arg(long)]
    threads: Option<usize>,
}

static STOP: AtomicBool = AtomicBool::new(false);

/// Prints notes from the library on stderr.
fn notes(lines: Vec<String>) {
    for line in lines {
        eprintln!("note: {line}");
    }
}

/// Runs `train`; an interrupted run exits 130 after its checkpoint, as interrupted programs do.
pub fn run(choice: AdapterChoice, args: TrainArgs) -> Result<ExitCode> {
    let synthetic = args.data_root.is_none();
    let recipe = Recipe::for_data(!synthetic);
    // The recipe's settings, then what the flags change.
    let mut cfg = recipe.config(args.out.clone());
    let auto = args.micro_batch == "auto";
    cfg.batch_size = args.batch_size.unwrap_or(cfg.batch_size);
    cfg.micro_batch = match args.micro_batch.as_str() {
        "auto" => cfg.batch_size,
        m => m.parse::<usize>().ok().filter(|&m| m > 0).ok_or_else(|| {
            Error::invalid("train", format!("--micro-batch must be a positive number or auto, got '{m}'"))
        })?,
    };
    let model_name = args.model.as_deref().unwrap_or(recipe.model_name());
    // The architecture --model names (with --init, the file's; known once it is read).
    let named_model = if args.init.is_none() { Some(ClipConfig::by_name(model_name)?) } else { None };
    if let Some(c) = &named_model {
        cfg.augment.resolution = c.vision.image_resolution;
    }
    cfg.variant = args.loss;
    cfg.steps = args.steps.unwrap_or(cfg.steps);
    cfg.lr = args.lr.unwrap_or(cfg.lr);
    cfg.warmup = args.warmup.unwrap_or(cfg.warmup);
    cfg.adam.weight_decay = args.weight_decay;
    cfg.adam.decoupled = args.adamw;
    cfg.adam.max_grad_norm = args.clip_grad;
    cfg.frames = args.frames;
    cfg.sampling = args.sampling;
    cfg.logit_scale = args.logit_scale.unwrap_or(cfg.logit_scale);
    cfg.augment.scale.0 = args.crop_scale.unwrap_or(cfg.augment.scale.0);
    cfg.augment.brightness = args.brightness.unwrap_or(cfg.augment.brightness);
    cfg.save_every = args.save_every;
    cfg.seed = args.seed;
    cfg.loader_threads = args.threads.unwrap_or(cfg.loader_threads);
    cfg.truncate = args.truncate;
    // Bad settings are reported before any work, and before the folder is touched.
    cfg.validate()?;
    if let Some(w) = args.warmup.filter(|&w| w > cfg.steps) {
        // A warmup past the end never reaches the peak lr: a slip when asked for (the default
        // warmup on a short trial run is left alone).
        return Err(Error::invalid(
            "train",
            format!("warmup (--warmup) must be at most the number of steps {}, got {w}", cfg.steps),
        ));
    }
    // One run per folder, from here to the end of the process.
    let request =
        StartRequest { resume: args.resume, allow_changes: args.resume_override, auto_micro_batch: auto };
    let (start, start_notes) = RunStart::open(&mut cfg, named_model.as_ref(), request)?;
    notes(start_notes);

    // Data next: a bad dataset is reported before any GPU work.
    let dataset = Arc::new(match (&args.data_root, &args.annotations) {
        (Some(root), Some(csv)) => Dataset::open_epic(root, csv)?,
        _ => Dataset::synthetic(&SynthConfig { videos: 240, frames: 16, size: 64, seed: args.seed })?,
    });
    dataset.require_instructions(cfg.batch_size)?;
    let truncated = run::check_instruction_lengths(&dataset, &Tokenizer::new()?, args.truncate)?;
    if truncated > 0 {
        eprintln!(
            "note: --truncate: {truncated} of {} instructions are longer than the text context and are cut",
            dataset.instructions().len()
        );
    }
    let gpu = crate::open_gpu(choice)?;
    let config = match named_model {
        Some(c) => c,
        None => ClipConfig::by_name(model_name)?,
    };
    let (model, model_notes) = start.model(&gpu, args.init.as_deref(), &config, args.seed)?;
    notes(model_notes);
    cfg.augment.resolution = model.config().vision.image_resolution;
    if start.needs_micro_batch() {
        cfg.micro_batch = auto_micro_batch(&gpu, &model.config().vision, cfg.frames, cfg.batch_size);
    }
    cfg.validate()?;
    let mut model = model;
    ctrlc::set_handler(|| {
        if STOP.swap(true, Ordering::SeqCst) {
            std::process::exit(130);
        }
        eprintln!(
            "\ninterrupted: finishing the current step and writing a checkpoint (Ctrl-C again to quit now)"
        );
    })
    .map_err(|e| Error::invalid("train", format!("installing the Ctrl-C handler: {e}")))?;

    // Held-out videos (a different seed) for the zero-shot evaluation before and after.
    let held_out = if synthetic && args.eval_videos > 0 {
        let cfg = SynthConfig { videos: args.eval_videos, frames: 16, size: 64, seed: args.seed + 1_000_003 };
        Some(Dataset::synthetic(&cfg)?)
    } else {
        None
    };
    let eval = |model: &mut ClipModel| -> Result<Option<VideoEval>> {
        let Some(set) = &held_out else { return Ok(None) };
        model.set_train(false);
        let report = evaluate_videos(model, set, DEFAULT_FRAMES_PER_CLIP, usize::MAX, mirror_of)?;
        Ok(Some(report))
    };
    let before = if start.resume_from().is_none() { eval(&mut model)? } else { None };
    eprintln!(
        "training {} on {} ({} clips, {} instructions): batch {} in micro-batches of {}, {} steps, lr {:.1e}, output {}",
        cfg.variant,
        dataset.name(),
        dataset.clips().len(),
        dataset.instructions().len(),
        cfg.batch_size,
        cfg.micro_batch,
        cfg.steps,
        cfg.lr,
        cfg.out.display()
    );
    let resume = start.resume();
    // A bar on a terminal; in a log, one line every 10 steps.
    let first = start.checkpoint.as_ref().map_or(0, |(step, _, _)| *step as usize);
    let mut progress = Progress::new("step", cfg.steps as usize).log_every(10).starting_at(first);
    let (mut model, summary) = run::train(model, dataset, &cfg, &start.lock, resume.as_ref(), &STOP, |r| {
        // Steps/s and the ETA come with the progress itself.
        progress.set_message(format!("loss {:.4}  lr {:.2e}  {:.0} frames/s", r.loss, r.lr, r.frames_per_s));
        progress.set(r.step as usize);
    })?;
    progress.finish();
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
    if let Some(after) = eval(&mut model)? {
        let show = |name: &str, r: &VideoEval| {
            outln!(
                "{name}: corr(t, cos(frame_t, instruction)) {:+.3} (positive in {:.0}% of {} clips); \
                 instruction beats its mirror in {:.1}% of {} clips; retrieval top-1 {:.1}% of {} instructions",
                r.progress_correlation,
                100.0 * r.positive_correlation,
                r.clips,
                100.0 * r.mirror_accuracy,
                r.mirror_clips,
                100.0 * r.retrieval_top1,
                r.instructions
            )
        };
        outln!("held-out synthetic videos, {DEFAULT_FRAMES_PER_CLIP} frames each:")?;
        if let Some(b) = &before {
            show("  before training", b)?;
        }
        show("  after training ", &after)?;
    }
    Ok(ExitCode::SUCCESS)
}
