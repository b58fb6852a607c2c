//! Multi-head scaled dot-product attention, fused: O = softmax(Q K^T / sqrt(d) + mask) V in one
//! kernel that never writes the L x L scores (online softmax over key blocks), saving the
//! log-sum-exp of each query row; the backward recomputes the probabilities from it in two
//! kernels (dQ; dK and dV) after a pass computing delta = rowsum(dO * O).
//!
//! Layouts: [`attention`] takes Q [batch, heads, Lq, d], K and V [batch, heads, Lk, d] and gives O
//! like Q; [`attention_token_major`] takes and gives [batch, len, heads, d], as projections leave
//! them; [`attention_packed`] reads Q, K and V in place from one [batch, len, 3, heads, d]
//! projection. The kernels address every tensor through its offset and strides, so none of these
//! is permuted first. d is at most [`MAX_HEAD_DIM`]. The mask is either
//! none (full) or causal (key j hidden from query i when j > i, which needs Lq == Lk); Lq = 1
//! against Lk keys is the attention pool's shape.
//!
//! Two kernel families, chosen per adapter like the matmul's:
//! - `subgroup` (shaders/attention_subgroup.wgsl, written out per variant by `subgroup.rs`): CPU
//!   adapters with fixed-width subgroups (lavapipe). Each streamed K/V value is loaded once per
//!   workgroup and shared by register broadcast across its 32 owned queries.
//! - `tiled` (shaders/attention.wgsl): workgroup-memory tiles of K/V, one query per thread; what
//!   GPUs want, and the fallback everywhere else.
//! - `short` (shaders/attention_short.wgsl): one subgroup per (batch, head) walking all its rows,
//!   its lanes splitting the head dimension, for unmasked heads of at most [`SHORT_ROWS`] queries
//!   on CPU adapters (the attention pools' one query), where the others' blocks of 32-64 rows
//!   mostly idle. Chosen there by shape unless DECISIONNCE_ATTENTION names a family.
//!
//! Q, K, V, O and their gradients may be stored as f16 (all one dtype); the softmax, the
//! log-sum-exp, delta and every accumulator stay f32.
//!
//! [`attention_unfused`] is the same maths as separate ops (matmul, scaled masked softmax,
//! matmul), for comparison in tests and benchmarks.

mod subgroup;

use super::softmax::SoftmaxOptions;
use super::{MatmulOptions, WG, row_threads, shader};
use crate::dtype::Dtype;
use crate::error::{Error, Result};
use crate::gpu::family::kernel_family;
use crate::gpu::{Gpu, ShaderSource, Template, grid_1d};
use crate::tensor::Tensor;
use std::sync::OnceLock;
use subgroup::{Pass, SubgroupVariant};

/// The largest head dimension the kernels take.
pub const MAX_HEAD_DIM: usize = 128;

kernel_family! {
    /// Which attention kernel family runs. The subgroup kernel takes subgroups of up to 16
    /// lanes: wider ones would unroll into very long programs.
    pub enum AttentionKernel {
        /// Register-resident query blocks sharing K/V by subgroup broadcast (CPU adapters).
        Subgroup = "subgroup",
        /// Workgroup-memory K/V tiles (GPUs and adapters without fixed-width subgroups).
        Tiled = "tiled",
        /// One subgroup per (batch, head) over all its rows (few-query heads on CPU adapters).
        Short = "short",
    }
    op: "attention", env: "DECISIONNCE_ATTENTION", gpu: Tiled, cpu: Tiled, subgroup: Subgroup on [4, 8, 16],
}

/// Owned rows per lane, in fours, of the `subgroup` kernel for `rows` rows per head: as few
/// blocks per head as the cap allows (each block streams the other side once), then the fewest
/// groups that cover the rows. More groups share each broadcast among more rows, but the
/// unrolled program grows with them and lavapipe's JIT time grows faster still (forward at
/// d = 64: about 3 s for one group, 15 s for three; the backward is worse), for about 10% on
/// full masks and nothing on causal ones; so the cap is 1. DECISIONNCE_ATTENTION_GROUPS=1..4
/// raises it.
fn subgroup_groups(rows: usize, lanes: u32, cap: u32) -> u32 {
    let cap = cap.clamp(1, MAX_GROUPS) as usize;
    let per_group = 4 * lanes as usize;
    let blocks = rows.max(1).div_ceil(per_group * cap);
    rows.max(1).div_ceil(per_group * blocks).clamp(1, cap) as u32
}

/// The most groups the `subgroup` kernel takes.
pub const MAX_GROUPS: u32 = 4;

/// The default group cap: 1, or DECISIONNCE_ATTENTION_GROUPS.
fn default_group_cap() -> u32 {
    static CAP: OnceLock<u32> = OnceLock::new();
    *CAP.get_or_init(|| {
        std::env::var("DECISIONNCE_ATTENTION_GROUPS")
            .ok()
            .and_then(|v| v.trim().parse().ok())
            .filter(|g| (1..=MAX_GROUPS).contains(g))
            .unwrap_or(1)
    })
}

/// How an attention call runs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct AttentionOptions {
    /// Hide key j from query i when j > i (needs as many queries as keys).
    pub causal: bool,
    /// The kernel family; `None` picks the adapter's ([`AttentionKernel::for_gpu`]).
    pub kernel: Option<AttentionKernel>,
    /// The `subgroup` kernel's cap on row groups per lane (1..=[`MAX_GROUPS`]); `None` takes
    /// the default (see `subgroup_groups`). For tuning and tests.
    pub max_groups: Option<u32>,
}

/// Rows per thread-block of the `tiled` kernel (one per thread).
const TILED_ROWS: u32 = 64;

/// The most query rows per head that CPU adapters run on the `short` kernel: a subgroup
/// workgroup's 32 rows of one head are then at most a quarter used. Measured on lavapipe at the
/// tiny model's attention pool (1 query over 5 keys); the bound itself is not tuned.
///
/// Causal heads never take it: the text tower's length is its batch's longest instruction, and a
/// kernel chosen by that length would make an instruction's features depend, in their last bits,
/// on the instructions beside it (data-parallel ranks, for one, encode other groups than one
/// process does). The attention pools' length is fixed by the architecture.
pub const SHORT_ROWS: usize = 8;

/// The most loop iterations the `short` kernel runs in one invocation on a software adapter.
/// lavapipe (Mesa's loop limiter) ends an invocation's loops after about 65535 iterations in
/// all, so a longer head would come out partly unwritten: measured with 64-dimension heads, 21
/// queries over 21 keys (~60k iterations) right, 22 (~65.8k) wrong.
const SOFTWARE_LOOP_LIMIT: usize = 50_000;

/// An upper bound on the loop iterations of one invocation of the `short` kernel with `lanes`
/// lanes per head, over its passes: every (query, key) pair walks the lane's units twice, every
/// row once more.
fn short_iterations(lq: usize, lk: usize, d: usize, lanes: u32) -> usize {
    (lq + 1) * (lk + 1) * (2 * short_units(d, lanes) + 3)
}

/// Whether the `short` kernel reads rows of dimension `d` as vec4s.
fn short_vec4(d: usize) -> bool {
    d.is_multiple_of(4)
}

/// Units (a channel, or four where the rows are read as vec4s) each lane of the `short` kernel
/// holds: a row's units split over `lanes`.
fn short_units(d: usize, lanes: u32) -> usize {
    let units = if short_vec4(d) { d / 4 } else { d };
    units.div_ceil(lanes.max(1) as usize).max(1)
}

/// Lanes per head of the `short` kernel on `gpu`: the subgroup width where the subgroup family
/// runs, else 1 (one invocation walks the head).
fn short_lanes(gpu: &Gpu) -> u32 {
    AttentionKernel::FAMILY.lanes(gpu).unwrap_or(1)
}

/// Whether the `short` kernel takes heads of `lq` queries over `lk` keys of dimension `d` on
/// `gpu`: always on hardware adapters; on software ones within `SOFTWARE_LOOP_LIMIT`.
pub fn short_fits(gpu: &Gpu, lq: usize, lk: usize, d: usize) -> bool {
    !gpu.is_software() || short_iterations(lq, lk, d, short_lanes(gpu)) <= SOFTWARE_LOOP_LIMIT
}

/// shaders/attention_short.wgsl for head dimension `d` on `dtype` storage (every pass), its
/// heads split over `lanes` lanes (summed by subgroup additions where there are several), its
/// rows read as vec4s where `d` is a multiple of 4.
fn short_source(d: u32, dtype: Dtype, lanes: u32) -> ShaderSource {
    let vec4 = short_vec4(d as usize);
    let mut t = Template::new(shader("attention_short"), short_key(d, dtype, lanes))
        .storage(dtype)
        .set_u32("D", d)
        .set_u32("LANES", lanes)
        .set_u32("DR", if vec4 { d / 4 } else { d })
        .set_u32("CPL", short_units(d as usize, lanes) as u32);
    if vec4 {
        t = t
            .set("Row", "vec4<S>")
            .set("F", "vec4<f32>")
            .fill("HSUM", "fn hsum(x: F) -> f32 {\n    return (x.x + x.y) + (x.z + x.w);\n}\n");
    }
    if lanes > 1 {
        t = t.fill(
            "REDUCE",
            "fn lanes_sum(v: f32) -> f32 {\n    return subgroupAdd(v);\n}\n\n\
             fn lanes_sum2(v: vec2<f32>) -> vec2<f32> {\n    return subgroupAdd(v);\n}\n",
        );
    }
    t.build()
}

fn short_key(d: u32, dtype: Dtype, lanes: u32) -> String {
    match dtype {
        Dtype::F32 => format!("attention_short[l={lanes} d={d}]"),
        dtype => format!("attention_short[l={lanes} d={d} {dtype}]"),
    }
}

/// Rows of the workgroup-memory tiles for head dimension `d`: two [rows, d] tiles and the
/// per-row lse/delta stay within WebGPU's default 16 KiB of workgroup memory.
fn tiled_tile_rows(d: u32) -> u32 {
    ((16384 - 256) / (8 * d.max(1))).clamp(1, 32)
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    bh: u32,
    lq: u32,
    lk: u32,
    d: u32,
    ny: u32,
    causal: u32,
    qscale: f32,
    scale: f32,
    rows: u32,
    row: u32,
    heads: u32,
    order: u32,
}

/// shaders/attention.wgsl for head dimension `d` on `dtype` storage: one program holds every
/// pass and both masks.
fn tiled_source(d: u32, dtype: Dtype) -> ShaderSource {
    Template::new(shader("attention"), tiled_key(d, dtype))
        .storage(dtype)
        .set_u32("D", d)
        .set_u32("TK", tiled_tile_rows(d))
        .set_u32("BQ", TILED_ROWS)
        .build()
}

fn tiled_key(d: u32, dtype: Dtype) -> String {
    match dtype {
        Dtype::F32 => format!("attention[d={d}]"),
        Dtype::F16 => format!("attention[d={d} f16]"),
    }
}

/// Every generated attention program (for shader validation tests): each pass with both masks
/// at a spread of head dimensions and both row layouts, and with more groups at small ones.
pub fn all_variants() -> Vec<ShaderSource> {
    let mut out = Vec::new();
    for d in [1u32, 3, 8, 64, 128] {
        out.push(tiled_source(d, Dtype::F32));
        out.push(tiled_source(d, Dtype::F16));
        for lanes in [1, 4, 16] {
            out.push(short_source(d, Dtype::F32, lanes));
            out.push(short_source(d, Dtype::F16, lanes));
        }
        for pass in [Pass::Forward, Pass::BackwardQ, Pass::BackwardKv] {
            let mut shapes = vec![(1, false, Dtype::F32), (1, true, Dtype::F32)];
            if d <= 8 {
                shapes.extend([(2, true, Dtype::F32), (3, false, Dtype::F32)]);
            }
            // f16 rows, scalar (d = 3) and vec4 (d = 8, 64).
            if [3, 8, 64].contains(&d) {
                shapes.extend([(1, false, Dtype::F16), (1, true, Dtype::F16)]);
            }
            if d == 8 {
                shapes.push((2, true, Dtype::F16));
            }
            for (groups, causal, dtype) in shapes {
                out.push(SubgroupVariant { pass, lanes: 8, d, groups, causal, dtype }.source());
            }
        }
    }
    out
}

/// How Q, K, V and O (and their gradients, laid out like them) are stored; the kernels derive
/// each tensor's offset and strides from it (attention_params.wgsl's `placement`, whose layout
/// numbers are these discriminants).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Layout {
    /// Four tensors [batch, heads, len, d].
    HeadsMajor = 0,
    /// Four tensors [batch, len, heads, d].
    TokenMajor = 1,
    /// Q, K and V the thirds of one [batch, len, 3, heads, d]; O [batch, len, heads, d].
    Packed = 2,
}

impl Layout {
    /// The shape this layout gives a tensor of `len` rows per head.
    fn shape(self, batch: usize, heads: usize, len: usize, d: usize) -> [usize; 4] {
        match self {
            Layout::HeadsMajor => [batch, heads, len, d],
            Layout::TokenMajor | Layout::Packed => [batch, len, heads, d],
        }
    }
    fn name(self) -> &'static str {
        match self {
            Layout::HeadsMajor => "[batch, heads, len, head_dim]",
            Layout::TokenMajor | Layout::Packed => "[batch, len, heads, head_dim]",
        }
    }
}

/// The shape of one attention problem.
#[derive(Clone, Copy, Debug)]
struct Dims {
    batch: usize,
    heads: usize,
    lq: usize,
    lk: usize,
    d: usize,
    causal: bool,
    group_cap: u32,
    /// Storage of Q, K, V, O and their gradients.
    dtype: Dtype,
    layout: Layout,
}

impl Dims {
    fn bh(&self) -> usize {
        self.batch * self.heads
    }
    fn q_shape(&self) -> [usize; 4] {
        self.layout.shape(self.batch, self.heads, self.lq, self.d)
    }
    fn kv_shape(&self) -> [usize; 4] {
        self.layout.shape(self.batch, self.heads, self.lk, self.d)
    }
    fn params(&self) -> Params {
        let scale = 1.0 / (self.d as f32).sqrt();
        Params {
            bh: self.bh() as u32,
            lq: self.lq as u32,
            lk: self.lk as u32,
            d: self.d as u32,
            ny: 0,
            causal: self.causal as u32,
            qscale: scale * std::f32::consts::LOG2_E,
            scale,
            rows: 0,
            row: 0,
            heads: self.heads as u32,
            order: self.layout as u32,
        }
    }
}

fn check_dims(q: &Tensor, k: &Tensor, v: &Tensor, opts: AttentionOptions, layout: Layout) -> Result<Dims> {
    let dtype = q.dtype();
    if k.dtype() != dtype || v.dtype() != dtype {
        return Err(Error::invalid(
            "attention",
            format!("Q, K and V need one dtype, got {dtype}, {} and {}", k.dtype(), v.dtype()),
        ));
    }
    Ok(Dims { dtype, ..check_shapes(q.shape(), k.shape(), v.shape(), opts, layout)? })
}

fn check_shapes(
    qs: &[usize],
    ks: &[usize],
    vs: &[usize],
    opts: AttentionOptions,
    layout: Layout,
) -> Result<Dims> {
    let causal = opts.causal;
    let op = "attention";
    if qs.len() != 4 || ks.len() != 4 {
        return Err(Error::shape(
            op,
            format!("Q, K and V must be {}, got Q {qs:?} and K {ks:?}", layout.name()),
        ));
    }
    if vs != ks {
        return Err(Error::shape(op, format!("V must have K's shape {ks:?}, got {vs:?}")));
    }
    // [batch, heads, len, d] whatever the layout (the messages show the shapes as given).
    let (q4, k4) = match layout {
        Layout::HeadsMajor => ([qs[0], qs[1], qs[2], qs[3]], [ks[0], ks[1], ks[2], ks[3]]),
        Layout::TokenMajor | Layout::Packed => ([qs[0], qs[2], qs[1], qs[3]], [ks[0], ks[2], ks[1], ks[3]]),
    };
    if q4[0] != k4[0] || q4[1] != k4[1] || q4[3] != k4[3] {
        return Err(Error::shape(
            op,
            format!("Q {qs:?} and K {ks:?} must agree in batch, heads and head_dim"),
        ));
    }
    let group_cap = opts.max_groups.unwrap_or_else(default_group_cap);
    if !(1..=MAX_GROUPS).contains(&group_cap) {
        return Err(Error::invalid(
            "attention",
            format!("max_groups must be 1..={MAX_GROUPS}, got {group_cap}"),
        ));
    }
    let dims = Dims {
        batch: q4[0],
        heads: q4[1],
        lq: q4[2],
        lk: k4[2],
        d: q4[3],
        causal,
        group_cap,
        dtype: Dtype::F32,
        layout,
    };
    if dims.d == 0 || dims.d > MAX_HEAD_DIM {
        return Err(Error::invalid(op, format!("head_dim must be 1..={MAX_HEAD_DIM}, got {}", dims.d)));
    }
    if dims.lk == 0 && dims.lq > 0 {
        return Err(Error::invalid(op, format!("no keys to attend to: K has shape {ks:?}")));
    }
    if causal && dims.lq != dims.lk {
        return Err(Error::shape(
            op,
            format!("a causal mask needs as many queries as keys, got {} and {}", dims.lq, dims.lk),
        ));
    }
    Ok(dims)
}

/// Workgroups for `rows` rows per head in blocks of `own`, over every head.
fn grid(dims: &Dims, rows: usize, own: u32) -> ([u32; 3], u32) {
    let bh = dims.bh();
    let ny = bh.min(65535);
    let nz = bh.div_ceil(ny.max(1));
    ([rows.div_ceil(own as usize) as u32, ny as u32, nz as u32], ny as u32)
}

fn launch(
    gpu: &Gpu,
    kernel: AttentionKernel,
    pass: Pass,
    dims: &Dims,
    bindings: &[crate::gpu::Binding<'_>],
) -> Result<()> {
    let d = dims.d as u32;
    let dtype = dims.dtype;
    if dtype == Dtype::F16 {
        gpu.require_f16("attention")?;
    }
    if kernel == AttentionKernel::Short {
        // One workgroup per (batch, head): along x, continued on y.
        let lanes = short_lanes(gpu);
        let groups = dims.bh();
        let gx = groups.clamp(1, 65535);
        let grid = [gx as u32, groups.div_ceil(gx) as u32, 1];
        let program = gpu
            .generated_kernel(&short_key(d, dtype, lanes), pass.entry(), || short_source(d, dtype, lanes))?;
        let p = Params { ny: gx as u32, ..dims.params() };
        return gpu.dispatch(&program, bytemuck::bytes_of(&p), bindings, grid);
    }
    let lanes = match kernel {
        AttentionKernel::Subgroup => AttentionKernel::FAMILY.lanes(gpu).ok_or_else(|| {
            Error::invalid("attention", "the subgroup kernel needs an adapter with fixed-width subgroups")
        })?,
        _ => 0,
    };
    let rows = if pass == Pass::BackwardKv { dims.lk } else { dims.lq };
    let groups = if lanes > 0 { subgroup_groups(rows, lanes, dims.group_cap) } else { 0 };
    let v = SubgroupVariant { pass, lanes, d, groups, causal: dims.causal, dtype };
    let own = if lanes > 0 { v.own() } else { TILED_ROWS };
    let (grid, ny) = grid(dims, rows, own);
    let program = match kernel {
        AttentionKernel::Subgroup => gpu.generated_kernel(&v.key(), pass.entry(), || v.source())?,
        _ => gpu.generated_kernel(&tiled_key(d, dtype), pass.entry(), || tiled_source(d, dtype))?,
    };
    let p = Params { ny, ..dims.params() };
    gpu.dispatch(&program, bytemuck::bytes_of(&p), bindings, grid)
}

/// The fused forward: the output and the log-sum-exp of each query row ([batch, heads, Lq],
/// natural log, of the scaled and masked scores). Not recorded on the tape.
pub fn forward_with_lse(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    opts: AttentionOptions,
) -> Result<(Tensor, Tensor)> {
    let dims = check_dims(q, k, v, opts, Layout::HeadsMajor)?;
    forward_raw(&Qkv::Separate(q.clone(), k.clone(), v.clone()), &dims, chosen_kernel(q.gpu(), opts, &dims)?)
}

/// The family attention with `lq` queries over `lk` keys of dimension `d` per head (`causal`:
/// masked) runs on `gpu` when none is named: the adapter's ([`AttentionKernel::for_gpu`]), except
/// that unmasked heads of at most [`SHORT_ROWS`] queries take the `short` kernel where the
/// adapter's is `subgroup`, the kernel takes the shape ([`short_fits`]) and DECISIONNCE_ATTENTION
/// forces none.
pub fn default_kernel(gpu: &Gpu, lq: usize, lk: usize, d: usize, causal: bool) -> AttentionKernel {
    let adapters = AttentionKernel::for_gpu(gpu);
    let short = !causal && lq <= SHORT_ROWS && short_fits(gpu, lq, lk, d);
    if adapters == AttentionKernel::Subgroup && short && AttentionKernel::forced().is_none() {
        AttentionKernel::Short
    } else {
        adapters
    }
}

/// The family `opts` names, else [`default_kernel`]'s.
fn chosen_kernel(gpu: &Gpu, opts: AttentionOptions, dims: &Dims) -> Result<AttentionKernel> {
    let kernel = opts.kernel.unwrap_or_else(|| default_kernel(gpu, dims.lq, dims.lk, dims.d, dims.causal));
    if kernel == AttentionKernel::Short && !short_fits(gpu, dims.lq, dims.lk, dims.d) {
        return Err(Error::invalid(
            "attention",
            format!(
                "the short kernel runs at most {SOFTWARE_LOOP_LIMIT} loop iterations per head on a software \
                 adapter (lavapipe ends longer loops early), and {} queries over {} keys of dimension {} need \
                 about {}: use the subgroup or tiled kernel",
                dims.lq,
                dims.lk,
                dims.d,
                short_iterations(dims.lq, dims.lk, dims.d, short_lanes(gpu))
            ),
        ));
    }
    if !kernel.available(gpu) {
        return Err(Error::invalid(
            "attention",
            format!("the {} kernel cannot run on this adapter", kernel.name()),
        ));
    }
    Ok(kernel)
}

/// Where Q, K and V are: three tensors, or the thirds of one packed [batch, len, 3, heads, d]
/// tensor (one projection's output), bound whole at each of their slots: the kernels find each
/// third's rows from its placement (offset and strides).
#[derive(Clone)]
enum Qkv {
    Separate(Tensor, Tensor, Tensor),
    Packed(Tensor),
}

impl Qkv {
    fn bind(&self, which: usize, slot: u32) -> crate::gpu::Binding<'_> {
        match self {
            Qkv::Separate(q, k, v) => [q, k, v][which].bind(slot),
            Qkv::Packed(t) => t.bind(slot),
        }
    }
    fn gpu(&self) -> &Gpu {
        match self {
            Qkv::Separate(q, ..) | Qkv::Packed(q) => q.gpu(),
        }
    }
    fn bind_all(&self) -> [crate::gpu::Binding<'_>; 3] {
        [self.bind(0, 1), self.bind(1, 2), self.bind(2, 3)]
    }
}

fn forward_raw(src: &Qkv, dims: &Dims, kernel: AttentionKernel) -> Result<(Tensor, Tensor)> {
    let gpu = src.gpu();
    let o = Tensor::empty_dtype(gpu, &dims.q_shape(), dims.dtype)?;
    let lse = Tensor::empty(gpu, &[dims.batch, dims.heads, dims.lq])?;
    if o.numel() > 0 {
        let [q, k, v] = src.bind_all();
        launch(gpu, kernel, Pass::Forward, dims, &[q, k, v, o.bind(4), lse.bind(5)])?;
    }
    Ok((o, lse))
}

/// Gradients of Q, K and V (each only when asked) from the saved output and log-sum-exp; for
/// a packed input, one packed gradient (its thirds written by the kernels at their offsets).
#[allow(clippy::too_many_arguments)]
fn backward_raw(
    src: &Qkv,
    o: &Tensor,
    lse: &Tensor,
    g: &Tensor,
    dims: &Dims,
    kernel: AttentionKernel,
    needs: &[bool],
) -> Result<Vec<Option<Tensor>>> {
    let gpu = src.gpu();
    let rows = dims.bh() * dims.lq;
    let delta = Tensor::empty(gpu, &[rows])?;
    let (q_shape, kv_shape) = (dims.q_shape(), dims.kv_shape());
    let grads = match src {
        Qkv::Separate(..) => Qkv::Separate(
            Tensor::empty_dtype(gpu, &q_shape, dims.dtype)?,
            Tensor::empty_dtype(gpu, &kv_shape, dims.dtype)?,
            Tensor::empty_dtype(gpu, &kv_shape, dims.dtype)?,
        ),
        Qkv::Packed(t) => Qkv::Packed(Tensor::empty_dtype(gpu, t.shape(), dims.dtype)?),
    };
    let (want_q, want_kv) = match src {
        Qkv::Separate(..) => (needs[0], needs[1] || needs[2]),
        Qkv::Packed(_) => (needs[0], needs[0]),
    };
    if rows == 0 {
        // No queries: nothing reaches K or V.
        match &grads {
            Qkv::Separate(_, dk, dv) => {
                dk.fill_(0.0)?;
                dv.fill_(0.0)?;
            }
            Qkv::Packed(d) => d.fill_(0.0)?,
        }
    } else {
        let groups = grid_1d(rows, WG);
        let p = Params { rows: rows as u32, row: row_threads(groups), ..dims.params() };
        // Any variant of the file holds the pass; the f16 one of this head dimension reads f16.
        let program = match dims.dtype {
            Dtype::F32 => gpu.kernel(shader("attention"), "attention_delta")?,
            dtype => {
                let d = dims.d as u32;
                gpu.generated_kernel(&tiled_key(d, dtype), "attention_delta", || tiled_source(d, dtype))?
            }
        };
        gpu.dispatch(&program, bytemuck::bytes_of(&p), &[o.bind(4), g.bind(6), delta.bind(7)], groups)?;
        let common = || {
            let [q, k, v] = src.bind_all();
            vec![q, k, v, lse.bind(5), g.bind(6), delta.bind(7)]
        };
        if want_q {
            let mut b = common();
            b.push(grads.bind(0, 8));
            launch(gpu, kernel, Pass::BackwardQ, dims, &b)?;
        }
        if want_kv {
            let mut b = common();
            b.extend([grads.bind(1, 9), grads.bind(2, 10)]);
            launch(gpu, kernel, Pass::BackwardKv, dims, &b)?;
        }
    }
    Ok(match grads {
        Qkv::Separate(dq, dk, dv) => {
            vec![needs[0].then_some(dq), needs[1].then_some(dk), needs[2].then_some(dv)]
        }
        Qkv::Packed(d) => vec![needs[0].then_some(d)],
    })
}

/// Fused multi-head attention softmax(Q K^T / sqrt(d) + mask) V on the adapter's kernel family.
/// Q: [batch, heads, Lq, d]; K, V: [batch, heads, Lk, d]; the result has Q's shape.
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor, causal: bool) -> Result<Tensor> {
    attention_with_options(q, k, v, AttentionOptions { causal, ..Default::default() })
}

/// As [`attention`] on a chosen kernel family (for tests and benchmarks).
pub fn attention_with(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    causal: bool,
    kernel: AttentionKernel,
) -> Result<Tensor> {
    attention_with_options(q, k, v, AttentionOptions { causal, kernel: Some(kernel), max_groups: None })
}

/// As [`attention`] with every choice spelled out.
pub fn attention_with_options(q: &Tensor, k: &Tensor, v: &Tensor, opts: AttentionOptions) -> Result<Tensor> {
    separate(q, k, v, opts, Layout::HeadsMajor)
}

/// [`attention`] on token-major tensors: Q [batch, Lq, heads, d], K and V [batch, Lk, heads, d]
/// (a projection's [batch, len, heads * d] output as it is), giving O [batch, Lq, heads, d]
/// (the next projection's input as it is). The same kernels and numerics, no permutes either way.
pub fn attention_token_major(q: &Tensor, k: &Tensor, v: &Tensor, opts: AttentionOptions) -> Result<Tensor> {
    separate(q, k, v, opts, Layout::TokenMajor)
}

/// Attention of three tensors apart in `layout`, recorded on the tape.
fn separate(q: &Tensor, k: &Tensor, v: &Tensor, opts: AttentionOptions, layout: Layout) -> Result<Tensor> {
    let dims = check_dims(q, k, v, opts, layout)?;
    let kernel = chosen_kernel(q.gpu(), opts, &dims)?;
    let src = Qkv::Separate(q.clone(), k.clone(), v.clone());
    let (out, lse) = forward_raw(&src, &dims, kernel)?;
    let os = out.clone();
    Ok(out.record(
        "attention",
        &[q, k, v],
        Box::new(move |g, needs| backward_raw(&src, &os, &lse, g, &dims, kernel, needs)),
    ))
}

/// Self-attention over a packed `qkv` [batch, len, 3, heads, d]: one projection's
/// [batch, len, 3 * heads * d] output as it is, Q, K and V side by side in each token's row. As
/// [`attention_token_major`] of its three parts, read in place, with one packed gradient, so a
/// transformer layer's three projections are one GEMM each way and nothing is permuted: O is
/// [batch, len, heads, d].
pub fn attention_packed(qkv: &Tensor, causal: bool) -> Result<Tensor> {
    attention_packed_with(qkv, AttentionOptions { causal, ..Default::default() })
}

/// As [`attention_packed`] with every choice spelled out (for tests and benchmarks).
pub fn attention_packed_with(qkv: &Tensor, opts: AttentionOptions) -> Result<Tensor> {
    let op = "attention";
    let [batch, len, 3, heads, d] = *qkv.shape() else {
        return Err(Error::shape(
            op,
            format!("packed Q, K, V must be [batch, len, 3, heads, head_dim], got {:?}", qkv.shape()),
        ));
    };
    let part = [batch, len, heads, d];
    let dims = Dims { dtype: qkv.dtype(), ..check_shapes(&part, &part, &part, opts, Layout::Packed)? };
    let kernel = chosen_kernel(qkv.gpu(), opts, &dims)?;
    let src = Qkv::Packed(qkv.clone());
    let (out, lse) = forward_raw(&src, &dims, kernel)?;
    let os = out.clone();
    Ok(out.record(
        "attention",
        &[qkv],
        Box::new(move |g, needs| backward_raw(&src, &os, &lse, g, &dims, kernel, needs)),
    ))
}

/// The same maths as separate ops on the same engine: S = Q K^T (matmul), P = softmax(mask +
/// S / sqrt(d)) (one scaled masked softmax), O = P V (matmul). Writes the L x L scores;
/// differentiable through the ops' own backward rules.
pub fn attention_unfused(q: &Tensor, k: &Tensor, v: &Tensor, causal: bool) -> Result<Tensor> {
    let dims = check_dims(q, k, v, AttentionOptions { causal, ..Default::default() }, Layout::HeadsMajor)?;
    let scores = q.matmul_t(k, MatmulOptions { trans_a: false, trans_b: true })?;
    let probs = scores.softmax_with(SoftmaxOptions { scale: 1.0 / (dims.d as f32).sqrt(), causal })?;
    probs.matmul(v)
}

/// Plain-CPU reference, in f64, on the documented layout with bh = batch * heads.
pub mod cpu {
    #[allow(clippy::too_many_arguments)] // one reference function mirrors the kernel's inputs
    fn probs(
        q: &[f32],
        k: &[f32],
        h: usize,
        i: usize,
        lq: usize,
        lk: usize,
        d: usize,
        causal: bool,
    ) -> (Vec<f64>, f64) {
        let scale = 1.0 / (d as f64).sqrt();
        let end = if causal { (i + 1).min(lk) } else { lk };
        let qi = &q[(h * lq + i) * d..][..d];
        let s: Vec<f64> = (0..end)
            .map(|j| {
                let kj = &k[(h * lk + j) * d..][..d];
                scale * qi.iter().zip(kj).map(|(a, b)| *a as f64 * *b as f64).sum::<f64>()
            })
            .collect();
        let m = s.iter().copied().fold(f64::MIN, f64::max);
        let z: f64 = s.iter().map(|x| (x - m).exp()).sum();
        let mut p: Vec<f64> = s.iter().map(|x| (x - m).exp() / z).collect();
        p.resize(lk, 0.0);
        (p, m + z.ln())
    }

    /// Returns (O [bh, lq, d], lse [bh, lq]).
    #[allow(clippy::too_many_arguments)]
    pub fn attention(
        q: &[f32],
        k: &[f32],
        v: &[f32],
        bh: usize,
        lq: usize,
        lk: usize,
        d: usize,
        causal: bool,
    ) -> (Vec<f32>, Vec<f32>) {
        let mut o = vec![0.0; bh * lq * d];
        let mut lse = vec![0.0; bh * lq];
        for h in 0..bh {
            for i in 0..lq {
                let (p, l) = probs(q, k, h, i, lq, lk, d, causal);
                lse[h * lq + i] = l as f32;
                for c in 0..d {
                    let s: f64 = (0..lk).map(|j| p[j] * v[(h * lk + j) * d + c] as f64).sum();
                    o[(h * lq + i) * d + c] = s as f32;
                }
            }
        }
        (o, lse)
    }

    /// Gradients (dQ, dK, dV) of sum(O * dO).
    #[allow(clippy::too_many_arguments)]
    pub fn attention_backward(
        q: &[f32],
        k: &[f32],
        v: &[f32],
        d_o: &[f32],
        bh: usize,
        lq: usize,
        lk: usize,
        d: usize,
        causal: bool,
    ) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let scale = 1.0 / (d as f64).sqrt();
        let mut dq = vec![0.0f64; q.len()];
        let mut dk = vec![0.0f64; k.len()];
        let mut dv = vec![0.0f64; v.len()];
        for h in 0..bh {
            for i in 0..lq {
                let (p, _) = probs(q, k, h, i, lq, lk, d, causal);
                let g = &d_o[(h * lq + i) * d..][..d];
                let dp: Vec<f64> = (0..lk)
                    .map(|j| {
                        g.iter().zip(&v[(h * lk + j) * d..][..d]).map(|(a, b)| *a as f64 * *b as f64).sum()
                    })
                    .collect();
                let delta: f64 = (0..lk).map(|j| p[j] * dp[j]).sum();
                for j in 0..lk {
                    let ds = p[j] * (dp[j] - delta) * scale;
                    for c in 0..d {
                        dq[(h * lq + i) * d + c] += ds * k[(h * lk + j) * d + c] as f64;
                        dk[(h * lk + j) * d + c] += ds * q[(h * lq + i) * d + c] as f64;
                        dv[(h * lk + j) * d + c] += p[j] * g[c] as f64;
                    }
                }
            }
        }
        let f = |x: Vec<f64>| x.into_iter().map(|v| v as f32).collect();
        (f(dq), f(dk), f(dv))
    }
}
