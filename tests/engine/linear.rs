//! The fused linear layer (bias and QuickGELU in the GEMM's stores) against the f64 CPU
//! reference and against the composition it replaces, on every matmul family.

use crate::common::*;
use decisionnce::Tensor;
use decisionnce::ops::matmul::cpu;
use decisionnce::ops::{Activation, MatmulKernel};

/// Every family this adapter runs, each with the cases to run on it: all of them on the
/// default family, two awkward ones (every epilogue store path) on the others, to keep the
/// shader compilations few.
fn kernels() -> Vec<(MatmulKernel, Vec<usize>)> {
    let g = gpu();
    let default = MatmulKernel::for_gpu(&g);
    [MatmulKernel::Subgroup, MatmulKernel::RegBlock, MatmulKernel::Tiled]
        .into_iter()
        .filter(|k| k.available(&g))
        .map(|k| (k, if k == default { (0..CASES.len()).collect() } else { vec![2, 5] }))
        .collect()
}

fn quick_gelu(z: f64) -> f64 {
    z / (1.0 + (-1.702 * z).exp())
}

/// (rows as [..] shape, in, out): one row, odd sizes, sizes off the tiles by one, a batch of sequences.
const CASES: [(&[usize], usize, usize); 6] =
    [(&[1], 1, 1), (&[7], 3, 5), (&[33], 13, 17), (&[2, 5], 64, 33), (&[65], 4, 128), (&[3, 11], 31, 9)];

/// The rows of an input [lead.., inputs] and its shape.
fn input_shape(lead: &[usize], inputs: usize) -> (usize, Vec<usize>) {
    let mut shape = lead.to_vec();
    shape.push(inputs);
    (lead.iter().product(), shape)
}

#[test]
fn forward_matches_the_cpu_reference_and_the_composition() {
    for (kernel, cases) in kernels() {
        for i in cases {
            let (lead, inputs, outputs) = CASES[i];
            let (rows, shape) = input_shape(lead, inputs);
            let xd = random(200 + i as u64, rows * inputs, -2.0, 2.0);
            let wd = random(210 + i as u64, outputs * inputs, -1.0, 1.0);
            let bd = random(220 + i as u64, outputs, -1.0, 1.0);
            let (x, w, b) = (upload(&xd, &shape), upload(&wd, &[outputs, inputs]), upload(&bd, &[outputs]));
            let xw = cpu::matmul(&xd, &wd, 1, rows, outputs, inputs, false, true, false);
            for act in [Activation::None, Activation::QuickGelu] {
                for with_bias in [false, true] {
                    let what = format!("{kernel:?} {shape:?} -> {outputs} {act:?} bias {with_bias}");
                    let bias = with_bias.then_some(&b);
                    let y = x.linear_fused(&w, bias, act, kernel).unwrap();
                    let mut want_shape = lead.to_vec();
                    want_shape.push(outputs);
                    assert_eq!(y.shape(), want_shape.as_slice(), "{what}");
                    let want: Vec<f32> = xw
                        .iter()
                        .enumerate()
                        .map(|(k, &v)| {
                            let z = v as f64 + if with_bias { bd[k % outputs] as f64 } else { 0.0 };
                            (if act == Activation::QuickGelu { quick_gelu(z) } else { z }) as f32
                        })
                        .collect();
                    assert_close(&what, &y.to_vec().unwrap(), &want, 1e-4, 1e-4);
                    let mut composed = x
                        .matmul_with(
                            &w,
                            decisionnce::ops::MatmulOptions { trans_a: false, trans_b: true },
                            kernel,
                        )
                        .unwrap();
                    if let Some(b) = bias {
                        composed = composed.add(b).unwrap();
                    }
                    if act == Activation::QuickGelu {
                        composed = composed.quick_gelu().unwrap();
                    }
                    assert_close(
                        &format!("{what} vs composition"),
                        &y.to_vec().unwrap(),
                        &composed.to_vec().unwrap(),
                        1e-6,
                        1e-5,
                    );
                }
            }
        }
    }
}

#[test]
fn gradients_match_the_composition_and_finite_differences() {
    let g = gpu();
    for (kernel, cases) in kernels() {
        for i in cases.into_iter().filter(|&i| i > 0) {
            let (lead, inputs, outputs) = CASES[i];
            let (rows, shape) = input_shape(lead, inputs);
            let xd = random(300 + i as u64, rows * inputs, -2.0, 2.0);
            let wd = random(310 + i as u64, outputs * inputs, -1.0, 1.0);
            let bd = random(320 + i as u64, outputs, -1.0, 1.0);
            let gd = random(330 + i as u64, rows * outputs, -1.0, 1.0);
            let mut out_shape = lead.to_vec();
            out_shape.push(outputs);
            let run = |fused: bool| -> Vec<Vec<f32>> {
                let leaf = |d: &[f32], s: &[usize]| Tensor::parameter(&g, d, s).unwrap();
                let (x, w, b) = (leaf(&xd, &shape), leaf(&wd, &[outputs, inputs]), leaf(&bd, &[outputs]));
                let y = if fused {
                    x.linear_fused(&w, Some(&b), Activation::QuickGelu, kernel).unwrap()
                } else {
                    let nt = decisionnce::ops::MatmulOptions { trans_a: false, trans_b: true };
                    x.matmul_with(&w, nt, kernel).unwrap().add(&b).unwrap().quick_gelu().unwrap()
                };
                y.mul(&upload(&gd, &out_shape)).unwrap().sum_all().unwrap().backward().unwrap();
                [&x, &w, &b].iter().map(|t| t.grad().unwrap().to_vec().unwrap()).collect()
            };
            let (got, want) = (run(true), run(false));
            for (name, (got, want)) in ["dx", "dweight", "dbias"].iter().zip(got.iter().zip(&want)) {
                assert_close(&format!("{kernel:?} {shape:?} -> {outputs}: {name}"), got, want, 1e-5, 1e-4);
            }
        }
    }
    let kernel = MatmulKernel::for_gpu(&g);
    let inputs = vec![
        (random(340, 3 * 5, -2.0, 2.0), vec![3, 5]),
        (random(341, 4 * 5, -1.0, 1.0), vec![4, 5]),
        (random(342, 4, -1.0, 1.0), vec![4]),
    ];
    check_gradients(
        "linear + bias + QuickGELU",
        &inputs,
        &|t| t[0].linear_fused(&t[1], Some(&t[2]), Activation::QuickGelu, kernel),
        1e-2,
        2e-2,
    );
}

#[test]
fn bad_shapes_are_errors() {
    let x = upload(&[1.0; 6], &[2, 3]);
    let w = upload(&[1.0; 12], &[4, 3]);
    for (what, result) in [
        ("bias", x.linear(&w, Some(&upload(&[0.0; 3], &[3])), Activation::None)),
        ("input", upload(&[1.0; 8], &[2, 4]).linear(&w, None, Activation::None)),
        ("weight", x.linear(&upload(&[1.0; 3], &[3]), None, Activation::None)),
    ] {
        let err = result.unwrap_err().to_string();
        assert!(err.contains(what), "{what}: {err}");
    }
}

#[test]
fn f16_linear_forward_and_backward() {
    use decisionnce::Dtype;
    let g = gpu();
    if !g.supports_f16() {
        return;
    }
    let f16 = |t: &Tensor| t.to_dtype(Dtype::F16);
    for (kernel, cases) in kernels() {
        for i in cases {
            let (lead, inputs, outputs) = CASES[i];
            let (rows, shape) = input_shape(lead, inputs);
            let xd = round16(random(300 + i as u64, rows * inputs, -2.0, 2.0));
            let wd = round16(random(310 + i as u64, outputs * inputs, -1.0, 1.0));
            let bd = round16(random(320 + i as u64, outputs, -1.0, 1.0));
            let up = |d: &[f32], s: &[usize]| Tensor::from_slice_dtype(&g, d, s, Dtype::F16).unwrap();
            let (x, w, b) = (up(&xd, &shape), up(&wd, &[outputs, inputs]), up(&bd, &[outputs]));
            let xw = cpu::matmul(&xd, &wd, 1, rows, outputs, inputs, false, true, false);
            for act in [Activation::None, Activation::QuickGelu] {
                let what = format!("f16 {kernel:?} {shape:?} -> {outputs} {act:?}");
                let y = x.linear_fused(&w, Some(&b), act, kernel).unwrap();
                assert_eq!(y.dtype(), Dtype::F16, "{what}");
                let want: Vec<f32> = xw
                    .iter()
                    .enumerate()
                    .map(|(k, &v)| {
                        let z = v as f64 + bd[k % outputs] as f64;
                        (if act == Activation::QuickGelu { quick_gelu(z) } else { z }) as f32
                    })
                    .collect();
                // f32 accumulation, then one rounding to f16 (QuickGELU's pre-activation too).
                let atol = inputs as f32 * 2f32.powi(-20) + 2f32.powi(-14);
                assert_close(&what, &y.to_vec().unwrap(), &want, atol, 2f32.powi(-10));
                // The composition (f16 matmul, add, QuickGELU) agrees as closely.
                let mut composed = x
                    .matmul_t(&w, decisionnce::ops::MatmulOptions { trans_a: false, trans_b: true })
                    .unwrap()
                    .add(&b)
                    .unwrap();
                if act == Activation::QuickGelu {
                    composed = composed.quick_gelu().unwrap();
                }
                let largest = xw.iter().fold(0f32, |m, v| m.max(v.abs()));
                let atol = atol + largest * 2f32.powi(-11);
                assert_close(
                    &format!("{what} composed"),
                    &composed.to_vec().unwrap(),
                    &want,
                    atol,
                    2f32.powi(-9),
                );
            }
        }
    }
    // Gradients of x, W and b through the fused f16 layer (the bias sum in f32, stored f16).
    for act in [Activation::None, Activation::QuickGelu] {
        check_gradients(
            &format!("f16 linear {act:?}"),
            &[
                (random(11, 3 * 4, -1.0, 1.0), vec![3, 4]),
                (random(12, 5 * 4, -1.0, 1.0), vec![5, 4]),
                (random(13, 5, -1.0, 1.0), vec![5]),
            ],
            &|t| {
                f16(&t[0])?
                    .linear_fused(&f16(&t[1])?, Some(&f16(&t[2])?), act, MatmulKernel::for_gpu(&gpu()))?
                    .to_dtype(Dtype::F32)
            },
            0.1,
            4e-2,
        );
    }
}

/// An f32 layer on f16 activations reads an f16 copy of its weights; inside `cache_casts` two
/// forwards share one copy (one cast dispatch, not two), with the same outputs and the same f32
/// weight gradients as casting at each use.
#[test]
fn f16_weight_copies_are_cast_once_inside_cache_casts() {
    use decisionnce::nn::{Linear, cache_casts};
    use decisionnce::{Dtype, Gpu};
    // A device of its own: the dispatch counts of the shared one include other tests' work.
    let g = Gpu::from_env().unwrap();
    if !g.supports_f16() {
        eprintln!("skipped: the adapter has no SHADER_F16");
        return;
    }
    let w = Tensor::parameter(&g, &random(1, 6 * 5, -1.0, 1.0), &[6, 5]).unwrap();
    let layer = Linear::new("fc", w.clone(), None).unwrap();
    let x =
        Tensor::from_slice(&g, &random(2, 3 * 5, -1.0, 1.0), &[3, 5]).unwrap().to_dtype(Dtype::F16).unwrap();
    let run = |cached: bool| {
        w.zero_grad();
        let _casts = cached.then(cache_casts);
        g.sync().unwrap();
        let before = g.dispatch_stats().dispatches;
        let a = layer.forward(&x).unwrap();
        let b = layer.forward(&x).unwrap();
        let dispatches = g.dispatch_stats().dispatches - before;
        a.add(&b).unwrap().to_dtype(Dtype::F32).unwrap().sum_all().unwrap().backward().unwrap();
        let grad = w.grad().unwrap();
        assert_eq!(grad.dtype(), Dtype::F32);
        (dispatches, a.to_vec().unwrap(), b.to_vec().unwrap(), grad.to_vec().unwrap())
    };
    let (plain, cached) = (run(false), run(true));
    // Each forward: the cast and the GEMM; cached, the second forward's cast is not made.
    assert_eq!((plain.0, cached.0), (4, 3));
    assert_eq!((&plain.1, &plain.2, &plain.3), (&cached.1, &cached.2, &cached.3));
}
