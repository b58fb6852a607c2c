//! Loader throughput: segments and frames per second of decode + augment on the loader's
//! threads, with no GPU involved.

use crate::data::{Dataset, Loader, LoaderConfig};
use crate::error::Result;
use std::sync::Arc;
use std::time::Instant;

/// One measured loader configuration.
#[derive(Clone, Debug)]
pub struct LoaderBenchResult {
    pub threads: usize,
    pub batch_size: usize,
    pub frames: usize,
    pub resolution: usize,
    /// Batches timed (after the warm-up ones).
    pub batches: usize,
    pub seconds: f64,
    pub source: String,
}

impl LoaderBenchResult {
    pub fn segments_per_s(&self) -> f64 {
        (self.batches * self.batch_size) as f64 / self.seconds
    }
    /// Frames decoded and augmented per second.
    pub fn frames_per_s(&self) -> f64 {
        self.segments_per_s() * self.frames as f64
    }
    pub fn frames_per_s_per_thread(&self) -> f64 {
        self.frames_per_s() / self.threads as f64
    }

    fn shape(&self) -> String {
        format!("b{} f{} {}px", self.batch_size, self.frames, self.resolution)
    }

    pub fn to_line(&self) -> String {
        format!(
            "loader  {:<18} threads {:>2}  {:>9.1} segments/s  {:>9.1} frames/s  {:>8.1} frames/s per thread  \
             ({} batches in {:.2} s)",
            self.shape(),
            self.threads,
            self.segments_per_s(),
            self.frames_per_s(),
            self.frames_per_s_per_thread(),
            self.batches,
            self.seconds
        )
    }

    pub fn to_json(&self) -> String {
        serde_json::json!({
            "kernel": "loader",
            "shape": self.shape(),
            "threads": self.threads,
            "batches": self.batches,
            "seconds": self.seconds,
            "segments_per_s": self.segments_per_s(),
            "frames_per_s": self.frames_per_s(),
            "frames_per_s_per_thread": self.frames_per_s_per_thread(),
            "source": self.source,
        })
        .to_string()
    }
}

/// Starts a loader, takes `warmup` batches (threads starting, queue filling), then times
/// `batches` more. The queue holds at most `cfg.prefetch` batches, so with `batches` well above
/// that the rate is the threads' steady rate.
pub fn loader(
    data: Arc<Dataset>,
    cfg: LoaderConfig,
    warmup: usize,
    batches: usize,
) -> Result<LoaderBenchResult> {
    let (threads, batch_size, frames, resolution) =
        (cfg.threads.max(1), cfg.batch_size, cfg.frames, cfg.augment.resolution);
    let source = data.name().to_string();
    let mut l = Loader::new(data, cfg)?;
    for _ in 0..warmup {
        l.next_batch()?;
    }
    let batches = batches.max(1);
    let start = Instant::now();
    for _ in 0..batches {
        l.next_batch()?;
    }
    let seconds = start.elapsed().as_secs_f64();
    Ok(LoaderBenchResult { threads, batch_size, frames, resolution, batches, seconds, source })
}
