//! Files the engine reads and writes: tensors in the safetensors format (objective inputs and
//! outputs, model checkpoints), writing files safely (`file`), and images (`image`: the decoding rule every image reader uses).

pub mod file;
pub mod image;
pub mod safetensors;

pub use self::file::{refuse_overwrite_input, write_atomic};
pub use self::safetensors::{TensorFile, write_f32};
