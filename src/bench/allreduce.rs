//! `decisionnce bench allreduce`: the time of one step's gradient exchange in data-parallel
//! training, the bucketed all-reduce of [`crate::dist::reduce_gradients`].

use crate::dist::{Collective, reduce_gradients};
use crate::error::Result;
use crate::gpu::Gpu;
use crate::tensor::Tensor;
use std::time::Instant;

/// About the number of CLIP RN50's parameters (102.0 M, both towers): the floats one step
/// exchanges.
pub const RN50_PARAMETERS: usize = 102_007_137;

/// Floats per gradient tensor made up for the device measurement (RN50's largest are 2.4 M;
/// most are far smaller).
const TENSOR_FLOATS: usize = 1 << 20;

/// The median time of one exchange.
#[derive(Clone, Debug)]
pub struct AllreduceReport {
    pub ranks: usize,
    pub floats: usize,
    pub bucket_floats: usize,
    /// Host buffers only: the network (or shared memory) part.
    pub host_seconds: f64,
    /// From gradients on the device back to gradients on the device (readback, exchange,
    /// upload), when measured.
    pub device_seconds: Option<f64>,
}

impl AllreduceReport {
    /// Ring all-reduce moves 2 (N-1)/N of the data through each rank's link ("bus bandwidth").
    pub fn bus_gb_per_s(&self) -> f64 {
        let n = self.ranks as f64;
        let bytes = 4.0 * self.floats as f64 * 2.0 * (n - 1.0) / n;
        bytes / self.host_seconds / 1e9
    }

    pub fn to_line(&self) -> String {
        let device = self
            .device_seconds
            .map_or(String::new(), |d| format!(", with device readback and upload {:.1} ms", 1e3 * d));
        format!(
            "all-reduce of {:.1} M floats over {} ranks in buckets of {:.1} M: {:.1} ms ({:.2} GB/s bus bandwidth){device}",
            self.floats as f64 / 1e6,
            self.ranks,
            self.bucket_floats as f64 / 1e6,
            1e3 * self.host_seconds,
            self.bus_gb_per_s()
        )
    }

    pub fn to_json(&self) -> String {
        serde_json::json!({
            "bench": "allreduce", "ranks": self.ranks, "floats": self.floats,
            "bucket_floats": self.bucket_floats, "host_ms": 1e3 * self.host_seconds,
            "bus_gb_per_s": self.bus_gb_per_s(),
            "device_ms": self.device_seconds.map(|d| 1e3 * d),
        })
        .to_string()
    }
}

/// Times `runs` exchanges of `floats` (after `warmup`), in buckets of `bucket_floats`, on host
/// buffers and, with `gpu`, from and to gradients on the device. Every rank must call it.
pub fn allreduce(
    group: &dyn Collective,
    gpu: Option<&Gpu>,
    floats: usize,
    bucket_floats: usize,
    warmup: usize,
    runs: usize,
) -> Result<AllreduceReport> {
    let bucket = bucket_floats.clamp(1, floats.max(1));
    let mut buf = vec![1e-3f32; floats];
    let host = time(group, warmup, runs, || {
        for chunk in buf.chunks_mut(bucket) {
            group.all_reduce_sum(chunk)?;
            // Back to a small value, so repeated sums stay finite.
            chunk.fill(1e-3);
        }
        Ok(())
    })?;
    let device = match gpu {
        None => None,
        Some(gpu) => {
            let mut params = Vec::new();
            let mut left = floats;
            while left > 0 {
                let n = left.min(TENSOR_FLOATS);
                let p = Tensor::parameter(gpu, &vec![0.0; n], &[n])?;
                p.set_grad(Some(Tensor::from_slice(gpu, &vec![1e-3; n], &[n])?))?;
                params.push((format!("p{}", params.len()), p));
                left -= n;
            }
            let refs = || params.iter().map(|(n, p)| (n.as_str(), p));
            let n = group.size() as f32;
            Some(time(group, warmup, runs, || {
                reduce_gradients(group, refs(), |_| 1.0 / n, bucket)?;
                gpu.sync()
            })?)
        }
    };
    Ok(AllreduceReport {
        ranks: group.size(),
        floats,
        bucket_floats: bucket,
        host_seconds: host,
        device_seconds: device,
    })
}

/// The median over `runs` of `f`, started together on every rank (the slowest rank's time).
fn time(
    group: &dyn Collective,
    warmup: usize,
    runs: usize,
    mut f: impl FnMut() -> Result<()>,
) -> Result<f64> {
    for _ in 0..warmup {
        f()?;
    }
    let mut times = Vec::with_capacity(runs);
    for _ in 0..runs.max(1) {
        group.barrier()?;
        let t0 = Instant::now();
        f()?;
        group.barrier()?;
        times.push(t0.elapsed().as_secs_f64());
    }
    Ok(super::median(times))
}
