//! `decisionnce checkpoint`: what a CLIP checkpoint holds, and conversion to safetensors.

use clap::{Args, Subcommand};
use decisionnce::Result;
use decisionnce::clip::{ClipConfig, DType, StateDict};
use decisionnce::io::refuse_overwrite_input;
use decisionnce::io::state_dict::non_finite_line;
use std::collections::BTreeMap;
use std::path::Path;

#[derive(Args)]
pub struct CheckpointArgs {
    #[command(subcommand)]
    what: What,
}

#[derive(Subcommand)]
enum What {
    /// Print the configuration read off the tensor shapes and the list of tensors. Exits with
    /// status 1 when the file is not a complete CLIP (ModifiedResNet) state dict.
    Inspect {
        /// A .pth (torch.save) or .safetensors file.
        file: String,
        /// Only the summary and the configuration, not every tensor.
        #[arg(long)]
        brief: bool,
    },
    /// Write the state dict as safetensors under CLIP's key names (wrapper prefixes removed). The
    /// Adam moments of a training checkpoint (`optimizer.*`) are left out unless asked for.
    Convert {
        /// A .pth (torch.save) or .safetensors file.
        input: String,
        /// The safetensors file to write (written to a temporary file, then renamed).
        output: String,
        /// Keep the training checkpoint's `optimizer.*` tensors.
        #[arg(long)]
        keep_optimizer: bool,
    },
}

pub fn run(args: CheckpointArgs) -> Result<()> {
    match args.what {
        What::Inspect { file, brief } => inspect(&file, brief),
        What::Convert { input, output, keep_optimizer } => convert(&input, &output, keep_optimizer),
    }
}

/// Prints a warning naming the tensors that hold NaN or infinities (a diverged run's weights).
pub fn warn_non_finite(sd: &StateDict) -> usize {
    let bad = sd.non_finite();
    if !bad.is_empty() {
        eprintln!("warning: {}", non_finite_line(sd.source(), &bad));
    }
    bad.len()
}

fn convert(input: &str, output: &str, keep_optimizer: bool) -> Result<()> {
    refuse_overwrite_input(Path::new(output), &[Path::new(input)], "checkpoint convert")?;
    let mut sd = StateDict::load(input)?;
    let mut dropped = 0;
    if !keep_optimizer {
        let optimizer: Vec<String> =
            sd.names().filter(|n| n.starts_with("optimizer.")).map(str::to_owned).collect();
        for name in &optimizer {
            sd.remove(name);
        }
        dropped = optimizer.len();
    }
    warn_non_finite(&sd);
    sd.save_safetensors(output)?;
    let note = if dropped > 0 {
        format!(" ({dropped} optimizer tensors left out; --keep-optimizer keeps them)")
    } else {
        String::new()
    };
    outln!("wrote {output}: {} tensors{note}", sd.len())
}

fn inspect(file: &str, brief: bool) -> Result<()> {
    let sd = StateDict::load(file)?;
    let values: usize = sd.iter().map(|(_, t)| t.numel()).sum();
    let mut types: BTreeMap<&str, usize> = BTreeMap::new();
    for (_, t) in sd.iter() {
        *types.entry(t.dtype.torch_name()).or_default() += 1;
    }
    let types: Vec<String> = types.iter().map(|(k, v)| format!("{k} x{v}")).collect();
    outln!("{file}: {} tensors, {values} values ({})", sd.len(), types.join(", "))?;
    let bad = warn_non_finite(&sd);
    outln!("non-finite: {bad} tensors hold NaN or infinite values")?;
    if !brief {
        outln!("tensors:")?;
        let width = sd.names().map(str::len).max().unwrap_or(0);
        for (name, t) in sd.iter() {
            let dtype =
                if t.dtype == DType::F32 { String::new() } else { format!("  {}", t.dtype.torch_name()) };
            outln!("  {name:<width$}  {:?}{dtype}", t.shape)?;
        }
    }
    let cfg = ClipConfig::from_state_dict(&sd)?;
    let v = &cfg.vision;
    let t = &cfg.text;
    outln!("config: {}", cfg.name())?;
    outln!(
        "  vision: ModifiedResNet, layers {:?}, width {}, attention-pool heads {}, {}x{} pixels, output {}",
        v.layers,
        v.width,
        v.heads,
        v.image_resolution,
        v.image_resolution,
        v.output_dim
    )?;
    outln!(
        "  text: transformer, {} layers, width {}, heads {}, context {}, vocabulary {}",
        t.layers,
        t.width,
        t.heads,
        t.context_length,
        t.vocab_size
    )?;
    outln!("  embedding: {}", cfg.embed_dim)?;
    cfg.check(&sd)?;
    let expected = cfg.tensors();
    let known: std::collections::HashSet<&str> = expected.iter().map(|s| s.name.as_str()).collect();
    let extra: Vec<&str> = sd.names().filter(|n| !known.contains(n)).collect();
    outln!("  every CLIP tensor is present with its shape")?;
    if !extra.is_empty() {
        outln!("  {} other tensors: {}", extra.len(), extra.join(", "))?;
    }
    Ok(())
}
