//! CLIP's byte-level BPE tokenizer (49408 tokens), as `clip.tokenize` / open_clip's tokenizer:
//! text cleaned and lowercased ([`super::text::clean`]), split with CLIP's pattern, mapped to
//! byte-level characters and merged with the first 48894 merges of CLIP's
//! `bpe_simple_vocab_16e6.txt.gz` (shipped in `assets/`, MIT licensed, see the README), then
//! wrapped in `<|startoftext|>` (49406) ... `<|endoftext|>` (49407) and zero padded to the
//! context length (77).
//!
//! The split and the BPE model are the `tokenizers` crate's (`Split` with CLIP's regex,
//! `ByteLevel`, `BPE` with the `</w>` end-of-word suffix). The special tokens are matched by the
//! split pattern itself, as CLIP's own tokenizer does, rather than by an added-token pass, so text
//! that happens to contain them tokenizes exactly as in CLIP.

use super::text;
use crate::{Error, Result};
use std::io::Read;
use tokenizers::models::bpe::BPE;
use tokenizers::pre_tokenizers::byte_level::ByteLevel;
use tokenizers::pre_tokenizers::split::{Split, SplitPattern};
use tokenizers::{
    Model, OffsetReferential, OffsetType, PreTokenizedString, PreTokenizer, SplitDelimiterBehavior,
};

/// CLIP's merges file, gzip compressed, as the `clip` and `open_clip` packages ship it.
pub static BPE_MERGES_GZ: &[u8] = include_bytes!("../../assets/bpe_simple_vocab_16e6.txt.gz");

pub const VOCAB_SIZE: usize = 49408;
pub const SOT: u32 = 49406;
pub const EOT: u32 = 49407;
pub const CONTEXT_LENGTH: usize = 77;
const SOT_TEXT: &str = "<|startoftext|>";
const EOT_TEXT: &str = "<|endoftext|>";
/// Merges CLIP uses: 49152 - 256 - 2 (after the header line).
const MERGES_USED: usize = 49152 - 256 - 2;

/// CLIP's pre-tokenisation pattern (compiled case-insensitively, as CLIP compiles it).
pub const PATTERN: &str =
    r"(?i)<\|startoftext\|>|<\|endoftext\|>|'s|'t|'re|'ve|'m|'ll|'d|[\p{L}]+|[\p{N}]|[^\s\p{L}\p{N}]+";

/// The tokenizer; building one parses the merges (tens of milliseconds), so keep it around.
pub struct Tokenizer {
    split: Split,
    byte_level: ByteLevel,
    bpe: BPE,
    byte_decoder: std::collections::HashMap<char, u8>,
    context_length: usize,
}

const OP: &str = "tokenize";

/// The longest context accepted (CLIP's is 77; long-context variants use a few hundred): a
/// bound, so a mistyped length is an error rather than an allocation that cannot succeed.
pub const MAX_CONTEXT_LENGTH: usize = 1 << 16;

fn tok_err(e: impl std::fmt::Display) -> Error {
    Error::invalid(OP, e)
}

/// GPT-2's byte to printable-character table, in CLIP's vocabulary order.
fn bytes_to_unicode() -> Vec<(u8, char)> {
    let mut bs: Vec<u32> = (b'!' as u32..=b'~' as u32).chain(0xa1..=0xac).chain(0xae..=0xff).collect();
    let mut cs = bs.clone();
    let mut n = 0;
    for b in 0..256u32 {
        if !bs.contains(&b) {
            bs.push(b);
            cs.push(256 + n);
            n += 1;
        }
    }
    bs.iter().zip(&cs).map(|(&b, &c)| (b as u8, char::from_u32(c).unwrap())).collect()
}

impl Tokenizer {
    /// The tokenizer from the merges shipped with the crate.
    pub fn new() -> Result<Self> {
        Self::from_merges_gz(BPE_MERGES_GZ)
    }

    /// A tokenizer from a gzip-compressed merges file in CLIP's format (a header line, then one
    /// merge `a b` per line).
    pub fn from_merges_gz(gz: &[u8]) -> Result<Self> {
        let mut text = String::new();
        flate2::read::GzDecoder::new(gz)
            .read_to_string(&mut text)
            .map_err(|e| tok_err(format!("merges file: not gzip-compressed UTF-8 text: {e}")))?;
        Self::from_merges(&text)
    }

    /// A tokenizer from the text of a merges file.
    pub fn from_merges(text: &str) -> Result<Self> {
        let mut merges = Vec::with_capacity(MERGES_USED);
        for (i, line) in text.split('\n').skip(1).take(MERGES_USED).enumerate() {
            let mut parts = line.split_whitespace();
            match (parts.next(), parts.next(), parts.next()) {
                (Some(a), Some(b), None) => merges.push((a.to_string(), b.to_string())),
                _ => return Err(tok_err(format!("merges file: line {} is not a pair: '{line}'", i + 2))),
            }
        }
        if merges.len() != MERGES_USED {
            return Err(tok_err(format!("merges file: {} merges, CLIP needs {MERGES_USED}", merges.len())));
        }
        let table = bytes_to_unicode();
        let mut vocab: Vec<String> = table.iter().map(|&(_, c)| c.to_string()).collect();
        vocab.extend(table.iter().map(|&(_, c)| format!("{c}</w>")));
        vocab.extend(merges.iter().map(|(a, b)| format!("{a}{b}")));
        vocab.push(SOT_TEXT.to_string());
        vocab.push(EOT_TEXT.to_string());
        debug_assert_eq!(vocab.len(), VOCAB_SIZE);
        let map: ahash::AHashMap<String, u32> = vocab.into_iter().zip(0u32..).collect();
        let bpe = BPE::builder()
            .vocab_and_merges(map, merges)
            .end_of_word_suffix("</w>".to_string())
            .build()
            .map_err(|e| tok_err(format!("merges file: {e}")))?;
        let split =
            Split::new(SplitPattern::Regex(PATTERN.to_string()), SplitDelimiterBehavior::Removed, true)
                .map_err(|e| tok_err(format!("pattern: {e}")))?;
        Ok(Tokenizer {
            split,
            byte_level: ByteLevel::new(false, false, false),
            bpe,
            byte_decoder: table.iter().map(|&(b, c)| (c, b)).collect(),
            context_length: CONTEXT_LENGTH,
        })
    }

    /// Uses another context length (the model's `positional_embedding` rows).
    pub fn with_context_length(mut self, context_length: usize) -> Self {
        self.context_length = context_length;
        self
    }

    pub fn context_length(&self) -> usize {
        self.context_length
    }

    pub fn vocab_size(&self) -> usize {
        VOCAB_SIZE
    }

    /// The BPE ids of a text, without start and end tokens or padding.
    pub fn encode_text(&self, text: &str) -> Result<Vec<u32>> {
        let cleaned = text::clean(text);
        let mut pts = PreTokenizedString::from(cleaned.as_str());
        self.split.pre_tokenize(&mut pts).map_err(tok_err)?;
        self.byte_level.pre_tokenize(&mut pts).map_err(tok_err)?;
        let mut ids = Vec::new();
        for (piece, _, _) in pts.get_splits(OffsetReferential::Original, OffsetType::Byte) {
            match piece {
                SOT_TEXT => ids.push(SOT),
                EOT_TEXT => ids.push(EOT),
                _ => ids.extend(self.bpe.tokenize(piece).map_err(tok_err)?.into_iter().map(|t| t.id)),
            }
        }
        Ok(ids)
    }

    /// `context_length` ids: start token, BPE ids, end token, zeros. Text that does not fit is an
    /// error, as with `clip.tokenize`; with `truncate` it is cut to fit and the last id is the end
    /// token, as open_clip does.
    pub fn encode(&self, text: &str, truncate: bool) -> Result<Vec<u32>> {
        let ctx = self.context_length;
        if ctx < 2 {
            return Err(tok_err(format!("context length {ctx} leaves no room for the start and end tokens")));
        }
        if ctx > MAX_CONTEXT_LENGTH {
            return Err(tok_err(format!(
                "context length {ctx} is more than the {MAX_CONTEXT_LENGTH} supported"
            )));
        }
        let body = self.encode_text(text)?;
        let n = body.len() + 2;
        if n > ctx && !truncate {
            let shown: String = text.chars().take(40).collect();
            let dots = if text.chars().count() > 40 { "..." } else { "" };
            return Err(tok_err(format!(
                "'{shown}{dots}' is {n} tokens with start and end, more than the context length {ctx} \
                 (truncation, --truncate on the command line, cuts it)"
            )));
        }
        let mut ids = Vec::with_capacity(ctx);
        ids.push(SOT);
        ids.extend_from_slice(&body[..body.len().min(ctx - 2)]);
        ids.push(EOT);
        ids.resize(ctx, 0);
        Ok(ids)
    }

    /// Several texts: a row-major [texts.len(), context_length] block of ids.
    pub fn encode_batch<S: AsRef<str>>(&self, texts: &[S], truncate: bool) -> Result<Vec<u32>> {
        let mut out = Vec::with_capacity(texts.len() * self.context_length);
        for t in texts {
            out.extend(self.encode(t.as_ref(), truncate)?);
        }
        Ok(out)
    }

    /// Text back from ids: stops at the first end token, drops the start token and padding,
    /// and turns end-of-word marks into spaces (as open_clip's `decode`).
    pub fn decode(&self, ids: &[u32]) -> String {
        let mut bytes = Vec::new();
        for &id in ids {
            if id == EOT {
                break;
            }
            if id == SOT {
                continue;
            }
            if let Some(tok) = self.bpe.id_to_token(id) {
                for c in tok.replace("</w>", " ").chars() {
                    match self.byte_decoder.get(&c) {
                        Some(&b) => bytes.push(b),
                        None => bytes.extend(c.to_string().as_bytes()),
                    }
                }
            }
        }
        String::from_utf8_lossy(&bytes).trim_end().to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn byte_table() {
        let t = bytes_to_unicode();
        assert_eq!(t.len(), 256);
        assert_eq!(t[0], (b'!', '!'));
        assert_eq!(t[188], (0, '\u{100}'));
        let mut seen: Vec<u8> = t.iter().map(|e| e.0).collect();
        seen.sort();
        assert_eq!(seen, (0..=255).collect::<Vec<u8>>());
    }
}
