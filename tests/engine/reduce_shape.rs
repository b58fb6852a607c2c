use crate::common::*;
use decisionnce::ops::{reduce, shape};
use decisionnce::{Dtype, Tensor};

#[test]
fn sum_and_mean_over_each_axis() {
    for dims in [
        vec![1usize],
        vec![257],
        vec![3, 17],
        vec![2, 33, 5],
        vec![4, 1, 3, 65],
        vec![2, 1025, 3],
        vec![70_001],
        // Inner sizes in fours (four columns a thread), one pass and several on every adapter.
        vec![3, 640, 8],
        vec![2, 1030, 4],
        vec![5, 7, 12],
    ] {
        let n: usize = dims.iter().product();
        let x = random(n as u64, n, -1.0, 1.0);
        let t = upload(&x, &dims);
        for axis in 0..dims.len() {
            let outer: usize = dims[..axis].iter().product();
            let inner: usize = dims[axis + 1..].iter().product();
            let want = reduce::cpu::sum_axis(&x, outer, dims[axis], inner);
            let got = t.sum(axis as isize, false).unwrap();
            let mut expect_shape = dims.clone();
            expect_shape.remove(axis);
            assert_eq!(got.shape(), expect_shape.as_slice());
            let tol = 1e-6 * (dims[axis] as f32).sqrt() * 4.0;
            assert_close(&format!("sum {dims:?} axis {axis}"), &got.to_vec().unwrap(), &want, tol, tol);
            let mean: Vec<f32> = want.iter().map(|v| v / dims[axis] as f32).collect();
            let got = t.mean(axis as isize, true).unwrap();
            assert_eq!(got.shape()[axis], 1);
            assert_close(&format!("mean {dims:?} axis {axis}"), &got.to_vec().unwrap(), &mean, tol, tol);
        }
    }
}

#[test]
fn full_sum_of_a_large_tensor() {
    let n = 1 << 20;
    let x = random(3, n, -1.0, 1.0);
    let want: f64 = x.iter().map(|&v| v as f64).sum();
    let got = upload(&x, &[n]).sum_all().unwrap().item().unwrap();
    assert!((got as f64 - want).abs() < 1e-2, "{got} vs {want}");
    let mean = upload(&x, &[1024, 1024]).mean_all().unwrap().item().unwrap();
    assert!((mean as f64 - want / n as f64).abs() < 1e-6);
}

#[test]
fn reductions_backward() {
    check_gradients(
        "sum axis 1",
        &[(random(1, 24, -1.0, 1.0), vec![2, 3, 4])],
        &|t| t[0].sum(1, false),
        1e-2,
        1e-2,
    );
    check_gradients(
        "mean axis -1",
        &[(random(2, 24, -1.0, 1.0), vec![2, 3, 4])],
        &|t| t[0].mean(-1, true),
        1e-2,
        1e-2,
    );
    check_gradients("sum all", &[(random(3, 7, -1.0, 1.0), vec![7])], &|t| t[0].sum_all(), 1e-2, 1e-2);
}

#[test]
fn permute_transpose_expand() {
    let dims = [2usize, 3, 5, 7];
    let x = random(4, 210, -1.0, 1.0);
    let t = upload(&x, &dims);
    for perm in [[0, 1, 2, 3], [3, 2, 1, 0], [0, 2, 1, 3], [1, 3, 0, 2]] {
        let got = t.permute(&perm).unwrap();
        assert_eq!(got.shape(), perm.iter().map(|&p| dims[p]).collect::<Vec<_>>().as_slice());
        assert_eq!(got.to_vec().unwrap(), shape::cpu::permute(&x, &dims, &perm), "perm {perm:?}");
    }
    let m = random(5, 33 * 17, -1.0, 1.0);
    let tt = upload(&m, &[33, 17]).transpose(0, 1).unwrap().to_vec().unwrap();
    assert_eq!(tt, shape::cpu::permute(&m, &[33, 17], &[1, 0]));
    let e = upload(&[1.0, 2.0, 3.0], &[3, 1]).expand(&[2, 3, 4]).unwrap().to_vec().unwrap();
    let want: Vec<f32> = (0..24).map(|i| ((i / 4) % 3 + 1) as f32).collect();
    assert_eq!(e, want);
    // An innermost dimension kept and a multiple of 4 (a head split and merge, a broadcast over
    // rows): the vec4 copy; moved or broadcast itself: the scalar one. In f16 too.
    let g = gpu();
    for dtype in [Dtype::F32, Dtype::F16].into_iter().filter(|&d| d == Dtype::F32 || g.supports_f16()) {
        let dims4 = [3usize, 5, 4, 12];
        let x4 = random(6, 720, -1.0, 1.0);
        let want_x4: Vec<f32> = if dtype == Dtype::F16 { round16(x4.clone()) } else { x4.clone() };
        let t4 = Tensor::from_slice_dtype(&g, &x4, &dims4, dtype).unwrap();
        for perm in [[0, 2, 1, 3], [2, 0, 1, 3], [1, 2, 3, 0], [0, 1, 3, 2]] {
            let got = t4.permute(&perm).unwrap().to_vec().unwrap();
            assert_eq!(got, shape::cpu::permute(&want_x4, &dims4, &perm), "{dtype} perm {perm:?}");
        }
        let row =
            Tensor::from_slice_dtype(&g, &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0], &[1, 8], dtype).unwrap();
        let rows = row.expand(&[3, 8]).unwrap().to_vec().unwrap();
        assert_eq!(rows, (0..24).map(|i| (i % 8 + 1) as f32).collect::<Vec<_>>(), "{dtype} expand rows");
    }
    assert!(t.permute(&[0, 1, 1, 2]).is_err());
    assert!(t.transpose(0, 4).is_err());
    assert!(upload(&[1.0, 2.0], &[2]).expand(&[3]).is_err());
    assert!(t.reshape(&[7, 30]).is_ok() && t.reshape(&[7, 31]).is_err());
}

#[test]
fn layout_ops_backward() {
    check_gradients(
        "permute",
        &[(random(6, 24, -1.0, 1.0), vec![2, 3, 4])],
        &|t| t[0].permute(&[2, 0, 1]),
        1e-2,
        1e-2,
    );
    check_gradients(
        "expand",
        &[(random(7, 3, -1.0, 1.0), vec![3, 1])],
        &|t| t[0].expand(&[2, 3, 4]),
        1e-2,
        1e-2,
    );
    check_gradients(
        "reshape",
        &[(random(8, 6, -1.0, 1.0), vec![2, 3])],
        &|t| t[0].reshape(&[3, 2]),
        1e-2,
        1e-2,
    );
    check_gradients(
        "sum_to_shape",
        &[(random(9, 2 * 3 * 4, -1.0, 1.0), vec![2, 3, 4])],
        &|t| t[0].sum_to_shape(&[3, 1]),
        1e-2,
        1e-2,
    );
}
