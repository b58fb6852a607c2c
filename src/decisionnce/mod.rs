//! DecisionNCE (ICML 2024): trajectory-level InfoNCE between video segments and their language
//! instructions. [`objective`] holds the P and T objectives and the CLIP baseline.

pub mod objective;

pub use objective::{DEFAULT_LOGIT_SCALE, Objective, ObjectiveOutput, TRANSITION_EPS, Variant};
