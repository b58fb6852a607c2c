//! Reverse-mode autograd: a tape of backward closures hung off the tensors they produced.
//!
//! Each op that has an input requiring a gradient records a [`Node`]: edges to its inputs'
//! autograd identities (not their data) and a closure that owns exactly what the backward needs.
//! `backward()` walks the nodes in reverse topological order, runs each closure once (recording
//! GPU kernels, never computing on the host) and drops it right away, so every saved activation is
//! released as soon as its last backward use is recorded.

use crate::dtype::Dtype;
use crate::error::{Error, Result};
use crate::tensor::Tensor;
use std::cell::Cell;
use std::collections::{HashMap, HashSet};
use std::sync::{Arc, Mutex};

/// Computes input gradients from the output gradient. `needs[i]` says whether input `i` wants one;
/// the result has one entry per input (`None` where not needed).
pub type BackwardFn = Box<dyn FnOnce(&Tensor, &[bool]) -> Result<Vec<Option<Tensor>>> + Send>;

/// The autograd identity of a tensor that requires a gradient.
pub struct Meta {
    pub(crate) shape: Vec<usize>,
    /// The tensor's storage dtype, which its gradient shares.
    pub(crate) dtype: Dtype,
    /// The op that produced the tensor; `None` for a leaf (a parameter).
    pub(crate) node: Option<Node>,
    /// The accumulated gradient of a leaf.
    pub(crate) grad: Mutex<Option<Tensor>>,
}

pub struct Node {
    pub(crate) name: &'static str,
    pub(crate) inputs: Vec<Option<Arc<Meta>>>,
    pub(crate) backward: Mutex<Option<BackwardFn>>,
}

thread_local! {
    static GRAD_ENABLED: Cell<bool> = const { Cell::new(true) };
}

/// Whether ops on this thread record the tape.
pub fn is_grad_enabled() -> bool {
    GRAD_ENABLED.with(|g| g.get())
}

/// Restores the previous grad mode when dropped.
pub struct NoGradGuard {
    previous: bool,
}

impl Drop for NoGradGuard {
    fn drop(&mut self) {
        GRAD_ENABLED.with(|g| g.set(self.previous));
    }
}

/// Turns off tape recording on this thread until the guard drops.
#[must_use = "recording resumes when the guard is dropped"]
pub fn no_grad() -> NoGradGuard {
    let previous = GRAD_ENABLED.with(|g| g.replace(false));
    NoGradGuard { previous }
}

impl Meta {
    pub(crate) fn leaf(shape: &[usize], dtype: Dtype) -> Arc<Self> {
        Arc::new(Self { shape: shape.to_vec(), dtype, node: None, grad: Mutex::new(None) })
    }
}

/// Builds the node for an op output when grad mode is on and some input requires a gradient.
pub(crate) fn record(
    name: &'static str,
    shape: &[usize],
    dtype: Dtype,
    inputs: &[&Tensor],
    backward: BackwardFn,
) -> Option<Arc<Meta>> {
    if !is_grad_enabled() || !inputs.iter().any(|t| t.requires_grad()) {
        return None;
    }
    let inputs = inputs.iter().map(|t| t.meta().cloned()).collect();
    Some(Arc::new(Meta {
        shape: shape.to_vec(),
        dtype,
        node: Some(Node { name, inputs, backward: Mutex::new(Some(backward)) }),
        grad: Mutex::new(None),
    }))
}

fn key(m: &Arc<Meta>) -> *const Meta {
    Arc::as_ptr(m)
}

/// Reverse topological order (outputs first) of every node reachable from `root`.
fn reverse_topological(root: &Arc<Meta>) -> Vec<Arc<Meta>> {
    let mut order = Vec::new();
    let mut seen = HashSet::new();
    // Iterative post-order DFS: deep graphs (long transformers) must not overflow the stack.
    let mut stack: Vec<(Arc<Meta>, bool)> = vec![(Arc::clone(root), false)];
    while let Some((meta, expanded)) = stack.pop() {
        if expanded {
            order.push(meta);
            continue;
        }
        if !seen.insert(key(&meta)) {
            continue;
        }
        stack.push((Arc::clone(&meta), true));
        if let Some(node) = &meta.node {
            for input in node.inputs.iter().flatten() {
                if !seen.contains(&key(input)) {
                    stack.push((Arc::clone(input), false));
                }
            }
        }
    }
    order.reverse();
    order
}

fn accumulate(slot: &mut Option<Tensor>, g: Tensor) -> Result<()> {
    *slot = Some(match slot.take() {
        Some(prev) => prev.add(&g)?,
        None => g,
    });
    Ok(())
}

/// Back-propagates `grad` (the gradient of some scalar with respect to `root`) to every leaf.
pub(crate) fn backward(root: &Tensor, grad: Tensor) -> Result<()> {
    let Some(root_meta) = root.meta().cloned() else {
        return Err(Error::Autograd(
            "backward() on a tensor that does not require grad (no parameter contributed to it)".into(),
        ));
    };
    let _no_grad = no_grad();
    let mut grads: HashMap<*const Meta, Tensor> = HashMap::new();
    grads.insert(key(&root_meta), grad);
    for meta in reverse_topological(&root_meta) {
        let Some(g) = grads.remove(&key(&meta)) else { continue };
        let Some(node) = &meta.node else {
            let mut slot = meta.grad.lock().unwrap_or_else(|e| e.into_inner());
            accumulate(&mut slot, g)?;
            continue;
        };
        let closure = node.backward.lock().unwrap_or_else(|e| e.into_inner()).take().ok_or_else(|| {
            Error::Autograd(format!(
                "backward through '{}' a second time: its saved tensors were already released",
                node.name
            ))
        })?;
        let needs: Vec<bool> = node.inputs.iter().map(Option::is_some).collect();
        let input_grads = closure(&g, &needs)?; // the closure and what it saved drop here
        drop(g);
        if input_grads.len() != node.inputs.len() {
            return Err(Error::Autograd(format!(
                "'{}' returned {} gradients for {} inputs",
                node.name,
                input_grads.len(),
                node.inputs.len()
            )));
        }
        for (input, gi) in node.inputs.iter().zip(input_grads) {
            let (Some(input), Some(gi)) = (input, gi) else { continue };
            if gi.shape() != input.shape.as_slice() {
                return Err(Error::Autograd(format!(
                    "'{}' produced a gradient of shape {:?} for an input of shape {:?}",
                    node.name,
                    gi.shape(),
                    input.shape
                )));
            }
            if gi.dtype() != input.dtype {
                return Err(Error::Autograd(format!(
                    "'{}' produced an {} gradient for an {} input",
                    node.name,
                    gi.dtype(),
                    input.dtype
                )));
            }
            let mut slot = grads.remove(&key(input));
            accumulate(&mut slot, gi)?;
            grads.insert(key(input), slot.expect("just accumulated"));
        }
    }
    Ok(())
}
