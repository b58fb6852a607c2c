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
