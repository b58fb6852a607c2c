//! Loader throughput on JPEGs like `decisionnce synth --size 256` writes, decoded and augmented to
//! 224 px: one thread, then every core. `cargo bench --bench loader`.

use decisionnce::bench::loader::loader;
use decisionnce::data::synthetic::write_epic;
use decisionnce::data::{Augment, Dataset, LoaderConfig, SynthConfig};
use rand::SeedableRng;
use std::sync::Arc;
use std::time::Instant;

fn main() -> decisionnce::Result<()> {
    let dir = std::env::temp_dir().join(format!("decisionnce-bench-loader-{}", std::process::id()));
    let cfg = SynthConfig { videos: 64, frames: 16, size: 256, seed: 0 };
    let summary = write_epic(&cfg, &dir, |_, _| {})?;
    let data = Arc::new(Dataset::open_epic(&dir, &summary.annotations)?);
    // The two halves on one thread: JPEG decode alone, then augmentation of decoded frames alone.
    let clips = &data.clips()[..16];
    let root = dir.as_path();
    let paths: Vec<_> = clips
        .iter()
        .flat_map(|c| (1..=16).map(move |f| decisionnce::data::frame_path(root, &c.video_id, f)))
        .collect();
    let t = Instant::now();
    let images: Vec<_> = paths.iter().map(|p| decisionnce::data::frames::decode_file(p).unwrap()).collect();
    let decode_s = t.elapsed().as_secs_f64();
    let aug = Augment::with_resolution(224);
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    let mut out = vec![0.0f32; aug.frame_len()];
    let t = Instant::now();
    for img in &images {
        let p = aug.draw(img.width(), img.height(), 1, &mut rng);
        aug.apply(&[img], &p, &mut out);
    }
    let augment_s = t.elapsed().as_secs_f64();
    println!(
        "{}",
        serde_json::json!({
            "kernel": "loader-parts", "shape": "256px jpeg -> 224px", "frames": images.len(),
            "decode_frames_per_s": images.len() as f64 / decode_s,
            "augment_frames_per_s": images.len() as f64 / augment_s,
        })
    );
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let mut counts = vec![1];
    if cores > 1 {
        counts.push(cores);
    }
    for threads in counts {
        let lc = LoaderConfig {
            batch_size: 32,
            frames: 2,
            augment: Augment::with_resolution(224),
            threads,
            prefetch: 2,
            ..LoaderConfig::default()
        };
        println!("{}", loader(data.clone(), lc, 2, 12)?.to_json());
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}
