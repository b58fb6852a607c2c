//! # decisionnce
//!
//! A GPU-portable compute engine with hand-written WGSL kernels and a small reverse-mode autograd,
//! and on it the DecisionNCE objective for vision-language representations for robots.
//!
//! ```no_run
//! use decisionnce::{Gpu, AdapterChoice, Tensor};
//! let gpu = Gpu::new(AdapterChoice::Auto)?;
//! let w = Tensor::parameter(&gpu, &[1.0, 2.0, 3.0, 4.0], &[2, 2])?;
//! let x = Tensor::from_slice(&gpu, &[0.5, -1.0], &[1, 2])?;
//! let loss = x.matmul(&w)?.square()?.sum_all()?;
//! loss.backward()?;
//! println!("{:?}", w.grad().unwrap().to_vec()?);
//! # Ok::<(), decisionnce::Error>(())
//! ```

pub mod autograd;
pub mod bench;
pub mod clip;
pub mod data;
pub mod decisionnce;
pub mod dist;
pub mod dtype;
pub mod error;
pub mod eval;
pub mod gpu;
pub mod info;
pub mod io;
pub mod nn;
pub mod ops;
pub mod plot;
pub mod tensor;
pub mod train;

pub use autograd::{is_grad_enabled, no_grad};
pub use dtype::Dtype;
pub use error::{Error, Result};
pub use gpu::{AdapterChoice, Gpu};
pub use tensor::Tensor;
