//! The contrastive objective's kernels (shaders/infonce.wgsl), each with its backward:
//!
//! - [`normalize_combine`]: each segment's frames (or consecutive frame differences) L2-normalised
//!   and summed with weights -scale / +scale, one workgroup per segment. [`Tensor::l2_normalize`] is
//!   its one-frame case.
//! - [`symmetric_cross_entropy`]: the mean of the row-wise and column-wise cross-entropy of a
//!   [B, B] logit matrix with diagonal labels, with stable log-sum-exps computed on the device and
//!   saved for the backward.
//!
//! The similarity matrix between the two is the engine's matmul.

use super::shader;
use crate::error::{Error, Result};
use crate::gpu::{Gpu, Kernel, ShaderSource, Template, grid_1d};
use crate::tensor::Tensor;
use std::sync::Arc;

#[repr(C)]
#[derive(Clone, Copy, Default, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    rows: u32,
    frames: u32,
    dim: u32,
    count: u32,
    transitions: u32,
    neg_end: u32,
    pos_begin: u32,
    nx: u32,
    row: u32,
    eps: f32,
    scale: f32,
    /// `f32::NAN`'s bits: what a zero vector gives when `eps == 0`.
    nan_bits: u32,
    /// Cross-entropy: 1 adds the reversed segments to the column softmaxes.
    reversed: u32,
}

/// At most this many vectors are combined per segment (the kernels keep one weight each in
/// workgroup memory).
pub const MAX_VECTORS: usize = 64;
/// Columns per workgroup of the column log-sum-exp.
const TILE: usize = 8;
/// Workgroup size of `ce_backward`.
const WG_ELEMENTS: u32 = 256;

/// How the frames of each segment become one vector: with v_k the frames (or the consecutive
/// differences x_{k+1} - x_k when `transitions`), the result is
/// `sum_k w_k v_k / (|v_k| + eps)` with `w_k = -scale` for `k < neg_end`, `+scale` for
/// `k >= pos_begin`, and the vectors in between left out.
///
/// The norms are scale-safe (each vector is divided by its largest |component| before it is
/// squared), so embeddings scaled by 1e30 or 1e-30 give the same directions as unscaled ones in
/// f32. A zero vector contributes 0 when `eps > 0`; with `eps = 0` it has no direction and gives
/// NaN, as the plain division `x / x.norm()` of the official DecisionNCE and CLIP code does (see
/// [`crate::decisionnce::Objective::check_values`] for the check callers can run on the host).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Combine {
    pub transitions: bool,
    pub neg_end: usize,
    pub pos_begin: usize,
    pub eps: f32,
    pub scale: f32,
}

impl Combine {
    /// Plain normalisation of single vectors: `scale * x / (|x| + eps)`.
    pub fn normalize(eps: f32) -> Self {
        Self { transitions: false, neg_end: 0, pos_begin: 0, eps, scale: 1.0 }
    }

    /// Vectors per segment of `frames` frames.
    pub fn vectors(&self, frames: usize) -> usize {
        if self.transitions { frames.saturating_sub(1) } else { frames }
    }

    /// Whether vector `k` enters the sum.
    pub fn used(&self, k: usize) -> bool {
        k < self.neg_end || k >= self.pos_begin
    }

    /// The weight of vector `k` (0 when it is left out).
    pub fn weight(&self, k: usize) -> f32 {
        if k < self.neg_end {
            -self.scale
        } else if k >= self.pos_begin {
            self.scale
        } else {
            0.0
        }
    }

    fn check(&self, op: &'static str, frames: usize) -> Result<usize> {
        let count = self.vectors(frames);
        if count == 0 {
            return Err(Error::invalid(
                op,
                format!(
                    "a segment of {frames} frame(s) has no {}",
                    if self.transitions { "transition (needs at least 2 frames)" } else { "frame" }
                ),
            ));
        }
        if count > MAX_VECTORS {
            return Err(Error::invalid(
                op,
                format!("at most {MAX_VECTORS} vectors per segment, {frames} frames give {count}"),
            ));
        }
        if self.neg_end > self.pos_begin || self.pos_begin > count {
            return Err(Error::invalid(
                op,
                format!(
                    "need neg_end <= pos_begin <= {count} vectors, got neg_end {} and pos_begin {}",
                    self.neg_end, self.pos_begin
                ),
            ));
        }
        if !self.eps.is_finite() || self.eps < 0.0 || !self.scale.is_finite() {
            return Err(Error::invalid(
                op,
                format!(
                    "eps must be finite and >= 0 and scale finite, got eps {} scale {}",
                    self.eps, self.scale
                ),
            ));
        }
        Ok(count)
    }

    fn params(&self, rows: usize, frames: usize, dim: usize, count: usize, groups: [u32; 3]) -> Params {
        Params {
            rows: rows as u32,
            frames: frames as u32,
            dim: dim as u32,
            count: count as u32,
            transitions: self.transitions as u32,
            neg_end: self.neg_end as u32,
            pos_begin: self.pos_begin as u32,
            nx: groups[0],
            eps: self.eps,
            scale: self.scale,
            nan_bits: f32::NAN.to_bits(),
            ..Params::default()
        }
    }
}

/// A program of shaders/infonce.wgsl for the combine kernels: loading and storing vec4s (for
/// widths that are a multiple of 4: a quarter of the loads, which is what the software adapter's
/// per-lane loads are slow at), and with `lanes` a workgroup of one subgroup that reduces with
/// subgroup operations instead of a tree of workgroup barriers (on lavapipe each barrier is a
/// context switch of every SIMD chunk of the workgroup).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct CombineProgram {
    vec4: bool,
    lanes: Option<u32>,
}

impl CombineProgram {
    /// The program for rows of `dim` floats on `gpu`: subgroups on CPU adapters with fixed-width
    /// ones of at most 64 lanes (the tree's width).
    fn for_dim(gpu: &Gpu, dim: usize) -> Self {
        let lanes = gpu.fixed_subgroup_size().filter(|&l| gpu.is_software() && (1..=64).contains(&l));
        Self { vec4: dim.is_multiple_of(4), lanes }
    }

    fn key(self) -> String {
        match (self.lanes, self.vec4) {
            (None, false) => "infonce".into(),
            (None, true) => "infonce[vec4]".into(),
            (Some(l), false) => format!("infonce[subgroup {l}]"),
            (Some(l), true) => format!("infonce[subgroup {l} vec4]"),
        }
    }

    fn source(self) -> ShaderSource {
        let mut t = Template::new(shader("infonce"), self.key());
        if self.vec4 {
            t = t.set("V", "vec4<f32>").fill(
                "LANES",
                "fn hsum(v: V) -> f32 { return (v.x + v.y) + (v.z + v.w); }\n\
                 fn hmax(v: V) -> f32 { return max(max(v.x, v.y), max(v.z, v.w)); }\n",
            );
        }
        if let Some(lanes) = self.lanes {
            t = t.set_u32("CWG", lanes).fill(
                "COMBINE_REDUCE",
                "fn combine_sum(t: u32, v: vec2<f32>) -> vec2<f32> {\n    return subgroupAdd(v);\n}\n\n\
                 fn combine_max(t: u32, m: f32) -> f32 {\n    return subgroupMax(m);\n}\n",
            );
        }
        t.build()
    }
}

/// The generated programs (for shader validation tests).
pub fn all_variants() -> Vec<ShaderSource> {
    let mut out = vec![CombineProgram { vec4: true, lanes: None }.source()];
    for lanes in [4, 16] {
        for vec4 in [false, true] {
            out.push(CombineProgram { vec4, lanes: Some(lanes) }.source());
        }
    }
    out
}

/// The combine kernel `entry` for rows of `dim` floats, and `dim` in that program's units.
fn combine_kernel(gpu: &Gpu, entry: &str, dim: usize) -> Result<(Arc<Kernel>, usize)> {
    let program = CombineProgram::for_dim(gpu, dim);
    let units = if program.vec4 { dim / 4 } else { dim };
    if program == (CombineProgram { vec4: false, lanes: None }) {
        return Ok((gpu.kernel(shader("infonce"), entry)?, units));
    }
    Ok((gpu.generated_kernel(&program.key(), entry, || program.source())?, units))
}

/// One workgroup per item for `n` items, spread over x and y below the 65535 per-dimension limit.
fn workgroup_grid(n: usize) -> [u32; 3] {
    grid_1d(n, 1)
}

fn combine_forward_raw(x: &Tensor, rows: usize, frames: usize, dim: usize, c: Combine) -> Result<Tensor> {
    let count = c.check("normalize_combine", frames)?;
    let gpu = x.gpu();
    let out = Tensor::empty(gpu, &[rows, dim])?;
    let groups = workgroup_grid(rows);
    let (kernel, units) = combine_kernel(gpu, "combine_forward", dim)?;
    let p = c.params(rows, frames, units, count, groups);
    gpu.dispatch(&kernel, bytemuck::bytes_of(&p), &[x.bind(1), out.bind(3)], groups)?;
    Ok(out)
}

fn combine_backward_raw(
    x: &Tensor,
    g: &Tensor,
    rows: usize,
    frames: usize,
    dim: usize,
    c: Combine,
) -> Result<Tensor> {
    let count = c.check("normalize_combine", frames)?;
    let gpu = x.gpu();
    let out = Tensor::empty(gpu, &[rows, frames, dim])?;
    let groups = workgroup_grid(rows);
    let (kernel, units) = combine_kernel(gpu, "combine_backward", dim)?;
    let p = c.params(rows, frames, units, count, groups);
    gpu.dispatch(&kernel, bytemuck::bytes_of(&p), &[x.bind(1), g.bind(2), out.bind(3)], groups)?;
    Ok(out)
}

/// Combines the frames of each segment of `x` [B, F, D] into one vector per segment, [B, D], as
/// [`Combine`] says, recording the backward.
pub fn normalize_combine(x: &Tensor, c: Combine) -> Result<Tensor> {
    let op = "normalize_combine";
    let &[rows, frames, dim] = x.shape() else {
        return Err(Error::shape(op, format!("expected [segments, frames, dim], got {:?}", x.shape())));
    };
    if rows == 0 || dim == 0 {
        return Err(Error::shape(
            op,
            format!("needs at least one segment and dim >= 1, got {:?}", x.shape()),
        ));
    }
    let out = combine_forward_raw(x, rows, frames, dim, c)?;
    let saved = x.clone();
    Ok(out.record(
        op,
        &[x],
        Box::new(move |g, _| Ok(vec![Some(combine_backward_raw(&saved, g, rows, frames, dim, c)?)])),
    ))
}

impl Tensor {
    /// Each vector along the last axis divided by its L2 norm plus `eps` (`eps = 0`: plain
    /// normalisation, as for CLIP's and DecisionNCE's embeddings).
    pub fn l2_normalize(&self, eps: f32) -> Result<Tensor> {
        let Some(&dim) = self.shape().last() else {
            return Err(Error::shape("l2_normalize", "needs at least one dimension, got a scalar"));
        };
        let rows = self.numel().checked_div(dim).unwrap_or(0);
        normalize_combine(&self.reshape(&[rows, 1, dim])?, Combine::normalize(eps))?.reshape(self.shape())
    }
}

fn ce_params(n: usize, reversed: bool, groups: [u32; 3]) -> Params {
    Params {
        rows: n as u32,
        nx: groups[0],
        row: groups[0] * WG_ELEMENTS,
        reversed: reversed as u32,
        ..Params::default()
    }
}

/// Row log-sum-exps in [0, B) and column ones in [B, 2B) of `logits` [B, B].
fn ce_lse_raw(logits: &Tensor, n: usize, reversed: bool) -> Result<Tensor> {
    let gpu = logits.gpu();
    let lse = Tensor::empty(gpu, &[2 * n])?;
    let groups = workgroup_grid(n + n.div_ceil(TILE));
    let kernel = gpu.kernel(shader("infonce"), "ce_lse")?;
    let p = ce_params(n, reversed, groups);
    gpu.dispatch(&kernel, bytemuck::bytes_of(&p), &[logits.bind(4), lse.bind(5)], groups)?;
    Ok(lse)
}

/// The symmetric InfoNCE loss of a [B, B] logit matrix whose diagonal holds the matching pairs:
/// `(CE(L, diag) + CE(L^T, diag)) / 2`, each cross-entropy the mean over its B rows. Shape `[1]`.
pub fn symmetric_cross_entropy(logits: &Tensor) -> Result<Tensor> {
    symmetric_cross_entropy_with(logits, false)
}

/// [`symmetric_cross_entropy`], with `reversed` also the reversed segments as negatives of
/// every instruction: column j's softmax runs over `L_ij` and `-L_ij` for all i, so an
/// instruction must prefer its segment played forwards over the same segment played backwards
/// (the reward of a reversed P or T segment is the negated one; the rows are unchanged).
pub fn symmetric_cross_entropy_with(logits: &Tensor, reversed: bool) -> Result<Tensor> {
    let op = "symmetric_cross_entropy";
    let &[n, m] = logits.shape() else {
        return Err(Error::shape(op, format!("expected a square [B, B] matrix, got {:?}", logits.shape())));
    };
    if n != m || n == 0 {
        return Err(Error::shape(op, format!("expected a square [B, B] matrix with B >= 1, got [{n}, {m}]")));
    }
    if n > u16::MAX as usize {
        return Err(Error::invalid(op, format!("B = {n} is above the kernels' limit of {}", u16::MAX)));
    }
    let gpu = logits.gpu();
    let lse = ce_lse_raw(logits, n, reversed)?;
    let loss = Tensor::empty(gpu, &[1])?;
    let kernel = gpu.kernel(shader("infonce"), "ce_loss")?;
    let p = ce_params(n, reversed, [1, 1, 1]);
    gpu.dispatch(&kernel, bytemuck::bytes_of(&p), &[logits.bind(4), lse.bind(6), loss.bind(8)], [1, 1, 1])?;
    let saved = logits.clone();
    Ok(loss.record(
        op,
        &[logits],
        Box::new(move |g, _| {
            let gpu = saved.gpu();
            let out = Tensor::empty(gpu, &[n, n])?;
            let groups = grid_1d(n * n, WG_ELEMENTS);
            let kernel = gpu.kernel(shader("infonce"), "ce_backward")?;
            gpu.dispatch(
                &kernel,
                bytemuck::bytes_of(&ce_params(n, reversed, groups)),
                &[saved.bind(4), lse.bind(6), g.bind(7), out.bind(8)],
                groups,
            )?;
            Ok(vec![Some(out)])
        }),
    ))
}

/// Plain-CPU references in f64 for the tests.
pub mod cpu {
    use super::Combine;

    /// The vector k of segment s: a frame or a consecutive difference.
    fn vector(x: &[f64], frames: usize, dim: usize, s: usize, k: usize, c: &Combine) -> Vec<f64> {
        let at = |f: usize, d: usize| x[(s * frames + f) * dim + d];
        (0..dim).map(|d| if c.transitions { at(k + 1, d) - at(k, d) } else { at(k, d) }).collect()
    }

    /// |v|, scale-safe as the kernels compute it: m |v / m| with m the largest |component|.
    pub fn norm(v: &[f64]) -> f64 {
        let m = v.iter().fold(0.0f64, |m, a| m.max(a.abs()));
        if m == 0.0 || !m.is_finite() {
            // A zero vector, or an infinite component: the plain sum says 0 or inf (NaN stays NaN).
            return v.iter().map(|a| a * a).sum::<f64>().sqrt();
        }
        m * v.iter().map(|a| (a / m) * (a / m)).sum::<f64>().sqrt()
    }

    /// `normalize_combine` of x [rows, frames, dim]: [rows, dim].
    pub fn combine(x: &[f64], rows: usize, frames: usize, dim: usize, c: &Combine) -> Vec<f64> {
        let mut out = vec![0.0; rows * dim];
        for s in 0..rows {
            for k in 0..c.vectors(frames) {
                if !c.used(k) {
                    continue;
                }
                let w = c.weight(k) as f64;
                let v = vector(x, frames, dim, s, k, c);
                let ne = norm(&v) + c.eps as f64;
                for d in 0..dim {
                    out[s * dim + d] += w * v[d] / ne;
                }
            }
        }
        out
    }

    /// The gradient of `sum(combine(x) * g)` with respect to x: [rows, frames, dim].
    pub fn combine_backward(
        x: &[f64],
        g: &[f64],
        rows: usize,
        frames: usize,
        dim: usize,
        c: &Combine,
    ) -> Vec<f64> {
        let mut out = vec![0.0; rows * frames * dim];
        for s in 0..rows {
            let gs = &g[s * dim..(s + 1) * dim];
            for k in 0..c.vectors(frames) {
                if !c.used(k) {
                    continue;
                }
                let w = c.weight(k) as f64;
                let v = vector(x, frames, dim, s, k, c);
                let n = norm(&v);
                let ne = n + c.eps as f64;
                let dot: f64 = v.iter().zip(gs).map(|(a, b)| a * b).sum();
                let b = if n > 0.0 { w * dot / (n * ne * ne) } else { 0.0 };
                for d in 0..dim {
                    // A zero vector with eps = 0 has no direction: NaN, as the forward gives.
                    let dv = if ne == 0.0 { f64::NAN } else { w * gs[d] / ne - b * v[d] };
                    if c.transitions {
                        out[(s * frames + k + 1) * dim + d] += dv;
                        out[(s * frames + k) * dim + d] -= dv;
                    } else {
                        out[(s * frames + k) * dim + d] += dv;
                    }
                }
            }
        }
        out
    }

    /// Row log-sum-exps of an [n, n] matrix (transposed: the column ones).
    /// Log-sum-exp of each row (or column, `transposed`), over `l` and also `-l` when `reversed`.
    fn lse(l: &[f64], n: usize, transposed: bool, reversed: bool) -> Vec<f64> {
        (0..n)
            .map(|i| {
                let at = |j: usize| if transposed { l[j * n + i] } else { l[i * n + j] };
                let mut values: Vec<f64> = (0..n).map(at).collect();
                if reversed {
                    values.extend((0..n).map(|j| -at(j)));
                }
                let m = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                m + values.iter().map(|v| (v - m).exp()).sum::<f64>().ln()
            })
            .collect()
    }

    /// The symmetric cross-entropy of `l` [n, n] and its gradient d loss / d l.
    pub fn symmetric_cross_entropy(l: &[f64], n: usize) -> (f64, Vec<f64>) {
        symmetric_cross_entropy_with(l, n, false)
    }

    /// [`super::symmetric_cross_entropy_with`]: with `reversed`, the columns' softmaxes also run
    /// over the negated logits.
    pub fn symmetric_cross_entropy_with(l: &[f64], n: usize, reversed: bool) -> (f64, Vec<f64>) {
        let (rows, cols) = (lse(l, n, false, false), lse(l, n, true, reversed));
        let loss = (0..n).map(|i| rows[i] + cols[i] - 2.0 * l[i * n + i]).sum::<f64>() / (2.0 * n as f64);
        let mut grad = vec![0.0; n * n];
        for i in 0..n {
            for j in 0..n {
                let v = l[i * n + j];
                let delta = if i == j { 2.0 } else { 0.0 };
                let back = if reversed { (-v - cols[j]).exp() } else { 0.0 };
                grad[i * n + j] =
                    ((v - rows[i]).exp() + (v - cols[j]).exp() - back - delta) / (2.0 * n as f64);
            }
        }
        (loss, grad)
    }

    /// Widens f32 data for the references.
    pub fn to_f64(x: &[f32]) -> Vec<f64> {
        x.iter().map(|&v| v as f64).collect()
    }
}
