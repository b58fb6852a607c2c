//! The benchmark harness behind `decisionnce bench` and `benches/`: warm-up, repeated runs timed
//! with GPU timestamp queries where the adapter has them (host wall clock around a full sync
//! otherwise), the median, and one JSON object per line for scripts.

use crate::error::Result;
use crate::gpu::Gpu;
use std::time::Instant;

/// How a benchmark was timed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Timing {
    /// GPU timestamps around the recorded kernels (no submit or host overhead).
    GpuTimestamps,
    /// Host clock around record, submit and wait.
    Wall,
}

/// One measured kernel at one shape.
#[derive(Clone, Debug)]
pub struct BenchResult {
    pub kernel: String,
    pub shape: String,
    pub median_ms: f64,
    pub min_ms: f64,
    pub runs: usize,
    /// Useful floating-point work per run, when the kernel is compute-bound.
    pub flops: Option<f64>,
    /// Bytes moved per run, when the kernel is memory-bound.
    pub bytes: Option<f64>,
    pub adapter: String,
    pub timing: Timing,
    /// Items processed per run and what they are (images, sequences), for an items/s rate.
    pub items: Option<(f64, &'static str)>,
}

impl BenchResult {
    pub fn gflops(&self) -> Option<f64> {
        self.flops.map(|f| f / (self.median_ms * 1e-3) / 1e9)
    }
    pub fn gbps(&self) -> Option<f64> {
        self.bytes.map(|b| b / (self.median_ms * 1e-3) / 1e9)
    }
    /// Items per second at the median time, and what the items are.
    pub fn rate(&self) -> Option<(f64, &'static str)> {
        self.items.map(|(n, what)| (n / (self.median_ms * 1e-3), what))
    }
    /// The same result counting `n` `what`s per run.
    pub fn with_items(self, n: usize, what: &'static str) -> Self {
        Self { items: Some((n as f64, what)), ..self }
    }

    /// The `--json` line: kernel, shape, median_ms, gflops or gbps, adapter, and how it was timed.
    pub fn to_json(&self) -> String {
        let mut v = serde_json::json!({
            "kernel": self.kernel,
            "shape": self.shape,
            "median_ms": self.median_ms,
            "min_ms": self.min_ms,
            "runs": self.runs,
            "adapter": self.adapter,
            "timing": match self.timing { Timing::GpuTimestamps => "gpu-timestamps", Timing::Wall => "wall" },
        });
        if let Some(g) = self.gflops() {
            v["gflops"] = serde_json::json!(g);
        }
        if let Some(g) = self.gbps() {
            v["gbps"] = serde_json::json!(g);
        }
        if let Some((r, what)) = self.rate() {
            v[format!("{what}_per_s")] = serde_json::json!(r);
        }
        v.to_string()
    }

    /// One human-readable line.
    pub fn to_line(&self) -> String {
        let rate = match (self.gflops(), self.gbps()) {
            (Some(g), _) => format!("{g:9.2} GFLOP/s"),
            (None, Some(b)) => format!("{b:9.2} GB/s"),
            _ => String::new(),
        };
        let rate = match self.rate() {
            Some((r, what)) => format!("{rate}  {r:9.2} {what}/s"),
            None => rate,
        };
        format!(
            "{:<24} {:<28} median {:>10.3} ms  min {:>10.3} ms  {rate}  ({} runs, {})",
            self.kernel,
            self.shape,
            self.median_ms,
            self.min_ms,
            self.runs,
            match self.timing {
                Timing::GpuTimestamps => "GPU timestamps",
                Timing::Wall => "wall clock",
            }
        )
    }
}

/// Warm-up and measurement counts.
#[derive(Clone, Copy, Debug)]
pub struct BenchConfig {
    pub warmup: usize,
    pub runs: usize,
    /// Time with the host clock even when timestamps are available.
    pub wall_clock: bool,
}

impl Default for BenchConfig {
    fn default() -> Self {
        Self { warmup: 2, runs: 7, wall_clock: false }
    }
}

pub(crate) fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) }
}

/// A benchmark's name for a run on `precision` storage: `base` for f32, `base/f16` for f16.
pub(crate) fn with_precision(base: String, precision: crate::dtype::Dtype) -> String {
    match precision {
        crate::dtype::Dtype::F32 => base,
        _ => format!("{base}/{precision}"),
    }
}

/// A tensor of uniform values in [-1, 1) from `seed`: benchmark inputs.
pub fn random_tensor(gpu: &Gpu, shape: &[usize], seed: u64) -> Result<crate::tensor::Tensor> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let n: usize = shape.iter().product();
    let data: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
    crate::tensor::Tensor::from_slice(gpu, &data, shape)
}

/// Runs `body` (which records GPU work) `warmup` times, then `runs` timed times.
pub fn measure(
    gpu: &Gpu,
    kernel: &str,
    shape: &str,
    flops: Option<f64>,
    bytes: Option<f64>,
    cfg: BenchConfig,
    mut body: impl FnMut() -> Result<()>,
) -> Result<BenchResult> {
    for _ in 0..cfg.warmup {
        body()?;
    }
    gpu.sync()?;
    let runs = cfg.runs.max(1);
    let gpu_times = if cfg.wall_clock { None } else { gpu.time_region(runs as u32, &mut body)? };
    let (times, timing) = match gpu_times {
        Some(t) if t.iter().all(|&x| x > 0.0) => (t, Timing::GpuTimestamps),
        _ => {
            let mut t = Vec::with_capacity(runs);
            for _ in 0..runs {
                let start = Instant::now();
                body()?;
                gpu.sync()?;
                t.push(start.elapsed().as_secs_f64() * 1e3);
            }
            (t, Timing::Wall)
        }
    };
    let min_ms = times.iter().copied().fold(f64::INFINITY, f64::min);
    Ok(BenchResult {
        kernel: kernel.to_string(),
        shape: shape.to_string(),
        median_ms: median(times),
        min_ms,
        runs,
        flops,
        bytes,
        adapter: gpu.adapter_info().name.clone(),
        timing,
        items: None,
    })
}

pub mod allreduce;
pub mod attention;
pub mod clip;
pub mod conv;
pub mod kernels;
pub mod loader;
pub mod objective;
pub mod profile;
pub mod train;
