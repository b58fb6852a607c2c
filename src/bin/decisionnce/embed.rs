//! `decisionnce embed` (CLIP features of texts and images) and `decisionnce reward` (the zero-shot
//! reward of a frame sequence for an instruction).

use crate::output::Progress;
use clap::Args;
use decisionnce::clip::{ClipModel, StateDict, preprocess_files};
use decisionnce::decisionnce::{check_frame_count, zero_shot_rewards_of};
use decisionnce::eval::features::{image_features, text_features};
use decisionnce::io::{TensorFile, expand_frames, refuse_overwrite_input, require_file, write_f32};
use decisionnce::plot::pictures::reward_sequence;
use decisionnce::{AdapterChoice, Dtype, Error, Gpu, Result};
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
    /// The encoders' activations: f32, or f16 (accumulating in f32; needs SHADER_F16, see
    /// `info`). The features written are f32 either way.
    #[arg(long, default_value = "f32", value_parser = Dtype::parse)]
    precision: Dtype,
}

fn invalid(op: &'static str, detail: String) -> Error {
    Error::Invalid { op, detail }
}

/// The check `eval` and `train` make on their input files too: an error naming `path` unless it
/// is an existing file.
pub(crate) use decisionnce::io::require_file as exists;

/// Loads the model in eval mode with its activations in `precision`, warning about weights
/// that hold NaN or infinities.
pub(crate) fn load(choice: AdapterChoice, checkpoint: &Path, precision: Dtype) -> Result<(Gpu, ClipModel)> {
    require_file(checkpoint)?;
    let sd = StateDict::load(checkpoint)?;
    crate::checkpoint::warn_non_finite(&sd);
    let gpu = crate::open_gpu(choice)?;
    let mut model = ClipModel::from_state_dict(&gpu, &sd)?;
    model.set_precision(precision)?;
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

/// `pixel_values` of a safetensors file, checked against the model's resolution.
fn read_pixels(path: &Path, resolution: usize) -> Result<(Vec<f32>, usize)> {
    require_file(path)?;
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
        require_file(p)?;
    }
    let inputs: Vec<&Path> = std::iter::once(args.checkpoint.as_path())
        .chain(args.image.iter().chain(&args.pixels).map(PathBuf::as_path))
        .collect();
    refuse_overwrite_input(&args.out, &inputs, "embed")?;
    let (_, model) = load(choice, &args.checkpoint, args.precision)?;
    let cfg = model.config().clone();
    let d = cfg.embed_dim;
    let mut tensors: Vec<(&str, Vec<usize>, Vec<f32>)> = Vec::new();
    if !args.text.is_empty() {
        let feats = text_features(&model, &args.text, args.truncate, args.batch_size)?;
        tensors.push(("text", vec![args.text.len(), d], feats));
    }
    if !args.image.is_empty() || args.pixels.is_some() {
        let r = cfg.vision.image_resolution;
        let mut pixels = preprocess_files(&args.image, r)?;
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
    /// The encoders' activations: f32, or f16 (accumulating in f32; needs SHADER_F16).
    #[arg(long, default_value = "f32", value_parser = Dtype::parse)]
    precision: Dtype,
}

pub fn run_reward(choice: AdapterChoice, args: RewardArgs) -> Result<()> {
    let mut frames = Vec::new();
    for a in &args.frames {
        frames.extend(expand_frames(a)?);
    }
    check_frame_count(frames.len())?;
    if args.batch_size == 0 {
        return Err(invalid("reward", "--batch-size must be at least 1".into()));
    }
    if let Some(plot) = &args.plot {
        let inputs: Vec<&Path> =
            std::iter::once(args.checkpoint.as_path()).chain(frames.iter().map(PathBuf::as_path)).collect();
        refuse_overwrite_input(plot, &inputs, "reward")?;
    }
    let (gpu, model) = load(choice, &args.checkpoint, args.precision)?;
    let cfg = model.config();
    let pixels = preprocess_files(&frames, cfg.vision.image_resolution)?;
    let image = encode_images(&model, &pixels, frames.len(), args.batch_size)?;
    let text = text_features(&model, std::slice::from_ref(&args.text), args.truncate, 1)?;
    let r = zero_shot_rewards_of(&gpu, &image, &text)?;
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
