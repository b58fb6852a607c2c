//! The zero-shot reward DecisionNCE gives downstream: how much a frame step moves the visual
//! embedding towards the instruction, r_t = cos(phi(o_{t+1}), psi(l)) - cos(phi(o_t), psi(l)).

use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::ops::MatmulOptions;
use crate::tensor::Tensor;

/// Per-frame similarities to the instruction and the rewards between consecutive frames.
#[derive(Clone, Debug, PartialEq)]
pub struct Rewards {
    /// cos(phi(o_t), psi(l)) for every frame t.
    pub similarity: Vec<f32>,
    /// r_t for t = 0 .. T - 2 (one per frame step).
    pub rewards: Vec<f32>,
}

impl Rewards {
    /// The sum of the rewards: cos(last frame) - cos(first frame).
    pub fn total(&self) -> f32 {
        self.rewards.iter().sum()
    }
}

/// Rewards of frame features [T, D] (T >= 1, in time order) for one text feature `[D]` or [1, D].
pub fn zero_shot_rewards(frames: &Tensor, text: &Tensor) -> Result<Rewards> {
    let op = "zero_shot_rewards";
    let [t, d] = *frames.shape() else {
        return Err(Error::shape(op, format!("frame features must be [T, D], got {:?}", frames.shape())));
    };
    if text.numel() != d || text.rank() > 2 || t == 0 {
        return Err(Error::shape(
            op,
            format!("one text feature of {d} values for {t} frames of [T, {d}], got text {:?}", text.shape()),
        ));
    }
    let f = frames.l2_normalize(0.0)?;
    let l = text.reshape(&[1, d])?.l2_normalize(0.0)?;
    let similarity = f.matmul_t(&l, MatmulOptions { trans_a: false, trans_b: true })?.to_vec()?;
    let rewards = similarity.windows(2).map(|w| w[1] - w[0]).collect();
    Ok(Rewards { similarity, rewards })
}

/// A reward curve needs at least two frames: the error says how many there are.
pub fn check_frame_count(frames: usize) -> Result<()> {
    if frames < 2 {
        return Err(Error::invalid("reward", format!("needs at least two frames, got {frames}")));
    }
    Ok(())
}

/// [`zero_shot_rewards`] of host features: `frames` [T, D] (T * D values, D the length of
/// `text`) and one text feature `[D]`.
pub fn zero_shot_rewards_of(gpu: &Gpu, frames: &[f32], text: &[f32]) -> Result<Rewards> {
    let d = text.len();
    if d == 0 || !frames.len().is_multiple_of(d) {
        return Err(Error::shape(
            "zero_shot_rewards",
            format!("{} frame feature values are not whole rows of the text feature's {d}", frames.len()),
        ));
    }
    zero_shot_rewards(
        &Tensor::from_slice(gpu, frames, &[frames.len() / d, d])?,
        &Tensor::from_slice(gpu, text, &[d])?,
    )
}

/// Plain-CPU reference (f64).
pub mod cpu {
    /// Rewards of frames `[T][D]` for text `[D]`.
    pub fn zero_shot_rewards(frames: &[Vec<f32>], text: &[f32]) -> Vec<f64> {
        let norm = |v: &[f32]| v.iter().map(|&x| x as f64 * x as f64).sum::<f64>().sqrt();
        let tn = norm(text);
        let cos: Vec<f64> = frames
            .iter()
            .map(|f| f.iter().zip(text).map(|(&a, &b)| a as f64 * b as f64).sum::<f64>() / (norm(f) * tn))
            .collect();
        cos.windows(2).map(|w| w[1] - w[0]).collect()
    }
}
