//! The `decisionnce` command.

#[macro_use]
mod output;

mod bench;
mod checkpoint;
mod data;
mod embed;
mod eval;
mod flags;
mod info;
mod loss;
mod ranks;
mod synth;
mod tokenize;
mod train;

use clap::{CommandFactory, FromArgMatches, Parser, Subcommand};
use decisionnce::{AdapterChoice, Gpu};
use std::io::Write;
use std::process::ExitCode;

#[derive(Parser)]
#[command(name = "decisionnce", version, about = "DecisionNCE on a GPU-portable WGSL compute engine")]
struct Cli {
    /// Adapter: auto (a GPU if present, else the software adapter; under MPI, the GPU of the
    /// rank on its machine), gpu, gpu:K (the K-th GPU, from 0), or software.
    #[arg(long, global = true, env = "DECISIONNCE_ADAPTER", default_value = "auto")]
    adapter: AdapterChoice,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Pretrain with DecisionNCE (on the built-in synthetic videos when no data is given).
    Train(Box<train::TrainArgs>),
    /// List the adapters found, the one chosen, its features and limits.
    Info,
    /// Benchmark kernels (median time and GFLOP/s or GB/s).
    Bench(bench::BenchArgs),
    /// The DecisionNCE loss, reward matrix and gradients for embeddings in a safetensors file.
    Loss(loss::LossArgs),
    /// Write the built-in synthetic videos in the EPIC-KITCHENS layout.
    Synth(synth::SynthArgs),
    /// Check a dataset (clips, instructions, frames) and optionally dump augmented segments.
    Data(data::DataArgs),
    /// CLIP token ids of texts: one line of space-separated ids per text.
    Tokenize(tokenize::TokenizeArgs),
    /// Inspect or convert a CLIP checkpoint (.pth or .safetensors).
    Checkpoint(checkpoint::CheckpointArgs),
    /// CLIP features of texts and images from a checkpoint, written as safetensors.
    Embed(embed::EmbedArgs),
    /// Zero-shot reward of a frame sequence for an instruction: per step and total.
    Reward(embed::RewardArgs),
    /// Score a checkpoint zero-shot on annotated videos: progress correlations, retrieval, the
    /// mirror test, first-frame similarities; JSON, CSV and pictures.
    Eval(Box<eval::EvalArgs>),
}

/// Opens the device, printing the one line that says when `auto` fell back to software.
pub fn open_gpu(choice: AdapterChoice) -> decisionnce::Result<Gpu> {
    let gpu = Gpu::new(choice)?;
    if let Some(note) = gpu.fallback_note() {
        eprintln!("note: {note}");
    }
    Ok(gpu)
}

/// The private XDG_RUNTIME_DIR made by [`quiet_mesa`], removed when dropped (if still empty), so
/// that runs do not leave one directory each in the temporary folder.
struct RuntimeDir(Option<std::path::PathBuf>);

impl Drop for RuntimeDir {
    fn drop(&mut self) {
        if let Some(dir) = &self.0 {
            let _ = std::fs::remove_dir(dir);
        }
    }
}

fn quiet_mesa() -> RuntimeDir {
    // Mesa's software drivers complain on every start when XDG_RUNTIME_DIR is unset; give them a
    // private directory instead. Done before any thread exists.
    if std::env::var_os("XDG_RUNTIME_DIR").is_none() {
        let dir = std::env::temp_dir().join(format!("decisionnce-runtime-{}", std::process::id()));
        if std::fs::create_dir_all(&dir).is_ok() {
            // SAFETY: single-threaded at this point.
            unsafe { std::env::set_var("XDG_RUNTIME_DIR", &dir) };
            return RuntimeDir(Some(dir));
        }
    }
    RuntimeDir(None)
}

/// `--lr -1` is a value to refuse with a message naming the flag, not an unknown flag: numbers
/// that look negative are values in every subcommand.
fn negative_numbers_are_values(cmd: clap::Command) -> clap::Command {
    let names: Vec<String> = cmd.get_subcommands().map(|c| c.get_name().to_owned()).collect();
    let mut cmd = cmd.allow_negative_numbers(true);
    for name in names {
        cmd = cmd.mut_subcommand(name, negative_numbers_are_values);
    }
    cmd
}

fn main() -> ExitCode {
    let matches = negative_numbers_are_values(Cli::command()).get_matches();
    let cli = Cli::from_arg_matches(&matches).unwrap_or_else(|e| e.exit());
    // After parsing, which may exit (help, bad flags), so that only a run makes the directory.
    let _runtime = quiet_mesa();
    let done = |r: decisionnce::Result<()>| r.map(|()| ExitCode::SUCCESS);
    let result = match cli.command {
        Command::Train(args) => train::run(cli.adapter, *args),
        Command::Info => done(info::run(cli.adapter)),
        Command::Bench(args) => done(bench::run(cli.adapter, args)),
        Command::Loss(args) => done(loss::run(cli.adapter, args)),
        Command::Synth(args) => done(synth::run(args)),
        Command::Data(args) => done(data::run(args)),
        Command::Tokenize(args) => done(tokenize::run(args)),
        Command::Checkpoint(args) => done(checkpoint::run(args)),
        Command::Embed(args) => done(embed::run_embed(cli.adapter, args)),
        Command::Reward(args) => done(embed::run_reward(cli.adapter, args)),
        Command::Eval(args) => done(eval::run(cli.adapter, *args)),
    };
    match result.and_then(|code| output::flush().map(|()| code)) {
        Ok(code) => code,
        // The reader of our output has gone (`... | head -1`): stop quietly, as Unix tools do.
        Err(e) if output::is_broken_pipe(&e) => ExitCode::SUCCESS,
        Err(e) => {
            // Not eprintln!: a closed or full stderr must not turn an error into a panic.
            let _ = writeln!(std::io::stderr(), "error: {e}");
            ExitCode::FAILURE
        }
    }
}
