//! Video-language data for DecisionNCE: annotated clips grouped by instruction, frames from a
//! [`FrameSource`] (JPEGs in the EPIC-KITCHENS layout on disk, or synthetic videos in memory),
//! random segments, trajectory-consistent augmentation and a threaded loader.
//!
//! ```no_run
//! use decisionnce::data::{Dataset, Loader, LoaderConfig};
//! use std::sync::Arc;
//! let data = Arc::new(Dataset::open_epic("epic/frames".as_ref(), "epic/train.csv".as_ref())?);
//! let mut loader = Loader::new(data, LoaderConfig { batch_size: 64, ..LoaderConfig::default() })?;
//! let batch = loader.next_batch()?; // batch.pixels: [64, 2, 3, 224, 224]
//! let resume_here = loader.position(); // saved with the training checkpoint
//! # Ok::<(), decisionnce::Error>(())
//! ```
//!
//! Bad data does not end a run: a missing or unreadable frame is replaced by the nearest readable
//! frame of the same clip, a clip with no readable frame is dropped (and another clip of the same
//! instruction used), and both are counted in [`Dataset::stats`]. What does end it, before any GPU
//! work: a missing root, an annotation row that cannot be read, no clips, or fewer distinct
//! instructions than the batch size.

pub mod annotations;
pub mod augment;
pub mod baseline_frames;
pub mod frames;
pub mod loader;
pub mod sampling;
pub mod synthetic;

pub use annotations::{Annotation, EPIC_COLUMNS, parse_annotations, read_annotations, write_annotations};
pub use augment::{Augment, CLIP_MEAN, CLIP_STD, CropBox, SegmentAugment};
pub use frames::{EpicFrames, frame_path};
pub use loader::{Batch, Loader, LoaderConfig, LoaderPosition};
pub use sampling::{Sampler, SamplingMode, sample_frames};
pub use synthetic::{SynthConfig, SynthVideo, SyntheticSet, Task};

use crate::error::{Error, Result};
use image::RgbImage;
use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicU8, AtomicU64, Ordering};

/// Why a frame could not be had.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum FrameError {
    Missing,
    Unreadable(String),
}

/// What a check found for one frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FrameStatus {
    Found,
    Missing,
    Unreadable,
}

/// Where frames come from. Implementations must be cheap to share between loader threads.
pub trait FrameSource: Send + Sync {
    /// One line for messages: where the frames are.
    fn describe(&self) -> String;
    /// Whether the source has any frames of this video (a cheap check done when opening).
    fn has_video(&self, video_id: &str) -> bool;
    /// Frame `frame` (1-based) of `video_id`, decoded.
    fn load(&self, video_id: &str, frame: u32) -> std::result::Result<Arc<RgbImage>, FrameError>;
    /// Where frame `frame` of `video_id` is, for messages (a file path for files on disk).
    fn locate(&self, video_id: &str, frame: u32) -> String {
        format!("{video_id} frame {frame}")
    }
    /// Whether the frame is there; with `decode`, also whether it decodes.
    /// The default decodes: in-memory sources have nothing cheaper.
    fn probe(&self, video_id: &str, frame: u32, _decode: bool) -> FrameStatus {
        match self.load(video_id, frame) {
            Ok(_) => FrameStatus::Found,
            Err(FrameError::Missing) => FrameStatus::Missing,
            Err(FrameError::Unreadable(_)) => FrameStatus::Unreadable,
        }
    }
}

/// One annotated clip: frames `start_frame..=stop_frame` of a video, for one instruction.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Clip {
    pub narration_id: String,
    pub video_id: String,
    pub start_frame: u32,
    pub stop_frame: u32,
    /// Index into [`Dataset::instructions`].
    pub instruction: usize,
}

impl Clip {
    pub fn len(&self) -> u32 {
        self.stop_frame - self.start_frame + 1
    }
    pub fn is_empty(&self) -> bool {
        false
    }
}

/// One distinct instruction and the clips narrated by it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Instruction {
    pub text: String,
    pub clips: Vec<usize>,
}

/// Counters of what loading met, shared by all loader threads.
#[derive(Debug, Default)]
pub struct LoadStats {
    frames_loaded: AtomicU64,
    frames_replaced: AtomicU64,
    clips_dropped: AtomicU64,
}

/// A copy of [`LoadStats`] at one moment.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct LoadStatsSnapshot {
    /// Frames decoded for segments (replacements included).
    pub frames_loaded: u64,
    /// Times a missing or unreadable frame was replaced by the nearest readable one of its clip.
    pub frames_replaced: u64,
    /// Clips found to have no readable frame while loading, and no longer used.
    pub clips_dropped: u64,
}

/// What [`Dataset::check`] found.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CheckReport {
    pub clips: usize,
    pub instructions: usize,
    pub frames_found: u64,
    pub frames_missing: u64,
    pub frames_unreadable: u64,
    /// The first few missing and unreadable frames, where they were looked for.
    pub missing_examples: Vec<String>,
    pub unreadable_examples: Vec<String>,
    /// Clips with no readable frame, removed from the dataset by the check.
    pub clips_dropped: usize,
    /// Instructions left with no clip, removed too.
    pub instructions_dropped: usize,
    /// Clip lengths in frames (of the clips kept): min, median, mean, max.
    pub length_min: u32,
    pub length_median: u32,
    pub length_mean: f64,
    pub length_max: u32,
}

/// `text` with control characters (terminal escape sequences among them) written as escapes, so
/// an instruction from a data file cannot move the cursor or recolour the terminal it is printed
/// to.
pub fn printable(text: &str) -> std::borrow::Cow<'_, str> {
    if !text.chars().any(char::is_control) {
        return std::borrow::Cow::Borrowed(text);
    }
    let mut out = String::with_capacity(text.len() + 8);
    for c in text.chars() {
        if c.is_control() { out.extend(c.escape_default()) } else { out.push(c) }
    }
    std::borrow::Cow::Owned(out)
}

/// How many missing and unreadable frames a check names.
pub const CHECK_EXAMPLES: usize = 5;

const CLIP_UNKNOWN: u8 = 0;
const CLIP_DEAD: u8 = 2;

/// Annotated clips grouped by instruction, over a frame source.
pub struct Dataset {
    name: String,
    clips: Vec<Clip>,
    instructions: Vec<Instruction>,
    source: Arc<dyn FrameSource>,
    /// Per clip: unknown or known to have no readable frame. Only a cache: the answer depends on
    /// the frames alone, so skipping a known-dead clip gives the same batch as finding out again.
    clip_state: Vec<AtomicU8>,
    stats: LoadStats,
    /// Clips left out when opening because their video folder is missing.
    dropped_at_open: usize,
}

impl std::fmt::Debug for Dataset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Dataset")
            .field("name", &self.name)
            .field("clips", &self.clips.len())
            .field("instructions", &self.instructions.len())
            .finish()
    }
}

impl Dataset {
    /// Groups annotated clips by narration over `source`. Clips whose video the source does not
    /// have are left out and counted ([`Dataset::dropped_at_open`]); none left is an error.
    pub fn from_annotations(
        name: impl Into<String>,
        rows: &[Annotation],
        source: Arc<dyn FrameSource>,
    ) -> Result<Dataset> {
        let name = name.into();
        let mut clips = Vec::new();
        let mut instructions: Vec<Instruction> = Vec::new();
        let mut by_text: HashMap<&str, usize> = HashMap::new();
        let mut video_ok: HashMap<&str, bool> = HashMap::new();
        let mut dropped = 0;
        for (i, r) in rows.iter().enumerate() {
            if r.start_frame == 0 || r.stop_frame < r.start_frame {
                return Err(Error::invalid(
                    "dataset",
                    format!(
                        "{name}: row {} ('{}') has frames {}..={}; frames are numbered from 1 and stop_frame \
                         may not come before start_frame",
                        i + 1,
                        printable(&r.narration_id),
                        r.start_frame,
                        r.stop_frame
                    ),
                ));
            }
            let ok = *video_ok.entry(&r.video_id).or_insert_with(|| source.has_video(&r.video_id));
            if !ok {
                dropped += 1;
                continue;
            }
            // First-appearance order, as the official loader's dict keeps it.
            let next = instructions.len();
            let k = *by_text.entry(&r.narration).or_insert(next);
            if k == next {
                instructions.push(Instruction { text: r.narration.clone(), clips: Vec::new() });
            }
            instructions[k].clips.push(clips.len());
            clips.push(Clip {
                narration_id: r.narration_id.clone(),
                video_id: r.video_id.clone(),
                start_frame: r.start_frame,
                stop_frame: r.stop_frame,
                instruction: k,
            });
        }
        if clips.is_empty() {
            let detail = if rows.is_empty() {
                format!("{name}: no annotated clips (the annotations have no rows)")
            } else {
                let videos = video_ok.len();
                format!(
                    "{name}: no usable clips: the annotations have {} rows over {videos} videos, and none of \
                     those videos has a folder in {}",
                    rows.len(),
                    source.describe()
                )
            };
            return Err(Error::invalid("dataset", detail));
        }
        let clip_state = (0..clips.len()).map(|_| AtomicU8::new(CLIP_UNKNOWN)).collect();
        Ok(Dataset {
            name,
            clips,
            instructions,
            source,
            clip_state,
            stats: LoadStats::default(),
            dropped_at_open: dropped,
        })
    }

    /// The EPIC-KITCHENS layout: `annotations` (CSV) over frames under `root`.
    pub fn open_epic(root: &Path, annotations: &Path) -> Result<Dataset> {
        if !root.is_dir() {
            let what = if root.exists() { "is not a folder" } else { "does not exist" };
            return Err(Error::invalid("dataset", format!("data root {} {what}", root.display())));
        }
        if !annotations.is_file() {
            let what = if annotations.exists() { "is not a file" } else { "does not exist" };
            return Err(Error::invalid(
                "dataset",
                format!("annotation file {} {what}", annotations.display()),
            ));
        }
        let rows = read_annotations(annotations)?;
        let name = format!("{} over {}", annotations.display(), root.display());
        Dataset::from_annotations(name, &rows, Arc::new(EpicFrames::new(root)))
    }

    /// The built-in synthetic videos, rendered into memory.
    pub fn synthetic(cfg: &SynthConfig) -> Result<Dataset> {
        SyntheticSet::generate(cfg)?.into_dataset()
    }

    pub fn name(&self) -> &str {
        &self.name
    }
    pub fn clips(&self) -> &[Clip] {
        &self.clips
    }
    pub fn instructions(&self) -> &[Instruction] {
        &self.instructions
    }
    pub fn source(&self) -> &Arc<dyn FrameSource> {
        &self.source
    }
    pub fn dropped_at_open(&self) -> usize {
        self.dropped_at_open
    }

    /// An error unless the dataset has at least `batch_size` distinct instructions.
    pub fn require_instructions(&self, batch_size: usize) -> Result<()> {
        if self.instructions.len() < batch_size {
            return Err(Error::invalid(
                "dataset",
                format!(
                    "{}: a batch of {batch_size} needs {batch_size} distinct instructions, found {} (in {} clips)",
                    self.name,
                    self.instructions.len(),
                    self.clips.len()
                ),
            ));
        }
        Ok(())
    }

    /// The instructions that do not fit `tokenizer`'s context with their start and end tokens
    /// (training cuts them, as `--truncate` does), as (instruction index, tokens with start and
    /// end), in instruction order.
    pub fn overlong_instructions(
        &self,
        tokenizer: &crate::clip::tokenizer::Tokenizer,
    ) -> Result<Vec<(usize, usize)>> {
        let context = tokenizer.context_length();
        let mut out = Vec::new();
        for (i, instruction) in self.instructions.iter().enumerate() {
            let tokens = tokenizer.encode_text(&instruction.text)?.len() + 2;
            if tokens > context {
                out.push((i, tokens));
            }
        }
        Ok(out)
    }

    /// What loading has met so far.
    pub fn stats(&self) -> LoadStatsSnapshot {
        LoadStatsSnapshot {
            frames_loaded: self.stats.frames_loaded.load(Ordering::Relaxed),
            frames_replaced: self.stats.frames_replaced.load(Ordering::Relaxed),
            clips_dropped: self.stats.clips_dropped.load(Ordering::Relaxed),
        }
    }

    /// Whether loading has found this clip to have no readable frame.
    pub fn is_dropped(&self, clip: usize) -> bool {
        self.clip_state[clip].load(Ordering::Relaxed) == CLIP_DEAD
    }

    /// Frame `frame` of clip `clip`, or the nearest readable frame of the same clip (earlier first
    /// on a tie), counting the replacement. `None` when no frame of the clip can be read: the clip
    /// is then marked dropped and counted once.
    pub fn read_frame(&self, clip: usize, frame: u32) -> Option<(u32, Arc<RgbImage>)> {
        if self.is_dropped(clip) {
            return None;
        }
        let c = &self.clips[clip];
        let frame = frame.clamp(c.start_frame, c.stop_frame);
        if let Ok(img) = self.source.load(&c.video_id, frame) {
            self.stats.frames_loaded.fetch_add(1, Ordering::Relaxed);
            return Some((frame, img));
        }
        let reach = (frame - c.start_frame).max(c.stop_frame - frame);
        for d in 1..=reach {
            for f in [frame.checked_sub(d), frame.checked_add(d)].into_iter().flatten() {
                if f < c.start_frame || f > c.stop_frame {
                    continue;
                }
                if let Ok(img) = self.source.load(&c.video_id, f) {
                    self.stats.frames_loaded.fetch_add(1, Ordering::Relaxed);
                    self.stats.frames_replaced.fetch_add(1, Ordering::Relaxed);
                    return Some((f, img));
                }
            }
        }
        if self.clip_state[clip].swap(CLIP_DEAD, Ordering::Relaxed) != CLIP_DEAD {
            self.stats.clips_dropped.fetch_add(1, Ordering::Relaxed);
        }
        None
    }

    /// Looks at every frame of every clip (with `decode`, decodes each), counts what is found,
    /// missing and unreadable, and removes clips with no readable frame and instructions left with
    /// no clip. `progress` is called with (clips done, clips in all).
    pub fn check(&mut self, decode: bool, mut progress: impl FnMut(usize, usize)) -> Result<CheckReport> {
        let mut report = CheckReport::default();
        let mut keep = vec![false; self.clips.len()];
        let total = self.clips.len();
        // Video by video, so frames shared by overlapping clips are looked at once while only one
        // video's frames are remembered.
        let mut by_video: Vec<usize> = (0..total).collect();
        by_video.sort_by(|&a, &b| self.clips[a].video_id.cmp(&self.clips[b].video_id));
        let mut seen: HashMap<u32, FrameStatus> = HashMap::new();
        for (done, &i) in by_video.iter().enumerate() {
            let c = &self.clips[i];
            if done > 0 && self.clips[by_video[done - 1]].video_id != c.video_id {
                seen.clear();
            }
            let mut readable = false;
            for f in c.start_frame..=c.stop_frame {
                let status = *seen.entry(f).or_insert_with(|| {
                    let s = self.source.probe(&c.video_id, f, decode);
                    let (count, examples) = match s {
                        FrameStatus::Found => (&mut report.frames_found, None),
                        FrameStatus::Missing => {
                            (&mut report.frames_missing, Some(&mut report.missing_examples))
                        }
                        FrameStatus::Unreadable => {
                            (&mut report.frames_unreadable, Some(&mut report.unreadable_examples))
                        }
                    };
                    *count += 1;
                    if let Some(list) = examples.filter(|l| l.len() < CHECK_EXAMPLES) {
                        list.push(self.source.locate(&c.video_id, f));
                    }
                    s
                });
                readable |= status == FrameStatus::Found;
            }
            keep[i] = readable;
            progress(done + 1, total);
        }
        drop(seen);
        report.clips_dropped = keep.iter().filter(|k| !**k).count();
        let before = self.instructions.len();
        self.retain_clips(&keep);
        report.instructions_dropped = before - self.instructions.len();
        report.clips = self.clips.len();
        report.instructions = self.instructions.len();
        let mut lengths: Vec<u32> = self.clips.iter().map(|c| c.len()).collect();
        lengths.sort_unstable();
        if !lengths.is_empty() {
            report.length_min = lengths[0];
            report.length_max = *lengths.last().unwrap();
            report.length_median = lengths[lengths.len() / 2];
            report.length_mean = lengths.iter().map(|&l| l as f64).sum::<f64>() / lengths.len() as f64;
        }
        if self.clips.is_empty() {
            return Err(Error::invalid(
                "dataset",
                format!(
                    "{}: no clip has a readable frame ({} frames missing, {} unreadable, {} found)",
                    self.name, report.frames_missing, report.frames_unreadable, report.frames_found
                ),
            ));
        }
        Ok(report)
    }

    fn retain_clips(&mut self, keep: &[bool]) {
        let old_clips = std::mem::take(&mut self.clips);
        let old_instr = std::mem::take(&mut self.instructions);
        let mut new_index = vec![usize::MAX; old_instr.len()];
        for (i, c) in old_clips.into_iter().enumerate() {
            if !keep[i] {
                continue;
            }
            let k = c.instruction;
            if new_index[k] == usize::MAX {
                new_index[k] = self.instructions.len();
                self.instructions.push(Instruction { text: old_instr[k].text.clone(), clips: Vec::new() });
            }
            let nk = new_index[k];
            self.instructions[nk].clips.push(self.clips.len());
            self.clips.push(Clip { instruction: nk, ..c });
        }
        self.clip_state = (0..self.clips.len()).map(|_| AtomicU8::new(CLIP_UNKNOWN)).collect();
    }
}
