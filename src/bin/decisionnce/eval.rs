//! `decisionnce eval`: a checkpoint scored zero-shot on annotated videos (see
//! `decisionnce::eval` for every measure), written as `eval.json`, `per_clip.csv`,
//! `total_reward.safetensors` and three pictures, with a short table on standard output.

use crate::flags::{at_least_one, at_least_two};
use crate::output::Progress;
use clap::Args;
use decisionnce::clip::model::ClipModel;
use decisionnce::data::Dataset;
use decisionnce::eval::{DEFAULT_FRAMES_PER_CLIP, EvalConfig, EvalReport, Mirrors, Scores, TOP_K, evaluate};
use decisionnce::io::{refuse_overwrite_input, write_atomic, write_f32};
use decisionnce::plot::pictures::evaluation_pictures;
use decisionnce::{AdapterChoice, Error, Result};
use std::path::{Path, PathBuf};

#[derive(Args)]
pub struct EvalArgs {
    /// CLIP checkpoint: safetensors or PyTorch .pth (plain, or nested as DecisionNCE releases).
    #[arg(long)]
    checkpoint: PathBuf,
    /// Frames root in the EPIC-KITCHENS layout.
    #[arg(long)]
    data_root: PathBuf,
    /// Annotation CSV: the clips to score.
    #[arg(long)]
    annotations: PathBuf,
    /// Score this many clips drawn at random (seeded by --seed) instead of every clip.
    #[arg(long, value_parser = at_least_one)]
    videos: Option<usize>,
    /// Frames scored per clip, evenly spaced from its first frame to its last (at least 2).
    #[arg(long, default_value_t = DEFAULT_FRAMES_PER_CLIP, value_parser = at_least_two)]
    frames_per_video: usize,
    /// CSV of instruction pairs that undo each other, one "instruction,its mirror" per line
    /// (`synth` writes one as mirrors.csv); enables the mirror test.
    #[arg(long)]
    mirrors: Option<PathBuf>,
    /// Seeds the choice of clips (--videos), the first-frame draws and the pictured clips.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Frames per forward pass of the image tower (and instructions per pass of the text tower).
    #[arg(long, default_value_t = 32, value_parser = at_least_one)]
    batch_size: usize,
    /// Cut instructions longer than the text context (77 tokens) instead of failing.
    #[arg(long)]
    truncate: bool,
    /// Folder for the results (created if missing; earlier results of the same names are replaced).
    #[arg(long)]
    out: PathBuf,
}

pub const EVAL_JSON: &str = "eval.json";
pub const PER_CLIP_CSV: &str = "per_clip.csv";
pub const TOTALS_FILE: &str = "total_reward.safetensors";

/// Every file an evaluation writes into its folder.
pub fn output_names() -> [&'static str; 6] {
    use decisionnce::plot::pictures::{HEATMAP_PNG, HISTOGRAM_PNG, REWARD_CURVES_PNG};
    [EVAL_JSON, PER_CLIP_CSV, TOTALS_FILE, REWARD_CURVES_PNG, HEATMAP_PNG, HISTOGRAM_PNG]
}

/// Refuses an output folder where a result would replace one of `inputs`.
pub fn refuse_inputs(dir: &Path, inputs: &[&Path]) -> Result<()> {
    for name in output_names() {
        refuse_overwrite_input(&dir.join(name), inputs, "eval")?;
    }
    Ok(())
}

/// The mirror pairs of `file`, which must name at least one instruction of `dataset`.
pub fn read_mirrors(file: &Path, dataset: &Dataset) -> Result<Mirrors> {
    let mirrors = Mirrors::read(file)?;
    let used = dataset.instructions().iter().filter(|i| mirrors.of(&i.text).is_some()).count();
    if used == 0 {
        return Err(Error::invalid(
            "eval",
            format!(
                "{}: none of its {} pairs names an instruction of {} (compare the spelling with the annotations)",
                file.display(),
                mirrors.pairs(),
                dataset.name()
            ),
        ));
    }
    Ok(mirrors)
}

/// Scores `model` on `dataset` with a progress bar.
pub fn score(model: &ClipModel, dataset: &Dataset, cfg: &EvalConfig, mirrors: &Mirrors) -> Result<Scores> {
    let total = cfg.max_clips.map_or(dataset.clips().len(), |n| n.min(dataset.clips().len()));
    let mut progress = Progress::new("scoring clips", total);
    let scores = evaluate(model, dataset, cfg, mirrors, |done, _| progress.set(done));
    progress.finish();
    scores
}

/// Writes an evaluation's results into `dir`: `eval.json` (`about`, with the settings, and the
/// report), `per_clip.csv`, `total_reward.safetensors` ([clips, instructions], the instructions
/// and narration ids in its metadata) and the pictures. Returns the paths written.
pub fn write_results(dir: &Path, scores: &Scores, mut about: serde_json::Value) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).map_err(|source| Error::Io { path: dir.display().to_string(), source })?;
    let report = scores.report();
    about["report"] = serde_json::to_value(&report)
        .map_err(|e| Error::invalid("eval", format!("the report as JSON: {e}")))?;
    let json = serde_json::to_string_pretty(&about)
        .map_err(|e| Error::invalid("eval", format!("the report as JSON: {e}")))?;
    let mut written = Vec::new();
    let mut put = |name: &str, bytes: &[u8]| -> Result<()> {
        let path = dir.join(name);
        write_atomic(&path, bytes)?;
        written.push(path);
        Ok(())
    };
    put(EVAL_JSON, format!("{json}\n").as_bytes())?;
    put(PER_CLIP_CSV, scores.per_clip_csv().as_bytes())?;
    let totals = dir.join(TOTALS_FILE);
    let shape = [scores.clips.len(), scores.instructions.len()];
    let names = serde_json::json!(scores.instructions).to_string();
    let clips =
        serde_json::json!(scores.clips.iter().map(|c| &c.clip.narration_id).collect::<Vec<_>>()).to_string();
    write_f32(
        &totals,
        &[("total_reward", &shape, &scores.totals)],
        &[("instructions", &names), ("clips", &clips)],
    )?;
    written.push(totals);
    written.extend(evaluation_pictures(dir, scores)?);
    Ok(written)
}

fn percent(x: f64) -> String {
    format!("{:.1}%", 100.0 * x)
}

/// Prints `columns` of reports side by side as a table.
pub fn print_table(columns: &[(&str, &EvalReport)]) -> Result<()> {
    let Some((_, first)) = columns.first() else { return Ok(()) };
    let row = |label: &str, cell: &dyn Fn(&EvalReport) -> String| -> Result<()> {
        let cells: Vec<String> = columns.iter().map(|(_, r)| format!("{:>16}", cell(r))).collect();
        outln!("  {label:<52}{}", cells.join(""))
    };
    let head: Vec<String> = columns.iter().map(|(name, _)| format!("{name:>16}")).collect();
    outln!(
        "  {:<52}{}",
        format!(
            "{} clips, up to {} frames each, {} instructions",
            first.clips, first.frames_per_clip, first.instructions
        ),
        head.join("")
    )?;
    row("mean corr(t, c_t), own instruction: Pearson", &|r| format!("{:+.3}", r.pearson))?;
    row("                                    Spearman", &|r| format!("{:+.3}", r.spearman))?;
    row("clips with a positive Pearson correlation", &|r| percent(r.positive_pearson))?;
    if first.goal_pearson.is_some() {
        row("vision only: corr(t, cos(phi(o_t), phi(o_last)))", &|r| {
            r.goal_pearson.map_or("-".into(), |c| format!("{c:+.3}"))
        })?;
    }
    row("retrieval by total reward: top-1", &|r| percent(r.top1))?;
    row(&format!("                           top-{TOP_K}"), &|r| percent(r.top5))?;
    let chance = (first.instructions as f64 + 1.0) / 2.0;
    row(&format!("                           mean rank (chance {chance:.1})"), &|r| {
        format!("{:.2}", r.mean_rank)
    })?;
    if first.mirror_clips > 0 {
        row(&format!("own instruction beats its mirror ({} clips)", first.mirror_clips), &|r| {
            r.mirror_accuracy.map_or("-".into(), percent)
        })?;
    }
    if first.mirror_text_cosine.is_some() {
        row("mirrored instructions: cos(psi(l), psi(twin))", &|r| {
            r.mirror_text_cosine.map_or("-".into(), |c| format!("{c:.3}"))
        })?;
    }
    if let Some(f) = &first.first_frame {
        let label = format!("first frames ({} clips x {}): phi(o_1) similarity", f.sample, f.samplings);
        let cell = |m: f64, s: f64| format!("{m:.3} +- {s:.3}");
        row(&label, &|r| r.first_frame.map_or("-".into(), |f| cell(f.similarity, f.similarity_std)))?;
        row("                     similarity to psi(mean l)", &|r| {
            r.first_frame.map_or("-".into(), |f| cell(f.to_language, f.to_language_std))
        })?;
    }
    if first.skipped_clips > 0 {
        outln!("  ({} clips skipped: shorter than 2 frames or no readable frame)", first.skipped_clips)?;
    }
    Ok(())
}

pub fn run(choice: AdapterChoice, args: EvalArgs) -> Result<()> {
    let cfg = EvalConfig {
        frames_per_clip: args.frames_per_video,
        max_clips: args.videos,
        seed: args.seed,
        batch_size: args.batch_size,
        truncate: args.truncate,
        ..EvalConfig::default()
    };
    cfg.validate()?;
    // Inputs first, all before any GPU work.
    crate::embed::exists(&args.checkpoint)?;
    let dataset = Dataset::open_epic(&args.data_root, &args.annotations)?;
    let mirrors = match &args.mirrors {
        Some(file) => {
            crate::embed::exists(file)?;
            read_mirrors(file, &dataset)?
        }
        None => Mirrors::none(),
    };
    let mut inputs = vec![args.checkpoint.as_path(), args.annotations.as_path()];
    inputs.extend(args.mirrors.as_deref());
    refuse_inputs(&args.out, &inputs)?;
    let (gpu, mut model) = crate::embed::load(choice, &args.checkpoint, decisionnce::Dtype::F32)?;
    model.set_train(false);
    eprintln!(
        "scoring {} on {} ({} clips, {} instructions), {} frames per clip",
        args.checkpoint.display(),
        dataset.name(),
        cfg.max_clips.map_or(dataset.clips().len(), |n| n.min(dataset.clips().len())),
        dataset.instructions().len(),
        cfg.frames_per_clip
    );
    let scores = score(&model, &dataset, &cfg, &mirrors)?;
    let path = |p: &Path| p.display().to_string();
    let about = serde_json::json!({
        "checkpoint": path(&args.checkpoint),
        "model": model.config().name(),
        "data_root": path(&args.data_root),
        "annotations": path(&args.annotations),
        "mirrors": args.mirrors.as_deref().map(path),
        "adapter": gpu.adapter_description(),
        "settings": {
            "videos": args.videos,
            "frames_per_video": cfg.frames_per_clip,
            "seed": cfg.seed,
            "batch_size": cfg.batch_size,
            "truncate": cfg.truncate,
        },
        "dataset": { "clips": dataset.clips().len(), "instructions": dataset.instructions().len() },
    });
    let written = write_results(&args.out, &scores, about)?;
    print_table(&[("", &scores.report())])?;
    let names: Vec<String> = written
        .iter()
        .map(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default())
        .collect();
    outln!("wrote {}: {}", args.out.display(), names.join(", "))
}
