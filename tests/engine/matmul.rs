use crate::common::*;
use decisionnce::ops::matmul::cpu;
use decisionnce::ops::{MatmulKernel, MatmulOptions};

fn kernels() -> Vec<MatmulKernel> {
    let g = gpu();
    [MatmulKernel::Subgroup, MatmulKernel::RegBlock, MatmulKernel::Tiled]
        .into_iter()
        .filter(|k| k.available(&g))
        .collect()
}

/// A's and B's shapes for `batch` products of [m, k] by [k, n] under `opts` (B one matrix for
/// every product when `shared_b`).
fn operand_shapes(
    batch: usize,
    m: usize,
    n: usize,
    k: usize,
    opts: MatmulOptions,
    shared_b: bool,
) -> (Vec<usize>, Vec<usize>) {
    let a_shape = if opts.trans_a { vec![batch, k, m] } else { vec![batch, m, k] };
    let b_shape = match (opts.trans_b, shared_b) {
        (true, true) => vec![n, k],
        (true, false) => vec![batch, n, k],
        (false, true) => vec![k, n],
        (false, false) => vec![batch, k, n],
    };
    (a_shape, b_shape)
}

fn check(
    batch: usize,
    m: usize,
    n: usize,
    k: usize,
    opts: MatmulOptions,
    kernel: MatmulKernel,
    shared_b: bool,
) {
    let (a_shape, b_shape) = operand_shapes(batch, m, n, k, opts, shared_b);
    let seed = (batch * 1_000_003 + m * 10_007 + n * 101 + k) as u64;
    let ad = random(seed, a_shape.iter().product(), -1.0, 1.0);
    let bd = random(seed + 1, b_shape.iter().product(), -1.0, 1.0);
    let got = upload(&ad, &a_shape).matmul_with(&upload(&bd, &b_shape), opts, kernel).unwrap();
    assert_eq!(got.shape(), &[batch, m, n]);
    let want = cpu::matmul(&ad, &bd, batch, m, n, k, opts.trans_a, opts.trans_b, shared_b);
    let tol = 1e-5 * (k as f32).sqrt() * 4.0;
    assert_close(
        &format!("{kernel:?} {batch}x{m}x{n}x{k} {opts:?} shared_b={shared_b}"),
        &got.to_vec().unwrap(),
        &want,
        tol,
        tol,
    );
}

const ALL_OPTS: [MatmulOptions; 4] = [
    MatmulOptions { trans_a: false, trans_b: false },
    MatmulOptions { trans_a: false, trans_b: true },
    MatmulOptions { trans_a: true, trans_b: false },
    MatmulOptions { trans_a: true, trans_b: true },
];

#[test]
fn awkward_shapes_every_kernel_and_transpose() {
    let shapes = [
        (1, 1, 1),
        (3, 5, 7),
        (17, 33, 9),
        (33, 17, 64),
        (64, 64, 64),
        (1, 257, 3),
        (257, 1, 33),
        (20, 36, 44),
    ];
    for kernel in kernels() {
        for opts in ALL_OPTS {
            for &(m, n, k) in &shapes {
                check(1, m, n, k, opts, kernel, false);
            }
        }
    }
}

#[test]
fn batched_and_broadcast_operands() {
    for kernel in kernels() {
        for opts in ALL_OPTS {
            check(3, 17, 12, 8, opts, kernel, false);
            check(4, 9, 33, 5, opts, kernel, true);
        }
    }
}

#[test]
fn large_square_and_tile_multiples() {
    for kernel in kernels() {
        check(1, 256, 256, 256, MatmulOptions::default(), kernel, false);
        check(1, 128, 192, 96, MatmulOptions { trans_a: false, trans_b: true }, kernel, false);
    }
    check(1, 513, 385, 257, MatmulOptions::default(), MatmulKernel::for_gpu(&gpu()), false);
}

#[test]
fn rejects_mismatched_shapes() {
    let a = upload(&[0.0; 6], &[2, 3]);
    let b = upload(&[0.0; 8], &[4, 2]);
    let err = a.matmul(&b).unwrap_err().to_string();
    assert!(err.contains("[2, 3]") && err.contains("[4, 2]"), "{err}");
    let v = upload(&[0.0; 3], &[3]);
    assert!(v.matmul(&a).is_err());
    let x = upload(&[0.0; 12], &[2, 2, 3]);
    let y = upload(&[0.0; 18], &[3, 3, 2]);
    assert!(x.matmul(&y).unwrap_err().to_string().contains("batch"));
}

#[test]
fn matmul_backward_matches_finite_differences() {
    for opts in ALL_OPTS {
        let (m, n, k) = (3, 4, 5);
        let a_shape = if opts.trans_a { vec![k, m] } else { vec![m, k] };
        let b_shape = if opts.trans_b { vec![n, k] } else { vec![k, n] };
        check_gradients(
            &format!("matmul {opts:?}"),
            &[(random(1, m * k, -1.0, 1.0), a_shape), (random(2, k * n, -1.0, 1.0), b_shape)],
            &|t| t[0].matmul_t(&t[1], opts),
            1e-2,
            2e-2,
        );
    }
    // Batched A against a shared B: B's gradient sums over the batch.
    check_gradients(
        "batched matmul",
        &[(random(3, 2 * 3 * 4, -1.0, 1.0), vec![2, 3, 4]), (random(4, 4 * 5, -1.0, 1.0), vec![4, 5])],
        &|t| t[0].matmul(&t[1]),
        1e-2,
        2e-2,
    );
    check_gradients(
        "shared A, batched transposed B",
        &[(random(5, 3 * 4, -1.0, 1.0), vec![3, 4]), (random(6, 2 * 5 * 4, -1.0, 1.0), vec![2, 5, 4])],
        &|t| t[0].matmul_t(&t[1], MatmulOptions { trans_a: false, trans_b: true }),
        1e-2,
        2e-2,
    );
}

/// An f16 matmul (f16 A, B and C, f32 accumulation) against the f64 reference on the same
/// f16-rounded inputs. Per element the error may be C's own rounding to f16 (half an ulp,
/// 2^-11 |c|) plus f32 accumulation over K terms (K 2^-23 sum|a||b|, twice the first-order
/// bound): far tighter than K * 2^-11 * sum|a||b|, which is what accumulating in f16 would need,
/// so a kernel that rounds its accumulators to f16 fails here.
fn check_f16(
    batch: usize,
    m: usize,
    n: usize,
    k: usize,
    opts: MatmulOptions,
    kernel: MatmulKernel,
    shared_b: bool,
) {
    use decisionnce::Dtype;
    let (a_shape, b_shape) = operand_shapes(batch, m, n, k, opts, shared_b);
    let seed = (batch * 1_000_003 + m * 10_007 + n * 101 + k) as u64 + 7;
    let ad = round16(random(seed, a_shape.iter().product(), -2.0, 2.0));
    let bd = round16(random(seed + 1, b_shape.iter().product(), -2.0, 2.0));
    let g = gpu();
    let a = decisionnce::Tensor::from_slice_dtype(&g, &ad, &a_shape, Dtype::F16).unwrap();
    let b = decisionnce::Tensor::from_slice_dtype(&g, &bd, &b_shape, Dtype::F16).unwrap();
    let got = a.matmul_with(&b, opts, kernel).unwrap();
    assert_eq!((got.shape(), got.dtype()), (&[batch, m, n][..], Dtype::F16));
    let got = got.to_vec().unwrap();
    let want = cpu::matmul(&ad, &bd, batch, m, n, k, opts.trans_a, opts.trans_b, shared_b);
    let abs = |v: &[f32]| -> Vec<f32> { v.iter().map(|x| x.abs()).collect() };
    let scale = cpu::matmul(&abs(&ad), &abs(&bd), batch, m, n, k, opts.trans_a, opts.trans_b, shared_b);
    for i in 0..got.len() {
        let bound = 2f32.powi(-11) * want[i].abs() + k as f32 * 2f32.powi(-23) * scale[i] + 2f32.powi(-24);
        assert!(
            (got[i] - want[i]).abs() <= bound,
            "f16 {kernel:?} {batch}x{m}x{n}x{k} {opts:?} shared_b={shared_b}: element {i} is {} but should be {} (bound {bound:e})",
            got[i],
            want[i]
        );
    }
}

#[test]
fn f16_every_kernel_transpose_and_awkward_shape() {
    if !gpu().supports_f16() {
        return;
    }
    // Odd sizes (scalar paths), multiples of 4 (the vec4 loads), a few rows (the subgroup
    // kernel's one-row-register tile) and a K long enough for accumulation error to show.
    let shapes = [(1, 1, 1), (7, 13, 5), (65, 33, 129), (12, 20, 16), (4, 64, 32), (33, 8, 260)];
    for kernel in kernels() {
        for opts in ALL_OPTS {
            for &(m, n, k) in &shapes {
                check_f16(1, m, n, k, opts, kernel, false);
            }
            check_f16(3, 17, 12, 8, opts, kernel, false);
            check_f16(4, 9, 33, 5, opts, kernel, true);
        }
    }
}

#[test]
fn f16_matmul_backward_matches_finite_differences() {
    if !gpu().supports_f16() {
        return;
    }
    use decisionnce::Dtype;
    // f32 leaves cast to f16 and the product cast back: the gradients flow through the f16
    // matmul's backward (f16 GEMMs) and the casts'. Matmul is linear, so a wide step costs no
    // truncation error and keeps f16's rounding of the perturbed inputs small beside it.
    let f16 = |t: &decisionnce::Tensor| t.to_dtype(Dtype::F16);
    for opts in ALL_OPTS {
        let (m, n, k) = (3, 4, 5);
        let a_shape = if opts.trans_a { vec![k, m] } else { vec![m, k] };
        let b_shape = if opts.trans_b { vec![n, k] } else { vec![k, n] };
        check_gradients(
            &format!("f16 matmul {opts:?}"),
            &[(random(1, m * k, -1.0, 1.0), a_shape), (random(2, k * n, -1.0, 1.0), b_shape)],
            &|t| f16(&t[0])?.matmul_t(&f16(&t[1])?, opts)?.to_dtype(Dtype::F32),
            0.25,
            3e-2,
        );
    }
    check_gradients(
        "f16 shared A, batched transposed B",
        &[(random(5, 3 * 4, -1.0, 1.0), vec![3, 4]), (random(6, 2 * 5 * 4, -1.0, 1.0), vec![2, 5, 4])],
        &|t| {
            f16(&t[0])?
                .matmul_t(&f16(&t[1])?, MatmulOptions { trans_a: false, trans_b: true })?
                .to_dtype(Dtype::F32)
        },
        0.25,
        3e-2,
    );
}

#[test]
fn matmul_refuses_mixed_dtypes() {
    let h =
        decisionnce::Tensor::from_slice_dtype(&gpu(), &[1.0; 4], &[2, 2], decisionnce::Dtype::F16).unwrap();
    let f = upload(&[1.0; 4], &[2, 2]);
    let err = h.matmul(&f).unwrap_err().to_string();
    assert!(err.contains("f16") && err.contains("f32"), "{err}");
}

/// A reduction longer than a software adapter's shader loops run in one launch (lavapipe ends an
/// invocation's loops after ~65535 iterations: a 1 x 270000 x 1 product of ones came out as
/// 262140) is split there and still exact: every layout, every kernel family, small integers so
/// the sums are exact in f32; a long batched product (which is not split) is refused, not cut.
#[test]
fn reductions_longer_than_one_software_launch_are_exact() {
    let g = gpu();
    let (m, n, k) = (3, 2, 270_001);
    let a: Vec<f32> = random(11, m * k, 0.0, 3.0).iter().map(|v| v.floor()).collect();
    let b: Vec<f32> = random(12, k * n, 0.0, 3.0).iter().map(|v| v.floor()).collect();
    for kernel in kernels() {
        for (trans_a, trans_b) in [(false, false), (true, false), (false, true), (true, true)] {
            let ashape = if trans_a { [k, m] } else { [m, k] };
            let bshape = if trans_b { [n, k] } else { [k, n] };
            let want = cpu::matmul(&a, &b, 1, m, n, k, trans_a, trans_b, false);
            let c = upload(&a, &ashape)
                .matmul_with(&upload(&b, &bshape), MatmulOptions { trans_a, trans_b }, kernel)
                .unwrap()
                .to_vec()
                .unwrap();
            assert_eq!(c, want, "{kernel:?} ta {trans_a} tb {trans_b}");
        }
    }
    if g.is_software() {
        let a = upload(&vec![1.0; 2 * k], &[2, 1, k]);
        let b = upload(&vec![1.0; 2 * k], &[2, k, 1]);
        let err = a.matmul(&b).unwrap_err().to_string();
        assert!(err.contains("longer than one launch"), "{err}");
    }
}
