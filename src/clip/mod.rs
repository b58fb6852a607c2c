//! CLIP: configuration, the ModifiedResNet image encoder and the text transformer.

pub mod config;
pub mod vision;

pub use config::{ClipConfig, ShapeSource, Shapes, TensorSpec, TextConfig, VisionConfig};
pub use vision::ModifiedResNet;
