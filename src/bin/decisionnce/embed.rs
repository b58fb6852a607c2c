//! `decisionnce embed` (CLIP features of texts and images) and `decisionnce reward` (the zero-shot
//! reward of a frame sequence for an instruction).

use crate::output::Progress;
use clap::Args;
use decisionnce::clip::{ClipModel, StateDict, preprocess_file};
use decisionnce::decisionnce::zero_shot_rewards;
use decisionnce::eval::features::{image_features, text_features};
use decisionnce::io::{TensorFile, refuse_overwrite_input, write_f32};
use decisionnce::plot::pictures::reward_sequence;
use decisionnce::{AdapterChoice, Error, Gpu, Result, Tensor};
use std::path::{Path, PathBuf};

#[derive(Args)]
pub struct EmbedArgs {
    /// CLIP checkpoint: safetensors or PyTorch .pth (plain, or nested as DecisionNCE releases).
    #[arg(long)]
    checkpoint: PathBuf,
    /// A text to embed (repeatable); rows of `text` in the order given.
    #[arg(long)]
    text: Vec<String>,
    /// An image file to embed (repeatable), preprocessed as CLIP does; rows of `image` in the
    /// order given, before the rows from --pixels.
    #[arg(long)]
    image: Vec<PathBuf>,
    /// safetensors file with one tensor `pixel_values` [N, 3, R, R] (F32, already preprocessed).
    #[arg(long)]
    pixels: Option<PathBuf>,
    /// Cut texts longer than the context length instead of failing.
    #[arg(long)]
    truncate: bool,
    /// Images or texts per forward pass.
    #[arg(long, default_value_t = 32)]
    batch_size: usize,
    /// Where to write `text` [N, D] and/or `image` [N, D] (unnormalised features, F32).
    #[arg(long)]
    out: PathBuf,
}

fn invalid(op: &'static str, detail: String) -> Error {
    Error::Invalid { op, detail }
}

pub(crate) fn exists(path: &Path) -> Result<()> {
    if path.is_file() {
        return Ok(());
    }
    let reason = if path.exists() { "not a file" } else { "no such file" };
    Err(Error::Io { path: path.display().to_string(), source: std::io::Error::other(reason) })
}

/// Loads the model in eval mode, warning about weights that hold NaN or infinities.
pub(crate) fn load(choice: AdapterChoice, checkpoint: &Path) -> Result<(Gpu, ClipModel)> {
    exists(checkpoint)?;
    let sd = StateDict::load(checkpoint)?;
    crate::checkpoint::warn_non_finite(&sd);
    let gpu = crate::open_gpu(choice)?;
    let model = ClipModel::from_state_dict(&gpu, &sd)?;
    Ok((gpu, model))
}

/// Features of preprocessed images [N, 3, R, R] given as N planes, `batch` at a time.
pub(crate) fn encode_images(model: &ClipModel, pixels: &[f32], n: usize, batch: usize) -> Result<Vec<f32>> {
    // One batch needs no progress; more show how far the images are.
    let mut progress = (n > batch).then(|| Progress::new("embedding images", n));
    let out = image_features(model, pixels, batch, |done| {
        if let Some(p) = &mut progress {
            p.set(done);
        }
    })?;
    if let Some(p) = &progress {
        p.finish();
    }
    Ok(out)
}

/// Preprocessed pixels of image files, concatenated.
fn preprocess_all(paths: &[PathBuf], resolution: usize) -> Result<Vec<f32>> {
    let mut pixels = Vec::with_capacity(paths.len() * 3 * resolution * resolution);
    for p in paths {
        exists(p)?;
        pixels.extend(preprocess_file(p, resolution)?);
    }
    Ok(pixels)
}

/// `pixel_values` of a safetensors file, checked against the model's resolution.
fn read_pixels(path: &Path, resolution: usize) -> Result<(Vec<f32>, usize)> {
    exists(path)?;
    let file = TensorFile::open(path)?;
    let (data, shape) = file.f32("pixel_values")?;
    let r = resolution;
    if shape.len() != 4 || shape[1] != 3 || shape[2] != r || shape[3] != r || shape[0] == 0 {
        return Err(invalid(
            "embed",
            format!(
                "{}: 'pixel_values' must be [N, 3, {r}, {r}] for this model, found {shape:?}",
                path.display()
            ),
        ));
    }
    Ok((data, shape[0]))
}

pub fn run_embed(choice: AdapterChoice, args: EmbedArgs) -> Result<()> {
    if args.text.is_empty() && args.image.is_empty() && args.pixels.is_none() {
        return Err(invalid("embed", "nothing to embed: give --text, --image or --pixels".into()));
    }
    if args.batch_size == 0 {
        return Err(invalid("embed", "--batch-size must be at least 1".into()));
    }
    for p in args.image.iter().chain(&args.pixels) {
        exists(p)?;
    }
    let inputs: Vec<&Path> = std::iter::once(args.checkpoint.as_path())
        .chain(args.image.iter().chain(&args.pixels).map(PathBuf::as_path))
        .collect();
    refuse_overwrite_input(&args.out, &inputs, "embed")?;
    let (_, model) = load(choice, &args.checkpoint)?;
    let cfg = model.config().clone();
    let d = cfg.embed_dim;
    let mut tensors: Vec<(&str, Vec<usize>, Vec<f32>)> = Vec::new();
    if !args.text.is_empty() {
        let feats = text_features(&model, &args.text, args.truncate, args.batch_size)?;
        tensors.push(("text", vec![args.text.len(), d], feats));
    }
    if !args.image.is_empty() || args.pixels.is_some() {
        let r = cfg.vision.image_resolution;
        let mut pixels = preprocess_all(&args.image, r)?;
        let mut n = args.image.len();
        if let Some(p) = &args.pixels {
            let (data, count) = read_pixels(p, r)?;
            pixels.extend(data);
            n += count;
        }
        let feats = encode_images(&model, &pixels, n, args.batch_size)?;
        tensors.push(("image", vec![n, d], feats));
    }
    let views: Vec<(&str, &[usize], &[f32])> =
        tensors.iter().map(|(n, s, v)| (*n, s.as_slice(), v.as_slice())).collect();
    let checkpoint = args.checkpoint.display().to_string();
    write_f32(&args.out, &views, &[("checkpoint", &checkpoint), ("model", cfg.name())])?;
    let written: Vec<String> = tensors.iter().map(|(n, s, _)| format!("{n} {s:?}")).collect();
    outln!("wrote {}: {} (features of {})", args.out.display(), written.join(", "), cfg.name())
}

#[derive(Args)]
pub struct RewardArgs {
    #[arg(long)]
    checkpoint: PathBuf,
    /// The instruction.
    #[arg(long)]
    text: String,
    /// Frames in time order: image files, directories (their image files sorted by name) or
    /// patterns with * and ? in the file name.
    #[arg(long, num_args = 1.., required = true)]
    frames: Vec<String>,
    #[arg(long, default_value_t = 32)]
    batch_size: usize,
    /// Cut an instruction longer than the context length instead of failing.
    #[arg(long)]
    truncate: bool,
    /// Also draw the rewards (the reward so far and each step's) as a PNG picture here.
    #[arg(long)]
    plot: Option<PathBuf>,
}

fn is_image(p: &Path) -> bool {
    let ext = p.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase);
    matches!(ext.as_deref(), Some("png" | "jpg" | "jpeg"))
}

/// `*` and `?` wildcard match of a whole name.
fn wildcard(pattern: &[u8], name: &[u8]) -> bool {
    match (pattern.first(), name.first()) {
        (None, None) => true,
        (Some(b'*'), _) => {
            wildcard(&pattern[1..], name) || (!name.is_empty() && wildcard(pattern, &name[1..]))
        }
        (Some(b'?'), Some(_)) => wildcard(&pattern[1..], &name[1..]),
        (Some(a), Some(b)) if a == b => wildcard(&pattern[1..], &name[1..]),
        _ => false,
    }
}

fn sorted_dir(dir: &Path, keep: impl Fn(&Path) -> bool) -> Result<Vec<PathBuf>> {
    let io = |source| Error::Io { path: dir.display().to_string(), source };
    let mut files = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(io)? {
        let p = entry.map_err(io)?.path();
        if p.is_file() && keep(&p) {
            files.push(p);
        }
    }
    files.sort();
    Ok(files)
}

/// The frame files an argument names, in order.
fn expand_frames(arg: &str) -> Result<Vec<PathBuf>> {
    let path = Path::new(arg);
    if path.is_dir() {
        let files = sorted_dir(path, is_image)?;
        if files.is_empty() {
            return Err(invalid("reward", format!("{arg}: no .png or .jpg files in this directory")));
        }
        return Ok(files);
    }
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
    if name.contains(['*', '?']) {
        let parent = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
        let files = sorted_dir(parent, |p| {
            p.file_name().and_then(|n| n.to_str()).is_some_and(|n| wildcard(name.as_bytes(), n.as_bytes()))
        })?;
        if files.is_empty() {
            return Err(invalid("reward", format!("{arg}: no file matches")));
        }
        return Ok(files);
    }
    exists(path)?;
    Ok(vec![path.to_path_buf()])
}

pub fn run_reward(choice: AdapterChoice, args: RewardArgs) -> Result<()> {
    let mut frames = Vec::new();
    for a in &args.frames {
        frames.extend(expand_frames(a)?);
    }
    if frames.len() < 2 {
        return Err(invalid("reward", format!("needs at least two frames, got {}", frames.len())));
    }
    if args.batch_size == 0 {
        return Err(invalid("reward", "--batch-size must be at least 1".into()));
    }
    if let Some(plot) = &args.plot {
        let inputs: Vec<&Path> =
            std::iter::once(args.checkpoint.as_path()).chain(frames.iter().map(PathBuf::as_path)).collect();
        refuse_overwrite_input(plot, &inputs, "reward")?;
    }
    let (gpu, model) = load(choice, &args.checkpoint)?;
    let cfg = model.config();
    let pixels = preprocess_all(&frames, cfg.vision.image_resolution)?;
    let image = encode_images(&model, &pixels, frames.len(), args.batch_size)?;
    let text = text_features(&model, std::slice::from_ref(&args.text), args.truncate, 1)?;
    let d = cfg.embed_dim;
    let r = zero_shot_rewards(
        &Tensor::from_slice(&gpu, &image, &[frames.len(), d])?,
        &Tensor::from_slice(&gpu, &text, &[d])?,
    )?;
    outln!("step\tfrom\tto\treward")?;
    for (t, reward) in r.rewards.iter().enumerate() {
        outln!("{t}\t{}\t{}\t{reward:.6}", frames[t].display(), frames[t + 1].display())?;
    }
    outln!("total\t{}\t{}\t{:.6}", frames[0].display(), frames[frames.len() - 1].display(), r.total())?;
    if let Some(plot) = &args.plot {
        reward_sequence(plot, &args.text, &r)?;
        eprintln!("plot: {}", plot.display());
    }
    Ok(())
}
