//! Features of many images or texts, a batch at a time, from host values to host values: what
//! `embed` and `reward` run, and the Python package with them. BatchNorm runs in whatever mode
//! the model is in (eval, as loaded); the tape is off.

use super::model::ClipModel;
use super::tokenizer::Tokenizer;
use crate::error::{Error, Result};
use crate::no_grad;
use crate::tensor::Tensor;

impl ClipModel {
    /// A tokenizer for this model's context length.
    pub fn tokenizer(&self) -> Result<Tokenizer> {
        Ok(Tokenizer::new()?.with_context_length(self.config().text.context_length))
    }

    /// Features [N, embed_dim] of preprocessed pixels [N, 3, R, R] (R the model's resolution),
    /// `batch` images per forward pass; `progress` is told how many images are done after each.
    pub fn embed_pixels(
        &self,
        pixels: &[f32],
        batch: usize,
        progress: &mut dyn FnMut(usize),
    ) -> Result<Vec<f32>> {
        let r = self.config().vision.image_resolution;
        let per = 3 * r * r;
        if batch == 0 {
            return Err(Error::invalid("embed", "the batch size must be at least 1"));
        }
        if pixels.is_empty() || !pixels.len().is_multiple_of(per) {
            return Err(Error::shape(
                "embed",
                format!("{} values are not a whole number of images [3, {r}, {r}]", pixels.len()),
            ));
        }
        let _ng = no_grad();
        let d = self.config().embed_dim;
        let mut out = Vec::with_capacity(pixels.len() / per * d);
        for chunk in pixels.chunks(batch * per) {
            let t = Tensor::from_slice(&self.gpu(), chunk, &[chunk.len() / per, 3, r, r])?;
            out.extend(self.encode_image(&t)?.to_vec()?);
            progress(out.len() / d);
        }
        Ok(out)
    }

    /// Features [N, embed_dim] of N sequences of token ids (`context_length` each, as
    /// [`Tokenizer::encode_batch`] gives them), `batch` sequences per forward pass.
    pub fn embed_token_ids(&self, ids: &[u32], batch: usize) -> Result<Vec<f32>> {
        let ctx = self.config().text.context_length;
        if batch == 0 {
            return Err(Error::invalid("embed", "the batch size must be at least 1"));
        }
        let _ng = no_grad();
        let mut out = Vec::with_capacity(ids.len() / ctx.max(1) * self.config().embed_dim);
        for chunk in ids.chunks(batch * ctx) {
            out.extend(self.encode_text(chunk)?.to_vec()?);
        }
        Ok(out)
    }

    /// Features [N, embed_dim] of N texts tokenized by `tok` (texts longer than the context are an
    /// error unless `truncate`), `batch` texts per forward pass.
    pub fn embed_texts<S: AsRef<str>>(
        &self,
        tok: &Tokenizer,
        texts: &[S],
        truncate: bool,
        batch: usize,
    ) -> Result<Vec<f32>> {
        self.embed_token_ids(&tok.encode_batch(texts, truncate)?, batch)
    }
}
