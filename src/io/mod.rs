//! Files the engine reads and writes: tensors in the safetensors format (objective inputs and
//! outputs, model checkpoints).

pub mod safetensors;

pub use self::safetensors::{TensorFile, write_f32};
