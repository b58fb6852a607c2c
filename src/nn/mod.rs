//! Layers built from ops. Each layer holds its parameters as tensors under CLIP's (PyTorch's) key
//! names and lists them with their full dotted names, so a model's state dict is the
//! concatenation of its layers' lists and loading is one lookup per name.

mod attention;
mod conv;
mod linear;
mod norm;
mod random;

pub use attention::{Mlp, MultiheadAttention};
pub use conv::{BatchNorm2d, Conv2d, FrozenRunningStats, freeze_running_stats};
pub use linear::Linear;
pub use norm::LayerNorm;
pub use random::RandomWeights;

use crate::error::Result;
use crate::tensor::Tensor;

/// Where layers get their tensors: by full dotted name and the shape the layer expects. An
/// implementation errors with the name when a tensor is missing or has another shape.
pub trait Weights {
    /// A trainable parameter (a leaf that requires a gradient).
    fn parameter(&mut self, name: &str, shape: &[usize]) -> Result<Tensor>;
    /// A buffer: state that is saved but not trained (BatchNorm's running statistics).
    fn buffer(&mut self, name: &str, shape: &[usize]) -> Result<Tensor>;
    /// An integer counter that checkpoints may hold (BatchNorm's `num_batches_tracked`); `None`
    /// when absent.
    fn counter(&mut self, _name: &str) -> Result<Option<i64>> {
        Ok(None)
    }
}

/// What a layer or model holds, by full dotted name.
pub trait Module {
    /// The trainable parameters.
    fn parameters(&self) -> Vec<(String, Tensor)>;
    /// The buffers (saved, not trained).
    fn buffers(&self) -> Vec<(String, Tensor)> {
        Vec::new()
    }
    /// Integer counters (saved, not trained).
    fn counters(&self) -> Vec<(String, i64)> {
        Vec::new()
    }
}

/// Parameter `w` stored as the activations `x` are, for the ops that take both in one dtype.
/// Master weights stay f32; with f16 activations each use reads an f16 copy on the tape, whose
/// gradient is cast back to f32 for the optimizer (as mixed-precision training keeps its master
/// weights). Inside [`cache_casts`] the copy is made once and reused. Free when the dtypes agree.
pub(crate) fn like(w: &Tensor, x: &Tensor) -> Result<Tensor> {
    let dtype = x.dtype();
    if w.dtype() == dtype {
        return Ok(w.clone());
    }
    let key = (w.storage_id(), dtype);
    let cached = CAST_CACHE.with(|c| c.borrow().as_ref().and_then(|m| m.get(&key).map(|(_, t)| t.clone())));
    let copy = match cached {
        Some(copy) => copy,
        None => {
            let copy = crate::ops::cast::cast_raw(w, dtype)?;
            CAST_CACHE.with(|c| {
                if let Some(m) = c.borrow_mut().as_mut() {
                    // The source is kept too, so its storage (the key) is not reused meanwhile.
                    m.insert(key, (w.clone(), copy.clone()));
                }
            });
            copy
        }
    };
    Ok(crate::ops::cast::as_cast_of(&copy, w))
}

type CastCacheMap = std::collections::HashMap<(usize, crate::dtype::Dtype), (Tensor, Tensor)>;

thread_local! {
    static CAST_CACHE: std::cell::RefCell<Option<CastCacheMap>> = const { std::cell::RefCell::new(None) };
}

/// While alive, a parameter's copy in the activations' dtype (`like`) is made once on this
/// thread and reused by every later forward: the gradient cache runs two forwards per
/// micro-batch, which would each cast every weight. Drop it before the parameters change.
pub struct CastCache {
    outermost: bool,
}

impl Drop for CastCache {
    fn drop(&mut self) {
        if self.outermost {
            CAST_CACHE.with(|c| c.borrow_mut().take());
        }
    }
}

pub fn cache_casts() -> CastCache {
    let outermost = CAST_CACHE.with(|c| {
        let mut c = c.borrow_mut();
        let fresh = c.is_none();
        if fresh {
            *c = Some(CastCacheMap::new());
        }
        fresh
    });
    CastCache { outermost }
}

/// `like` for an optional parameter (a bias).
pub(crate) fn like_opt(w: Option<&Tensor>, x: &Tensor) -> Result<Option<Tensor>> {
    w.map(|w| like(w, x)).transpose()
}

/// `prefix.name`, or `name` when the prefix is empty.
pub fn join(prefix: &str, name: &str) -> String {
    if prefix.is_empty() { name.to_string() } else { format!("{prefix}.{name}") }
}
