//! cat and narrow on f16 storage (the f32 tests live with the pool's, which uses cat).

use crate::common::*;
use decisionnce::ops::concat::cpu;
use decisionnce::{Dtype, Tensor};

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
        let sizes = [1usize, 3, 2];
        let shapes: Vec<Vec<usize>> = sizes
            .iter()
            .map(|&s| {
                let mut v = base.to_vec();
                v[axis] = s;
                v
            })
            .collect();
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
