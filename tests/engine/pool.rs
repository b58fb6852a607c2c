use crate::common::*;
use decisionnce::Tensor;
use decisionnce::ops::pool;

/// Odd sizes, dropped edges, batch 1 and 3; 2x2 pools over rows of a multiple of 4 (the pair
/// kernels) in [3, 2, 8, 8], [1, 3, 4, 4], [2, 3, 7, 12] and [3, 7, 5, 4] (a dropped bottom row);
/// many planes of one window or pair a row ([5, 40, 4, 4], [2, 9, 2, 2]: many rows to a
/// workgroup); rows wider than a workgroup ([1, 2, 4, 520] pairs, [1, 1, 3, 200] windows).
const POOLS: [([usize; 4], usize); 16] = [
    ([1, 3, 4, 4], 2),
    ([2, 3, 7, 12], 2),
    ([1, 1, 1, 1], 1),
    ([2, 3, 7, 7], 2),
    ([1, 5, 6, 9], 3),
    ([3, 2, 8, 8], 2),
    ([1, 4, 5, 5], 5),
    ([2, 3, 17, 33], 4),
    ([1, 2, 3, 4], 1),
    ([2, 70, 9, 11], 2),
    ([3, 7, 5, 4], 2),
    ([5, 40, 4, 4], 2),
    ([2, 9, 2, 2], 2),
    ([1, 2, 4, 520], 2),
    ([1, 1, 3, 200], 3),
    ([4, 33, 6, 6], 3),
];

#[test]
fn avg_pool_forward_and_backward_match_reference() {
    let g = gpu();
    for (i, (shape, k)) in POOLS.into_iter().enumerate() {
        let xd = random(i as u64, shape.iter().product(), -1.0, 1.0);
        let x = Tensor::parameter(&g, &xd, &shape).unwrap();
        let y = x.avg_pool2d(k).unwrap();
        assert_eq!(y.shape(), &[shape[0], shape[1], shape[2] / k, shape[3] / k]);
        let what = format!("{shape:?} k{k}");
        assert_close(&what, &y.to_vec().unwrap(), &pool::cpu::avg_pool2d(&xd, shape, k), 1e-6, 1e-5);
        let gd = random(100 + i as u64, y.numel(), -1.0, 1.0);
        y.backward_with(&upload(&gd, y.shape())).unwrap();
        let want = pool::cpu::avg_pool2d_backward(&gd, shape, k);
        assert_close(&format!("{what} backward"), &x.grad().unwrap().to_vec().unwrap(), &want, 1e-6, 1e-5);
    }
}

#[test]
fn avg_pool_and_spatial_mean_gradients_match_finite_differences() {
    for shape in [vec![2, 1, 5, 7], vec![2, 1, 5, 8]] {
        check_gradients(
            &format!("avg_pool2d {shape:?}"),
            &[(random(1, shape.iter().product(), -1.0, 1.0), shape)],
            &|t| t[0].avg_pool2d(2),
            1e-2,
            1e-2,
        );
    }
    check_gradients(
        "spatial_mean",
        &[(random(2, 60, -1.0, 1.0), vec![2, 3, 5, 2])],
        &|t| t[0].spatial_mean(),
        1e-2,
        1e-2,
    );
}

#[test]
fn spatial_mean_matches_reference() {
    for shape in [[1, 1, 1, 1], [2, 3, 7, 7], [3, 5, 1, 9], [2, 33, 4, 5]] {
        let xd = random(7, shape.iter().product(), -1.0, 1.0);
        let got = upload(&xd, &shape).spatial_mean().unwrap();
        assert_eq!(got.shape(), &[shape[0], shape[1]]);
        assert_close(
            &format!("{shape:?}"),
            &got.to_vec().unwrap(),
            &pool::cpu::spatial_mean(&xd, shape),
            1e-6,
            1e-5,
        );
    }
}

#[test]
fn bad_arguments_are_errors() {
    let x = upload(&[0.0; 2 * 3 * 4 * 4], &[2, 3, 4, 4]);
    assert!(x.avg_pool2d(0).is_err());
    assert!(x.avg_pool2d(5).is_err());
    assert!(x.reshape(&[6, 4, 4]).unwrap().avg_pool2d(2).is_err());
    assert!(x.reshape(&[6, 16]).unwrap().spatial_mean().is_err());
    let y = upload(&[0.0; 2 * 2 * 4 * 4], &[2, 2, 4, 4]);
    assert!(Tensor::cat(&[&x, &y], 0).is_err(), "sizes differ outside the axis");
    assert!(Tensor::cat(&[&x, &y], 1).is_ok());
    assert!(Tensor::cat(&[], 0).is_err());
    assert!(Tensor::cat(&[&x], 4).is_err());
    assert!(x.narrow(1, 2, 2).is_err());
    assert!(x.narrow(1, 1, 2).is_ok());
}

/// The attention pool's tokens in one pass equal the reference forward, and their gradients
/// the reference's (dx spreads the mean token's gradient over the plane; dpos sums over the
/// batch), on a 1x1 map, one channel, odd maps and more planes than a workgroup row.
#[test]
fn pool_tokens_match_reference_forward_and_backward() {
    for shape in [[1, 1, 1, 1], [3, 5, 1, 1], [2, 7, 3, 5], [1, 1, 4, 4], [5, 300, 2, 3]] {
        let [n, c, h, w] = shape;
        let (hw, l) = (h * w, h * w + 1);
        let what = format!("{shape:?}");
        let xd = random(11, n * c * hw, -1.0, 1.0);
        let pd = random(12, l * c, -1.0, 1.0);
        let gd = random(13, n * l * c, -1.0, 1.0);
        let x = Tensor::parameter(&gpu(), &xd, &shape).unwrap();
        let pos = Tensor::parameter(&gpu(), &pd, &[l, c]).unwrap();
        let seq = x.pool_tokens(&pos).unwrap();
        assert_eq!(seq.shape(), &[n, l, c], "{what}");
        assert_close(&what, &seq.to_vec().unwrap(), &pool::cpu::pool_tokens(&xd, &pd, shape), 1e-6, 1e-5);
        seq.mul(&upload(&gd, &[n, l, c])).unwrap().sum_all().unwrap().backward().unwrap();
        let mut dx = vec![0.0f32; n * c * hw];
        let mut dpos = vec![0.0f32; l * c];
        for b in 0..n {
            for ch in 0..c {
                let g0 = gd[b * l * c + ch];
                dpos[ch] += g0;
                for i in 0..hw {
                    let g = gd[(b * l + 1 + i) * c + ch];
                    dx[(b * c + ch) * hw + i] = g + g0 / hw as f32;
                    dpos[(1 + i) * c + ch] += g;
                }
            }
        }
        assert_close(&format!("{what} dx"), &x.grad().unwrap().to_vec().unwrap(), &dx, 1e-6, 1e-5);
        assert_close(&format!("{what} dpos"), &pos.grad().unwrap().to_vec().unwrap(), &dpos, 1e-5, 1e-5);
    }
}

#[test]
fn pool_tokens_gradients_match_finite_differences() {
    check_gradients(
        "pool_tokens",
        &[
            (random(21, 2 * 3 * 2 * 3, -1.0, 1.0), vec![2, 3, 2, 3]),
            (random(22, 7 * 3, -1.0, 1.0), vec![7, 3]),
        ],
        &|t| t[0].pool_tokens(&t[1]),
        1e-2,
        1e-2,
    );
}

#[test]
fn pool_tokens_refuse_positions_of_another_shape() {
    let x = upload(&[0.0; 2 * 3 * 2 * 2], &[2, 3, 2, 2]);
    assert!(x.pool_tokens(&upload(&[0.0; 4 * 3], &[4, 3])).is_err(), "4 positions for a 2x2 map");
    assert!(x.pool_tokens(&upload(&[0.0; 5 * 2], &[5, 2])).is_err(), "2 channels for 3");
    assert!(upload(&[0.0; 6], &[2, 3]).pool_tokens(&upload(&[0.0; 6], &[2, 3])).is_err(), "rank 2 input");
}

fn f16_data(seed: u64, n: usize) -> Vec<f32> {
    round16(random(seed, n, -1.0, 1.0))
}

fn abs(v: &[f32]) -> Vec<f32> {
    v.iter().map(|x| x.abs()).collect()
}

fn half(d: &[f32], s: &[usize]) -> Tensor {
    Tensor::from_slice_dtype(&gpu(), d, s, decisionnce::Dtype::F16).unwrap()
}

/// f16 average pooling, the spatial mean and the attention pool's tokens, forward and backward,
/// on the f32 tests' shapes (odd sizes, batch 1 and 3, dropped edges): f16 in, f16 out, f32
/// arithmetic.
#[test]
fn f16_pooling_matches_reference_forward_and_backward() {
    if !gpu().supports_f16() {
        eprintln!("{}: no SHADER_F16, f16 pooling not checked", gpu().adapter_description());
        return;
    }
    for (i, (shape, k)) in POOLS.into_iter().enumerate() {
        let what = format!("f16 {shape:?} k{k}");
        let xd = f16_data(200 + i as u64, shape.iter().product());
        let x = half(&xd, &shape).requires_grad_();
        let y = x.avg_pool2d(k).unwrap();
        let want = pool::cpu::avg_pool2d(&xd, shape, k);
        assert_f16_close(&what, &y, &want, &pool::cpu::avg_pool2d(&abs(&xd), shape, k), k * k + 1);
        let gd = f16_data(300 + i as u64, y.numel());
        y.backward_with(&half(&gd, y.shape())).unwrap();
        let want = pool::cpu::avg_pool2d_backward(&gd, shape, k);
        assert_f16_close(&format!("{what} backward"), &x.grad().unwrap(), &want, &abs(&want), 2);
    }
    for (i, shape) in
        [[1, 1, 1, 1], [2, 3, 7, 7], [3, 5, 1, 9], [1, 33, 4, 5], [3, 3, 17, 9]].into_iter().enumerate()
    {
        let [n, c, h, w] = shape;
        let what = format!("f16 spatial_mean {shape:?}");
        let xd = f16_data(400 + i as u64, shape.iter().product());
        let x = half(&xd, &shape).requires_grad_();
        let y = x.spatial_mean().unwrap();
        assert_eq!(y.shape(), &[n, c], "{what}");
        let want = pool::cpu::spatial_mean(&xd, shape);
        assert_f16_close(&what, &y, &want, &pool::cpu::spatial_mean(&abs(&xd), shape), h * w + 1);
        let gd = f16_data(500 + i as u64, n * c);
        y.backward_with(&half(&gd, &[n, c])).unwrap();
        let want: Vec<f32> = (0..n * c * h * w).map(|e| gd[e / (h * w)] / (h * w) as f32).collect();
        assert_f16_close(&format!("{what} backward"), &x.grad().unwrap(), &want, &abs(&want), 2);
    }
}

/// f16 tokens with the positional embedding in f32 (its gradient f32) or in f16 (widened; its
/// gradient f16).
#[test]
fn f16_pool_tokens_match_reference_forward_and_backward() {
    use decisionnce::Dtype;
    if !gpu().supports_f16() {
        eprintln!("{}: no SHADER_F16, f16 pooling not checked", gpu().adapter_description());
        return;
    }
    for (i, shape) in
        [[1, 1, 1, 1], [3, 5, 1, 1], [2, 7, 3, 5], [1, 3, 4, 4], [3, 70, 3, 3]].into_iter().enumerate()
    {
        let [n, c, h, w] = shape;
        let (hw, l) = (h * w, h * w + 1);
        let seed = 600 + 10 * i as u64;
        let xd = f16_data(seed, n * c * hw);
        let pd = f16_data(seed + 1, l * c);
        let gd = f16_data(seed + 2, n * l * c);
        for pos_dtype in [Dtype::F32, Dtype::F16] {
            let what = format!("f16 pool_tokens {shape:?} pos {pos_dtype}");
            let x = half(&xd, &shape).requires_grad_();
            let pos = Tensor::from_slice_dtype(&gpu(), &pd, &[l, c], pos_dtype).unwrap().requires_grad_();
            let seq = x.pool_tokens(&pos).unwrap();
            assert_eq!(seq.shape(), &[n, l, c], "{what}");
            let want = pool::cpu::pool_tokens(&xd, &pd, shape);
            let scale = pool::cpu::pool_tokens(&abs(&xd), &abs(&pd), shape);
            assert_f16_close(&what, &seq, &want, &scale, hw + 2);
            seq.backward_with(&half(&gd, &[n, l, c])).unwrap();
            let (mut dx, mut dx_scale) = (vec![0.0f32; n * c * hw], vec![0.0f32; n * c * hw]);
            let (mut dpos, mut dpos_scale) = (vec![0.0f64; l * c], vec![0.0f32; l * c]);
            for b in 0..n {
                for ch in 0..c {
                    let g0 = gd[b * l * c + ch];
                    dpos[ch] += g0 as f64;
                    dpos_scale[ch] += g0.abs();
                    for t in 0..hw {
                        let g = gd[(b * l + 1 + t) * c + ch];
                        dx[(b * c + ch) * hw + t] = (g as f64 + g0 as f64 / hw as f64) as f32;
                        dx_scale[(b * c + ch) * hw + t] = g.abs() + g0.abs() / hw as f32;
                        dpos[(1 + t) * c + ch] += g as f64;
                        dpos_scale[(1 + t) * c + ch] += g.abs();
                    }
                }
            }
            assert_f16_close(&format!("{what} dx"), &x.grad().unwrap(), &dx, &dx_scale, 3);
            let dpos: Vec<f32> = dpos.into_iter().map(|v| v as f32).collect();
            let got = pos.grad().unwrap();
            assert_eq!(got.dtype(), pos_dtype, "{what} dpos");
            if pos_dtype == Dtype::F16 {
                assert_f16_close(&format!("{what} dpos"), &got, &dpos, &dpos_scale, n + 1);
            } else {
                assert_close(&format!("{what} dpos"), &got.to_vec().unwrap(), &dpos, 1e-6, n as f32 * 2e-7);
            }
        }
    }
}
