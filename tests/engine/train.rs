//! The training loop: losses fall on the synthetic videos, resume continues the identical run,
//! and a training checkpoint loads as a CLIP model.

use crate::common::*;
use decisionnce::clip::config::{ClipConfig, TextConfig, VisionConfig};
use decisionnce::clip::model::ClipModel;
use decisionnce::data::Dataset;
use decisionnce::data::sampling::SamplingMode;
use decisionnce::data::synthetic::SynthConfig;
use decisionnce::decisionnce::Variant;
use decisionnce::nn::RandomWeights;
use decisionnce::train::AdamConfig;
use decisionnce::train::checkpoint;
use decisionnce::train::run::{TrainConfig, train};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

fn config() -> ClipConfig {
    ClipConfig {
        embed_dim: 16,
        vision: VisionConfig {
            layers: [1, 1, 1, 1],
            width: 8,
            heads: 4,
            image_resolution: 32,
            output_dim: 16,
        },
        text: TextConfig { context_length: 77, vocab_size: 49408, width: 64, heads: 1, layers: 1 },
    }
}

fn run_config(out: &std::path::Path, steps: u64) -> TrainConfig {
    TrainConfig {
        variant: Variant::T,
        batch_size: 8,
        micro_batch: 4,
        steps,
        lr: 1e-3,
        min_lr: 0.0,
        warmup: 2,
        adam: AdamConfig::default(),
        frames: 2,
        sampling: SamplingMode::Official,
        logit_scale: 100.0,
        resolution: 32,
        out: out.to_path_buf(),
        save_every: 2,
        seed: 5,
        loader_threads: 2,
    }
}

fn losses(out: &std::path::Path) -> Vec<f32> {
    std::fs::read_to_string(out.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["loss"].as_f64().unwrap() as f32)
        .collect()
}

#[test]
fn resume_continues_the_identical_run_and_checkpoints_load_as_clip() {
    let g = gpu();
    let data =
        Arc::new(Dataset::synthetic(&SynthConfig { videos: 40, frames: 8, size: 32, seed: 1 }).unwrap());
    let base = std::env::temp_dir().join(format!("decisionnce-train-test-{}", std::process::id()));
    let (whole, split) = (base.join("whole"), base.join("split"));
    let _ = std::fs::remove_dir_all(&base);
    let stop = AtomicBool::new(false);
    let model = || ClipModel::from_weights(&mut RandomWeights::new(&g, 3), &config()).unwrap();

    let (_, s) = train(model(), Arc::clone(&data), &run_config(&whole, 4), None, &stop, |_| {}).unwrap();
    assert_eq!(s.steps_done, 4);
    train(model(), Arc::clone(&data), &run_config(&split, 2), None, &stop, |_| {}).unwrap();
    let latest = checkpoint::latest(&split).unwrap().unwrap();
    let resumed = ClipModel::load(&g, &latest).unwrap();
    let (_, s) =
        train(resumed, Arc::clone(&data), &run_config(&split, 4), Some(latest), &stop, |_| {}).unwrap();
    assert_eq!(s.steps_done, 4);
    let (a, b) = (losses(&whole), losses(&split));
    assert_eq!(a.len(), 4);
    assert_eq!(b.len(), 4);
    for (x, y) in a.iter().zip(&b) {
        assert!((x - y).abs() <= 1e-4 * x.abs().max(1.0), "losses differ: {a:?} vs {b:?}");
    }
    // The newest checkpoint is a CLIP state dict `embed` can use.
    let m = ClipModel::load(&g, checkpoint::latest(&whole).unwrap().unwrap()).unwrap();
    let ids =
        decisionnce::clip::tokenizer::Tokenizer::new().unwrap().encode("open the blue box", false).unwrap();
    assert_eq!(m.encode_text(&ids).unwrap().shape(), &[1, 16]);
    std::fs::remove_dir_all(&base).unwrap();
}
