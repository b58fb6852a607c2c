use crate::common::*;
use decisionnce::ops::layernorm::{LAYER_NORM_EPS, cpu};
use decisionnce::ops::rows::RowKernel;

const LAYOUTS: [RowKernel; 2] = [RowKernel::Workgroup, RowKernel::Thread];

fn check_forward(rows: usize, width: usize, offset: f32, layout: RowKernel) {
    let seed = (rows * 1009 + width) as u64;
    let x: Vec<f32> = random(seed, rows * width, -2.0, 2.0).iter().map(|v| v + offset).collect();
    let w = random(seed + 1, width, 0.5, 1.5);
    let b = random(seed + 2, width, -0.5, 0.5);
    let got = upload(&x, &[rows, width])
        .layer_norm_with_kernel(&upload(&w, &[width]), &upload(&b, &[width]), LAYER_NORM_EPS, layout)
        .unwrap();
    assert_eq!(got.shape(), &[rows, width]);
    let (want, _, _) = cpu::layer_norm(&x, &w, &b, LAYER_NORM_EPS);
    assert_close(
        &format!("{layout:?} layer_norm {rows}x{width} offset {offset}"),
        &got.to_vec().unwrap(),
        &want,
        1e-4,
        1e-4,
    );
}

#[test]
fn layer_norm_forward_matches_reference_on_awkward_shapes() {
    for layout in LAYOUTS {
        for (rows, width) in
            [(1, 1), (1, 3), (3, 17), (5, 33), (77, 512), (2, 1000), (7, 63), (1, 4099), (130, 9)]
        {
            check_forward(rows, width, 0.0, layout);
        }
        // A large common offset: the two-pass variance keeps its precision.
        check_forward(9, 65, 100.0, layout);
    }
}

#[test]
fn layer_norm_keeps_leading_dimensions_and_rejects_bad_parameters() {
    let (b, l, w) = (2, 5, 7);
    let x = random(1, b * l * w, -1.0, 1.0);
    let wt = random(2, w, 0.5, 1.5);
    let bs = random(3, w, -0.5, 0.5);
    let got = upload(&x, &[b, l, w]).layer_norm(&upload(&wt, &[w]), &upload(&bs, &[w])).unwrap();
    assert_eq!(got.shape(), &[b, l, w]);
    assert_close(
        "3-d layer_norm",
        &got.to_vec().unwrap(),
        &cpu::layer_norm(&x, &wt, &bs, 1e-5).0,
        1e-4,
        1e-4,
    );
    let err = upload(&x, &[b, l, w]).layer_norm(&upload(&wt[..5], &[5]), &upload(&bs, &[w])).unwrap_err();
    assert!(err.to_string().contains("weight") && err.to_string().contains("[7]"), "{err}");
    assert!(upload(&x, &[b, l, w]).layer_norm_eps(&upload(&wt, &[w]), &upload(&bs, &[w]), 0.0).is_err());
}

#[test]
fn layer_norm_backward_matches_finite_differences() {
    for layout in LAYOUTS {
        // Widths of whole fours take the `*_rows4` kernels on CPU adapters.
        for (rows, width) in [(1, 1), (3, 5), (2, 17), (2, 8), (3, 12)] {
            let x = random(7, rows * width, -1.0, 1.0);
            let w = random(8, width, 0.5, 1.5);
            let b = random(9, width, -0.5, 0.5);
            check_gradients(
                &format!("{layout:?} layer_norm {rows}x{width}"),
                &[(x, vec![rows, width]), (w, vec![width]), (b, vec![width])],
                &|t| t[0].layer_norm_with_kernel(&t[1], &t[2], LAYER_NORM_EPS, layout),
                1e-2,
                2e-2,
            );
        }
    }
}

#[test]
fn layer_norm_parameter_gradients_over_many_rows() {
    // Enough rows that the weight and bias gradients are reduced in several chunks; a width of
    // whole fours too (the `*_rows4` kernels on CPU adapters).
    for (rows, width) in [(700, 37), (300, 64)] {
        parameter_gradients_match_reference(rows, width);
    }
}

fn parameter_gradients_match_reference(rows: usize, width: usize) {
    let x = random(11, rows * width, -2.0, 2.0);
    let w = random(12, width, 0.5, 1.5);
    let b = random(13, width, -0.5, 0.5);
    let g = random(14, rows * width, -1.0, 1.0);
    let (_, mean, rstd) = cpu::layer_norm(&x, &w, &b, LAYER_NORM_EPS);
    let mut dw = vec![0.0f64; width];
    let mut db = vec![0.0f64; width];
    let mut dx = vec![0.0f32; rows * width];
    for r in 0..rows {
        let xhat: Vec<f64> =
            (0..width).map(|c| (x[r * width + c] - mean[r]) as f64 * rstd[r] as f64).collect();
        let gw: Vec<f64> = (0..width).map(|c| g[r * width + c] as f64 * w[c] as f64).collect();
        let ma = gw.iter().sum::<f64>() / width as f64;
        let mb = gw.iter().zip(&xhat).map(|(a, b)| a * b).sum::<f64>() / width as f64;
        for c in 0..width {
            dw[c] += g[r * width + c] as f64 * xhat[c];
            db[c] += g[r * width + c] as f64;
            dx[r * width + c] = (rstd[r] as f64 * (gw[c] - ma - xhat[c] * mb)) as f32;
        }
    }
    let f = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<_>>();
    let gpu = gpu();
    for layout in LAYOUTS {
        let xt = decisionnce::Tensor::parameter(&gpu, &x, &[rows, width]).unwrap();
        let wt = decisionnce::Tensor::parameter(&gpu, &w, &[width]).unwrap();
        let bt = decisionnce::Tensor::parameter(&gpu, &b, &[width]).unwrap();
        let y = xt.layer_norm_with_kernel(&wt, &bt, LAYER_NORM_EPS, layout).unwrap();
        y.backward_with(&upload(&g, &[rows, width])).unwrap();
        assert_close(
            &format!("{layout:?} {rows}x{width} dweight"),
            &wt.grad().unwrap().to_vec().unwrap(),
            &f(&dw),
            1e-3,
            1e-4,
        );
        assert_close(
            &format!("{layout:?} {rows}x{width} dbias"),
            &bt.grad().unwrap().to_vec().unwrap(),
            &f(&db),
            1e-3,
            1e-4,
        );
        assert_close(
            &format!("{layout:?} {rows}x{width} dx"),
            &xt.grad().unwrap().to_vec().unwrap(),
            &dx,
            1e-4,
            1e-3,
        );
    }
}

/// The residual add fused into the norm: both outputs and every gradient equal the add, then
/// the norm, on both layouts and awkward widths (a gradient reaches x and delta through the
/// sum and through the norm).
#[test]
fn add_layer_norm_matches_the_add_then_the_norm() {
    let g = gpu();
    for layout in LAYOUTS {
        for (i, &(rows, width)) in [(1, 1), (3, 7), (5, 64), (2, 130), (77, 33)].iter().enumerate() {
            let seed = 900 + 10 * i as u64;
            let (xd, dd) = (random(seed, rows * width, -2.0, 3.0), random(seed + 1, rows * width, -1.0, 1.0));
            let (wd, bd) = (random(seed + 2, width, 0.5, 1.5), random(seed + 3, width, -0.5, 0.5));
            let (gs, gn) =
                (random(seed + 4, rows * width, -1.0, 1.0), random(seed + 5, rows * width, -1.0, 1.0));
            let run = |fused: bool| -> Vec<Vec<f32>> {
                let leaf = |d: &[f32], s: &[usize]| decisionnce::Tensor::parameter(&g, d, s).unwrap();
                let (x, d) = (leaf(&xd, &[rows, width]), leaf(&dd, &[rows, width]));
                let (w, b) = (leaf(&wd, &[width]), leaf(&bd, &[width]));
                let (sum, normed) = if fused {
                    x.add_layer_norm_with_kernel(&d, &w, &b, layout).unwrap()
                } else {
                    let sum = x.add(&d).unwrap();
                    let normed = sum.layer_norm_with_kernel(&w, &b, 1e-5, layout).unwrap();
                    (sum, normed)
                };
                let loss = sum
                    .mul(&upload(&gs, &[rows, width]))
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .add(&normed.mul(&upload(&gn, &[rows, width])).unwrap().sum_all().unwrap())
                    .unwrap();
                loss.backward().unwrap();
                let mut out = vec![sum.to_vec().unwrap(), normed.to_vec().unwrap()];
                out.extend([&x, &d, &w, &b].iter().map(|t| t.grad().unwrap().to_vec().unwrap()));
                out
            };
            let (got, want) = (run(true), run(false));
            for (name, (got, want)) in
                ["sum", "normed", "dx", "ddelta", "dweight", "dbias"].iter().zip(got.iter().zip(&want))
            {
                assert_close(&format!("{layout:?} {rows}x{width}: {name}"), got, want, 1e-5, 1e-4);
            }
        }
    }
    let err = upload(&[1.0; 6], &[2, 3])
        .add_layer_norm(&upload(&[1.0; 3], &[1, 3]), &upload(&[1.0; 3], &[3]), &upload(&[0.0; 3], &[3]))
        .unwrap_err();
    assert!(err.to_string().contains("equal shapes"), "{err}");
}

/// Layer norm of each row and its gradients in f64, with the magnitudes of their terms (for
/// error bounds): (y, |y| scale, dx, dx scale, dweight, dweight scale, dbias, dbias scale).
fn reference(x: &[f32], w: &[f32], b: &[f32], g: &[f32]) -> [Vec<f32>; 8] {
    let width = w.len();
    let rows = x.len() / width;
    let f = |v: f64| v as f32;
    let mut out: [Vec<f32>; 8] = Default::default();
    let (mut dw, mut dws, mut db, mut dbs) =
        (vec![0.0f64; width], vec![0.0f64; width], vec![0.0f64; width], vec![0.0f64; width]);
    for r in 0..rows {
        let row: Vec<f64> = x[r * width..][..width].iter().map(|&v| v as f64).collect();
        let gr: Vec<f64> = g[r * width..][..width].iter().map(|&v| v as f64).collect();
        let n = width as f64;
        let mu = row.iter().sum::<f64>() / n;
        let mean_abs = row.iter().map(|v| v.abs()).sum::<f64>() / n;
        let var = row.iter().map(|v| (v - mu).powi(2)).sum::<f64>() / n;
        let rstd = 1.0 / (var + LAYER_NORM_EPS as f64).sqrt();
        // The f32 sums' errors move mean and variance by their terms' magnitudes, which reach
        // every xhat through (|x - mu| + |x|) rstd, and the shifted one-pass variance of the
        // thread layout by max|x|^2 / var of it.
        let spread = row.iter().map(|v| v * v).fold(0.0, f64::max) / var.max(1e-30);
        let xhat: Vec<f64> = row.iter().map(|v| (v - mu) * rstd).collect();
        let xs: Vec<f64> = row
            .iter()
            .zip(&xhat)
            .map(|(v, h)| h.abs() * (1.0 + spread) + (mean_abs + v.abs()) * rstd)
            .collect();
        let gw: Vec<f64> = (0..width).map(|c| gr[c] * w[c] as f64).collect();
        let ma = gw.iter().sum::<f64>() / n;
        let mb = gw.iter().zip(&xhat).map(|(a, h)| a * h).sum::<f64>() / n;
        let ma_abs = gw.iter().map(|a| a.abs()).sum::<f64>() / n;
        let mb_abs = gw.iter().zip(&xs).map(|(a, h)| (a * h).abs()).sum::<f64>() / n;
        for c in 0..width {
            out[0].push(f(xhat[c] * w[c] as f64 + b[c] as f64));
            out[1].push(f(xs[c] * (w[c] as f64).abs() + (b[c] as f64).abs()));
            out[2].push(f(rstd * (gw[c] - ma - xhat[c] * mb)));
            out[3].push(f(rstd
                * (1.0 + spread)
                * (gw[c].abs() + ma_abs + xs[c] * mb_abs + xhat[c].abs() * mb_abs)));
            dw[c] += gr[c] * xhat[c];
            dws[c] += (gr[c] * xs[c]).abs();
            db[c] += gr[c];
            dbs[c] += gr[c].abs();
        }
    }
    out[4] = dw.into_iter().map(f).collect();
    out[5] = dws.into_iter().map(f).collect();
    out[6] = db.into_iter().map(f).collect();
    out[7] = dbs.into_iter().map(f).collect();
    out
}

/// f16 activations (x, y, dx) with f32 weight, bias and their gradients, on both layouts and
/// awkward widths, against the f64 reference on the same f16 inputs.
#[test]
fn f16_layer_norm_forward_and_backward_match_reference() {
    use decisionnce::{Dtype, Tensor};
    if !f16_or_skip("f16_layer_norm_forward_and_backward_match_reference") {
        return;
    }
    let gpu = gpu();
    let mut worst = 0.0f32;
    for layout in LAYOUTS {
        for (rows, width) in
            [(1, 1), (1, 3), (3, 17), (5, 33), (77, 512), (2, 1000), (1, 4099), (130, 9), (700, 37)]
        {
            let seed = (rows * 31 + width) as u64;
            let xd = round16(random(seed, rows * width, -2.0, 2.0));
            let gd = round16(random(seed + 1, rows * width, -1.0, 1.0));
            let wd = random(seed + 2, width, 0.5, 1.5);
            let bd = random(seed + 3, width, -0.5, 0.5);
            let x = Tensor::from_slice_dtype(&gpu, &xd, &[rows, width], Dtype::F16).unwrap().requires_grad_();
            let w = Tensor::parameter(&gpu, &wd, &[width]).unwrap();
            let b = Tensor::parameter(&gpu, &bd, &[width]).unwrap();
            let y = x.layer_norm_with_kernel(&w, &b, LAYER_NORM_EPS, layout).unwrap();
            y.backward_with(&Tensor::from_slice_dtype(&gpu, &gd, &[rows, width], Dtype::F16).unwrap())
                .unwrap();
            let [ry, sy, rdx, sdx, rdw, sdw, rdb, sdb] = reference(&xd, &wd, &bd, &gd);
            let what = format!("f16 {layout:?} layer_norm {rows}x{width}");
            let k = width + 8;
            worst = worst.max(assert_f16_close(&format!("{what} y"), &y, &ry, &sy, k));
            worst = worst.max(assert_f16_close(&format!("{what} dx"), &x.grad().unwrap(), &rdx, &sdx, k));
            for (name, t, want, scale) in [("dweight", &w, &rdw, &sdw), ("dbias", &b, &rdb, &sdb)] {
                let grad = t.grad().unwrap();
                assert_eq!(grad.dtype(), Dtype::F32, "{what} {name}");
                let got = grad.to_vec().unwrap();
                worst = worst.max(assert_f16_bound(
                    &format!("{what} {name}"),
                    &got,
                    want,
                    scale,
                    rows + k,
                    false,
                ));
            }
        }
    }
    eprintln!("f16 layer_norm: worst error {worst:.3} of its bound");
}

/// The fused residual add on f16: the sum is stored once (rounded), the norm is the norm of
/// that stored sum, and x and delta both get the norm's input gradient.
#[test]
fn f16_add_layer_norm_matches_reference() {
    use decisionnce::{Dtype, Tensor};
    if !f16_or_skip("f16_add_layer_norm_matches_reference") {
        return;
    }
    let gpu = gpu();
    for layout in LAYOUTS {
        for (rows, width) in [(1, 1), (3, 7), (5, 64), (2, 130), (77, 33)] {
            let seed = (rows * 57 + width) as u64;
            let xd = round16(random(seed, rows * width, -2.0, 3.0));
            let dd = round16(random(seed + 1, rows * width, -1.0, 1.0));
            let gd = round16(random(seed + 2, rows * width, -1.0, 1.0));
            let wd = random(seed + 3, width, 0.5, 1.5);
            let bd = random(seed + 4, width, -0.5, 0.5);
            let leaf = |d: &[f32]| {
                Tensor::from_slice_dtype(&gpu, d, &[rows, width], Dtype::F16).unwrap().requires_grad_()
            };
            let (x, d) = (leaf(&xd), leaf(&dd));
            let w = Tensor::parameter(&gpu, &wd, &[width]).unwrap();
            let b = Tensor::parameter(&gpu, &bd, &[width]).unwrap();
            let (sum, normed) = x.add_layer_norm_with_kernel(&d, &w, &b, layout).unwrap();
            let what = format!("f16 {layout:?} add_layer_norm {rows}x{width}");
            let exact: Vec<f32> = xd.iter().zip(&dd).map(|(a, b)| a + b).collect();
            let abs: Vec<f32> = exact.iter().map(|v| v.abs()).collect();
            assert_f16_close(&format!("{what} sum"), &sum, &exact, &abs, 1);
            // The stored sum is what the norm saw.
            let sd = sum.to_vec().unwrap();
            normed
                .backward_with(&Tensor::from_slice_dtype(&gpu, &gd, &[rows, width], Dtype::F16).unwrap())
                .unwrap();
            let [ry, sy, rdx, sdx, rdw, sdw, rdb, sdb] = reference(&sd, &wd, &bd, &gd);
            let k = width + 8;
            assert_f16_close(&format!("{what} normed"), &normed, &ry, &sy, k);
            assert_f16_close(&format!("{what} dx"), &x.grad().unwrap(), &rdx, &sdx, k);
            assert_f16_close(&format!("{what} ddelta"), &d.grad().unwrap(), &rdx, &sdx, k);
            for (name, t, want, scale) in [("dweight", &w, &rdw, &sdw), ("dbias", &b, &rdb, &sdb)] {
                let got = t.grad().unwrap().to_vec().unwrap();
                assert_f16_bound(&format!("{what} {name}"), &got, want, scale, rows + k, false);
            }
        }
    }
    // Operands of two dtypes are refused.
    let x = Tensor::from_slice_dtype(&gpu, &[1.0; 6], &[2, 3], Dtype::F16).unwrap();
    let err = x
        .add_layer_norm_with_kernel(
            &upload(&[1.0; 6], &[2, 3]),
            &upload(&[1.0; 3], &[3]),
            &upload(&[0.0; 3], &[3]),
            RowKernel::Thread,
        )
        .unwrap_err()
        .to_string();
    assert!(err.contains("f16") && err.contains("f32"), "{err}");
    // f16 weights are refused: the parameters stay f32.
    let w16 = Tensor::from_slice_dtype(&gpu, &[1.0; 3], &[3], Dtype::F16).unwrap();
    assert!(x.layer_norm(&w16, &upload(&[0.0; 3], &[3])).is_err());
}
