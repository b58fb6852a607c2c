//! Training: the optimizer, learning-rate schedule, gradient cache, the loop behind
//! `decisionnce train` and its checkpoints (the zero-shot video evaluation it runs is in
//! [`crate::eval`]).

pub mod checkpoint;
pub mod gradcache;
pub mod lock;
pub mod optim;
pub mod optim_group;
pub mod run;
pub mod scaler;
pub mod schedule;
pub mod start;

pub use optim::{Adam, AdamConfig};
pub use scaler::{LossScale, ScalerState};
pub use schedule::CosineSchedule;
