//! f16 storage: host conversion, the device casts against the host's rounding, their backward,
//! and every op without an f16 variant refusing f16 input.

use crate::common::*;
use decisionnce::Dtype;
use decisionnce::Tensor;
use decisionnce::dtype::{f16_to_f32, round_to_f16};

/// Values that probe f32 -> f16 rounding: f16 subnormals and the ties around them, ties between
/// normals (to even both ways), the edge of the finite range, infinities, NaN, signed zeros,
/// f32 subnormals (to zero), then random bit patterns.
fn probes(n: usize) -> Vec<f32> {
    let eps = 2f32.powi(-11);
    let tiny = 2f32.powi(-24); // smallest f16 subnormal
    let mut v = vec![
        0.0,
        -0.0,
        1.0,
        1.0 + eps,       // tie: stays 1 (even)
        1.0 + 3.0 * eps, // tie: up to 1 + 4 eps (even)
        -(1.0 + eps),
        tiny,
        tiny / 2.0,     // tie with 0: 0
        tiny * 0.5001,  // just above the tie: tiny
        tiny * 1.5,     // tie between tiny and 2 tiny: 2 tiny
        tiny * 1023.5,  // tie at the top of the subnormals: up to the smallest normal
        2f32.powi(-14), // smallest normal
        2f32.powi(-14) * (1.0 - eps / 2.0),
        65504.0,  // largest finite
        65519.99, // rounds down to 65504
        65520.0,  // tie past 65504: infinity
        -1e6,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::NAN,
        f32::MIN_POSITIVE / 4.0, // f32 subnormal
        3.3333,
        -2.71828e-3,
    ];
    let mut x = 0x9e37_79b9u32;
    while v.len() < n {
        x ^= x << 13;
        x ^= x >> 17;
        x ^= x << 5;
        v.push(f32::from_bits(x));
    }
    v.truncate(n);
    v
}

fn same(a: f32, b: f32) -> bool {
    a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan())
}

fn assert_bits(what: &str, got: &[f32], want: &[f32]) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        assert!(
            same(g, w),
            "{what}: element {i} is {g:e} ({:#010x}) but should be {w:e} ({:#010x})",
            g.to_bits(),
            w.to_bits()
        );
    }
}

#[test]
fn device_casts_round_like_the_host_on_awkward_sizes() {
    let g = gpu();
    for n in [1, 3, 1023, 4097] {
        let x = probes(n);
        let want: Vec<f32> = x.iter().map(|&v| round_to_f16(v)).collect();
        let h = upload(&x, &[n]).to_dtype(Dtype::F16).unwrap();
        assert_eq!(h.dtype(), Dtype::F16);
        assert_bits(&format!("f32 -> f16, {n} elements"), &h.to_vec().unwrap(), &want);
        // And back on the device, exactly; and the host's upload agrees with the device cast.
        assert_bits(
            &format!("f16 -> f32, {n} elements"),
            &h.to_dtype(Dtype::F32).unwrap().to_vec().unwrap(),
            &want,
        );
        let hosted = Tensor::from_slice_dtype(&g, &x, &[n], Dtype::F16).unwrap();
        assert_bits(&format!("host upload, {n} elements"), &hosted.to_vec().unwrap(), &want);
    }
}

#[test]
fn f16_to_f32_is_exact_for_every_f16() {
    let all: Vec<f32> = (0..=u16::MAX).map(f16_to_f32).collect();
    let h = Tensor::from_slice_dtype(&gpu(), &all, &[all.len()], Dtype::F16).unwrap();
    let back = h.to_dtype(Dtype::F32).unwrap();
    assert_eq!(back.dtype(), Dtype::F32);
    assert_bits("every f16", &back.to_vec().unwrap(), &all);
    assert_bits("every f16 round trip", &back.to_dtype(Dtype::F16).unwrap().to_vec().unwrap(), &all);
}

#[test]
fn cast_backward_casts_the_gradient_back() {
    let n = 5;
    let x = Tensor::parameter(&gpu(), &random(1, n, -1.0, 1.0), &[n]).unwrap();
    let y = x.to_dtype(Dtype::F16).unwrap().to_dtype(Dtype::F32).unwrap();
    let seed = [0.1f32, 1.0 + 2f32.powi(-11), -3.0, 1e-7, 70000.0];
    y.backward_with(&upload(&seed, &[n])).unwrap();
    let grad = x.grad().unwrap();
    assert_eq!(grad.dtype(), Dtype::F32);
    let want: Vec<f32> = seed.iter().map(|&v| round_to_f16(v)).collect();
    assert_bits("gradient through f16", &grad.to_vec().unwrap(), &want);
    // Same dtype: the tensor itself.
    assert!(x.to_dtype(Dtype::F32).unwrap().same_storage(&x));
}

#[test]
fn ops_without_an_f16_variant_refuse_f16_input() {
    let h = Tensor::from_slice_dtype(&gpu(), &[1.0, 2.0, 3.0], &[3], Dtype::F16).unwrap();
    let f = upload(&[1.0, 2.0, 3.0], &[3]);
    let rows = h.reshape(&[1, 3]).unwrap();
    let results = [
        ("contrast_rows", decisionnce::ops::similarity::contrast_rows(&rows, 1e-6).map(drop)),
        // f16 activations are taken; the weight and bias stay f32 parameters.
        ("layer_norm weight", f.reshape(&[1, 3]).unwrap().layer_norm(&h, &h).map(drop)),
        ("log_mean_exp", decisionnce::ops::similarity::log_mean_exp(&rows, 1e-6).map(drop)),
    ];
    for (op, r) in results {
        let err = r.expect_err(op).to_string();
        assert!(err.contains("f16") && err.contains("to_dtype"), "{op}: {err}");
    }
    let err = Tensor::from_slice_dtype(&gpu(), &[1.0; 2], &[3], Dtype::F16).unwrap_err().to_string();
    assert!(err.contains("2 values"), "{err}");
}

#[test]
fn the_device_enables_shader_f16_where_the_adapter_offers_it() {
    let g = gpu();
    let offered = g.adapter_features().contains(wgpu::Features::SHADER_F16);
    assert_eq!(g.supports_f16(), offered);
    assert_eq!(g.require_f16("test").is_ok(), offered);
}

#[test]
fn assign_casts_across_dtypes() {
    let master = upload(&[0.1, 70000.0, -3.0], &[3]);
    let copy = Tensor::from_slice_dtype(&gpu(), &[0.0; 3], &[3], Dtype::F16).unwrap();
    copy.assign_(&master).unwrap();
    assert_eq!(copy.dtype(), Dtype::F16);
    assert_bits("f32 into f16", &copy.to_vec().unwrap(), &[round_to_f16(0.1), f32::INFINITY, -3.0]);
    let back = upload(&[0.0; 3], &[3]);
    back.assign_(&copy).unwrap();
    assert_bits("f16 into f32", &back.to_vec().unwrap(), &[round_to_f16(0.1), f32::INFINITY, -3.0]);
}
