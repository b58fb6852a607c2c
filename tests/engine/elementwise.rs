use crate::common::*;
use decisionnce::Tensor;
use decisionnce::ops::Unary;
use decisionnce::ops::elementwise::{Binary, cpu};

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
        for n in [1usize, 3, 17, 33, 257, 256, 70_001] {
            let (lo, hi) = if positive_only(op) { (0.2, 3.0) } else { (-4.0, 4.0) };
            let x = random(n as u64, n, lo, hi);
            let got = upload(&x, &[n]).unary(op).unwrap().to_vec().unwrap();
            assert_close(&format!("{op:?} n={n}"), &got, &cpu::unary(&x, op), 1e-5, 1e-5);
        }
    }
}

#[test]
fn unary_backward_matches_finite_differences() {
    for op in UNARY {
        // Keep clear of kinks (relu/abs at 0) so central differences are meaningful.
        let x: Vec<f32> = random(7, 9, 0.3, 2.0)
            .iter()
            .enumerate()
            .map(|(i, v)| if positive_only(op) || i % 2 == 0 { *v } else { -*v })
            .collect();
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
    let f = Tensor::full(&gpu(), &[3, 33], -2.5).unwrap();
    assert_eq!(f.to_vec().unwrap(), vec![-2.5; 99]);
    f.fill_(4.0).unwrap();
    assert_eq!(f.to_vec().unwrap(), vec![4.0; 99]);
}

#[test]
fn from_slice_checks_length() {
    let err = Tensor::from_slice(&gpu(), &[1.0, 2.0, 3.0], &[2, 2]).unwrap_err().to_string();
    assert!(err.contains("3 values") && err.contains("[2, 2]"), "{err}");
}
