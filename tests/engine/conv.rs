use crate::common::*;
use decisionnce::ops::conv2d::{Conv2dGeometry, cpu};
use decisionnce::ops::{Conv2dKernel, Conv2dOptions};

fn kernels() -> Vec<Conv2dKernel> {
    let g = gpu();
    [Conv2dKernel::Subgroup, Conv2dKernel::Tiled].into_iter().filter(|k| k.available(&g)).collect()
}

/// (batch, cin, cout, h, w, kh, kw, stride, pad, bias)
type Case = (usize, usize, usize, usize, usize, usize, usize, usize, usize, bool);

const CASES: [Case; 17] = [
    (1, 1, 1, 1, 1, 1, 1, 1, 0, false),
    (1, 3, 5, 7, 7, 3, 3, 1, 1, true),
    (2, 5, 17, 9, 8, 3, 3, 2, 1, false),
    (3, 4, 33, 6, 6, 1, 1, 1, 0, true),
    (1, 17, 9, 5, 7, 3, 3, 2, 0, true),
    (2, 3, 8, 13, 13, 3, 3, 2, 1, false),
    (1, 6, 7, 4, 5, 2, 3, 1, 1, true),
    (2, 9, 6, 7, 9, 1, 1, 2, 0, false),
    (1, 33, 40, 11, 11, 3, 3, 1, 1, true),
    // Long reductions over positions with few outputs: backward-weight splits its K.
    (4, 3, 5, 24, 24, 3, 3, 1, 1, true),
    // 1x1s on maps of 64 positions and more: few channels written stay on the implicit GEMM
    // (on the subgroup kernels), more take the matmul in the forward and the data gradient.
    (2, 2, 3, 33, 17, 1, 1, 1, 0, false),
    (2, 10, 12, 8, 9, 1, 1, 1, 0, false),
    // A 7x7 stride-2 stem with 4 output channels (a 4-row tile), and 4 channels in and out.
    (3, 3, 4, 15, 14, 7, 7, 2, 3, true),
    (1, 4, 4, 9, 10, 3, 3, 1, 1, false),
    // 12 channels in, 14 out (two-register tiles of 16 rows in every pass), several column tiles.
    (2, 12, 14, 10, 11, 3, 3, 1, 1, true),
    // 1x1s on maps of whole fours too small for the matmul: a lane's 4 positions are loaded and
    // stored as vec4s (on a 2x2 map they span its two rows).
    (2, 13, 7, 4, 4, 1, 1, 1, 0, true),
    (3, 6, 5, 2, 2, 1, 1, 1, 0, false),
];

fn geometry(c: &Case) -> (Conv2dGeometry, Conv2dOptions) {
    let &(n, cin, cout, h, w, kh, kw, stride, pad, _) = c;
    let opts = Conv2dOptions::new(stride, pad);
    (Conv2dGeometry::new(&[n, cin, h, w], &[cout, cin, kh, kw], None, opts).unwrap(), opts)
}

#[test]
fn forward_and_backward_match_reference_every_kernel() {
    for kernel in kernels() {
        for (i, c) in CASES.iter().enumerate() {
            let (g, opts) = geometry(c);
            let seed = 100 * i as u64;
            let xd = random(seed, g.batch * g.cin * g.h * g.w, -1.0, 1.0);
            let wd = random(seed + 1, g.cout * g.cin * g.kh * g.kw, -1.0, 1.0);
            let bd = random(seed + 2, g.cout, -1.0, 1.0);
            let gd = random(seed + 3, g.batch * g.cout * g.oh * g.ow, -1.0, 1.0);
            let gpu = gpu();
            let x = decisionnce::Tensor::parameter(&gpu, &xd, &[g.batch, g.cin, g.h, g.w]).unwrap();
            let w = decisionnce::Tensor::parameter(&gpu, &wd, &[g.cout, g.cin, g.kh, g.kw]).unwrap();
            let b = decisionnce::Tensor::parameter(&gpu, &bd, &[g.cout]).unwrap();
            let bias = c.9.then_some(&b);
            let y = x.conv2d_with(&w, bias, opts, kernel).unwrap();
            assert_eq!(y.shape(), &g.out_shape());
            let what = format!("{kernel:?} {c:?}");
            let tol = 1e-5 * ((g.cin * g.kh * g.kw) as f32).sqrt() * 4.0;
            let want = cpu::forward(&xd, &wd, c.9.then_some(bd.as_slice()), &g);
            assert_close(&format!("{what} forward"), &y.to_vec().unwrap(), &want, tol, tol);
            y.backward_with(&upload(&gd, y.shape())).unwrap();
            let tol = 1e-5 * ((g.batch * g.oh * g.ow * g.cout) as f32).sqrt() * 4.0;
            assert_close(
                &format!("{what} dX"),
                &x.grad().unwrap().to_vec().unwrap(),
                &cpu::backward_data(&gd, &wd, &g),
                tol,
                tol,
            );
            assert_close(
                &format!("{what} dW"),
                &w.grad().unwrap().to_vec().unwrap(),
                &cpu::backward_weight(&gd, &xd, &g),
                tol,
                tol,
            );
            if c.9 {
                assert_close(
                    &format!("{what} dB"),
                    &b.grad().unwrap().to_vec().unwrap(),
                    &cpu::backward_bias(&gd, &g),
                    tol,
                    tol,
                );
            } else {
                assert!(b.grad().is_none());
            }
        }
    }
}

#[test]
fn gradients_match_finite_differences() {
    // (shape, kernel, stride, pad): 3x3 stride 2 padded on an odd input, 1x1 unpadded (the
    // pointwise weight gradient), and a 7x7 stride-2 stem of 4 channels in three images.
    let cases = [
        ([2, 3, 5, 5], [4, 3, 3, 3], 2, 1),
        ([1, 5, 3, 4], [3, 5, 1, 1], 1, 0),
        ([3, 4, 5, 3], [4, 4, 1, 1], 1, 0),
        ([3, 3, 9, 8], [4, 3, 7, 7], 2, 3),
    ];
    for kernel in kernels() {
        for (i, (xs, ws, stride, pad)) in cases.into_iter().enumerate() {
            let xd = random(10 + i as u64, xs.iter().product(), -1.0, 1.0);
            let wd = random(20 + i as u64, ws.iter().product(), -1.0, 1.0);
            let bd = random(30 + i as u64, ws[0], -1.0, 1.0);
            check_gradients(
                &format!("conv2d {kernel:?} {xs:?} {ws:?} s{stride} p{pad}"),
                &[(xd, xs.to_vec()), (wd, ws.to_vec()), (bd, vec![ws[0]])],
                &|t| t[0].conv2d_with(&t[1], Some(&t[2]), Conv2dOptions::new(stride, pad), kernel),
                1e-2,
                2e-2,
            );
        }
    }
}

#[test]
fn frozen_input_or_frozen_weight_gets_only_the_gradients_it_needs() {
    let gpu = gpu();
    let x = upload(&random(1, 2 * 3 * 4 * 4, -1.0, 1.0), &[2, 3, 4, 4]);
    let w = decisionnce::Tensor::parameter(&gpu, &random(2, 5 * 3 * 9, -1.0, 1.0), &[5, 3, 3, 3]).unwrap();
    let y = x.conv2d(&w, None, Conv2dOptions::new(1, 1)).unwrap();
    y.sum_all().unwrap().backward().unwrap();
    assert_eq!(w.grad().unwrap().shape(), &[5, 3, 3, 3]);
    let x =
        decisionnce::Tensor::parameter(&gpu, &random(3, 2 * 3 * 4 * 4, -1.0, 1.0), &[2, 3, 4, 4]).unwrap();
    let w = upload(&random(4, 5 * 3 * 9, -1.0, 1.0), &[5, 3, 3, 3]);
    let y = x.conv2d(&w, None, Conv2dOptions::new(2, 0)).unwrap();
    assert_eq!(y.shape(), &[2, 5, 1, 1]);
    y.sum_all().unwrap().backward().unwrap();
    assert_eq!(x.grad().unwrap().shape(), &[2, 3, 4, 4]);
}

#[test]
fn bad_shapes_are_errors() {
    let x = upload(&[0.0; 2 * 3 * 4 * 4], &[2, 3, 4, 4]);
    let w = upload(&[0.0; 5 * 2 * 9], &[5, 2, 3, 3]);
    assert!(x.conv2d(&w, None, Conv2dOptions::default()).is_err(), "channel mismatch");
    let w = upload(&[0.0; 5 * 3 * 25], &[5, 3, 5, 5]);
    assert!(x.conv2d(&w, None, Conv2dOptions::default()).is_err(), "kernel larger than the input");
    assert!(x.conv2d(&w, None, Conv2dOptions::new(0, 2)).is_err(), "stride 0");
    let b = upload(&[0.0; 4], &[4]);
    assert!(x.conv2d(&w, Some(&b), Conv2dOptions::new(1, 2)).is_err(), "bias length");
    assert!(x.reshape(&[6, 4, 4]).unwrap().conv2d(&w, None, Conv2dOptions::new(1, 2)).is_err(), "rank");
}

/// CPU composition of the references for the bottleneck test.
mod block_cpu {
    use decisionnce::ops::batchnorm::cpu as bn;
    use decisionnce::ops::conv2d::{Conv2dGeometry, cpu as conv};
    use decisionnce::ops::pool::cpu as pool;

    pub struct Bn {
        pub weight: Vec<f32>,
        pub bias: Vec<f32>,
    }

    pub struct Saved {
        x: Vec<f32>,
        shape: [usize; 4],
        mean: Vec<f64>,
        var: Vec<f64>,
    }

    pub fn geometry(x: [usize; 4], cout: usize, k: usize, pad: usize) -> Conv2dGeometry {
        let opts = decisionnce::ops::Conv2dOptions::new(1, pad);
        Conv2dGeometry::new(&x, &[cout, x[1], k, k], None, opts).unwrap()
    }

    pub fn bn_forward(x: &[f32], shape: [usize; 4], p: &Bn) -> (Vec<f32>, Saved) {
        let (n, c, hw) = (shape[0], shape[1], shape[2] * shape[3]);
        let (mean, var) = bn::moments(x, n, c, hw);
        let y = bn::normalize(x, n, c, hw, &mean, &var, &p.weight, &p.bias, 1e-5);
        (y, Saved { x: x.to_vec(), shape, mean, var })
    }

    /// (dx, dweight, dbias)
    pub fn bn_backward(gy: &[f32], s: &Saved, p: &Bn) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let (n, c, hw) = (s.shape[0], s.shape[1], s.shape[2] * s.shape[3]);
        bn::backward(&s.x, gy, n, c, hw, &s.mean, &s.var, &p.weight, 1e-5, true)
    }

    pub fn relu(x: &[f32]) -> Vec<f32> {
        x.iter().map(|v| v.max(0.0)).collect()
    }

    pub fn relu_backward(gy: &[f32], pre: &[f32]) -> Vec<f32> {
        gy.iter().zip(pre).map(|(g, x)| if *x > 0.0 { *g } else { 0.0 }).collect()
    }

    pub use conv::{backward_data, backward_weight, forward as conv_forward};
    pub use pool::{avg_pool2d, avg_pool2d_backward};
}

#[test]
fn clip_bottleneck_block_forward_and_backward_match_cpu_composition() {
    use block_cpu::*;
    use decisionnce::Tensor;
    use decisionnce::ops::BatchNormOptions;
    // CLIP's Bottleneck(inplanes 8, planes 4, stride 2): expansion 4, so 16 output channels and
    // a downsample branch AvgPool2d(2) -> conv1x1 -> bn.
    let (n, cin, planes, hw, stride) = (2usize, 8usize, 4usize, 6usize, 2usize);
    let cout = 4 * planes;
    let g = gpu();
    let xs = [n, cin, hw, hw];
    let xd = random(1, xs.iter().product(), -1.0, 1.0);
    let w_shapes = [[planes, cin, 1, 1], [planes, planes, 3, 3], [cout, planes, 1, 1], [cout, cin, 1, 1]];
    let w_data: Vec<Vec<f32>> = w_shapes
        .iter()
        .enumerate()
        .map(|(i, s)| random(10 + i as u64, s.iter().product(), -0.5, 0.5))
        .collect();
    let bn_channels = [planes, planes, cout, cout];
    let bns: Vec<Bn> = bn_channels
        .iter()
        .enumerate()
        .map(|(i, &c)| Bn {
            weight: random(20 + i as u64, c, 0.5, 1.5),
            bias: random(30 + i as u64, c, -0.5, 0.5),
        })
        .collect();

    // Engine.
    let x = Tensor::parameter(&g, &xd, &xs).unwrap();
    let ws: Vec<Tensor> =
        w_data.iter().zip(&w_shapes).map(|(d, s)| Tensor::parameter(&g, d, s).unwrap()).collect();
    let bn_params: Vec<(Tensor, Tensor)> = bns
        .iter()
        .zip(bn_channels)
        .map(|(b, c)| {
            (Tensor::parameter(&g, &b.weight, &[c]).unwrap(), Tensor::parameter(&g, &b.bias, &[c]).unwrap())
        })
        .collect();
    let running: Vec<(Tensor, Tensor)> =
        bn_channels.iter().map(|&c| (upload(&vec![0.0; c], &[c]), upload(&vec![1.0; c], &[c]))).collect();
    let bn = |t: &Tensor, i: usize| {
        let (w, b) = &bn_params[i];
        t.batch_norm(w, b, Some((&running[i].0, &running[i].1)), BatchNormOptions::default()).unwrap()
    };
    let conv = |t: &Tensor, i: usize, pad: usize| t.conv2d(&ws[i], None, Conv2dOptions::new(1, pad)).unwrap();
    let out1 = bn(&conv(&x, 0, 0), 0).relu().unwrap();
    let out2 = bn(&conv(&out1, 1, 1), 1).relu().unwrap();
    let main = bn(&conv(&out2.avg_pool2d(stride).unwrap(), 2, 0), 2);
    let identity = bn(&conv(&x.avg_pool2d(stride).unwrap(), 3, 0), 3);
    let y = main.add(&identity).unwrap().relu().unwrap();
    let ys = [n, cout, hw / stride, hw / stride];
    assert_eq!(y.shape(), &ys);
    let gyd = random(2, ys.iter().product(), -1.0, 1.0);
    y.backward_with(&upload(&gyd, &ys)).unwrap();

    // CPU composition of the references, forward...
    let s1 = [n, planes, hw, hw];
    let s2 = [n, planes, hw / stride, hw / stride];
    let sd = [n, cin, hw / stride, hw / stride];
    let (g1, g2, g3, gd) = (
        geometry(xs, planes, 1, 0),
        geometry(s1, planes, 3, 1),
        geometry(s2, cout, 1, 0),
        geometry(sd, cout, 1, 0),
    );
    let c1 = conv_forward(&xd, &w_data[0], None, &g1);
    let (b1, sv1) = bn_forward(&c1, s1, &bns[0]);
    let r1 = relu(&b1);
    let c2 = conv_forward(&r1, &w_data[1], None, &g2);
    let (b2, sv2) = bn_forward(&c2, s1, &bns[1]);
    let r2 = relu(&b2);
    let p2 = avg_pool2d(&r2, s1, stride);
    let c3 = conv_forward(&p2, &w_data[2], None, &g3);
    let (b3, sv3) = bn_forward(&c3, ys, &bns[2]);
    let pd = avg_pool2d(&xd, xs, stride);
    let cd = conv_forward(&pd, &w_data[3], None, &gd);
    let (bd, svd) = bn_forward(&cd, ys, &bns[3]);
    let pre: Vec<f32> = b3.iter().zip(&bd).map(|(a, b)| a + b).collect();
    assert_close("block output", &y.to_vec().unwrap(), &relu(&pre), 1e-4, 1e-4);

    // ... and backward.
    let g_sum = relu_backward(&gyd, &pre);
    let (g_c3, gw_bn3, gb_bn3) = bn_backward(&g_sum, &sv3, &bns[2]);
    let gw3 = backward_weight(&g_c3, &p2, &g3);
    let g_r2 = avg_pool2d_backward(&backward_data(&g_c3, &w_data[2], &g3), s1, stride);
    let (g_c2, gw_bn2, gb_bn2) = bn_backward(&relu_backward(&g_r2, &b2), &sv2, &bns[1]);
    let gw2 = backward_weight(&g_c2, &r1, &g2);
    let g_r1 = backward_data(&g_c2, &w_data[1], &g2);
    let (g_c1, gw_bn1, gb_bn1) = bn_backward(&relu_backward(&g_r1, &b1), &sv1, &bns[0]);
    let gw1 = backward_weight(&g_c1, &xd, &g1);
    let gx_main = backward_data(&g_c1, &w_data[0], &g1);
    let (g_cd, gw_bnd, gb_bnd) = bn_backward(&g_sum, &svd, &bns[3]);
    let gwd = backward_weight(&g_cd, &pd, &gd);
    let gx_down = avg_pool2d_backward(&backward_data(&g_cd, &w_data[3], &gd), xs, stride);
    let gx: Vec<f32> = gx_main.iter().zip(&gx_down).map(|(a, b)| a + b).collect();

    let grad = |t: &Tensor| t.grad().unwrap().to_vec().unwrap();
    let tol = 2e-4;
    assert_close("dx", &grad(&x), &gx, tol, 1e-3);
    for (i, want) in [gw1, gw2, gw3, gwd].iter().enumerate() {
        assert_close(&format!("conv{i} dW"), &grad(&ws[i]), want, tol, 1e-3);
    }
    let bn_grads = [(gw_bn1, gb_bn1), (gw_bn2, gb_bn2), (gw_bn3, gb_bn3), (gw_bnd, gb_bnd)];
    for (i, (gw, gb)) in bn_grads.iter().enumerate() {
        assert_close(&format!("bn{i} dweight"), &grad(&bn_params[i].0), gw, tol, 1e-3);
        assert_close(&format!("bn{i} dbias"), &grad(&bn_params[i].1), gb, tol, 1e-3);
    }
    // The running statistics moved by one step from (0, 1).
    let (mean, var) = decisionnce::ops::batchnorm::cpu::moments(&c2, n, planes, hw * hw);
    let (mut rm, mut rv) = (vec![0.0; planes], vec![1.0; planes]);
    decisionnce::ops::batchnorm::cpu::running_update(&mut rm, &mut rv, &mean, &var, n * hw * hw, 0.1);
    assert_close("bn2 running mean", &running[1].0.to_vec().unwrap(), &rm, 1e-5, 1e-4);
    assert_close("bn2 running var", &running[1].1.to_vec().unwrap(), &rv, 1e-5, 1e-4);
}

#[test]
fn more_column_tiles_than_one_grid_dimension_holds() {
    // 1500 x 1500 positions are over 65535 tiles of the subgroup kernel's 32 columns, so the grid
    // continues on z. (The tiled kernel's 64-column tiles would need twice the positions, too
    // slow on the software adapter; a unit test in src/ops/conv2d.rs lowers the limit for both.)
    let kernel = Conv2dKernel::Subgroup;
    if !kernel.available(&gpu()) {
        return;
    }
    let (h, w) = (1500, 1500);
    let xd = random(5, h * w, -1.0, 1.0);
    let wd = [0.5, -2.0];
    let opts = Conv2dOptions::default();
    let g = Conv2dGeometry::new(&[1, 1, h, w], &[2, 1, 1, 1], None, opts).unwrap();
    let gd = random(6, 2 * h * w, -1.0, 1.0);
    let x = decisionnce::Tensor::parameter(&gpu(), &xd, &[1, 1, h, w]).unwrap();
    let y = x.conv2d_with(&upload(&wd, &[2, 1, 1, 1]), None, opts, kernel).unwrap();
    assert_close("forward", &y.to_vec().unwrap(), &cpu::forward(&xd, &wd, None, &g), 1e-6, 1e-6);
    y.backward_with(&upload(&gd, y.shape())).unwrap();
    let want = cpu::backward_data(&gd, &wd, &g);
    assert_close("dX", &x.grad().unwrap().to_vec().unwrap(), &want, 1e-6, 1e-6);
}

/// relu(conv(x) + b + residual) in the convolution's stores equals the CPU reference of the
/// composition, forward and every gradient, on every kernel family, with each part of the
/// epilogue on its own and together (1x1 cases included: they leave the matmul path for it).
#[test]
fn epilogue_matches_the_cpu_composition_every_kernel() {
    let cases = [CASES[1], CASES[3], CASES[4], CASES[9]];
    for kernel in kernels() {
        for (i, c) in cases.iter().enumerate() {
            let (g, opts) = geometry(c);
            let seed = 500 + 10 * i as u64;
            let out_len = g.batch * g.cout * g.oh * g.ow;
            let xd = random(seed, g.batch * g.cin * g.h * g.w, -1.0, 1.0);
            let wd = random(seed + 1, g.cout * g.cin * g.kh * g.kw, -1.0, 1.0);
            let bd = random(seed + 2, g.cout, -1.0, 1.0);
            let rd = random(seed + 3, out_len, -1.0, 1.0);
            let gd = random(seed + 4, out_len, -1.0, 1.0);
            for (residual, relu) in [(true, false), (false, true), (true, true)] {
                let what = format!("{kernel:?} {c:?} residual {residual} relu {relu}");
                let gpu = gpu();
                let leaf = |d: &[f32], s: &[usize]| decisionnce::Tensor::parameter(&gpu, d, s).unwrap();
                let x = leaf(&xd, &[g.batch, g.cin, g.h, g.w]);
                let w = leaf(&wd, &[g.cout, g.cin, g.kh, g.kw]);
                let b = leaf(&bd, &[g.cout]);
                let r = leaf(&rd, &g.out_shape());
                let bias = c.9.then_some(&b);
                let y = x.conv2d_epilogue_with(&w, bias, opts, residual.then_some(&r), relu, kernel).unwrap();
                // The reference: z = conv + b + r, y = relu(z), and gz = gy where z > 0.
                let z: Vec<f32> = cpu::forward(&xd, &wd, c.9.then_some(bd.as_slice()), &g)
                    .iter()
                    .zip(&rd)
                    .map(|(v, r)| v + if residual { *r } else { 0.0 })
                    .collect();
                let want: Vec<f32> = z.iter().map(|&v| if relu { v.max(0.0) } else { v }).collect();
                let tol = 1e-5 * ((g.cin * g.kh * g.kw) as f32).sqrt() * 4.0;
                assert_close(&format!("{what} forward"), &y.to_vec().unwrap(), &want, tol, tol);
                let gz: Vec<f32> =
                    gd.iter().zip(&z).map(|(gv, zv)| if !relu || *zv > 0.0 { *gv } else { 0.0 }).collect();
                y.backward_with(&upload(&gd, y.shape())).unwrap();
                let tol = 1e-5 * ((g.batch * g.oh * g.ow * g.cout) as f32).sqrt() * 4.0;
                let grad = |t: &decisionnce::Tensor| t.grad().unwrap().to_vec().unwrap();
                assert_close(&format!("{what} dX"), &grad(&x), &cpu::backward_data(&gz, &wd, &g), tol, tol);
                assert_close(&format!("{what} dW"), &grad(&w), &cpu::backward_weight(&gz, &xd, &g), tol, tol);
                if c.9 {
                    assert_close(&format!("{what} dB"), &grad(&b), &cpu::backward_bias(&gz, &g), tol, tol);
                }
                if residual {
                    assert_close(&format!("{what} dR"), &grad(&r), &gz, 1e-6, 1e-6);
                } else {
                    assert!(r.grad().is_none(), "{what}: no residual, no gradient");
                }
            }
        }
    }
}

/// A BatchNorm in eval mode folded into the convolution before it, with the block's residual
/// and ReLU in the convolution's stores, equals conv, then the norm's own passes.
#[test]
fn eval_batchnorm_folds_into_the_convolution() {
    use decisionnce::nn::{BatchNorm2d, Conv2d, RandomWeights};
    let g = gpu();
    for (i, &(n, cin, cout, hw, k, pad)) in
        [(2, 3, 5, 9, 3, 1), (3, 8, 16, 7, 1, 0), (1, 4, 33, 6, 3, 0)].iter().enumerate()
    {
        let mut weights = RandomWeights::new(&g, 40 + i as u64);
        let conv =
            Conv2d::load(&mut weights, "conv", cin, cout, k, Conv2dOptions::new(1, pad), false).unwrap();
        let bn = BatchNorm2d::load(&mut weights, "bn", cout).unwrap();
        // Statistics that are not the identity.
        bn.running_mean.assign_(&upload(&random(50 + i as u64, cout, -0.5, 0.5), &[cout])).unwrap();
        bn.running_var.assign_(&upload(&random(60 + i as u64, cout, 0.5, 2.0), &[cout])).unwrap();
        let x = upload(&random(70 + i as u64, n * cin * hw * hw, -1.0, 1.0), &[n, cin, hw, hw]);
        let oh = hw + 2 * pad - k + 1;
        let r = upload(&random(80 + i as u64, n * cout * oh * oh, -1.0, 1.0), &[n, cout, oh, oh]);
        let _frozen = decisionnce::no_grad();
        for (residual, relu) in [(None, true), (Some(&r), true), (None, false)] {
            let folded = bn.forward_conv(&conv, &x, residual, relu).unwrap().to_vec().unwrap();
            let unfused =
                bn.forward_act(&conv.forward(&x).unwrap(), residual, relu).unwrap().to_vec().unwrap();
            assert_close(
                &format!("case {i} residual {} relu {relu}", residual.is_some()),
                &folded,
                &unfused,
                1e-5,
                1e-4,
            );
        }
    }
}

#[test]
fn f16_forward_and_backward_match_reference_every_kernel() {
    use decisionnce::{Dtype, Tensor};
    let gpu = gpu();
    if !gpu.supports_f16() {
        return;
    }
    let abs = |v: &[f32]| -> Vec<f32> { v.iter().map(|x| x.abs()).collect() };
    let leaf =
        |d: &[f32], s: &[usize]| Tensor::from_slice_dtype(&gpu, d, s, Dtype::F16).unwrap().requires_grad_();
    for kernel in kernels() {
        for (i, c) in CASES.iter().enumerate() {
            let (g, opts) = geometry(c);
            let seed = 100 * i as u64 + 5;
            let xd = round16(random(seed, g.batch * g.cin * g.h * g.w, -1.0, 1.0));
            let wd = round16(random(seed + 1, g.cout * g.cin * g.kh * g.kw, -1.0, 1.0));
            let bd = round16(random(seed + 2, g.cout, -1.0, 1.0));
            let gd = round16(random(seed + 3, g.batch * g.cout * g.oh * g.ow, -1.0, 1.0));
            let x = leaf(&xd, &[g.batch, g.cin, g.h, g.w]);
            let w = leaf(&wd, &[g.cout, g.cin, g.kh, g.kw]);
            let b = leaf(&bd, &[g.cout]);
            let (bias, bias_d, bias_abs) =
                if c.9 { (Some(&b), Some(bd.as_slice()), Some(abs(&bd))) } else { (None, None, None) };
            let y = x.conv2d_with(&w, bias, opts, kernel).unwrap();
            let what = format!("f16 {kernel:?} {c:?}");
            let want = cpu::forward(&xd, &wd, bias_d, &g);
            let scale = cpu::forward(&abs(&xd), &abs(&wd), bias_abs.as_deref(), &g);
            assert_f16_close(&format!("{what} forward"), &y, &want, &scale, g.cin * g.kh * g.kw + 1);
            let seed_grad = Tensor::from_slice_dtype(&gpu, &gd, y.shape(), Dtype::F16).unwrap();
            y.backward_with(&seed_grad).unwrap();
            let positions = g.batch * g.oh * g.ow;
            assert_f16_close(
                &format!("{what} dX"),
                &x.grad().unwrap(),
                &cpu::backward_data(&gd, &wd, &g),
                &cpu::backward_data(&abs(&gd), &abs(&wd), &g),
                g.cout * g.kh * g.kw,
            );
            assert_f16_close(
                &format!("{what} dW"),
                &w.grad().unwrap(),
                &cpu::backward_weight(&gd, &xd, &g),
                &cpu::backward_weight(&abs(&gd), &abs(&xd), &g),
                positions,
            );
            if c.9 {
                assert_f16_close(
                    &format!("{what} dB"),
                    &b.grad().unwrap(),
                    &cpu::backward_bias(&gd, &g),
                    &cpu::backward_bias(&abs(&gd), &g),
                    positions,
                );
            }
        }
        // The fused residual and ReLU in the f16 stores.
        let (g, opts) = geometry(&CASES[1]);
        let xd = round16(random(1, g.batch * g.cin * g.h * g.w, -1.0, 1.0));
        let wd = round16(random(2, g.cout * g.cin * g.kh * g.kw, -1.0, 1.0));
        let rd = round16(random(3, g.batch * g.cout * g.oh * g.ow, -1.0, 1.0));
        let up = |d: &[f32], s: &[usize]| Tensor::from_slice_dtype(&gpu, d, s, Dtype::F16).unwrap();
        let y = up(&xd, &[g.batch, g.cin, g.h, g.w])
            .conv2d_epilogue_with(
                &up(&wd, &[g.cout, g.cin, g.kh, g.kw]),
                None,
                opts,
                Some(&up(&rd, &g.out_shape())),
                true,
                kernel,
            )
            .unwrap();
        let conv = cpu::forward(&xd, &wd, None, &g);
        let want: Vec<f32> = conv.iter().zip(&rd).map(|(c, r)| (c + r).max(0.0)).collect();
        let scale: Vec<f32> =
            cpu::forward(&abs(&xd), &abs(&wd), None, &g).iter().zip(&rd).map(|(s, r)| s + r.abs()).collect();
        assert_f16_close(
            &format!("f16 {kernel:?} residual + relu"),
            &y,
            &want,
            &scale,
            g.cin * g.kh * g.kw + 1,
        );
    }
    let h = Tensor::from_slice_dtype(&gpu, &[0.0; 9], &[1, 1, 3, 3], Dtype::F16).unwrap();
    let err =
        h.conv2d(&upload(&[0.0; 1], &[1, 1, 1, 1]), None, Conv2dOptions::default()).unwrap_err().to_string();
    assert!(err.contains("f16") && err.contains("f32"), "{err}");
}

/// A weight gradient over more positions than one workgroup's loops run on a software adapter
/// (lavapipe ends an invocation's loops after ~65535 iterations) is split finer there and still
/// sums every position: positions of ones, so the gradient is their count exactly, on each kernel
/// family, each with more positions than its default 32 splits would have run in one launch (the
/// subgroup kernel walks four an iteration, the tiled one about one).
#[test]
fn weight_gradient_over_more_positions_than_one_software_launch_is_exact() {
    let g = gpu();
    for kernel in kernels() {
        let (batch, h, w) = if kernel == Conv2dKernel::Subgroup { (9, 1024, 1000) } else { (3, 1000, 800) };
        let positions = batch * h * w;
        let x = decisionnce::Tensor::parameter(&g, &vec![1.0; positions], &[batch, 1, h, w]).unwrap();
        let wt = decisionnce::Tensor::parameter(&g, &[1.0], &[1, 1, 1, 1]).unwrap();
        let y = x.conv2d_with(&wt, None, Conv2dOptions::new(1, 0), kernel).unwrap();
        y.backward_with(&upload(&vec![1.0; positions], y.shape())).unwrap();
        let dw = wt.grad().unwrap().to_vec().unwrap();
        assert_eq!(dw, vec![positions as f32], "{kernel:?}");
    }
}

/// 1x1 weight gradients on maps of whole fours sum the batch inside one matmul launch (several
/// runs of images, partial sums added after): against the CPU reference on tile-straddling
/// channel counts, a 4x4 map over many images, and one image; more output channels than input
/// ones (40 x 5 -> 37, 7 x 70 -> 33, 300 x 16 -> 64: summed transposed, several images a run in
/// the last) and fewer (1 x 33 -> 65, 16 x 64 -> 48: as they come). Small ones (at most 128
/// cells, sides rounded up to powers of two) take the kernel whose lanes split the reduction: 130 x 3 -> 9 and 37
/// x 9 -> 7 at 4x4 (four images side by side in a subgroup, a run's last images short of a lane
/// group), 5 x 3 -> 5 at 4x5 (five vec4s an image: lanes past them multiply zeros), 3 x 6 -> 12
/// at 6x6 (two row blocks, the second clamped), 128 x 8 -> 8 at 16x16 (the tiny model's).
#[test]
fn pointwise_weight_gradients_summed_over_the_batch_match_reference() {
    let cases: [(usize, usize, usize, usize, usize); 10] = [
        (40, 5, 37, 4, 4),
        (130, 3, 9, 4, 4),
        (7, 70, 33, 8, 8),
        (1, 33, 65, 4, 12),
        (16, 64, 48, 14, 14),
        (300, 16, 64, 4, 4),
        (37, 9, 7, 4, 4),
        (5, 3, 5, 4, 5),
        (3, 6, 12, 6, 6),
        (128, 8, 8, 16, 16),
    ];
    for kernel in kernels() {
        for (i, &(n, cin, cout, h, w)) in cases.iter().enumerate() {
            let g = Conv2dGeometry::new(&[n, cin, h, w], &[cout, cin, 1, 1], None, Conv2dOptions::new(1, 0))
                .unwrap();
            let seed = 700 + 10 * i as u64;
            let xd = random(seed, n * cin * h * w, -1.0, 1.0);
            let wd = random(seed + 1, cout * cin, -1.0, 1.0);
            let gd = random(seed + 2, n * cout * h * w, -1.0, 1.0);
            let x = upload(&xd, &[n, cin, h, w]);
            let wt = decisionnce::Tensor::parameter(&gpu(), &wd, &[cout, cin, 1, 1]).unwrap();
            let y = x.conv2d_with(&wt, None, Conv2dOptions::new(1, 0), kernel).unwrap();
            y.backward_with(&upload(&gd, y.shape())).unwrap();
            let tol = 1e-5 * ((n * h * w) as f32).sqrt() * 4.0;
            assert_close(
                &format!("{kernel:?} {:?} dW", (n, cin, cout, h, w)),
                &wt.grad().unwrap().to_vec().unwrap(),
                &cpu::backward_weight(&gd, &xd, &g),
                tol,
                tol,
            );
        }
    }
}

/// Many images of a 4x4 map: each workgroup of the batch-summing matmul sums hundreds of
/// images (one loop iteration each besides the K steps, all counted by lavapipe's loop limit),
/// and 128 runs' partial sums are added: the gradient is the exact count of positions.
#[test]
fn pointwise_weight_gradient_over_many_small_images_is_exact() {
    let g = gpu();
    for kernel in kernels() {
        let (batch, h, w) = (70_000, 4, 4);
        let positions = batch * h * w;
        let x = upload(&vec![1.0; positions], &[batch, 1, h, w]);
        let wt = decisionnce::Tensor::parameter(&g, &[1.0], &[1, 1, 1, 1]).unwrap();
        let y = x.conv2d_with(&wt, None, Conv2dOptions::new(1, 0), kernel).unwrap();
        y.backward_with(&upload(&vec![1.0; positions], y.shape())).unwrap();
        assert_eq!(wt.grad().unwrap().to_vec().unwrap(), vec![positions as f32], "{kernel:?}");
    }
}
