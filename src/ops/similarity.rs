//! The baselines' kernels (shaders/similarity.wgsl), each with its backward:
//!
//! - [`pair_similarity`]: -L2 distance (VIP, R3M) or dot product (LIV's cosine on normalised
//!   rows) of row pairs `(a_{(i + shift) mod B}, b_i)` for a list of shifts, in one launch:
//!   shift 0 is the matching pair, the others the deterministic negatives of other clips.
//! - [`log_mean_exp`]: VIP's `log(eps + mean(exp(x)))` over a whole tensor.
//! - [`contrast_rows`]: R3M's `-log(eps + exp(x_0) / (eps + sum_k exp(x_k)))` per row.

use super::embedding::upload_indices;
use super::{WG, shader};
use crate::error::{Error, Result};
use crate::gpu::{Binding, Gpu, grid_1d};
use crate::tensor::Tensor;

#[repr(C)]
#[derive(Clone, Copy, Default, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    rows: u32,
    dim: u32,
    shifts: u32,
    metric: u32,
    nx: u32,
    row: u32,
    eps: f32,
    _pad: u32,
}

/// Workgroup size of the reductions (one workgroup per output).
const WG_REDUCE: u32 = 64;

/// How [`pair_similarity`] compares two rows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Metric {
    /// `-|x - y|`, the distance itself, not squared (VIP's and R3M's `sim`).
    NegL2,
    /// `<x, y>` (a cosine when both rows are normalised).
    Dot,
}

fn launch(gpu: &Gpu, entry: &str, p: Params, groups: [u32; 3], b: &[Binding<'_>]) -> Result<()> {
    let kernel = gpu.kernel(shader("similarity"), entry)?;
    let p = Params { nx: groups[0], ..p };
    gpu.dispatch(&kernel, bytemuck::bytes_of(&p), b, groups)
}

/// One thread per item, `wg` to a workgroup: the grid and the threads per grid row.
fn per_thread(n: usize, wg: u32) -> ([u32; 3], u32) {
    let groups = grid_1d(n, wg);
    (groups, groups[0] * wg)
}

/// `out[k, i] = sim(a[(i + shifts[k]) mod B], b[i])` for a, b [B, D]: [S, B], recorded with its
/// backward to both inputs.
pub fn pair_similarity(a: &Tensor, b: &Tensor, shifts: &[usize], metric: Metric) -> Result<Tensor> {
    let op = "pair_similarity";
    let (&[n, d], &[nb, db]) = (a.shape(), b.shape()) else {
        return Err(Error::shape(
            op,
            format!("needs two [B, D] tensors, got {:?} and {:?}", a.shape(), b.shape()),
        ));
    };
    if (n, d) != (nb, db) || n == 0 || d == 0 {
        return Err(Error::shape(
            op,
            format!(
                "needs two [B, D] tensors of one shape with B, D >= 1, got {:?} and {:?}",
                a.shape(),
                b.shape()
            ),
        ));
    }
    if shifts.is_empty() {
        return Err(Error::invalid(op, "needs at least one shift"));
    }
    let gpu = a.gpu();
    let s = shifts.len();
    let wrapped: Vec<u32> = shifts.iter().map(|&k| (k % n) as u32).collect();
    let index = upload_indices(gpu, &wrapped)?;
    let p = Params {
        rows: n as u32,
        dim: d as u32,
        shifts: s as u32,
        metric: (metric == Metric::Dot) as u32,
        ..Params::default()
    };
    let out = Tensor::empty(gpu, &[s, n])?;
    let groups = grid_1d(s * n, 1);
    launch(gpu, "pair_forward", p, groups, &[a.bind(1), b.bind(2), index.bind(3), out.bind(6)])?;
    let (sa, sb, saved) = (a.clone(), b.clone(), out.clone());
    Ok(out.record(
        op,
        &[a, b],
        Box::new(move |g, _| {
            let gpu = g.gpu();
            let (ga, gb) = (Tensor::empty(gpu, &[n, d])?, Tensor::empty(gpu, &[n, d])?);
            let (groups, row) = per_thread(2 * n * d, WG);
            let binds =
                [sa.bind(1), sb.bind(2), index.bind(3), saved.bind(4), g.bind(5), ga.bind(6), gb.bind(7)];
            launch(gpu, "pair_backward", Params { row, ..p }, groups, &binds)?;
            Ok(vec![Some(ga), Some(gb)])
        }),
    ))
}

/// `log(eps + mean(exp(x)))` over every element of `x`: shape `[1]`, recorded with its backward.
pub fn log_mean_exp(x: &Tensor, eps: f32) -> Result<Tensor> {
    let op = "log_mean_exp";
    let n = x.numel();
    if n == 0 {
        return Err(Error::shape(op, format!("needs at least one value, got shape {:?}", x.shape())));
    }
    if !(eps.is_finite() && eps > 0.0) {
        return Err(Error::invalid(op, format!("eps must be finite and > 0, got {eps}")));
    }
    let gpu = x.gpu();
    let p = Params { rows: n as u32, eps, ..Params::default() };
    let out = Tensor::empty(gpu, &[1])?;
    launch(gpu, "lme_forward", p, [1, 1, 1], &[x.bind(1), out.bind(6)])?;
    let (sx, saved, shape) = (x.clone(), out.clone(), x.shape().to_vec());
    Ok(out.record(
        op,
        &[x],
        Box::new(move |g, _| {
            let gpu = g.gpu();
            let grad = Tensor::empty(gpu, &shape)?;
            let (groups, row) = per_thread(n, WG);
            let binds = [sx.bind(1), saved.bind(4), g.bind(5), grad.bind(6)];
            launch(gpu, "lme_backward", Params { row, ..p }, groups, &binds)?;
            Ok(vec![Some(grad)])
        }),
    ))
}

/// For x [R, K] with each row's positive in column 0, the per-row losses
/// `-log(eps + exp(x_0) / (eps + sum_k exp(x_k)))`: `[R]`, recorded with its backward.
pub fn contrast_rows(x: &Tensor, eps: f32) -> Result<Tensor> {
    let op = "contrast_rows";
    let &[r, k] = x.shape() else {
        return Err(Error::shape(op, format!("needs [rows, candidates], got {:?}", x.shape())));
    };
    if r == 0 || k == 0 {
        return Err(Error::shape(op, format!("needs at least one row and one candidate, got [{r}, {k}]")));
    }
    if !(eps.is_finite() && eps > 0.0) {
        return Err(Error::invalid(op, format!("eps must be finite and > 0, got {eps}")));
    }
    let gpu = x.gpu();
    let (groups, row) = per_thread(r, WG_REDUCE);
    let p = Params { rows: r as u32, dim: k as u32, row, eps, ..Params::default() };
    let out = Tensor::empty(gpu, &[r])?;
    launch(gpu, "contrast_forward", p, groups, &[x.bind(1), out.bind(6)])?;
    let sx = x.clone();
    Ok(out.record(
        op,
        &[x],
        Box::new(move |g, _| {
            let grad = Tensor::empty(g.gpu(), &[r, k])?;
            launch(g.gpu(), "contrast_backward", p, groups, &[sx.bind(1), g.bind(5), grad.bind(6)])?;
            Ok(vec![Some(grad)])
        }),
    ))
}

/// Plain-CPU references in f64, with their gradients, for the tests.
pub mod cpu {
    use super::Metric;

    /// [`super::pair_similarity`] of a, b [n, d]: [shifts, n].
    pub fn pair_similarity(
        a: &[f64],
        b: &[f64],
        n: usize,
        d: usize,
        shifts: &[usize],
        m: Metric,
    ) -> Vec<f64> {
        let mut out = Vec::with_capacity(shifts.len() * n);
        for &s in shifts {
            for i in 0..n {
                let (x, y) = (&a[(i + s) % n * d..][..d], &b[i * d..][..d]);
                out.push(match m {
                    Metric::NegL2 => -x.iter().zip(y).map(|(p, q)| (p - q) * (p - q)).sum::<f64>().sqrt(),
                    Metric::Dot => x.iter().zip(y).map(|(p, q)| p * q).sum(),
                });
            }
        }
        out
    }

    /// The gradients of `sum(pair_similarity * g)` with respect to a and b.
    pub fn pair_similarity_backward(
        a: &[f64],
        b: &[f64],
        g: &[f64],
        n: usize,
        d: usize,
        shifts: &[usize],
        m: Metric,
    ) -> (Vec<f64>, Vec<f64>) {
        let (mut ga, mut gb) = (vec![0.0; n * d], vec![0.0; n * d]);
        for (k, &s) in shifts.iter().enumerate() {
            for i in 0..n {
                let j = (i + s) % n;
                let w = g[k * n + i];
                let dist = (0..d).map(|e| (a[j * d + e] - b[i * d + e]).powi(2)).sum::<f64>().sqrt();
                for e in 0..d {
                    let (da, db) = match m {
                        Metric::Dot => (w * b[i * d + e], w * a[j * d + e]),
                        Metric::NegL2 if dist == 0.0 => (0.0, 0.0),
                        Metric::NegL2 => {
                            let v = -w * (a[j * d + e] - b[i * d + e]) / dist;
                            (v, -v)
                        }
                    };
                    ga[j * d + e] += da;
                    gb[i * d + e] += db;
                }
            }
        }
        (ga, gb)
    }

    /// `log(eps + mean(exp(x)))` and its gradient.
    pub fn log_mean_exp(x: &[f64], eps: f64) -> (f64, Vec<f64>) {
        let mean = x.iter().map(|v| v.exp()).sum::<f64>() / x.len() as f64;
        let grad = x.iter().map(|v| v.exp() / (x.len() as f64 * (eps + mean))).collect();
        ((eps + mean).ln(), grad)
    }

    /// Per-row losses of x [r, k] and the gradient of `sum(losses * g)`.
    pub fn contrast_rows(x: &[f64], r: usize, k: usize, g: &[f64], eps: f64) -> (Vec<f64>, Vec<f64>) {
        let (mut loss, mut grad) = (vec![0.0; r], vec![0.0; r * k]);
        for i in 0..r {
            let row = &x[i * k..(i + 1) * k];
            let z = eps + row.iter().map(|v| v.exp()).sum::<f64>();
            let p = row[0].exp() / z;
            loss[i] = -(eps + p).ln();
            for c in 0..k {
                let q = row[c].exp() / z;
                let pos = if c == 0 { 1.0 } else { 0.0 };
                grad[i * k + c] = -g[i] * p / (eps + p) * (pos - q);
            }
        }
        (loss, grad)
    }
}
