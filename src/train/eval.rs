//! Zero-shot evaluation of a trained model on whole videos, the way a robot uses it: every frame
//! of a clip against its instruction (and, where the dataset has one, the instruction's mirrored
//! twin: same objects, opposite direction).
//!
//! Per clip, with `c_t = cos(phi(o_t), psi(l))` over the clip's frames in time order:
//! - **progress correlation**: Pearson's correlation of `c_t` with `t`. A model that has learnt
//!   the task sees the frames come closer to the instruction as it is carried out, so the mean
//!   over clips is positive; an untrained one scatters around 0.
//! - **mirror test**: the total zero-shot reward `sum_t r_t = c_last - c_first` is larger for the
//!   clip's own instruction than for its mirror. Single frames of a mirrored pair look alike, so
//!   only the direction of change decides this; chance is 50%.
//! - **retrieval**: the clip's own instruction has the largest total reward among all the
//!   dataset's instructions (chance: one over their number).

use crate::clip::model::ClipModel;
use crate::clip::tokenizer::Tokenizer;
use crate::data::Dataset;
use crate::data::augment::CropBox;
use crate::data::augment::resize_crop_normalize;
use crate::error::{Error, Result};
use crate::ops::MatmulOptions;
use crate::tensor::Tensor;

/// Frames taken from each clip, evenly spaced from its first to its last.
pub const DEFAULT_FRAMES_PER_CLIP: usize = 16;

/// What the evaluation found, averaged over clips.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct VideoEval {
    pub clips: usize,
    /// Mean over clips of corr(t, cos(phi(o_t), psi(own instruction))).
    pub progress_correlation: f64,
    /// Clips whose correlation is positive, as a fraction.
    pub positive_correlation: f64,
    /// Clips that have a mirrored instruction in the dataset.
    pub mirror_clips: usize,
    /// Fraction of those whose own instruction gets the larger total reward.
    pub mirror_accuracy: f64,
    /// Fraction of clips whose own instruction has the largest total reward of all instructions.
    pub retrieval_top1: f64,
    /// Distinct instructions retrieval chose from.
    pub instructions: usize,
}

/// Pearson's correlation of `y` with its index; 0 when either is constant.
pub fn correlation_with_time(y: &[f32]) -> f64 {
    let n = y.len() as f64;
    if y.len() < 2 {
        return 0.0;
    }
    let mean_t = (n - 1.0) / 2.0;
    let mean_y = y.iter().map(|&v| v as f64).sum::<f64>() / n;
    let (mut sty, mut stt, mut syy) = (0.0, 0.0, 0.0);
    for (t, &v) in y.iter().enumerate() {
        let (dt, dy) = (t as f64 - mean_t, v as f64 - mean_y);
        sty += dt * dy;
        stt += dt * dt;
        syy += dy * dy;
    }
    if stt == 0.0 || syy == 0.0 { 0.0 } else { sty / (stt * syy).sqrt() }
}

/// Evaluates `model` (switched to eval mode by the caller) on up to `max_clips` clips of
/// `dataset`, `frames_per_clip` frames each, resized whole to the model's resolution.
/// `mirror_of` names an instruction's mirrored twin, when it has one.
pub fn evaluate_videos(
    model: &ClipModel,
    dataset: &Dataset,
    frames_per_clip: usize,
    max_clips: usize,
    mirror_of: impl Fn(&str) -> Option<String>,
) -> Result<VideoEval> {
    let op = "evaluate";
    if frames_per_clip < 2 {
        return Err(Error::invalid(op, format!("needs at least 2 frames per clip, got {frames_per_clip}")));
    }
    let _tape_off = crate::autograd::no_grad();
    let gpu = model.gpu();
    let tokenizer = Tokenizer::new()?;
    let res = model.config().vision.image_resolution;
    let frame_len = 3 * res * res;
    // Every distinct instruction and mirror embedded once.
    let texts: Vec<String> = dataset.instructions().iter().map(|i| i.text.clone()).collect();
    let mut all_texts = texts.clone();
    for t in &texts {
        if let Some(m) = mirror_of(t)
            && !all_texts.contains(&m)
        {
            all_texts.push(m);
        }
    }
    let ids = tokenizer.encode_batch(&all_texts, true)?;
    let text = model.encode_text(&ids)?.l2_normalize(0.0)?;
    let k_all = all_texts.len();
    let column = |name: &str| all_texts.iter().position(|t| t == name);

    let (mut clips, mut corr_sum, mut positive, mut mirror_clips, mut mirror_wins) = (0, 0.0, 0, 0, 0);
    let mut top1 = 0;
    for (ci, clip) in dataset.clips().iter().enumerate().take(max_clips) {
        let n = frames_per_clip.min(clip.len() as usize);
        if n < 2 {
            continue;
        }
        let mut pixels = vec![0f32; n * frame_len];
        let mut readable = true;
        for k in 0..n {
            let offset = ((clip.len() - 1) as usize * k / (n - 1)) as u32;
            let Some((_, img)) = dataset.read_frame(ci, clip.start_frame + offset) else {
                readable = false;
                break;
            };
            let crop = CropBox::full(img.width(), img.height());
            resize_crop_normalize(&img, crop, 1.0, res, &mut pixels[k * frame_len..(k + 1) * frame_len]);
        }
        if !readable {
            continue;
        }
        let frames = model.encode_image(&Tensor::from_slice(&gpu, &pixels, &[n, 3, res, res])?)?;
        // cos(phi(o_t), psi(l_k)) for every frame t and text k: [n, K].
        let cos = frames
            .l2_normalize(0.0)?
            .matmul_t(&text, MatmulOptions { trans_a: false, trans_b: true })?
            .to_vec()?;
        let series = |k: usize| (0..n).map(|t| cos[t * k_all + k]).collect::<Vec<f32>>();
        // The summed zero-shot reward telescopes to the last frame's similarity minus the first's.
        let total = |k: usize| cos[(n - 1) * k_all + k] - cos[k];
        let own = clip.instruction;
        let c = correlation_with_time(&series(own));
        corr_sum += c;
        positive += usize::from(c > 0.0);
        clips += 1;
        top1 += usize::from((0..texts.len()).all(|k| k == own || total(own) > total(k)));
        if let Some(m) = mirror_of(&texts[own]).and_then(|m| column(&m)) {
            mirror_clips += 1;
            mirror_wins += usize::from(total(own) > total(m));
        }
    }
    if clips == 0 {
        return Err(Error::invalid(op, "no clip with at least 2 readable frames to evaluate"));
    }
    Ok(VideoEval {
        clips,
        progress_correlation: corr_sum / clips as f64,
        positive_correlation: positive as f64 / clips as f64,
        mirror_clips,
        mirror_accuracy: mirror_wins as f64 / mirror_clips.max(1) as f64,
        retrieval_top1: top1 as f64 / clips as f64,
        instructions: texts.len(),
    })
}
