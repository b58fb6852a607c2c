//! Whole training steps, one JSON line each: `cargo bench --bench train`. The tiny model (the
//! synthetic run's) at batch 64 and RN50 at batch 8, two frames per segment, DecisionNCE-T, with
//! the share of each step spent recording dispatches versus waiting on the device. On the
//! software adapter RN50 runs one warm-up and one timed step (each takes minutes there); set
//! DECISIONNCE_BENCH_SKIP_RN50=1 to leave it out.

use decisionnce::Gpu;
use decisionnce::bench::train::{TrainBenchConfig, train_steps};
use decisionnce::decisionnce::Variant;

fn main() -> decisionnce::Result<()> {
    let gpu = Gpu::from_env()?;
    let software = gpu.is_software();
    let mut runs = vec![("tiny", 64, if software { 3 } else { 10 })];
    if std::env::var_os("DECISIONNCE_BENCH_SKIP_RN50").is_none() {
        runs.push(("rn50", 8, if software { 1 } else { 10 }));
    }
    for (model, batch, steps) in runs {
        let cfg = TrainBenchConfig {
            model: model.into(),
            batch,
            micro_batch: batch,
            frames: 2,
            variant: Variant::T,
            baseline: None,
            warmup: 1,
            steps,
            loss_scale: Default::default(),
            precision: Default::default(),
        };
        println!("{}", train_steps(&gpu, &cfg)?.to_json());
    }
    Ok(())
}
