//! Errors are values: every failure names what was expected and what was found.

use std::fmt;

/// Everything the engine can report back to its caller.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// No usable adapter, or the requested kind of adapter is not present.
    #[error("no suitable GPU adapter: {0}")]
    NoAdapter(String),
    /// The adapter was found but a device could not be created on it.
    #[error("could not open a device on adapter '{adapter}': {reason}")]
    Device { adapter: String, reason: String },
    /// Two shapes that must agree do not.
    #[error("{op}: shape mismatch: {detail}")]
    Shape { op: &'static str, detail: String },
    /// A value outside what the operation accepts (an axis, a length, a size).
    #[error("{op}: {detail}")]
    Invalid { op: &'static str, detail: String },
    /// A tensor is larger than the adapter can bind in one storage buffer.
    #[error("{what} needs {bytes} bytes, more than the adapter's storage binding limit of {limit} bytes")]
    TooLarge { what: String, bytes: u64, limit: u64 },
    /// The autograd tape cannot do what was asked.
    #[error("autograd: {0}")]
    Autograd(String),
    /// A GPU-side failure reported by wgpu (validation, out of memory, map failure).
    #[error("gpu: {0}")]
    Gpu(String),
    /// Reading or writing a file.
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
}

pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    pub fn shape(op: &'static str, detail: impl fmt::Display) -> Self {
        Error::Shape { op, detail: detail.to_string() }
    }
    pub fn invalid(op: &'static str, detail: impl fmt::Display) -> Self {
        Error::Invalid { op, detail: detail.to_string() }
    }
}
