//! CLIP's text encoder: token and positional embeddings, pre-LayerNorm residual blocks with
//! causal multi-head attention and a QuickGELU MLP, the final LayerNorm at the end-of-text token
//! (the largest id of each sequence), and `text_projection`. Keys as in CLIP
//! (`token_embedding.weight`, `transformer.resblocks.0.attn.in_proj_weight`, `ln_final.weight`,
//! `text_projection`, ...).

use super::config::TextConfig;
use crate::dtype::Dtype;
use crate::error::{Error, Result};
use crate::nn::{LayerNorm, Mlp, Module, MultiheadAttention, Weights, join, like};
use crate::tensor::Tensor;

/// One residual block: x + attn(ln_1(x)), then x + mlp(ln_2(x)).
pub struct ResidualAttentionBlock {
    pub ln_1: LayerNorm,
    pub attn: MultiheadAttention,
    pub ln_2: LayerNorm,
    pub mlp: Mlp,
}

impl ResidualAttentionBlock {
    pub fn load(w: &mut dyn Weights, name: &str, width: usize, heads: usize) -> Result<Self> {
        Ok(Self {
            ln_1: LayerNorm::load(w, &join(name, "ln_1"), width)?,
            attn: MultiheadAttention::load(w, &join(name, "attn"), width, heads)?,
            ln_2: LayerNorm::load(w, &join(name, "ln_2"), width)?,
            mlp: Mlp::load(w, &join(name, "mlp"), width, 4 * width)?,
        })
    }

    pub fn forward(&self, x: &Tensor, causal: bool) -> Result<Tensor> {
        // The attention's residual add and ln_2 in one pass.
        let (x, normed) = self.ln_2.add_forward(x, &self.attn.forward(&self.ln_1.forward(x)?, causal)?)?;
        x.add(&self.mlp.forward(&normed)?)
    }
}

impl Module for ResidualAttentionBlock {
    fn parameters(&self) -> Vec<(String, Tensor)> {
        let mut out = self.ln_1.parameters();
        out.extend(self.attn.parameters());
        out.extend(self.ln_2.parameters());
        out.extend(self.mlp.parameters());
        out
    }
}

/// The text tower, with `text_projection` [width, embed_dim].
pub struct TextTransformer {
    config: TextConfig,
    pub token_embedding: Tensor,
    pub positional_embedding: Tensor,
    pub blocks: Vec<ResidualAttentionBlock>,
    pub ln_final: LayerNorm,
    pub text_projection: Tensor,
}

impl TextTransformer {
    /// Takes the tower's tensors (top-level keys in CLIP's state dicts).
    pub fn load(w: &mut dyn Weights, config: &TextConfig, embed_dim: usize) -> Result<Self> {
        let width = config.width;
        let token_embedding = w.parameter("token_embedding.weight", &[config.vocab_size, width])?;
        let positional_embedding = w.parameter("positional_embedding", &[config.context_length, width])?;
        let blocks = (0..config.layers)
            .map(|i| {
                ResidualAttentionBlock::load(w, &format!("transformer.resblocks.{i}"), width, config.heads)
            })
            .collect::<Result<Vec<_>>>()?;
        let ln_final = LayerNorm::load(w, "ln_final", width)?;
        let text_projection = w.parameter("text_projection", &[width, embed_dim])?;
        Ok(Self {
            config: config.clone(),
            token_embedding,
            positional_embedding,
            blocks,
            ln_final,
            text_projection,
        })
    }

    pub fn config(&self) -> &TextConfig {
        &self.config
    }

    /// Features [N, embed_dim] (unnormalised, as CLIP's `encode_text`) of N sequences of token
    /// ids, `ids` holding N * context_length of them (what [`Tokenizer::encode_batch`] gives).
    ///
    /// Each feature is read at the sequence's largest id (CLIP's end-of-text token, the last of
    /// its vocabulary). The causal mask makes positions after it irrelevant, so only the first
    /// `max end position + 1` positions of the batch are computed; the result is the same.
    ///
    /// [`Tokenizer::encode_batch`]: super::Tokenizer::encode_batch
    pub fn forward(&self, ids: &[u32]) -> Result<Tensor> {
        self.forward_as(ids, Dtype::F32)
    }

    /// [`Self::forward`] with activations stored as `dtype` (the parameters stay f32; each use
    /// reads a copy in `dtype`). The features come out in `dtype`.
    pub fn forward_as(&self, ids: &[u32], dtype: Dtype) -> Result<Tensor> {
        let ctx = self.config.context_length;
        if ids.is_empty() || !ids.len().is_multiple_of(ctx) {
            return Err(Error::shape(
                "encode_text",
                format!(
                    "{} token ids are not a whole number of sequences of the context length {ctx}",
                    ids.len()
                ),
            ));
        }
        let n = ids.len() / ctx;
        let vocab = self.config.vocab_size;
        let mut ends = Vec::with_capacity(n);
        for (s, seq) in ids.chunks(ctx).enumerate() {
            if let Some((p, &id)) = seq.iter().enumerate().find(|(_, id)| **id as usize >= vocab) {
                return Err(Error::invalid(
                    "encode_text",
                    format!(
                        "token id {id} (sequence {s}, position {p}) is outside the vocabulary of {vocab}"
                    ),
                ));
            }
            // torch.argmax: the first position of the largest id.
            let (mut at, mut best) = (0, seq[0]);
            for (p, &id) in seq.iter().enumerate() {
                if id > best {
                    (at, best) = (p, id);
                }
            }
            ends.push(at as u32);
        }
        let len = *ends.iter().max().expect("at least one sequence") as usize + 1;
        let kept: Vec<u32> = ids.chunks(ctx).flat_map(|seq| seq[..len].iter().copied()).collect();
        let pos = if len == ctx {
            self.positional_embedding.clone()
        } else {
            self.positional_embedding.narrow(0, 0, len)?
        };
        let tokens = self.token_embedding.embedding_as(&kept, &[n, len], dtype)?;
        let mut x = tokens.add(&like(&pos, &tokens)?)?;
        for block in &self.blocks {
            x = block.forward(&x, true)?;
        }
        let eot = self.ln_final.forward(&x.gather_positions(&ends)?)?;
        eot.matmul(&like(&self.text_projection, &eot)?)
    }
}

impl Module for TextTransformer {
    fn parameters(&self) -> Vec<(String, Tensor)> {
        let mut out = vec![
            ("token_embedding.weight".to_string(), self.token_embedding.clone()),
            ("positional_embedding".to_string(), self.positional_embedding.clone()),
        ];
        for b in &self.blocks {
            out.extend(b.parameters());
        }
        out.extend(self.ln_final.parameters());
        out.push(("text_projection".to_string(), self.text_projection.clone()));
        out
    }
}
