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

fn check(
    batch: usize,
    m: usize,
    n: usize,
    k: usize,
    opts: MatmulOptions,
    kernel: MatmulKernel,
    shared_b: bool,
) {
    let a_shape = if opts.trans_a { vec![batch, k, m] } else { vec![batch, m, k] };
    let b_shape: Vec<usize> = match (opts.trans_b, shared_b) {
        (true, true) => vec![n, k],
        (true, false) => vec![batch, n, k],
        (false, true) => vec![k, n],
        (false, false) => vec![batch, k, n],
    };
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
