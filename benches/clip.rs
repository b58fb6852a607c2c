//! CLIP encoders with random RN50 weights, one JSON line each: `cargo bench --bench clip`. The
//! image encoder's eval forward on 224x224 images and the text tower's forward on full 77-token
//! sequences, at batch 8 images / 64 texts on a GPU and 2 / 2 on the software adapter (override
//! with DECISIONNCE_BENCH_BATCH=IMAGES,TEXTS).

use decisionnce::Gpu;
use decisionnce::bench::BenchConfig;
use decisionnce::bench::clip::{ClipShape, TowerRun, text, vision};

fn main() -> decisionnce::Result<()> {
    let gpu = Gpu::from_env()?;
    let cfg = BenchConfig { warmup: 1, runs: 3, ..BenchConfig::default() };
    let default = if gpu.is_software() { (2, 2) } else { (8, 64) };
    let (images, texts) = std::env::var("DECISIONNCE_BENCH_BATCH")
        .ok()
        .and_then(|v| {
            let (a, b) = v.split_once(',')?;
            Some((a.trim().parse().ok()?, b.trim().parse().ok()?))
        })
        .unwrap_or(default);
    println!("{}", vision(&gpu, TowerRun::forward(ClipShape::Rn50, images), cfg)?.to_json());
    println!("{}", text(&gpu, TowerRun::forward(ClipShape::Rn50, texts), cfg)?.to_json());
    Ok(())
}
