//! `cargo bench`: the matmul sweep (squares 256..2048 and the skinny transformer GEMMs) and the
//! dispatch-overhead measurement, on the adapter `DECISIONNCE_ADAPTER` picks. Set
//! `DECISIONNCE_BENCH_JSON=1` for one JSON object per line. Other kernels: `decisionnce bench`.

use decisionnce::bench::{BenchConfig, kernels};
use decisionnce::ops::MatmulKernel;
use decisionnce::{Gpu, Result};

fn main() -> Result<()> {
    let gpu = Gpu::from_env()?;
    let json = std::env::var_os("DECISIONNCE_BENCH_JSON").is_some();
    if !json {
        println!("adapter: {}", gpu.adapter_description());
    }
    let cfg = BenchConfig::default();
    let families: Vec<MatmulKernel> = [MatmulKernel::Subgroup, MatmulKernel::RegBlock, MatmulKernel::Tiled]
        .into_iter()
        .filter(|k| k.available(&gpu))
        .collect();
    for shape in kernels::matmul_suite() {
        for &kernel in &families {
            // The slow families only at the reference size, to keep the sweep short on CPU adapters.
            if kernel != MatmulKernel::for_gpu(&gpu) && shape.m * shape.n * shape.k != 1 << 30 {
                continue;
            }
            let r = kernels::matmul(&gpu, shape, Some(kernel), decisionnce::Dtype::F32, cfg)?;
            println!("{}", if json { r.to_json() } else { r.to_line() });
        }
    }
    let d = kernels::dispatch_overhead(&gpu, 2000)?;
    println!("{}", if json { d.to_json() } else { d.to_lines() });
    Ok(())
}
