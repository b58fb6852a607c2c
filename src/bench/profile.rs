//! Step profiles (`bench train --profile`, `bench clip --profile`): time, dispatches and bytes
//! bound per kernel family over whole steps, from [`Gpu::begin_profile`].
//!
//! Times are GPU timestamps around each run of same-family dispatches where the adapter has
//! them (each run is then its own compute pass, the only change to the step), and otherwise
//! (or with `--wall-clock`) host time around record + submit + wait of each group of same-family
//! dispatches, which submits once per group and so changes the step. Bytes are the sizes of the
//! storage bindings each dispatch binds, read-only ones as read and `read_write` ones as
//! written: what the kernels may touch, an upper bound of their traffic when every element is
//! touched once, not a measurement. FLOPs are what the GEMM-shaped launches (matmul, the
//! convolutions' three passes) declare, 2 per multiply-add of their problem: with the time they
//! give each such kernel's GFLOP/s, to set beside its own benchmark's.

use crate::error::Result;
use crate::gpu::{FamilyProfile, Gpu, ProfileGrain, ProfileTiming};
use std::time::Instant;

/// Per-step totals of a profile.
#[derive(Clone, Debug)]
pub struct StepProfile {
    /// What was stepped (`train_step`, `clip/vision fwd+bwd`, ..) and at what shape.
    pub kernel: String,
    pub shape: String,
    pub adapter: String,
    pub timing: ProfileTiming,
    pub grain: ProfileGrain,
    pub steps: usize,
    /// Host wall clock of a whole profiled step (mean).
    pub step_ms: f64,
    /// Dispatches per step as the device's counters saw them (the profile's rows add up to it).
    pub dispatches_per_step: f64,
    pub submits_per_step: f64,
    /// One row per family that ran, with every count and time per step.
    pub families: Vec<FamilyProfile>,
}

fn timing_name(t: ProfileTiming) -> &'static str {
    match t {
        ProfileTiming::GpuTimestamps => "gpu-timestamps",
        ProfileTiming::Wall => "wall",
    }
}

impl StepProfile {
    /// Milliseconds per step inside the families' timed runs.
    pub fn family_ms(&self) -> f64 {
        self.families.iter().map(|f| f.ms).sum()
    }

    /// Milliseconds per step of the rows that declared FLOPs (the GEMM-shaped ones): what the
    /// total's GFLOP/s is over, as each row's is over its own time.
    fn gemm_ms(&self) -> f64 {
        self.families.iter().filter(|f| f.flops > 0).map(|f| f.ms).sum()
    }

    fn row_json(&self, f: &FamilyProfile, gemm_ms: f64) -> serde_json::Value {
        serde_json::json!({
            "kernel": format!("{} profile", self.kernel),
            "shape": self.shape,
            "family": f.family,
            "kernel_name": f.kernel,
            "launch_shape": f.shape,
            "dispatches": f.dispatches,
            "runs": f.runs,
            "ms": f.ms,
            "share": f.ms / self.step_ms,
            "bytes_read": f.bytes_read,
            "bytes_written": f.bytes_written,
            "gbps": giga_per_s(f.bytes_read + f.bytes_written, f.ms),
            "flops": f.flops,
            "gflops": giga_per_s(f.flops, gemm_ms),
            "steps": self.steps,
            "adapter": self.adapter,
            "timing": timing_name(self.timing),
        })
    }

    /// The `--json` lines: one object per family, then one with `family` = `total` that adds
    /// the step's wall clock (`step_ms`), the time no family's run covered (`unattributed_ms`)
    /// and the submits per step.
    pub fn to_json_lines(&self) -> Vec<String> {
        let mut lines: Vec<String> =
            self.families.iter().map(|f| self.row_json(f, f.ms).to_string()).collect();
        let total = FamilyProfile {
            family: "total",
            kernel: None,
            shape: None,
            dispatches: self.families.iter().map(|f| f.dispatches).sum(),
            runs: self.families.iter().map(|f| f.runs).sum(),
            bytes_read: self.families.iter().map(|f| f.bytes_read).sum(),
            bytes_written: self.families.iter().map(|f| f.bytes_written).sum(),
            flops: self.families.iter().map(|f| f.flops).sum(),
            ms: self.family_ms(),
        };
        let mut v = self.row_json(&total, self.gemm_ms());
        v["step_ms"] = serde_json::json!(self.step_ms);
        v["unattributed_ms"] = serde_json::json!(self.step_ms - self.family_ms());
        v["dispatches_per_step"] = serde_json::json!(self.dispatches_per_step);
        v["submits_per_step"] = serde_json::json!(self.submits_per_step);
        lines.push(v.to_string());
        lines
    }

    /// The table: one line per family (or kernel), most time first, then the total.
    pub fn to_table(&self) -> String {
        let per_kernel = self.grain.per_kernel();
        let same = match self.grain {
            ProfileGrain::Family => "same-family",
            ProfileGrain::Kernel => "same-kernel",
            ProfileGrain::Shape => "same-kernel, same-shape",
        };
        let timing = match self.timing {
            ProfileTiming::GpuTimestamps => format!("GPU timestamps around each run of {same} dispatches"),
            ProfileTiming::Wall => format!(
                "wall clock: record + submit + wait per group of {same} dispatches (one submit per group, so the step differs)"
            ),
        };
        let name_of = |f: &FamilyProfile| match (&f.kernel, &f.shape) {
            (Some(k), Some(shape)) => format!("{k} {shape}"),
            (Some(k), None) => k.clone(),
            (None, _) => f.family.to_string(),
        };
        // Kernel names are long (`matmul_subgroup[l=8 ra=4 ..]::matmul`): the column fits them.
        let width = self.families.iter().map(|f| name_of(f).len()).max().unwrap_or(0).max(12);
        let mut out = format!(
            "{} {} profile: {:.1} ms per step (wall), {:.0} dispatches, {:.1} submits per step, mean of {} steps\n\
             timing: {timing}\n\
             GB moved: sizes of the storage bindings each dispatch binds (read-only + read_write), not measured traffic\n\
             GFLOP/s: 2 per multiply-add of the GEMM-shaped launches (matmul, conv2d's passes) over their time\n\
             {:<w$} {:>10} {:>7} {:>10} {:>7} {:>10} {:>10} {:>8} {:>8}\n",
            self.kernel,
            self.shape,
            self.step_ms,
            self.dispatches_per_step,
            self.submits_per_step,
            self.steps,
            match self.grain {
                ProfileGrain::Family => "family",
                ProfileGrain::Kernel => "kernel",
                ProfileGrain::Shape => "kernel and launch shape",
            },
            "dispatches",
            "runs",
            "ms",
            "% step",
            "GB read",
            "GB written",
            "GB/s",
            "GFLOP/s",
            w = width,
        );
        let mut rows: Vec<&FamilyProfile> = self.families.iter().collect();
        rows.sort_by(|a, b| b.ms.total_cmp(&a.ms));
        let line = |name: &str,
                    d: u64,
                    r: u64,
                    ms: f64,
                    read: u64,
                    written: u64,
                    (flops, gemm_ms): (u64, f64)| {
            let gbps = giga_per_s(read + written, ms);
            let rate = if flops > 0 { format!("{:.2}", giga_per_s(flops, gemm_ms)) } else { "-".to_string() };
            format!(
                "{name:<width$} {d:>10} {r:>7} {ms:>10.2} {:>6.1}% {:>10.4} {:>10.4} {gbps:>8.2} {rate:>8}\n",
                100.0 * ms / self.step_ms,
                read as f64 / 1e9,
                written as f64 / 1e9,
            )
        };
        for f in rows {
            out += &line(
                &name_of(f),
                f.dispatches,
                f.runs,
                f.ms,
                f.bytes_read,
                f.bytes_written,
                (f.flops, f.ms),
            );
        }
        let sum = |g: fn(&FamilyProfile) -> u64| self.families.iter().map(g).sum::<u64>();
        out += &line(
            if per_kernel { "all kernels" } else { "all families" },
            sum(|f| f.dispatches),
            sum(|f| f.runs),
            self.family_ms(),
            sum(|f| f.bytes_read),
            sum(|f| f.bytes_written),
            (sum(|f| f.flops), self.gemm_ms()),
        );
        out += &format!(
            "{:<width$} {:>29.2} {:>6.1}%  (host recording, submits, gaps between runs)\n",
            "outside",
            self.step_ms - self.family_ms(),
            100.0 * (self.step_ms - self.family_ms()) / self.step_ms
        );
        out
    }
}

/// Billions per second of `amount` (bytes for GB/s, FLOPs for GFLOP/s) in `ms` (0 where no time
/// was measured).
fn giga_per_s(amount: u64, ms: f64) -> f64 {
    if ms > 0.0 { amount as f64 / (ms * 1e-3) / 1e9 } else { 0.0 }
}

/// How a profile is taken: timing and rows.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ProfileConfig {
    /// Host clock per group even where the adapter has timestamps.
    pub wall_clock: bool,
    pub grain: ProfileGrain,
}

/// Runs `step` (which must finish its own work: read a result back or sync) `warmup` times, then
/// `steps` times under a profile; counts and times are per step.
pub fn profile_steps(
    gpu: &Gpu,
    kernel: &str,
    shape: &str,
    warmup: usize,
    steps: usize,
    how: ProfileConfig,
    mut step: impl FnMut() -> Result<()>,
) -> Result<StepProfile> {
    for _ in 0..warmup {
        step()?;
    }
    let steps = steps.max(1);
    let timing = gpu.begin_profile_by(how.wall_clock, how.grain)?;
    let before = gpu.dispatch_stats();
    let start = Instant::now();
    let ran = (0..steps).try_for_each(|_| step());
    let wall_ms = start.elapsed().as_secs_f64() * 1e3;
    let after = gpu.dispatch_stats();
    // Close the profile even when a step failed, so the device is left without one.
    let profile = gpu.end_profile();
    ran?;
    let profile = profile?;
    let n = steps as u64;
    let families = profile
        .families
        .into_iter()
        .map(|f| FamilyProfile {
            dispatches: f.dispatches.div_ceil(n),
            runs: f.runs.div_ceil(n),
            bytes_read: f.bytes_read / n,
            bytes_written: f.bytes_written / n,
            flops: f.flops / n,
            ms: f.ms / steps as f64,
            ..f
        })
        .collect();
    Ok(StepProfile {
        kernel: kernel.to_string(),
        shape: shape.to_string(),
        adapter: gpu.adapter_description(),
        timing,
        grain: how.grain,
        steps,
        step_ms: wall_ms / steps as f64,
        dispatches_per_step: (after.dispatches - before.dispatches) as f64 / steps as f64,
        submits_per_step: (after.submits - before.submits) as f64 / steps as f64,
        families,
    })
}
