//! The baselines' kernels: CPU references on awkward shapes, finite differences, edge values.

use crate::common::*;
use decisionnce::ops::similarity::{Metric, contrast_rows, cpu, log_mean_exp, pair_similarity};
use decisionnce::{Tensor, no_grad};

fn f64s(x: &[f32]) -> Vec<f64> {
    x.iter().map(|&v| v as f64).collect()
}

fn f32s(x: &[f64]) -> Vec<f32> {
    x.iter().map(|&v| v as f32).collect()
}

#[test]
fn pair_similarity_matches_cpu_on_awkward_shapes() {
    let g = gpu();
    for (n, d) in [(1, 1), (3, 7), (17, 65), (5, 130), (65, 3)] {
        for shifts in [vec![0], vec![0, 1, 2, 3], vec![2, 7]] {
            for metric in [Metric::NegL2, Metric::Dot] {
                let what = format!("B={n} D={d} shifts {shifts:?} {metric:?}");
                let (a, b) = (random(1, n * d, -1.0, 1.0), random(2, n * d, -1.0, 1.0));
                let (ta, tb) = (
                    Tensor::parameter(&g, &a, &[n, d]).unwrap(),
                    Tensor::parameter(&g, &b, &[n, d]).unwrap(),
                );
                let out = pair_similarity(&ta, &tb, &shifts, metric).unwrap();
                assert_eq!(out.shape(), [shifts.len(), n]);
                let want = cpu::pair_similarity(&f64s(&a), &f64s(&b), n, d, &shifts, metric);
                assert_close(&what, &out.to_vec().unwrap(), &f32s(&want), 1e-5, 1e-5);
                let w = random(3, shifts.len() * n, -1.0, 1.0);
                out.mul(&upload(&w, out.shape())).unwrap().sum_all().unwrap().backward().unwrap();
                let (ga, gb) =
                    cpu::pair_similarity_backward(&f64s(&a), &f64s(&b), &f64s(&w), n, d, &shifts, metric);
                assert_close(
                    &format!("{what} grad a"),
                    &ta.grad().unwrap().to_vec().unwrap(),
                    &f32s(&ga),
                    1e-5,
                    1e-4,
                );
                assert_close(
                    &format!("{what} grad b"),
                    &tb.grad().unwrap().to_vec().unwrap(),
                    &f32s(&gb),
                    1e-5,
                    1e-4,
                );
            }
        }
    }
}

#[test]
fn pair_similarity_of_equal_rows_is_zero_with_zero_gradient() {
    let g = gpu();
    let a = random(4, 6, -1.0, 1.0);
    let (ta, tb) = (Tensor::parameter(&g, &a, &[2, 3]).unwrap(), Tensor::parameter(&g, &a, &[2, 3]).unwrap());
    let out = pair_similarity(&ta, &tb, &[0], Metric::NegL2).unwrap();
    assert_eq!(out.to_vec().unwrap(), vec![0.0, 0.0]);
    out.sum_all().unwrap().backward().unwrap();
    assert!(ta.grad().unwrap().to_vec().unwrap().iter().all(|&v| v == 0.0));
    assert!(tb.grad().unwrap().to_vec().unwrap().iter().all(|&v| v == 0.0));
}

#[test]
fn pair_similarity_backward_finite_differences() {
    for metric in [Metric::NegL2, Metric::Dot] {
        check_gradients(
            &format!("pair_similarity {metric:?}"),
            &[(random(5, 12, -1.0, 1.0), vec![3, 4]), (random(6, 12, -1.0, 1.0), vec![3, 4])],
            &|t| pair_similarity(&t[0], &t[1], &[0, 1, 2, 4], metric),
            1e-2,
            1e-2,
        );
    }
}

#[test]
fn log_mean_exp_matches_cpu_and_stays_finite() {
    for (n, lo, hi) in
        [(1, -1.0, 1.0), (5, -3.0, 3.0), (300, -2.0, 2.0), (1000, 50.0, 80.0), (7, -60.0, -40.0)]
    {
        let x = random(7, n, lo, hi);
        let t = Tensor::parameter(&gpu(), &x, &[n]).unwrap();
        let out = log_mean_exp(&t, 1e-8).unwrap();
        out.backward().unwrap();
        let (want, grad) = cpu::log_mean_exp(&f64s(&x), 1e-8);
        let what = format!("N={n} in [{lo}, {hi}]");
        assert_close(&what, &out.to_vec().unwrap(), &[want as f32], 1e-5, 1e-5);
        assert_close(&format!("{what} grad"), &t.grad().unwrap().to_vec().unwrap(), &f32s(&grad), 1e-7, 1e-4);
    }
    // Very negative values: eps dominates, log(1e-8), with a vanishing gradient.
    let _ng = no_grad();
    let out = log_mean_exp(&upload(&[-200.0, -300.0], &[2]), 1e-8).unwrap().to_vec().unwrap();
    assert_close("eps floor", &out, &[(1e-8f64).ln() as f32], 1e-5, 1e-5);
}

#[test]
fn contrast_rows_matches_cpu() {
    for (r, k, lo, hi) in [(1, 1, -1.0, 1.0), (3, 5, -3.0, 3.0), (70, 4, -20.0, 0.0), (9, 6, 30.0, 60.0)] {
        let x = random(8, r * k, lo, hi);
        let t = Tensor::parameter(&gpu(), &x, &[r, k]).unwrap();
        let out = contrast_rows(&t, 1e-8).unwrap();
        let w = random(9, r, -1.0, 1.0);
        out.mul(&upload(&w, &[r])).unwrap().sum_all().unwrap().backward().unwrap();
        let (want, grad) = cpu::contrast_rows(&f64s(&x), r, k, &f64s(&w), 1e-8);
        let what = format!("[{r}, {k}] in [{lo}, {hi}]");
        assert_close(&what, &out.to_vec().unwrap(), &f32s(&want), 1e-5, 1e-5);
        assert_close(&format!("{what} grad"), &t.grad().unwrap().to_vec().unwrap(), &f32s(&grad), 1e-6, 1e-4);
    }
}

#[test]
fn log_mean_exp_and_contrast_backward_finite_differences() {
    check_gradients(
        "log_mean_exp",
        &[(random(10, 9, -2.0, 2.0), vec![9])],
        &|t| log_mean_exp(&t[0], 1e-8),
        1e-2,
        1e-2,
    );
    check_gradients(
        "contrast_rows",
        &[(random(11, 12, -2.0, 2.0), vec![3, 4])],
        &|t| contrast_rows(&t[0], 1e-8),
        1e-2,
        1e-2,
    );
}

#[test]
fn bad_shapes_are_errors() {
    let _ng = no_grad();
    let (a, b) = (upload(&[0.0; 6], &[2, 3]), upload(&[0.0; 8], &[2, 4]));
    let err = pair_similarity(&a, &b, &[0], Metric::NegL2).unwrap_err().to_string();
    assert!(err.contains("[2, 3]") && err.contains("[2, 4]"), "{err}");
    assert!(pair_similarity(&a, &a, &[], Metric::Dot).is_err());
    assert!(contrast_rows(&upload(&[0.0; 6], &[6]), 1e-8).is_err());
    assert!(log_mean_exp(&a, 0.0).is_err());
}
