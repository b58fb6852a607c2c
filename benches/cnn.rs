//! CNN kernel benchmarks at RN50 shapes (conv2d forward and backward with the equal-size GEMM,
//! batchnorm train/eval/backward, average pooling), one JSON line each: `cargo bench --bench cnn`.
//! The batch comes from DECISIONNCE_BENCH_BATCH (default 2).

use decisionnce::bench::{BenchConfig, conv};
use decisionnce::{Dtype, Gpu};

fn main() -> decisionnce::Result<()> {
    let gpu = Gpu::from_env()?;
    let cfg = BenchConfig::default();
    let batch = std::env::var("DECISIONNCE_BENCH_BATCH").ok().and_then(|v| v.parse().ok()).unwrap_or(2);
    for s in conv::conv_suite(batch) {
        let (c, g) = conv::conv_vs_gemm(&gpu, s, None, 1, cfg)?;
        println!("{}\n{}", c.to_json(), g.to_json());
        for r in conv::conv2d_backward(&gpu, s, None, decisionnce::Dtype::F32, cfg)? {
            println!("{}", r.to_json());
        }
    }
    for s in conv::batchnorm_suite(batch) {
        for (training, backward) in [(true, false), (false, false), (true, true)] {
            println!(
                "{}",
                conv::batchnorm(&gpu, s, training, backward, None, None, Dtype::F32, cfg)?.to_json()
            );
        }
    }
    for (s, k) in conv::avgpool_suite(batch) {
        for backward in [false, true] {
            println!("{}", conv::avgpool(&gpu, s, k, backward, Dtype::F32, cfg)?.to_json());
        }
    }
    Ok(())
}
