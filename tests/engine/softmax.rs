use crate::common::*;
use decisionnce::ops::rows::RowKernel;
use decisionnce::ops::softmax::{SoftmaxOptions, cpu};

const LAYOUTS: [RowKernel; 2] = [RowKernel::Workgroup, RowKernel::Thread];

#[test]
fn softmax_forward_matches_reference_on_awkward_shapes() {
    let plain = SoftmaxOptions::default();
    let scaled_causal = SoftmaxOptions { scale: 0.125, causal: true };
    for (shape, opts) in [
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
    ] {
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
