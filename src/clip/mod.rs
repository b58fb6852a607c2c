//! CLIP: configuration, tokenizer, image preprocessing, and the encoders (the ModifiedResNet image
//! tower in [`vision`], the text transformer in [`text_tower`], the whole model in [`model`]).
//!
//! Loading runs on the host. A state dict is read once ([`StateDict::load`], from
//! safetensors or a PyTorch `.pth`: the host formats live in [`crate::io`] and are re-exported
//! here), the configuration is read off its shapes
//! ([`ClipConfig::from_state_dict`]), and the encoders take their tensors out of it by CLIP's key
//! names ([`StateDict::take`], [`StateDict::upload`]).
//!
//! ```no_run
//! use decisionnce::clip::{ClipConfig, StateDict, Tokenizer};
//! let sd = StateDict::load("DecisionNCE-T.pth")?;
//! let cfg = ClipConfig::from_state_dict(&sd)?;
//! cfg.check(&sd)?;
//! let ids = Tokenizer::new()?.encode("put the spoon in the bowl", false)?;
//! assert_eq!(ids.len(), cfg.text.context_length);
//! # Ok::<(), decisionnce::Error>(())
//! ```

pub mod config;
pub mod init;
pub mod model;
pub mod preprocess;
pub mod text;
pub mod text_tower;
#[rustfmt::skip]
mod text_tables;
pub mod tokenizer;
pub mod vision;

pub use crate::io::{DType, Format, HostTensor, StateDict};
pub use config::{ClipConfig, ShapeSource, Shapes, TensorSpec, TextConfig, VisionConfig};
pub use init::ClipInit;
pub use model::ClipModel;
pub use preprocess::{CLIP_MEAN, CLIP_STD, preprocess, preprocess_array, preprocess_file, preprocess_files};
pub use text_tower::TextTransformer;
pub use tokenizer::Tokenizer;
pub use vision::ModifiedResNet;
