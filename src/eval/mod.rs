//! Zero-shot evaluation of a model on annotated videos, the way a robot uses it: every clip's
//! frames against every instruction of the dataset (and each instruction's mirrored twin, where
//! one is known: same objects, opposite direction).
//!
//! A clip is scored on `K` frames spaced evenly from its first to its last (frame offset
//! `floor((len - 1) * k / (K - 1))`, k = 0..K-1; all of them when the clip is shorter), each resized
//! whole to the model's resolution as the training loader does (no crop, no jitter). With
//! `c_t = cos(phi(o_t), psi(l))` over those frames in time order:
//! - **progress correlation**: Pearson's and Spearman's correlation of `c_t` with `t` for the
//!   clip's own instruction. A model that has learnt the task sees the frames come closer to the
//!   instruction as it is carried out; an untrained one scatters around 0.
//! - **total reward** `sum_t r_t = c_last - c_first` for every distinct instruction of the dataset
//!   (the zero-shot rewards telescope), and from it **retrieval**: the rank of the clip's own
//!   instruction among all of them by total reward, best first (a tie counts against it), giving
//!   top-1 and top-5 accuracy and the mean rank (chance: (instructions + 1) / 2).
//! - **mirror test**: the share of clips (among those whose instruction has a twin) whose own
//!   instruction's total reward is larger than its twin's. Single frames of a mirrored pair look
//!   alike, so only the direction of change decides this; chance is 50%.
//! - **mirrored instructions' embeddings**: the mean over mirrored pairs (each once) of
//!   `cos(psi(l), psi(l'))`, how close the text tower puts an instruction and its twin (1: the
//!   same direction, which leaves only the frames to tell them apart).
//! - **first frames** (the paper's Table 2): over `FIRST_FRAME_SAMPLE` clips drawn at random
//!   without replacement (all of them when there are fewer), the mean cosine similarity of the
//!   first frames' embeddings `phi(o_1)` over all pairs, and their mean cosine similarity to the
//!   mean language embedding `psi(l~)` (the mean of the unit-length instruction embeddings over every
//!   annotated clip of the dataset); each the mean and sample standard deviation over
//!   `FIRST_FRAME_SAMPLINGS` draws.

pub mod features;
pub mod mirrors;
pub mod stats;

pub use mirrors::Mirrors;
pub use stats::{correlation_with_time, rank_correlation_with_time, rank_of};

use crate::clip::model::ClipModel;
use crate::data::annotations::quote_field;
use crate::data::augment::{CropBox, resize_crop_normalize};
use crate::data::{Clip, Dataset};
use crate::error::{Error, Result};
use crate::ops::MatmulOptions;
use crate::tensor::Tensor;
use rand::{SeedableRng, rngs::StdRng, seq::index::sample};

/// Frames taken from each clip, evenly spaced from its first to its last.
pub const DEFAULT_FRAMES_PER_CLIP: usize = 16;
/// Clips drawn for the first-frame statistics (the paper's 100 trajectories).
pub const FIRST_FRAME_SAMPLE: usize = 100;
/// Draws the first-frame statistics are averaged over (the paper's five).
pub const FIRST_FRAME_SAMPLINGS: usize = 5;
/// Instructions retrieval's top-k counts.
pub const TOP_K: usize = 5;

/// How a dataset is evaluated.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalConfig {
    /// Frames per clip (at least 2).
    pub frames_per_clip: usize,
    /// Evaluate this many clips drawn at random (kept in annotation order); `None`: every clip.
    pub max_clips: Option<usize>,
    /// Seeds the choice of clips, the first-frame draws and the clips and instructions whose
    /// curves are kept.
    pub seed: u64,
    /// Frames per forward pass of the image tower, and instructions per pass of the text tower.
    pub batch_size: usize,
    /// Cut instructions longer than the text context instead of failing.
    pub truncate: bool,
    /// Clips whose similarity curves are kept for pictures (own instruction, its twin, two others).
    pub curve_clips: usize,
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig {
            frames_per_clip: DEFAULT_FRAMES_PER_CLIP,
            max_clips: None,
            seed: 0,
            batch_size: 32,
            truncate: false,
            curve_clips: 6,
        }
    }
}

impl EvalConfig {
    /// Checks the settings' ranges (named as the `eval` command's flags).
    pub fn validate(&self) -> Result<()> {
        if self.frames_per_clip < 2 {
            return Err(Error::invalid(
                "evaluate",
                format!(
                    "needs at least 2 frames per clip (--frames-per-video), got {}",
                    self.frames_per_clip
                ),
            ));
        }
        if self.max_clips == Some(0) {
            return Err(Error::invalid(
                "evaluate",
                "the number of clips (--videos) must be at least 1, got 0",
            ));
        }
        if self.batch_size == 0 {
            return Err(Error::invalid(
                "evaluate",
                "the batch size (--batch-size) must be at least 1, got 0",
            ));
        }
        Ok(())
    }
}

/// One clip's scores.
#[derive(Clone, Debug, PartialEq)]
pub struct ClipScore {
    pub clip: Clip,
    /// The frame numbers scored (a missing frame replaced by its clip's nearest readable one).
    pub frames: Vec<u32>,
    /// `c_t` for the clip's own instruction.
    pub similarity: Vec<f32>,
    pub pearson: f64,
    pub spearman: f64,
    /// Pearson's corr(t, cos(phi(o_t), phi(o_last))): progress towards the clip's own last frame,
    /// vision only (a goal-image reward, as VIP's), so it scores vision-only objectives too.
    pub goal_pearson: f64,
    /// The own instruction's total reward `c_last - c_first`.
    pub total: f32,
    /// The own instruction's rank among all instructions by total reward (1 = best).
    pub rank: usize,
    /// The twin instruction and its total reward, when the own instruction has one.
    pub mirror: Option<(String, f32)>,
}

/// Which instruction a kept curve is for, relative to the clip.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CurveRole {
    Own,
    Mirror,
    Other,
}

/// `c_t` of one clip for one instruction.
#[derive(Clone, Debug, PartialEq)]
pub struct Curve {
    pub role: CurveRole,
    pub instruction: String,
    pub similarity: Vec<f32>,
}

/// The kept curves of one clip (index into [`Scores::clips`]).
#[derive(Clone, Debug, PartialEq)]
pub struct ClipCurves {
    pub clip: usize,
    pub curves: Vec<Curve>,
}

/// Everything the evaluation measured, clip by clip.
#[derive(Clone, Debug, PartialEq)]
pub struct Scores {
    /// The dataset's distinct instructions: the columns of [`Scores::totals`].
    pub instructions: Vec<String>,
    pub clips: Vec<ClipScore>,
    /// Total reward of every scored clip (rows) for every instruction (columns).
    pub totals: Vec<f32>,
    /// Clips chosen but not scored (shorter than 2 frames, or no readable frame).
    pub skipped: usize,
    /// Unit-length first-frame embeddings phi(o_1), one row of `dim` per scored clip.
    pub first_frames: Vec<f32>,
    /// The unit-length mean of the instruction embeddings over the dataset's clips.
    pub mean_language: Vec<f32>,
    pub dim: usize,
    pub curves: Vec<ClipCurves>,
    pub frames_per_clip: usize,
    pub seed: u64,
    /// `cos(psi(l), psi(l'))` of each mirrored pair whose first instruction is the dataset's.
    pub mirror_text_cosines: Vec<f32>,
}

/// The first-frame statistics (Table 2 of the paper).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FirstFrameStats {
    /// Clips per draw.
    pub sample: usize,
    pub samplings: usize,
    /// Mean pairwise cosine similarity of phi(o_1): mean and standard deviation over the draws.
    pub similarity: f64,
    pub similarity_std: f64,
    /// Mean cosine similarity of phi(o_1) to psi(l~).
    pub to_language: f64,
    pub to_language_std: f64,
}

/// What the evaluation found, over the scored clips.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EvalReport {
    pub clips: usize,
    pub skipped_clips: usize,
    /// Distinct instructions retrieval ranks among.
    pub instructions: usize,
    pub frames_per_clip: usize,
    /// Mean over clips of Pearson's corr(t, c_t) for the own instruction.
    pub pearson: f64,
    /// Mean over clips of Spearman's corr(t, c_t).
    pub spearman: f64,
    /// Mean over clips of Pearson's corr(t, cos(phi(o_t), phi(o_last))), the vision-only
    /// goal-image progress (absent from reports written before it was measured).
    #[serde(default)]
    pub goal_pearson: Option<f64>,
    /// Share of clips whose Pearson correlation is positive.
    pub positive_pearson: f64,
    pub top1: f64,
    pub top5: f64,
    pub mean_rank: f64,
    /// Clips whose instruction has a known twin.
    pub mirror_clips: usize,
    /// Share of those whose own instruction's total reward beats the twin's (`None` without any).
    pub mirror_accuracy: Option<f64>,
    /// Mean `cos(psi(l), psi(l'))` over the mirrored pairs of the dataset's instructions (`None`
    /// without any; absent from reports written before it was measured).
    #[serde(default)]
    pub mirror_text_cosine: Option<f64>,
    /// `None` with fewer than two clips (no pair to compare).
    pub first_frame: Option<FirstFrameStats>,
}

/// Distinct random streams for the choices the evaluation makes, so one count changing leaves
/// the others' draws alone.
fn rng(seed: u64, stream: u64) -> StdRng {
    StdRng::seed_from_u64(seed ^ stream.wrapping_mul(0x9e37_79b9_7f4a_7c15))
}

/// `count` of `0..n` drawn without replacement, in increasing order (all of them when n <= count).
fn draw(n: usize, count: usize, rng: &mut StdRng) -> Vec<usize> {
    if count >= n {
        return (0..n).collect();
    }
    let mut picked = sample(rng, n, count).into_vec();
    picked.sort_unstable();
    picked
}

/// The frame offsets (from the clip's first frame) scored in a clip of `len` frames.
pub fn frame_offsets(len: u32, frames_per_clip: usize) -> Vec<u32> {
    let n = frames_per_clip.min(len as usize);
    if n < 2 {
        return Vec::new();
    }
    (0..n).map(|k| ((len as usize - 1) * k / (n - 1)) as u32).collect()
}

/// Scores `model` (switched to eval mode by the caller) on `dataset`. `progress` gets (clips
/// done, clips chosen).
pub fn evaluate(
    model: &ClipModel,
    dataset: &Dataset,
    cfg: &EvalConfig,
    mirrors: &Mirrors,
    mut progress: impl FnMut(usize, usize),
) -> Result<Scores> {
    cfg.validate()?;
    let _tape_off = crate::autograd::no_grad();
    let gpu = model.gpu();
    let res = model.config().vision.image_resolution;
    let d = model.config().embed_dim;
    let frame_len = 3 * res * res;

    // Every distinct instruction, then the twins the dataset lacks, embedded once.
    let instructions: Vec<String> = dataset.instructions().iter().map(|i| i.text.clone()).collect();
    let k = instructions.len();
    let mut texts = instructions.clone();
    for t in &instructions {
        if let Some(m) = mirrors.of(t)
            && !texts.iter().any(|x| x == m)
        {
            texts.push(m.to_owned());
        }
    }
    let text =
        features::normalized_rows(&features::text_features(model, &texts, cfg.truncate, cfg.batch_size)?, d);
    let k_all = texts.len();
    let text_t = Tensor::from_slice(&gpu, &text, &[k_all, d])?;
    let column = |name: &str| texts.iter().position(|t| t == name);
    // Each pair once: at its first instruction in the dataset (a twin the dataset lacks comes
    // after every instruction of it).
    let row = |i: usize| &text[i * d..(i + 1) * d];
    let mirror_text_cosines: Vec<f32> = (0..k)
        .filter_map(|i| {
            let j = column(mirrors.of(&instructions[i])?).filter(|&j| j > i)?;
            Some(row(i).iter().zip(row(j)).map(|(a, b)| a * b).sum())
        })
        .collect();
    let mut mean_language = vec![0f64; d];
    for c in dataset.clips() {
        for (m, &x) in mean_language.iter_mut().zip(&text[c.instruction * d..(c.instruction + 1) * d]) {
            *m += x as f64;
        }
    }
    let mean_language =
        features::normalized_rows(&mean_language.iter().map(|&x| x as f32).collect::<Vec<_>>(), d);

    let chosen = match cfg.max_clips {
        Some(n) => draw(dataset.clips().len(), n, &mut rng(cfg.seed, 1)),
        None => (0..dataset.clips().len()).collect(),
    };
    // Clips (positions in `chosen`) whose curves are kept, and for each two other instructions.
    let curve_at = draw(chosen.len(), cfg.curve_clips, &mut rng(cfg.seed, 2));
    let mut other_rng = rng(cfg.seed, 3);

    let mut scores = Scores {
        instructions,
        clips: Vec::new(),
        totals: Vec::new(),
        skipped: 0,
        first_frames: Vec::new(),
        mean_language,
        dim: d,
        curves: Vec::new(),
        frames_per_clip: cfg.frames_per_clip,
        seed: cfg.seed,
        mirror_text_cosines,
    };
    // Clips waiting for their frames' features: (position in `chosen`, frame numbers).
    let mut pending: Vec<(usize, Vec<u32>)> = Vec::new();
    let mut pixels: Vec<f32> = Vec::new();
    let mut done = 0;
    let mut flush = |pending: &mut Vec<(usize, Vec<u32>)>,
                     pixels: &mut Vec<f32>,
                     scores: &mut Scores|
     -> Result<()> {
        if pending.is_empty() {
            return Ok(());
        }
        let feats =
            features::normalized_rows(&features::image_features(model, pixels, cfg.batch_size, |_| {})?, d);
        let rows = feats.len() / d;
        let cos = Tensor::from_slice(&gpu, &feats, &[rows, d])?
            .matmul_t(&text_t, MatmulOptions { trans_a: false, trans_b: true })?
            .to_vec()?;
        let mut row = 0;
        for (at, frames) in pending.drain(..) {
            let n = frames.len();
            let c = &cos[row * k_all..(row + n) * k_all];
            let series = |col: usize| (0..n).map(|t| c[t * k_all + col]).collect::<Vec<f32>>();
            let total = |col: usize| c[(n - 1) * k_all + col] - c[col];
            let clip = dataset.clips()[chosen[at]].clone();
            let own = clip.instruction;
            let similarity = series(own);
            let totals: Vec<f32> = (0..k).map(total).collect();
            let own_text = &scores.instructions[own];
            let twin = mirrors.of(own_text).and_then(|m| column(m).map(|col| (m.to_owned(), col)));
            if curve_at.binary_search(&at).is_ok() {
                let mut curves = vec![Curve {
                    role: CurveRole::Own,
                    instruction: own_text.clone(),
                    similarity: similarity.clone(),
                }];
                if let Some((m, col)) = &twin {
                    curves.push(Curve {
                        role: CurveRole::Mirror,
                        instruction: m.clone(),
                        similarity: series(*col),
                    });
                }
                let others: Vec<usize> =
                    (0..k).filter(|&j| j != own && twin.as_ref().is_none_or(|(_, col)| *col != j)).collect();
                for i in draw(others.len(), 2, &mut other_rng) {
                    let j = others[i];
                    curves.push(Curve {
                        role: CurveRole::Other,
                        instruction: scores.instructions[j].clone(),
                        similarity: series(j),
                    });
                }
                scores.curves.push(ClipCurves { clip: scores.clips.len(), curves });
            }
            scores.first_frames.extend_from_slice(&feats[row * d..(row + 1) * d]);
            // The rows are normalised, so a dot product is the cosine.
            let last = &feats[(row + n - 1) * d..(row + n) * d];
            let to_goal: Vec<f32> = (0..n)
                .map(|t| feats[(row + t) * d..(row + t + 1) * d].iter().zip(last).map(|(a, b)| a * b).sum())
                .collect();
            scores.clips.push(ClipScore {
                pearson: correlation_with_time(&similarity),
                spearman: rank_correlation_with_time(&similarity),
                goal_pearson: correlation_with_time(&to_goal),
                total: totals[own],
                rank: rank_of(&totals, own),
                mirror: twin.map(|(m, col)| (m, total(col))),
                similarity,
                frames,
                clip,
            });
            scores.totals.extend(totals);
            row += n;
        }
        pixels.clear();
        Ok(())
    };
    for (at, &ci) in chosen.iter().enumerate() {
        let clip = &dataset.clips()[ci];
        let offsets = frame_offsets(clip.len(), cfg.frames_per_clip);
        let start = pixels.len();
        let mut frames = Vec::with_capacity(offsets.len());
        for &o in &offsets {
            let Some((f, img)) = dataset.read_frame(ci, clip.start_frame + o) else { break };
            let at_px = pixels.len();
            pixels.resize(at_px + frame_len, 0.0);
            resize_crop_normalize(
                &img,
                CropBox::full(img.width(), img.height()),
                1.0,
                res,
                &mut pixels[at_px..],
            );
            frames.push(f);
        }
        if offsets.is_empty() || frames.len() < offsets.len() {
            pixels.truncate(start);
            scores.skipped += 1;
        } else {
            pending.push((at, frames));
        }
        if pixels.len() >= cfg.batch_size * frame_len {
            flush(&mut pending, &mut pixels, &mut scores)?;
        }
        done += 1;
        progress(done, chosen.len());
    }
    flush(&mut pending, &mut pixels, &mut scores)?;
    if scores.clips.is_empty() {
        return Err(Error::invalid(
            "evaluate",
            format!("{}: no clip with at least 2 readable frames to evaluate", dataset.name()),
        ));
    }
    Ok(scores)
}

impl Scores {
    /// The total reward of scored clip `i` for every instruction.
    pub fn totals_of(&self, i: usize) -> &[f32] {
        let k = self.instructions.len();
        &self.totals[i * k..(i + 1) * k]
    }

    /// The first-frame statistics over `FIRST_FRAME_SAMPLINGS` draws of `FIRST_FRAME_SAMPLE` clips.
    pub fn first_frame_stats(&self) -> Option<FirstFrameStats> {
        let n = self.clips.len();
        if n < 2 {
            return None;
        }
        let d = self.dim;
        let row = |i: usize| &self.first_frames[i * d..(i + 1) * d];
        let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(&x, &y)| x as f64 * y as f64).sum::<f64>();
        let mut rng = rng(self.seed, 4);
        let (mut sims, mut langs) = (Vec::new(), Vec::new());
        for _ in 0..FIRST_FRAME_SAMPLINGS {
            let picked = draw(n, FIRST_FRAME_SAMPLE, &mut rng);
            let m = picked.len();
            let mut pair_sum = 0.0;
            for (a, &i) in picked.iter().enumerate() {
                for &j in &picked[a + 1..] {
                    pair_sum += dot(row(i), row(j));
                }
            }
            sims.push(pair_sum / (m * (m - 1) / 2) as f64);
            langs.push(picked.iter().map(|&i| dot(row(i), &self.mean_language)).sum::<f64>() / m as f64);
        }
        let (similarity, similarity_std) = stats::mean_std(&sims);
        let (to_language, to_language_std) = stats::mean_std(&langs);
        Some(FirstFrameStats {
            sample: FIRST_FRAME_SAMPLE.min(n),
            samplings: FIRST_FRAME_SAMPLINGS,
            similarity,
            similarity_std,
            to_language,
            to_language_std,
        })
    }

    /// The aggregates.
    pub fn report(&self) -> EvalReport {
        let n = self.clips.len().max(1) as f64;
        let mean = |f: &dyn Fn(&ClipScore) -> f64| self.clips.iter().map(f).sum::<f64>() / n;
        let mirrored: Vec<&ClipScore> = self.clips.iter().filter(|c| c.mirror.is_some()).collect();
        let wins = mirrored.iter().filter(|c| c.mirror.as_ref().is_some_and(|(_, m)| c.total > *m)).count();
        EvalReport {
            clips: self.clips.len(),
            skipped_clips: self.skipped,
            instructions: self.instructions.len(),
            frames_per_clip: self.frames_per_clip,
            pearson: mean(&|c| c.pearson),
            spearman: mean(&|c| c.spearman),
            goal_pearson: Some(mean(&|c| c.goal_pearson)),
            positive_pearson: mean(&|c| f64::from(u8::from(c.pearson > 0.0))),
            top1: mean(&|c| f64::from(u8::from(c.rank == 1))),
            top5: mean(&|c| f64::from(u8::from(c.rank <= TOP_K))),
            mean_rank: mean(&|c| c.rank as f64),
            mirror_clips: mirrored.len(),
            mirror_accuracy: (!mirrored.is_empty()).then(|| wins as f64 / mirrored.len() as f64),
            mirror_text_cosine: (!self.mirror_text_cosines.is_empty()).then(|| {
                self.mirror_text_cosines.iter().map(|&c| c as f64).sum::<f64>()
                    / self.mirror_text_cosines.len() as f64
            }),
            first_frame: self.first_frame_stats(),
        }
    }

    /// One CSV row per scored clip: where it is, the frames scored, its correlations, first and
    /// last similarity and total reward for its own instruction, that instruction's rank, and the
    /// twin's total reward when there is one.
    pub fn per_clip_csv(&self) -> String {
        let mut out = String::from(
            "narration_id,video_id,start_frame,stop_frame,instruction,frames,pearson,spearman,\
             similarity_first,similarity_last,total_reward,rank,mirror,mirror_total_reward,beats_mirror\n",
        );
        for c in &self.clips {
            let frames: Vec<String> = c.frames.iter().map(u32::to_string).collect();
            let (mirror, mirror_total, beats) = match &c.mirror {
                Some((m, t)) => (quote_field(m), t.to_string(), (c.total > *t).to_string()),
                None => (String::new(), String::new(), String::new()),
            };
            out.push_str(&format!(
                "{},{},{},{},{},{},{:.6},{:.6},{},{},{},{},{},{},{}\n",
                quote_field(&c.clip.narration_id),
                quote_field(&c.clip.video_id),
                c.clip.start_frame,
                c.clip.stop_frame,
                quote_field(&self.instructions[c.clip.instruction]),
                frames.join(" "),
                c.pearson,
                c.spearman,
                c.similarity[0],
                c.similarity[c.similarity.len() - 1],
                c.total,
                c.rank,
                mirror,
                mirror_total,
                beats
            ));
        }
        out
    }
}
