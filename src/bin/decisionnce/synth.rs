//! `decisionnce synth`: the built-in synthetic videos written in the EPIC-KITCHENS layout.

use crate::output::Progress;
use clap::Args;
use decisionnce::data::SynthConfig;
use decisionnce::data::read_annotations;
use decisionnce::data::synthetic::write_epic;
use decisionnce::eval::Mirrors;
use decisionnce::io::write_atomic;
use decisionnce::{Error, Result};
use std::path::PathBuf;

#[derive(Args)]
pub struct SynthArgs {
    /// Folder to write to: <out>/<video_id>/frame_%010d.jpg, <out>/annotations.csv and
    /// <out>/mirrors.csv (the pairs of instructions that undo each other, for `eval --mirrors`).
    #[arg(long)]
    out: PathBuf,
    /// Number of videos (mirrored pairs: 2k and 2k+1 share a scene).
    #[arg(long, default_value_t = SynthConfig::default().videos)]
    videos: usize,
    /// Frames per video.
    #[arg(long, default_value_t = SynthConfig::default().frames)]
    frames: usize,
    /// Frame width and height in pixels.
    #[arg(long, default_value_t = SynthConfig::default().size)]
    size: u32,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Write into --out even when it already holds files (those of the same names are replaced).
    #[arg(long)]
    overwrite: bool,
}

/// The file `synth` writes the mirrored instruction pairs to.
pub const MIRRORS_FILE: &str = "mirrors.csv";

pub fn run(args: SynthArgs) -> Result<()> {
    let cfg = SynthConfig { videos: args.videos, frames: args.frames, size: args.size, seed: args.seed };
    // An existing dataset is not replaced by accident.
    let holds_files = std::fs::read_dir(&args.out).map(|mut d| d.next().is_some()).unwrap_or(false);
    if holds_files && !args.overwrite {
        return Err(Error::invalid(
            "synth",
            format!("{} is not empty; choose another --out or pass --overwrite", args.out.display()),
        ));
    }
    let mut progress = Progress::new("writing videos", cfg.videos);
    let summary = write_epic(&cfg, &args.out, |done, _| progress.set(done));
    progress.finish();
    let summary = summary?;
    outln!(
        "wrote {} videos ({} frames of {} x {} px, {} distinct instructions) to {}",
        summary.videos,
        summary.frames,
        cfg.size,
        cfg.size,
        summary.instructions,
        args.out.display()
    )?;
    outln!("annotations: {}", summary.annotations.display())?;
    // The pairs of instructions that undo each other, for `eval --mirrors`.
    let texts: Vec<String> =
        read_annotations(&summary.annotations)?.into_iter().map(|r| r.narration).collect();
    let mirrors = Mirrors::synthetic(&texts)?;
    let path = args.out.join(MIRRORS_FILE);
    write_atomic(&path, mirrors.to_csv(&texts).as_bytes())?;
    outln!("mirrored instruction pairs: {} ({} pairs)", path.display(), mirrors.pairs())?;
    Ok(())
}
