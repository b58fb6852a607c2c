//! DecisionNCE (ICML 2024): trajectory-level InfoNCE between video segments and their language
//! instructions. [`objective`] holds the P and T objectives and the CLIP baseline, [`reward`] the
//! zero-shot reward of a frame sequence for an instruction, [`baselines`] the paper's VIP, LIV and
//! R3M objectives.

pub mod baselines;
pub mod objective;
pub mod reward;

pub use baselines::{Baseline, BaselineKind, Loss, LossName, RewardHead};
pub use objective::{
    DEFAULT_LOGIT_SCALE, Evaluation, LogitScale, MAX_LOGIT_SCALE, Objective, ObjectiveOutput, TRANSITION_EPS,
    Variant, learned_scale,
};
pub use reward::{Rewards, check_frame_count, zero_shot_rewards, zero_shot_rewards_of};
