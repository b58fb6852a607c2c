//! Ten whole training steps against PyTorch (tests/fixtures/train_steps.safetensors, written by
//! scripts/make_train_step_fixtures.py with open_clip): the tiny CLIP of tests/fixtures/clip_model/
//! trained with DecisionNCE-T on a fixed batch of 4 two-frame segments in micro-batches of 2
//! (BatchNorm in train mode, statistics per micro-batch), Adam with the official weight-decay rule,
//! exactly as `decisionnce train` steps. Every loss and the final weights and running statistics
//! must match PyTorch's float64 run.
//!
//! Tolerance: |got - want| <= atol + rtol |want| with rtol = 1e-3 and atol = 10x PyTorch's own
//! float32 error on that output over the ten steps (max |f32 - f64|, recorded by the script),
//! widened where ReLU's kink and Adam's sign-like first steps make float32 rounding visible (see
//! the constants).

use crate::common::{assert_close, gpu};
use decisionnce::clip::{ClipModel, StateDict};
use decisionnce::data::loader::Batch;
use decisionnce::decisionnce::{Objective, Variant};
use decisionnce::io::TensorFile;
use decisionnce::nn::Module;
use decisionnce::train::run::{loss_and_grads_for_ids, trainable_parameters};
use decisionnce::train::{Adam, AdamConfig};
use std::collections::HashMap;

const FIXTURE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/train_steps.safetensors");
const MODEL: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/clip_model/tiny.safetensors");
const RTOL: f32 = 1e-3;
/// Losses: one pre-ReLU activation of the first step (in layer4.0's bn2, 1e-7 from zero in
/// float64) lands on the other side of the kink in the engine's float32 than in PyTorch's, so a
/// gradient element of 1/4 flows in one and not the other; the trajectories then part by up to
/// 3.4e-3 relative (measured on lavapipe), where PyTorch's own float32 stays within 2e-5.
const LOSS_RTOL: f32 = 5e-3;
/// Final weights: Adam moves an element by about lr per step whatever its gradient's size, so an
/// element whose gradient is near zero follows rounding in its sign. Allowed: this many lr
/// (measured worst: 5.3 lr, in layer4.0.bn3.bias) on top of the f32-derived tolerance.
const ADAM_STEPS_ATOL: f32 = 8.0;
/// And each tensor's whole update (final - initial) within this fraction of PyTorch's in norm
/// (measured worst: 0.11, token_embedding.weight).
const UPDATE_RTOL: f32 = 0.2;

fn norm(v: impl Iterator<Item = f32>) -> f32 {
    v.map(|x| x * x).sum::<f32>().sqrt()
}

fn meta<T: std::str::FromStr>(file: &TensorFile, key: &str) -> T {
    file.metadata(key).and_then(|v| v.parse().ok()).unwrap_or_else(|| panic!("metadata '{key}'"))
}

#[test]
fn ten_steps_match_pytorch() {
    let file = TensorFile::open(FIXTURE).unwrap();
    let errors: HashMap<String, f64> = serde_json::from_str(&file.metadata("f32_error").unwrap()).unwrap();
    let atol = |name: &str| 10.0 * errors[name] as f32;
    let (pixels, shape) = file.f32("pixels").unwrap();
    let [b, f, c, h, w] = shape[..] else { panic!("pixels shape {shape:?}") };
    let ids: Vec<u32> = file.f32("ids").unwrap().0.iter().map(|&v| v as u32).collect();
    let context = ids.len() / b;
    let batch = Batch {
        epoch: 0,
        index: 0,
        pixels,
        shape: [b, f, c, h, w],
        instructions: (0..b).collect(),
        texts: vec![String::new(); b],
        clips: (0..b).collect(),
        frames: vec![vec![1, 2]; b],
        crops: vec![Default::default(); b],
    };
    let lr: f32 = meta(&file, "lr");
    let config = AdamConfig {
        weight_decay: meta(&file, "weight_decay"),
        eps: meta(&file, "eps"),
        ..AdamConfig::default()
    };
    let objective = Objective::new(Variant::T).with_frames(f).with_logit_scale(meta(&file, "logit_scale"));
    let steps: usize = meta(&file, "steps");
    let micro_batch: usize = meta(&file, "micro_batch");

    let mut model = ClipModel::load(&gpu(), MODEL).unwrap();
    model.set_train(true);
    let mut opt = Adam::new(trainable_parameters(&model), config).unwrap();
    let mut losses = Vec::with_capacity(steps);
    for _ in 0..steps {
        let loss = loss_and_grads_for_ids(&model, objective, &batch, &ids, context, micro_batch).unwrap();
        opt.step(lr).unwrap();
        opt.zero_grad();
        losses.push(loss.item().unwrap());
    }
    let (want, _) = file.f32("loss").unwrap();
    assert_close("loss per step", &losses, &want, atol("loss"), LOSS_RTOL);

    let initial = StateDict::load(MODEL).unwrap();
    let state: HashMap<String, decisionnce::Tensor> =
        model.parameters().into_iter().chain(model.buffers()).collect();
    let finals: Vec<String> =
        file.names().into_iter().filter_map(|n| n.strip_prefix("final.").map(str::to_owned)).collect();
    assert!(finals.len() >= 10, "the fixture holds final weights: {finals:?}");
    for name in finals {
        let key = format!("final.{name}");
        let (want, shape) = file.f32(&key).unwrap();
        let got = &state[&name];
        assert_eq!(got.shape(), shape.as_slice(), "{name}: shape");
        let got = got.to_vec().unwrap();
        assert_close(&key, &got, &want, atol(&key) + ADAM_STEPS_ATOL * lr, RTOL);
        // The update as a whole: final - initial against PyTorch's, in norm.
        let init = &initial.get(&name).unwrap().data;
        let moved = norm(want.iter().zip(init).map(|(w, i)| w - i));
        let off = norm(got.iter().zip(&want).map(|(g, w)| g - w));
        assert!(
            off <= UPDATE_RTOL * moved + 1e-7,
            "{name}: update off by {off:.3e}, PyTorch moved it {moved:.3e}"
        );
    }
}
