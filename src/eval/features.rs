//! CLIP features in batches, as `embed`, `reward` and the evaluation compute them.

use crate::clip::model::ClipModel;
use crate::clip::tokenizer::Tokenizer;
use crate::error::{Error, Result};
use crate::tensor::Tensor;

fn check_batch(batch: usize) -> Result<()> {
    if batch == 0 {
        return Err(Error::invalid("features", "the batch size must be at least 1"));
    }
    Ok(())
}

/// Text features [N, embed_dim] (unnormalised, as CLIP's `encode_text`) of `texts`, tokenised for
/// the model's context (`truncate`: cut longer texts instead of failing), `batch` texts per
/// forward pass.
pub fn text_features<S: AsRef<str>>(
    model: &ClipModel,
    texts: &[S],
    truncate: bool,
    batch: usize,
) -> Result<Vec<f32>> {
    check_batch(batch)?;
    let tok = Tokenizer::new()?.with_context_length(model.config().text.context_length);
    token_features(model, &tok.encode_batch(texts, truncate)?, batch)
}

/// Text features [N, embed_dim] of N sequences of token ids, `context_length` each (as
/// [`Tokenizer::encode_batch`] gives them), `batch` sequences per forward pass.
pub fn token_features(model: &ClipModel, ids: &[u32], batch: usize) -> Result<Vec<f32>> {
    check_batch(batch)?;
    let _ng = crate::autograd::no_grad();
    let ctx = model.config().text.context_length;
    let mut out = Vec::with_capacity(ids.len() / ctx.max(1) * model.config().embed_dim);
    for chunk in ids.chunks(batch * ctx) {
        out.extend(model.encode_text(chunk)?.to_vec()?);
    }
    Ok(out)
}

/// Image features [N, embed_dim] (unnormalised, as CLIP's `encode_image`) of preprocessed pixels
/// [N, 3, R, R] at the model's resolution, `batch` images per forward pass; `progress` gets the
/// images done after each pass.
pub fn image_features(
    model: &ClipModel,
    pixels: &[f32],
    batch: usize,
    mut progress: impl FnMut(usize),
) -> Result<Vec<f32>> {
    check_batch(batch)?;
    let _ng = crate::autograd::no_grad();
    let r = model.config().vision.image_resolution;
    let per = 3 * r * r;
    if !pixels.len().is_multiple_of(per) {
        return Err(Error::shape(
            "features",
            format!("{} pixel values are not a whole number of [3, {r}, {r}] images", pixels.len()),
        ));
    }
    let d = model.config().embed_dim;
    let mut out = Vec::with_capacity(pixels.len() / per * d);
    for chunk in pixels.chunks(batch * per) {
        let t = Tensor::from_slice(&model.gpu(), chunk, &[chunk.len() / per, 3, r, r])?;
        out.extend(model.encode_image(&t)?.to_vec()?);
        progress(out.len() / d);
    }
    Ok(out)
}

/// `rows` of `features` ([N, D] row-major) scaled to unit length (an all-zero row stays zero).
pub fn normalized_rows(features: &[f32], d: usize) -> Vec<f32> {
    let mut out = features.to_vec();
    for row in out.chunks_mut(d.max(1)) {
        let norm = row.iter().map(|&x| x as f64 * x as f64).sum::<f64>().sqrt();
        if norm > 0.0 {
            for x in row {
                *x = (*x as f64 / norm) as f32;
            }
        }
    }
    out
}
