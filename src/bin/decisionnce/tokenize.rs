//! `decisionnce tokenize`: CLIP token ids, one line per text.

use clap::Args;
use decisionnce::clip::Tokenizer;
use decisionnce::clip::tokenizer::CONTEXT_LENGTH;
use decisionnce::{Error, Result};
use std::io::Read;

#[derive(Args)]
pub struct TokenizeArgs {
    /// Texts to tokenize (each printed as one line of space-separated ids).
    #[arg(required_unless_present = "lines")]
    texts: Vec<String>,
    /// Also tokenize each line of FILE ('-' for standard input), after the texts given.
    #[arg(long, value_name = "FILE")]
    lines: Option<String>,
    /// Cut texts longer than the context length (the last id stays <|endoftext|>) instead of
    /// failing, as clip.tokenize(truncate=True) and open_clip do.
    #[arg(long)]
    truncate: bool,
    /// Ids per text (CLIP's context length).
    #[arg(long, default_value_t = CONTEXT_LENGTH)]
    context_length: usize,
}

pub fn run(args: TokenizeArgs) -> Result<()> {
    let mut texts = args.texts;
    if let Some(path) = &args.lines {
        let mut content = String::new();
        if path == "-" {
            std::io::stdin()
                .read_to_string(&mut content)
                .map_err(|source| Error::Io { path: "standard input".into(), source })?;
        } else {
            content =
                std::fs::read_to_string(path).map_err(|source| Error::Io { path: path.clone(), source })?;
        }
        texts.extend(content.lines().map(str::to_owned));
    }
    let tok = Tokenizer::new()?.with_context_length(args.context_length);
    // Everything is encoded before anything is printed: an error leaves no partial output.
    let mut out = String::new();
    for text in &texts {
        let ids = tok.encode(text, args.truncate)?;
        let line: Vec<String> = ids.iter().map(u32::to_string).collect();
        out.push_str(&line.join(" "));
        out.push('\n');
    }
    out!("{out}")?;
    Ok(())
}
