//! The training loop: losses fall on the synthetic videos, resume continues the identical run,
//! and a training checkpoint loads as a CLIP model.

use crate::common::*;
use decisionnce::Tensor;
use decisionnce::clip::config::{ClipConfig, TextConfig, VisionConfig};
use decisionnce::clip::model::ClipModel;
use decisionnce::data::Dataset;
use decisionnce::data::sampling::SamplingMode;
use decisionnce::data::synthetic::SynthConfig;
use decisionnce::decisionnce::{LogitScale, Variant};
use decisionnce::nn::RandomWeights;
use decisionnce::train::checkpoint;
use decisionnce::train::lock::RunLock;
use decisionnce::train::run::{Resume, TrainConfig, train, train_observed};
use decisionnce::train::scaler::DynamicScale;
use decisionnce::train::start::Recipe;
use decisionnce::train::{AdamConfig, LossScale};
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
        recipe: Recipe::Scratch,
        variant: Variant::T,
        baseline: None,
        batch_size: 8,
        micro_batch: 4,
        steps,
        lr: 1e-3,
        text_lr: None,
        min_lr: 0.0,
        warmup: 2,
        adam: AdamConfig::default(),
        frames: 2,
        sampling: SamplingMode::Official,
        logit_scale: LogitScale::Fixed(100.0),
        augment: decisionnce::data::augment::Augment::with_resolution(32),
        out: out.to_path_buf(),
        save_every: 2,
        seed: 5,
        loader_threads: 2,
        truncate: false,
        reversed_negatives: false,
        mirror_pairs: decisionnce::eval::Mirrors::none(),
        hard_negatives: false,
        aux_clip: 0.0,
        synthetic_videos: None,
        negatives: decisionnce::dist::Negatives::Local,
        loss_scale: LossScale::None,
        precision: decisionnce::Dtype::F32,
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
    let base = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("decisionnce-train-test-{}", std::process::id()));
    let (whole, split) = (base.join("whole"), base.join("split"));
    let _ = std::fs::remove_dir_all(&base);
    let stop = AtomicBool::new(false);
    let model = || ClipModel::from_weights(&mut RandomWeights::new(&g, 3), &config()).unwrap();

    let (whole_lock, split_lock) = (RunLock::acquire(&whole).unwrap(), RunLock::acquire(&split).unwrap());
    let (_, s) =
        train(model(), Arc::clone(&data), &run_config(&whole, 4), &whole_lock, None, &stop, |_| {}).unwrap();
    assert_eq!(s.steps_done, 4);
    // A folder that holds a run is not started over, and the lock held must be the folder's.
    let refused = |lock: &RunLock| match train(
        model(),
        Arc::clone(&data),
        &run_config(&whole, 4),
        lock,
        None,
        &stop,
        |_| {},
    ) {
        Ok(_) => panic!("a second run was started in {}", whole.display()),
        Err(e) => e.to_string(),
    };
    let err = refused(&whole_lock);
    assert!(err.contains("already holds a run") && err.contains("--resume"), "{err}");
    let err = refused(&split_lock);
    assert!(err.contains("the run lock is on"), "{err}");
    train(model(), Arc::clone(&data), &run_config(&split, 2), &split_lock, None, &stop, |_| {}).unwrap();
    let latest = checkpoint::latest(&split).unwrap().unwrap();
    let resumed = ClipModel::load(&g, &latest).unwrap();
    let resume = Resume { checkpoint: Some(latest), allow_changes: false };
    let (_, s) =
        train(resumed, Arc::clone(&data), &run_config(&split, 4), &split_lock, Some(&resume), &stop, |_| {})
            .unwrap();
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
    drop((whole_lock, split_lock));
    std::fs::remove_dir_all(&base).unwrap();
}

/// Checkpoints hold the model's state dict, `num_batches_tracked` as I64 as in CLIP's own; those
/// of earlier versions, which stored the counters as F32, still load as CLIP and resume the run.
/// The loop records step s+1 while the device runs step s, except after the steps its hook
/// observes: there the hook sees the model exactly as step s left it, as a run that ends at s
/// does (not with step s+1's update, which the pipelining would otherwise have recorded).
#[test]
fn observed_steps_see_the_model_before_the_next_update() {
    use decisionnce::nn::Module;
    let g = gpu();
    let data =
        Arc::new(Dataset::synthetic(&SynthConfig { videos: 40, frames: 8, size: 32, seed: 1 }).unwrap());
    let base = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("decisionnce-observe-test-{}", std::process::id()));
    let (long, short) = (base.join("long"), base.join("short"));
    let _ = std::fs::remove_dir_all(&base);
    let stop = AtomicBool::new(false);
    let model = || ClipModel::from_weights(&mut RandomWeights::new(&g, 3), &config()).unwrap();
    let probe = |m: &ClipModel| m.parameters()[0].1.to_vec().unwrap();
    // Warm-up over every step, so that the learning rates do not depend on the run's length, and
    // no checkpoint before the end (a checkpoint also ends its step before the next).
    let cfg =
        |out: &std::path::Path, steps| TrainConfig { warmup: 4, save_every: 10, ..run_config(out, steps) };
    let mut seen = None;
    let lock = RunLock::acquire(&long).unwrap();
    let observe = |r: &decisionnce::train::run::StepReport, m: &mut ClipModel| {
        if r.step == 3 {
            seen = Some(probe(m));
        }
        Ok(())
    };
    train_observed(model(), Arc::clone(&data), &cfg(&long, 4), &lock, None, &stop, |s| s == 3, observe)
        .unwrap();
    let lock = RunLock::acquire(&short).unwrap();
    let (after3, _) = train(model(), Arc::clone(&data), &cfg(&short, 3), &lock, None, &stop, |_| {}).unwrap();
    assert_eq!(seen.expect("step 3 observed"), probe(&after3));
    let _ = std::fs::remove_dir_all(&base);
}

#[test]
fn checkpoints_with_f32_counters_still_load_and_resume() {
    use decisionnce::io::{DType, TensorFile};
    use decisionnce::nn::Module;
    let base = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("decisionnce-train-f32-counters-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let (new, old) = (base.join("new"), base.join("old"));
    let new_lock = RunLock::acquire(&new).unwrap();
    let g = gpu();
    let model = ClipModel::from_weights(&mut RandomWeights::new(&g, 3), &config()).unwrap();
    let videos = SynthConfig { videos: 40, frames: 8, size: 32, seed: 1 };
    let data = Arc::new(Dataset::synthetic(&videos).unwrap());
    let stop = AtomicBool::new(false);
    train(model, Arc::clone(&data), &run_config(&new, 2), &new_lock, None, &stop, |_| {}).unwrap();
    let written = checkpoint::latest(&new).unwrap().unwrap();
    let (mut tensors, mut state) = checkpoint::load(&written).unwrap();
    let mut counters = 0;
    for (name, t) in tensors.iter_mut().filter(|(n, _)| n.ends_with("num_batches_tracked")) {
        assert_eq!(t.dtype, DType::I64, "{name} is stored as I64");
        t.dtype = DType::F32;
        counters += 1;
    }
    assert!(counters > 0, "the model has BatchNorm counters");
    // The same checkpoint as earlier versions wrote it: the counters as F32, and no loss scale
    // recorded (they had none).
    assert_eq!(state.as_object_mut().unwrap().remove("loss_scale"), Some(serde_json::json!("none")));
    let old_lock = RunLock::acquire(&old).unwrap();
    let rewritten = checkpoint::save(&old, 2, &tensors, &state).unwrap();
    let file = TensorFile::open(&rewritten).unwrap();
    for (name, _) in tensors.iter().filter(|(n, _)| n.ends_with("num_batches_tracked")) {
        assert!(file.f32(name).is_ok(), "{name} is stored as F32");
    }
    let (a, b) = (ClipModel::load(&g, &written).unwrap(), ClipModel::load(&g, &rewritten).unwrap());
    assert_eq!(a.counters(), b.counters());
    assert!(a.counters().iter().all(|(_, c)| *c > 0), "{:?}", a.counters());
    for (dir, lock, from, m) in [(&new, &new_lock, written, a), (&old, &old_lock, rewritten, b)] {
        let resume = Resume { checkpoint: Some(from), allow_changes: false };
        train(m, Arc::clone(&data), &run_config(dir, 3), lock, Some(&resume), &stop, |_| {}).unwrap();
    }
    let (x, y) = (losses(&new), losses(&old));
    assert_eq!((x.len(), y.len()), (3, 1), "{x:?} {y:?}");
    assert!(
        (x[2] - y[0]).abs() <= 1e-4 * x[2].abs().max(1.0),
        "step 3: {} from the I64 file, {} from the F32 one",
        x[2],
        y[0]
    );
    drop((new_lock, old_lock));
    std::fs::remove_dir_all(&base).unwrap();
}

/// The video evaluation's numbers recomputed clip by clip through `zero_shot_rewards`.
#[test]
fn video_evaluation_matches_per_clip_rewards() {
    use decisionnce::data::augment::{CropBox, resize_crop_normalize};
    use decisionnce::data::synthetic::mirror_of;
    use decisionnce::decisionnce::zero_shot_rewards;
    use decisionnce::eval::{EvalConfig, Mirrors, correlation_with_time, evaluate};
    let g = gpu();
    let data = Dataset::synthetic(&SynthConfig { videos: 6, frames: 5, size: 32, seed: 4 }).unwrap();
    let model = ClipModel::init(&g, &config(), 2).unwrap();
    let texts: Vec<&str> = data.instructions().iter().map(|i| i.text.as_str()).collect();
    let cfg = EvalConfig { frames_per_clip: 5, batch_size: 7, ..EvalConfig::default() };
    let report =
        evaluate(&model, &data, &cfg, &Mirrors::synthetic(&texts).unwrap(), |_, _| {}).unwrap().report();
    assert_eq!((report.clips, report.mirror_clips), (6, 6));

    let tok = decisionnce::clip::tokenizer::Tokenizer::new().unwrap();
    let _ng = decisionnce::no_grad();
    let (mut corr, mut wins) = (0.0, 0);
    let mut pairs = std::collections::BTreeMap::new();
    for (ci, clip) in data.clips().iter().enumerate() {
        let mut px = vec![0f32; 5 * 3 * 32 * 32];
        for k in 0..5 {
            let (_, img) = data.read_frame(ci, clip.start_frame + k as u32).unwrap();
            let crop = CropBox::full(img.width(), img.height());
            resize_crop_normalize(&img, crop, 1.0, 32, &mut px[k * 3072..(k + 1) * 3072]);
        }
        let frames = model.encode_image(&Tensor::from_slice(&g, &px, &[5, 3, 32, 32]).unwrap()).unwrap();
        let own_text = &data.instructions()[clip.instruction].text;
        let text = |s: &str| model.encode_text(&tok.encode(s, false).unwrap()).unwrap();
        let own = zero_shot_rewards(&frames, &text(own_text)).unwrap();
        let twin = mirror_of(own_text).unwrap();
        let mirror = zero_shot_rewards(&frames, &text(&twin)).unwrap();
        let unit = |s: &str| {
            let v = text(s).to_vec().unwrap();
            let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
            v.into_iter().map(|x| x / n).collect::<Vec<f32>>()
        };
        let cos: f32 = unit(own_text).iter().zip(unit(&twin)).map(|(a, b)| a * b).sum();
        let key = if own_text.as_str() < twin.as_str() {
            (own_text.clone(), twin)
        } else {
            (twin, own_text.clone())
        };
        pairs.insert(key, cos as f64);
        corr += correlation_with_time(&own.similarity) / 6.0;
        wins += usize::from(own.total() > mirror.total());
    }
    assert!((report.pearson - corr).abs() < 1e-4, "{} vs {corr}", report.pearson);
    assert_eq!(report.mirror_accuracy, Some(wins as f64 / 6.0));
    let twins = pairs.values().sum::<f64>() / pairs.len() as f64;
    let got = report.mirror_text_cosine.unwrap();
    assert!((got - twins).abs() < 1e-4, "cos(psi(l), psi(twin)) {got} vs {twins} over {} pairs", pairs.len());
}

/// Steady-state training steps allocate nothing: after the first steps every buffer comes from
/// the pool (the tensors' and the staging buffers of the batch's upload and the loss's readback),
/// with the step pipelined as `train` and `bench train` run it (the next step recorded
/// before the last one's loss is read), on the direct path (one micro-batch) and through the
/// gradient cache (two).
#[test]
fn steady_state_steps_create_no_buffers() {
    use decisionnce::clip::tokenizer::Tokenizer;
    use decisionnce::data::augment::CropBox;
    use decisionnce::data::loader::Batch;
    use decisionnce::decisionnce::Objective;
    use decisionnce::train::Adam;
    use decisionnce::train::run::{train_step, trainable_parameters};
    // A device of its own: the other tests' buffers must not come and go in its pool.
    let g = decisionnce::Gpu::from_env().unwrap();
    let mut model = ClipModel::from_weights(&mut RandomWeights::new(&g, 3), &config()).unwrap();
    model.set_train(true);
    let tokenizer = Tokenizer::new().unwrap();
    let objective = Objective::new(Variant::T).with_frames(2);
    let mut opt = Adam::new(trainable_parameters(&model), AdamConfig::default()).unwrap();
    let (b, f, r) = (4, 2, 32);
    let batch = Batch {
        epoch: 0,
        index: 0,
        pixels: random(5, b * f * 3 * r * r, -1.5, 1.5),
        shape: [b, f, 3, r, r],
        instructions: (0..b).collect(),
        texts: ["open the drawer", "close the drawer", "push the cube left", "lift the cube"]
            .map(String::from)
            .to_vec(),
        clips: (0..b).collect(),
        frames: vec![vec![0, 1]; b],
        crops: vec![CropBox::full(r as u32, r as u32); b],
    };
    for micro in [4, 2] {
        let mut in_flight = None;
        let mut created = Vec::new();
        for _ in 0..6 {
            let loss = train_step(&model, &tokenizer, objective, &mut opt, &batch, micro, 1e-4).unwrap();
            if let Some(previous) = in_flight.replace(loss.read_later().unwrap()) {
                let value: f32 = previous.item().unwrap();
                assert!(value.is_finite());
            }
            let stats = g.pool_stats();
            created.push((stats.created, stats.staging_created));
        }
        in_flight.unwrap().item().unwrap();
        assert_eq!(
            created[3], created[5],
            "micro-batch {micro}: (buffers, staging buffers) created by steps 4-6: {created:?}"
        );
    }
}

/// The metrics lines of a run, whole.
fn metric_lines(out: &std::path::Path) -> Vec<serde_json::Value> {
    decisionnce::train::run::read_step_lines(&out.join("metrics.jsonl")).unwrap()
}

/// Every tensor of the newest checkpoint in `out` (model and Adam moments), and its state.
fn newest(out: &std::path::Path) -> (Vec<(String, Vec<f32>)>, serde_json::Value) {
    let (tensors, state) = checkpoint::load(&checkpoint::latest(out).unwrap().unwrap()).unwrap();
    (tensors.into_iter().map(|(n, t)| (n, t.data)).collect(), state)
}

/// With dynamic loss scaling and no overflow the run is the unscaled run: the same losses and,
/// after three steps, the same weights and Adam moments within float32 rounding (the unscale by a
/// power of two is exact; measured bit for bit on lavapipe), through the gradient cache and on the
/// direct path. Each metrics line then carries the scale and the skipped steps.
#[test]
fn loss_scaled_training_matches_the_unscaled_run() {
    let g = gpu();
    let data =
        Arc::new(Dataset::synthetic(&SynthConfig { videos: 40, frames: 8, size: 32, seed: 1 }).unwrap());
    let base = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("decisionnce-train-lossscale-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let stop = AtomicBool::new(false);
    let model = || ClipModel::from_weights(&mut RandomWeights::new(&g, 3), &config()).unwrap();
    for micro_batch in [4, 8] {
        let mut runs = Vec::new();
        for scale in [LossScale::None, LossScale::dynamic()] {
            let out = base.join(format!("{micro_batch}-{scale}"));
            let lock = RunLock::acquire(&out).unwrap();
            let cfg = TrainConfig { micro_batch, loss_scale: scale, ..run_config(&out, 3) };
            let (_, summary) = train(model(), Arc::clone(&data), &cfg, &lock, None, &stop, |_| {}).unwrap();
            let scaler = summary.loss_scaler.map(|s| (s.scale, s.skipped_steps));
            assert_eq!(scaler, scale.is_on().then_some((65536.0, 0)), "{scale}");
            runs.push((losses(&out), newest(&out).0, metric_lines(&out)));
        }
        let ((plain_losses, plain, plain_lines), (scaled_losses, scaled, scaled_lines)) =
            (&runs[0], &runs[1]);
        assert_eq!(plain_losses, scaled_losses, "micro-batch {micro_batch}");
        assert_eq!(plain.len(), scaled.len());
        for ((name, a), (_, b)) in plain.iter().zip(scaled) {
            assert_close(&format!("micro-batch {micro_batch}: {name}"), b, a, 1e-9, 1e-6);
        }
        assert!(
            plain_lines.iter().all(|l| l.get("loss_scale").is_none() && l.get("skipped_steps").is_none())
        );
        for l in scaled_lines {
            assert_eq!(
                (l["loss_scale"].as_f64(), l["skipped_steps"].as_u64()),
                (Some(65536.0), Some(0)),
                "{l}"
            );
        }
    }
    let _ = std::fs::remove_dir_all(&base);
}

/// A first scale too high for the gradients overflows them: such a step is skipped and the scale
/// halves, and it grows after every `interval` good steps, as the metrics show step by step (2^121
/// on this model: skips at steps 1, 4 and 6 and a growth at 3, measured on lavapipe). A run
/// stopped after step 2 (one good step counted towards the growth) and resumed from its
/// checkpoint continues with the scaler's scale and counters, and ends with the uninterrupted
/// run's weights and metrics.
#[test]
fn an_overflowing_loss_scale_backs_off_and_resumes_with_its_counters() {
    use decisionnce::train::scaler::DynamicScale;
    let g = gpu();
    let data =
        Arc::new(Dataset::synthetic(&SynthConfig { videos: 40, frames: 8, size: 32, seed: 1 }).unwrap());
    let base = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("decisionnce-train-backoff-{}", std::process::id()));
    let (whole, split) = (base.join("whole"), base.join("split"));
    let _ = std::fs::remove_dir_all(&base);
    let stop = AtomicBool::new(false);
    let model = || ClipModel::from_weights(&mut RandomWeights::new(&g, 3), &config()).unwrap();
    let rule = DynamicScale { init: 2f32.powi(121), interval: 2, ..DynamicScale::default() };
    let cfg = |out: &std::path::Path, steps| TrainConfig {
        loss_scale: LossScale::Dynamic(rule),
        save_every: 2,
        ..run_config(out, steps)
    };
    let lock = RunLock::acquire(&whole).unwrap();
    let (_, summary) =
        train(model(), Arc::clone(&data), &cfg(&whole, 6), &lock, None, &stop, |_| {}).unwrap();
    let lines = metric_lines(&whole);
    // The rule, replayed from the metrics: a step that skipped halves the scale, two good ones
    // in a row double it.
    let (mut scale, mut good, mut skipped) = (rule.init, 0, 0);
    let mut grown = 0;
    for l in &lines {
        let now = l["skipped_steps"].as_u64().unwrap();
        assert!(now == skipped || now == skipped + 1, "{l}");
        if now > skipped {
            scale *= 0.5;
            good = 0;
        } else {
            good += 1;
            if good == 2 {
                scale *= 2.0;
                good = 0;
                grown += 1;
            }
        }
        skipped = now;
        assert_eq!(l["loss_scale"].as_f64(), Some(scale as f64), "{l}");
        assert!(l["loss"].as_f64().unwrap().is_finite());
    }
    assert!(skipped >= 1 && grown >= 1, "skips and growth within six steps: {lines:?}");
    let end = summary.loss_scaler.unwrap();
    assert_eq!((end.scale, u64::from(end.skipped_steps)), (scale, skipped));
    let (_, state) = newest(&whole);
    assert_eq!(state["loss_scaler"]["skipped_steps"].as_u64(), Some(skipped), "{state}");

    let lock = RunLock::acquire(&split).unwrap();
    train(model(), Arc::clone(&data), &cfg(&split, 2), &lock, None, &stop, |_| {}).unwrap();
    let resumed = ClipModel::load(&g, checkpoint::latest(&split).unwrap().unwrap()).unwrap();
    let resume = Resume { checkpoint: checkpoint::latest(&split).unwrap(), allow_changes: false };
    train(resumed, Arc::clone(&data), &cfg(&split, 6), &lock, Some(&resume), &stop, |_| {}).unwrap();
    let key = |l: &serde_json::Value| {
        (l["step"].clone(), l["loss"].clone(), l["loss_scale"].clone(), l["skipped_steps"].clone())
    };
    let (a, b): (Vec<_>, Vec<_>) =
        (lines.iter().map(key).collect(), metric_lines(&split).iter().map(key).collect());
    assert_eq!(a, b, "metrics of the uninterrupted and the resumed run");
    let ((x, xs), (y, ys)) = (newest(&whole), newest(&split));
    assert_eq!(xs["loss_scaler"], ys["loss_scaler"]);
    for ((name, a), (_, b)) in x.iter().zip(&y) {
        assert_close(name, b, a, 1e-9, 1e-6);
    }
    let _ = std::fs::remove_dir_all(&base);
}

/// Mixed precision (f16 activations, f32 master weights, dynamic loss scaling) follows the f32
/// run on the synthetic videos: after 50 steps from the same weights and batches both runs have
/// learned (the median loss of the last ten steps under 0.8x the first step's) and f16's is
/// within 8% of f32's (the per-step losses part after two steps, as Adam's first, sign-like
/// updates amplify the rounding, and meet again on the same plateau). The median, because one
/// batch of 16 can spike either run's loss by 40% on the plateau. 8%, because the plateau itself
/// moves with any summation order, f32 against f32 as much as f16 against f32: measured with
/// three orders of the same code (the default kernels, `DECISIONNCE_FUSION=off`,
/// `DECISIONNCE_ATTENTION=subgroup`) the f32 run's median was 3.027 / 2.907 / 2.872 (5.4% apart)
/// and f16's 2.913 / 3.062 / 2.983, 3.8-5.4% from f32's, in either direction; a broken f16 step
/// (skipped or overflowing updates) stays near the first loss, 4.8. Its checkpoints hold f32
/// tensors only and record the precision, so a resume keeps it.
#[test]
fn f16_training_tracks_f32_and_checkpoints_stay_f32() {
    use decisionnce::{Dtype, io::DType};
    let g = gpu();
    if !g.supports_f16() {
        eprintln!("skipped: the adapter has no SHADER_F16");
        return;
    }
    let data =
        Arc::new(Dataset::synthetic(&SynthConfig { videos: 40, frames: 8, size: 32, seed: 1 }).unwrap());
    let base = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("decisionnce-f16-train-test-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let stop = AtomicBool::new(false);
    let steps = 50;
    let mut tails = Vec::new();
    // Dynamic scaling from 2^10 rather than GradScaler's 2^16: the first steps from 2^16 overflow
    // and are skipped while the scale comes down, which would leave the f16 run steps behind.
    let dynamic = LossScale::Dynamic(DynamicScale { init: 1024.0, ..Default::default() });
    for (precision, scale) in [(Dtype::F32, LossScale::None), (Dtype::F16, dynamic)] {
        let out = base.join(precision.name());
        let lock = RunLock::acquire(&out).unwrap();
        // CLIP's learned temperature (from 1 / 0.07) keeps these short runs calm: at a fixed
        // scale of 100 the tiny model's losses swing between 5 and 27, and f32 against f32 in
        // another summation order already parts by 8%.
        let cfg = TrainConfig {
            precision,
            loss_scale: scale,
            save_every: steps,
            logit_scale: LogitScale::Learned,
            batch_size: 16,
            micro_batch: 16,
            ..run_config(&out, steps)
        };
        let model = ClipModel::from_weights(&mut RandomWeights::new(&g, 3), &config()).unwrap();
        let (_, s) = train(model, Arc::clone(&data), &cfg, &lock, None, &stop, |_| {}).unwrap();
        assert_eq!(s.steps_done, steps);
        let l = losses(&out);
        assert!(l.iter().all(|x| x.is_finite()), "{precision}: {l:?}");
        let mut tail = l[l.len() - 10..].to_vec();
        tail.sort_by(f32::total_cmp);
        tails.push(((tail[4] + tail[5]) / 2.0, l));
        let latest = checkpoint::latest(&out).unwrap().unwrap();
        let (tensors, state) = checkpoint::load(&latest).unwrap();
        assert_eq!(state["precision"], precision.name(), "{state}");
        for (name, t) in &tensors {
            assert!(matches!(t.dtype, DType::F32 | DType::I64), "{name} stored as {:?}", t.dtype);
        }
        drop(lock);
    }
    let ((f32_tail, f32_losses), (f16_tail, f16_losses)) = (&tails[0], &tails[1]);
    for (tail, l) in [(f32_tail, f32_losses), (f16_tail, f16_losses)] {
        assert!(*tail < 0.8 * l[0], "a run that did not learn: median of the last ten {tail}, {l:?}");
    }
    assert!(
        (f16_tail - f32_tail).abs() <= 0.08 * f32_tail,
        "median loss of the last ten steps: f16 {f16_tail}, f32 {f32_tail}\nf16 {f16_losses:?}\nf32 {f32_losses:?}"
    );
    std::fs::remove_dir_all(&base).unwrap();
}

/// `--micro-batch auto`: the stem activations' budget decides on the software adapter (RN50's
/// 16 two-frame segments at 224 px; the tiny model's whole synthetic batch at 64 px, so its run
/// embeds each batch once), never past the batch, 256 or one storage binding.
#[test]
fn auto_micro_batch_follows_the_stem_activations() {
    use decisionnce::train::start::auto_micro_batch;
    let gpu = gpu();
    let rn50 = ClipConfig::rn50().vision;
    let tiny = ClipConfig::tiny().vision;
    if gpu.is_software() {
        assert_eq!(auto_micro_batch(&gpu, &rn50, 2, 1024), 16);
        assert_eq!(auto_micro_batch(&gpu, &rn50, 4, 1024), 8, "twice the frames, half the segments");
        assert_eq!(auto_micro_batch(&gpu, &tiny, 2, 4096), 256);
    }
    assert_eq!(auto_micro_batch(&gpu, &tiny, 2, 32), 32, "the synthetic run's batch in one forward");
    assert_eq!(auto_micro_batch(&gpu, &tiny, 2, 5), 5);
    let huge = ClipConfig::tiny().with_resolution(2048).unwrap().vision;
    assert_eq!(auto_micro_batch(&gpu, &huge, 64, 32), 1, "at least one segment");
}
