//! Shared helpers: one device, seeded random data, comparisons, finite differences.

use decisionnce::{Gpu, Result, Tensor};
use rand::{Rng, SeedableRng, rngs::StdRng};
use std::sync::OnceLock;

pub fn gpu() -> Gpu {
    static GPU: OnceLock<Gpu> = OnceLock::new();
    GPU.get_or_init(|| Gpu::from_env().expect("an adapter (install mesa-vulkan-drivers libvulkan1)")).clone()
}

pub fn random(seed: u64, n: usize, lo: f32, hi: f32) -> Vec<f32> {
    let mut rng = StdRng::seed_from_u64(seed);
    (0..n).map(|_| rng.random_range(lo..hi)).collect()
}

pub fn upload(data: &[f32], shape: &[usize]) -> Tensor {
    Tensor::from_slice(&gpu(), data, shape).unwrap()
}

/// Max |a - b| / (atol + rtol |b|) <= 1, with a message naming the worst element.
pub fn assert_close(what: &str, got: &[f32], want: &[f32], atol: f32, rtol: f32) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let mut worst = (0usize, 0.0f32);
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        let err = (g - w).abs() / (atol + rtol * w.abs());
        if err.is_nan() || err > worst.1 {
            worst = (i, if err.is_nan() { f32::INFINITY } else { err });
        }
    }
    assert!(
        worst.1 <= 1.0,
        "{what}: element {} is {} but should be {} (atol {atol}, rtol {rtol})",
        worst.0,
        got[worst.0],
        want[worst.0]
    );
}

/// Checks d loss / d input of every input against central differences, where
/// loss = sum(f(inputs) * weights) for fixed random weights.
pub fn check_gradients(
    name: &str,
    inputs: &[(Vec<f32>, Vec<usize>)],
    f: &dyn Fn(&[Tensor]) -> Result<Tensor>,
    h: f32,
    tol: f32,
) {
    let g = gpu();
    let params: Vec<Tensor> = inputs.iter().map(|(d, s)| Tensor::parameter(&g, d, s).unwrap()).collect();
    let out = f(&params).unwrap();
    let weights = random(99, out.numel(), -1.0, 1.0);
    let w = Tensor::from_slice(&g, &weights, out.shape()).unwrap();
    out.mul(&w).unwrap().sum_all().unwrap().backward().unwrap();
    let eval = |values: &[Vec<f32>]| -> f64 {
        let _ng = decisionnce::no_grad();
        let ts: Vec<Tensor> =
            values.iter().zip(inputs).map(|(v, (_, s))| Tensor::from_slice(&g, v, s).unwrap()).collect();
        let y = f(&ts).unwrap().to_vec().unwrap();
        y.iter().zip(&weights).map(|(a, b)| *a as f64 * *b as f64).sum()
    };
    for (i, p) in params.iter().enumerate() {
        let analytic = p.grad().map(|t| t.to_vec().unwrap()).unwrap_or_else(|| vec![0.0; p.numel()]);
        let mut values: Vec<Vec<f32>> = inputs.iter().map(|(d, _)| d.clone()).collect();
        for e in 0..p.numel() {
            let x0 = values[i][e];
            values[i][e] = x0 + h;
            let up = eval(&values);
            values[i][e] = x0 - h;
            let down = eval(&values);
            values[i][e] = x0;
            let numeric = ((up - down) / (2.0 * h as f64)) as f32;
            let err = (analytic[e] - numeric).abs() / (tol + tol * numeric.abs());
            assert!(err <= 1.0, "{name}: d/d input{i}[{e}] analytic {} vs numeric {numeric}", analytic[e]);
        }
    }
}

/// Worst |got - want| / bound over the elements, asserted <= 1, where the bound is one f16
/// rounding of the result when `f16` (2^-11 |want|), plus f32 arithmetic over `k` terms
/// (k 2^-22 of `scale`, the reference's magnitude on |inputs|), plus the smallest f16
/// subnormal. The f16 tests compare against the f64 references on f16-rounded inputs.
pub fn assert_f16_bound(what: &str, got: &[f32], want: &[f32], scale: &[f32], k: usize, f16: bool) -> f32 {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let mut worst = 0.0f32;
    for i in 0..got.len() {
        let round = if f16 { 2f32.powi(-11) * want[i].abs() } else { 0.0 };
        let bound = round + k as f32 * 2f32.powi(-22) * scale[i] + 2f32.powi(-24);
        let err = (got[i] - want[i]).abs();
        assert!(
            err <= bound,
            "{what}: element {i} is {} but should be {} (bound {bound:e}, scale {})",
            got[i],
            want[i],
            scale[i]
        );
        worst = worst.max(err / bound);
    }
    worst
}

/// An f16 tensor against its reference (see [`assert_f16_bound`]).
pub fn assert_f16_close(what: &str, got: &decisionnce::Tensor, want: &[f32], scale: &[f32], k: usize) -> f32 {
    assert_eq!(got.dtype(), decisionnce::Dtype::F16, "{what}: dtype");
    assert_f16_bound(what, &got.to_vec().unwrap(), want, scale, k, true)
}

/// `v` rounded to f16 element by element.
pub fn round16(v: Vec<f32>) -> Vec<f32> {
    v.into_iter().map(decisionnce::dtype::round_to_f16).collect()
}

/// Whether the adapter stores f16; says why a test does nothing when not.
pub fn f16_or_skip(test: &str) -> bool {
    let ok = gpu().supports_f16();
    if !ok {
        eprintln!("{test}: skipped, the adapter has no SHADER_F16");
    }
    ok
}
