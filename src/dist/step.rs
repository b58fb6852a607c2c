//! One data-parallel training step: this rank's slice of the global batch through the gradient
//! cache, the gradients combined over the ranks, the same Adam update on every rank.

use super::{Negatives, Parallel, gather_rows, reduce_gradients, shard, sum_scalar};
use crate::clip::model::ClipModel;
use crate::clip::tokenizer::Tokenizer;
use crate::data::loader::Batch;
use crate::decisionnce::Loss;
use crate::error::Result;
use crate::tensor::Tensor;
use crate::train::Adam;
use crate::train::gradcache::Gather;
use crate::train::optim::ParamState;
use crate::train::run::scaled_loss_and_grads;

/// Records and runs one step on `batch` (the global batch, the same on every rank) and returns
/// its loss, the same on every rank: with local negatives the mean of the ranks' losses over
/// their shares, with global ones the loss of the whole batch.
#[allow(clippy::too_many_arguments)] // the arguments of the one-process step, and the group
pub fn train_step(
    par: &Parallel,
    model: &ClipModel,
    tokenizer: &Tokenizer,
    objective: (&Loss, Option<&Tensor>),
    opt: &mut Adam,
    batch: &Batch,
    micro_batch: usize,
    lr: f32,
) -> Result<f32> {
    let rows = par.rows(batch.shape[0])?;
    let offset = rows.start;
    share_train_step(par, model, tokenizer, objective, opt, &shard(batch, rows), offset, micro_batch, lr)
}

/// [`train_step`] from this rank's share of the global batch alone, its rows from `offset` on
/// (see [`share_loss_and_grads`]).
#[allow(clippy::too_many_arguments)] // train_step's inputs, with the share's place
pub fn share_train_step(
    par: &Parallel,
    model: &ClipModel,
    tokenizer: &Tokenizer,
    objective: (&Loss, Option<&Tensor>),
    opt: &mut Adam,
    mine: &Batch,
    offset: usize,
    micro_batch: usize,
    lr: f32,
) -> Result<f32> {
    let seed = opt.loss_seed()?;
    let params = &opt.params;
    let loss = share_loss_and_grads(
        par,
        model,
        tokenizer,
        objective,
        params,
        mine,
        offset,
        micro_batch,
        seed.as_ref(),
    )?;
    opt.step(lr)?;
    opt.zero_grad();
    Ok(loss)
}

/// The loss of [`train_step`], with the combined gradients left in `params` (every rank's the
/// same), those of the loss times `seed` when one is given (a loss scale: the scaled gradients
/// are what is exchanged, so one that is not finite on any rank is not finite on all, and every
/// rank's scaler takes the same decision).
#[allow(clippy::too_many_arguments)] // the one-process step's inputs, the group and the seed
pub fn loss_and_grads(
    par: &Parallel,
    model: &ClipModel,
    tokenizer: &Tokenizer,
    objective: (&Loss, Option<&Tensor>),
    params: &[ParamState],
    batch: &Batch,
    micro_batch: usize,
    seed: Option<&Tensor>,
) -> Result<f32> {
    let rows = par.rows(batch.shape[0])?;
    let offset = rows.start;
    share_loss_and_grads(
        par,
        model,
        tokenizer,
        objective,
        params,
        &shard(batch, rows),
        offset,
        micro_batch,
        seed,
    )
}

/// [`loss_and_grads`] from this rank's share of the global batch alone (what a loader with
/// [`LoaderConfig::rows`](crate::data::loader::LoaderConfig::rows) builds): `mine` holds the
/// global batch's rows from `offset` on.
#[allow(clippy::too_many_arguments)] // loss_and_grads' inputs, with the share's place
pub fn share_loss_and_grads(
    par: &Parallel,
    model: &ClipModel,
    tokenizer: &Tokenizer,
    objective: (&Loss, Option<&Tensor>),
    params: &[ParamState],
    mine: &Batch,
    offset: usize,
    micro_batch: usize,
    seed: Option<&Tensor>,
) -> Result<f32> {
    let ids = tokenizer.encode_batch(&mine.texts, true)?;
    let context = tokenizer.context_length();
    let group = par.group;
    let gather_fn = |t: &Tensor| gather_rows(group, t);
    let gather = (par.negatives == Negatives::Global).then_some(Gather { rows: &gather_fn, offset });
    let loss =
        scaled_loss_and_grads(model, objective, mine, &ids, context, micro_batch, gather, seed)?.item()?;
    let n = group.size() as f32;
    // Local: every rank's loss and gradients are over its share, and the step's are their means.
    // Global: every rank holds the whole batch's loss, and its encoders' gradients are its rows'
    // part of the whole batch's, so they add up; only a learned logit scale, whose gradient comes
    // from the whole loss on every rank, is averaged.
    let global = par.negatives == Negatives::Global;
    let loss = if global { loss } else { sum_scalar(group, loss)? / n };
    let weight = |name: &str| if global && name != "logit_scale" { 1.0 } else { 1.0 / n };
    let params = params.iter().map(|s| (s.name.as_str(), &s.param));
    reduce_gradients(group, params, weight, par.bucket_floats)?;
    Ok(loss)
}
