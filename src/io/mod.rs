//! The host formats of tensors and the files the engine reads and writes: tensors on the host
//! (`host_tensor`: [`HostTensor`], [`DType`]), state dicts read from safetensors or PyTorch `.pth`
//! and saved as safetensors (`state_dict`), the `.pth` archive (`pth`) and its pickle machine
//! (`pickle`), safetensors reading and writing (`safetensors`: objective inputs and outputs, model
//! and training checkpoints), writing files safely (`file`), frame sequences named by folders or patterns
//! (`frame_list`), and images (`image`: the decoding rule
//! every image reader uses).

pub mod file;
pub mod frame_list;
pub mod host_tensor;
pub mod image;
pub mod pickle;
pub mod pth;
pub mod safetensors;
pub mod state_dict;

pub use self::file::{refuse_overwrite_input, require_file, write_atomic};
pub use self::frame_list::expand_frames;
pub use self::host_tensor::{DType, HostTensor};
pub use self::safetensors::{TensorFile, write_f32};
pub use self::state_dict::{Format, StateDict};
