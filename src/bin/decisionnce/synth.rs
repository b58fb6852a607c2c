//! `decisionnce synth`: the built-in synthetic videos written in the EPIC-KITCHENS layout.

use clap::Args;
use decisionnce::Result;
use decisionnce::data::SynthConfig;
use decisionnce::data::synthetic::write_epic;
use std::io::Write;
use std::path::PathBuf;

#[derive(Args)]
pub struct SynthArgs {
    /// Folder to write to: <out>/<video_id>/frame_%010d.jpg and <out>/annotations.csv.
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
}

pub fn run(args: SynthArgs) -> Result<()> {
    let cfg = SynthConfig { videos: args.videos, frames: args.frames, size: args.size, seed: args.seed };
    let mut err = std::io::stderr();
    let summary = write_epic(&cfg, &args.out, |done, total| {
        if done == total || done % 16 == 0 {
            let _ = write!(err, "\rwriting videos: {done}/{total}");
            let _ = err.flush();
        }
    })?;
    eprintln!();
    println!(
        "wrote {} videos ({} frames of {} x {} px, {} distinct instructions) to {}",
        summary.videos,
        summary.frames,
        cfg.size,
        cfg.size,
        summary.instructions,
        args.out.display()
    );
    println!("annotations: {}", summary.annotations.display());
    Ok(())
}
