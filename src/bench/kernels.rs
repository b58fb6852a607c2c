//! Benchmarks of the engine's kernels, shared by `decisionnce bench` and `benches/`.

use super::{BenchConfig, BenchResult, measure, random_tensor};
use crate::dtype::Dtype;
use crate::error::Result;
use crate::gpu::Gpu;
use crate::ops::{MatmulKernel, MatmulOptions};
use crate::tensor::Tensor;
use std::time::Instant;

/// One matmul shape: C[batch, m, n] = op(A) op(B).
#[derive(Clone, Copy, Debug)]
pub struct MatmulShape {
    pub batch: usize,
    pub m: usize,
    pub n: usize,
    pub k: usize,
    pub opts: MatmulOptions,
}

impl MatmulShape {
    pub fn square(s: usize) -> Self {
        Self { batch: 1, m: s, n: s, k: s, opts: MatmulOptions::default() }
    }
    fn label(&self) -> String {
        let t = match (self.opts.trans_a, self.opts.trans_b) {
            (false, false) => "nn",
            (false, true) => "nt",
            (true, false) => "tn",
            (true, true) => "tt",
        };
        if self.batch > 1 {
            format!("{}x{}x{}x{} {t}", self.batch, self.m, self.n, self.k)
        } else {
            format!("{}x{}x{} {t}", self.m, self.n, self.k)
        }
    }
}

/// Times one matmul (forward only) on `kernel` (the adapter's default when `None`) with operands
/// and result stored as `precision` (f16 accumulates in f32; its name is `matmul/KERNEL/f16`).
pub fn matmul(
    gpu: &Gpu,
    s: MatmulShape,
    kernel: Option<MatmulKernel>,
    precision: Dtype,
    cfg: BenchConfig,
) -> Result<BenchResult> {
    let kernel = kernel.unwrap_or_else(|| MatmulKernel::for_gpu(gpu));
    let a_shape = if s.opts.trans_a { [s.batch, s.k, s.m] } else { [s.batch, s.m, s.k] };
    let b_shape = if s.opts.trans_b { [s.batch, s.n, s.k] } else { [s.batch, s.k, s.n] };
    let a = random_tensor(gpu, &a_shape, 1)?.to_dtype(precision)?;
    let b = random_tensor(gpu, &b_shape, 2)?.to_dtype(precision)?;
    let flops = 2.0 * (s.batch * s.m * s.n * s.k) as f64;
    let name = super::with_precision(format!("matmul/{}", kernel.name()), precision);
    measure(gpu, &name, &s.label(), Some(flops), None, cfg, || a.matmul_with(&b, s.opts, kernel).map(drop))
}

/// The shapes `benches/` sweeps: squares 256..2048 and the skinny GEMMs of the text tower
/// (batch x 77 tokens x width 512, MLP 4x) and of an RN50 attention pool.
pub fn matmul_suite() -> Vec<MatmulShape> {
    let mut v: Vec<MatmulShape> = [256, 512, 1024, 2048].into_iter().map(MatmulShape::square).collect();
    let nt = MatmulOptions { trans_a: false, trans_b: true };
    for (m, n, k) in [(8 * 77, 1536, 512), (8 * 77, 2048, 512), (8 * 77, 512, 2048), (8 * 50, 2048, 2048)] {
        v.push(MatmulShape { batch: 1, m, n, k, opts: nt });
    }
    // Attention scores per head: [77, 64] x [77, 64]^T, batch 8 sequences x 8 heads.
    v.push(MatmulShape { batch: 64, m: 77, n: 77, k: 64, opts: nt });
    v
}

/// Dispatch overhead: host time to record one dispatch, and the GPU-side cost of many
/// dispatches in one submit against one submit each.
pub struct DispatchOverhead {
    pub adapter: String,
    pub count: usize,
    pub record_us: f64,
    pub batched_us: f64,
    pub per_submit_us: f64,
}

impl DispatchOverhead {
    pub fn to_json(&self) -> String {
        serde_json::json!({
            "kernel": "dispatch-overhead",
            "shape": format!("{} dispatches of fill[256]", self.count),
            "record_us_per_dispatch": self.record_us,
            "one_submit_us_per_dispatch": self.batched_us,
            "submit_each_us_per_dispatch": self.per_submit_us,
            "median_ms": self.batched_us * self.count as f64 * 1e-3,
            "adapter": self.adapter,
        })
        .to_string()
    }
    pub fn to_lines(&self) -> String {
        format!(
            "dispatch overhead on {} ({} tiny dispatches):\n  recording            {:8.2} us per dispatch (host)\n  one submit for all   {:8.2} us per dispatch (record + submit + wait)\n  one submit each      {:8.2} us per dispatch (record + submit + wait)",
            self.adapter, self.count, self.record_us, self.batched_us, self.per_submit_us
        )
    }
}

pub fn dispatch_overhead(gpu: &Gpu, count: usize) -> Result<DispatchOverhead> {
    let t = Tensor::zeros(gpu, &[256])?;
    // Warm the pipeline.
    t.fill_(1.0)?;
    gpu.sync()?;
    let start = Instant::now();
    for i in 0..count {
        t.fill_(i as f32)?;
    }
    let record = start.elapsed().as_secs_f64();
    gpu.sync()?;
    let batched = start.elapsed().as_secs_f64();
    let start = Instant::now();
    for i in 0..count {
        t.fill_(i as f32)?;
        gpu.flush();
    }
    gpu.sync()?;
    let each = start.elapsed().as_secs_f64();
    let us = |s: f64| s * 1e6 / count as f64;
    Ok(DispatchOverhead {
        adapter: gpu.adapter_info().name.clone(),
        count,
        record_us: us(record),
        batched_us: us(batched),
        per_submit_us: us(each),
    })
}
