use crate::common::*;
use decisionnce::Tensor;
use decisionnce::ops::batchnorm::cpu;
use decisionnce::ops::{BatchNormKernel, BatchNormOptions, NormParams};

fn kernels() -> Vec<BatchNormKernel> {
    let g = gpu();
    [BatchNormKernel::Subgroup, BatchNormKernel::Workgroup].into_iter().filter(|k| k.available(&g)).collect()
}

/// [N, C, ...] shapes: batch 1, one channel with many values (several partial chunks), a
/// single value per image, odd sizes, and rank 2 (BatchNorm1d); the last three have H*W a
/// multiple of 4, which the vectorised passes take (one item per plane at 2x2, many chunks at
/// 64x64).
const SHAPES: [&[usize]; 10] = [
    &[1, 3, 5, 7],
    &[2, 17, 3, 3],
    &[4, 1, 33, 33],
    &[3, 5, 1, 1],
    &[5, 2, 41, 43],
    &[7, 6],
    &[2, 64, 9, 9],
    &[3, 5, 4, 4],
    &[2, 3, 2, 2],
    &[4, 1, 64, 64],
];

fn dims(shape: &[usize]) -> (usize, usize, usize) {
    (shape[0], shape[1], shape[2..].iter().product())
}

fn params(c: usize, seed: u64) -> (Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>) {
    (
        random(seed, c, 0.5, 1.5),
        random(seed + 1, c, -0.5, 0.5),
        random(seed + 2, c, -1.0, 1.0),
        random(seed + 3, c, 0.5, 2.0),
    )
}

#[test]
fn train_forward_and_running_statistics_match_pytorch_formula() {
    let opts = BatchNormOptions::default();
    for kernel in kernels() {
        for (i, shape) in SHAPES.iter().enumerate() {
            train_case(kernel, i, shape, opts);
        }
    }
}

fn train_case(kernel: BatchNormKernel, i: usize, shape: &[usize], opts: BatchNormOptions) {
    let (n, c, hw) = dims(shape);
    // Values far from zero: the statistics must not cancel.
    let xd = random(i as u64, n * c * hw, 4.0, 6.0);
    let (wd, bd, mut rm, mut rv) = params(c, 10 + i as u64);
    let (rm_t, rv_t) = (upload(&rm, &[c]), upload(&rv, &[c]));
    let x = upload(&xd, shape);
    let (w, b) = (upload(&wd, &[c]), upload(&bd, &[c]));
    // Two steps: the running update compounds.
    for step in 0..2 {
        let y = x.batch_norm_with(&w, &b, Some((&rm_t, &rv_t)), opts, kernel).unwrap();
        let (mean, var) = cpu::moments(&xd, n, c, hw);
        let want = cpu::normalize(&xd, n, c, hw, &mean, &var, &wd, &bd, opts.eps);
        assert_close(&format!("{kernel:?} {shape:?} y step {step}"), &y.to_vec().unwrap(), &want, 1e-4, 1e-4);
        cpu::running_update(&mut rm, &mut rv, &mean, &var, n * hw, opts.momentum);
        assert_close(&format!("{kernel:?} {shape:?} running mean"), &rm_t.to_vec().unwrap(), &rm, 1e-5, 1e-5);
        assert_close(&format!("{kernel:?} {shape:?} running var"), &rv_t.to_vec().unwrap(), &rv, 1e-5, 1e-4);
    }
    // Without running statistics nothing else is touched.
    let y = x.batch_norm_with(&w, &b, None, opts, kernel).unwrap();
    let (mean, var) = cpu::moments(&xd, n, c, hw);
    let want = cpu::normalize(&xd, n, c, hw, &mean, &var, &wd, &bd, opts.eps);
    assert_close(&format!("{shape:?} y no running"), &y.to_vec().unwrap(), &want, 1e-4, 1e-4);
}

#[test]
fn eval_forward_uses_running_statistics_and_leaves_them() {
    let opts = BatchNormOptions::eval();
    for (i, shape) in SHAPES.iter().enumerate() {
        let (n, c, hw) = dims(shape);
        let xd = random(20 + i as u64, n * c * hw, -2.0, 2.0);
        let (wd, bd, rm, rv) = params(c, 30 + i as u64);
        let (rm_t, rv_t) = (upload(&rm, &[c]), upload(&rv, &[c]));
        let y =
            upload(&xd, shape).batch_norm(&upload(&wd, &[c]), &upload(&bd, &[c]), Some((&rm_t, &rv_t)), opts);
        let mean: Vec<f64> = rm.iter().map(|&v| v as f64).collect();
        let var: Vec<f64> = rv.iter().map(|&v| v as f64).collect();
        let want = cpu::normalize(&xd, n, c, hw, &mean, &var, &wd, &bd, opts.eps);
        assert_close(&format!("{shape:?} eval"), &y.unwrap().to_vec().unwrap(), &want, 1e-5, 1e-5);
        assert_eq!(rm_t.to_vec().unwrap(), rm);
        assert_eq!(rv_t.to_vec().unwrap(), rv);
    }
}

#[test]
fn backward_matches_reference_train_and_eval() {
    let g = gpu();
    for (training, kernel) in
        [true, false].into_iter().flat_map(|t| kernels().into_iter().map(move |k| (t, k)))
    {
        let opts = BatchNormOptions { training, ..Default::default() };
        for (i, shape) in SHAPES.iter().enumerate() {
            let (n, c, hw) = dims(shape);
            let xd = random(40 + i as u64, n * c * hw, -1.0, 3.0);
            let gd = random(50 + i as u64, n * c * hw, -1.0, 1.0);
            let (wd, bd, rm, rv) = params(c, 60 + i as u64);
            let x = Tensor::parameter(&g, &xd, shape).unwrap();
            let w = Tensor::parameter(&g, &wd, &[c]).unwrap();
            let b = Tensor::parameter(&g, &bd, &[c]).unwrap();
            let (rm_t, rv_t) = (upload(&rm, &[c]), upload(&rv, &[c]));
            let y = x.batch_norm_with(&w, &b, Some((&rm_t, &rv_t)), opts, kernel).unwrap();
            y.backward_with(&upload(&gd, shape)).unwrap();
            let (mean, var) = if training {
                cpu::moments(&xd, n, c, hw)
            } else {
                (rm.iter().map(|&v| v as f64).collect(), rv.iter().map(|&v| v as f64).collect())
            };
            let (dx, dw, db) = cpu::backward(&xd, &gd, n, c, hw, &mean, &var, &wd, opts.eps, training);
            let what = format!("{kernel:?} {shape:?} training={training}");
            let tol = 1e-4 * ((n * hw) as f32).sqrt();
            assert_close(&format!("{what} dx"), &x.grad().unwrap().to_vec().unwrap(), &dx, tol, 1e-3);
            assert_close(&format!("{what} dweight"), &w.grad().unwrap().to_vec().unwrap(), &dw, tol, 1e-3);
            assert_close(&format!("{what} dbias"), &b.grad().unwrap().to_vec().unwrap(), &db, tol, 1e-3);
        }
    }
}

#[test]
fn gradients_match_finite_differences() {
    let shape = vec![2, 3, 3, 2];
    let xd = random(70, 36, -1.0, 2.0);
    let (wd, bd, rm, rv) = params(3, 71);
    let inputs = [(xd, shape), (wd, vec![3]), (bd, vec![3])];
    check_gradients(
        "batch_norm train",
        &inputs,
        &|t| t[0].batch_norm(&t[1], &t[2], None, BatchNormOptions::default()),
        1e-2,
        2e-2,
    );
    let (rm_t, rv_t) = (upload(&rm, &[3]), upload(&rv, &[3]));
    check_gradients(
        "batch_norm eval",
        &inputs,
        &|t| t[0].batch_norm(&t[1], &t[2], Some((&rm_t, &rv_t)), BatchNormOptions::eval()),
        1e-2,
        2e-2,
    );
}

#[test]
fn bad_arguments_are_errors() {
    let x = upload(&[1.0; 12], &[2, 3, 2]);
    let (w, b) = (upload(&[1.0; 3], &[3]), upload(&[0.0; 3], &[3]));
    let train = BatchNormOptions::default();
    assert!(x.batch_norm(&upload(&[1.0; 2], &[2]), &b, None, train).is_err(), "weight length");
    assert!(x.batch_norm(&w, &b, None, BatchNormOptions::eval()).is_err(), "eval without running stats");
    assert!(x.batch_norm(&w, &b, Some((&w, &upload(&[1.0; 4], &[4]))), train).is_err(), "running var length");
    let single = upload(&[1.0; 3], &[1, 3, 1, 1]);
    assert!(single.batch_norm(&w, &b, None, train).is_err(), "one value per channel in train mode");
    assert!(x.batch_norm(&w, &b, Some((&w, &b)), train).is_err(), "running stats aliasing the parameters");
    let (rm, rv) = (upload(&[0.0; 3], &[3]), upload(&[1.0; 3], &[3]));
    assert!(x.batch_norm(&w, &b, Some((&rm, &rm)), train).is_err(), "one buffer for mean and var");
    assert!(single.batch_norm(&w, &b, Some((&rm, &rv)), BatchNormOptions::eval()).is_ok());
    assert!(upload(&[1.0; 3], &[3]).batch_norm(&w, &b, None, train).is_err(), "rank 1");
}

/// Inputs of one batchnorm comparison: x, the residual, the output gradient, and the
/// parameters with running statistics.
struct BnCase {
    shape: Vec<usize>,
    x: Vec<f32>,
    residual: Vec<f32>,
    gy: Vec<f32>,
    params: (Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>),
}

impl BnCase {
    fn new(shape: &[usize], seed: u64) -> Self {
        let numel: usize = shape.iter().product();
        Self {
            shape: shape.to_vec(),
            x: random(seed, numel, -2.0, 3.0),
            residual: random(seed + 10, numel, -1.0, 1.0),
            gy: random(seed + 20, numel, -1.0, 1.0),
            params: params(shape[1], seed + 30),
        }
    }

    /// `forward(x, weight, bias, running, residual)` on fresh leaves and running statistics,
    /// then backward from `gy`: the output, the gradients of x, weight, bias and the residual,
    /// and the running statistics after.
    #[allow(clippy::type_complexity)]
    fn run(
        &self,
        forward: &dyn Fn(&Tensor, &Tensor, &Tensor, (&Tensor, &Tensor), &Tensor) -> Tensor,
    ) -> Vec<Vec<f32>> {
        let g = gpu();
        let c = self.shape[1];
        let (wd, bd, rm, rv) = &self.params;
        let leaf = |d: &[f32], s: &[usize]| Tensor::parameter(&g, d, s).unwrap();
        let (x, w, b, r) =
            (leaf(&self.x, &self.shape), leaf(wd, &[c]), leaf(bd, &[c]), leaf(&self.residual, &self.shape));
        let (rm_t, rv_t) = (upload(rm, &[c]), upload(rv, &[c]));
        let y = forward(&x, &w, &b, (&rm_t, &rv_t), &r);
        y.mul(&upload(&self.gy, &self.shape)).unwrap().sum_all().unwrap().backward().unwrap();
        let grad = |t: &Tensor| t.grad().map(|g| g.to_vec().unwrap()).unwrap_or_default();
        vec![
            y.to_vec().unwrap(),
            grad(&x),
            grad(&w),
            grad(&b),
            grad(&r),
            rm_t.to_vec().unwrap(),
            rv_t.to_vec().unwrap(),
        ]
    }
}

fn assert_same_outputs(what: &str, got: &[Vec<f32>], want: &[Vec<f32>]) {
    let names = ["y", "dx", "dweight", "dbias", "dresidual", "running mean", "running var"];
    for ((name, got), want) in names.iter().zip(got).zip(want) {
        assert_eq!(got.len(), want.len(), "{what}: {name} sizes");
        assert_close(&format!("{what}: {name}"), got, want, 1e-5, 1e-4);
    }
}

/// relu(bn(x) + residual) fused into the norm's passes equals the composition of single ops
/// (batchnorm, add, relu), forward and every gradient, in train and eval mode, with each part of
/// the epilogue on its own and together.
#[test]
fn fused_epilogue_matches_the_unfused_composition() {
    let shapes: [&[usize]; 5] = [&[2, 3, 5, 7], &[3, 5, 1, 1], &[1, 4, 33, 17], &[4, 6], &[2, 3, 4, 8]];
    for kernel in kernels() {
        for (i, shape) in shapes.iter().enumerate() {
            let case = BnCase::new(shape, 40 + i as u64);
            for opts in [BatchNormOptions::default(), BatchNormOptions::eval()] {
                for (residual, relu) in [(false, true), (true, false), (true, true)] {
                    let fused = case.run(&|x, w, b, running, r| {
                        x.batch_norm_fused(w, b, Some(running), opts, kernel, residual.then_some(r), relu)
                            .unwrap()
                    });
                    let composed = case.run(&|x, w, b, running, r| {
                        let mut y = x.batch_norm_with(w, b, Some(running), opts, kernel).unwrap();
                        if residual {
                            y = y.add(r).unwrap();
                        }
                        if relu { y.relu().unwrap() } else { y }
                    });
                    let what = format!(
                        "{kernel:?} {shape:?} train {} residual {residual} relu {relu}",
                        opts.training
                    );
                    assert_same_outputs(&what, &fused, &composed);
                }
            }
        }
    }
}

/// A ReLU after a residual masks by relu(bn(x) + residual) > 0 even when the residual needs no
/// gradient (the backward then has no residual of its own to write): only a norm with no
/// residual at all may take its mask from x * scale + shift. Train and eval mode, one chunk per
/// channel and several, scalar and vectorised layouts.
#[test]
fn a_residual_without_gradient_still_masks_by_the_output() {
    let shapes: [&[usize]; 3] = [&[2, 3, 5, 7], &[4, 2, 32, 32], &[3, 5, 2, 4]];
    for kernel in kernels() {
        for (i, shape) in shapes.iter().enumerate() {
            let case = BnCase::new(shape, 70 + i as u64);
            for opts in [BatchNormOptions::default(), BatchNormOptions::eval()] {
                let fused = case.run(&|x, w, b, running, r| {
                    x.batch_norm_fused(w, b, Some(running), opts, kernel, Some(&r.detach()), true).unwrap()
                });
                let composed = case.run(&|x, w, b, running, r| {
                    let y = x.batch_norm_with(w, b, Some(running), opts, kernel).unwrap();
                    y.add(&r.detach()).unwrap().relu().unwrap()
                });
                let what = format!("{kernel:?} {shape:?} train {} constant residual", opts.training);
                assert_same_outputs(&what, &fused, &composed);
            }
        }
    }
}

/// The train-mode statistics (and their gradient sums) combined inside the element pass that
/// follows equal the three-pass reference that finishes them in a pass of their own: output,
/// running statistics and every gradient, for each epilogue, on shapes with one chunk per
/// channel and with more chunks than a workgroup has lanes.
#[test]
fn statistics_finished_inside_the_element_pass_match_a_finish_pass_of_their_own() {
    // The last three take the channel-grouped passes on a CPU adapter without a residual (a
    // plane of one workgroup step: 8x8 at 16 lanes, 32x32 at the workgroup variant's 256).
    let shapes: [&[usize]; 9] = [
        &[2, 3, 5, 7],
        &[3, 5, 1, 1],
        &[4, 1, 33, 33],
        &[2, 3, 67, 71],
        &[9, 6],
        &[4, 1, 32, 64],
        &[5, 8, 8, 8],
        &[70, 4, 8, 8],
        &[3, 4, 32, 32],
    ];
    for kernel in kernels() {
        for (i, shape) in shapes.iter().enumerate() {
            let case = BnCase::new(shape, 140 + i as u64);
            for (residual, relu) in [(false, false), (false, true), (true, false), (true, true)] {
                let run = |finish_in_pass: bool| {
                    let opts = BatchNormOptions { finish_in_pass, ..Default::default() };
                    case.run(&|x, w, b, running, r| {
                        x.batch_norm_fused(w, b, Some(running), opts, kernel, residual.then_some(r), relu)
                            .unwrap()
                    })
                };
                let what = format!("{kernel:?} {shape:?} residual {residual} relu {relu}");
                assert_same_outputs(&what, &run(true), &run(false));
            }
        }
    }
}

/// The vectorised passes (four elements per load where H*W is a multiple of 4) equal the scalar
/// ones: output, running statistics and every gradient, in each mode and epilogue, with one item
/// per plane (2x2), one chunk per channel, and more chunks than a workgroup has lanes.
#[test]
fn vectorised_passes_match_the_scalar_ones() {
    let shapes: [&[usize]; 4] = [&[3, 5, 2, 2], &[2, 3, 4, 12], &[4, 1, 64, 64], &[1, 2, 8, 4]];
    for kernel in kernels() {
        for (i, shape) in shapes.iter().enumerate() {
            let case = BnCase::new(shape, 240 + i as u64);
            for (training, finish_in_pass) in [(true, true), (true, false), (false, true)] {
                for (residual, relu) in [(false, false), (false, true), (true, false), (true, true)] {
                    let run = |vectorize: bool| {
                        let opts =
                            BatchNormOptions { training, finish_in_pass, vectorize, ..Default::default() };
                        case.run(&|x, w, b, running, r| {
                            x.batch_norm_fused(w, b, Some(running), opts, kernel, residual.then_some(r), relu)
                                .unwrap()
                        })
                    };
                    let what = format!(
                        "{kernel:?} {shape:?} train {training} finish in pass {finish_in_pass} residual \
                         {residual} relu {relu}"
                    );
                    assert_same_outputs(&what, &run(true), &run(false));
                }
            }
        }
    }
}

/// The finishing passes' gradients (running statistics given, so train mode takes them).
#[test]
fn finishing_pass_gradients_match_finite_differences() {
    let g = gpu();
    let inputs = vec![
        (random(180, 3 * 2 * 5 * 3, -2.0, 2.0), vec![3, 2, 5, 3]),
        (random(181, 2, 0.5, 1.5), vec![2]),
        (random(182, 2, -0.5, 0.5), vec![2]),
        (random(183, 3 * 2 * 5 * 3, -1.0, 1.0), vec![3, 2, 5, 3]),
    ];
    let (rm, rv) = (upload(&[0.0; 2], &[2]), upload(&[1.0; 2], &[2]));
    let kernel = BatchNormKernel::for_gpu(&g);
    for relu in [false, true] {
        check_gradients(
            &format!("batch_norm finishing in the pass, residual, relu {relu}"),
            &inputs,
            &|t| {
                let opts = BatchNormOptions::default();
                t[0].batch_norm_fused(&t[1], &t[2], Some((&rm, &rv)), opts, kernel, Some(&t[3]), relu)
            },
            1e-3,
            2e-2,
        );
    }
    // Without a residual, on the channel-grouped passes (8x8 maps of four channels).
    let grouped = vec![
        (random(184, 4 * 8 * 8, -2.0, 2.0), vec![1, 4, 8, 8]),
        (random(185, 4, 0.5, 1.5), vec![4]),
        (random(186, 4, -0.5, 0.5), vec![4]),
    ];
    let (rm, rv) = (upload(&[0.0; 4], &[4]), upload(&[1.0; 4], &[4]));
    for relu in [false, true] {
        check_gradients(
            &format!("batch_norm finishing in the pass, channel groups, relu {relu}"),
            &grouped,
            &|t| {
                let opts = BatchNormOptions::default();
                t[0].batch_norm_fused(&t[1], &t[2], Some((&rm, &rv)), opts, kernel, None, relu)
            },
            1e-3,
            2e-2,
        );
    }
}

#[test]
fn fused_epilogue_gradients_match_finite_differences() {
    let inputs = vec![
        (random(80, 2 * 3 * 4 * 4, -2.0, 2.0), vec![2, 3, 4, 4]),
        (random(81, 3, 0.5, 1.5), vec![3]),
        (random(82, 3, -0.5, 0.5), vec![3]),
        (random(83, 2 * 3 * 4 * 4, -1.0, 1.0), vec![2, 3, 4, 4]),
    ];
    let kernel = BatchNormKernel::for_gpu(&gpu());
    check_gradients(
        "batch_norm + residual + relu, train",
        &inputs,
        &|t| {
            t[0].batch_norm_fused(&t[1], &t[2], None, BatchNormOptions::default(), kernel, Some(&t[3]), true)
        },
        1e-3,
        2e-2,
    );
}

#[test]
fn a_residual_of_another_shape_is_an_error() {
    let x = upload(&[1.0; 12], &[2, 3, 2]);
    let (w, b) = (upload(&[1.0; 3], &[3]), upload(&[0.0; 3], &[3]));
    let r = upload(&[1.0; 6], &[1, 3, 2]);
    let kernel = BatchNormKernel::for_gpu(&gpu());
    let err =
        x.batch_norm_fused(&w, &b, None, BatchNormOptions::default(), kernel, Some(&r), true).unwrap_err();
    assert!(err.to_string().contains("residual"), "{err}");
}

/// Two norms of one shape summed before a ReLU, relu(bn(x) + bn2(x2)), on fresh leaves: the
/// output, then from `gy` the gradients of x, weight, bias, x2, weight2, bias2, and the four
/// running statistics after (empty when `running` is off: none given, as a replayed forward).
struct PairCase {
    first: BnCase,
    second: BnCase,
}

impl PairCase {
    fn new(shape: &[usize], seed: u64) -> Self {
        Self { first: BnCase::new(shape, seed), second: BnCase::new(shape, seed + 100) }
    }

    fn run(&self, running: bool, forward: &dyn Fn(&[Tensor], [NormParams; 2]) -> Tensor) -> Vec<Vec<f32>> {
        self.run_as(decisionnce::Dtype::F32, running, forward)
    }

    /// `run` with x, x2 and the output gradient stored as `dtype` (the parameters and the
    /// statistics stay f32).
    fn run_as(
        &self,
        dtype: decisionnce::Dtype,
        running: bool,
        forward: &dyn Fn(&[Tensor], [NormParams; 2]) -> Tensor,
    ) -> Vec<Vec<f32>> {
        let g = gpu();
        let (shape, c) = (&self.first.shape, self.first.shape[1]);
        let leaf = |d: &[f32], s: &[usize]| Tensor::parameter(&g, d, s).unwrap();
        let input = |d: &[f32]| Tensor::from_slice_dtype(&g, d, shape, dtype).unwrap().requires_grad_();
        let mut leaves = Vec::new();
        let mut stats = Vec::new();
        for case in [&self.first, &self.second] {
            let (wd, bd, rm, rv) = &case.params;
            leaves.extend([input(&case.x), leaf(wd, &[c]), leaf(bd, &[c])]);
            stats.push((upload(rm, &[c]), upload(rv, &[c])));
        }
        let norm = |i: usize| NormParams {
            weight: &leaves[3 * i + 1],
            bias: &leaves[3 * i + 2],
            running: running.then_some((&stats[i].0, &stats[i].1)),
            moments: None,
        };
        let y = forward(&leaves, [norm(0), norm(1)]);
        let gy = Tensor::from_slice_dtype(&g, &self.first.gy, shape, dtype).unwrap();
        y.mul(&gy).unwrap().sum_all().unwrap().backward().unwrap();
        let mut out = vec![y.to_vec().unwrap()];
        out.extend(leaves.iter().map(|t| t.grad().map(|g| g.to_vec().unwrap()).unwrap_or_default()));
        for (m, v) in &stats {
            out.extend([m.to_vec().unwrap(), v.to_vec().unwrap()]);
        }
        out
    }
}

/// The composition the pair replaces: each norm on its own, then the sum and the ReLU.
fn pair_composed(
    t: &[Tensor],
    [a, b]: [NormParams; 2],
    opts: BatchNormOptions,
    kernel: BatchNormKernel,
) -> Tensor {
    let y = t[0].batch_norm_with(a.weight, a.bias, a.running, opts, kernel).unwrap();
    let z = t[3].batch_norm_with(b.weight, b.bias, b.running, opts, kernel).unwrap();
    y.add(&z).unwrap().relu().unwrap()
}

/// relu(bn(x) + bn2(x2)) in the pair's passes equals the composition of single norms, an add
/// and a ReLU: output, all six gradients and the four running statistics, with running
/// statistics updated and without (left untouched), on one chunk per channel and many, scalar
/// and vectorised layouts, one channel and many; and the channel-grouped passes of a CPU
/// adapter, where a plane is one workgroup step (8x8 maps at 16 lanes, 32x32 at the workgroup
/// variant's 256): one chunk of images, three with a short last one, two groups.
#[test]
fn norm_pair_matches_the_composition_of_two_norms() {
    let shapes: [&[usize]; 9] = [
        &[2, 3, 5, 7],
        &[3, 5, 1, 1],
        &[4, 1, 33, 33],
        &[2, 3, 4, 8],
        &[4, 2, 32, 32],
        &[9, 6],
        &[5, 8, 8, 8],
        &[70, 4, 8, 8],
        &[3, 4, 32, 32],
    ];
    let opts = BatchNormOptions::default();
    let names = ["y", "dx", "dweight", "dbias", "dx2", "dweight2", "dbias2", "rm", "rv", "rm2", "rv2"];
    for kernel in kernels() {
        for (i, shape) in shapes.iter().enumerate() {
            let case = PairCase::new(shape, 400 + 7 * i as u64);
            for running in [true, false] {
                let fused = case.run(running, &|t, [a, b]| {
                    t[0].batch_norm_pair_fused(a, &t[3], b, opts, kernel).unwrap()
                });
                let composed = case.run(running, &|t, norms| pair_composed(t, norms, opts, kernel));
                assert_eq!(fused.len(), names.len());
                for ((name, got), want) in names.iter().zip(&fused).zip(&composed) {
                    assert!(!got.is_empty(), "{kernel:?} {shape:?}: {name} missing");
                    let what = format!("{kernel:?} {shape:?} running {running}: {name}");
                    assert_close(&what, got, want, 1e-5, 1e-4);
                }
            }
        }
    }
}

/// The pair on f16 activations (f32 sums and statistics) against the same pair in f32 on the
/// same f16-rounded values: within f16's rounding of what it stores.
#[test]
fn norm_pair_in_f16_matches_f32() {
    if !f16_or_skip("norm_pair_in_f16_matches_f32") {
        return;
    }
    let opts = BatchNormOptions::default();
    let shapes: [&[usize]; 4] = [&[2, 3, 5, 7], &[2, 3, 4, 8], &[4, 1, 32, 32], &[3, 8, 8, 8]];
    for kernel in kernels() {
        for (i, shape) in shapes.iter().enumerate() {
            let mut case = PairCase::new(shape, 500 + 7 * i as u64);
            for part in [&mut case.first, &mut case.second] {
                part.x = round16(std::mem::take(&mut part.x));
                part.gy = round16(std::mem::take(&mut part.gy));
            }
            let fused = |t: &[Tensor], [a, b]: [NormParams; 2]| {
                t[0].batch_norm_pair_fused(a, &t[3], b, opts, kernel).unwrap()
            };
            let half = case.run_as(decisionnce::Dtype::F16, true, &fused);
            let full = case.run(true, &fused);
            for (k, (got, want)) in half.iter().zip(&full).enumerate() {
                assert_close(&format!("f16 {kernel:?} {shape:?} output {k}"), got, want, 2e-2, 1e-2);
            }
        }
    }
}

/// The pair's gradients by finite differences, on a plain walk and on the channel-grouped passes
/// (8x8 maps of four channels, one workgroup step a plane on lavapipe).
#[test]
fn norm_pair_gradients_match_finite_differences() {
    for (k, shape) in [vec![3, 2, 5, 3], vec![1, 4, 8, 8]].into_iter().enumerate() {
        let (numel, c) = (shape.iter().product(), shape[1]);
        let seed = 480 + 10 * k as u64;
        let inputs = vec![
            (random(seed, numel, -2.0, 2.0), shape.clone()),
            (random(seed + 1, c, 0.5, 1.5), vec![c]),
            (random(seed + 2, c, -0.5, 0.5), vec![c]),
            (random(seed + 3, numel, -1.0, 3.0), shape.clone()),
            (random(seed + 4, c, 0.5, 1.5), vec![c]),
            (random(seed + 5, c, -0.5, 0.5), vec![c]),
        ];
        let running = [
            (upload(&vec![0.0; c], &[c]), upload(&vec![1.0; c], &[c])),
            (upload(&vec![0.0; c], &[c]), upload(&vec![1.0; c], &[c])),
        ];
        let kernel = BatchNormKernel::for_gpu(&gpu());
        check_gradients(
            &format!("relu(batch_norm(x) + batch_norm(x2)), train, {shape:?}"),
            &inputs,
            &|t| {
                let norm = |i: usize| NormParams {
                    weight: &t[3 * i + 1],
                    bias: &t[3 * i + 2],
                    running: Some((&running[i].0, &running[i].1)),
                    moments: None,
                };
                t[0].batch_norm_pair_fused(norm(0), &t[3], norm(1), BatchNormOptions::default(), kernel)
            },
            1e-3,
            2e-2,
        );
    }
}

/// What the fused pair cannot run is refused with the reason, and the public op falls back to
/// the composition there (eval mode).
#[test]
fn norm_pair_bad_arguments_are_errors() {
    let g = gpu();
    let x = upload(&random(490, 24, -1.0, 1.0), &[2, 3, 4]);
    let (w, b) = (upload(&[1.0; 3], &[3]), upload(&[0.0; 3], &[3]));
    let (rm, rv) = (upload(&[0.0; 3], &[3]), upload(&[1.0; 3], &[3]));
    let (rm2, rv2) = (upload(&[0.0; 3], &[3]), upload(&[1.0; 3], &[3]));
    let kernel = BatchNormKernel::for_gpu(&g);
    let train = BatchNormOptions::default();
    let norm = |running| NormParams { weight: &w, bias: &b, running, moments: None };
    let err =
        |x2: &Tensor, a, b2, opts| x.batch_norm_pair_fused(a, x2, b2, opts, kernel).unwrap_err().to_string();
    let other = upload(&random(491, 12, -1.0, 1.0), &[1, 3, 4]);
    let e = err(&other, norm(None), norm(None), train);
    assert!(e.contains("second input"), "{e}");
    let e = err(&x, norm(Some((&rm, &rv))), norm(None), train);
    assert!(e.contains("or neither's: one was given"), "{e}");
    let e = err(&x, norm(Some((&rm, &rv))), norm(Some((&rm, &rv2))), train);
    assert!(e.contains("four buffers"), "{e}");
    let eval = BatchNormOptions::eval();
    let e = err(&x, norm(Some((&rm, &rv))), norm(Some((&rm2, &rv2))), eval);
    assert!(e.contains("train mode only"), "{e}");
    // The op itself runs eval mode as the composition.
    let y = x.batch_norm_sum_relu(norm(Some((&rm, &rv))), &x, norm(Some((&rm2, &rv2))), eval).unwrap();
    let single = x.batch_norm(&w, &b, Some((&rm, &rv)), eval).unwrap();
    let want: Vec<f32> = single.to_vec().unwrap().iter().map(|v| (2.0 * v).max(0.0)).collect();
    assert_close("eval pair", &y.to_vec().unwrap(), &want, 1e-6, 1e-6);
}

/// avg_pool2d(relu(bn(x)), 2) on fresh leaves stored as `dtype`: the pooled output, then from a
/// pooled output gradient the gradients of x, weight and bias, and the running statistics
/// after (left as given when `running` is off).
fn run_relu_pool(
    case: &BnCase,
    dtype: decisionnce::Dtype,
    running: bool,
    forward: &dyn Fn(&Tensor, NormParams) -> Tensor,
) -> Vec<Vec<f32>> {
    let g = gpu();
    let (shape, c) = (&case.shape, case.shape[1]);
    let (wd, bd, rm, rv) = &case.params;
    let x = Tensor::from_slice_dtype(&g, &case.x, shape, dtype).unwrap().requires_grad_();
    let (w, b) = (Tensor::parameter(&g, wd, &[c]).unwrap(), Tensor::parameter(&g, bd, &[c]).unwrap());
    let (rm_t, rv_t) = (upload(rm, &[c]), upload(rv, &[c]));
    let norm = NormParams { weight: &w, bias: &b, running: running.then_some((&rm_t, &rv_t)), moments: None };
    let y = forward(&x, norm);
    let pooled = [shape[0], c, shape[2] / 2, shape[3] / 2];
    assert_eq!(y.shape(), pooled);
    let n: usize = pooled.iter().product();
    let gy = Tensor::from_slice_dtype(&g, &case.gy[..n], &pooled, dtype).unwrap();
    y.mul(&gy).unwrap().sum_all().unwrap().backward().unwrap();
    let grad = |t: &Tensor| t.grad().map(|g| g.to_vec().unwrap()).unwrap_or_default();
    vec![y.to_vec().unwrap(), grad(&x), grad(&w), grad(&b), rm_t.to_vec().unwrap(), rv_t.to_vec().unwrap()]
}

fn relu_pool_composed(x: &Tensor, n: NormParams, opts: BatchNormOptions, kernel: BatchNormKernel) -> Tensor {
    x.batch_norm_with(n.weight, n.bias, n.running, opts, kernel)
        .unwrap()
        .relu()
        .unwrap()
        .avg_pool2d(2)
        .unwrap()
}

/// avg_pool2d(relu(bn(x)), 2) in the norm's own passes equals the composition of a norm, a ReLU
/// and the pool: output, gradients and running statistics, with and without running statistics
/// to update, on one unit per row (W = 4), one chunk per channel and many, one channel and many;
/// the backward's channel-grouped passes on a CPU adapter (8x8 inputs at 16 lanes, one chunk of
/// images and three; 32x32 at the workgroup variant's 256).
#[test]
fn norm_relu_pool_matches_the_composition() {
    let shapes: [&[usize]; 8] = [
        &[2, 3, 4, 8],
        &[3, 2, 8, 12],
        &[1, 4, 32, 32],
        &[5, 1, 2, 4],
        &[2, 3, 6, 4],
        &[4, 1, 64, 64],
        &[5, 8, 8, 8],
        &[70, 4, 8, 8],
    ];
    let opts = BatchNormOptions::default();
    let names = ["y", "dx", "dweight", "dbias", "running mean", "running var"];
    for kernel in kernels() {
        for (i, shape) in shapes.iter().enumerate() {
            let case = BnCase::new(shape, 600 + 7 * i as u64);
            for running in [true, false] {
                let f32 = decisionnce::Dtype::F32;
                let fused = run_relu_pool(&case, f32, running, &|x, n| {
                    x.batch_norm_relu_pool_fused(n, opts, kernel).unwrap()
                });
                let composed =
                    run_relu_pool(&case, f32, running, &|x, n| relu_pool_composed(x, n, opts, kernel));
                for ((name, got), want) in names.iter().zip(&fused).zip(&composed) {
                    assert!(!got.is_empty(), "{kernel:?} {shape:?}: {name} missing");
                    assert_close(
                        &format!("{kernel:?} {shape:?} running {running}: {name}"),
                        got,
                        want,
                        1e-5,
                        1e-4,
                    );
                }
            }
        }
    }
}

/// The pooling passes on f16 activations against the same passes in f32 on the same rounded
/// values.
#[test]
fn norm_relu_pool_in_f16_matches_f32() {
    if !f16_or_skip("norm_relu_pool_in_f16_matches_f32") {
        return;
    }
    let opts = BatchNormOptions::default();
    for kernel in kernels() {
        for (i, shape) in [&[2usize, 3, 4, 8][..], &[1, 2, 32, 32], &[3, 4, 8, 8]].iter().enumerate() {
            let mut case = BnCase::new(shape, 650 + 7 * i as u64);
            case.x = round16(std::mem::take(&mut case.x));
            case.gy = round16(std::mem::take(&mut case.gy));
            let fused = |x: &Tensor, n: NormParams| x.batch_norm_relu_pool_fused(n, opts, kernel).unwrap();
            let half = run_relu_pool(&case, decisionnce::Dtype::F16, true, &fused);
            let full = run_relu_pool(&case, decisionnce::Dtype::F32, true, &fused);
            for (k, (got, want)) in half.iter().zip(&full).enumerate() {
                assert_close(&format!("f16 {kernel:?} {shape:?} output {k}"), got, want, 2e-2, 1e-2);
            }
        }
    }
}

#[test]
fn norm_relu_pool_gradients_match_finite_differences() {
    // [2, 2, 4, 8] on the plain walk, [1, 4, 8, 8] on the backward's channel groups.
    for (k, shape) in [vec![2, 2, 4, 8], vec![1, 4, 8, 8]].into_iter().enumerate() {
        let (numel, c) = (shape.iter().product(), shape[1]);
        let seed = 680 + 10 * k as u64;
        let inputs = vec![
            (random(seed, numel, -2.0, 2.0), shape.clone()),
            (random(seed + 1, c, 0.5, 1.5), vec![c]),
            (random(seed + 2, c, -0.5, 0.5), vec![c]),
        ];
        let kernel = BatchNormKernel::for_gpu(&gpu());
        check_gradients(
            &format!("avg_pool2d(relu(batch_norm(x)), 2), train, {shape:?}"),
            &inputs,
            &|t| {
                let norm = NormParams { weight: &t[1], bias: &t[2], running: None, moments: None };
                t[0].batch_norm_relu_pool_fused(norm, BatchNormOptions::default(), kernel)
            },
            1e-3,
            2e-2,
        );
    }
}

/// Shapes and modes the pooling passes cannot take are refused naming the condition; the public
/// op then runs the composition (odd sizes in train mode, eval mode), with PyTorch's floor for
/// an odd height.
#[test]
fn norm_relu_pool_falls_back_where_it_cannot_run() {
    let g = gpu();
    let kernel = BatchNormKernel::for_gpu(&g);
    let cases: [(&[usize], bool, &str); 3] = [
        (&[2, 3, 5, 8], true, "H even and W a multiple of 4, got [2, 3, 5, 8]"),
        (&[2, 3, 4, 6], true, "H even and W a multiple of 4, got [2, 3, 4, 6]"),
        (&[2, 3, 4, 8], false, "train mode only"),
    ];
    for (shape, training, says) in cases {
        let case = BnCase::new(shape, 690);
        let c = shape[1];
        let opts = BatchNormOptions { training, ..Default::default() };
        let x = upload(&case.x, shape);
        let (wd, bd, rm, rv) = &case.params;
        let (w, b) = (upload(wd, &[c]), upload(bd, &[c]));
        let (rm_t, rv_t) = (upload(rm, &[c]), upload(rv, &[c]));
        let norm = NormParams { weight: &w, bias: &b, running: Some((&rm_t, &rv_t)), moments: None };
        let e = x.batch_norm_relu_pool_fused(norm, opts, kernel).unwrap_err().to_string();
        assert!(e.contains("the pooling passes cannot run") && e.contains(says), "{shape:?}: {e}");
        let y = x.batch_norm_relu_avg_pool2(norm, opts).unwrap().to_vec().unwrap();
        // The reference on running statistics of its own, which must end where the op's did.
        let (rm0, rv0) = (upload(rm, &[c]), upload(rv, &[c]));
        let want = relu_pool_composed(&x, NormParams { running: Some((&rm0, &rv0)), ..norm }, opts, kernel);
        let what = format!("{shape:?} train {training}");
        assert_close(&what, &y, &want.to_vec().unwrap(), 1e-5, 1e-4);
        assert_close(
            &format!("{what} running mean"),
            &rm_t.to_vec().unwrap(),
            &rm0.to_vec().unwrap(),
            1e-6,
            1e-6,
        );
        assert_close(
            &format!("{what} running var"),
            &rv_t.to_vec().unwrap(),
            &rv0.to_vec().unwrap(),
            1e-6,
            1e-6,
        );
    }
}

/// f32 accumulation error per term of a reduction: 2^-22 (a few ulps of f32).
const F32_TERM: f32 = 1.0 / 4194304.0;

/// An f16 result against the f64 reference on the same f16 inputs: its own rounding (2^-11 of
/// the value) plus f32 arithmetic over `k` terms (k 2^-22 of `scale`, the reference's
/// magnitudes); with `f16` false, an f32 result with no rounding of its own.
fn assert_rounded_close(what: &str, got: &[f32], want: &[f32], scale: &[f32], k: usize, f16: bool) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let own = if f16 { 2f32.powi(-11) } else { 2f32.powi(-23) };
    for i in 0..got.len() {
        let bound = own * want[i].abs() + k as f32 * F32_TERM * scale[i] + 2f32.powi(-24);
        assert!(
            (got[i] - want[i]).abs() <= bound,
            "{what}: element {i} is {} but should be {} (bound {bound:e})",
            got[i],
            want[i]
        );
    }
}

/// Which statistics and passes an f16 comparison runs.
#[derive(Clone, Copy, Debug)]
enum F16Mode {
    /// Train mode, the statistics finished inside the element passes, running statistics.
    Finishing,
    /// Train mode, the three-pass reference (a finish pass of its own).
    ThreePass,
    /// Train mode without running statistics.
    NoRunning,
    Eval,
}

/// The f16 storage of every batchnorm path (train mode finished in the element pass or in its
/// own, without running statistics, eval), each epilogue, forward and backward, against the
/// plain-CPU reference on the same f16 inputs: y, dx and the residual's gradient are f16; the
/// running statistics and the parameter gradients f32.
#[test]
fn f16_forward_and_backward_match_reference_every_variant() {
    use decisionnce::Dtype;
    let g = gpu();
    if !g.supports_f16() {
        eprintln!("{}: no SHADER_F16, f16 batchnorm not checked", g.adapter_description());
        return;
    }
    let half = |d: &[f32], s: &[usize]| Tensor::from_slice_dtype(&g, d, s, Dtype::F16).unwrap();
    // Batch 1 and 3, odd channel counts and sizes, one channel with several partial chunks, rank 3;
    // H*W a multiple of 4 (the vectorised passes) in the last three, the last of them 8x8 maps
    // of whole groups of four channels (the channel-grouped passes on a CPU adapter at 16 lanes).
    let shapes: [&[usize]; 8] = [
        &[1, 3, 5, 7],
        &[3, 5, 3, 3],
        &[3, 1, 33, 33],
        &[1, 3, 67, 71],
        &[3, 7, 6],
        &[3, 5, 4, 4],
        &[2, 1, 48, 64],
        &[3, 8, 8, 8],
    ];
    let modes = [F16Mode::Finishing, F16Mode::ThreePass, F16Mode::NoRunning, F16Mode::Eval];
    for kernel in kernels() {
        for (i, shape) in shapes.iter().enumerate() {
            let (n, c, hw) = dims(shape);
            let count = n * hw;
            let seed = 300 + 10 * i as u64;
            let xd = round16(random(seed, n * c * hw, -2.0, 3.0));
            let rd = round16(random(seed + 1, n * c * hw, -1.0, 1.0));
            let gd = round16(random(seed + 2, n * c * hw, -1.0, 1.0));
            let (wd, bd, rm, rv) = params(c, seed + 3);
            for mode in modes {
                let training = !matches!(mode, F16Mode::Eval);
                let opts = BatchNormOptions {
                    training,
                    finish_in_pass: !matches!(mode, F16Mode::ThreePass),
                    ..Default::default()
                };
                for (residual, relu) in [(false, false), (false, true), (true, false), (true, true)] {
                    let what = format!("f16 {kernel:?} {mode:?} {shape:?} residual {residual} relu {relu}");
                    let x = half(&xd, shape).requires_grad_();
                    let r = half(&rd, shape).requires_grad_();
                    let w = Tensor::parameter(&g, &wd, &[c]).unwrap();
                    let b = Tensor::parameter(&g, &bd, &[c]).unwrap();
                    let (rm_t, rv_t) = (upload(&rm, &[c]), upload(&rv, &[c]));
                    let running = (!matches!(mode, F16Mode::NoRunning)).then_some((&rm_t, &rv_t));
                    let y = x
                        .batch_norm_fused(&w, &b, running, opts, kernel, residual.then_some(&r), relu)
                        .unwrap();
                    assert_eq!(y.dtype(), Dtype::F16, "{what}");
                    y.backward_with(&half(&gd, shape)).unwrap();

                    let (mean, var) = if training {
                        cpu::moments(&xd, n, c, hw)
                    } else {
                        (rm.iter().map(|&v| v as f64).collect(), rv.iter().map(|&v| v as f64).collect())
                    };
                    let ch = |k: usize| (k / hw) % c;
                    let invstd: Vec<f32> =
                        var.iter().map(|v| (1.0 / (v + opts.eps as f64).sqrt()) as f32).collect();
                    let z = cpu::normalize(&xd, n, c, hw, &mean, &var, &wd, &bd, opts.eps);
                    let r_or_0 = |k: usize| if residual { rd[k] } else { 0.0 };
                    let want_y: Vec<f32> = (0..z.len())
                        .map(|k| {
                            let v = z[k] + r_or_0(k);
                            if relu { v.max(0.0) } else { v }
                        })
                        .collect();
                    // What x's terms reach y through: x, the mean and the spread, each times
                    // invstd * |weight|, plus the shift and the residual.
                    let mag = |k: usize| {
                        let (m, s) = (mean[ch(k)] as f32, var[ch(k)].sqrt() as f32);
                        (xd[k].abs() + m.abs() + s + (xd[k] - m).abs()) * invstd[ch(k)] * wd[ch(k)].abs()
                    };
                    let scale_y: Vec<f32> =
                        (0..z.len()).map(|k| mag(k) + bd[ch(k)].abs() + r_or_0(k).abs()).collect();
                    let y_got = y.to_vec().unwrap();
                    assert_rounded_close(&format!("{what} y"), &y_got, &want_y, &scale_y, count + 4, true);

                    // The mask is the stored output's (y > 0), as the kernels read it.
                    let gm: Vec<f32> = gd
                        .iter()
                        .zip(&y_got)
                        .map(|(&gv, &yv)| if !relu || yv > 0.0 { gv } else { 0.0 })
                        .collect();
                    let (dx, dw, db) =
                        cpu::backward(&xd, &gm, n, c, hw, &mean, &var, &wd, opts.eps, training);
                    let ga: Vec<f32> = gm.iter().map(|v| v.abs()).collect();
                    let xhat_abs = |k: usize| ((xd[k] as f64 - mean[ch(k)]).abs() as f32) * invstd[ch(k)];
                    let (mut g_mean, mut gx_mean) = (vec![0.0f32; c], vec![0.0f32; c]);
                    for k in 0..xd.len() {
                        g_mean[ch(k)] += ga[k] / count as f32;
                        gx_mean[ch(k)] += ga[k] * xhat_abs(k) / count as f32;
                    }
                    let scale_dx: Vec<f32> = (0..xd.len())
                        .map(|k| {
                            let (cc, m) = (ch(k), mean[ch(k)] as f32);
                            let spread = (xd[k].abs() + m.abs() + (xd[k] - m).abs()) * invstd[cc];
                            wd[cc].abs() * invstd[cc] * (ga[k] + g_mean[cc] + spread * gx_mean[cc])
                        })
                        .collect();
                    let dx_got = x.grad().unwrap();
                    assert_eq!(dx_got.dtype(), Dtype::F16, "{what} dx");
                    assert_rounded_close(
                        &format!("{what} dx"),
                        &dx_got.to_vec().unwrap(),
                        &dx,
                        &scale_dx,
                        count + 4,
                        true,
                    );
                    // dweight sums dy (x - mean) invstd: the mean's and invstd's errors scale
                    // with |x| + |mean|.
                    let (mut scale_dw, mut scale_db) = (vec![0.0f32; c], vec![0.0f32; c]);
                    for k in 0..xd.len() {
                        let m = mean[ch(k)] as f32;
                        scale_dw[ch(k)] +=
                            ga[k] * (xd[k].abs() + m.abs() + (xd[k] - m).abs()) * invstd[ch(k)];
                        scale_db[ch(k)] += ga[k];
                    }
                    let (dw_got, db_got) = (w.grad().unwrap(), b.grad().unwrap());
                    assert_eq!((dw_got.dtype(), db_got.dtype()), (Dtype::F32, Dtype::F32), "{what}");
                    assert_rounded_close(
                        &format!("{what} dweight"),
                        &dw_got.to_vec().unwrap(),
                        &dw,
                        &scale_dw,
                        count + 4,
                        false,
                    );
                    assert_rounded_close(
                        &format!("{what} dbias"),
                        &db_got.to_vec().unwrap(),
                        &db,
                        &scale_db,
                        count,
                        false,
                    );
                    if residual {
                        // The residual's gradient is the (masked) output gradient itself.
                        let dr = r.grad().unwrap();
                        assert_eq!(dr.dtype(), Dtype::F16, "{what} dresidual");
                        assert_eq!(dr.to_vec().unwrap(), gm, "{what} dresidual");
                    }
                    if running.is_some() {
                        let (mut want_m, mut want_v) = (rm.clone(), rv.clone());
                        if training {
                            cpu::running_update(&mut want_m, &mut want_v, &mean, &var, count, opts.momentum);
                        }
                        assert_close(
                            &format!("{what} running mean"),
                            &rm_t.to_vec().unwrap(),
                            &want_m,
                            1e-5,
                            1e-5,
                        );
                        assert_close(
                            &format!("{what} running var"),
                            &rv_t.to_vec().unwrap(),
                            &want_v,
                            1e-5,
                            1e-4,
                        );
                    }
                }
            }
        }
    }
}

/// Eval mode with frozen parameters takes the coefficient-only backward (no gradient sums); its
/// f16 dx is dy * weight * invstd rounded once.
#[test]
fn f16_eval_backward_without_parameter_gradients() {
    use decisionnce::Dtype;
    let g = gpu();
    if !g.supports_f16() {
        eprintln!("{}: no SHADER_F16, f16 batchnorm not checked", g.adapter_description());
        return;
    }
    let shape = [3, 5, 7, 3];
    let (n, c, hw) = dims(&shape);
    let xd: Vec<f32> = round16(random(400, n * c * hw, -2.0, 2.0));
    let gd: Vec<f32> = round16(random(401, n * c * hw, -1.0, 1.0));
    let (wd, bd, rm, rv) = params(c, 402);
    for kernel in kernels() {
        let x = Tensor::from_slice_dtype(&g, &xd, &shape, Dtype::F16).unwrap().requires_grad_();
        let (rm_t, rv_t) = (upload(&rm, &[c]), upload(&rv, &[c]));
        let opts = BatchNormOptions::eval();
        let y = x
            .batch_norm_with(&upload(&wd, &[c]), &upload(&bd, &[c]), Some((&rm_t, &rv_t)), opts, kernel)
            .unwrap();
        y.backward_with(&Tensor::from_slice_dtype(&g, &gd, &shape, Dtype::F16).unwrap()).unwrap();
        let mean: Vec<f64> = rm.iter().map(|&v| v as f64).collect();
        let var: Vec<f64> = rv.iter().map(|&v| v as f64).collect();
        let (dx, _, _) = cpu::backward(&xd, &gd, n, c, hw, &mean, &var, &wd, opts.eps, false);
        let scale: Vec<f32> = dx.iter().map(|v| v.abs()).collect();
        let got = x.grad().unwrap();
        assert_eq!(got.dtype(), Dtype::F16);
        assert_rounded_close(
            &format!("f16 {kernel:?} eval dx"),
            &got.to_vec().unwrap(),
            &dx,
            &scale,
            4,
            true,
        );
    }
}

/// f16 activations take f32 parameters and statistics only, and every activation of one
/// launch shares one dtype: anything else is an error naming the operand, never a panic.
#[test]
fn f16_mixed_dtypes_are_errors() {
    use decisionnce::Dtype;
    let g = gpu();
    if !g.supports_f16() {
        eprintln!("{}: no SHADER_F16, f16 batchnorm not checked", g.adapter_description());
        return;
    }
    let shape = [2, 3, 2, 2];
    let half = |d: &[f32], s: &[usize]| Tensor::from_slice_dtype(&g, d, s, Dtype::F16).unwrap();
    let (xh, xf) = (half(&[1.0; 24], &shape), upload(&random(1, 24, -1.0, 1.0), &shape));
    let (w, b) = (upload(&[1.0; 3], &[3]), upload(&[0.0; 3], &[3]));
    let (rm, rv) = (upload(&[0.0; 3], &[3]), upload(&[1.0; 3], &[3]));
    let kernel = BatchNormKernel::for_gpu(&g);
    let train = BatchNormOptions::default();
    let message = |r: decisionnce::Result<Tensor>| r.expect_err("mixed dtypes").to_string();
    let err = message(xh.batch_norm(&half(&[1.0; 3], &[3]), &b, None, train));
    assert!(err.contains("weight") && err.contains("f32"), "{err}");
    let err = message(xh.batch_norm(&w, &b, Some((&half(&[0.0; 3], &[3]), &rv)), train));
    assert!(err.contains("running mean"), "{err}");
    let err =
        message(xf.batch_norm_fused(&w, &b, None, train, kernel, Some(&half(&[0.0; 24], &shape)), true));
    assert!(err.contains("residual") && err.contains("f16"), "{err}");
    let err = message(xh.batch_norm_fused(&w, &b, Some((&rm, &rv)), train, kernel, Some(&xf), false));
    assert!(err.contains("residual") && err.contains("f32"), "{err}");
    // The same f16 calls with f32 parameters run.
    assert!(xh.batch_norm_fused(&w, &b, Some((&rm, &rv)), train, kernel, Some(&xh), true).is_ok());
}
