//! `decisionnce data`: checks a dataset before a long run, and shows what the model will see.

use crate::flags;
use crate::output::Progress;
use clap::Args;
use decisionnce::clip::Tokenizer;
use decisionnce::data::augment::contact_sheet;
use decisionnce::data::{Augment, Dataset, Loader, LoaderConfig, SamplingMode, printable};
use decisionnce::{Error, Result};
use std::path::{Path, PathBuf};
use std::sync::Arc;

#[derive(Args)]
pub struct DataArgs {
    /// Folder holding <video_id>/frame_%010d.jpg.
    #[arg(long)]
    data_root: PathBuf,
    /// EPIC-KITCHENS style annotation CSV.
    #[arg(long)]
    annotations: PathBuf,
    /// Write augmented segments as PNG contact sheets into this folder.
    #[arg(long)]
    dump: Option<PathBuf>,
    /// Segments to write with --dump.
    #[arg(long, default_value_t = 8, requires = "dump", value_parser = flags::at_least_one)]
    samples: usize,
    /// Frames per segment.
    #[arg(long, default_value_t = 2, value_parser = flags::at_least_one)]
    frames: usize,
    /// Side of the model's input in pixels (at most 4096).
    #[arg(long, default_value_t = 224, value_parser = flags::at_least_one)]
    resolution: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Frame sampling: official or paper.
    #[arg(long, default_value = "official", value_parser = SamplingMode::parse)]
    mode: SamplingMode,
    /// Decode every frame (slow on a large dataset); without it only file headers are read.
    #[arg(long)]
    decode: bool,
    /// Also check that batches of this many distinct instructions can be formed.
    #[arg(long, value_parser = flags::at_least_one)]
    batch_size: Option<usize>,
}

/// A file-name-safe form of an instruction: lower-case letters and digits, '_' between words.
pub fn sanitise(text: &str) -> String {
    let mut s = String::new();
    for c in text.chars() {
        if c.is_ascii_alphanumeric() {
            s.push(c.to_ascii_lowercase());
        } else if !s.ends_with('_') {
            s.push('_');
        }
    }
    let s: String = s.trim_matches('_').chars().take(80).collect();
    let s = s.trim_end_matches('_').to_string();
    if s.is_empty() { "instruction".into() } else { s }
}

/// One report line for missing or unreadable frames, naming the first few.
fn frames_line(what: &str, count: u64, examples: &[String]) -> Result<()> {
    if count == 0 {
        return Ok(());
    }
    let more = if count as usize > examples.len() {
        format!(" (and {} more)", count as usize - examples.len())
    } else {
        String::new()
    };
    outln!("  {what}: {}{more}", examples.join(", "))
}

pub fn run(args: DataArgs) -> Result<()> {
    // Settings first: a bad --resolution or --frames is reported before the dataset is read.
    Augment::with_resolution(args.resolution).validate()?;
    let mut data = Dataset::open_epic(&args.data_root, &args.annotations)?;
    outln!("dataset: {}", data.name())?;
    outln!("clips annotated: {}", data.clips().len() + data.dropped_at_open())?;
    if data.dropped_at_open() > 0 {
        outln!("clips dropped (video folder missing): {}", data.dropped_at_open())?;
    }
    // What `train` starts from: the clips whose video folder exists.
    let opened = data.clips().len();
    let mut progress = Progress::new("checking clips", opened);
    let report = data.check(args.decode, |done, _| progress.set(done));
    progress.finish();
    let report = report?;
    let how = if args.decode { "every frame decoded" } else { "headers read; --decode to decode" };
    outln!(
        "frames: {} found, {} missing, {} unreadable ({how})",
        report.frames_found,
        report.frames_missing,
        report.frames_unreadable
    )?;
    frames_line("missing", report.frames_missing, &report.missing_examples)?;
    frames_line("unreadable", report.frames_unreadable, &report.unreadable_examples)?;
    outln!(
        "clips with no readable frame: {} (train drops them when it meets them); instructions left without a clip: {}",
        report.clips_dropped,
        report.instructions_dropped
    )?;
    outln!("clips usable: {} of the {opened} train starts with", report.clips)?;
    outln!("distinct instructions: {}", report.instructions)?;
    // Train refuses these without --truncate, and cuts them with it.
    let tokenizer = Tokenizer::new()?;
    let long = data.overlong_instructions(&tokenizer)?;
    if let Some(&(first, tokens)) = long.first() {
        outln!(
            "instructions longer than the {}-token text context: {} (train refuses them without --truncate); the first, '{}', has {tokens}",
            tokenizer.context_length(),
            long.len(),
            printable(&data.instructions()[first].text)
        )?;
    }
    outln!(
        "clip length (frames): min {}, median {}, mean {:.1}, max {}",
        report.length_min,
        report.length_median,
        report.length_mean,
        report.length_max
    )?;
    let short = data.clips().iter().filter(|c| (c.len() as usize) < args.frames).count();
    if short > 0 {
        outln!("clips shorter than {} frames (frames repeat in their segments): {short}", args.frames)?;
    }
    if let Some(b) = args.batch_size {
        data.require_instructions(b)?;
        outln!("batches of {b}: {} per epoch", report.instructions / b)?;
    }
    if let Some(dir) = &args.dump {
        dump(Arc::new(data), &args, dir)?;
    }
    Ok(())
}

fn dump(data: Arc<Dataset>, args: &DataArgs, dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|source| Error::Io { path: dir.display().to_string(), source })?;
    let cfg = LoaderConfig {
        batch_size: 1,
        frames: args.frames,
        mode: args.mode,
        augment: Augment::with_resolution(args.resolution),
        threads: 2,
        prefetch: 4,
        seed: args.seed,
        pairs: Vec::new(),
        neighbours: Vec::new(),
        rows: None,
    };
    let mut loader = Loader::new(data.clone(), cfg)?;
    for i in 0..args.samples {
        let batch = loader.next_batch()?;
        let sheet = contact_sheet(batch.segment(0), args.frames, args.resolution);
        let frames: Vec<String> = batch.frames[0].iter().map(|f| f.to_string()).collect();
        let name = format!("{i:03}_{}.png", sanitise(&batch.texts[0]));
        let path = dir.join(&name);
        sheet
            .save_with_format(&path, image::ImageFormat::Png)
            .map_err(|e| Error::Io { path: path.display().to_string(), source: std::io::Error::other(e) })?;
        let clip = &data.clips()[batch.clips[0]];
        outln!(
            "  {name}: {} frames {} of {}",
            printable(&clip.video_id),
            frames.join(","),
            printable(&batch.texts[0])
        )?;
    }
    let stats = data.stats();
    outln!(
        "wrote {} contact sheets to {} (frames replaced: {}, clips dropped while loading: {})",
        args.samples,
        dir.display(),
        stats.frames_replaced,
        stats.clips_dropped
    )?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::sanitise;

    #[test]
    fn file_names_from_instructions() {
        assert_eq!(sanitise("move the red block left"), "move_the_red_block_left");
        assert_eq!(sanitise("  Put 'the' cup, then /../ go!  "), "put_the_cup_then_go");
        assert_eq!(sanitise("ünïcode ☕"), "n_code");
        assert_eq!(sanitise("!!!"), "instruction");
        assert_eq!(sanitise(&"ab ".repeat(60)).len(), 80);
        assert!(!sanitise(&"ab ".repeat(60)).ends_with('_'));
    }
}
