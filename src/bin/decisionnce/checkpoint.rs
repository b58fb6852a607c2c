//! `decisionnce checkpoint`: what a CLIP checkpoint holds, and conversion to safetensors.

use clap::{Args, Subcommand};
use decisionnce::Result;
use decisionnce::clip::{ClipConfig, DType, StateDict};
use std::collections::BTreeMap;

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
    /// Write the state dict as safetensors under CLIP's key names (wrapper prefixes removed).
    Convert {
        /// A .pth (torch.save) or .safetensors file.
        input: String,
        /// The safetensors file to write.
        output: String,
    },
}

pub fn run(args: CheckpointArgs) -> Result<()> {
    match args.what {
        What::Inspect { file, brief } => inspect(&file, brief),
        What::Convert { input, output } => {
            let sd = StateDict::load(&input)?;
            sd.save_safetensors(&output)?;
            println!("wrote {output}: {} tensors", sd.len());
            Ok(())
        }
    }
}

fn inspect(file: &str, brief: bool) -> Result<()> {
    let sd = StateDict::load(file)?;
    let values: usize = sd.iter().map(|(_, t)| t.numel()).sum();
    let mut types: BTreeMap<&str, usize> = BTreeMap::new();
    for (_, t) in sd.iter() {
        *types.entry(t.dtype.torch_name()).or_default() += 1;
    }
    let types: Vec<String> = types.iter().map(|(k, v)| format!("{k} x{v}")).collect();
    println!("{file}: {} tensors, {values} values ({})", sd.len(), types.join(", "));
    if !brief {
        println!("tensors:");
        let width = sd.names().map(str::len).max().unwrap_or(0);
        for (name, t) in sd.iter() {
            let dtype =
                if t.dtype == DType::F32 { String::new() } else { format!("  {}", t.dtype.torch_name()) };
            println!("  {name:<width$}  {:?}{dtype}", t.shape);
        }
    }
    let cfg = ClipConfig::from_state_dict(&sd)?;
    let v = &cfg.vision;
    let t = &cfg.text;
    println!("config: {}", cfg.name());
    println!(
        "  vision: ModifiedResNet, layers {:?}, width {}, attention-pool heads {}, {}x{} pixels, output {}",
        v.layers, v.width, v.heads, v.image_resolution, v.image_resolution, v.output_dim
    );
    println!(
        "  text: transformer, {} layers, width {}, heads {}, context {}, vocabulary {}",
        t.layers, t.width, t.heads, t.context_length, t.vocab_size
    );
    println!("  embedding: {}", cfg.embed_dim);
    cfg.check(&sd)?;
    let expected = cfg.tensors();
    let known: std::collections::HashSet<&str> = expected.iter().map(|s| s.name.as_str()).collect();
    let extra: Vec<&str> = sd.names().filter(|n| !known.contains(n)).collect();
    println!("  every CLIP tensor is present with its shape");
    if !extra.is_empty() {
        println!("  {} other tensors: {}", extra.len(), extra.join(", "));
    }
    Ok(())
}
