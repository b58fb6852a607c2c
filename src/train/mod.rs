//! Training: the optimizer and learning-rate schedule (the training loop builds on these).

pub mod checkpoint;
pub mod gradcache;
pub mod optim;
pub mod run;
pub mod schedule;

pub use optim::{Adam, AdamConfig};
pub use schedule::CosineSchedule;
