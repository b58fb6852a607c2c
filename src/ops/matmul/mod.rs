//! Batched matrix multiply with either operand transposed, and its backward.
//!
//! Three kernel families, chosen per adapter:
//! - `subgroup` (shaders/matmul_subgroup.wgsl): CPU adapters with fixed-width subgroups
//!   (lavapipe). Lanes load different slices and share them by register shuffles.
//! - `regblock` (shaders/matmul_regblock.wgsl): register blocking with vec4 loads and no
//!   workgroup memory, for CPU adapters without subgroups.
//! - `tiled` (shaders/matmul_tiled.wgsl): workgroup-memory tiles, what GPUs want.
//!
//! Each is generated per transpose and alignment case and storage dtype (f32, or f16 with f32
//! accumulation: `Template::storage`), and cached with its pipeline.

mod subgroup;
mod sum_small;

use super::elementwise::strided_copy;
use super::reduce::sum_axis_raw;
use super::shader;
use crate::dtype::Dtype;
use crate::error::{Error, Result};
use crate::gpu::family::kernel_family;
use crate::gpu::{ShaderSource, Template};
use crate::tensor::{Tensor, numel};
use std::sync::OnceLock;
use subgroup::SubgroupVariant;

kernel_family! {
    /// Which matmul kernel family runs.
    pub enum MatmulKernel {
        /// Subgroup-shared register blocks (default on CPU adapters with fixed-width subgroups).
        Subgroup = "subgroup",
        /// Register-blocked, no workgroup memory (default on other CPU adapters).
        RegBlock = "regblock",
        /// Workgroup-memory tiles (default on GPUs).
        Tiled = "tiled",
    }
    op: "matmul", env: "DECISIONNCE_MATMUL", gpu: Tiled, cpu: RegBlock, subgroup: Subgroup on [4, 8, 16, 32],
}

/// Transposes applied to the operands: C = op(A) op(B).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct MatmulOptions {
    /// A is stored [.., K, M] and used as its transpose.
    pub trans_a: bool,
    /// B is stored [.., N, K] and used as its transpose.
    pub trans_b: bool,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    m: u32,
    n: u32,
    k: u32,
    batch_a: u32,
    batch_b: u32,
    batch_c: u32,
    alpha: f32,
    /// Bit 0: add a bias per column.
    flags: u32,
    /// Products one workgroup sums (1 but in [`matmul_sum_batch_raw`]; subgroup kernel only).
    images: u32,
    /// Products in all (the last workgroup of a sum takes what is left).
    batch: u32,
}

/// Register-block shape of the `regblock` kernel: TM rows by 4*NV columns per thread, REG_WG
/// threads per workgroup sharing the rows. Overridable for tuning with DECISIONNCE_REGBLOCK=TM,NV,WG.
fn reg_shape() -> (u32, u32, u32) {
    static SHAPE: OnceLock<Option<[u32; 3]>> = OnceLock::new();
    let [tm, nv, wg] = super::tuning_override(&SHAPE, "DECISIONNCE_REGBLOCK").unwrap_or([4, 2, 16]);
    (tm, nv, wg)
}

/// Register blocking of the `subgroup` kernel at `lanes` lanes: RA vec4s of A and NB column
/// groups per lane ([`super::subgroup_gemm_block`]). Overridable for tuning with
/// DECISIONNCE_SUBGROUP_BLOCK=RA,NB.
fn subgroup_block(lanes: u32) -> (u32, u32) {
    static BLOCK: OnceLock<Option<[u32; 2]>> = OnceLock::new();
    super::tuning_override(&BLOCK, "DECISIONNCE_SUBGROUP_BLOCK")
        .map_or_else(|| super::subgroup_gemm_block(lanes), |[ra, nb]| (ra, nb))
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
struct Variant {
    kernel: MatmulKernel,
    trans_a: bool,
    trans_b: bool,
    a_vec: bool,
    b_vec: bool,
    gelu: bool,
    /// N is a multiple of 4: the `subgroup` kernel stores C as vec4s.
    c_vec: bool,
    /// At most one subgroup's width of rows: the column groups of the one-row-register tile the
    /// `subgroup` kernel then takes (see `few_rows_groups`), 0 for the default tile.
    few_rows: u32,
    dtype: Dtype,
    /// The `subgroup` kernel's stores also sum each row's moments (a 1x1 convolution's output
    /// for the BatchNorm that follows, see `matmul_moments_raw`).
    moments: bool,
}

/// The body of a QuickGELU store (`x * sigmoid(1.702 x)`, CLIP's activation, in the form the
/// elementwise kernels use) of the pre-activation `z`, already stored to `pre[i]`, into `c[i]`:
/// `ty` is the stored type (`S`, or `vec4<S>` for the vector stores) and `zero` the f32 zero of
/// z's width. One text for the scalar and the vector stores, so their maths cannot drift apart.
pub(super) fn quick_gelu_store(pre: &str, c: &str, i: &str, ty: &str, zero: &str) -> String {
    format!(
        "    {pre}[{i}] = {ty}(z);
    let t = 1.702 * z;
    let e = exp(-abs(t));
    {c}[{i}] = {ty}(z * select(e / (1.0 + e), 1.0 / (1.0 + e), t >= {zero}));
"
    )
}

/// `t` with the QuickGELU stores when `gelu` (which also write the pre-activation to binding 5
/// for the backward), else as the file has it (plain, optional bias).
fn with_epilogue(t: Template<'_>, gelu: bool) -> Template<'_> {
    if !gelu {
        return t;
    }
    let body = quick_gelu_store("pre", "c", "idx", "S", "0.0");
    t.fill(
        "EPILOGUE",
        format!(
            "@group(0) @binding(5) var<storage, read_write> pre: array<S>;

fn write_c(idx: u32, col: u32, v: f32) {{
    let z = pre_activation(col, v);
{body}}}
"
        ),
    )
}

/// What a variant's key adds for its storage dtype (nothing for f32, so f32 keys stay as they were).
fn dtype_key(dtype: Dtype) -> &'static str {
    match dtype {
        Dtype::F32 => "",
        Dtype::F16 => " f16",
    }
}

impl Variant {
    /// The program `kernel` runs for problem `pr` (`lanes`: the subgroup width, else unused).
    fn new(kernel: MatmulKernel, pr: Problem, gelu: bool, dtype: Dtype, lanes: u32) -> Self {
        let (ta, tb) = (pr.opts.trans_a, pr.opts.trans_b);
        let vectorised = kernel != MatmulKernel::Tiled;
        Variant {
            kernel,
            trans_a: ta,
            trans_b: tb,
            a_vec: vectorised && (if ta { pr.m.is_multiple_of(4) } else { pr.k.is_multiple_of(4) }),
            b_vec: vectorised && (if tb { pr.k.is_multiple_of(4) } else { pr.n.is_multiple_of(4) }),
            gelu,
            c_vec: kernel == MatmulKernel::Subgroup && pr.n.is_multiple_of(4) && vector_stores_enabled(),
            few_rows: if kernel == MatmulKernel::Subgroup && pr.m <= lanes as usize {
                few_rows_groups(pr.n, lanes)
            } else {
                0
            },
            dtype,
            moments: false,
        }
    }

    /// The program's name in the pipeline cache.
    fn key(self, lanes: u32) -> String {
        match self.kernel {
            MatmulKernel::Subgroup => sg_variant(self, lanes).key(),
            _ => format!(
                "{}[ta={} tb={} av={} bv={} gelu={}{}]",
                self.file(),
                self.trans_a as u8,
                self.trans_b as u8,
                self.a_vec as u8,
                self.b_vec as u8,
                self.gelu as u8,
                dtype_key(self.dtype)
            ),
        }
    }
    fn file(self) -> &'static str {
        match self.kernel {
            MatmulKernel::Subgroup => "matmul_subgroup",
            MatmulKernel::RegBlock => "matmul_regblock",
            MatmulKernel::Tiled => "matmul_tiled",
        }
    }
    fn source(self, lanes: u32) -> ShaderSource {
        if self.kernel == MatmulKernel::Subgroup {
            return sg_variant(self, lanes).source();
        }
        let mut t = Template::new(shader(self.file()), self.key(lanes))
            .set("TRANS_A", self.trans_a)
            .set("TRANS_B", self.trans_b);
        if self.kernel == MatmulKernel::RegBlock {
            let (tm, nv, wg) = reg_shape();
            t = t.set_u32("TM", tm).set_u32("NV", nv).set_u32("WG", wg);
            t = t.set("A_VEC", self.a_vec).set("B_VEC", self.b_vec);
        }
        with_epilogue(t, self.gelu).storage(self.dtype).build()
    }
}

/// Every generated matmul program (for shader validation tests).
pub fn all_variants() -> Vec<ShaderSource> {
    let mut out = Vec::new();
    for kernel in [MatmulKernel::Subgroup, MatmulKernel::RegBlock, MatmulKernel::Tiled] {
        for bits in 0..64u8 {
            let v = Variant {
                kernel,
                trans_a: bits & 1 != 0,
                trans_b: bits & 2 != 0,
                a_vec: bits & 4 != 0,
                b_vec: bits & 8 != 0,
                gelu: bits & 16 != 0,
                c_vec: false,
                few_rows: 0,
                dtype: if bits & 32 != 0 { Dtype::F16 } else { Dtype::F32 },
                moments: false,
            };
            if kernel == MatmulKernel::Tiled && (v.a_vec || v.b_vec) {
                continue;
            }
            out.push(v.source(8));
            if kernel == MatmulKernel::Subgroup {
                // 512-bit lavapipe's width, with its own default block; and the vec4 stores.
                out.push(v.source(16));
                out.push(Variant { c_vec: true, ..v }.source(8));
                if !v.gelu && !v.trans_a && !v.trans_b {
                    out.push(Variant { moments: true, ..v }.source(16));
                    out.push(Variant { c_vec: true, moments: true, ..v }.source(16));
                }
            }
            if kernel == MatmulKernel::Subgroup && bits == 0 {
                for lanes in [8, 16] {
                    out.extend(sum_small::all_variants(lanes));
                }
            }
            if kernel == MatmulKernel::Subgroup && few_rows_enabled() {
                for groups in [1, 4] {
                    out.push(Variant { few_rows: groups, ..v }.source(8));
                }
            }
        }
    }
    out
}

/// Whether a `subgroup` matmul with at most one subgroup's width of rows (a small ResNet's 1x1
/// convolutions over 4-16 channels) takes a one-row-register tile, where the default's row
/// registers would be mostly padding; not with DECISIONNCE_MATMUL_SMALL=off, for comparison.
fn few_rows_enabled() -> bool {
    static OFF: OnceLock<bool> = OnceLock::new();
    !super::switched_off(&OFF, "DECISIONNCE_MATMUL_SMALL")
}

/// The column groups (4 * lanes columns each) of the one-row-register tile for `n` columns: four,
/// or as few as hold them. A tile wider than the problem loads and multiplies padding every K
/// step: on lavapipe at 16 lanes the tiny model's two 1x1 weight gradients with at most 16 rows
/// (n = 8 and 32 input channels) took 15.9 ms a step on four groups, 3.7 ms on one.
fn few_rows_groups(n: usize, lanes: u32) -> u32 {
    n.div_ceil(4 * lanes as usize).clamp(1, 4) as u32
}

fn sg_variant(v: Variant, lanes: u32) -> SubgroupVariant {
    let (ra, nb) = match v.few_rows {
        groups if groups > 0 && few_rows_enabled() => (1, groups),
        _ => subgroup_block(lanes),
    };
    SubgroupVariant {
        lanes,
        ra,
        nb,
        trans_a: v.trans_a,
        trans_b: v.trans_b,
        a_vec: v.a_vec,
        b_vec: v.b_vec,
        gelu: v.gelu,
        c_vec: v.c_vec,
        dtype: v.dtype,
        moments: v.moments,
    }
}

/// Whether the `subgroup` kernel stores C as vec4s where N allows; not with
/// DECISIONNCE_MATMUL_VECTOR_STORES=off, for comparison.
fn vector_stores_enabled() -> bool {
    static OFF: OnceLock<bool> = OnceLock::new();
    !super::switched_off(&OFF, "DECISIONNCE_MATMUL_VECTOR_STORES")
}

/// The longest reduction one launch of `kernel` runs on a software adapter. lavapipe (Mesa's
/// loop limiter) ends a shader invocation's loops after about 65535 iterations in all, and each
/// kernel walks K in a loop: measured, a 1 x K x 1 product of ones came out as 262140 (subgroup,
/// 4 k an iteration), 43691 (regblock) and 58255 (tiled) for every longer K. Longer products are
/// split (see [`long_k_on_software`]).
fn software_max_k(kernel: MatmulKernel) -> usize {
    match kernel {
        MatmulKernel::Subgroup => 240_000,
        MatmulKernel::RegBlock => 40_000,
        MatmulKernel::Tiled => 50_000,
    }
}

/// C = alpha op(A) op(B) with K past [`software_max_k`] on a software adapter: the sum of
/// products over runs of K short enough for one launch. With op(A) as [K, M] and op(B) as
/// [K, N] in memory (a layout with K inner is transposed into that first), equal runs are one
/// batched launch (batch strides of a run), the rest one more, and their sum the result. One
/// matrix, no epilogue: the long products this engine runs are weight gradients (K = rows), and
/// anything else is refused rather than cut short.
fn long_k_on_software(
    a: &Tensor,
    b: &Tensor,
    pr: Problem,
    kernel: MatmulKernel,
    alpha: f32,
    bias: Option<&Tensor>,
    gelu: bool,
) -> Result<(Tensor, Option<Tensor>)> {
    let limit = software_max_k(kernel);
    if pr.batch != 1 || bias.is_some() || gelu {
        return Err(Error::invalid(
            "matmul",
            format!(
                "a reduction of {} is longer than one launch runs on this software adapter ({limit}; lavapipe ends \
                 longer shader loops early), and only single products without a bias or activation are split",
                pr.k
            ),
        ));
    }
    let (m, n, k) = (pr.m, pr.n, pr.k);
    // K outermost: op(A) as [K, M], op(B) as [K, N].
    let a_km = if pr.opts.trans_a { a.detach() } else { strided_copy(a, &[k, m], &[1, k], 1.0)? }
        .reshape(&[k, m])?;
    let b_kn = if pr.opts.trans_b { strided_copy(b, &[k, n], &[1, k], 1.0)? } else { b.detach() }
        .reshape(&[k, n])?;
    let run = limit - limit % 4;
    let (runs, rest) = (k / run, k % run);
    let opts = MatmulOptions { trans_a: true, trans_b: false };
    let mut sum: Option<Tensor> = None;
    if runs > 0 {
        let batched = Problem { m, n, k: run, batch: runs, batch_a: run * m, batch_b: run * n, opts };
        let parts = matmul_raw(&a_km, &b_kn, batched, kernel, alpha)?;
        sum = Some(sum_axis_raw(&parts, 1, runs, m * n, 1.0)?.reshape(&[1, m, n])?);
    }
    if rest > 0 {
        let (a_rest, b_rest) = (a_km.narrow(0, runs * run, rest)?, b_kn.narrow(0, runs * run, rest)?);
        let single = Problem { m, n, k: rest, batch: 1, batch_a: 0, batch_b: 0, opts };
        let last = matmul_raw(&a_rest, &b_rest, single, kernel, alpha)?;
        sum = Some(match sum {
            Some(s) => s.add(&last)?,
            None => last,
        });
    }
    let c = sum.ok_or_else(|| Error::invalid("matmul", "an empty reduction reached the long-K path"))?;
    Ok((c.reshape(&[1, m, n])?, None))
}

/// A matrix problem: C[batch] = op(A[batch]) op(B[batch]), with batch strides (0 = broadcast).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Problem {
    pub m: usize,
    pub n: usize,
    pub k: usize,
    pub batch: usize,
    pub batch_a: usize,
    pub batch_b: usize,
    pub opts: MatmulOptions,
}

/// Records one matmul launch writing a fresh [batch * m * n] tensor.
pub(crate) fn matmul_raw(
    a: &Tensor,
    b: &Tensor,
    pr: Problem,
    kernel: MatmulKernel,
    alpha: f32,
) -> Result<Tensor> {
    Ok(matmul_epilogue_raw(a, b, pr, kernel, alpha, None, false)?.0)
}

/// What the stores of one matmul apply after `alpha`: a bias [n] per column, then QuickGELU.
/// Returns C and, with `gelu`, the pre-activation the backward needs.
pub(crate) fn matmul_epilogue_raw(
    a: &Tensor,
    b: &Tensor,
    pr: Problem,
    kernel: MatmulKernel,
    alpha: f32,
    bias: Option<&Tensor>,
    gelu: bool,
) -> Result<(Tensor, Option<Tensor>)> {
    let gpu = a.gpu();
    let dtype = a.dtype();
    if let Some(other) = [b].into_iter().chain(bias).find(|t| t.dtype() != dtype) {
        return Err(Error::invalid(
            "matmul",
            format!("operands of one dtype, got {dtype} and {}", other.dtype()),
        ));
    }
    if dtype == Dtype::F16 {
        gpu.require_f16("matmul")?;
    }
    let out = Tensor::empty_dtype(gpu, &[pr.batch, pr.m, pr.n], dtype)?;
    let pre = if gelu { Some(Tensor::empty_dtype(gpu, &[pr.batch, pr.m, pr.n], dtype)?) } else { None };
    if pr.m == 0 || pr.n == 0 || pr.batch == 0 {
        return Ok((out, pre));
    }
    if let Some(b) = bias
        && b.numel() != pr.n
    {
        return Err(Error::shape("matmul", format!("a bias of {} values for {} columns", b.numel(), pr.n)));
    }
    if pr.k == 0 {
        if bias.is_some() || gelu {
            return Err(Error::invalid(
                "matmul",
                "a bias or activation epilogue needs a non-empty reduction",
            ));
        }
        let zeros = Tensor::zeros(gpu, out.shape())?.to_dtype(dtype)?;
        return Ok((zeros, pre));
    }
    if gpu.is_software() && pr.k > software_max_k(kernel) {
        return long_k_on_software(a, b, pr, kernel, alpha, bias, gelu);
    }
    launch(a, b, &out, pre.as_ref(), pr, kernel, alpha, bias, 1, false)?;
    Ok((out, pre))
}

/// C = op(A) op(B) per batch entry and, on the `subgroup` kernel, C's per-row moments over each
/// column tile of each product, [m, tiles * batch, 4] (shaders/output_moments.wgsl): a 1x1
/// convolution's output and what a train-mode BatchNorm after it combines. `None` where the
/// kernel cannot sum them (another family, an empty product, a reduction split for a software
/// adapter's loop limit).
pub(crate) fn matmul_moments_raw(
    a: &Tensor,
    b: &Tensor,
    pr: Problem,
    kernel: MatmulKernel,
) -> Result<(Tensor, Option<Tensor>)> {
    let gpu = a.gpu();
    let sums = kernel == MatmulKernel::Subgroup
        && pr.m * pr.n * pr.k * pr.batch > 0
        && !(gpu.is_software() && pr.k > software_max_k(kernel))
        && a.dtype() == b.dtype();
    if !sums {
        return Ok((matmul_raw(a, b, pr, kernel, 1.0)?, None));
    }
    if a.dtype() == Dtype::F16 {
        gpu.require_f16("matmul")?;
    }
    let out = Tensor::empty_dtype(gpu, &[pr.batch, pr.m, pr.n], a.dtype())?;
    let moments = launch(a, b, &out, None, pr, kernel, 1.0, None, 1, true)?;
    Ok((out, moments))
}

/// C = alpha * sum over the batch of op(A[i]) op(B[i]): one [m, n] matrix, on the `subgroup`
/// kernel, whose workgroups each sum a run of the batch's products in their registers (so the
/// per-entry products are never stored). The runs are as long as lavapipe's loop limit allows
/// and short enough to give the device [`SUM_TARGET_GROUPS`] workgroups; their partial sums are
/// added after. This is a 1x1 convolution's weight gradient, dW = sum over images of
/// dY[n] X[n]^T, at the matmul's fastest layout (both operands K-contiguous).
///
/// Where C's columns would leave more of the kernel's tiles empty than its rows (a tile is 16-32
/// rows by 64 columns on lavapipe), the sum runs as C^T = sum of op(B[i])^T op(A[i])^T and the
/// small result is transposed after: an expanding 1x1 layer's gradient (32 output channels by 8
/// input ones) then fills a quarter of its tile instead of an eighth. On lavapipe, 128 products
/// of 256 positions, 32x8 / 64x16 / 64x32: 4.5 / 2.7 / 2.5 ms as they come against 3.2 / 0.9-1.3
/// / 1.3-1.4 ms transposed; RN50's full tiles (256x64, 512x128) the same either way.
///
/// A C of at most 128 cells (an 8x8 layer's) runs instead on the kernel whose lanes split the
/// reduction rather than C's columns (`sum_small`, shaders/matmul_sum_small.wgsl), where no lane
/// loads padding: on lavapipe 3-4x faster at 8 x 8.
pub(crate) fn matmul_sum_batch_raw(a: &Tensor, b: &Tensor, pr: Problem, alpha: f32) -> Result<Tensor> {
    let gpu = a.gpu();
    if a.dtype() != Dtype::F32 || b.dtype() != Dtype::F32 {
        return Err(Error::invalid("matmul", "the batch-summing matmul runs on f32 operands"));
    }
    if pr.m == 0 || pr.n == 0 || pr.batch == 0 || pr.k == 0 {
        return Tensor::zeros(gpu, &[pr.m, pr.n]);
    }
    let lanes = MatmulKernel::FAMILY.lanes(gpu).ok_or_else(|| {
        Error::invalid("matmul", "the batch-summing matmul needs an adapter with fixed-width subgroups")
    })?;
    if sum_small::takes(&pr)
        && let Some(c) = sum_small::sum(a, b, pr, alpha, lanes)?
    {
        return Ok(c);
    }
    let transposed = transposed_problem(pr);
    if tile_cells(transposed, lanes) < tile_cells(pr, lanes) {
        let ct = sum_batch_oriented(b, a, transposed, alpha, lanes)?;
        return strided_copy(&ct, &[pr.m, pr.n], &[1, pr.m], 1.0);
    }
    sum_batch_oriented(a, b, pr, alpha, lanes)
}

/// C^T = op(B)^T op(A)^T as a problem of its own: B's operand first, both transposes flipped.
fn transposed_problem(pr: Problem) -> Problem {
    Problem {
        m: pr.n,
        n: pr.m,
        batch_a: pr.batch_b,
        batch_b: pr.batch_a,
        opts: MatmulOptions { trans_a: !pr.opts.trans_b, trans_b: !pr.opts.trans_a },
        ..pr
    }
}

/// The output cells, padding included, of the subgroup kernel's tiles covering `pr`'s C.
fn tile_cells(pr: Problem, lanes: u32) -> usize {
    let sv = sg_variant(Variant::new(MatmulKernel::Subgroup, pr, false, Dtype::F32, lanes), lanes);
    pr.m.next_multiple_of(sv.rows() as usize) * pr.n.next_multiple_of(sv.cols() as usize)
}

/// [`matmul_sum_batch_raw`] as `pr` states it.
fn sum_batch_oriented(a: &Tensor, b: &Tensor, pr: Problem, alpha: f32, lanes: u32) -> Result<Tensor> {
    let gpu = a.gpu();
    let kernel = MatmulKernel::Subgroup;
    let sv = sg_variant(Variant::new(kernel, pr, false, Dtype::F32, lanes), lanes);
    let tiles = pr.n.div_ceil(sv.cols() as usize) * pr.m.div_ceil(sv.rows() as usize);
    let images = sum_run(pr.batch, pr.k, tiles, gpu.is_software().then(|| software_max_k(kernel)));
    if images == 0 {
        return Err(Error::invalid(
            "matmul",
            format!(
                "a reduction of {} is longer than one launch runs on this software adapter ({}; lavapipe ends \
                 longer shader loops early)",
                pr.k,
                software_max_k(kernel)
            ),
        ));
    }
    let runs = pr.batch.div_ceil(images);
    let partial = Tensor::empty(gpu, &[runs, pr.m, pr.n])?;
    launch(a, b, &partial, None, pr, kernel, alpha, None, images, false)?;
    sum_of_runs(partial, pr.m, pr.n)
}

/// The [m, n] sum of a batch-summing launch's [runs, m, n] partial sums, one a run of images.
fn sum_of_runs(partial: Tensor, m: usize, n: usize) -> Result<Tensor> {
    let runs = partial.shape()[0];
    let sum = if runs > 1 { sum_axis_raw(&partial, 1, runs, m * n, 1.0)? } else { partial };
    sum.reshape(&[m, n])
}

/// Workgroups a batch-summing matmul aims for on a software adapter: enough to keep both
/// lavapipe threads busy to the end (16 each), few enough that each sums several products, as
/// a workgroup's start, stores and the partials' sum after cost more than a small product. On
/// lavapipe, 128 images of the tiny model's 1x1 layers, the fastest of 21 runs at 128 / 32
/// workgroups: 32 -> 128 channels at 4x4 1.15-1.33 / 0.79-0.84 ms, 128 -> 64 at 4x4 1.48-1.66 /
/// 1.24-1.40 ms, 16 -> 64 at 8x8 1.87-1.92 / 0.97-1.34 ms (16 workgroups: no better).
const SUM_TARGET_GROUPS: usize = 32;

/// Products each workgroup of [`matmul_sum_batch_raw`] sums: runs that give `tiles` output
/// tiles about [`SUM_TARGET_GROUPS`] workgroups in all, each under `max_k` reduced elements
/// (lavapipe's loop limit) where there is one; 0 when even one product is longer.
fn sum_run(batch: usize, k: usize, tiles: usize, max_k: Option<usize>) -> usize {
    let mut images = batch.div_ceil(SUM_TARGET_GROUPS.div_ceil(tiles.max(1))).max(1);
    if let Some(max_k) = max_k {
        // The limit counts every loop iteration: a product's K / 4 steps and its own one.
        images = images.min((max_k / 4) / (k.div_ceil(4) + 1));
    }
    images
}

/// Records one launch of `kernel` writing `out` (and `pre` for QuickGELU): C[z] for each of the
/// batch's entries, or with `images` > 1 (subgroup kernel) the sum of `images` products per z.
#[allow(clippy::too_many_arguments)]
fn launch(
    a: &Tensor,
    b: &Tensor,
    out: &Tensor,
    pre: Option<&Tensor>,
    pr: Problem,
    kernel: MatmulKernel,
    alpha: f32,
    bias: Option<&Tensor>,
    images: usize,
    moments: bool,
) -> Result<Option<Tensor>> {
    let gpu = a.gpu();
    let dtype = a.dtype();
    let gelu = pre.is_some();
    let lanes = match kernel {
        MatmulKernel::Subgroup => MatmulKernel::FAMILY.lanes(gpu).ok_or_else(|| {
            Error::invalid("matmul", "the subgroup kernel needs an adapter with fixed-width subgroups")
        })?,
        _ => 0,
    };
    if images > 1 && kernel != MatmulKernel::Subgroup {
        return Err(Error::invalid("matmul", "only the subgroup kernel sums a batch's products"));
    }
    if moments && (kernel != MatmulKernel::Subgroup || images > 1) {
        return Err(Error::invalid(
            "matmul",
            "only the subgroup kernel sums C's moments, and one product a grid z",
        ));
    }
    let v = Variant { moments, ..Variant::new(kernel, pr, gelu, dtype, lanes) };
    let k = gpu.generated_kernel(&v.key(lanes), "matmul", || v.source(lanes))?;
    let runs = pr.batch.div_ceil(images.max(1));
    let params = Params {
        m: pr.m as u32,
        n: pr.n as u32,
        k: pr.k as u32,
        batch_a: pr.batch_a as u32,
        batch_b: pr.batch_b as u32,
        batch_c: (pr.m * pr.n) as u32,
        alpha,
        flags: bias.is_some() as u32,
        images: images.max(1) as u32,
        batch: pr.batch as u32,
    };
    let groups = match kernel {
        MatmulKernel::RegBlock => {
            let (tm, nv, wg) = reg_shape();
            [pr.n.div_ceil((4 * nv * wg) as usize) as u32, pr.m.div_ceil(tm as usize) as u32, pr.batch as u32]
        }
        MatmulKernel::Tiled => [pr.n.div_ceil(64) as u32, pr.m.div_ceil(64) as u32, pr.batch as u32],
        MatmulKernel::Subgroup => {
            let sv = sg_variant(v, lanes);
            [pr.n.div_ceil(sv.cols() as usize) as u32, pr.m.div_ceil(sv.rows() as usize) as u32, runs as u32]
        }
    };
    // Without a bias its slot holds an operand, which the kernel then never reads.
    let mut bindings = vec![a.bind(1), b.bind(2), out.bind(3), bias.unwrap_or(b).bind(4)];
    if let Some(pre) = pre {
        bindings.push(pre.bind(5));
    }
    // The vec4 views of C and the pre-activation the vector stores write (bound where used).
    bindings.push(out.bind(6));
    bindings.push(pre.unwrap_or(out).bind(7));
    let moments = match moments {
        true => {
            let tiles = groups[0] as usize * pr.batch;
            Some(Tensor::empty(gpu, &[pr.m, tiles, 4])?)
        }
        false => None,
    };
    bindings.extend(moments.as_ref().map(|m| m.bind(9)));
    let flops = 2 * (pr.m * pr.n * pr.k * pr.batch) as u64;
    let shape = || {
        let t = |trans: bool| if trans { 't' } else { 'n' };
        let (ta, tb) = (t(pr.opts.trans_a), t(pr.opts.trans_b));
        let mnk = format!("{}x{}x{} {ta}{tb}", pr.m, pr.n, pr.k);
        match (pr.batch, images > 1) {
            (_, true) => format!("sum of {}: {mnk}", pr.batch),
            (1, false) => mnk,
            (batch, false) => format!("{batch}x{mnk}"),
        }
    };
    gpu.dispatch_shaped(&k, bytemuck::bytes_of(&params), &bindings, groups, flops, &shape)?;
    Ok(moments)
}

/// Splits [.., r, c] into (batch dims, r, c).
fn split_matrix<'a>(what: &str, shape: &'a [usize]) -> Result<(&'a [usize], usize, usize)> {
    if shape.len() < 2 {
        return Err(Error::shape("matmul", format!("{what} must have at least 2 dimensions, got {shape:?}")));
    }
    let r = shape.len();
    Ok((&shape[..r - 2], shape[r - 2], shape[r - 1]))
}

impl Tensor {
    /// `self @ other` over the last two dimensions (leading batch dimensions equal, or absent on
    /// one side, which is then shared by every batch entry).
    pub fn matmul(&self, other: &Tensor) -> Result<Tensor> {
        self.matmul_t(other, MatmulOptions::default())
    }

    /// `op(self) @ op(other)` with the transposes in `opts`.
    pub fn matmul_t(&self, other: &Tensor, opts: MatmulOptions) -> Result<Tensor> {
        self.matmul_with(other, opts, MatmulKernel::for_gpu(self.gpu()))
    }

    /// As [`Tensor::matmul_t`] on a chosen kernel family (for benchmarks and tests).
    pub fn matmul_with(&self, other: &Tensor, opts: MatmulOptions, kernel: MatmulKernel) -> Result<Tensor> {
        let (ba, ra, ca) = split_matrix("left operand", self.shape())?;
        let (bb, rb, cb) = split_matrix("right operand", other.shape())?;
        let (m, ka) = if opts.trans_a { (ca, ra) } else { (ra, ca) };
        let (kb, n) = if opts.trans_b { (cb, rb) } else { (rb, cb) };
        if ka != kb {
            return Err(Error::shape(
                "matmul",
                format!(
                    "inner dimensions differ: {:?}{} @ {:?}{}",
                    self.shape(),
                    if opts.trans_a { "^T" } else { "" },
                    other.shape(),
                    if opts.trans_b { "^T" } else { "" }
                ),
            ));
        }
        let batch_dims: Vec<usize> = match (ba.is_empty(), bb.is_empty()) {
            (_, true) => ba.to_vec(),
            (true, false) => bb.to_vec(),
            (false, false) if ba == bb => ba.to_vec(),
            _ => {
                return Err(Error::shape(
                    "matmul",
                    format!("batch dimensions differ: {:?} @ {:?}", self.shape(), other.shape()),
                ));
            }
        };
        let batch = numel(&batch_dims);
        let mut out_shape = batch_dims.clone();
        out_shape.extend([m, n]);
        // A batch of row-major A against one shared B is a single taller GEMM.
        if !ba.is_empty() && bb.is_empty() && !opts.trans_a {
            let flat = self.reshape(&[batch * m, ka])?;
            return flat.matmul_with(other, opts, kernel)?.reshape(&out_shape);
        }
        let pr = Problem {
            m,
            n,
            k: ka,
            batch,
            batch_a: if ba.is_empty() { 0 } else { m * ka },
            batch_b: if bb.is_empty() { 0 } else { ka * n },
            opts,
        };
        let out = matmul_raw(self, other, pr, kernel, 1.0)?.reshape(&out_shape)?;
        let (a, b) = (self.clone(), other.clone());
        Ok(out.record(
            "matmul",
            &[self, other],
            Box::new(move |g, needs| {
                let MatmulOptions { trans_a: ta, trans_b: tb } = opts;
                let t = |x: bool, y: bool| MatmulOptions { trans_a: x, trans_b: y };
                // dop(A) = dC op(B)^T and dop(B) = op(A)^T dC, written back in storage layout.
                let ga = if needs[0] {
                    let full = if ta {
                        b.matmul_with(g, t(tb, true), kernel)?
                    } else {
                        g.matmul_with(&b, t(false, !tb), kernel)?
                    };
                    Some(if a.rank() < full.rank() { full.sum_to_shape(a.shape())? } else { full })
                } else {
                    None
                };
                let gb = if needs[1] {
                    let full = if tb {
                        g.matmul_with(&a, t(true, ta), kernel)?
                    } else {
                        a.matmul_with(g, t(!ta, false), kernel)?
                    };
                    Some(if b.rank() < full.rank() { full.sum_to_shape(b.shape())? } else { full })
                } else {
                    None
                };
                Ok(vec![ga, gb])
            }),
        ))
    }
}

/// Plain-CPU reference: `C[batch] = op(A) op(B)`, accumulated in f64.
pub mod cpu {
    #[allow(clippy::too_many_arguments)]
    pub fn matmul(
        a: &[f32],
        b: &[f32],
        batch: usize,
        m: usize,
        n: usize,
        k: usize,
        trans_a: bool,
        trans_b: bool,
        broadcast_b: bool,
    ) -> Vec<f32> {
        let mut c = vec![0.0f32; batch * m * n];
        for z in 0..batch {
            let ao = z * m * k;
            let bo = if broadcast_b { 0 } else { z * k * n };
            for i in 0..m {
                for j in 0..n {
                    let mut s = 0.0f64;
                    for l in 0..k {
                        let x = if trans_a { a[ao + l * m + i] } else { a[ao + i * k + l] };
                        let y = if trans_b { b[bo + j * k + l] } else { b[bo + l * n + j] };
                        s += x as f64 * y as f64;
                    }
                    c[z * m * n + i * n + j] = s as f32;
                }
            }
        }
        c
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The default block keeps 32 rows at every width; a few-row tile is one row register and as
    /// many column groups (of 4 * lanes columns, at most four) as the columns fill.
    #[test]
    fn register_blocks_follow_the_lanes_and_the_columns() {
        if std::env::var("DECISIONNCE_SUBGROUP_BLOCK").is_err() {
            assert_eq!(subgroup_block(8), (4, 1));
            assert_eq!(subgroup_block(16), (2, 1));
            assert_eq!(subgroup_block(4), (4, 1));
            assert_eq!(subgroup_block(32), (1, 1));
        }
        assert_eq!(few_rows_groups(8, 16), 1);
        assert_eq!(few_rows_groups(65, 16), 2);
        assert_eq!(few_rows_groups(4096, 16), 4);
        assert_eq!(few_rows_groups(128, 8), 4);
        assert_eq!(few_rows_groups(1, 8), 1);
        let pr =
            |m, n| Problem { m, n, k: 64, batch: 1, batch_a: 0, batch_b: 0, opts: MatmulOptions::default() };
        let v =
            |m, n, lanes| Variant::new(MatmulKernel::Subgroup, pr(m, n), false, Dtype::F32, lanes).few_rows;
        assert_eq!(v(8, 8, 16), 1, "a small ResNet's 1x1 weight gradient");
        assert_eq!(v(16, 1024, 16), 4);
        assert_eq!(v(17, 1024, 16), 0, "more rows than one width: the default tile");
        assert_eq!(v(8, 1024, 8), 4);
    }

    /// The batch-summing product runs transposed exactly where that leaves fewer tile cells
    /// empty: more rows than columns, the columns short of a 64-wide tile.
    #[test]
    fn batch_sums_run_transposed_where_the_columns_leave_tiles_empty() {
        if std::env::var("DECISIONNCE_SUBGROUP_BLOCK").is_ok() {
            return; // the tiles this test counts are the default blocks'
        }
        let nt = MatmulOptions { trans_a: false, trans_b: true };
        let pr = |m, n| Problem { m, n, k: 256, batch: 128, batch_a: m * 256, batch_b: n * 256, opts: nt };
        let transposes = |m, n| tile_cells(transposed_problem(pr(m, n)), 16) < tile_cells(pr(m, n), 16);
        for (m, n) in [(32, 8), (64, 16), (64, 32), (128, 32), (37, 5)] {
            assert!(transposes(m, n), "{m}x{n}");
        }
        for (m, n) in [(8, 32), (16, 32), (8, 8), (256, 64), (512, 128), (64, 256), (65, 33)] {
            assert!(!transposes(m, n), "{m}x{n}");
        }
        let t = transposed_problem(pr(32, 8));
        assert_eq!((t.m, t.n, t.batch_a, t.batch_b), (8, 32, 8 * 256, 32 * 256));
        assert!(!t.opts.trans_a && t.opts.trans_b, "an nt product stays nt");
    }

    /// A batch-summing launch takes runs that give about [`SUM_TARGET_GROUPS`] workgroups, each
    /// run's loop iterations (K / 4 steps and one per product) inside lavapipe's limit.
    #[test]
    fn batch_sum_runs_fill_the_device_inside_the_software_loop_limit() {
        let max_k = Some(software_max_k(MatmulKernel::Subgroup));
        for (batch, k, tiles) in [
            (16, 3136, 16),
            (16, 196, 256),
            (128, 4, 64),
            (70_000, 4, 1),
            (10_000_000, 4, 1),
            (9, 65_536, 1),
            (1, 12, 1),
        ] {
            let images = sum_run(batch, k, tiles, max_k);
            assert!(images >= 1, "{batch} {k} {tiles}");
            let iterations = images * (k.div_ceil(4) + 1);
            assert!(iterations <= 60_000, "{batch} {k} {tiles}: {iterations} iterations");
            let groups = tiles * batch.div_ceil(images);
            let want = SUM_TARGET_GROUPS.min(tiles * batch) / 2;
            assert!(groups >= want, "{batch} {k} {tiles}: {groups} workgroups");
        }
        // On hardware only the device's fill limits a run.
        assert_eq!(sum_run(1024, 3136, 2, None), 1024usize.div_ceil(SUM_TARGET_GROUPS / 2));
        assert_eq!(sum_run(16, 4, 1000, None), 16);
        // A product longer than one launch fits no run.
        assert_eq!(sum_run(4, 300_000, 1, max_k), 0);
    }
}
