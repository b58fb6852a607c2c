//! cat and narrow against their CPU references, on f32 and f16 storage, and their gradients.

use crate::common::*;
use decisionnce::ops::concat::cpu;
use decisionnce::{Dtype, Tensor};

/// Three parts of `base` that differ along `axis` (sizes 1, 3 and 2 there), to concatenate.
fn cat_shapes(base: &[usize], axis: usize) -> Vec<Vec<usize>> {
    [1usize, 3, 2]
        .iter()
        .map(|&s| {
            let mut v = base.to_vec();
            v[axis] = s;
            v
        })
        .collect()
}

#[test]
fn cat_and_narrow_match_reference_along_every_dimension() {
    let base = [3usize, 4, 5];
    for axis in 0..3 {
        let shapes = cat_shapes(&base, axis);
        let data: Vec<Vec<f32>> =
            shapes.iter().enumerate().map(|(i, s)| random(i as u64, s.iter().product(), -1.0, 1.0)).collect();
        let ts: Vec<Tensor> = data.iter().zip(&shapes).map(|(d, s)| upload(d, s)).collect();
        let refs: Vec<&Tensor> = ts.iter().collect();
        let got = Tensor::cat(&refs, axis as isize - 3).unwrap();
        let parts: Vec<(&[f32], &[usize])> =
            data.iter().zip(&shapes).map(|(d, s)| (d.as_slice(), s.as_slice())).collect();
        let want = cpu::cat(&parts, axis);
        assert_eq!(got.to_vec().unwrap(), want, "cat axis {axis}");
        let full = got.shape().to_vec();
        for (start, len) in [(0, 1), (1, 4), (5, 1), (0, 6)] {
            let n = got.narrow(axis as isize, start, len).unwrap();
            assert_eq!(
                n.to_vec().unwrap(),
                cpu::narrow(&want, &full, axis, start, len),
                "narrow {axis} {start} {len}"
            );
        }
    }
    // The attention pool's token concat: [1, N, C] mean token before [HW, N, C].
    let (m, x) = (random(1, 6, -1.0, 1.0), random(2, 4 * 6, -1.0, 1.0));
    let got = Tensor::cat(&[&upload(&m, &[1, 2, 3]), &upload(&x, &[4, 2, 3])], 0).unwrap();
    assert_eq!(got.to_vec().unwrap(), [m, x].concat());
}

#[test]
fn cat_and_narrow_gradients_match_finite_differences() {
    check_gradients(
        "cat",
        &[(random(3, 6, -1.0, 1.0), vec![2, 1, 3]), (random(4, 12, -1.0, 1.0), vec![2, 2, 3])],
        &|t| Tensor::cat(&[&t[0], &t[1]], 1),
        1e-2,
        1e-2,
    );
    check_gradients(
        "narrow",
        &[(random(5, 30, -1.0, 1.0), vec![2, 5, 3])],
        &|t| t[0].narrow(1, 1, 3),
        1e-2,
        1e-2,
    );
}

/// f16 operands copied bit for bit along every dimension, odd sizes (so slices start and end
/// inside 32-bit words), and cat's and narrow's backward in f16.
#[test]
fn f16_cat_and_narrow_match_reference_forward_and_backward() {
    if !f16_or_skip("f16_cat_and_narrow_match_reference_forward_and_backward") {
        return;
    }
    let gpu = gpu();
    let up = |d: &[f32], s: &[usize]| Tensor::from_slice_dtype(&gpu, d, s, Dtype::F16).unwrap();
    let base = [3usize, 5, 7];
    for axis in 0..3 {
        let shapes = cat_shapes(&base, axis);
        let data: Vec<Vec<f32>> = shapes
            .iter()
            .enumerate()
            .map(|(i, s)| round16(random(20 + i as u64, s.iter().product(), -1.0, 1.0)))
            .collect();
        let ts: Vec<Tensor> = data.iter().zip(&shapes).map(|(d, s)| up(d, s).requires_grad_()).collect();
        let refs: Vec<&Tensor> = ts.iter().collect();
        let got = Tensor::cat(&refs, axis as isize).unwrap();
        assert_eq!(got.dtype(), Dtype::F16);
        let parts: Vec<(&[f32], &[usize])> =
            data.iter().zip(&shapes).map(|(d, s)| (d.as_slice(), s.as_slice())).collect();
        let want = cpu::cat(&parts, axis);
        assert_eq!(got.to_vec().unwrap(), want, "f16 cat axis {axis}");
        // cat's backward narrows the f16 gradient back into each part.
        let g = round16(random(30, want.len(), -1.0, 1.0));
        got.backward_with(&up(&g, got.shape())).unwrap();
        let full = got.shape().to_vec();
        let mut start = 0;
        for (t, s) in ts.iter().zip(&shapes) {
            let grad = t.grad().unwrap();
            assert_eq!(grad.dtype(), Dtype::F16);
            assert_eq!(
                grad.to_vec().unwrap(),
                cpu::narrow(&g, &full, axis, start, s[axis]),
                "f16 cat axis {axis} d part"
            );
            start += s[axis];
        }
        for (start, len) in [(0, 1), (1, 4), (5, 1), (0, 6)] {
            let x = up(&want, &full).requires_grad_();
            let n = x.narrow(axis as isize, start, len).unwrap();
            assert_eq!(n.dtype(), Dtype::F16);
            assert_eq!(
                n.to_vec().unwrap(),
                cpu::narrow(&want, &full, axis, start, len),
                "f16 narrow {axis} {start} {len}"
            );
            // narrow's backward: the gradient in its slice, zeros elsewhere.
            let gn = round16(random(31, n.numel(), -1.0, 1.0));
            n.backward_with(&up(&gn, n.shape())).unwrap();
            let grad = x.grad().unwrap();
            assert_eq!(grad.dtype(), Dtype::F16);
            let shape_of = |k: usize| {
                let mut v = full.clone();
                v[axis] = k;
                v
            };
            let (before, after) = (shape_of(start), shape_of(full[axis] - start - len));
            let zeros = |s: &[usize]| vec![0.0; s.iter().product()];
            let (zb, za, sn) = (zeros(&before), zeros(&after), shape_of(len));
            let want_grad = cpu::cat(&[(&zb, &before), (&gn, &sn), (&za, &after)], axis);
            assert_eq!(grad.to_vec().unwrap(), want_grad, "f16 narrow {axis} {start} {len} dx");
        }
    }
    // One dtype for every operand.
    let a = up(&[1.0; 6], &[2, 3]);
    let err = Tensor::cat(&[&a, &upload(&[1.0; 6], &[2, 3])], 0).unwrap_err().to_string();
    assert!(err.contains("f16") && err.contains("f32"), "{err}");
}
