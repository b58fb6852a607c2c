//! The frames the baselines' objectives read from one clip `[start, stop]`, in their official
//! stacking order. Every mode first draws the segment (o_0, o_g): two distinct frames uniformly
//! at random, sorted, as the DecisionNCE loader draws its start and goal (one frame twice when
//! the clip has one).
//!
//! - VIP: (o_0, o_g, o_s, o_{s+1}), s uniform in [o_0, o_g), s + 1 clipped to o_g (VIP's
//!   loader: `s0 = randint(start, end)`, `s1 = min(s0 + 1, end)`).
//! - LIV: VIP's four and a fifth frame uniform in the clip's last 5% (at least its last frame),
//!   the one its image-text term reads.
//! - R3M: (o_0, o_g, o_s0, o_s1, o_s2) with o_s0 < o_s1 < o_s2 drawn as three sorted distinct
//!   frames of [o_0, o_g] (repeats only when the segment has fewer than three frames).

use super::sampling::{SamplingMode, sample_frames};
use rand::Rng;

/// The frames of `mode` (one of the baselines') from the clip `start..=stop`.
pub fn draw(mode: SamplingMode, start: u32, stop: u32, rng: &mut impl Rng) -> Vec<u32> {
    let segment = sample_frames(SamplingMode::Official, start, stop, 2, rng);
    let (o0, og) = (segment[0], segment[1]);
    match mode {
        SamplingMode::R3m => {
            let mut frames = vec![o0, og];
            frames.extend(sample_frames(SamplingMode::Official, o0, og, 3, rng));
            frames
        }
        _ => {
            let s = if og > o0 { rng.random_range(o0..og) } else { o0 };
            let mut frames = vec![o0, og, s, (s + 1).min(og)];
            if mode == SamplingMode::Liv {
                let tail = ((stop - start) as f64 * 0.05) as u32;
                frames.push(rng.random_range(stop - tail..=stop));
            }
            frames
        }
    }
}
