//! Adam/AdamW on the device against PyTorch (tests/fixtures/adam.safetensors, made by
//! scripts/make_optim_fixtures.py).

use crate::common::*;
use decisionnce::Tensor;
use decisionnce::io::safetensors::TensorFile;
use decisionnce::train::{Adam, AdamConfig};

const NAMES: [&str; 4] = ["layer.weight", "layer.bias", "norm.weight", "proj"];

fn tensor(st: &TensorFile, name: &str) -> (Vec<f32>, Vec<usize>) {
    st.f32(name).unwrap()
}

fn check(kind: &str, config: AdamConfig) {
    let st =
        TensorFile::open(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/adam.safetensors")).unwrap();
    let g = gpu();
    let params: Vec<(String, Tensor)> = NAMES
        .iter()
        .map(|n| {
            let (d, s) = tensor(&st, &format!("init/{n}"));
            (n.to_string(), Tensor::parameter(&g, &d, &s).unwrap())
        })
        .collect();
    let mut opt = Adam::new(params.clone(), config).unwrap();
    for step in 0..10 {
        for (n, p) in &params {
            let (d, s) = tensor(&st, &format!("grad{step}/{n}"));
            p.set_grad(Some(upload(&d, &s))).unwrap();
        }
        opt.step(1e-2).unwrap();
        if step == 0 || step == 9 {
            for (n, p) in &params {
                let (want, _) = tensor(&st, &format!("{kind}/step{}/{n}", step + 1));
                assert_close(
                    &format!("{kind} step {} {n}", step + 1),
                    &p.to_vec().unwrap(),
                    &want,
                    2e-6,
                    2e-6,
                );
            }
        }
    }
    assert_eq!(opt.step, 10);
}

#[test]
fn adam_with_official_weight_decay_matches_pytorch() {
    check("adam", AdamConfig::default());
}

#[test]
fn adamw_matches_pytorch() {
    check("adamw", AdamConfig { decoupled: true, ..AdamConfig::default() });
}

#[test]
fn global_norm_clipping_matches_pytorch() {
    check("adam_clip", AdamConfig { max_grad_norm: Some(0.5), ..AdamConfig::default() });
}

#[test]
fn decay_rule_skips_biases_and_vectors() {
    use decisionnce::train::optim::decays;
    assert!(decays("visual.conv1.weight", &[64, 3, 3, 3]));
    assert!(decays("positional_embedding", &[77, 512]));
    assert!(!decays("visual.bn1.weight", &[64]));
    assert!(!decays("proj.bias", &[2, 3]));
    assert!(!decays("logit_scale", &[]));
}

/// One step's gradients: (values, shape) per parameter.
type StepGrads = Vec<(Vec<f32>, Vec<usize>)>;

/// The fixture's parameters as fresh leaves, and its ten steps of gradients.
fn fixture_params() -> (Vec<(String, Tensor)>, Vec<StepGrads>) {
    let st =
        TensorFile::open(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/adam.safetensors")).unwrap();
    let g = gpu();
    let params = NAMES
        .iter()
        .map(|n| {
            let (d, s) = tensor(&st, &format!("init/{n}"));
            (n.to_string(), Tensor::parameter(&g, &d, &s).unwrap())
        })
        .collect();
    let grads =
        (0..10).map(|step| NAMES.iter().map(|n| tensor(&st, &format!("grad{step}/{n}"))).collect()).collect();
    (params, grads)
}

/// Every parameter and both moments of every parameter, as the host reads them.
fn snapshot(opt: &Adam) -> Vec<Vec<f32>> {
    opt.params
        .iter()
        .flat_map(|s| [&s.param, &s.exp_avg, &s.exp_avg_sq])
        .map(|t| t.to_vec().unwrap())
        .collect()
}

/// Gives each parameter its gradient times `scale` (exact for a power of two), one element of
/// the first spoiled to `spoil` when given, as a backward seeded with the scale would.
fn set_grads(params: &[(String, Tensor)], grads: &[(Vec<f32>, Vec<usize>)], scale: f32, spoil: Option<f32>) {
    for (i, ((_, p), (d, s))) in params.iter().zip(grads).enumerate() {
        let mut d: Vec<f32> = d.iter().map(|x| x * scale).collect();
        if i == 0
            && let Some(bad) = spoil
        {
            let middle = d.len() / 2;
            d[middle] = bad;
        }
        p.set_grad(Some(upload(&d, s))).unwrap();
    }
}

/// Loss scaling in the optimizer: with no overflow, the scaled gradients give bit for bit the
/// unscaled updates (the unscale by a power of two is exact, clipping sees the unscaled norm); an
/// inf or NaN gradient skips exactly that update (weights and moments as they were, the bias
/// correction's step count not advanced, so the next update is the one an unscaled run without
/// the bad step takes) and halves the scale; `interval` good steps in a row double it.
#[test]
fn loss_scaling_skips_a_non_finite_step_exactly_and_moves_the_scale() {
    use decisionnce::train::scaler::{DynamicScale, LossScale};
    let rule = DynamicScale { init: 1024.0, interval: 3, ..DynamicScale::default() };
    for config in [
        AdamConfig::default(),
        AdamConfig { max_grad_norm: Some(0.5), ..AdamConfig::default() },
        AdamConfig { decoupled: true, ..AdamConfig::default() },
    ] {
        let (plain_params, grads) = fixture_params();
        let (scaled_params, _) = fixture_params();
        let mut plain = Adam::new(plain_params.clone(), config).unwrap();
        let mut scaled = Adam::new(scaled_params.clone(), config).unwrap();
        scaled.set_loss_scale(LossScale::Dynamic(rule)).unwrap();
        let state = |opt: &Adam| opt.loss_scaler().unwrap().state().unwrap();
        assert_eq!(state(&scaled).scale, 1024.0);
        // (fixture step, spoiled value): steps 0 and 1, then an infinite gradient, then 2, 3, 4
        // (the third good one in a row after the skip grows the scale), then a NaN.
        let plan = [
            (0, None),
            (1, None),
            (2, Some(f32::INFINITY)),
            (2, None),
            (3, None),
            (4, None),
            (5, Some(f32::NAN)),
        ];
        let mut expect_scale = 1024.0f32;
        let (mut good, mut skipped) = (0u32, 0u32);
        for (k, &(step, spoil)) in plan.iter().enumerate() {
            let before = snapshot(&scaled);
            set_grads(&scaled_params, &grads[step], expect_scale, spoil);
            scaled.step(1e-2).unwrap();
            if spoil.is_some() {
                assert_eq!(
                    snapshot(&scaled),
                    before,
                    "{config:?} plan {k}: the skipped update changed something"
                );
                expect_scale *= 0.5;
                good = 0;
                skipped += 1;
            } else {
                set_grads(&plain_params, &grads[step], 1.0, None);
                plain.step(1e-2).unwrap();
                assert_eq!(
                    snapshot(&scaled),
                    snapshot(&plain),
                    "{config:?} plan {k}: scaled and unscaled differ"
                );
                good += 1;
                if good == rule.interval {
                    expect_scale *= 2.0;
                    good = 0;
                }
            }
            let s = state(&scaled);
            assert_eq!(
                (s.scale, s.good_steps, s.skipped_steps),
                (expect_scale, good, skipped),
                "{config:?} after plan step {k}"
            );
        }
        assert_eq!(expect_scale, 512.0, "halved, grown back, halved");
    }
}

/// A fixed scale stays as it is, and a step whose gradient is not finite is still skipped.
#[test]
fn a_fixed_loss_scale_never_moves_but_still_skips() {
    use decisionnce::train::scaler::LossScale;
    let (params, grads) = fixture_params();
    let mut opt = Adam::new(params.clone(), AdamConfig::default()).unwrap();
    opt.set_loss_scale(LossScale::Fixed(8.0)).unwrap();
    for (step, spoil) in [(0, None), (1, Some(f32::NEG_INFINITY)), (1, None)] {
        let before = snapshot(&opt);
        set_grads(&params, &grads[step], 8.0, spoil);
        opt.step(1e-2).unwrap();
        assert_eq!(snapshot(&opt) == before, spoil.is_some(), "step {step} {spoil:?}");
    }
    let s = opt.loss_scaler().unwrap().state().unwrap();
    assert_eq!((s.scale, s.skipped_steps), (8.0, 1));
}

/// The check covers every element of every gradient: parameters of 1 to 17 elements (three
/// launches of the seven-way check, lengths that are not multiples of four) and one of 20000 (a
/// launch of its own), each spoiled in turn at its last element, skip exactly their step; the
/// finite step after each does not.
#[test]
fn every_element_of_every_gradient_is_checked() {
    use decisionnce::train::scaler::LossScale;
    let g = gpu();
    let params: Vec<(String, Tensor)> = (1..=17)
        .chain([20_000])
        .map(|n| {
            (format!("p{n}.bias"), Tensor::parameter(&g, &random(n as u64, n, -1.0, 1.0), &[n]).unwrap())
        })
        .collect();
    let mut opt = Adam::new(params.clone(), AdamConfig::default()).unwrap();
    opt.set_loss_scale(LossScale::Fixed(1.0)).unwrap();
    for spoiled in 0..params.len() {
        for bad in [Some(f32::NAN), None] {
            for (j, (_, p)) in params.iter().enumerate() {
                let mut d = random(100 + j as u64, p.numel(), -1.0, 1.0);
                if j == spoiled
                    && let Some(bad) = bad
                {
                    *d.last_mut().unwrap() = bad;
                }
                p.set_grad(Some(upload(&d, p.shape()))).unwrap();
            }
            opt.step(1e-2).unwrap();
            let skipped = opt.loss_scaler().unwrap().state().unwrap().skipped_steps;
            assert_eq!(skipped as usize, spoiled + 1, "parameter {spoiled} spoiled: {bad:?}");
        }
    }
}

/// Tensors of awkward sizes, more than a group holds and one large enough for a dispatch of its
/// own, decayed and not, one with its own learning rate, and one without a gradient.
fn many_params(seed: u64) -> (Vec<(String, Tensor)>, Vec<Vec<f32>>) {
    let g = gpu();
    let shapes: Vec<Vec<usize>> =
        // The last two have dispatches of their own: on vec4 elements (20000), and on f32 ones
        // (16387, not a multiple of 4).
        [1usize, 255, 256, 257, 3, 1000, 7, 64, 513, 2, 31, 4097, 5, 129, 11, 300, 17, 9, 1, 20000, 16387]
            .iter()
            .enumerate()
            .map(|(i, &n)| if i % 3 == 0 { vec![n] } else { vec![1, n] })
            .collect();
    let params = shapes
        .iter()
        .enumerate()
        .map(|(i, s)| {
            let name = format!("t{i}.{}", if i % 3 == 0 { "bias" } else { "weight" });
            (name, Tensor::parameter(&g, &random(seed + i as u64, s.iter().product(), -1.0, 1.0), s).unwrap())
        })
        .collect();
    let grads = shapes
        .iter()
        .enumerate()
        .map(|(i, s)| random(seed + 100 + i as u64, s.iter().product(), -2.0, 2.0))
        .collect();
    (params, grads)
}

/// The multi-tensor path (a group of tensors per dispatch) gives the per-tensor path's weights
/// and moments bit for bit: Adam, clipped, AdamW, and under loss scaling with a non-finite
/// gradient in the last tensor skipping every group's update.
#[test]
fn grouped_updates_equal_the_per_tensor_path_bit_for_bit() {
    use decisionnce::train::scaler::{DynamicScale, LossScale};
    let configs = [
        (AdamConfig::default(), false),
        (AdamConfig { max_grad_norm: Some(0.5), ..AdamConfig::default() }, false),
        (AdamConfig { decoupled: true, ..AdamConfig::default() }, false),
        (AdamConfig::default(), true),
        (AdamConfig { max_grad_norm: Some(0.5), ..AdamConfig::default() }, true),
    ];
    for (config, scaled) in configs {
        let run = |grouped: bool| -> Vec<Vec<f32>> {
            let (params, grads) = many_params(50);
            let mut opt = Adam::new(params.clone(), config).unwrap();
            opt.set_grouped(grouped);
            opt.scale_lr(|n| n.starts_with("t4."), 0.25);
            if scaled {
                let rule = DynamicScale { init: 8.0, interval: 2, ..DynamicScale::default() };
                opt.set_loss_scale(LossScale::Dynamic(rule)).unwrap();
            }
            let mut scale = if scaled { 8.0f32 } else { 1.0 };
            for step in 0..4 {
                for (i, ((_, p), d)) in params.iter().zip(&grads).enumerate() {
                    if i == 5 {
                        continue; // no gradient: left alone
                    }
                    let mut d: Vec<f32> = d.iter().map(|x| x * scale * (1.0 + step as f32)).collect();
                    if scaled && step == 2 && i == params.len() - 1 {
                        d[0] = f32::INFINITY;
                    }
                    p.set_grad(Some(upload(&d, p.shape()))).unwrap();
                }
                opt.step(1e-2).unwrap();
                if scaled {
                    scale = opt.loss_scaler().unwrap().state().unwrap().scale;
                }
            }
            let mut out = snapshot(&opt);
            if scaled {
                let s = opt.loss_scaler().unwrap().state().unwrap();
                out.push(vec![s.scale, s.good_steps as f32, s.skipped_steps as f32]);
            }
            out
        };
        let (grouped, single) = (run(true), run(false));
        assert_eq!(grouped.len(), single.len());
        for (i, (a, b)) in grouped.iter().zip(&single).enumerate() {
            assert!(a == b, "{config:?} scaled {scaled}: tensor {i} differs between grouped and per-tensor");
        }
        if scaled {
            assert_eq!(grouped.last().unwrap()[2], 1.0, "exactly the spoiled step was skipped");
        }
    }
}
