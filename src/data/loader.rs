//! Background decoding and augmentation into a bounded queue of ready batches.
//!
//! Threads take samples (not whole batches) one at a time, so a large batch is spread over all
//! threads and at most `prefetch` batches are held in memory however many threads there are. A
//! sample's result depends only on (seed, epoch, sample index) and the data, and batches are
//! handed out in order, so the sequence is the same for any thread count and any scheduling.

use super::Dataset;
use super::augment::{Augment, CropBox};
use super::sampling::{Sampler, SamplingMode};
use crate::error::{Error, Result};
use rand::rngs::StdRng;
use rand::{Rng, RngCore, SeedableRng};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;

/// What the loader produces and how.
#[derive(Clone, Debug)]
pub struct LoaderConfig {
    /// Segments per batch, each of a different instruction.
    pub batch_size: usize,
    /// Frames per segment (2: start and goal).
    pub frames: usize,
    pub mode: SamplingMode,
    pub augment: Augment,
    /// Background threads (at least 1).
    pub threads: usize,
    /// Batches decoded ahead of the consumer, at most (at least 1).
    pub prefetch: usize,
    pub seed: u64,
    /// Mirrored instruction pairs (indices into the dataset's instructions) that share a batch
    /// (see [`Sampler::with_pairs`]); empty for plain shuffling.
    pub pairs: Vec<[u32; 2]>,
    /// Each instruction's near-duplicates, packed into its batches as hard negatives (see
    /// [`Sampler::with_neighbours`]); empty for none.
    pub neighbours: Vec<Vec<u32>>,
    /// Only these samples of every batch are built (a rank's share under data parallelism);
    /// `None`: all of them. A sample depends only on the seed, the epoch, the batch and its own
    /// index, so the shards of loaders with the same settings make up exactly the batch one
    /// loader builds, and each decodes only its share.
    pub rows: Option<std::ops::Range<usize>>,
}

impl Default for LoaderConfig {
    fn default() -> Self {
        LoaderConfig {
            batch_size: 64,
            frames: 2,
            mode: SamplingMode::Official,
            augment: Augment::default(),
            threads: std::thread::available_parallelism().map(|n| n.get()).unwrap_or(2),
            prefetch: 2,
            seed: 0,
            pairs: Vec::new(),
            neighbours: Vec::new(),
            rows: None,
        }
    }
}

/// Where the loader stands: the batch it will hand out next. Saved with a training checkpoint
/// and given to [`Loader::resume`] to go on with the identical sequence.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct LoaderPosition {
    pub seed: u64,
    pub epoch: u64,
    pub batch: u64,
}

impl LoaderPosition {
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("a position serialises")
    }
    pub fn from_json(s: &str) -> Result<LoaderPosition> {
        serde_json::from_str(s).map_err(|e| Error::invalid("loader position", format!("'{s}': {e}")))
    }
}

/// One batch (or, with [`LoaderConfig::rows`], one share of it), ready for upload.
#[derive(Clone, Debug, PartialEq)]
pub struct Batch {
    pub epoch: u64,
    /// Batch number within the epoch.
    pub index: u64,
    /// [B, F, 3, H, W], CLIP-normalised.
    pub pixels: Vec<f32>,
    pub shape: [usize; 5],
    /// Per sample: instruction index into the dataset's instructions, and its text.
    pub instructions: Vec<usize>,
    pub texts: Vec<String>,
    /// Per sample: the clip used.
    pub clips: Vec<usize>,
    /// Per sample: the frame numbers read (after any replacement of unreadable frames).
    pub frames: Vec<Vec<u32>>,
    /// Per sample: the crop shared by its frames.
    pub crops: Vec<CropBox>,
}

impl Batch {
    /// The floats of sample `j`: [F, 3, H, W].
    pub fn segment(&self, j: usize) -> &[f32] {
        let n = self.shape[1] * self.shape[2] * self.shape[3] * self.shape[4];
        &self.pixels[j * n..(j + 1) * n]
    }
}

struct Sample {
    instruction: usize,
    clip: usize,
    frames: Vec<u32>,
    crop: CropBox,
    pixels: Vec<f32>,
}

struct Pending {
    samples: Vec<Option<Sample>>,
    remaining: usize,
    error: Option<Error>,
    /// The assembled batch (or its error), once every sample is in.
    ready: Option<Result<Batch>>,
}

struct State {
    /// Next (batch, sample) to hand to a thread; batches count from the loader's start.
    claim_batch: u64,
    claim_sample: usize,
    /// Next batch to give the consumer.
    deliver: u64,
    pending: BTreeMap<u64, Pending>,
    stop: bool,
}

struct Shared {
    state: Mutex<State>,
    /// Threads wait here for room in the queue.
    room: Condvar,
    /// The consumer waits here for a finished batch.
    done: Condvar,
}

fn lock(m: &Mutex<State>) -> MutexGuard<'_, State> {
    // A panic inside a sample is caught, so poisoning only means a bug elsewhere; go on.
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// What every thread needs to build a sample.
struct Job {
    dataset: Arc<Dataset>,
    sampler: Sampler,
    augment: Augment,
    /// Absolute batch number (epoch * batches_per_epoch + batch) of the loader's first batch.
    start: u64,
    /// The samples of each batch this loader builds.
    rows: std::ops::Range<usize>,
}

impl Job {
    fn locate(&self, batch: u64) -> (u64, u64) {
        let abs = self.start + batch;
        let per = self.sampler.batches_per_epoch();
        (abs / per, abs % per)
    }
}

/// The largest batch of pixels the loader builds (the official batch, 1024 segments of two 224 px
/// frames, is 1.2 GiB).
pub const MAX_BATCH_BYTES: u64 = 16 << 30;

/// Batches of augmented segments, built on background threads.
pub struct Loader {
    shared: Arc<Shared>,
    job: Arc<Job>,
    threads: Vec<JoinHandle<()>>,
}

impl Loader {
    /// Starts at batch 0 of epoch 0 for `cfg.seed`.
    pub fn new(dataset: Arc<Dataset>, cfg: LoaderConfig) -> Result<Loader> {
        let pos = LoaderPosition { seed: cfg.seed, epoch: 0, batch: 0 };
        Loader::resume(dataset, cfg, pos)
    }

    /// Starts at `position` (its seed replaces `cfg.seed`): the batches that follow are the ones
    /// the saving loader would have handed out next.
    pub fn resume(dataset: Arc<Dataset>, cfg: LoaderConfig, position: LoaderPosition) -> Result<Loader> {
        dataset.require_instructions(cfg.batch_size.max(1))?;
        cfg.augment.validate()?;
        let rows = cfg.rows.clone().unwrap_or(0..cfg.batch_size);
        if rows.is_empty() || rows.end > cfg.batch_size {
            return Err(Error::invalid(
                "loader",
                format!("rows {rows:?} are not a non-empty share of a batch of {}", cfg.batch_size),
            ));
        }
        // A batch is one host buffer: refuse sizes that cannot be allocated before trying.
        let bytes = (rows.len() as u128) * (cfg.frames as u128) * (cfg.augment.frame_len() as u128) * 4;
        if bytes > MAX_BATCH_BYTES as u128 {
            return Err(Error::invalid(
                "loader",
                format!(
                    "a batch of {} segments x {} frames x 3 x {r} x {r} pixels needs {:.1} GiB of host memory, \
                     more than the loader's limit of {} GiB",
                    rows.len(),
                    cfg.frames,
                    bytes as f64 / (1u64 << 30) as f64,
                    MAX_BATCH_BYTES >> 30,
                    r = cfg.augment.resolution,
                ),
            ));
        }
        let sampler =
            Sampler::new(dataset.instructions().len(), cfg.batch_size, cfg.frames, cfg.mode, position.seed)?
                .with_pairs(cfg.pairs.clone())?
                .with_neighbours(cfg.neighbours.clone())?;
        let per = sampler.batches_per_epoch();
        if position.batch >= per {
            return Err(Error::invalid(
                "loader",
                format!(
                    "position batch {} of epoch {} is past the {per} batches of an epoch (did the dataset or \
                     the batch size change?)",
                    position.batch, position.epoch
                ),
            ));
        }
        let start = position.epoch.checked_mul(per).and_then(|e| e.checked_add(position.batch));
        let Some(start) = start else {
            return Err(Error::invalid("loader", format!("position epoch {} is too large", position.epoch)));
        };
        let first = rows.start;
        let job = Arc::new(Job { dataset, sampler, augment: cfg.augment.clone(), start, rows });
        let shared = Arc::new(Shared {
            state: Mutex::new(State {
                claim_batch: 0,
                claim_sample: first,
                deliver: 0,
                pending: BTreeMap::new(),
                stop: false,
            }),
            room: Condvar::new(),
            done: Condvar::new(),
        });
        let prefetch = cfg.prefetch.max(1) as u64;
        let mut loader = Loader { shared, job, threads: Vec::new() };
        for t in 0..cfg.threads.max(1) {
            let (shared, job) = (loader.shared.clone(), loader.job.clone());
            // On failure, dropping `loader` stops and joins the threads already started.
            let handle = std::thread::Builder::new()
                .name(format!("data-loader-{t}"))
                .spawn(move || worker(&shared, &job, prefetch))
                .map_err(|e| Error::invalid("loader", format!("could not start a loader thread: {e}")))?;
            loader.threads.push(handle);
        }
        Ok(loader)
    }

    /// The batch that [`Loader::next_batch`] returns next.
    pub fn position(&self) -> LoaderPosition {
        let (epoch, batch) = self.job.locate(lock(&self.shared.state).deliver);
        LoaderPosition { seed: self.job.sampler.seed, epoch, batch }
    }

    pub fn batches_per_epoch(&self) -> u64 {
        self.job.sampler.batches_per_epoch()
    }

    pub fn dataset(&self) -> &Arc<Dataset> {
        &self.job.dataset
    }

    /// The next batch, waiting for the threads when it is not ready yet. An error (a sample
    /// that could not be built) is returned in its place, and the loader goes on after it.
    pub fn next_batch(&mut self) -> Result<Batch> {
        let mut st = lock(&self.shared.state);
        loop {
            let d = st.deliver;
            if let Some(ready) = st.pending.get_mut(&d).and_then(|p| p.ready.take()) {
                st.pending.remove(&d);
                st.deliver += 1;
                drop(st);
                self.shared.room.notify_all();
                return ready;
            }
            st = self.shared.done.wait(st).unwrap_or_else(|p| p.into_inner());
        }
    }
}

/// Joins a batch's samples into one [B, F, 3, H, W] buffer (on the thread that finished the
/// batch, so the consumer only takes it).
fn assemble(
    job: &Job,
    epoch: u64,
    index: u64,
    samples: Vec<Option<Sample>>,
    error: Option<Error>,
) -> Result<Batch> {
    if let Some(e) = error {
        return Err(e);
    }
    let r = job.augment.resolution;
    let shape = [job.rows.len(), job.sampler.frames, 3, r, r];
    let b = shape[0];
    let mut batch = Batch {
        epoch,
        index,
        pixels: Vec::with_capacity(shape.iter().product()),
        shape,
        instructions: Vec::with_capacity(b),
        texts: Vec::with_capacity(b),
        clips: Vec::with_capacity(b),
        frames: Vec::with_capacity(b),
        crops: Vec::with_capacity(b),
    };
    let instructions = job.dataset.instructions();
    for s in samples.into_iter() {
        let s = s.expect("every sample of a finished batch is present");
        batch.pixels.extend_from_slice(&s.pixels);
        batch.texts.push(instructions[s.instruction].text.clone());
        batch.instructions.push(s.instruction);
        batch.clips.push(s.clip);
        batch.frames.push(s.frames);
        batch.crops.push(s.crop);
    }
    Ok(batch)
}

impl Iterator for Loader {
    type Item = Result<Batch>;
    fn next(&mut self) -> Option<Result<Batch>> {
        Some(self.next_batch())
    }
}

impl Drop for Loader {
    fn drop(&mut self) {
        lock(&self.shared.state).stop = true;
        self.shared.room.notify_all();
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

fn worker(shared: &Shared, job: &Job, prefetch: u64) {
    let rows = job.rows.clone();
    // The epoch order last used by this thread (recomputed only when the epoch changes).
    let mut order: Option<(u64, Vec<u32>)> = None;
    loop {
        let (batch, j) = {
            let mut st = lock(&shared.state);
            loop {
                if st.stop {
                    return;
                }
                if st.claim_batch < st.deliver + prefetch {
                    break;
                }
                st = shared.room.wait(st).unwrap_or_else(|p| p.into_inner());
            }
            let (batch, j) = (st.claim_batch, st.claim_sample);
            if j == rows.start {
                st.pending.insert(
                    batch,
                    Pending {
                        samples: rows.clone().map(|_| None).collect(),
                        remaining: rows.len(),
                        error: None,
                        ready: None,
                    },
                );
            }
            st.claim_sample += 1;
            if st.claim_sample == rows.end {
                st.claim_sample = rows.start;
                st.claim_batch += 1;
            }
            (batch, j)
        };
        let (epoch, index) = job.locate(batch);
        if order.as_ref().map(|(e, _)| *e != epoch).unwrap_or(true) {
            order = Some((epoch, job.sampler.epoch_order(epoch)));
        }
        let ord = &order.as_ref().unwrap().1;
        let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            build_sample(&job.dataset, &job.sampler, &job.augment, ord, epoch, index, j)
        }))
        .unwrap_or_else(|panic| {
            let what = panic
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_default();
            Err(Error::invalid("loader", format!("building sample {j} of batch {index} panicked: {what}")))
        });
        let mut st = lock(&shared.state);
        let Some(p) = st.pending.get_mut(&batch) else { continue };
        match result {
            Ok(s) => p.samples[j - rows.start] = Some(s),
            Err(e) => {
                if p.error.is_none() {
                    p.error = Some(e);
                }
            }
        }
        p.remaining -= 1;
        if p.remaining == 0 {
            let (samples, error) = (std::mem::take(&mut p.samples), p.error.take());
            drop(st);
            let ready = assemble(job, epoch, index, samples, error);
            let mut st = lock(&shared.state);
            if let Some(p) = st.pending.get_mut(&batch) {
                p.ready = Some(ready);
            }
            drop(st);
            shared.done.notify_all();
        }
    }
}

/// Sample `j` of batch `index` of `epoch`: its instruction's segment, or when every clip of that
/// instruction is unreadable, a segment of a replacement instruction not in the batch.
fn build_sample(
    dataset: &Dataset,
    sampler: &Sampler,
    augment: &Augment,
    order: &[u32],
    epoch: u64,
    index: u64,
    j: usize,
) -> std::result::Result<Sample, Error> {
    let mut rng = sampler.sample_rng(epoch, index, j);
    let in_batch = sampler.batch_of(order, index);
    let own = in_batch[j] as usize;
    if let Some(s) = try_instruction(dataset, sampler, augment, own, &mut rng) {
        return Ok(s);
    }
    // Replacements: the instructions outside this batch, after it in the epoch order; sample j
    // takes every B-th of them from the j-th, so two samples never pick the same one.
    let b = sampler.batch_size;
    let end = (index as usize + 1) * b;
    let rest: Vec<u32> = order[end..].iter().chain(&order[..index as usize * b]).copied().collect();
    for &k in rest.iter().skip(j).step_by(b) {
        if let Some(s) = try_instruction(dataset, sampler, augment, k as usize, &mut rng) {
            return Ok(s);
        }
    }
    Err(Error::invalid(
        "loader",
        format!(
            "no clip of instruction '{}' has a readable frame, and no other instruction could replace it in \
             batch {index} of epoch {epoch}",
            dataset.instructions()[own].text
        ),
    ))
}

/// A segment of instruction `k`: a random clip, then another in a random rotation while the
/// chosen one has no readable frame. `None` when none has.
fn try_instruction(
    dataset: &Dataset,
    sampler: &Sampler,
    augment: &Augment,
    k: usize,
    rng: &mut StdRng,
) -> Option<Sample> {
    let clips = &dataset.instructions()[k].clips;
    let first = rng.random_range(0..clips.len());
    for t in 0..clips.len() {
        // Drawn whether or not the clip is known to be dropped, so the stream of draws, and with
        // it every later sample, does not depend on what other threads found first.
        let mut srng = StdRng::seed_from_u64(rng.next_u64());
        let ci = clips[(first + t) % clips.len()];
        if dataset.is_dropped(ci) {
            continue;
        }
        let c = &dataset.clips()[ci];
        let wanted = sampler.frames_of(c.start_frame, c.stop_frame, &mut srng);
        let mut frames = Vec::with_capacity(wanted.len());
        let mut images = Vec::with_capacity(wanted.len());
        for &f in &wanted {
            match dataset.read_frame(ci, f) {
                Some((got, img)) => {
                    frames.push(got);
                    images.push(img);
                }
                None => break,
            }
        }
        if images.len() < wanted.len() {
            continue;
        }
        let (w, h) = images[0].dimensions();
        let params = augment.draw(w, h, images.len(), &mut srng);
        let refs: Vec<&image::RgbImage> = images.iter().map(|i| i.as_ref()).collect();
        let mut pixels = vec![0.0f32; images.len() * augment.frame_len()];
        augment.apply(&refs, &params, &mut pixels);
        return Some(Sample { instruction: k, clip: ci, frames, crop: params.crop, pixels });
    }
    None
}
