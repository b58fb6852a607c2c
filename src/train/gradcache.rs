//! Gradient caching: the full-batch contrastive gradient (every other segment of the batch as a
//! negative) at the memory of one micro-batch.
//!
//! 1. Embed every micro-batch with the tape off (no activations kept).
//! 2. Compute the full-batch objective on the concatenated embeddings, made leaves, and
//!    back-propagate it to them: the gradient of the loss with respect to every embedding.
//! 3. Re-run each micro-batch with the tape on and back-propagate its slice of those cached
//!    embedding gradients into the encoders' parameters, where they accumulate (one backward
//!    pass per micro-batch for both embeddings, so the encoders may share layers).
//!
//! Under loss scaling the objective's backward (step 2, or the direct one) starts from the scale
//! instead of 1; the cached embedding gradients are then scaled, and so is everything step 3
//! back-propagates from them, which needs no seed of its own.
//!
//! With one micro-batch there is nothing to cache: the batch is embedded once with the tape on
//! and the objective back-propagated straight through the encoders (one forward instead of two).
//!
//! The result equals the direct full-batch gradient whenever a micro-batch's embeddings do not
//! depend on the other micro-batches. BatchNorm in train mode breaks that on purpose: its
//! statistics are per micro-batch, as they are per GPU in the official 4-GPU run. The embed
//! function is called twice per micro-batch, so it must be deterministic (augmentation drawn
//! beforehand, not inside it); BatchNorm updates its running statistics in the first pass only.

use crate::autograd::no_grad;
use crate::error::{Error, Result};
use crate::tensor::Tensor;

/// One micro-batch's embeddings: visual [m, F, D] and text [m, D].
pub struct Embeddings {
    pub visual: Tensor,
    pub text: Tensor,
}

/// Runs one gradient-cached step over `micro_batches` micro-batches and returns the full-batch
/// loss (off the tape). `embed(i)` encodes micro-batch i; `objective(visual, text)` maps the
/// full-batch embeddings [B, F, D] and [B, D] to the scalar loss. Afterwards every parameter the
/// encoders used holds the full-batch gradient in `grad()` (added to what was there).
pub fn backward(
    micro_batches: usize,
    embed: impl FnMut(usize) -> Result<Embeddings>,
    objective: impl FnOnce(&Tensor, &Tensor) -> Result<Tensor>,
) -> Result<Tensor> {
    backward_gathered(micro_batches, embed, None, None, objective)
}

/// The embeddings of other processes around this one's (data-parallel training with global
/// negatives): `rows(local)` returns every process's rows in order, this one's from `offset`.
pub struct Gather<'a> {
    pub rows: &'a dyn Fn(&Tensor) -> Result<Tensor>,
    pub offset: usize,
}

/// [`backward`] with the objective over the gathered embeddings of every process when `gather`
/// is given: each process back-propagates its own rows' slice of the embedding gradient, so the
/// sum of the processes' parameter gradients is the gradient of the gathered batch's loss. With
/// `seed` (one element: a loss scale) every gradient is that many times the loss's.
pub fn backward_gathered(
    micro_batches: usize,
    mut embed: impl FnMut(usize) -> Result<Embeddings>,
    gather: Option<Gather>,
    seed: Option<&Tensor>,
    objective: impl FnOnce(&Tensor, &Tensor) -> Result<Tensor>,
) -> Result<Tensor> {
    if micro_batches == 0 {
        return Err(Error::invalid("gradient cache", "needs at least one micro-batch"));
    }
    if micro_batches == 1 && gather.is_none() {
        let e = check_sizes(0, embed(0)?)?;
        let loss = objective(&e.visual, &e.text)?;
        backward_from(&loss, seed)?;
        return Ok(loss.detach());
    }
    let mut visual = Vec::with_capacity(micro_batches);
    let mut text = Vec::with_capacity(micro_batches);
    {
        let _tape_off = no_grad();
        for i in 0..micro_batches {
            let e = check_sizes(i, embed(i)?)?;
            visual.push(e.visual);
            text.push(e.text);
        }
    }
    let sizes: Vec<usize> = visual.iter().map(|v| v.shape()[0]).collect();
    let mut all_visual = Tensor::cat(&visual.iter().collect::<Vec<_>>(), 0)?;
    let mut all_text = Tensor::cat(&text.iter().collect::<Vec<_>>(), 0)?;
    let mut start = 0;
    if let Some(g) = &gather {
        all_visual = (g.rows)(&all_visual)?;
        all_text = (g.rows)(&all_text)?;
        start = g.offset;
    }
    let (all_visual, all_text) = (all_visual.requires_grad_(), all_text.requires_grad_());
    drop((visual, text));
    let loss = objective(&all_visual, &all_text)?;
    backward_from(&loss, seed)?;
    // A vision-only objective (VIP) leaves the text without a gradient: nothing to send there.
    let Some(grad_visual) = all_visual.grad() else {
        return Err(Error::Autograd("the objective did not depend on the visual embeddings".into()));
    };
    let grad_text = all_text.grad();
    // The second pass repeats the first: BatchNorm's running statistics were updated then.
    let _replay = crate::nn::freeze_running_stats();
    for (i, &m) in sizes.iter().enumerate() {
        let e = embed(i)?;
        if e.visual.shape()[0] != m {
            return Err(Error::shape(
                "gradient cache",
                format!(
                    "micro-batch {i} gave {} rows on the second pass, {m} on the first: embed must be deterministic",
                    e.visual.shape()[0]
                ),
            ));
        }
        // One backward from both embeddings at once, through sum(e * cached gradient): its
        // gradient with respect to each embedding is the cached one, and encoders that share
        // layers are traversed once.
        let mut surrogate: Option<Tensor> = None;
        for (embedding, grad) in [(&e.visual, Some(&grad_visual)), (&e.text, grad_text.as_ref())] {
            if let Some(grad) = grad
                && embedding.requires_grad()
            {
                let term = embedding.mul(&grad.narrow(0, start, m)?)?.sum_all()?;
                surrogate = Some(match surrogate {
                    Some(s) => s.add(&term)?,
                    None => term,
                });
            }
        }
        if let Some(s) = surrogate {
            s.backward()?;
        }
        start += m;
    }
    Ok(loss.detach())
}

/// Back-propagates the scalar `loss` from `seed` (of one element), or from 1.
fn backward_from(loss: &Tensor, seed: Option<&Tensor>) -> Result<()> {
    match seed {
        Some(seed) => loss.backward_with(&seed.reshape(loss.shape())?),
        None => loss.backward(),
    }
}

/// Micro-batch `i`'s embeddings, refused when visual and text disagree in batch size.
fn check_sizes(i: usize, e: Embeddings) -> Result<Embeddings> {
    if e.visual.shape()[0] != e.text.shape().first().copied().unwrap_or(0) {
        return Err(Error::shape(
            "gradient cache",
            format!(
                "micro-batch {i}: visual {:?} and text {:?} differ in batch size",
                e.visual.shape(),
                e.text.shape()
            ),
        ));
    }
    Ok(e)
}
