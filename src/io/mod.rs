//! Files the engine reads and writes: tensors in the safetensors format (objective inputs and
//! outputs, model checkpoints).

pub mod file;
pub mod safetensors;

pub use self::file::{refuse_overwriting_input, write_atomic};
pub use self::safetensors::{TensorFile, write_f32};
