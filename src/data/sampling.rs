//! Which instructions go in a batch, which clip stands for each, and which frames of it.
//!
//! An epoch is one pass over the distinct instructions in an order shuffled from (seed, epoch);
//! batch `b` of the epoch takes the next `batch_size` of them, so no batch holds one instruction
//! twice (a duplicate would be a false negative for the InfoNCE loss). The remainder that does not
//! fill a batch is left out of that epoch, as `drop_last` does in the official loader. Every random
//! choice of a sample comes from its own generator seeded by (seed, epoch, sample index), so a
//! batch is the same whichever thread builds it and whenever.

use crate::error::{Error, Result};
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

/// How the frames of a segment are drawn from a clip `[start, stop]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum SamplingMode {
    /// F distinct frames uniformly at random, sorted (the official code's `random.sample`).
    #[default]
    Official,
    /// Start uniform, then each next frame uniform among the frames after the previous one
    /// (section 3.2 of the paper and its appendix), leaving room for the frames still to come.
    Paper,
    /// VIP's four frames, LIV's five and R3M's five, in their official stacking order
    /// ([`super::baseline_frames`]); chosen with the loss, not by `--sampling`.
    Vip,
    Liv,
    R3m,
}

impl SamplingMode {
    pub fn parse(s: &str) -> std::result::Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "official" => Ok(SamplingMode::Official),
            "paper" => Ok(SamplingMode::Paper),
            other => Err(format!("unknown sampling mode '{other}' (expected official or paper)")),
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            SamplingMode::Official => "official",
            SamplingMode::Paper => "paper",
            SamplingMode::Vip => "vip",
            SamplingMode::Liv => "liv",
            SamplingMode::R3m => "r3m",
        }
    }

    /// The frames per segment this mode always draws, when it fixes them (the baselines').
    pub fn fixed_frames(self) -> Option<usize> {
        match self {
            SamplingMode::Official | SamplingMode::Paper => None,
            SamplingMode::Vip => Some(4),
            SamplingMode::Liv | SamplingMode::R3m => Some(5),
        }
    }
}

impl std::fmt::Display for SamplingMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Draws `count` frame numbers from the clip `start..=stop`, in time order (the baselines'
/// modes: in their stacking order, `count` being theirs).
///
/// Both modes give strictly increasing frames when the clip has at least `count` frames. A clip
/// shorter than that gives every frame once and the rest drawn again uniformly (sorted, so some
/// frames repeat): a short clip still yields a segment instead of ending the run.
pub fn sample_frames(
    mode: SamplingMode,
    start: u32,
    stop: u32,
    count: usize,
    rng: &mut impl Rng,
) -> Vec<u32> {
    if mode.fixed_frames().is_some() {
        return super::baseline_frames::draw(mode, start, stop, rng);
    }
    let len = (stop - start) as usize + 1;
    if count == 0 {
        return Vec::new();
    }
    if len < count {
        let mut frames: Vec<u32> = (start..=stop).collect();
        for _ in len..count {
            frames.push(rng.random_range(start..=stop));
        }
        frames.sort_unstable();
        return frames;
    }
    match mode {
        SamplingMode::Official => {
            let mut frames: Vec<u32> =
                rand::seq::index::sample(rng, len, count).into_iter().map(|i| start + i as u32).collect();
            frames.sort_unstable();
            frames
        }
        // Paper (the baselines' modes were drawn above).
        _ => {
            let mut frames = Vec::with_capacity(count);
            let mut lo = start;
            for k in 0..count {
                // Frame k may go no later than leaves one frame for each still to draw.
                let hi = stop - (count - 1 - k) as u32;
                let f = rng.random_range(lo..=hi);
                frames.push(f);
                lo = f + 1;
            }
            frames
        }
    }
}

/// Mixes a seed with two counters into a well-spread 64-bit seed (splitmix64 finaliser).
pub fn mix_seed(seed: u64, a: u64, b: u64) -> u64 {
    fn fin(mut z: u64) -> u64 {
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    let mut h = fin(seed.wrapping_add(0x9e37_79b9_7f4a_7c15));
    h = fin(h ^ a.wrapping_mul(0x9e37_79b9_7f4a_7c15));
    fin(h ^ b.wrapping_mul(0xc2b2_ae3d_27d4_eb4f).wrapping_add(1))
}

/// Tag that keeps the epoch shuffle's generator apart from the samples'.
const SHUFFLE_STREAM: u64 = u64::MAX;

/// Batches of distinct instructions, epoch by epoch.
#[derive(Clone, Debug)]
pub struct Sampler {
    pub instructions: usize,
    pub batch_size: usize,
    pub frames: usize,
    pub mode: SamplingMode,
    pub seed: u64,
}

impl Sampler {
    /// Checks that `instructions` distinct instructions fill at least one batch.
    pub fn new(
        instructions: usize,
        batch_size: usize,
        frames: usize,
        mode: SamplingMode,
        seed: u64,
    ) -> Result<Sampler> {
        if batch_size == 0 {
            return Err(Error::invalid("sampler", "the batch size must be at least 1"));
        }
        if frames == 0 {
            return Err(Error::invalid("sampler", "a segment needs at least 1 frame"));
        }
        if let Some(fixed) = mode.fixed_frames().filter(|&f| f != frames) {
            return Err(Error::invalid(
                "sampler",
                format!("{mode} sampling draws {fixed} frames per segment, not {frames}"),
            ));
        }
        if instructions < batch_size {
            return Err(Error::invalid(
                "sampler",
                format!(
                    "a batch of {batch_size} needs {batch_size} distinct instructions, but the dataset has \
                     {instructions}"
                ),
            ));
        }
        Ok(Sampler { instructions, batch_size, frames, mode, seed })
    }

    /// Full batches in one pass over the instructions.
    pub fn batches_per_epoch(&self) -> u64 {
        (self.instructions / self.batch_size) as u64
    }

    /// The instruction order of an epoch.
    pub fn epoch_order(&self, epoch: u64) -> Vec<u32> {
        let mut order: Vec<u32> = (0..self.instructions as u32).collect();
        let mut rng = StdRng::seed_from_u64(mix_seed(self.seed, epoch, SHUFFLE_STREAM));
        order.shuffle(&mut rng);
        order
    }

    /// The instructions of batch `batch` of an epoch, given that epoch's order.
    pub fn batch_of<'a>(&self, order: &'a [u32], batch: u64) -> &'a [u32] {
        let b = batch as usize * self.batch_size;
        &order[b..b + self.batch_size]
    }

    /// The generator of sample `j` of batch `batch`: a function of (seed, epoch, index) only.
    pub fn sample_rng(&self, epoch: u64, batch: u64, j: usize) -> StdRng {
        let index = batch * self.batch_size as u64 + j as u64;
        StdRng::seed_from_u64(mix_seed(self.seed, epoch, index))
    }

    /// The frames of one segment from clip `start..=stop`.
    pub fn frames_of(&self, start: u32, stop: u32, rng: &mut impl Rng) -> Vec<u32> {
        sample_frames(self.mode, start, stop, self.frames, rng)
    }
}
