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
        for (rows, width) in [(1, 1), (3, 5), (2, 17)] {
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
    // Enough rows that the weight and bias gradients are reduced in several chunks.
    let (rows, width) = (700, 37);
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
            &format!("{layout:?} dweight"),
            &wt.grad().unwrap().to_vec().unwrap(),
            &f(&dw),
            1e-3,
            1e-4,
        );
        assert_close(
            &format!("{layout:?} dbias"),
            &bt.grad().unwrap().to_vec().unwrap(),
            &f(&db),
            1e-3,
            1e-4,
        );
        assert_close(&format!("{layout:?} dx"), &xt.grad().unwrap().to_vec().unwrap(), &dx, 1e-4, 1e-3);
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
