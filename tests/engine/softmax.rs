use crate::common::*;
use decisionnce::ops::rows::RowKernel;
use decisionnce::ops::softmax::{SoftmaxOptions, cpu};

const LAYOUTS: [RowKernel; 2] = [RowKernel::Workgroup, RowKernel::Thread];

/// Shapes and options for both dtypes: single elements, widths that are no multiple of a row's
/// threads, long rows, causal masks with as many, more or fewer queries than keys.
fn awkward_cases() -> Vec<(Vec<usize>, SoftmaxOptions)> {
    let plain = SoftmaxOptions::default();
    let scaled_causal = SoftmaxOptions { scale: 0.125, causal: true };
    vec![
        (vec![1usize], plain),
        (vec![3, 17], plain),
        (vec![2, 5, 77], plain),
        (vec![33, 1000], plain),
        (vec![1, 4099], plain),
        (vec![2, 77, 77], scaled_causal),
        (vec![3, 5, 5], scaled_causal),
        (vec![1, 1, 1], scaled_causal),
        (vec![4, 9, 6], scaled_causal), // more queries than keys
        (vec![4, 6, 9], SoftmaxOptions { scale: 2.0, causal: true }),
    ]
}

#[test]
fn softmax_forward_matches_reference_on_awkward_shapes() {
    for (shape, opts) in awkward_cases() {
        let n: usize = shape.iter().product();
        let x = random(n as u64, n, -6.0, 6.0);
        let width = *shape.last().unwrap();
        let queries = if shape.len() > 1 { shape[shape.len() - 2] } else { 1 };
        let got = upload(&x, &shape).softmax_with(opts).unwrap().to_vec().unwrap();
        assert_close(
            &format!("softmax {shape:?} {opts:?}"),
            &got,
            &cpu::softmax(&x, width, queries, opts),
            1e-6,
            1e-5,
        );
    }
}

#[test]
fn softmax_of_large_scores_does_not_overflow() {
    let x = [1000.0f32, 999.0, -1000.0, 998.0];
    for layout in LAYOUTS {
        let got = upload(&x, &[1, 4]).softmax_with_kernel(SoftmaxOptions::default(), layout).unwrap();
        let want = cpu::softmax(&x, 4, 1, SoftmaxOptions::default());
        assert_close(&format!("{layout:?} large"), &got.to_vec().unwrap(), &want, 1e-6, 1e-5);
    }
}

#[test]
fn softmax_backward_matches_finite_differences() {
    let plain = SoftmaxOptions::default();
    let causal = SoftmaxOptions { scale: 0.5, causal: true };
    for layout in LAYOUTS {
        for (name, data, shape, opts) in [
            ("softmax", random(1, 3 * 7, -2.0, 2.0), vec![3, 7], plain),
            ("scaled causal softmax", random(2, 2 * 4 * 4, -2.0, 2.0), vec![2, 4, 4], causal),
            ("softmax width 1", vec![0.3, -0.7], vec![2, 1], plain),
        ] {
            check_gradients(
                &format!("{layout:?} {name}"),
                &[(data, shape)],
                &|t| t[0].softmax_with_kernel(opts, layout),
                1e-2,
                1e-2,
            );
        }
    }
}

#[test]
fn softmax_rejects_a_causal_mask_on_vectors() {
    assert!(upload(&[1.0, 2.0], &[2]).softmax_with(SoftmaxOptions { scale: 1.0, causal: true }).is_err());
}

/// f16 input and output on both layouts, plain and scaled causal, odd widths: the forward
/// against the f64 reference on the f16 input (its exp and sums in f32 over the row, whose
/// error grows with the score range), the backward against the exact rule on the f16 output
/// it saves.
#[test]
fn f16_softmax_forward_and_backward_match_reference() {
    use decisionnce::{Dtype, Tensor};
    if !f16_or_skip("f16_softmax_forward_and_backward_match_reference") {
        return;
    }
    let gpu = gpu();
    for layout in LAYOUTS {
        for (shape, opts) in awkward_cases() {
            let n: usize = shape.iter().product();
            let width = *shape.last().unwrap();
            let queries = if shape.len() > 1 { shape[shape.len() - 2] } else { 1 };
            let xd = round16(random(n as u64 + 3, n, -6.0, 6.0));
            let gd = round16(random(n as u64 + 4, n, -1.0, 1.0));
            let x = Tensor::from_slice_dtype(&gpu, &xd, &shape, Dtype::F16).unwrap().requires_grad_();
            let y = x.softmax_with_kernel(opts, layout).unwrap();
            let what = format!("f16 {layout:?} softmax {shape:?} {opts:?}");
            let want = cpu::softmax(&xd, width, queries, opts);
            let range = 2.0 * 6.0 * opts.scale.abs();
            let scale: Vec<f32> = want.iter().map(|p| p * (1.0 + range)).collect();
            assert_f16_close(&format!("{what} y"), &y, &want, &scale, width + 16);
            y.backward_with(&Tensor::from_slice_dtype(&gpu, &gd, &shape, Dtype::F16).unwrap()).unwrap();
            let yd = y.to_vec().unwrap();
            let (mut dx, mut dscale) = (vec![0.0; n], vec![0.0; n]);
            for r in 0..n / width {
                let (yr, gr) = (&yd[r * width..][..width], &gd[r * width..][..width]);
                let d: f64 = yr.iter().zip(gr).map(|(a, b)| *a as f64 * *b as f64).sum();
                let dabs: f64 = yr.iter().zip(gr).map(|(a, b)| (*a as f64 * *b as f64).abs()).sum();
                for c in 0..width {
                    let s = opts.scale as f64 * yr[c] as f64;
                    dx[r * width + c] = (s * (gr[c] as f64 - d)) as f32;
                    dscale[r * width + c] = (s.abs() * (gr[c].abs() as f64 + dabs)) as f32;
                }
            }
            assert_f16_close(&format!("{what} dx"), &x.grad().unwrap(), &dx, &dscale, width + 16);
        }
    }
}
