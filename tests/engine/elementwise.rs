use crate::common::*;
use decisionnce::Tensor;
use decisionnce::ops::Unary;
use decisionnce::ops::elementwise::{Binary, Vec4Layout, cpu, vec4_layout};

const UNARY: [Unary; 14] = [
    Unary::Identity,
    Unary::Neg,
    Unary::Exp,
    Unary::Log,
    Unary::Relu,
    Unary::Sigmoid,
    Unary::Tanh,
    Unary::Sqrt,
    Unary::Abs,
    Unary::Square,
    Unary::Affine { scale: -1.5, shift: 0.25 },
    Unary::Recip,
    Unary::Pow(1.7),
    Unary::QuickGelu,
];

fn positive_only(op: Unary) -> bool {
    matches!(op, Unary::Log | Unary::Sqrt | Unary::Recip | Unary::Pow(_))
}

#[test]
fn unary_forward_matches_reference_on_awkward_sizes() {
    for op in UNARY {
        // Sizes not a multiple of 4 take the scalar kernel, the others the vec4 one.
        for n in [1usize, 3, 17, 33, 257, 256, 70_001, 4, 12, 68, 1028, 70_004] {
            let (lo, hi) = if positive_only(op) { (0.2, 3.0) } else { (-4.0, 4.0) };
            let x = random(n as u64, n, lo, hi);
            let got = upload(&x, &[n]).unary(op).unwrap().to_vec().unwrap();
            assert_close(&format!("{op:?} n={n}"), &got, &cpu::unary(&x, op), 1e-5, 1e-5);
        }
    }
}

/// Nine inputs of `op` clear of its kinks (relu and abs at 0), so central differences are
/// meaningful: half negative where the op takes negative inputs.
fn away_from_kinks(op: Unary) -> Vec<f32> {
    random(7, 9, 0.3, 2.0)
        .iter()
        .enumerate()
        .map(|(i, v)| if positive_only(op) || i % 2 == 0 { *v } else { -*v })
        .collect()
}

#[test]
fn unary_backward_matches_finite_differences() {
    for op in UNARY {
        let x = away_from_kinks(op);
        check_gradients(&format!("{op:?}"), &[(x, vec![3, 3])], &|t| t[0].unary(op), 1e-3, 1e-2);
    }
}

#[test]
fn binary_broadcasting_matches_reference() {
    let cases: [(&[usize], &[usize]); 8] = [
        (&[5], &[5]),
        (&[3, 7], &[7]),
        (&[2, 3, 4, 5], &[1, 3, 1, 1]),
        (&[4, 1], &[1, 6]),
        (&[1], &[2, 3, 5]),
        (&[2, 1, 3], &[4, 1]),
        (&[17, 33], &[17, 1]),
        (&[257, 3], &[1]),
    ];
    for op in
        [Binary::Add, Binary::Sub, Binary::Mul, Binary::Div, Binary::Max, Binary::Min, Binary::GreaterEq]
    {
        for (sa, sb) in cases {
            let a = random(1, sa.iter().product(), -2.0, 2.0);
            let b: Vec<f32> = random(2, sb.iter().product(), 0.5, 2.0);
            let got = upload(&a, sa).binary(&upload(&b, sb), op).unwrap();
            let (want, shape) = cpu::binary(&a, sa, &b, sb, op);
            assert_eq!(got.shape(), shape.as_slice());
            assert_close(&format!("{op:?} {sa:?} {sb:?}"), &got.to_vec().unwrap(), &want, 1e-6, 1e-6);
        }
    }
}

#[test]
fn binary_backward_reduces_over_broadcast_dims() {
    for op in [Binary::Add, Binary::Sub, Binary::Mul, Binary::Div, Binary::Max, Binary::Min] {
        // Bias over the last dim, and per-channel over NCHW.
        check_gradients(
            &format!("{op:?} row bias"),
            &[(random(1, 12, -2.0, 2.0), vec![3, 4]), (random(2, 4, 0.5, 2.0), vec![4])],
            &|t| t[0].binary(&t[1], op),
            1e-3,
            1e-2,
        );
        check_gradients(
            &format!("{op:?} channel bias"),
            &[
                (random(3, 2 * 3 * 2 * 2, -2.0, 2.0), vec![2, 3, 2, 2]),
                (random(4, 3, 0.5, 2.0), vec![1, 3, 1, 1]),
            ],
            &|t| t[0].binary(&t[1], op),
            1e-3,
            1e-2,
        );
    }
}

#[test]
fn binary_rejects_incompatible_shapes() {
    let err = upload(&[0.0; 6], &[2, 3]).add(&upload(&[0.0; 4], &[4])).unwrap_err().to_string();
    assert!(err.contains("[2, 3]") && err.contains("[4]"), "{err}");
}

#[test]
fn scalar_ops_and_fill() {
    let x = random(5, 100, -1.0, 1.0);
    let t = upload(&x, &[10, 10]);
    let want: Vec<f32> = x.iter().map(|v| 3.0 * v + 0.5).collect();
    assert_close(
        "scale+shift",
        &t.scale(3.0).unwrap().add_scalar(0.5).unwrap().to_vec().unwrap(),
        &want,
        1e-6,
        1e-6,
    );
    // 99 elements take the scalar fill, the others the vec4 one.
    for shape in [[3usize, 33], [1, 4], [3, 36], [257, 4]] {
        let n = shape[0] * shape[1];
        let f = Tensor::full(&gpu(), &shape, -2.5).unwrap();
        assert_eq!(f.to_vec().unwrap(), vec![-2.5; n], "{shape:?}");
        f.fill_(4.0).unwrap();
        assert_eq!(f.to_vec().unwrap(), vec![4.0; n], "{shape:?}");
    }
}

#[test]
fn from_slice_checks_length() {
    let err = Tensor::from_slice(&gpu(), &[1.0, 2.0, 3.0], &[2, 2]).unwrap_err().to_string();
    assert!(err.contains("3 values") && err.contains("[2, 2]"), "{err}");
}

const BINARY: [Binary; 7] =
    [Binary::Add, Binary::Sub, Binary::Mul, Binary::Div, Binary::Max, Binary::Min, Binary::GreaterEq];

/// Shapes and the vec4 layout each must take (None: the general strided kernel).
fn layout_cases() -> Vec<(Vec<usize>, Vec<usize>, Option<Vec4Layout>)> {
    use Vec4Layout::{Channel, Row, Same};
    let row = |width, swap| Some(Row { width, swap });
    let channel = |channels, plane, swap| Some(Channel { channels, plane, swap });
    vec![
        (vec![4], vec![4], Some(Same)),
        (vec![257, 4], vec![257, 4], Some(Same)),
        (vec![1, 12], vec![12], Some(Same)),
        (vec![5], vec![5], None),
        (vec![1, 4], vec![4], Some(Same)),
        (vec![3, 4], vec![4], row(4, false)),
        (vec![4], vec![3, 4], row(4, true)),
        (vec![17, 36], vec![36], row(36, false)),
        (vec![33, 260], vec![1, 260], row(260, false)),
        (vec![260], vec![257, 260], row(260, true)),
        (vec![3, 7], vec![7], None),
        (vec![33, 3], vec![3], None),
        // A channel vector over NCHW, also with the plane of size 1 (then it is a row vector).
        (vec![2, 3, 4, 4], vec![3, 1, 1], channel(3, 16, false)),
        (vec![3, 1, 1], vec![2, 3, 4, 4], channel(3, 16, true)),
        (vec![3, 17, 2, 2], vec![1, 17, 1, 1], channel(17, 4, false)),
        (vec![1, 33, 4, 3], vec![33, 1, 1], channel(33, 12, false)),
        (vec![64, 8, 16, 16], vec![8, 1, 1], channel(8, 256, false)),
        (vec![5, 12, 1, 1], vec![12, 1, 1], row(12, false)),
        (vec![3, 17, 1, 1], vec![17, 1, 1], None),
        (vec![2, 3, 5, 5], vec![3, 1, 1], None),
        (vec![2, 3, 1, 3], vec![1, 3, 1, 1], None),
        // A column over rows, and a scalar.
        (vec![17, 32], vec![17, 1], channel(17, 32, false)),
        (vec![257, 1], vec![257, 8], channel(257, 8, true)),
        (vec![17, 33], vec![17, 1], None),
        (vec![257, 4], vec![1], channel(1, 1028, false)),
        (vec![1], vec![2, 3, 4], channel(1, 24, true)),
        (vec![1], vec![3], None),
        (vec![1], vec![1], None),
        // Neither operand full, or a broadcast in the middle: the general kernel (the last is a
        // channel vector again).
        (vec![4, 1], vec![1, 8], None),
        (vec![2, 3, 4], vec![2, 1, 4], None),
        (vec![2, 3, 8], vec![3, 1], channel(3, 8, false)),
    ]
}

#[test]
fn vec4_layouts_are_chosen_for_the_common_shapes() {
    for (sa, sb, want) in layout_cases() {
        assert_eq!(vec4_layout(&sa, &sb).unwrap(), want, "{sa:?} and {sb:?}");
    }
    assert!(vec4_layout(&[2, 3], &[4]).is_err());
}

#[test]
fn binary_vec4_and_strided_paths_match_reference() {
    for op in BINARY {
        for (k, (sa, sb, layout)) in layout_cases().into_iter().enumerate() {
            let a = random(10 + k as u64, sa.iter().product(), -2.0, 2.0);
            // Positive divisors; a few exact ties for the comparisons.
            let mut b = random(100 + k as u64, sb.iter().product(), 0.5, 2.0);
            if sa == sb {
                b[0] = a[0];
            }
            let got = upload(&a, &sa).binary(&upload(&b, &sb), op).unwrap();
            let (want, shape) = cpu::binary(&a, &sa, &b, &sb, op);
            assert_eq!(got.shape(), shape.as_slice());
            assert_close(
                &format!("{op:?} {sa:?} {sb:?} ({layout:?})"),
                &got.to_vec().unwrap(),
                &want,
                1e-6,
                1e-6,
            );
        }
    }
}

#[test]
fn binary_backward_through_vec4_layouts() {
    let cases: [(&[usize], &[usize]); 6] = [
        (&[4], &[3, 4]),
        (&[3, 1, 1], &[2, 3, 2, 2]),
        (&[3, 4], &[3, 1]),
        (&[2, 4], &[2, 4]),
        (&[2, 4, 1, 1], &[4, 1, 1]),
        (&[1], &[2, 2, 2]),
    ];
    for op in [Binary::Add, Binary::Sub, Binary::Mul, Binary::Div, Binary::Max, Binary::Min] {
        for (k, (sa, sb)) in cases.into_iter().enumerate() {
            assert!(vec4_layout(sa, sb).unwrap().is_some(), "{sa:?} {sb:?}");
            check_gradients(
                &format!("{op:?} {sa:?} {sb:?}"),
                &[
                    (random(20 + k as u64, sa.iter().product(), -2.0, 2.0), sa.to_vec()),
                    (random(30 + k as u64, sb.iter().product(), 0.5, 2.0), sb.to_vec()),
                ],
                &|t| t[0].binary(&t[1], op),
                1e-3,
                1e-2,
            );
        }
    }
}

#[test]
fn unary_backward_vec4_matches_finite_differences_and_the_scalar_kernel() {
    for op in UNARY {
        let signed = |x: Vec<f32>| -> Vec<f32> {
            x.iter()
                .enumerate()
                .map(|(i, v)| if positive_only(op) || i % 2 == 0 { *v } else { -*v })
                .collect()
        };
        // 12 elements: the vec4 kernel, against central differences.
        check_gradients(
            &format!("{op:?} vec4"),
            &[(signed(random(8, 12, 0.3, 2.0)), vec![3, 4])],
            &|t| t[0].unary(op),
            1e-3,
            1e-2,
        );
        // 1028 elements (vec4) against their first 1027 (scalar), the gradient weighted per element.
        let x = signed(random(9, 1028, 0.3, 2.0));
        let w = random(10, 1028, -1.0, 1.0);
        let grad = |n: usize| {
            let xt = Tensor::parameter(&gpu(), &x[..n], &[n]).unwrap();
            let loss = xt.unary(op).unwrap().mul(&upload(&w[..n], &[n])).unwrap().mean_all().unwrap();
            loss.backward().unwrap();
            xt.grad().unwrap().to_vec().unwrap().iter().map(|g| g * n as f32).collect::<Vec<f32>>()
        };
        let (vec4, scalar) = (grad(1028), grad(1027));
        assert_close(&format!("{op:?} backward vec4 vs scalar"), &vec4[..1027], &scalar, 1e-5, 1e-4);
    }
}

#[test]
fn assign_on_vec4_and_scalar_sizes() {
    for n in [3usize, 4, 257, 260] {
        let src = random(n as u64, n, -1.0, 1.0);
        let dst = Tensor::full(&gpu(), &[n], 0.0).unwrap();
        dst.assign_(&upload(&src, &[n])).unwrap();
        assert_eq!(dst.to_vec().unwrap(), src, "n={n}");
    }
}

/// f16 storage, f32 maps: the result is the f32 map of the f16 inputs, rounded to f16, up to one
/// f16 ulp (2^-10 relative) where the device's f32 maths and the host's round to different
/// sides of a tie.
fn f16_close(what: &str, got: &Tensor, want: &[f32]) {
    use decisionnce::dtype::round_to_f16;
    assert_eq!(got.dtype(), decisionnce::Dtype::F16, "{what}");
    let want: Vec<f32> = want.iter().map(|&v| round_to_f16(v)).collect();
    assert_close(what, &got.to_vec().unwrap(), &want, 2f32.powi(-24), 2f32.powi(-10));
}

fn upload_f16(data: &[f32], shape: &[usize]) -> (Tensor, Vec<f32>) {
    let rounded: Vec<f32> = data.iter().map(|&v| decisionnce::dtype::round_to_f16(v)).collect();
    (Tensor::from_slice_dtype(&gpu(), &rounded, shape, decisionnce::Dtype::F16).unwrap(), rounded)
}

#[test]
fn f16_unary_and_binary_match_the_reference_on_both_kernels() {
    if !gpu().supports_f16() {
        return;
    }
    for op in UNARY {
        // Odd sizes take the scalar kernel, multiples of 4 the vec4 one.
        for n in [1usize, 3, 17, 257, 4, 12, 1028] {
            let (lo, hi) = if positive_only(op) { (0.2, 3.0) } else { (-4.0, 4.0) };
            let (x, xd) = upload_f16(&random(n as u64, n, lo, hi), &[n]);
            f16_close(&format!("f16 {op:?} n={n}"), &x.unary(op).unwrap(), &cpu::unary(&xd, op));
        }
    }
    // Strided broadcasts, and the vec4 same / row / channel layouts.
    let cases: [(&[usize], &[usize]); 7] = [
        (&[5], &[5]),
        (&[3, 7], &[7]),
        (&[2, 3, 4, 5], &[1, 3, 1, 1]),
        (&[4, 1], &[1, 6]),
        (&[8], &[8]),
        (&[3, 8], &[8]),
        (&[2, 3, 4, 4], &[3, 1, 1]),
    ];
    for op in [Binary::Add, Binary::Sub, Binary::Mul, Binary::Div, Binary::Max, Binary::GreaterEq] {
        for (sa, sb) in cases {
            let (a, ad) = upload_f16(&random(1, sa.iter().product(), -2.0, 2.0), sa);
            let (b, bd) = upload_f16(&random(2, sb.iter().product(), 0.5, 2.0), sb);
            let (want, shape) = cpu::binary(&ad, sa, &bd, sb, op);
            let got = a.binary(&b, op).unwrap();
            assert_eq!(got.shape(), shape.as_slice());
            f16_close(&format!("f16 {op:?} {sa:?} {sb:?}"), &got, &want);
        }
    }
    // Layout copies move f16 values unchanged.
    let (x, xd) = upload_f16(&random(3, 2 * 3 * 5, -1.0, 1.0), &[2, 3, 5]);
    let t = x.transpose(0, 2).unwrap();
    assert_eq!(t.shape(), &[5, 3, 2]);
    let got = t.to_vec().unwrap();
    for (i, j, k) in (0..2).flat_map(|i| (0..3).flat_map(move |j| (0..5).map(move |k| (i, j, k)))) {
        assert_eq!(got[k * 6 + j * 2 + i], xd[i * 15 + j * 5 + k]);
    }
    let filled = Tensor::from_slice_dtype(&gpu(), &[0.0; 6], &[6], decisionnce::Dtype::F16).unwrap();
    filled.fill_(1.0 + 2f32.powi(-11)).unwrap();
    assert_eq!(filled.to_vec().unwrap(), vec![1.0; 6]);
    let mixed = upload(&[1.0; 8], &[8]).add(&upload_f16(&[1.0; 8], &[8]).0).unwrap_err().to_string();
    assert!(mixed.contains("f32") && mixed.contains("f16"), "{mixed}");
}

#[test]
fn f16_elementwise_backward_matches_finite_differences() {
    if !gpu().supports_f16() {
        return;
    }
    use decisionnce::Dtype;
    // f32 leaves through f16 maps and back: the steps are wide (f16 rounds the perturbed values
    // to 2^-11 relative), the tolerance what f16's rounding of each output leaves of the difference.
    let f16 = |t: &Tensor| t.to_dtype(Dtype::F16);
    for op in UNARY {
        let x = away_from_kinks(op);
        check_gradients(
            &format!("f16 {op:?}"),
            &[(x, vec![3, 3])],
            &|t| f16(&t[0])?.unary(op)?.to_dtype(Dtype::F32),
            0.05,
            5e-2,
        );
    }
    // A row broadcast: the row's gradient sums over rows (in f32, stored f16).
    check_gradients(
        "f16 rows * row",
        &[(random(8, 12, -1.0, 1.0), vec![3, 4]), (random(9, 4, -1.0, 1.0), vec![4])],
        &|t| f16(&t[0])?.mul(&f16(&t[1])?)?.to_dtype(Dtype::F32),
        0.25,
        3e-2,
    );
}
