//! Elementwise maps: unary functions, broadcasting binary arithmetic, scalar affine maps, fill.
//! Kernels: shaders/elementwise.wgsl (general, strided) and shaders/elementwise_vec4.wgsl (vec4
//! paths for same-shape operands, a row vector over rows and a channel vector over NCHW planes).
//! Each runs on f32 or f16 storage (the output's dtype picks the variant; the maps run in f32).

use super::{WG, contiguous_strides, row_threads};
use crate::dtype::Dtype;
use crate::error::{Error, Result};
use crate::gpu::{Binding, Gpu, Kernel, ShaderSource, grid_1d};
use crate::tensor::Tensor;
use std::sync::Arc;

/// The two elementwise programs, which have f16 variants.
const FILES: [&str; 2] = ["elementwise", "elementwise_vec4"];

/// Every generated elementwise program (for shader validation tests).
pub fn all_variants() -> Vec<ShaderSource> {
    FILES.into_iter().map(super::f16_program).collect()
}

/// Entry point `entry` of `file` on `dtype` storage.
fn program(gpu: &Gpu, file: &'static str, entry: &str, dtype: Dtype) -> Result<Arc<Kernel>> {
    super::storage_kernel(gpu, file, entry, dtype, "elementwise")
}

/// Up to this many dimensions in broadcasting and strided kernels.
pub const MAX_RANK: usize = 8;
/// Consecutive outputs each thread of the strided kernels writes (PER_THREAD in the shader).
const PER_THREAD: usize = 8;
/// vec4s each thread of the vec4 broadcast kernels writes (VEC_PER_THREAD in the shader).
const VEC_PER_THREAD: usize = 4;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct Params {
    pub n: u32,
    pub op: u32,
    pub rank: u32,
    pub row: u32,
    pub alpha: f32,
    pub beta: f32,
    pub contiguous: u32,
    pub swap: u32,
    pub shape: [u32; 8],
    pub sa: [u32; 8],
    pub sb: [u32; 8],
}

impl Params {
    fn new(n: usize, op: u32, groups: [u32; 3]) -> Self {
        Self {
            n: n as u32,
            op,
            rank: 0,
            row: row_threads(groups),
            alpha: 1.0,
            beta: 0.0,
            contiguous: 1,
            swap: 0,
            shape: [1; 8],
            sa: [0; 8],
            sb: [0; 8],
        }
    }
}

/// A unary map. Its derivative is computed from the forward input in the backward kernel.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Unary {
    Identity,
    Neg,
    Exp,
    Log,
    Relu,
    Sigmoid,
    Tanh,
    Sqrt,
    Abs,
    Square,
    /// `scale * x + shift`
    Affine {
        scale: f32,
        shift: f32,
    },
    Recip,
    /// `x ^ p`
    Pow(f32),
    /// `x * sigmoid(1.702 x)`, CLIP's activation.
    QuickGelu,
}

impl Unary {
    fn code(self) -> (u32, f32, f32) {
        match self {
            Unary::Identity => (0, 1.0, 0.0),
            Unary::Neg => (1, 1.0, 0.0),
            Unary::Exp => (2, 1.0, 0.0),
            Unary::Log => (3, 1.0, 0.0),
            Unary::Relu => (4, 1.0, 0.0),
            Unary::Sigmoid => (5, 1.0, 0.0),
            Unary::Tanh => (6, 1.0, 0.0),
            Unary::Sqrt => (7, 1.0, 0.0),
            Unary::Abs => (8, 1.0, 0.0),
            Unary::Square => (9, 1.0, 0.0),
            Unary::Affine { scale, shift } => (10, scale, shift),
            Unary::Recip => (11, 1.0, 0.0),
            Unary::Pow(p) => (12, p, 0.0),
            Unary::QuickGelu => (13, 1.0, 0.0),
        }
    }
}

/// Binary arithmetic with NumPy broadcasting.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Binary {
    Add,
    Sub,
    Mul,
    Div,
    Max,
    Min,
    /// 1 where `a >= b`, else 0 (no gradient).
    GreaterEq,
}

impl Binary {
    fn code(self) -> u32 {
        self as u32
    }
}

fn launch(
    entry: &'static str,
    params: Params,
    a: &Tensor,
    b: Option<&Tensor>,
    out: &Tensor,
    groups: [u32; 3],
) -> Result<()> {
    launch_in("elementwise", entry, params, a.bind(1), b.map(|b| b.bind(2)), out, groups)
}

fn launch_in(
    file: &'static str,
    entry: &'static str,
    params: Params,
    input: Binding<'_>,
    second: Option<Binding<'_>>,
    out: &Tensor,
    groups: [u32; 3],
) -> Result<()> {
    let gpu = out.gpu();
    let kernel = program(gpu, file, entry, out.dtype())?;
    let mut bindings = vec![input, out.bind(3)];
    bindings.extend(second);
    let shape = || crate::tensor::shape_label(out.shape());
    gpu.dispatch_shaped(&kernel, bytemuck::bytes_of(&params), &bindings, groups, 0, &shape)
}

/// A unary kernel (`unary_forward` or `unary_backward`) over `x` (and the gradient `g`) into
/// `out`: on vec4s when the size is a multiple of 4, else one thread per element.
fn launch_unary(entry: &'static str, x: &Tensor, g: Option<&Tensor>, out: &Tensor, op: Unary) -> Result<()> {
    let n = x.numel();
    let (code, alpha, beta) = op.code();
    let vec4 = n > 0 && n.is_multiple_of(4);
    let (file, items) = if vec4 { ("elementwise_vec4", n / 4) } else { ("elementwise", n) };
    let groups = grid_1d(items, WG);
    let mut p = Params::new(items, code, groups);
    p.alpha = alpha;
    p.beta = beta;
    launch_in(file, entry, p, x.bind(1), g.map(|g| g.bind(2)), out, groups)
}

pub(crate) fn fill_into(t: &Tensor, value: f32) -> Result<()> {
    let n = t.numel();
    let (file, items) =
        if n > 0 && n.is_multiple_of(4) { ("elementwise_vec4", n / 4) } else { ("elementwise", n) };
    let groups = grid_1d(items, WG);
    let mut p = Params::new(items, 0, groups);
    p.alpha = value;
    let kernel = program(t.gpu(), file, "fill", t.dtype())?;
    let shape = || crate::tensor::shape_label(t.shape());
    t.gpu().dispatch_shaped(&kernel, bytemuck::bytes_of(&p), &[t.bind(3)], groups, 0, &shape)
}

fn unary_raw(x: &Tensor, op: Unary) -> Result<Tensor> {
    let out = Tensor::empty_dtype(x.gpu(), x.shape(), x.dtype())?;
    launch_unary("unary_forward", x, None, &out, op)?;
    Ok(out)
}

/// `g * op'(x)`
pub(crate) fn unary_backward_raw(x: &Tensor, g: &Tensor, op: Unary) -> Result<Tensor> {
    same_dtype("unary backward", x, g)?;
    let out = Tensor::empty_dtype(x.gpu(), x.shape(), x.dtype())?;
    launch_unary("unary_backward", x, Some(g), &out, op)?;
    Ok(out)
}

/// An error naming `op` unless `a` and `b` are stored alike (no kernel mixes dtypes).
fn same_dtype(op: &'static str, a: &Tensor, b: &Tensor) -> Result<()> {
    if a.dtype() == b.dtype() {
        return Ok(());
    }
    Err(Error::invalid(op, format!("operands of one dtype, got {} and {}", a.dtype(), b.dtype())))
}

/// The shape two operands broadcast to, NumPy style.
pub fn broadcast_shape(op: &'static str, a: &[usize], b: &[usize]) -> Result<Vec<usize>> {
    let rank = a.len().max(b.len());
    let mut out = vec![0; rank];
    for d in 0..rank {
        let da = if d + a.len() >= rank { a[d + a.len() - rank] } else { 1 };
        let db = if d + b.len() >= rank { b[d + b.len() - rank] } else { 1 };
        out[d] = match (da, db) {
            (x, y) if x == y => x,
            (1, y) => y,
            (x, 1) => x,
            _ => {
                return Err(Error::shape(op, format!("{a:?} and {b:?} do not broadcast")));
            }
        };
    }
    Ok(out)
}

/// Element strides that read `shape` as if it were broadcast to `out` (0 on broadcast dims).
pub(crate) fn broadcast_strides(shape: &[usize], out: &[usize]) -> Vec<usize> {
    let strides = contiguous_strides(shape);
    let offset = out.len() - shape.len();
    (0..out.len())
        .map(|d| if d < offset || shape[d - offset] == 1 { 0 } else { strides[d - offset] })
        .collect()
}

/// The dimensions of a strided launch as (size, stride of a, stride of b), merging dimensions where
/// both inputs allow it so that the index arithmetic stays short; size-1 dimensions are dropped and
/// a single element keeps one dimension of size 1.
fn merge_dims(out: &[usize], sa: &[usize], sb: &[usize]) -> Vec<(usize, usize, usize)> {
    // Merge d into d+1 when both inputs are contiguous across the boundary (or both broadcast).
    let mut dims: Vec<(usize, usize, usize)> = Vec::new();
    for d in 0..out.len() {
        if out[d] == 1 {
            continue;
        }
        if let Some(last) = dims.last_mut() {
            let (size, la, lb) = *last;
            if la == sa[d] * out[d] && lb == sb[d] * out[d] {
                *last = (size * out[d], sa[d], sb[d]);
                continue;
            }
        }
        dims.push((out[d], sa[d], sb[d]));
    }
    if dims.is_empty() {
        // A single element: one dimension of size 1 keeps the kernels' last-dimension logic simple.
        dims.push((1, 0, 0));
    }
    dims
}

/// Fills `shape`/`sa`/`sb` for a strided launch (see [`merge_dims`]).
fn set_strides(p: &mut Params, op: &'static str, out: &[usize], sa: &[usize], sb: &[usize]) -> Result<()> {
    let dims = merge_dims(out, sa, sb);
    if dims.len() > MAX_RANK {
        return Err(Error::invalid(
            op,
            format!("at most {MAX_RANK} non-mergeable dimensions, shape {out:?}"),
        ));
    }
    p.rank = dims.len() as u32;
    for (d, (size, a, b)) in dims.into_iter().enumerate() {
        p.shape[d] = size as u32;
        p.sa[d] = a as u32;
        p.sb[d] = b as u32;
    }
    p.contiguous = 0;
    Ok(())
}

/// How a broadcasting binary map runs on vec4s (shaders/elementwise_vec4.wgsl), chosen on the host
/// per launch from the operands' shapes. `swap` is set when the broadcast operand is the left one.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Vec4Layout {
    /// Both operands have the output's size (equal shapes up to leading 1s).
    Same,
    /// Rows `[rows, width]` against one row `[width]`: a bias over the last dimension.
    Row { width: usize, swap: bool },
    /// Planes `[n, channels, plane]` against one value per channel: a channel vector over NCHW
    /// (`[C, 1, 1]`), a column `[rows, 1]` over rows (`n` = 1), or a scalar (`channels` = 1).
    Channel { channels: usize, plane: usize, swap: bool },
}

/// The vec4 layout of `a (op) b`, or None when it needs the general strided kernel: a layout
/// other than the three above, or an innermost size (the row width, the plane, the element count)
/// that is not a multiple of 4.
pub fn vec4_layout(a: &[usize], b: &[usize]) -> Result<Option<Vec4Layout>> {
    let out = broadcast_shape("binary", a, b)?;
    let n: usize = out.iter().product();
    let (na, nb): (usize, usize) = (a.iter().product(), b.iter().product());
    if n == 0 || !n.is_multiple_of(4) {
        return Ok(None);
    }
    if na == n && nb == n {
        return Ok(Some(Vec4Layout::Same));
    }
    // The full operand is contiguous in the output's layout; the other is broadcast.
    let (full, part, swap) = if na == n {
        (a, b, false)
    } else if nb == n {
        (b, a, true)
    } else {
        return Ok(None);
    };
    let dims = merge_dims(&out, &broadcast_strides(full, &out), &broadcast_strides(part, &out));
    let layout = match dims.as_slice() {
        [(plane, 1, 0)] => Vec4Layout::Channel { channels: 1, plane: *plane, swap },
        [(_, _, 0), (width, 1, 1)] => Vec4Layout::Row { width: *width, swap },
        [(channels, _, 1), (plane, 1, 0)] => Vec4Layout::Channel { channels: *channels, plane: *plane, swap },
        [(_, _, 0), (channels, _, 1), (plane, 1, 0)] => {
            Vec4Layout::Channel { channels: *channels, plane: *plane, swap }
        }
        _ => return Ok(None),
    };
    let inner = match layout {
        Vec4Layout::Row { width, .. } => width,
        Vec4Layout::Channel { plane, .. } => plane,
        Vec4Layout::Same => n,
    };
    Ok(inner.is_multiple_of(4).then_some(layout))
}

/// `a (op) b` on vec4s in `layout` into `out`.
fn binary_vec4(a: &Tensor, b: &Tensor, op: Binary, layout: Vec4Layout, out: &Tensor) -> Result<()> {
    let n4 = out.numel() / 4;
    let (full, part) = match layout {
        Vec4Layout::Row { swap: true, .. } | Vec4Layout::Channel { swap: true, .. } => (b, a),
        _ => (a, b),
    };
    let (entry, threads, slot, shape, swap) = match layout {
        Vec4Layout::Same => ("binary_same", n4, 2, [1, 1], false),
        Vec4Layout::Row { width, swap } => {
            ("binary_row", n4.div_ceil(VEC_PER_THREAD), 2, [width / 4, 1], swap)
        }
        Vec4Layout::Channel { channels, plane, swap } => {
            ("binary_channel", n4.div_ceil(VEC_PER_THREAD), 4, [plane / 4, channels], swap)
        }
    };
    let groups = grid_1d(threads, WG);
    let mut p = Params::new(n4, op.code(), groups);
    p.shape[0] = shape[0] as u32;
    p.shape[1] = shape[1] as u32;
    p.swap = u32::from(swap);
    launch_in("elementwise_vec4", entry, p, full.bind(1), Some(part.bind(slot)), out, groups)
}

fn binary_raw(a: &Tensor, b: &Tensor, op: Binary) -> Result<Tensor> {
    let name = "binary";
    let out_shape = broadcast_shape(name, a.shape(), b.shape())?;
    same_dtype(name, a, b)?;
    let out = Tensor::empty_dtype(a.gpu(), &out_shape, a.dtype())?;
    if let Some(layout) = vec4_layout(a.shape(), b.shape())? {
        binary_vec4(a, b, op, layout, &out)?;
        return Ok(out);
    }
    let groups = grid_1d(out.numel().div_ceil(PER_THREAD), WG);
    let mut p = Params::new(out.numel(), op.code(), groups);
    if a.shape() != out_shape.as_slice() || b.shape() != out_shape.as_slice() {
        let sa = broadcast_strides(a.shape(), &out_shape);
        let sb = broadcast_strides(b.shape(), &out_shape);
        set_strides(&mut p, name, &out_shape, &sa, &sb)?;
    }
    launch("binary_forward", p, a, Some(b), &out, groups)?;
    Ok(out)
}

/// out[i] = alpha * x[strided(i)] for an output of `out_shape`: on vec4s where the innermost
/// dimension (after merging) is contiguous in x and a multiple of 4, and every other stride a
/// multiple of 4 (a head split or merge, a transpose of [.., L, d] blocks, a broadcast over
/// rows), else one element at a time.
pub(crate) fn strided_copy(x: &Tensor, out_shape: &[usize], strides: &[usize], alpha: f32) -> Result<Tensor> {
    let out = Tensor::empty_dtype(x.gpu(), out_shape, x.dtype())?;
    let zeros = vec![0; out_shape.len()];
    let dims = merge_dims(out_shape, strides, &zeros);
    let vec4 = dims.last().is_some_and(|&(size, stride, _)| stride == 1 && size.is_multiple_of(4))
        && dims.iter().rev().skip(1).all(|&(_, stride, _)| stride.is_multiple_of(4));
    let (file, width) = if vec4 { ("elementwise_vec4", 4) } else { ("elementwise", 1) };
    let items = out.numel() / width;
    let groups = grid_1d(items.div_ceil(PER_THREAD), WG);
    let mut p = Params::new(items, 0, groups);
    p.alpha = alpha;
    // In vec4s: the innermost size and every stride but its unit one divide by 4.
    let (mut shape, mut sa): (Vec<usize>, Vec<usize>) = dims.iter().map(|&(size, a, _)| (size, a)).unzip();
    if vec4 {
        let last = shape.len() - 1;
        shape[last] /= 4;
        sa.iter_mut().take(last).for_each(|a| *a /= 4);
    }
    set_strides(&mut p, "strided_copy", &shape, &sa, &vec![0; shape.len()])?;
    launch_in(file, "strided_copy", p, x.bind(1), None, &out, groups)?;
    Ok(out)
}

impl Tensor {
    /// Overwrites this tensor's values with `src`'s (same shape), in place and off the tape: how
    /// optimisers write updated parameters back. A `src` of another dtype is cast into it (an f32
    /// master weight into its f16 working copy; no f16 shader needed).
    pub fn assign_(&self, src: &Tensor) -> Result<()> {
        if src.shape() != self.shape() {
            return Err(Error::shape(
                "assign_",
                format!("cannot write {:?} into {:?}", src.shape(), self.shape()),
            ));
        }
        if src.same_storage(self) {
            return Ok(());
        }
        if src.dtype() != self.dtype() {
            return super::cast::cast_into(src, self);
        }
        launch_unary("unary_forward", src, None, self, Unary::Identity)
    }

    /// Applies a unary map, recording its backward.
    pub fn unary(&self, op: Unary) -> Result<Tensor> {
        let out = unary_raw(self, op)?;
        let x = self.clone();
        Ok(out.record("unary", &[self], Box::new(move |g, _| Ok(vec![Some(unary_backward_raw(&x, g, op)?)]))))
    }
    pub fn neg(&self) -> Result<Tensor> {
        self.unary(Unary::Neg)
    }
    pub fn exp(&self) -> Result<Tensor> {
        self.unary(Unary::Exp)
    }
    pub fn log(&self) -> Result<Tensor> {
        self.unary(Unary::Log)
    }
    pub fn relu(&self) -> Result<Tensor> {
        self.unary(Unary::Relu)
    }
    pub fn sigmoid(&self) -> Result<Tensor> {
        self.unary(Unary::Sigmoid)
    }
    pub fn tanh(&self) -> Result<Tensor> {
        self.unary(Unary::Tanh)
    }
    pub fn sqrt(&self) -> Result<Tensor> {
        self.unary(Unary::Sqrt)
    }
    pub fn abs(&self) -> Result<Tensor> {
        self.unary(Unary::Abs)
    }
    pub fn square(&self) -> Result<Tensor> {
        self.unary(Unary::Square)
    }
    pub fn recip(&self) -> Result<Tensor> {
        self.unary(Unary::Recip)
    }
    pub fn powf(&self, p: f32) -> Result<Tensor> {
        self.unary(Unary::Pow(p))
    }
    pub fn quick_gelu(&self) -> Result<Tensor> {
        self.unary(Unary::QuickGelu)
    }
    /// `scale * self`
    pub fn scale(&self, scale: f32) -> Result<Tensor> {
        self.unary(Unary::Affine { scale, shift: 0.0 })
    }
    /// `self + shift`
    pub fn add_scalar(&self, shift: f32) -> Result<Tensor> {
        self.unary(Unary::Affine { scale: 1.0, shift })
    }

    /// Broadcasting binary arithmetic, recording its backward.
    pub fn binary(&self, other: &Tensor, op: Binary) -> Result<Tensor> {
        let out = binary_raw(self, other, op)?;
        let (a, b) = (self.clone(), other.clone());
        Ok(out.record(
            "binary",
            &[self, other],
            Box::new(move |g, needs| {
                let (ga, gb) = match op {
                    Binary::Add => (needs[0].then(|| g.clone()), needs[1].then(|| g.clone())),
                    Binary::Sub => (needs[0].then(|| g.clone()), needs[1].then(|| g.neg()).transpose()?),
                    Binary::Mul => (
                        needs[0].then(|| binary_raw(g, &b, Binary::Mul)).transpose()?,
                        needs[1].then(|| binary_raw(g, &a, Binary::Mul)).transpose()?,
                    ),
                    Binary::Div => {
                        let ga = binary_raw(g, &b, Binary::Div)?;
                        // d(a/b)/db = -(a/b)/b = -ga * a / b
                        let gb = if needs[1] {
                            Some(binary_raw(&binary_raw(&ga, &a, Binary::Mul)?, &b, Binary::Div)?.neg()?)
                        } else {
                            None
                        };
                        (needs[0].then_some(ga), gb)
                    }
                    Binary::Max | Binary::Min => {
                        // The gradient goes to the operand that won (to a on ties).
                        let mask = if op == Binary::Max {
                            binary_raw(&a, &b, Binary::GreaterEq)?
                        } else {
                            binary_raw(&b, &a, Binary::GreaterEq)?
                        };
                        let ga = binary_raw(g, &mask, Binary::Mul)?;
                        let gb = if needs[1] { Some(binary_raw(g, &ga, Binary::Sub)?) } else { None };
                        (needs[0].then_some(ga), gb)
                    }
                    // A comparison is piecewise constant: no gradient flows through it.
                    Binary::GreaterEq => (None, None),
                };
                Ok(vec![
                    ga.map(|t| t.sum_to_shape(a.shape())).transpose()?,
                    gb.map(|t| t.sum_to_shape(b.shape())).transpose()?,
                ])
            }),
        ))
    }
    pub fn add(&self, other: &Tensor) -> Result<Tensor> {
        self.binary(other, Binary::Add)
    }
    pub fn sub(&self, other: &Tensor) -> Result<Tensor> {
        self.binary(other, Binary::Sub)
    }
    pub fn mul(&self, other: &Tensor) -> Result<Tensor> {
        self.binary(other, Binary::Mul)
    }
    pub fn div(&self, other: &Tensor) -> Result<Tensor> {
        self.binary(other, Binary::Div)
    }
    pub fn maximum(&self, other: &Tensor) -> Result<Tensor> {
        self.binary(other, Binary::Max)
    }
    pub fn minimum(&self, other: &Tensor) -> Result<Tensor> {
        self.binary(other, Binary::Min)
    }
}

/// Plain-CPU references for the tests.
pub mod cpu {
    use super::{Binary, Unary, broadcast_strides};

    fn sigmoid(x: f32) -> f32 {
        1.0 / (1.0 + (-x).exp())
    }

    pub fn unary(x: &[f32], op: Unary) -> Vec<f32> {
        x.iter()
            .map(|&x| match op {
                Unary::Identity => x,
                Unary::Neg => -x,
                Unary::Exp => x.exp(),
                Unary::Log => x.ln(),
                Unary::Relu => x.max(0.0),
                Unary::Sigmoid => sigmoid(x),
                Unary::Tanh => x.tanh(),
                Unary::Sqrt => x.sqrt(),
                Unary::Abs => x.abs(),
                Unary::Square => x * x,
                Unary::Affine { scale, shift } => scale * x + shift,
                Unary::Recip => 1.0 / x,
                Unary::Pow(p) => x.powf(p),
                Unary::QuickGelu => x * sigmoid(1.702 * x),
            })
            .collect()
    }

    pub fn binary(a: &[f32], sa: &[usize], b: &[f32], sb: &[usize], op: Binary) -> (Vec<f32>, Vec<usize>) {
        let out = super::broadcast_shape("cpu", sa, sb).expect("broadcastable");
        let (ta, tb) = (broadcast_strides(sa, &out), broadcast_strides(sb, &out));
        let n: usize = out.iter().product();
        let mut y = vec![0.0; n];
        for (i, yi) in y.iter_mut().enumerate() {
            let (mut rem, mut ia, mut ib) = (i, 0, 0);
            for d in (0..out.len()).rev() {
                let c = rem % out[d];
                rem /= out[d];
                ia += c * ta[d];
                ib += c * tb[d];
            }
            let (x, z) = (a[ia], b[ib]);
            *yi = match op {
                Binary::Add => x + z,
                Binary::Sub => x - z,
                Binary::Mul => x * z,
                Binary::Div => x / z,
                Binary::Max => x.max(z),
                Binary::Min => x.min(z),
                Binary::GreaterEq => f32::from(u8::from(x >= z)),
            };
        }
        (y, out)
    }
}
