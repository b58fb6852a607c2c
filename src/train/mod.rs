//! Training: the optimizer, learning-rate schedule, gradient cache, the loop behind
//! `decisionnce train`, its checkpoints and the zero-shot video evaluation.

pub mod checkpoint;
pub mod eval;
pub mod gradcache;
pub mod lock;
pub mod optim;
pub mod run;
pub mod schedule;
pub mod start;

pub use optim::{Adam, AdamConfig};
pub use schedule::CosineSchedule;
