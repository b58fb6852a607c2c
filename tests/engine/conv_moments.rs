//! A convolution's stores summing its output's per-channel moments for the train-mode
//! BatchNorm that follows (`Tensor::conv2d_moments`, `NormParams::moments`): the moments
//! against the CPU reference's, and every norm that takes them against the same norm summing
//! its input itself.

use crate::common::*;
use decisionnce::Tensor;
use decisionnce::ops::batchnorm::cpu as bn_cpu;
use decisionnce::ops::conv2d::{Conv2dGeometry, cpu};
use decisionnce::ops::{BatchNormOptions, ChannelMoments, Conv2dKernel, Conv2dOptions, NormParams};

/// (batch, cin, cout, h, w, kernel, stride, pad)
type Case = (usize, usize, usize, usize, usize, usize, usize, usize);

/// The sliding windows (3x3 at stride 1 with rows of fours and without, stride 2), the
/// gathering forward with vector stores (1x1 on small maps) and with scalar ones (a 5x5 output
/// plane), tiles of 4, 8, 12, 16 and 32 rows with channels left over, and column tiles cut
/// short at the end of the batch; and the batched matmul a wide 1x1 convolution takes (maps of
/// 64 positions and more): scalar and vector stores, its default tile and its few-row one.
const CASES: [Case; 14] = [
    (3, 4, 8, 12, 12, 3, 1, 1),
    (2, 3, 4, 14, 14, 3, 2, 1),
    (2, 5, 6, 9, 7, 3, 1, 1),
    (5, 8, 20, 4, 4, 1, 1, 0),
    (3, 6, 5, 7, 7, 3, 1, 0),
    (1, 3, 17, 6, 10, 3, 1, 1),
    (7, 2, 3, 2, 2, 1, 1, 0),
    (4, 16, 16, 8, 8, 3, 1, 1),
    // A 12-row tile (its rows halve unevenly across the lanes) and a 32-row one.
    (2, 5, 12, 6, 6, 3, 1, 1),
    (3, 8, 40, 4, 4, 1, 1, 0),
    (2, 8, 24, 9, 9, 1, 1, 0),
    (3, 16, 20, 8, 8, 1, 1, 0),
    (2, 4, 40, 16, 16, 1, 1, 0),
    (2, 8, 16, 10, 10, 1, 1, 0),
];

struct Conv {
    x: Vec<f32>,
    w: Vec<f32>,
    g: Conv2dGeometry,
    opts: Conv2dOptions,
}

impl Conv {
    /// Inputs and weights both positive: every output channel's mean sits far from zero
    /// against its spread, where summing y^2 without a pivot would cancel.
    fn new(case: Case, seed: u64) -> Self {
        let (n, cin, cout, h, w, k, stride, pad) = case;
        let opts = Conv2dOptions::new(stride, pad);
        let g = Conv2dGeometry::new(&[n, cin, h, w], &[cout, cin, k, k], None, opts).unwrap();
        Self {
            x: random(seed, n * cin * h * w, 2.0, 3.0),
            w: random(seed + 1, cout * cin * k * k, 0.5, 1.0),
            g,
            opts,
        }
    }
    fn tensors(&self) -> (Tensor, Tensor) {
        let g = &self.g;
        (upload(&self.x, &[g.batch, g.cin, g.h, g.w]), upload(&self.w, &[g.cout, g.cin, g.kh, g.kw]))
    }
    fn label(&self) -> String {
        let g = &self.g;
        format!("{}x{}x{}x{} k{} s{} p{} -> {}", g.batch, g.cin, g.h, g.w, g.kh, g.stride, g.pad, g.cout)
    }
}

/// The kernel families this adapter runs; both sum moments.
fn kernels() -> Vec<Conv2dKernel> {
    let g = gpu();
    [Conv2dKernel::Subgroup, Conv2dKernel::Tiled].into_iter().filter(|k| k.available(&g)).collect()
}

/// Per channel (count, mean, sum of (y - mean)^2) from the tiles, combined in f64.
fn combined(m: &ChannelMoments, c: usize) -> Vec<(f64, f64, f64)> {
    let t = m.tiles().to_vec().unwrap();
    let tiles = t.len() / (4 * c);
    (0..c)
        .map(|ch| {
            let rows = &t[ch * tiles * 4..(ch + 1) * tiles * 4];
            let (mut n, mut sum) = (0.0f64, 0.0f64);
            for r in rows.chunks(4) {
                n += r[3] as f64;
                sum += r[0] as f64 + r[3] as f64 * r[2] as f64;
            }
            let mean = sum / n;
            let m2 = rows
                .chunks(4)
                .map(|r| {
                    let (s, s2, d, k) = (r[0] as f64, r[1] as f64, r[2] as f64 - mean, r[3] as f64);
                    s2 + 2.0 * d * s + k * d * d
                })
                .sum::<f64>();
            (n, mean, m2)
        })
        .collect()
}

#[test]
fn conv_moments_match_the_moments_of_the_reference_output() {
    for kernel in kernels() {
        for (i, &case) in CASES.iter().enumerate() {
            let conv = Conv::new(case, 700 + 3 * i as u64);
            check_moments(&conv, kernel);
        }
    }
}

fn check_moments(conv: &Conv, kernel: Conv2dKernel) {
    let (x, w) = conv.tensors();
    let (y, moments) = x.conv2d_moments_with(&w, conv.opts, kernel).unwrap();
    let want = cpu::forward(&conv.x, &conv.w, None, &conv.g);
    let label = format!("{kernel:?} {}", conv.label());
    assert_close(&format!("{label} output"), &y.to_vec().unwrap(), &want, 1e-4, 1e-5);
    let moments = moments.unwrap_or_else(|| panic!("{label}: no moments"));
    assert!(moments.describe(&y) && !moments.describe(&x));
    let g = &conv.g;
    let (mean, var) = bn_cpu::moments(&want, g.batch, g.cout, g.oh * g.ow);
    let per = (g.batch * g.oh * g.ow) as f64;
    for (ch, (n, m, m2)) in combined(&moments, g.cout).into_iter().enumerate() {
        assert_eq!(n, per, "{label} channel {ch}: outputs counted");
        let what = format!("{label} channel {ch}");
        assert!((m - mean[ch]).abs() <= 1e-5 * mean[ch].abs(), "{what}: mean {m} vs {}", mean[ch]);
        let v = m2 / n;
        assert!((v - var[ch]).abs() <= 1e-4 * var[ch] + 1e-6, "{what}: variance {v} vs {}", var[ch]);
    }
}

/// Output and running statistics of one train-mode norm given `moments` and without.
fn norm_outputs(
    y: &Tensor,
    moments: Option<&ChannelMoments>,
    relu: bool,
    residual: Option<&Tensor>,
) -> [Vec<f32>; 3] {
    let c = y.shape()[1];
    let (w, b) = (upload(&random(5, c, 0.5, 1.5), &[c]), upload(&random(6, c, -0.5, 0.5), &[c]));
    let (rm, rv) = (upload(&vec![0.5; c], &[c]), upload(&vec![2.0; c], &[c]));
    let norm = NormParams { weight: &w, bias: &b, running: Some((&rm, &rv)), moments };
    let out = y.batch_norm_params_act(norm, BatchNormOptions::default(), residual, relu).unwrap();
    [out.to_vec().unwrap(), rm.to_vec().unwrap(), rv.to_vec().unwrap()]
}

#[test]
fn norms_given_the_moments_match_norms_that_sum_their_input() {
    for kernel in kernels() {
        for (i, &case) in CASES.iter().enumerate() {
            let conv = Conv::new(case, 800 + 3 * i as u64);
            let (x, w) = conv.tensors();
            let (y, moments) = x.conv2d_moments_with(&w, conv.opts, kernel).unwrap();
            assert!(moments.is_some(), "{kernel:?} {}: no moments", conv.label());
            let residual = upload(&random(9, y.numel(), -1.0, 1.0), y.shape());
            for (relu, res) in [(true, None), (false, None), (true, Some(&residual))] {
                let got = norm_outputs(&y, moments.as_ref(), relu, res);
                let want = norm_outputs(&y, None, relu, res);
                for (name, (g, w)) in ["y", "running mean", "running var"].iter().zip(got.iter().zip(&want)) {
                    let what =
                        format!("{kernel:?} {} relu {relu} residual {}: {name}", conv.label(), res.is_some());
                    assert_close(&what, g, w, 1e-5, 1e-4);
                }
            }
        }
    }
}

#[test]
fn the_pooled_norm_and_the_norm_pair_take_the_moments_too() {
    // [N, C, H, W] outputs with H even and W a multiple of 4 (the pooling passes' layout).
    for (i, &case) in
        [(3, 4, 8, 12, 12, 3, 1, 1), (4, 8, 16, 8, 8, 1, 1, 0), (2, 3, 4, 16, 16, 3, 2, 1)].iter().enumerate()
    {
        let conv = Conv::new(case, 900 + 5 * i as u64);
        let other = Conv::new(case, 950 + 5 * i as u64);
        let (x, w) = conv.tensors();
        let (x2, w2) = other.tensors();
        let (y, m) = x.conv2d_moments(&w, conv.opts).unwrap();
        let (y2, m2) = x2.conv2d_moments(&w2, other.opts).unwrap();
        let c = y.shape()[1];
        let opts = BatchNormOptions::default();
        let params =
            |seed| (upload(&random(seed, c, 0.5, 1.5), &[c]), upload(&random(seed + 1, c, -0.5, 0.5), &[c]));
        let ((wa, ba), (wb, bb)) = (params(11), params(13));
        let running = || (upload(&vec![0.5; c], &[c]), upload(&vec![2.0; c], &[c]));
        let pooled = |moments| {
            let (rm, rv) = running();
            let norm = NormParams { weight: &wa, bias: &ba, running: Some((&rm, &rv)), moments };
            let out = y.batch_norm_relu_avg_pool2(norm, opts).unwrap();
            [out.to_vec().unwrap(), rm.to_vec().unwrap(), rv.to_vec().unwrap()]
        };
        let pair = |moments: Option<&ChannelMoments>, moments2: Option<&ChannelMoments>| {
            let ((rm, rv), (rm2, rv2)) = (running(), running());
            let first = NormParams { weight: &wa, bias: &ba, running: Some((&rm, &rv)), moments };
            let second =
                NormParams { weight: &wb, bias: &bb, running: Some((&rm2, &rv2)), moments: moments2 };
            let out = y.batch_norm_sum_relu(first, &y2, second, opts).unwrap();
            [out, rm, rv, rm2, rv2].map(|t| t.to_vec().unwrap())
        };
        let label = conv.label();
        for (k, (g, w)) in pooled(m.as_ref()).iter().zip(&pooled(None)).enumerate() {
            assert_close(&format!("{label} pooled, output {k}"), g, w, 1e-5, 1e-4);
        }
        // Both norms' moments, and only the first's (the pair then sums both inputs itself).
        let want = pair(None, None);
        for got in [pair(m.as_ref(), m2.as_ref()), pair(m.as_ref(), None)] {
            for (k, (g, w)) in got.iter().zip(&want).enumerate() {
                assert_close(&format!("{label} pair, output {k}"), g, w, 1e-5, 1e-4);
            }
        }
    }
}

#[test]
fn gradients_through_a_measured_norm_are_the_unmeasured_ones() {
    let conv = Conv::new((3, 4, 8, 12, 12, 3, 1, 1), 1000);
    let g = &conv.g;
    let c = g.cout;
    let gy = random(17, g.batch * c * g.oh * g.ow, -1.0, 1.0);
    let grads = |measured: bool| {
        let gpu = gpu();
        let x = Tensor::parameter(&gpu, &conv.x, &[g.batch, g.cin, g.h, g.w]).unwrap();
        let w = Tensor::parameter(&gpu, &conv.w, &[c, g.cin, g.kh, g.kw]).unwrap();
        let wn = Tensor::parameter(&gpu, &random(18, c, 0.5, 1.5), &[c]).unwrap();
        let bn = Tensor::parameter(&gpu, &random(19, c, -0.5, 0.5), &[c]).unwrap();
        let (y, moments) = x.conv2d_moments(&w, conv.opts).unwrap();
        let norm = NormParams {
            weight: &wn,
            bias: &bn,
            running: None,
            moments: moments.as_ref().filter(|_| measured),
        };
        let out = y.batch_norm_params_act(norm, BatchNormOptions::default(), None, true).unwrap();
        let seed = upload(&gy, out.shape());
        out.mul(&seed).unwrap().sum_all().unwrap().backward().unwrap();
        [x, w, wn, bn].map(|t| t.grad().unwrap().to_vec().unwrap())
    };
    for (name, (got, want)) in
        ["x", "weight", "norm weight", "norm bias"].iter().zip(grads(true).iter().zip(&grads(false)))
    {
        assert_close(&format!("d {name}"), got, want, 1e-5, 1e-4);
    }
}

#[test]
fn moments_of_another_tensor_are_an_error() {
    let conv = Conv::new((2, 3, 4, 8, 8, 3, 1, 1), 1100);
    let (x, w) = conv.tensors();
    let (y, moments) = x.conv2d_moments(&w, conv.opts).unwrap();
    let moments = moments.expect("moments on every kernel family");
    let c = y.shape()[1];
    let (wn, bn) = (upload(&vec![1.0; c], &[c]), upload(&vec![0.0; c], &[c]));
    let other = upload(&y.to_vec().unwrap(), y.shape());
    let norm = NormParams { weight: &wn, bias: &bn, running: None, moments: Some(&moments) };
    let err = other.batch_norm_params_act(norm, BatchNormOptions::default(), None, false).unwrap_err();
    assert!(err.to_string().contains("another tensor"), "{err}");
    // A view of the same storage in another shape is refused too.
    let flat = y.reshape(&[y.shape()[0], c, y.shape()[2] * y.shape()[3]]).unwrap();
    assert!(flat.batch_norm_params_act(norm, BatchNormOptions::default(), None, false).is_err());
}

/// In f16 the moments are of the values as stored (rounded to f16), which the norm reads: the
/// same outputs and statistics as the norm summing its f16 input itself.
#[test]
fn f16_moments_are_those_of_the_stored_values() {
    let gpu = gpu();
    if !gpu.supports_f16() {
        eprintln!("skipped: no SHADER_F16");
        return;
    }
    for (i, &case) in [CASES[0], CASES[1], CASES[3], CASES[4]].iter().enumerate() {
        let conv = Conv::new(case, 1200 + 3 * i as u64);
        let (x, w) = conv.tensors();
        let (x, w) =
            (x.to_dtype(decisionnce::Dtype::F16).unwrap(), w.to_dtype(decisionnce::Dtype::F16).unwrap());
        let (y, moments) = x.conv2d_moments(&w, conv.opts).unwrap();
        assert!(moments.is_some(), "{}", conv.label());
        let got = norm_outputs(&y, moments.as_ref(), true, None);
        let want = norm_outputs(&y, None, true, None);
        for (name, (g, w)) in ["y", "running mean", "running var"].iter().zip(got.iter().zip(&want)) {
            assert_close(&format!("f16 {}: {name}", conv.label()), g, w, 2e-3, 2e-3);
        }
    }
}

/// The pair's two norms given moments of different tilings: a 3x3 convolution's (columns across
/// the batch) and a wide 1x1's on the batched matmul (columns per image), of one output shape.
#[test]
fn the_norm_pair_takes_moments_of_two_tilings() {
    let conv = Conv::new((3, 4, 16, 10, 10, 3, 1, 1), 1300);
    let other = Conv::new((3, 8, 16, 10, 10, 1, 1, 0), 1310);
    let (x, w) = conv.tensors();
    let (x2, w2) = other.tensors();
    let (y, m) = x.conv2d_moments(&w, conv.opts).unwrap();
    let (y2, m2) = x2.conv2d_moments(&w2, other.opts).unwrap();
    assert_eq!(y.shape(), y2.shape());
    let (m, m2) = (m.expect("moments"), m2.expect("moments"));
    if Conv2dKernel::for_gpu(&gpu()) == Conv2dKernel::Subgroup {
        assert_ne!(m.tiles().shape(), m2.tiles().shape(), "the two tilings differ");
    }
    let c = y.shape()[1];
    let opts = BatchNormOptions::default();
    let (wa, ba) = (upload(&random(21, c, 0.5, 1.5), &[c]), upload(&random(22, c, -0.5, 0.5), &[c]));
    let (wb, bb) = (upload(&random(23, c, 0.5, 1.5), &[c]), upload(&random(24, c, -0.5, 0.5), &[c]));
    let pair = |first_moments, second_moments| {
        let running = || (upload(&vec![0.5; c], &[c]), upload(&vec![2.0; c], &[c]));
        let ((rm, rv), (rm2, rv2)) = (running(), running());
        let first = NormParams { weight: &wa, bias: &ba, running: Some((&rm, &rv)), moments: first_moments };
        let second =
            NormParams { weight: &wb, bias: &bb, running: Some((&rm2, &rv2)), moments: second_moments };
        let out = y.batch_norm_sum_relu(first, &y2, second, opts).unwrap();
        [out, rm, rv, rm2, rv2].map(|t| t.to_vec().unwrap())
    };
    for (k, (g, w)) in pair(Some(&m), Some(&m2)).iter().zip(&pair(None, None)).enumerate() {
        assert_close(&format!("pair of two tilings, output {k}"), g, w, 1e-5, 1e-4);
    }
}
