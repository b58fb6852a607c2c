//! 2-D convolution (NCHW, stride, zero padding, optional bias, no groups) and its backward, as
//! implicit GEMMs: the GEMM operands are gathered from the tensors inside the kernels, so no
//! im2col buffer the size of the activations exists.
//!
//! Two kernel families, chosen per adapter like [`MatmulKernel`]:
//! - `subgroup` (shaders/conv2d_subgroup.wgsl, unrolled here per subgroup width and register
//!   block): CPU adapters with fixed-width subgroups (lavapipe), where loads are costly and
//!   subgroup shuffles are not. Passes whose rows are whole fours (stride 1, or 2 forward and
//!   weight gradient) take its sliding-window entry points (`window`), which load each kernel
//!   row's inputs once for all its taps.
//! - `tiled` (shaders/conv2d.wgsl): workgroup-memory tiles, what GPUs want (and the fallback on
//!   CPU adapters without subgroups).
//!
//! Every pass runs on f32 or f16 storage with f32 accumulators (`Storage`); backward-weight's
//! partial sums stay f32 until the sum over the splits, then take the inputs' dtype.
//!
//! A 1x1 convolution with stride 1 and no padding is already a GEMM per image; its forward and
//! data gradient run on the matmul kernels of the same family. The bias gradient is a sum of the
//! output gradient over (n, h, w), done with the reductions.

use super::cast::cast_raw;
use super::elementwise::{broadcast_strides, strided_copy, unary_backward_raw};
use super::matmul::{Problem, matmul_moments_raw, matmul_raw, matmul_sum_batch_raw};
use super::reduce::sum_axis_raw;
use super::{MatmulKernel, MatmulOptions, Unary};
use super::{output_moments, shader};
use crate::dtype::Dtype;
use crate::error::{Error, Result};
use crate::gpu::family::kernel_family;
use crate::gpu::{Gpu, ShaderSource, Template};
use crate::tensor::Tensor;
use std::fmt::Write;
use std::sync::OnceLock;

kernel_family! {
    /// Which conv2d kernel family runs.
    pub enum Conv2dKernel {
        /// Subgroup-shared register blocks (default on CPU adapters with fixed-width subgroups).
        Subgroup = "subgroup",
        /// Workgroup-memory tiles (default on GPUs and on CPU adapters without subgroups).
        Tiled = "tiled",
    }
    op: "conv2d", env: "DECISIONNCE_CONV", gpu: Tiled, cpu: Tiled, subgroup: Subgroup on [4, 8, 16, 32],
}

impl Conv2dKernel {
    /// The matmul family with the same tiling, for the convolutions that are plain GEMMs.
    fn matmul(self) -> MatmulKernel {
        match self {
            Self::Subgroup => MatmulKernel::Subgroup,
            Self::Tiled => MatmulKernel::Tiled,
        }
    }
}

/// Stride and zero padding, the same along height and width.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Conv2dOptions {
    pub stride: usize,
    pub padding: usize,
}

impl Default for Conv2dOptions {
    fn default() -> Self {
        Self { stride: 1, padding: 0 }
    }
}

impl Conv2dOptions {
    pub fn new(stride: usize, padding: usize) -> Self {
        Self { stride, padding }
    }
}

/// The sizes of one convolution.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Conv2dGeometry {
    pub batch: usize,
    pub cin: usize,
    pub h: usize,
    pub w: usize,
    pub cout: usize,
    pub kh: usize,
    pub kw: usize,
    pub oh: usize,
    pub ow: usize,
    pub stride: usize,
    pub pad: usize,
}

impl Conv2dGeometry {
    /// Checks an input [N, Cin, H, W] against a weight [Cout, Cin, KH, KW] (and a bias `[Cout]`).
    pub fn new(x: &[usize], weight: &[usize], bias: Option<&[usize]>, opts: Conv2dOptions) -> Result<Self> {
        let op = "conv2d";
        if x.len() != 4 {
            return Err(Error::shape(op, format!("input must be [N, C, H, W], got {x:?}")));
        }
        if weight.len() != 4 {
            return Err(Error::shape(op, format!("weight must be [Cout, Cin, KH, KW], got {weight:?}")));
        }
        if weight[1] != x[1] {
            return Err(Error::shape(
                op,
                format!("weight {weight:?} expects {} input channels, input {x:?} has {}", weight[1], x[1]),
            ));
        }
        if let Some(b) = bias
            && b != [weight[0]]
        {
            return Err(Error::shape(op, format!("bias must be [{}], got {b:?}", weight[0])));
        }
        if opts.stride == 0 {
            return Err(Error::invalid(op, "stride must be at least 1"));
        }
        let (kh, kw) = (weight[2], weight[3]);
        let (hp, wp) = (x[2] + 2 * opts.padding, x[3] + 2 * opts.padding);
        if kh == 0 || kw == 0 || hp < kh || wp < kw {
            return Err(Error::shape(
                op,
                format!(
                    "kernel {kh}x{kw} does not fit the {}x{} input padded by {} ({hp}x{wp})",
                    x[2], x[3], opts.padding
                ),
            ));
        }
        let g = Self {
            batch: x[0],
            cin: x[1],
            h: x[2],
            w: x[3],
            cout: weight[0],
            kh,
            kw,
            oh: (hp - kh) / opts.stride + 1,
            ow: (wp - kw) / opts.stride + 1,
            stride: opts.stride,
            pad: opts.padding,
        };
        // Kernels index with u32.
        let largest = [g.batch * g.cin * g.h * g.w, g.batch * g.cout * g.oh * g.ow, g.cout * g.cin * kh * kw];
        if largest.iter().any(|&n| n > u32::MAX as usize / 2) {
            return Err(Error::invalid(op, format!("{g:?} is too large for 32-bit indexing")));
        }
        Ok(g)
    }
    /// A 1x1 convolution with stride 1 and no padding: a plain GEMM per image.
    pub fn is_pointwise(&self) -> bool {
        self.kh == 1 && self.kw == 1 && self.stride == 1 && self.pad == 0
    }
    pub fn out_shape(&self) -> [usize; 4] {
        [self.batch, self.cout, self.oh, self.ow]
    }
    /// Multiply-adds of the forward pass (each backward pass does as many).
    pub fn macs(&self) -> usize {
        self.batch * self.cout * self.oh * self.ow * self.cin * self.kh * self.kw
    }
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    batch: u32,
    cin: u32,
    h: u32,
    w: u32,
    cout: u32,
    oh: u32,
    ow: u32,
    kh: u32,
    kw: u32,
    stride: u32,
    pad: u32,
    has_bias: u32,
    m: u32,
    n: u32,
    k: u32,
    k_total: u32,
    gx: u32,
    flags: u32,
    _pad: [u32; 2],
}

/// A convolution of input `x` ([N, Cin, H, W]) to `cout` channels as the benchmarks and the
/// profile by shape write it: `NxCINxHxW kK sS pP -> COUT` (`kKHxKW` for a non-square kernel).
pub(crate) fn label(x: [usize; 4], cout: usize, kh: usize, kw: usize, stride: usize, pad: usize) -> String {
    let [n, cin, h, w] = x;
    let k = if kh == kw { kh.to_string() } else { format!("{kh}x{kw}") };
    format!("{n}x{cin}x{h}x{w} k{k} s{stride} p{pad} -> {cout}")
}

impl Params {
    /// This launch's convolution as [`label`] writes it.
    fn label(&self) -> String {
        let d = |v: u32| v as usize;
        let x = [d(self.batch), d(self.cin), d(self.h), d(self.w)];
        label(x, d(self.cout), d(self.kh), d(self.kw), d(self.stride), d(self.pad))
    }

    fn new(g: &Conv2dGeometry, m: usize, n: usize, k: usize, k_total: usize) -> Self {
        Self {
            batch: g.batch as u32,
            cin: g.cin as u32,
            h: g.h as u32,
            w: g.w as u32,
            cout: g.cout as u32,
            oh: g.oh as u32,
            ow: g.ow as u32,
            kh: g.kh as u32,
            kw: g.kw as u32,
            stride: g.stride as u32,
            pad: g.pad as u32,
            has_bias: 0,
            m: m as u32,
            n: n as u32,
            k: k as u32,
            k_total: k_total as u32,
            gx: 0,
            flags: 0,
            _pad: [0; 2],
        }
    }
}

/// Register blocking of the `subgroup` kernels at `lanes` lanes: RA row registers and NB vec4
/// column groups per lane ([`super::subgroup_gemm_block`]). Overridable for tuning with
/// DECISIONNCE_CONV_BLOCK=RA,NB.
fn subgroup_block(lanes: u32) -> (u32, u32) {
    block_override().unwrap_or_else(|| super::subgroup_gemm_block(lanes))
}

/// DECISIONNCE_CONV_BLOCK=RA,NB, read once: the block of every pass that does not take a small
/// one, windows included.
fn block_override() -> Option<(u32, u32)> {
    static BLOCK: OnceLock<Option<[u32; 2]>> = OnceLock::new();
    super::tuning_override(&BLOCK, "DECISIONNCE_CONV_BLOCK").map(|[ra, nb]| (ra, nb))
}

/// The register block of the sliding-window forward and data-gradient passes at `lanes` lanes for
/// a pass of `rows` rows: tiles of at most 16 rows, half the other passes', and for a pass of at
/// most one subgroup's width of rows one row register and one column group. Each row register
/// there holds its kernel row's KW taps of A as well as its accumulators, and at 32 rows LLVM runs
/// out of registers. Measured on lavapipe, RN50 3x3 layers at 16 images, forward / data gradient:
/// at 8 lanes (2, 1) against (4, 1) 96.6 / 99.1 against 140.4 / 134.4 ms (64 channels at 56x56),
/// 300 / 389 against 508 / 646 ms (256 at 28x28); at 16 lanes (1, 1) against (2, 1) 65.2 / 62.1
/// against 89.5 / 79.4 ms, 250 / 280 against 280 / 302 ms, and the RN50 stem's 32 channels at
/// 112x112 78.9 / 77.4 against 95.8 / 89.9 ms. The tiny model's 4-16-channel layers (128 images),
/// its five 3x3 forwards in all, against the small blocks (1, 4) and (2, 2) they took before:
/// 30.8 / 30.9 against 34.7 / 37.2 ms (16 lanes), 25.1 against 34.8 ms (8 lanes); its four data
/// gradients 15.6 / 17.6 against 19.3 / 20.5 ms (16 lanes), 15.2 / 16.5 against 18.2 / 19.9 ms (8
/// lanes; alternated, a noisy hour). The weight gradient's window keeps 32 rows (at 16 lanes (1, 1)
/// took 81 against 64 ms), and so do the passes without a window (a 7x7 map: 85 against 67 ms).
/// DECISIONNCE_CONV_BLOCK overrides it too; with DECISIONNCE_CONV_SMALL=off a pass of few rows
/// takes the 16-row block.
fn window_block(lanes: u32, rows: usize) -> (u32, u32) {
    let rows = if small_blocks_off() { 16 } else { rows.clamp(1, 16) } as u32;
    block_override().unwrap_or_else(|| (rows.div_ceil(lanes.max(1)).clamp(1, 4), 1))
}

/// DECISIONNCE_CONV_SMALL=off: passes with few rows keep the default tiles, for comparison.
fn small_blocks_off() -> bool {
    static OFF: OnceLock<bool> = OnceLock::new();
    super::switched_off(&OFF, "DECISIONNCE_CONV_SMALL")
}

/// The register block of a `subgroup` pass with few rows and no forward or data-gradient window
/// (those take [`window_block`]), where the default's row registers (32 rows) would be mostly
/// padding. Measured on lavapipe, 8 lanes, before the windows: at most one subgroup's width of
/// rows, the forward of a 4- or 8-channel stem layer 1.2-1.8x faster at (1, 4) than at (4, 1), the
/// backward passes best at (1, 2); up to two widths (a 16-channel 3x3 layer), (2, 2) 2.0-2.2x
/// faster than (4, 1) in all three passes. At 16 lanes the default tile's 32 rows are two widths,
/// so only passes of at most one width take a small block. The column groups never exceed what
/// the pass's `cols` columns need (a stem's weight gradient has 36-48: at 16 lanes two groups of
/// 64 would be mostly padding). `None` for more rows, or with DECISIONNCE_CONV_SMALL=off, for
/// comparison.
fn small_block(pass: Pass, rows: usize, cols: usize, lanes: u32) -> Option<(u32, u32)> {
    let off = small_blocks_off();
    let default_rows = lanes as usize * subgroup_block(lanes).0 as usize;
    let lanes = lanes as usize;
    let (ra, nb) = match pass {
        _ if off || 2 * rows > default_rows => return None,
        _ if rows > lanes => (2, 2),
        Pass::Forward => (1, 4),
        Pass::BackwardData | Pass::BackwardWeight => (1, 2),
    };
    Some((ra, nb.min(cols.div_ceil(4 * lanes).max(1) as u32)))
}

/// What a sliding-window program is unrolled for: kernel width and stride, and whether its
/// forward and data-gradient windows read their rows in aligned fours.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
struct Window {
    kw: u32,
    stride: u32,
    vector: Option<VectorWindow>,
}

/// A forward or data-gradient window read as vectors: each lane loads its own 4 * stride inputs
/// of a row as aligned fours (on lavapipe a vec4 load costs about what two scalar ones do, where
/// the scalar window loads 3 * stride + KW values) and takes the `pad` values left of them and the
/// KW - pad - stride right of them from its neighbour lanes' registers. Only the tile's first and
/// last lanes load those from memory, and not even they where every run of a subgroup's columns
/// is whole rows (`whole_rows`: the row divides 4 * lanes), whose ends are the zero padding.
/// Needs the row read to be the row written times the stride (w = stride * ow forward, w = ow
/// backward-data), which makes the fours aligned. The weight gradient's window, whose lanes all
/// walk the same positions, loads dY's four positions and its own 4 * stride inputs as fours and
/// the values beside them one by one.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
struct VectorWindow {
    pad: u32,
    whole_rows: bool,
}

impl Window {
    /// The vector form for the entry point of `pass`, where its kernel width, stride and padding
    /// allow one. A program holds every pass's entry point but is keyed by the launch that made
    /// it, whose pass's geometry chose `vector` ([`vector_window`]); the other entry points take
    /// it where it fits them too.
    fn vector_for(self, pass: Pass) -> Option<VectorWindow> {
        self.vector.filter(|v| match pass {
            Pass::Forward | Pass::BackwardData => v.pad <= 4 && (0..=4).contains(&self.right(v.pad)),
            Pass::BackwardWeight => v.pad + self.stride <= 4,
        })
    }
    /// Values right of a lane's own 4 * stride inputs in a forward or data-gradient window that
    /// has `pad` values left of them.
    fn right(self, pad: u32) -> i64 {
        i64::from(self.kw) - i64::from(pad) - i64::from(self.stride)
    }
}

/// The vector form of the window of `pass` (forward, or backward-data at stride 1) on a
/// subgroup of `lanes`, where its geometry allows one ([`VectorWindow`]). Off with
/// DECISIONNCE_CONV_VECTOR_WINDOW=off, for comparison.
fn vector_window(pass: Pass, g: &Conv2dGeometry, lanes: u32) -> Option<VectorWindow> {
    static OFF: OnceLock<bool> = OnceLock::new();
    let off = super::switched_off(&OFF, "DECISIONNCE_CONV_VECTOR_WINDOW");
    let fours = g.w.is_multiple_of(4);
    let fits = match pass {
        // The row read is the row written times the stride: a lane's own inputs are aligned fours.
        Pass::Forward => fours && g.w == g.stride * g.ow,
        Pass::BackwardData => fours && g.stride == 1 && g.w == g.ow,
        // The weight gradient's positions are one row, the same for every lane: a lane loads the
        // 4 * stride inputs from ox * stride as fours and the values beside them one by one, so
        // the row read need only hold them.
        Pass::BackwardWeight => fours && g.stride * g.ow <= g.w,
    };
    // Only the forward and data gradient share values between lanes; both write rows of ow.
    let whole_rows = pass != Pass::BackwardWeight && (4 * lanes as usize).is_multiple_of(g.ow);
    let v = VectorWindow { pad: g.pad as u32, whole_rows };
    let w = Window { kw: g.kw as u32, stride: g.stride as u32, vector: Some(v) };
    (!off && fits).then_some(v).filter(|_| w.vector_for(pass).is_some())
}

/// The sliding-window pass of a convolution (the `_window` entry points), when its geometry
/// allows one: the row the pass writes (ow forward, w backward-data) or reduces over (ow
/// backward-weight) a multiple of 4, so that a lane's 4 consecutive columns or a step's 4
/// positions lie in one row; 2 to [`MAX_WINDOW`] taps wide (4 backward-weight); stride 1, or 2
/// forward and backward-weight (a stem: 4 columns then read 6 + KW inputs, not 4 * KW).
/// Only the `subgroup` family has window kernels. Off with DECISIONNCE_CONV_WINDOW=off, for
/// comparison. `lanes`, the subgroup's width where it is fixed, decides the [`VectorWindow`].
fn window(pass: Pass, g: &Conv2dGeometry, kernel: Conv2dKernel, lanes: Option<u32>) -> Option<Window> {
    static OFF: OnceLock<bool> = OnceLock::new();
    let off = super::switched_off(&OFF, "DECISIONNCE_CONV_WINDOW");
    // Backward-weight's columns are one kernel row's taps padded to 4.
    let (width, widest, strides) = match pass {
        Pass::Forward => (g.ow, MAX_WINDOW, 2),
        Pass::BackwardData => (g.w, MAX_WINDOW, 1),
        Pass::BackwardWeight => (g.ow, 4, 2),
    };
    let fits = g.stride <= strides && width % 4 == 0 && (2..=widest as usize).contains(&g.kw);
    if off || !fits || kernel != Conv2dKernel::Subgroup {
        return None;
    }
    let vector = lanes.and_then(|lanes| vector_window(pass, g, lanes));
    Some(Window { kw: g.kw as u32, stride: g.stride as u32, vector })
}

/// The widest kernel the window kernels unroll (its 3 * stride + KW window values per channel
/// stay in registers).
const MAX_WINDOW: u32 = 7;

/// How a launch stores its inputs and its output (conv2d_params' aliases S and O).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
struct Storage {
    input: Dtype,
    out: Dtype,
}

impl Storage {
    /// `t` with this storage, and `enable f16;` at the file's `// @ENABLE` where it needs it
    /// (never in the f32 text, which must validate without the feature).
    fn apply(self, mut t: Template<'_>) -> Template<'_> {
        if self.input != Dtype::F32 {
            t = t.set("S", self.input.wgsl());
        }
        if self.out != Dtype::F32 {
            t = t.set("O", self.out.wgsl());
        }
        if self.input == Dtype::F16 || self.out == Dtype::F16 {
            t = t.fill("ENABLE", "enable f16;\n");
        }
        t
    }
    /// What a program's key adds (nothing for all-f32, so f32 keys stay as they were).
    fn key(self) -> String {
        if self == Self::default() { String::new() } else { format!(" s={} o={}", self.input, self.out) }
    }
    /// The cache key of the tiled program with this storage.
    fn tiled_key(self) -> String {
        format!("conv2d[{}]", self.key().trim_start())
    }
    /// The tiled program with this storage.
    fn tiled(self) -> ShaderSource {
        self.apply(Template::new(shader("conv2d"), self.tiled_key())).build()
    }
}

/// One generated subgroup program: subgroup width, register blocking, the rows of its tile
/// and storage.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
struct SubgroupConv {
    lanes: u32,
    ra: u32,
    nb: u32,
    rows: u32,
    storage: Storage,
    /// What the sliding-window entry points are unrolled for, if the program has them.
    window: Option<Window>,
    /// How the gathering forward and data-gradient entry points treat a lane's 4 columns.
    quads: Option<Quads>,
    /// The forward's stores also leave the output's per-(channel, column tile) moments
    /// ([`ChannelMoments`]).
    moments: bool,
}

/// A gathering (windowless) forward or data-gradient pass whose written plane (oh * ow, or h * w)
/// is a multiple of 4: a lane's 4 columns, which start at a multiple of 4, are then 4 consecutive
/// outputs of one image, stored as one vec4 (on lavapipe the per-lane store loop then runs once
/// for four floats, not four times). With `loads` (a 1x1 stride-1
/// unpadded convolution, whose input positions are its output positions) they are also 4
/// consecutive inputs of each channel, loaded as one vec4 instead of four floats.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
struct Quads {
    loads: bool,
}

/// The [`Quads`] of a gathering launch of `pass` with `params`, where its plane allows; not
/// with DECISIONNCE_CONV_QUADS=off, for comparison.
fn quads(pass: Pass, params: &Params) -> Option<Quads> {
    static OFF: OnceLock<bool> = OnceLock::new();
    let off = super::switched_off(&OFF, "DECISIONNCE_CONV_QUADS");
    let plane = match pass {
        Pass::Forward => params.oh * params.ow,
        Pass::BackwardData => params.h * params.w,
        Pass::BackwardWeight => return None,
    };
    let pointwise = params.kh == 1 && params.kw == 1 && params.stride == 1 && params.pad == 0;
    (!off && plane.is_multiple_of(4)).then_some(Quads { loads: pointwise })
}

const COMP: [&str; 4] = ["x", "y", "z", "w"];

/// The three GEMMs of a convolution, as the kernels name them.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Pass {
    Forward,
    BackwardData,
    BackwardWeight,
}

impl Pass {
    fn entry(self) -> &'static str {
        match self {
            Pass::Forward => "conv2d_forward",
            Pass::BackwardData => "conv2d_backward_data",
            Pass::BackwardWeight => "conv2d_backward_weight",
        }
    }
}

/// The four channels of one reduction step of a forward (`ci`) or backward-data (`co`) pass:
/// each one's clamped index `cc`, whether it exists `cok`, its plane offset `cof` into the column
/// operand and its offset `wof` into the weights at the tap `tap`.
fn channel_quad(step: &mut String, pass: Pass, indent: &str) {
    let (var, count, plane, wstride) = match pass {
        Pass::Forward => ("ci", "p.cin", "p.h * p.w", "taps"),
        _ => ("co", "p.cout", "p.oh * p.ow", "p.cin * taps"),
    };
    for t in 0..4 {
        let _ = writeln!(
            step,
            "{indent}let cc{t} = min({var} + {t}u, {count} - 1u);\n{indent}let cok{t} = {var} + {t}u < {count};\n{indent}let cof{t} = cc{t} * {plane};\n{indent}let wof{t} = cc{t} * {wstride} + tap;"
        );
    }
}

impl SubgroupConv {
    /// Block (ra, nb) for a pass of `needed` rows. A tile is `lanes * ra` rows, except with one
    /// row register and fewer rows than lanes: then only the rows needed, rounded up to 4 (a
    /// 4-channel stem layer computes 4 rows, not 8 of which 4 would be padding; the lanes past
    /// them still load and broadcast, but no FMA or store is spent on them).
    fn new(lanes: u32, (ra, nb): (u32, u32), storage: Storage, needed: usize) -> Self {
        let full = lanes * ra;
        let rows =
            if ra == 1 { (needed.max(1) as u32).next_multiple_of(4).clamp(full.min(4), full) } else { full };
        Self { lanes, ra, nb, rows, storage, window: None, quads: None, moments: false }
    }
    /// This program with sliding-window entry points.
    fn with_window(self, w: Window) -> Self {
        Self { window: Some(w), ..self }
    }
    /// This program with its gathering forward and data-gradient passes on whole fours.
    fn with_quads(self, q: Quads) -> Self {
        Self { quads: Some(q), ..self }
    }
    /// This program with a forward whose stores also sum the output's moments.
    fn with_moments(self) -> Self {
        Self { moments: true, ..self }
    }
    /// The entry point of `pass`: the window's where this program has one.
    fn entry(&self, pass: Pass) -> &'static str {
        match pass {
            Pass::Forward if self.window.is_some() => "conv2d_forward_window",
            Pass::BackwardData if self.window.is_some() => "conv2d_backward_data_window",
            Pass::BackwardWeight if self.window.is_some() => "conv2d_backward_weight_window",
            _ => pass.entry(),
        }
    }
    fn rows(&self) -> u32 {
        self.rows
    }
    fn cols(&self) -> u32 {
        4 * self.lanes * self.nb
    }

    /// (j, u, column offset from col0) of every column a lane owns.
    fn columns(&self) -> impl Iterator<Item = (u32, u32, u32)> + '_ {
        (0..self.nb).flat_map(move |j| (0..4).map(move |u| (j, u, 4 * self.lanes * j + u)))
    }

    /// Broadcast each row-operand value from the lane that holds it and accumulate.
    fn fmas(&self, out: &mut String) {
        for (t, comp) in COMP.iter().enumerate() {
            self.broadcast_fmas(out, "        ", t, comp, "");
        }
    }

    /// The FMAs of reduction index `t` (component `comp` of the row registers `av{q}{suffix}`)
    /// into every accumulator, from the column values `b{j}_{t}{suffix}`.
    fn broadcast_fmas(&self, out: &mut String, indent: &str, t: usize, comp: &str, suffix: &str) {
        let l = self.lanes;
        self.fmas_from(out, indent, &format!("{t}{suffix}"), |r| {
            format!("av{}{suffix}.{comp}, {}u", r / l, r % l)
        });
    }

    /// The FMAs of one reduction index into every accumulator from the column values
    /// `b{j}_{name}`, each row's value broadcast from `source(row)` ("register, lane").
    fn fmas_from(&self, out: &mut String, indent: &str, name: &str, source: impl Fn(u32) -> String) {
        for r in 0..self.rows() {
            let _ = writeln!(out, "{indent}let s{r}_{name} = vec4<f32>(subgroupBroadcast({}));", source(r));
            for j in 0..self.nb {
                let _ = writeln!(out, "{indent}acc{r}_{j} = fma(s{r}_{name}, b{j}_{name}, acc{r}_{j});");
            }
        }
    }

    /// Per-lane setup, per-tap code, one reduction step and the stores of `pass`.
    fn pieces(&self, pass: Pass) -> [String; 4] {
        let (l, ra) = (self.lanes, self.ra);
        let (mut setup, mut tap, mut step) = (String::new(), String::new(), String::new());
        let (pre, arow_scale) = match pass {
            Pass::Forward => ("fwd", "p.cin * taps"),
            Pass::BackwardData => ("bd", "taps"),
            Pass::BackwardWeight => ("bw", "plane"),
        };
        for (j, u, off) in self.columns() {
            let _ = writeln!(setup, "    let c{j}_{u} = {pre}_col(col0 + {off}u);");
        }
        for q in 0..ra {
            let _ =
                writeln!(setup, "    let arow{q} = min(row0 + lane + {}u, p.m - 1u) * {arow_scale};", l * q);
        }
        if pass != Pass::BackwardWeight && self.window.is_some() && self.packed_rows().is_some() {
            let _ =
                writeln!(setup, "    let prow = min(row0 + lane % {}u, p.m - 1u) * {arow_scale};", self.rows);
        }
        match pass {
            Pass::Forward | Pass::BackwardData => {
                for (j, u, _) in self.columns() {
                    let _ = writeln!(tap, "            let t{j}_{u} = {pre}_tap(c{j}_{u}, kh, kw);");
                }
                // The reduction walks channels in fours inside each tap.
                channel_quad(&mut step, pass, "                ");
                for q in 0..ra {
                    let _ = writeln!(
                        step,
                        "                let av{q} = vec4<f32>({pre}_a(arow{q}, wof0), {pre}_a(arow{q}, wof1), {pre}_a(arow{q}, wof2), {pre}_a(arow{q}, wof3));"
                    );
                }
                let quad_loads = self.quads.is_some_and(|q| q.loads);
                for j in 0..self.nb {
                    for t in 0..4 {
                        let _ = if quad_loads {
                            writeln!(step, "                let b{j}_{t} = {pre}_b4(t{j}_0, cof{t}, cok{t});")
                        } else {
                            writeln!(
                                step,
                                "                let b{j}_{t} = vec4<f32>({pre}_b(t{j}_0, cof{t}, cok{t}), {pre}_b(t{j}_1, cof{t}, cok{t}), {pre}_b(t{j}_2, cof{t}, cok{t}), {pre}_b(t{j}_3, cof{t}, cok{t}));"
                            )
                        };
                    }
                }
            }
            Pass::BackwardWeight => {
                step.push_str("        let q0 = q;\n");
                for t in 1..4 {
                    let _ = writeln!(step, "        let q{t} = pos_next(q{}, 1u, kend, k + {t}u);", t - 1);
                }
                step.push_str("        q = pos_next(q3, 1u, kend, k + 4u);\n");
                for t in 0..4 {
                    let _ = writeln!(
                        step,
                        "        let qa{t} = select(0u, q{t}.n * p.cout * plane + q{t}.oy * p.ow + q{t}.ox, q{t}.ok);\n        let nb{t} = select(0u, q{t}.n, q{t}.ok) * p.cin * p.h * p.w;\n        let iy{t} = i32(q{t}.oy * p.stride);\n        let ix{t} = i32(q{t}.ox * p.stride);"
                    );
                }
                for q in 0..ra {
                    let _ = writeln!(
                        step,
                        "        let av{q} = vec4<f32>(bw_a(arow{q}, qa0), bw_a(arow{q}, qa1), bw_a(arow{q}, qa2), bw_a(arow{q}, qa3));"
                    );
                }
                for j in 0..self.nb {
                    for t in 0..4 {
                        let b: Vec<String> =
                            (0..4).map(|u| format!("bw_b(c{j}_{u}, q{t}, nb{t}, iy{t}, ix{t})")).collect();
                        let _ = writeln!(step, "        let b{j}_{t} = vec4<f32>({});", b.join(", "));
                    }
                }
            }
        }
        self.fmas(&mut step);
        let mut store = match pass {
            Pass::Forward | Pass::BackwardData if self.quads.is_some() => self.vec4_stores(pre),
            _ => self.scalar_stores(pass),
        };
        if pass == Pass::Forward {
            store += &self.moment_sums();
        }
        [setup, tap, step, store]
    }

    /// The per-kh row code and the reduction step of the sliding-window `pass` (forward or
    /// backward-data, the latter stride 1 only). Window element e of column group j is input
    /// column iw0 + e forward, and output column (ih, iw) + e - (KW - 1) backward-data (each
    /// column's taps run the other way there), so that tap kw of column u reads element
    /// stride * u + kw, or u + KW - 1 - kw.
    fn window_pieces(&self, pass: Pass, w: Window) -> [String; 2] {
        let w = Window { vector: w.vector_for(pass), ..w };
        let (kw_n, st) = (w.kw, w.stride);
        let span = 3 * st + kw_n;
        let (mut row, mut step) = (String::new(), String::new());
        let pre = if pass == Pass::Forward { "fwd" } else { "bd" };
        for j in 0..self.nb {
            match (w.vector, pass) {
                (Some(_), _) => {
                    let _ = writeln!(row, "        let vr{j} = {pre}_vrow(c{j}_0, kh);");
                }
                (None, Pass::Forward) => {
                    for e in 0..span {
                        let _ = writeln!(row, "        let win{j}_{e} = fwd_tap(c{j}_0, kh, {e}u);");
                    }
                }
                (None, _) => {
                    for e in 0..span {
                        let dx = e as i32 - (kw_n as i32 - 1);
                        let _ = writeln!(row, "        let win{j}_{e} = bd_win(c{j}_0, kh, {dx}i);");
                    }
                }
            }
        }
        channel_quad(&mut step, pass, "            ");
        let packed = self.packed_rows();
        match packed {
            // Every lane loads a different (row, channel) pair's KW taps.
            Some(per) => {
                let (count, wstride) = match pass {
                    Pass::Forward => ("p.cin", "taps"),
                    _ => ("p.cout", "p.cin * taps"),
                };
                for k in 0..4 / per {
                    let _ = writeln!(
                        step,
                        "            let pwof{k} = min({var} + {}u + lane / {rows}u, {count} - 1u) * {wstride} + tap;",
                        k * per,
                        var = if pass == Pass::Forward { "ci" } else { "co" },
                        rows = self.rows,
                    );
                    for kw in 0..kw_n {
                        let _ =
                            writeln!(step, "            let pw{k}_{kw} = {pre}_a(prow, pwof{k} + {kw}u);");
                    }
                }
            }
            None => {
                for kw in 0..kw_n {
                    for q in 0..self.ra {
                        let a: Vec<String> =
                            (0..4).map(|t| format!("{pre}_a(arow{q}, wof{t} + {kw}u)")).collect();
                        let _ = writeln!(step, "            let av{q}_{kw} = vec4<f32>({});", a.join(", "));
                    }
                }
            }
        }
        // One channel at a time: its window, then every tap's FMAs, so that only one channel's
        // window is live.
        for (t, comp) in COMP.iter().enumerate() {
            for j in 0..self.nb {
                match w.vector {
                    Some(v) => self.vector_elements(&mut step, pre, w, v, j, t),
                    None => {
                        for e in 0..span {
                            let _ = writeln!(
                                step,
                                "            let x{j}_{t}_{e} = {pre}_b(win{j}_{e}, cof{t}, cok{t});"
                            );
                        }
                    }
                }
            }
            for kw in 0..kw_n {
                let first = if pass == Pass::Forward { kw } else { kw_n - 1 - kw };
                for j in 0..self.nb {
                    let b: Vec<String> = (0..4).map(|u| format!("x{j}_{t}_{}", first + st * u)).collect();
                    let _ = writeln!(step, "            let b{j}_{t}_{kw} = vec4<f32>({});", b.join(", "));
                }
                match packed {
                    Some(per) => {
                        let (k, slot) = (t as u32 / per, t as u32 % per);
                        self.fmas_from(&mut step, "            ", &format!("{t}_{kw}"), |r| {
                            format!("pw{k}_{kw}, {}u", slot * self.rows + r)
                        });
                    }
                    None => self.broadcast_fmas(&mut step, "            ", t, comp, &format!("_{kw}")),
                }
            }
        }
        [row, step]
    }

    /// The stores of a forward or data-gradient window: as the gathering entry point's, or one
    /// vec4 per row and column group where the window is a vector one (its columns whole fours).
    fn window_stores(&self, pass: Pass, w: Window) -> String {
        let pre = if pass == Pass::Forward { "fwd" } else { "bd" };
        match w.vector_for(pass) {
            Some(_) => self.vec4_stores(pre),
            None => self.scalar_stores(pass),
        }
    }

    /// One store per accumulator element (`fwd_store`, `bd_store` or the weight gradient's
    /// split-partial `bw_store`).
    fn scalar_stores(&self, pass: Pass) -> String {
        let mut store = String::new();
        for r in 0..self.rows() {
            for (j, u, off) in self.columns() {
                let c = COMP[u as usize];
                let _ = match pass {
                    Pass::Forward => writeln!(store, "    fwd_store(c{j}_{u}, row0 + {r}u, acc{r}_{j}.{c});"),
                    Pass::BackwardData => {
                        writeln!(store, "    bd_store(c{j}_{u}, row0 + {r}u, acc{r}_{j}.{c});")
                    }
                    Pass::BackwardWeight => {
                        writeln!(store, "    bw_store(wg.z, row0 + {r}u, col0 + {off}u, acc{r}_{j}.{c});")
                    }
                };
            }
        }
        store
    }

    /// The forward's per-channel moments of its tile ([`output_moments::tile_sums`]), where
    /// the program has them.
    fn moment_sums(&self) -> String {
        if !self.moments {
            return String::new();
        }
        let prelude = "    let tile = wg.x + wg.z * p.gx;\n    let tiles = (p.n + COLS - 1u) / COLS;\n    let count = min(COLS, p.n - min(tile * COLS, p.n));\n";
        let ok = |j: u32, u: u32| format!("c{j}_{u}.ok");
        prelude.to_string() + &output_moments::tile_sums(self.rows(), self.lanes, self.nb, ok)
    }

    /// One vec4 store (`fwd_store4` or `bd_store4`) per row and column group.
    fn vec4_stores(&self, pre: &str) -> String {
        let mut store = String::new();
        for r in 0..self.rows() {
            for j in 0..self.nb {
                let _ = writeln!(store, "    {pre}_store4(c{j}_0, row0 + {r}u, acc{r}_{j});");
            }
        }
        store
    }

    /// Channels of a reduction step one load of the window's weights covers, where the tile has
    /// fewer rows than lanes (4 or 8 of 16, 4 of 8): lane l loads row l % rows of channel
    /// l / rows, so that a 4-channel stem layer's weights take one load per tap, not four. None
    /// for full tiles, whose lanes each load their own row.
    fn packed_rows(&self) -> Option<u32> {
        (self.ra == 1 && self.rows < self.lanes && self.lanes.is_multiple_of(self.rows))
            .then(|| (self.lanes / self.rows).min(4))
    }

    /// Window elements `x{j}_{t}_{e}` of channel `t` of column group `j` from aligned fours
    /// ([`VectorWindow`]): the lane's own, then its neighbours' through subgroup shuffles, the
    /// tile's edge lanes loading theirs where runs are not whole rows.
    fn vector_elements(&self, step: &mut String, pre: &str, w: Window, v: VectorWindow, j: u32, t: usize) {
        let (left, right) = (v.pad, w.right(v.pad) as u32);
        let st = w.stride;
        let last = self.lanes - 1;
        for k in 0..st {
            let _ = writeln!(step, "            let v{j}_{t}_{k} = {pre}_v(vr{j}, cof{t}, cok{t}, {k}u);");
        }
        if !v.whole_rows {
            for i in 0..left.max(right) {
                let _ = writeln!(
                    step,
                    "            let g{j}_{t}_{i} = {pre}_edge(vr{j}, cof{t}, cok{t}, lane == 0u, {i}u);"
                );
            }
        }
        let edge = |value: String, i: u32, lane: u32| {
            if v.whole_rows { value } else { format!("select({value}, g{j}_{t}_{i}, lane == {lane}u)") }
        };
        for e in 0..left {
            let comp = COMP[(4 - left + e) as usize];
            let shuffled =
                format!("select(0.0, subgroupShuffleUp(v{j}_{t}_{}.{comp}, 1u), vr{j}.left)", st - 1);
            let _ = writeln!(step, "            let x{j}_{t}_{e} = {};", edge(shuffled, e, 0));
        }
        for e in 0..4 * st {
            let _ = writeln!(
                step,
                "            let x{j}_{t}_{} = v{j}_{t}_{}.{};",
                left + e,
                e / 4,
                COMP[(e % 4) as usize]
            );
        }
        for i in 0..right {
            let shuffled =
                format!("select(0.0, subgroupShuffleDown(v{j}_{t}_0.{}, 1u), vr{j}.right)", COMP[i as usize]);
            let _ = writeln!(
                step,
                "            let x{j}_{t}_{} = {};",
                left + 4 * st + i,
                edge(shuffled, i, last)
            );
        }
    }

    /// Setup, reduction step and stores of the sliding-window backward-weight: column group j
    /// is one kernel row (4 taps, KW of them real) of one input channel, and window element e
    /// of a step is input column ox * stride - pad + e, so that position t of tap u reads
    /// element stride * t + u.
    fn weight_window_pieces(&self, w: Window) -> [String; 3] {
        let w = Window { vector: w.vector_for(Pass::BackwardWeight), ..w };
        let (l, st) = (self.lanes, w.stride);
        let (mut setup, mut step, mut store) = (String::new(), String::new(), String::new());
        for j in 0..self.nb {
            let _ = writeln!(setup, "    let g{j} = bww_col(col0 + {}u);", 4 * l * j);
        }
        for q in 0..self.ra {
            let _ = writeln!(setup, "    let arow{q} = min(row0 + lane + {}u, p.m - 1u) * plane;", l * q);
        }
        step.push_str(
            "        let q0 = q;\n        q = pos_next(q0, 4u, kend, k + 4u);\n        let qa = select(0u, q0.n * p.cout * plane + q0.oy * p.ow + q0.ox, q0.ok);\n        let nb = select(0u, q0.n, q0.ok) * p.cin * p.h * p.w;\n",
        );
        for q in 0..self.ra {
            let _ = match w.vector {
                // The step's 4 positions are consecutive in one row of dY: one aligned four.
                Some(_) => writeln!(step, "        let av{q} = bww_a4(arow{q}, qa);"),
                None => writeln!(
                    step,
                    "        let av{q} = vec4<f32>(bw_a(arow{q}, qa), bw_a(arow{q}, qa + 1u), bw_a(arow{q}, qa + 2u), bw_a(arow{q}, qa + 3u));"
                ),
            };
        }
        for j in 0..self.nb {
            // The vector form loads the 4 * stride elements from column ox * stride as fours
            // (elements pad .. pad + 4 * stride), the rest one by one.
            let own = w.vector.map_or(0..0, |v| v.pad..v.pad + 4 * st);
            for k in 0..own.len() as u32 / 4 {
                let _ = writeln!(step, "        let xv{j}_{k} = bww_b4(g{j}, q0, nb, {k}u);");
            }
            for e in 0..3 * st + 4 {
                let _ = if own.contains(&e) {
                    let i = e - own.start;
                    writeln!(step, "        let x{j}_{e} = xv{j}_{}.{};", i / 4, COMP[(i % 4) as usize])
                } else {
                    writeln!(step, "        let x{j}_{e} = bww_b(g{j}, q0, nb, {e}i);")
                };
            }
            for t in 0..4 {
                let b: Vec<String> = (0..4).map(|u| format!("x{j}_{}", st * t + u)).collect();
                let _ = writeln!(step, "        let b{j}_{t} = vec4<f32>({});", b.join(", "));
            }
        }
        self.fmas(&mut step);
        for r in 0..self.rows() {
            for (j, u, off) in self.columns() {
                let c = COMP[u as usize];
                let _ = writeln!(store, "    bww_store(wg.z, row0 + {r}u, col0 + {off}u, acc{r}_{j}.{c});");
            }
        }
        [setup, step, store]
    }

    /// The program's name in the pipeline cache.
    fn key(&self) -> String {
        let rows =
            if self.rows == self.lanes * self.ra { String::new() } else { format!(" rows={}", self.rows) };
        let window = match self.window {
            None => String::new(),
            Some(w) => {
                let stride = if w.stride == 1 { String::new() } else { format!("/{}", w.stride) };
                let vector = match w.vector {
                    None => String::new(),
                    Some(v) => format!(" vec=p{}{}", v.pad, if v.whole_rows { "+rows" } else { "" }),
                };
                format!(" win={}{stride}{vector}", w.kw)
            }
        };
        let quads = match self.quads {
            None => "",
            Some(Quads { loads: false }) => " q4",
            Some(Quads { loads: true }) => " q4+loads",
        };
        let moments = if self.moments { " moments" } else { "" };
        format!(
            "conv2d_subgroup[l={} ra={} nb={}{rows}{window}{quads}{moments}{}]",
            self.lanes,
            self.ra,
            self.nb,
            self.storage.key()
        )
    }

    /// shaders/conv2d_subgroup.wgsl with this variant's constants and unrolled code.
    fn source(&self) -> ShaderSource {
        let mut declare = String::new();
        for r in 0..self.rows() {
            for j in 0..self.nb {
                let _ = writeln!(declare, "    var acc{r}_{j} = vec4<f32>(0.0);");
            }
        }
        let mut t = Template::new(shader("conv2d_subgroup"), self.key())
            .set_u32("LANES", self.lanes)
            .set_u32("ROWS", self.rows())
            .set_u32("COLS", self.cols())
            .fill("DECLARE", declare);
        if !self.moments {
            t = t.fill("MOMENTS", "");
        }
        for (name, pass) in [("FWD", Pass::Forward), ("BD", Pass::BackwardData), ("BW", Pass::BackwardWeight)]
        {
            let [setup, tap, step, store] = self.pieces(pass);
            for (marker, text) in [("SETUP", setup), ("TAP", tap), ("STEP", step), ("STORE", store)] {
                t = t.fill(format!("{name}_{marker}"), text);
            }
        }
        match self.window {
            None => t = t.fill("WINDOW", ""),
            Some(w) => {
                let [row, step] = self.window_pieces(Pass::Forward, w);
                let store = self.window_stores(Pass::Forward, w) + &self.moment_sums();
                t = t.fill("FWDW_ROW", row).fill("FWDW_STEP", step).fill("FWDW_STORE", store);
                // The data gradient's window exists for stride 1 only.
                if w.stride == 1 {
                    let [row, step] = self.window_pieces(Pass::BackwardData, w);
                    let store = self.window_stores(Pass::BackwardData, w);
                    t = t.fill("BDW_ROW", row).fill("BDW_STEP", step).fill("BDW_STORE", store);
                } else {
                    t = t.fill("BDWIN", "");
                }
                let [setup, step, store] = self.weight_window_pieces(w);
                t = t.fill("BWW_SETUP", setup).fill("BWW_STEP", step).fill("BWW_STORE", store);
            }
        }
        self.storage.apply(t).build()
    }
}

/// Every generated conv2d program (for shader validation tests).
pub fn all_variants() -> Vec<ShaderSource> {
    // (lanes, block, rows): the default blocks at 8 and 16 lanes (256- and 512-bit lavapipe),
    // every small block at full height, and the one-register blocks at 4 rows.
    let mut blocks: Vec<(u32, (u32, u32), usize)> =
        vec![(8, subgroup_block(8), 32), (16, subgroup_block(16), 32), (8, (1, 2), 8), (8, (1, 2), 4)];
    // The one-row-register blocks at 16 lanes, the one-group block a few columns take, and the
    // windows' 16-row blocks.
    blocks.extend([1, 2, 4].map(|nb| (16, (1, nb), 16)));
    blocks.extend([(8, (1, 1), 8), (8, window_block(8, 16), 16), (16, window_block(16, 16), 16)]);
    for pass in [Pass::Forward, Pass::BackwardData] {
        for rows in [4, 8, 16] {
            blocks.extend(small_block(pass, rows, usize::MAX / 2, 8).map(|b| (8, b, rows)));
        }
    }
    blocks.sort();
    blocks.dedup();
    let f16 = Storage { input: Dtype::F16, out: Dtype::F16 };
    let f16_in = Storage { input: Dtype::F16, out: Dtype::F32 };
    let mut out: Vec<ShaderSource> = [f16, f16_in].into_iter().map(Storage::tiled).collect();
    for storage in [Storage::default(), f16, f16_in] {
        for &(lanes, block, rows) in &blocks {
            let v = SubgroupConv::new(lanes, block, storage, rows);
            // A 3x3 window (the model's, stride 1 and 2), and the widest; each scalar and as
            // vectors, with edge loads and without.
            out.push(v.source());
            out.extend([false, true].map(|loads| v.with_quads(Quads { loads }).source()));
            // The forwards with moments (blocks with columns: the weight gradient's alone have none).
            if v.nb > 0 {
                out.push(v.with_moments().source());
                out.push(v.with_quads(Quads { loads: true }).with_moments().source());
                out.push(v.with_window(Window { kw: 3, stride: 2, vector: None }).with_moments().source());
            }
            for (kw, stride) in [(3, 1), (3, 2), (MAX_WINDOW, 1), (MAX_WINDOW, 2)] {
                let pad = kw / 2;
                for vector in [None, Some(false), Some(true)] {
                    let vector = vector.map(|whole_rows| VectorWindow { pad, whole_rows });
                    out.push(v.with_window(Window { kw, stride, vector }).source());
                }
            }
        }
    }
    out
}

/// Tile of one workgroup of `kernel` on `gpu`: (rows, columns), and the generated variant
/// (`None`: shaders/conv2d.wgsl as it stands).
/// `rows` is the GEMM's row count (the channels the pass writes, or for backward-weight its output
/// channels), `cols` its column count (positions, or backward-weight's weight entries).
// The pass, its GEMM's size, its storage and its geometry's two program choices: one call site
// each, so a struct would only rename them.
#[allow(clippy::too_many_arguments)]
fn program(
    gpu: &Gpu,
    kernel: Conv2dKernel,
    pass: Pass,
    rows: usize,
    cols: usize,
    storage: Storage,
    window: Option<Window>,
    quads: Option<Quads>,
    moments: bool,
) -> Result<(u32, u32, Option<SubgroupConv>)> {
    match kernel {
        Conv2dKernel::Subgroup => {
            let lanes = Conv2dKernel::FAMILY.lanes(gpu).ok_or_else(|| {
                Error::invalid("conv2d", "the subgroup kernel needs an adapter with fixed-width subgroups")
            })?;
            // The windows take tiles of at most 16 rows; other passes with few rows a small
            // block (fewer row registers, which would be mostly padding); the rest 32 rows.
            let block = match (pass, window) {
                (Pass::Forward | Pass::BackwardData, Some(_)) => window_block(lanes, rows),
                _ => small_block(pass, rows, cols, lanes).unwrap_or_else(|| subgroup_block(lanes)),
            };
            let v = SubgroupConv::new(lanes, block, storage, rows);
            // A window's launch runs its window entry point, which has its own loads and stores.
            let v = match (window, quads) {
                (Some(w), _) => v.with_window(w),
                (None, Some(q)) => v.with_quads(q),
                (None, None) => v,
            };
            let v = if moments { v.with_moments() } else { v };
            Ok((v.rows(), v.cols(), Some(v)))
        }
        Conv2dKernel::Tiled if moments && pass != Pass::Forward => {
            Err(Error::invalid("conv2d", "only the forward sums the output's moments"))
        }
        Conv2dKernel::Tiled => Ok((64, 64, None)),
    }
}

/// Workgroups per grid dimension every adapter allows (tiny in unit tests, so that small
/// problems exercise the continuation of the grid on z).
const MAX_GROUPS: usize = if cfg!(test) { 3 } else { 65535 };

/// Records one launch of `pass`: a GEMM of m x n over the reduction, split `splits` ways. With
/// `moments` (a forward on the subgroup kernels), also the output's [`ChannelMoments`] tiles,
/// [m, column tiles, 4], which it returns.
#[allow(clippy::too_many_arguments)]
fn launch(
    pass: Pass,
    kernel: Conv2dKernel,
    out: &Tensor,
    mut params: Params,
    splits: usize,
    x: Option<&Tensor>,
    w: Option<&Tensor>,
    gy: Option<&Tensor>,
    bias: Option<&Tensor>,
    window: Option<Window>,
    moments: bool,
) -> Result<Option<Tensor>> {
    let gpu = out.gpu();
    // The tiled kernels share one body across passes, so each entry point declares every input;
    // slots a pass never reads (and a missing bias) are bound to one of its real inputs.
    let any = x.or(w).or(gy).ok_or_else(|| Error::invalid("conv2d", "a launch needs an input"))?;
    let storage = Storage { input: any.dtype(), out: out.dtype() };
    let quads = quads(pass, &params);
    let (rows, cols, variant) =
        program(gpu, kernel, pass, params.m as usize, params.n as usize, storage, window, quads, moments)?;
    // The tiled forward with moments is an entry point of its own.
    let tiled_entry = if moments { "conv2d_forward_moments" } else { pass.entry() };
    let k = match variant {
        Some(v) => gpu.generated_kernel(&v.key(), v.entry(pass), || v.source())?,
        None if storage == Storage::default() => gpu.kernel(shader("conv2d"), tiled_entry)?,
        None => gpu.generated_kernel(&storage.tiled_key(), tiled_entry, || storage.tiled())?,
    };
    let mut bindings = vec![out.bind(5)];
    for (slot, t) in [(1, x), (2, w), (3, gy), (4, bias)] {
        bindings.push(t.unwrap_or(any).bind(slot));
    }
    // The vector windows read x and dY a second time as fours and store the output as fours
    // (bound only where used).
    for (slot, t) in [(6, x), (7, gy)] {
        bindings.push(t.unwrap_or(any).bind(slot));
    }
    bindings.push(out.bind(8));
    params.has_bias = bias.is_some() as u32;
    let col_tiles = (params.n as usize).div_ceil(cols as usize);
    let moments = match moments {
        true => Some(Tensor::empty(gpu, &[params.m as usize, col_tiles, 4])?),
        false => None,
    };
    bindings.extend(moments.as_ref().map(|m| m.bind(9)));
    let groups = if pass == Pass::BackwardWeight {
        // wg.z is the split; the columns (weight entries) are few.
        [col_tiles as u32, params.m.div_ceil(rows), splits as u32]
    } else {
        // Column tiles beyond the x limit continue on z (large batches of large images).
        let gx = col_tiles.min(MAX_GROUPS);
        params.gx = gx as u32;
        [gx as u32, params.m.div_ceil(rows), col_tiles.div_ceil(gx) as u32]
    };
    // The profile's FLOPs: each pass does the forward's multiply-adds (a strided data gradient's
    // GEMM also runs over the taps that fall between outputs; those are not counted).
    let flops = 2 * [params.batch, params.cout, params.oh, params.ow, params.cin, params.kh, params.kw]
        .iter()
        .map(|&d| u64::from(d))
        .product::<u64>();
    let shape = || {
        let split = if splits > 1 { format!(", {splits} splits") } else { String::new() };
        format!("{}{split}", params.label())
    };
    gpu.dispatch_shaped(&k, bytemuck::bytes_of(&params), &bindings, groups, flops, &shape)?;
    Ok(moments)
}

/// The smallest map (H * W) a 1x1 convolution runs on as a batched matmul. The matmul's columns
/// are one image's positions, so a small map leaves its tiles (32-64 columns) mostly empty, where
/// the implicit GEMM's columns run across images: on lavapipe, 128 images of 64 channels, the
/// implicit GEMM is 16x / 2.7x / 1.3x faster at 2x2 / 4x4 / 6x6, even at 7x7, and the matmul 1.5x
/// faster at 8x8 (forward and data gradient alike).
const MIN_GEMM_MAP: usize = 64;

/// A 1x1 pass as one matmul per image: m x (h * w) from a reduction of k, the weights shared
/// (op(W) times the image's [k, h * w] plane).
fn pointwise_problem(g: &Conv2dGeometry, m: usize, k: usize, opts: MatmulOptions) -> Problem {
    let hw = g.h * g.w;
    Problem { m, n: hw, k, batch: g.batch, batch_a: 0, batch_b: k * hw, opts }
}

/// Whether this convolution runs as one matmul launch per image batch: 1x1, stride 1, no
/// padding, a map that fills the matmul's tiles ([`MIN_GEMM_MAP`]), and a grid the matmul
/// launch can hold (its tiles are at least 32 columns wide; it does not continue past the
/// 65535 limit). On the `subgroup` kernels a pass that writes at most half a subgroup's width of
/// channels (`rows`: the forward's output channels, the data gradient's input ones) stays on the
/// implicit GEMM ([`narrow_pass`]).
fn pointwise_gemm(g: &Conv2dGeometry, rows: usize, kernel: Conv2dKernel, lanes: Option<u32>) -> bool {
    g.is_pointwise()
        && g.h * g.w >= MIN_GEMM_MAP
        && g.h * g.w <= 32 * MAX_GROUPS
        && g.batch <= MAX_GROUPS
        && !narrow_pass(rows, kernel, lanes)
}

/// Whether a 1x1 pass writing `rows` channels is too narrow for the matmul's smallest row block
/// on `kernel` at the adapter's `lanes`: at most half a subgroup's width of channels on the
/// `subgroup` kernels, where
/// the matmul's block of one row register per lane is then at least half padding, while the
/// implicit GEMM's columns run across images. On lavapipe (16 lanes), 128 images of 16x16,
/// alternated on a noisy host: the forward of 8 output channels 0.73 / 1.38 against 1.34 / 1.82
/// ms from 8 channels and 1.26 against 1.69 ms from 32; the data gradient into 8 channels 0.76
/// / 0.95 against 1.26 / 1.96 ms from 8 and 2.17 / 2.77 against 3.00 / 3.32 ms from 32. At 16
/// channels and more either side the matmul stays as fast or faster (a forward into 64 at 8x8:
/// 0.70 against 1.31-1.78 ms).
fn narrow_pass(rows: usize, kernel: Conv2dKernel, lanes: Option<u32>) -> bool {
    match (kernel, lanes) {
        (Conv2dKernel::Subgroup, Some(lanes)) => 2 * rows <= lanes as usize,
        _ => false,
    }
}

/// Y = conv2d(X, W) + b: [N, Cout, OH, OW].
pub(crate) fn forward_raw(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    g: &Conv2dGeometry,
    kernel: Conv2dKernel,
) -> Result<Tensor> {
    forward_epilogue_raw(x, w, bias, None, false, g, kernel)
}

/// Y = conv2d(X, W) and, where the launch can sum them in its stores, Y's [`ChannelMoments`]:
/// with a non-empty reduction, the subgroup kernels (their implicit GEMM, and the matmul a wide
/// 1x1 convolution takes) and the tiled ones (their implicit GEMM, which then takes the wide 1x1
/// convolutions too: the tiled matmul has no moments).
pub(crate) fn forward_moments_raw(
    x: &Tensor,
    w: &Tensor,
    g: &Conv2dGeometry,
    kernel: Conv2dKernel,
) -> Result<(Tensor, Option<ChannelMoments>)> {
    let lanes = Conv2dKernel::FAMILY.lanes(x.gpu());
    let (m, n, k) = (g.cout, g.batch * g.oh * g.ow, g.cin * g.kh * g.kw);
    let family = match kernel {
        Conv2dKernel::Subgroup => lanes.is_some(),
        Conv2dKernel::Tiled => true,
    };
    if !(family && m * n * k > 0 && moments_allowed()) {
        return Ok((forward_raw(x, w, None, g, kernel)?, None));
    }
    same_storage(x, &[Some(w)])?;
    if kernel == Conv2dKernel::Subgroup && pointwise_gemm(g, g.cout, kernel, lanes) {
        // forward_epilogue_raw's matmul, its stores summing the moments of each image's tiles.
        let pr = pointwise_problem(g, m, k, MatmulOptions::default());
        let (out, tiles) = matmul_moments_raw(w, x, pr, kernel.matmul())?;
        let out = out.reshape(&g.out_shape())?;
        let moments = tiles.map(|tiles| ChannelMoments { tiles, of: out.detach() });
        return Ok((out, moments));
    }
    let out = Tensor::empty_dtype(x.gpu(), &g.out_shape(), x.dtype())?;
    let params = Params::new(g, m, n, k, k);
    let win = window(Pass::Forward, g, kernel, lanes);
    let tiles = launch(Pass::Forward, kernel, &out, params, 1, Some(x), Some(w), None, None, win, true)?
        .ok_or_else(|| Error::invalid("conv2d", "the launch left no moments"))?;
    let moments = ChannelMoments { tiles, of: out.detach() };
    Ok((out, Some(moments)))
}

/// Whether DECISIONNCE_CONV_MOMENTS leaves the forward's moment sums on (anything but `off`,
/// `0`, `false`): off, every train-mode norm sums its input itself, for comparison.
fn moments_allowed() -> bool {
    static OFF: OnceLock<bool> = OnceLock::new();
    !super::switched_off(&OFF, "DECISIONNCE_CONV_MOMENTS")
}

/// What a convolution's stores measured of its output for a train-mode BatchNorm that follows
/// ([`Tensor::conv2d_moments`]): per output channel and column tile of the launch, (sum of y - q,
/// sum of (y - q)^2, q, count), q a pivot of the tile's own, as a [C, tiles, 4] tensor. The norm
/// combines these instead of reading its input once more for its statistics
/// ([`crate::ops::NormParams::moments`]).
#[derive(Clone, Debug)]
pub struct ChannelMoments {
    pub(crate) tiles: Tensor,
    /// The output they describe (its storage, to refuse them for any other tensor).
    of: Tensor,
}

impl ChannelMoments {
    /// The [C, tiles, 4] sums: per tile (sum of y - q, sum of (y - q)^2, q, count).
    pub fn tiles(&self) -> &Tensor {
        &self.tiles
    }

    /// Whether these are the moments of `x`.
    pub fn describe(&self, x: &Tensor) -> bool {
        self.of.same_storage(x) && self.of.shape() == x.shape()
    }
}

/// Y = relu(conv2d(X, W) + b + residual), the residual and the ReLU optional, applied in the
/// implicit GEMM's stores.
pub(crate) fn forward_epilogue_raw(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    residual: Option<&Tensor>,
    relu: bool,
    g: &Conv2dGeometry,
    kernel: Conv2dKernel,
) -> Result<Tensor> {
    let epilogue = residual.is_some() || relu;
    if let Some(r) = residual
        && r.shape() != g.out_shape()
    {
        return Err(Error::shape(
            "conv2d",
            format!("the residual must have the output's shape {:?}, got {:?}", g.out_shape(), r.shape()),
        ));
    }
    if epilogue && g.cin * g.kh * g.kw == 0 {
        return Err(Error::invalid("conv2d", "a residual or ReLU epilogue needs a non-empty reduction"));
    }
    same_storage(x, &[Some(w), bias, residual])?;
    let out = Tensor::empty_dtype(x.gpu(), &g.out_shape(), x.dtype())?;
    let (m, n, k) = (g.cout, g.batch * g.oh * g.ow, g.cin * g.kh * g.kw);
    if out.numel() == 0 {
        return Ok(out);
    }
    if k == 0 {
        return match bias {
            None => {
                out.fill_(0.0)?;
                Ok(out)
            }
            Some(b) => {
                let b4 = b.detach().reshape(&[1, g.cout, 1, 1])?;
                let strides = broadcast_strides(b4.shape(), &g.out_shape());
                strided_copy(&b4, &g.out_shape(), &strides, 1.0)
            }
        };
    }
    if pointwise_gemm(g, g.cout, kernel, Conv2dKernel::FAMILY.lanes(x.gpu())) && bias.is_none() && !epilogue {
        // A 1x1 convolution is already a GEMM per image: Y[n] = W X[n], W shared. (With a bias
        // the implicit-GEMM kernel, which adds it in its stores, saves a pass.)
        let pr = pointwise_problem(g, m, k, MatmulOptions::default());
        return matmul_raw(w, x, pr, kernel.matmul(), 1.0)?.reshape(&g.out_shape());
    }
    let mut params = Params::new(g, m, n, k, k);
    params.flags = residual.is_some() as u32 | (relu as u32) << 1;
    let win = window(Pass::Forward, g, kernel, Conv2dKernel::FAMILY.lanes(x.gpu()));
    launch(Pass::Forward, kernel, &out, params, 1, Some(x), Some(w), residual, bias, win, false)?;
    Ok(out)
}

/// dX = conv2d^T(dY, W): [N, Cin, H, W].
pub(crate) fn backward_data_raw(
    gy: &Tensor,
    w: &Tensor,
    g: &Conv2dGeometry,
    kernel: Conv2dKernel,
) -> Result<Tensor> {
    same_storage(gy, &[Some(w)])?;
    let out = Tensor::empty_dtype(gy.gpu(), &[g.batch, g.cin, g.h, g.w], gy.dtype())?;
    let (m, n, k) = (g.cin, g.batch * g.h * g.w, g.cout * g.kh * g.kw);
    if out.numel() == 0 {
        return Ok(out);
    }
    if k == 0 {
        out.fill_(0.0)?;
        return Ok(out);
    }
    if pointwise_gemm(g, g.cin, kernel, Conv2dKernel::FAMILY.lanes(gy.gpu())) {
        // dX[n] = W^T dY[n].
        let pr = pointwise_problem(g, m, k, MatmulOptions { trans_a: true, trans_b: false });
        return matmul_raw(w, gy, pr, kernel.matmul(), 1.0)?.reshape(&[g.batch, g.cin, g.h, g.w]);
    }
    let params = Params::new(g, m, n, k, k);
    let win = window(Pass::BackwardData, g, kernel, Conv2dKernel::FAMILY.lanes(gy.gpu()));
    launch(Pass::BackwardData, kernel, &out, params, 1, None, Some(w), Some(gy), None, win, false)?;
    Ok(out)
}

/// The positions one workgroup of the weight gradient reduces at most on a software adapter.
/// lavapipe (Mesa's loop limiter) ends a shader invocation's loops after about 65535 iterations
/// in all: a longer run would leave the gradient partly summed. Measured with 9.2 M positions:
/// the subgroup kernels walk four positions an iteration (RN50's 56x56 3x3 layers, one split
/// each, would reach the limit from about 84 images in one launch), the tiled kernel's tile loops about 1.1 iterations
/// a position (it summed 58k of each split's 196k).
fn software_max_chunk(kernel: Conv2dKernel) -> usize {
    match kernel {
        Conv2dKernel::Subgroup => 4 * 50_000,
        _ => 48_000,
    }
}

/// How the weight gradient's reduction over `k_total` positions is split across workgroups for
/// `tiles` output tiles: (splits, positions per split, a multiple of 16). Enough workgroups to
/// fill the device, each still reducing a long run of positions, and on a software adapter
/// (`software_max_chunk`: its [`software_max_chunk`], `None` on hardware) never more than that.
fn weight_splits(k_total: usize, tiles: usize, software_max_chunk: Option<usize>) -> (usize, usize) {
    let target: usize = if software_max_chunk.is_some() { 32 } else { 512 };
    const MIN_CHUNK: usize = 256;
    let mut splits = target.div_ceil(tiles.max(1)).min(k_total.div_ceil(MIN_CHUNK)).clamp(1, 64);
    if let Some(max_chunk) = software_max_chunk {
        splits = splits.max(k_total.div_ceil(max_chunk - 16));
    }
    let chunk = k_total.div_ceil(splits).next_multiple_of(16);
    (k_total.div_ceil(chunk), chunk)
}

/// dW = sum over (n, oh, ow) of dY x X-patch: [Cout, Cin, KH, KW]. The reduction over positions is
/// long and the output small in early layers, so it is split over workgroups when that leaves
/// the device idle, and the partial products are summed after.
pub(crate) fn backward_weight_raw(
    gy: &Tensor,
    x: &Tensor,
    g: &Conv2dGeometry,
    kernel: Conv2dKernel,
) -> Result<Tensor> {
    if pointwise_weight_gemm(g, kernel, x.dtype()) {
        // dW = sum over images of dY[n] X[n]^T: [Cout, HW] by [HW, Cin], both operands
        // contiguous along the positions the sum runs over.
        let hw = g.h * g.w;
        let pr = Problem {
            m: g.cout,
            n: g.cin,
            k: hw,
            batch: g.batch,
            batch_a: g.cout * hw,
            batch_b: g.cin * hw,
            opts: MatmulOptions { trans_a: false, trans_b: true },
        };
        return matmul_sum_batch_raw(gy, x, pr, 1.0)?.reshape(&[g.cout, g.cin, 1, 1]);
    }
    backward_weight_with(
        gy,
        x,
        g,
        kernel,
        window(Pass::BackwardWeight, g, kernel, Conv2dKernel::FAMILY.lanes(x.gpu())),
    )
}

/// Whether a 1x1 convolution's weight gradient runs as the subgroup matmul that sums the
/// batch's products in its registers ([`matmul_sum_batch_raw`]): stride 1, no padding, a map
/// of whole fours (its vec4 loads), f32, from [`MIN_WEIGHT_GEMM_MAP`] positions (the GEMM's
/// rows and columns are the channels, so small maps fill its tiles too). On lavapipe, RN50's
/// 1x1 layers run 1.4-2.2x the implicit GEMM's speed (the matmul's both-operands-contiguous
/// layout). A map past [`MAX_WEIGHT_GEMM_MAP`] positions stays on the implicit GEMM, which
/// splits within an image. Off with DECISIONNCE_CONV_WEIGHT_GEMM=off, for comparison.
fn pointwise_weight_gemm(g: &Conv2dGeometry, kernel: Conv2dKernel, dtype: Dtype) -> bool {
    static OFF: OnceLock<bool> = OnceLock::new();
    let off = super::switched_off(&OFF, "DECISIONNCE_CONV_WEIGHT_GEMM");
    !off && kernel == Conv2dKernel::Subgroup
        && dtype == Dtype::F32
        && g.is_pointwise()
        && (g.h * g.w).is_multiple_of(4)
        && (MIN_WEIGHT_GEMM_MAP..=MAX_WEIGHT_GEMM_MAP).contains(&(g.h * g.w))
}

/// The smallest map whose 1x1 weight gradient sums images in the matmul: below it each image
/// is one or two of the loop's K steps and the per-image loop costs more than it saves (on
/// lavapipe, 128 images of 2x2 maps: 1.2-1.8x slower than the implicit GEMM; at 4x4 and up
/// as fast or up to 1.4x faster).
const MIN_WEIGHT_GEMM_MAP: usize = 16;

/// The largest map whose 1x1 weight gradient sums whole images per workgroup: a product per
/// image must stay well inside one software launch's reach (lavapipe's loop limit, 240k
/// reduced elements for the subgroup matmul), and RN50 at 2048 px (a 512x512 first stage) is
/// past it.
const MAX_WEIGHT_GEMM_MAP: usize = 64 * 1024;

/// [`backward_weight_raw`] with the sliding window `win` or without.
fn backward_weight_with(
    gy: &Tensor,
    x: &Tensor,
    g: &Conv2dGeometry,
    kernel: Conv2dKernel,
    win: Option<Window>,
) -> Result<Tensor> {
    let gpu = x.gpu();
    same_storage(x, &[Some(gy)])?;
    let shape = [g.cout, g.cin, g.kh, g.kw];
    let (m, n, k_total) = (g.cout, g.cin * g.kh * g.kw, g.batch * g.oh * g.ow);
    if m * n == 0 {
        return Tensor::empty_dtype(gpu, &shape, x.dtype());
    }
    if k_total == 0 {
        return cast_raw(&Tensor::zeros(gpu, &shape)?, x.dtype());
    }
    // The window's columns are each kernel row's taps padded to 4.
    let n_cols = if win.is_some() { g.cin * g.kh * 4 } else { n };
    let (rows, cols, _) =
        program(gpu, kernel, Pass::BackwardWeight, m, n_cols, Storage::default(), win, None, false)?;
    let tiles = m.div_ceil(rows as usize) * n_cols.div_ceil(cols as usize);
    let (splits, chunk) =
        weight_splits(k_total, tiles, gpu.is_software().then(|| software_max_chunk(kernel)));
    let partial = Tensor::empty(gpu, &[splits * m * n])?;
    let params = Params::new(g, m, n_cols, chunk, k_total);
    launch(
        Pass::BackwardWeight,
        kernel,
        &partial,
        params,
        splits,
        Some(x),
        None,
        Some(gy),
        None,
        win,
        false,
    )?;
    let full = if splits > 1 { sum_axis_raw(&partial, 1, splits, m * n, 1.0)? } else { partial };
    cast_raw(&full, x.dtype())?.reshape(&shape)
}

/// An error unless every tensor of a launch is stored as `first` is (no kernel mixes dtypes),
/// and for f16 unless the device runs f16 shaders.
fn same_storage(first: &Tensor, others: &[Option<&Tensor>]) -> Result<()> {
    let dtype = first.dtype();
    if let Some(t) = others.iter().flatten().find(|t| t.dtype() != dtype) {
        return Err(Error::invalid(
            "conv2d",
            format!("operands of one dtype, got {dtype} and {}", t.dtype()),
        ));
    }
    if dtype == Dtype::F16 {
        first.gpu().require_f16("conv2d")?;
    }
    Ok(())
}

/// dBias = sum of dY over (n, oh, ow): [Cout]. Both sums in f32 (f16 rounds once, at the end).
fn bias_grad(gy: &Tensor, g: &Conv2dGeometry) -> Result<Tensor> {
    let per_image = sum_axis_raw(&cast_raw(gy, Dtype::F32)?, g.batch * g.cout, g.oh * g.ow, 1, 1.0)?;
    let sum = sum_axis_raw(&per_image, 1, g.batch, g.cout, 1.0)?;
    cast_raw(&sum, gy.dtype())?.reshape(&[g.cout])
}

impl Tensor {
    /// 2-D convolution of this [N, Cin, H, W] input with `weight` [Cout, Cin, KH, KW] and an
    /// optional `bias` `[Cout]`, as PyTorch's `conv2d` (zero padding, no dilation or groups).
    pub fn conv2d(&self, weight: &Tensor, bias: Option<&Tensor>, opts: Conv2dOptions) -> Result<Tensor> {
        self.conv2d_with(weight, bias, opts, Conv2dKernel::for_gpu(self.gpu()))
    }

    /// [`Tensor::conv2d`] without a bias, and the output's per-channel moments where the
    /// convolution's stores can sum them (`None` where it cannot: an empty reduction,
    /// DECISIONNCE_CONV_MOMENTS=off):
    /// a train-mode BatchNorm given them ([`crate::ops::NormParams::moments`]) skips its own
    /// pass over the output for its statistics. The moments carry no gradient; the output's is
    /// the convolution's.
    pub fn conv2d_moments(
        &self,
        weight: &Tensor,
        opts: Conv2dOptions,
    ) -> Result<(Tensor, Option<ChannelMoments>)> {
        self.conv2d_moments_with(weight, opts, Conv2dKernel::for_gpu(self.gpu()))
    }

    /// [`Tensor::conv2d_moments`] on a chosen kernel family.
    pub fn conv2d_moments_with(
        &self,
        weight: &Tensor,
        opts: Conv2dOptions,
        kernel: Conv2dKernel,
    ) -> Result<(Tensor, Option<ChannelMoments>)> {
        let g = Conv2dGeometry::new(self.shape(), weight.shape(), None, opts)?;
        let (out, moments) = forward_moments_raw(self, weight, &g, kernel)?;
        Ok((self.record_conv2d(out, weight, None, None, false, g, kernel), moments))
    }

    /// As [`Tensor::conv2d`] on a chosen kernel family (for benchmarks and tests).
    pub fn conv2d_with(
        &self,
        weight: &Tensor,
        bias: Option<&Tensor>,
        opts: Conv2dOptions,
        kernel: Conv2dKernel,
    ) -> Result<Tensor> {
        self.conv2d_epilogue_with(weight, bias, opts, None, false, kernel)
    }

    /// relu(conv2d(x, W) + b + residual), the residual and the ReLU optional, in the convolution's
    /// own stores: one pass over the output where the composition takes three. With a BatchNorm
    /// in eval mode folded into W and b ([`crate::nn::BatchNorm2d::forward_conv`]) it is a whole
    /// ResNet conv-BN-ReLU or block end. The backward masks the output gradient by y > 0, then
    /// runs the convolution's.
    pub fn conv2d_epilogue(
        &self,
        weight: &Tensor,
        bias: Option<&Tensor>,
        opts: Conv2dOptions,
        residual: Option<&Tensor>,
        relu: bool,
    ) -> Result<Tensor> {
        self.conv2d_epilogue_with(weight, bias, opts, residual, relu, Conv2dKernel::for_gpu(self.gpu()))
    }

    /// [`Tensor::conv2d_epilogue`] on a chosen kernel family.
    pub fn conv2d_epilogue_with(
        &self,
        weight: &Tensor,
        bias: Option<&Tensor>,
        opts: Conv2dOptions,
        residual: Option<&Tensor>,
        relu: bool,
        kernel: Conv2dKernel,
    ) -> Result<Tensor> {
        let g = Conv2dGeometry::new(self.shape(), weight.shape(), bias.map(|b| b.shape()), opts)?;
        let out = forward_epilogue_raw(self, weight, bias, residual, relu, &g, kernel)?;
        Ok(self.record_conv2d(out, weight, bias, residual, relu, g, kernel))
    }

    /// Records `out`, this input's convolution with `weight` (and the bias, the residual and
    /// the ReLU it was given), on the tape: the backward masks the output gradient by y > 0
    /// after a ReLU, then runs the convolution's passes.
    #[allow(clippy::too_many_arguments)] // the op's own inputs, each optional part spelled out
    fn record_conv2d(
        &self,
        out: Tensor,
        weight: &Tensor,
        bias: Option<&Tensor>,
        residual: Option<&Tensor>,
        relu: bool,
        g: Conv2dGeometry,
        kernel: Conv2dKernel,
    ) -> Tensor {
        // Backward needs W only for dX and X only for dW: keep only what some gradient will use.
        let x = weight.requires_grad().then(|| self.clone());
        let w = self.requires_grad().then(|| weight.clone());
        // The ReLU's mask comes from the output (detached: no cycle through its own node).
        let y = relu.then(|| out.detach());
        let mut inputs = vec![self, weight];
        let bias_slot = bias.map(|b| {
            inputs.push(b);
            inputs.len() - 1
        });
        let residual_slot = residual.map(|r| {
            inputs.push(r);
            inputs.len() - 1
        });
        out.record(
            "conv2d",
            &inputs,
            Box::new(move |gy, needs| {
                let masked;
                let gy = match &y {
                    Some(y) => {
                        masked = unary_backward_raw(y, gy, Unary::Relu)?;
                        &masked
                    }
                    None => gy,
                };
                let gx = match (needs[0], &w) {
                    (true, Some(w)) => Some(backward_data_raw(gy, w, &g, kernel)?),
                    _ => None,
                };
                let gw = match (needs[1], &x) {
                    (true, Some(x)) => Some(backward_weight_raw(gy, x, &g, kernel)?),
                    _ => None,
                };
                let mut grads = vec![gx, gw];
                if let Some(i) = bias_slot {
                    grads.push(if needs[i] { Some(bias_grad(gy, &g)?) } else { None });
                }
                if let Some(i) = residual_slot {
                    grads.push(needs[i].then(|| gy.clone()));
                }
                Ok(grads)
            }),
        )
    }
}

/// Plain-CPU references, accumulated in f64.
pub mod cpu {
    use super::Conv2dGeometry;

    /// The input index a tap reads for an output position, if inside the image.
    fn input_at(g: &Conv2dGeometry, oy: usize, ox: usize, ky: usize, kx: usize) -> Option<(usize, usize)> {
        let iy = (oy * g.stride + ky).checked_sub(g.pad)?;
        let ix = (ox * g.stride + kx).checked_sub(g.pad)?;
        (iy < g.h && ix < g.w).then_some((iy, ix))
    }

    /// Visits every (n, co, oy, ox, ci, ky, kx) term with its input position.
    fn for_each_term(g: &Conv2dGeometry, mut f: impl FnMut([usize; 7], usize, usize)) {
        for n in 0..g.batch {
            for co in 0..g.cout {
                for oy in 0..g.oh {
                    for ox in 0..g.ow {
                        for ci in 0..g.cin {
                            for ky in 0..g.kh {
                                for kx in 0..g.kw {
                                    if let Some((iy, ix)) = input_at(g, oy, ox, ky, kx) {
                                        f([n, co, oy, ox, ci, ky, kx], iy, ix);
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
    }

    pub fn forward(x: &[f32], w: &[f32], bias: Option<&[f32]>, g: &Conv2dGeometry) -> Vec<f32> {
        let mut y = vec![0.0f64; g.batch * g.cout * g.oh * g.ow];
        for_each_term(g, |[n, co, oy, ox, ci, ky, kx], iy, ix| {
            let xv = x[((n * g.cin + ci) * g.h + iy) * g.w + ix] as f64;
            let wv = w[((co * g.cin + ci) * g.kh + ky) * g.kw + kx] as f64;
            y[((n * g.cout + co) * g.oh + oy) * g.ow + ox] += xv * wv;
        });
        let plane = g.oh * g.ow;
        y.iter()
            .enumerate()
            .map(|(i, v)| (v + bias.map_or(0.0, |b| b[(i / plane) % g.cout] as f64)) as f32)
            .collect()
    }

    pub fn backward_data(gy: &[f32], w: &[f32], g: &Conv2dGeometry) -> Vec<f32> {
        let mut dx = vec![0.0f64; g.batch * g.cin * g.h * g.w];
        for_each_term(g, |[n, co, oy, ox, ci, ky, kx], iy, ix| {
            let gv = gy[((n * g.cout + co) * g.oh + oy) * g.ow + ox] as f64;
            let wv = w[((co * g.cin + ci) * g.kh + ky) * g.kw + kx] as f64;
            dx[((n * g.cin + ci) * g.h + iy) * g.w + ix] += gv * wv;
        });
        dx.into_iter().map(|v| v as f32).collect()
    }

    pub fn backward_weight(gy: &[f32], x: &[f32], g: &Conv2dGeometry) -> Vec<f32> {
        let mut dw = vec![0.0f64; g.cout * g.cin * g.kh * g.kw];
        for_each_term(g, |[n, co, oy, ox, ci, ky, kx], iy, ix| {
            let gv = gy[((n * g.cout + co) * g.oh + oy) * g.ow + ox] as f64;
            let xv = x[((n * g.cin + ci) * g.h + iy) * g.w + ix] as f64;
            dw[((co * g.cin + ci) * g.kh + ky) * g.kw + kx] += gv * xv;
        });
        dw.into_iter().map(|v| v as f32).collect()
    }

    pub fn backward_bias(gy: &[f32], g: &Conv2dGeometry) -> Vec<f32> {
        let plane = g.oh * g.ow;
        let mut db = vec![0.0f64; g.cout];
        for (i, v) in gy.iter().enumerate() {
            db[(i / plane) % g.cout] += *v as f64;
        }
        db.into_iter().map(|v| v as f32).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The subgroup family's f32 1x1 stride-1 unpadded weight gradients with maps of whole
    /// fours (from 16 positions up to the largest) run as the batch-summing matmul; the rest
    /// stay on the implicit GEMM.
    #[test]
    fn pointwise_weight_gradients_with_maps_of_fours_take_the_batch_summing_matmul() {
        if std::env::var("DECISIONNCE_CONV_WEIGHT_GEMM").is_ok() {
            return;
        }
        let geo = |h: usize, w: usize, k: usize, stride: usize, pad: usize| {
            Conv2dGeometry::new(&[3, 5, h, w], &[7, 5, k, k], None, Conv2dOptions::new(stride, pad)).unwrap()
        };
        let (sub, f32) = (Conv2dKernel::Subgroup, Dtype::F32);
        assert!(pointwise_weight_gemm(&geo(56, 56, 1, 1, 0), sub, f32));
        assert!(pointwise_weight_gemm(&geo(4, 4, 1, 1, 0), sub, f32));
        assert!(pointwise_weight_gemm(&geo(2, 8, 1, 1, 0), sub, f32));
        assert!(!pointwise_weight_gemm(&geo(2, 2, 1, 1, 0), sub, f32), "4 positions: below the smallest map");
        assert!(pointwise_weight_gemm(&geo(256, 256, 1, 1, 0), sub, f32));
        assert!(!pointwise_weight_gemm(&geo(7, 7, 1, 1, 0), sub, f32), "49 positions: no vec4 loads");
        assert!(!pointwise_weight_gemm(&geo(512, 512, 1, 1, 0), sub, f32), "past one launch's reach");
        assert!(!pointwise_weight_gemm(&geo(8, 8, 1, 2, 0), sub, f32), "strided");
        assert!(!pointwise_weight_gemm(&geo(8, 8, 3, 1, 1), sub, f32), "3x3");
        assert!(!pointwise_weight_gemm(&geo(8, 8, 1, 1, 0), Conv2dKernel::Tiled, f32));
        assert!(!pointwise_weight_gemm(&geo(8, 8, 1, 1, 0), sub, Dtype::F16));
    }

    /// 1x1 stride-1 passes on maps from 64 positions run as the matmul, except on the
    /// `subgroup` kernels those writing at most half a subgroup's width of channels. (Unit tests
    /// cap the grid at 3 workgroups a dimension, so the map stays under 96 positions.)
    #[test]
    fn pointwise_passes_take_the_matmul_unless_they_write_few_channels() {
        let geo = |h: usize, w: usize| {
            Conv2dGeometry::new(&[3, 5, h, w], &[7, 5, 1, 1], None, Conv2dOptions::new(1, 0)).unwrap()
        };
        let (sub, tiled) = (Conv2dKernel::Subgroup, Conv2dKernel::Tiled);
        assert!(pointwise_gemm(&geo(8, 9), 32, sub, Some(16)));
        assert!(pointwise_gemm(&geo(8, 9), 9, sub, Some(16)));
        assert!(!pointwise_gemm(&geo(8, 9), 8, sub, Some(16)), "8 channels at 16 lanes");
        assert!(pointwise_gemm(&geo(8, 9), 8, sub, Some(8)), "8 channels at 8 lanes");
        assert!(!pointwise_gemm(&geo(8, 9), 4, sub, Some(8)));
        assert!(pointwise_gemm(&geo(8, 9), 1, tiled, None), "the tiled kernels keep the matmul");
        assert!(!pointwise_gemm(&geo(7, 7), 64, sub, Some(16)), "49 positions: below the smallest map");
        let strided =
            Conv2dGeometry::new(&[3, 5, 8, 9], &[7, 5, 1, 1], None, Conv2dOptions::new(2, 0)).unwrap();
        assert!(!pointwise_gemm(&strided, 64, sub, Some(16)));
    }

    /// Tiles are 32 rows, at most 16 in the forward and data-gradient windows (one row register
    /// and one column group up to one width); other small passes take small blocks by rows
    /// measured against the 32: at 8 lanes up to 16 rows, at 16 lanes (512-bit lavapipe) only up
    /// to one width, and never more column groups than the columns fill.
    #[test]
    fn small_blocks_follow_the_lanes_and_the_columns() {
        if std::env::var("DECISIONNCE_CONV_SMALL").is_ok() || std::env::var("DECISIONNCE_CONV_BLOCK").is_ok()
        {
            return;
        }
        let many = 1 << 20;
        assert_eq!(subgroup_block(8), (4, 1));
        assert_eq!(subgroup_block(16), (2, 1));
        assert_eq!(window_block(8, 64), (2, 1));
        assert_eq!(window_block(8, 12), (2, 1));
        assert_eq!(window_block(8, 8), (1, 1));
        assert_eq!(window_block(16, 64), (1, 1));
        assert_eq!(window_block(16, 4), (1, 1));
        assert_eq!(small_block(Pass::Forward, 4, many, 8), Some((1, 4)));
        assert_eq!(small_block(Pass::BackwardData, 8, many, 8), Some((1, 2)));
        assert_eq!(small_block(Pass::BackwardWeight, 16, many, 8), Some((2, 2)));
        assert_eq!(small_block(Pass::Forward, 17, many, 8), None);
        assert_eq!(small_block(Pass::Forward, 16, many, 16), Some((1, 4)));
        assert_eq!(small_block(Pass::Forward, 32, many, 16), None, "the default's 32 rows fit");
        // A stem's weight gradient: 3 channels x 3 kernel rows x 4 taps = 36 columns.
        assert_eq!(small_block(Pass::BackwardWeight, 4, 36, 8), Some((1, 2)));
        assert_eq!(small_block(Pass::BackwardWeight, 4, 36, 16), Some((1, 1)));
        assert_eq!(small_block(Pass::Forward, 4, 1, 8), Some((1, 1)));
    }

    /// Every split covers the positions, and on a software adapter none is longer than what
    /// lavapipe's loops run (RN50's 56x56 layers at 128 images, its stem at 512); on GPUs the
    /// splits stay as they were (at most 64).
    #[test]
    fn weight_gradient_splits_stay_inside_the_software_loop_limit() {
        for k_total in [1, 15, 16, 300, 100_352, 401_408, 6_422_528, 25_000_000] {
            for tiles in [1, 2, 48, 500] {
                for software in [Some(software_max_chunk(Conv2dKernel::Subgroup)), Some(48_000), None] {
                    let (splits, chunk) = weight_splits(k_total, tiles, software);
                    assert!(splits >= 1 && chunk.is_multiple_of(16), "{k_total} {tiles} {software:?}");
                    assert!(splits * chunk >= k_total && (splits - 1) * chunk < k_total, "{k_total} {tiles}");
                    if let Some(max_chunk) = software {
                        assert!(chunk <= max_chunk, "{k_total} over {tiles} tiles: {chunk} a split");
                    } else {
                        assert!(splits <= 64, "{k_total} {tiles}: {splits}");
                    }
                }
            }
        }
    }

    fn window_off() -> bool {
        crate::ops::env_says_off("DECISIONNCE_CONV_WINDOW")
    }

    #[test]
    fn window_needs_rows_of_fours_a_stride_and_a_kernel_it_unrolls() {
        if window_off() {
            return;
        }
        let geo = |h: usize, w: usize, k: (usize, usize), stride: usize, pad: usize| {
            Conv2dGeometry::new(&[2, 3, h, w], &[5, 3, k.0, k.1], None, Conv2dOptions::new(stride, pad))
                .unwrap()
        };
        let sub = Conv2dKernel::Subgroup;
        let both = |g: &Conv2dGeometry| {
            [window(Pass::Forward, g, sub, None), window(Pass::BackwardData, g, sub, None)]
        };
        let win = |kw: u32, stride: u32| Some(Window { kw, stride, vector: None });
        assert_eq!(both(&geo(8, 8, (3, 3), 1, 1)), [win(3, 1), win(3, 1)]);
        // ow = 6 with no padding, w = 8: only the data gradient's rows are whole fours.
        assert_eq!(both(&geo(8, 8, (3, 3), 1, 0)), [None, win(3, 1)]);
        assert_eq!(both(&geo(6, 6, (3, 3), 1, 0)), [win(3, 1), None]);
        assert_eq!(both(&geo(9, 9, (3, 3), 2, 1)), [None, None]);
        // A stride-2 stem: the forward only (its data gradient is no correlation).
        assert_eq!(both(&geo(15, 16, (3, 3), 2, 1)), [win(3, 2), None]);
        assert_eq!(both(&geo(16, 16, (3, 3), 3, 1)), [None, None]);
        assert_eq!(both(&geo(8, 12, (1, 7), 1, 3)), [win(7, 1), win(7, 1)]);
        assert_eq!(both(&geo(8, 8, (3, 1), 1, 1)), [None, None]);
        // Wider than the window kernels unroll.
        assert_eq!(both(&geo(8, 15, (1, 8), 1, 0)), [None, None]);
        let weight = |g: &Conv2dGeometry| window(Pass::BackwardWeight, g, sub, None);
        assert_eq!(weight(&geo(8, 8, (3, 3), 1, 1)), win(3, 1));
        assert_eq!(weight(&geo(15, 16, (3, 3), 2, 1)), win(3, 2));
        assert_eq!(weight(&geo(8, 8, (3, 3), 1, 0)), None);
        // Kernel rows wider than one vec4 of columns.
        assert_eq!(weight(&geo(8, 8, (3, 5), 1, 2)), None);
        assert_eq!(window(Pass::Forward, &geo(8, 8, (3, 3), 1, 1), Conv2dKernel::Tiled, None), None);
    }

    #[test]
    fn vector_windows_need_rows_of_aligned_fours_and_neighbours_within_one() {
        if window_off() || std::env::var("DECISIONNCE_CONV_VECTOR_WINDOW").is_ok() {
            return;
        }
        let geo = |hw: usize, k: usize, stride: usize, pad: usize| {
            Conv2dGeometry::new(&[2, 3, hw, hw], &[5, 3, k, k], None, Conv2dOptions::new(stride, pad))
                .unwrap()
        };
        let v = |pad: u32, whole_rows: bool| Some(VectorWindow { pad, whole_rows });
        let passes = |g: &Conv2dGeometry, lanes: u32| {
            [Pass::Forward, Pass::BackwardData, Pass::BackwardWeight].map(|p| vector_window(p, g, lanes))
        };
        // The tiny model's 32x32 3x3s: at 16 lanes a subgroup's 64 columns are two whole rows.
        assert_eq!(passes(&geo(32, 3, 1, 1), 16), [v(1, true), v(1, true), v(1, false)]);
        // RN50's 56x56: rows of 56 end inside a subgroup's columns, so its edge lanes load.
        assert_eq!(passes(&geo(56, 3, 1, 1), 16), [v(1, false), v(1, false), v(1, false)]);
        assert_eq!(passes(&geo(56, 3, 1, 1), 8)[0], v(1, false));
        // The stem (64 -> 32, stride 2): the forward reads 64 = 2 * 32; no strided data window.
        assert_eq!(passes(&geo(64, 3, 2, 1), 16), [v(1, true), None, v(1, false)]);
        // Rows of 14 are not fours; without padding the forward's rows shrink (w != ow).
        assert_eq!(passes(&geo(14, 3, 1, 1), 16), [None, None, None]);
        assert_eq!(passes(&geo(16, 3, 1, 0), 16)[..2], [None, None]);
        // A 7x7 stride-2 stem: three values left of a lane's eight, two right; its weight
        // gradient's window would need more than one four beside them.
        assert_eq!(passes(&geo(64, 7, 2, 3), 16), [v(3, true), None, None]);
    }

    /// The sliding-window kernels against the CPU reference and against the gathering kernels
    /// they replace, on odd channel counts, both paddings, several images, kernels 2 to 7 wide,
    /// every register block (4, 8, 13 and 40 rows), and a grid continued on z; in f32 and, where
    /// the adapter has it, f16 storage.
    #[test]
    fn window_kernels_match_reference_and_the_gathering_kernels() {
        let gpu = Gpu::from_env().expect("an adapter");
        if !Conv2dKernel::Subgroup.available(&gpu) {
            return;
        }
        // (batch, cin, cout, h, w, kh, kw, stride, pad)
        let cases = [
            (2, 3, 5, 8, 8, 3, 3, 1, 1),
            (1, 5, 13, 6, 12, 3, 3, 1, 0),
            (3, 13, 4, 5, 6, 3, 3, 1, 0),
            (2, 4, 8, 6, 8, 2, 2, 1, 1),
            (2, 3, 9, 7, 8, 3, 5, 1, 2),
            (1, 3, 4, 9, 12, 7, 7, 1, 3),
            (2, 6, 40, 6, 8, 3, 3, 1, 1),
            (2, 33, 5, 4, 4, 3, 3, 1, 1),
            (4, 3, 5, 12, 16, 3, 3, 1, 1),
            // Stride 2: stems of 3 and 5 channels (ow = 8 and 4), an odd input, a 4-wide kernel,
            // and 7x7 ones, one over a map whose ow = 5 leaves it on the gathering kernel.
            (3, 3, 4, 15, 16, 3, 3, 2, 1),
            (2, 5, 13, 9, 7, 3, 3, 2, 1),
            (2, 3, 5, 10, 16, 3, 4, 2, 1),
            (2, 3, 4, 11, 16, 7, 7, 2, 3),
            (1, 3, 4, 9, 9, 7, 7, 2, 3),
            // Rows longer than a tile's columns (its edge lanes load their neighbours), and a
            // stem whose rows are not whole runs either.
            (2, 5, 6, 3, 80, 3, 3, 1, 1),
            (1, 3, 4, 4, 80, 3, 3, 2, 1),
            (2, 9, 17, 3, 24, 5, 5, 1, 2),
        ];
        let mut dtypes = vec![Dtype::F32];
        if gpu.supports_f16() {
            dtypes.push(Dtype::F16);
        }
        let kernel = Conv2dKernel::Subgroup;
        let lanes = Conv2dKernel::FAMILY.lanes(&gpu);
        // Besides the default (checked through the op): the gathering kernel, the scalar window,
        // and a vector window loading its tile's edges where the default's runs are whole rows.
        let variants = |win: Window| {
            let mut out = vec![("gathering", None), ("scalar window", Some(Window { vector: None, ..win }))];
            if let Some(v) = win.vector.filter(|v| v.whole_rows) {
                let edges = VectorWindow { whole_rows: false, ..v };
                out.push(("edge-loading vector window", Some(Window { vector: Some(edges), ..win })));
            }
            out
        };
        let (mut windows, mut vectors) = (0, 0);
        for (i, &(n, cin, cout, h, w, kh, kw, stride, pad)) in cases.iter().enumerate() {
            let opts = Conv2dOptions::new(stride, pad);
            let g = Conv2dGeometry::new(&[n, cin, h, w], &[cout, cin, kh, kw], None, opts).unwrap();
            let data = |len: usize, seed: usize| -> Vec<f32> {
                (0..len).map(|j| (((j + seed) * 37 % 101) as f32 / 50.0) - 1.0).collect()
            };
            for &dtype in &dtypes {
                let up =
                    |d: &[f32], shape: &[usize]| Tensor::from_slice_dtype(&gpu, d, shape, dtype).unwrap();
                let x = up(&data(n * cin * h * w, i), &[n, cin, h, w]);
                let wt = up(&data(cout * cin * kh * kw, i + 7), &[cout, cin, kh, kw]);
                let b = up(&data(cout, i + 3), &[cout]);
                let gy = up(&data(n * cout * g.oh * g.ow, i + 5), &g.out_shape());
                // The reference sees the inputs as stored (rounded to f16 there).
                let [xd, wd, bd, gd] = [&x, &wt, &b, &gy].map(|t| t.to_vec().unwrap());
                let tol = if dtype == Dtype::F16 { 2e-2 } else { 1e-4 };
                let close = |what: &str, got: &Tensor, want: &[f32]| {
                    let got = got.to_vec().unwrap();
                    assert_eq!(got.len(), want.len());
                    let scale = want.iter().fold(1.0f32, |m, v| m.max(v.abs()));
                    for (j, (a, e)) in got.iter().zip(want).enumerate() {
                        assert!(
                            (a - e).abs() <= tol * scale,
                            "{what} {dtype} {:?}[{j}]: {a} vs {e}",
                            cases[i]
                        );
                    }
                };
                for shape in [g.out_shape(), [n, cin, h, w]] {
                    drop(Tensor::full(&gpu, &shape, f32::NAN).unwrap());
                }
                let want = cpu::forward(&xd, &wd, Some(&bd), &g);
                close("forward", &forward_raw(&x, &wt, Some(&b), &g, kernel).unwrap(), &want);
                if let Some(win) = window(Pass::Forward, &g, kernel, lanes) {
                    windows += 1;
                    vectors += win.vector.is_some() as usize;
                    for (what, win) in variants(win) {
                        let out = Tensor::empty_dtype(&gpu, &g.out_shape(), dtype).unwrap();
                        let k = cin * kh * kw;
                        let params = Params::new(&g, cout, n * g.oh * g.ow, k, k);
                        let (x, wt, b) = (Some(&x), Some(&wt), Some(&b));
                        launch(Pass::Forward, kernel, &out, params, 1, x, wt, None, b, win, false).unwrap();
                        close(&format!("{what} forward"), &out, &want);
                    }
                }
                let want = cpu::backward_data(&gd, &wd, &g);
                close("dX", &backward_data_raw(&gy, &wt, &g, kernel).unwrap(), &want);
                if let Some(win) = window(Pass::BackwardData, &g, kernel, lanes) {
                    windows += 1;
                    vectors += win.vector.is_some() as usize;
                    for (what, win) in variants(win) {
                        let out = Tensor::empty_dtype(&gpu, &[n, cin, h, w], dtype).unwrap();
                        let k = cout * kh * kw;
                        let params = Params::new(&g, cin, n * h * w, k, k);
                        let (wt, gy) = (Some(&wt), Some(&gy));
                        launch(Pass::BackwardData, kernel, &out, params, 1, None, wt, gy, None, win, false)
                            .unwrap();
                        close(&format!("{what} dX"), &out, &want);
                    }
                }
                let want = cpu::backward_weight(&gd, &xd, &g);
                // Sums over every position: scaled as the reference's largest entry.
                close("dW", &backward_weight_raw(&gy, &x, &g, kernel).unwrap(), &want);
                if let Some(win) = window(Pass::BackwardWeight, &g, kernel, lanes) {
                    windows += 1;
                    vectors += win.vector.is_some() as usize;
                    for (what, win) in variants(win) {
                        let got = backward_weight_with(&gy, &x, &g, kernel, win).unwrap();
                        close(&format!("{what} dW"), &got, &want);
                    }
                }
            }
        }
        assert!(window_off() || windows >= 25, "only {windows} window launches");
        assert!(window_off() || vectors >= 12, "only {vectors} vector window launches");
    }

    #[test]
    fn grid_continues_on_z_past_the_dimension_limit() {
        let gpu = Gpu::from_env().expect("an adapter");
        let (n, cin, cout, h, w) = (2, 3, 5, 13, 11);
        let opts = Conv2dOptions::new(1, 1);
        let g = Conv2dGeometry::new(&[n, cin, h, w], &[cout, cin, 3, 3], None, opts).unwrap();
        let xd: Vec<f32> = (0..n * cin * h * w).map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0).collect();
        let wd: Vec<f32> = (0..cout * cin * 9).map(|i| ((i * 53 % 97) as f32 / 48.0) - 1.0).collect();
        let gd: Vec<f32> = (0..n * cout * h * w).map(|i| ((i * 29 % 89) as f32 / 44.0) - 1.0).collect();
        let x = Tensor::from_slice(&gpu, &xd, &[n, cin, h, w]).unwrap();
        let wt = Tensor::from_slice(&gpu, &wd, &[cout, cin, 3, 3]).unwrap();
        let gy = Tensor::from_slice(&gpu, &gd, &g.out_shape()).unwrap();
        for kernel in [Conv2dKernel::Subgroup, Conv2dKernel::Tiled] {
            if !kernel.available(&gpu) {
                continue;
            }
            // 286 columns: 9 tiles of 32 or 5 of 64, so z > 1 for both families.
            let close = |what: &str, got: Vec<f32>, want: Vec<f32>| {
                for (i, (a, b)) in got.iter().zip(&want).enumerate() {
                    assert!((a - b).abs() <= 1e-4 * (1.0 + b.abs()), "{kernel:?} {what}[{i}]: {a} vs {b}");
                }
            };
            // The pool hands freed buffers back: poison them so that no stale result passes.
            for shape in [g.out_shape(), [n, cin, h, w]] {
                drop(Tensor::full(&gpu, &shape, f32::NAN).unwrap());
            }
            let y = forward_raw(&x, &wt, None, &g, kernel).unwrap().to_vec().unwrap();
            close("forward", y, cpu::forward(&xd, &wd, None, &g));
            let dx = backward_data_raw(&gy, &wt, &g, kernel).unwrap().to_vec().unwrap();
            close("dX", dx, cpu::backward_data(&gd, &wd, &g));
        }
    }
}
