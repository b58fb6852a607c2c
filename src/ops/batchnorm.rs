//! Batch normalisation over the channels of [N, C, ...] (BatchNorm2d on [N, C, H, W]) in train
//! mode (batch statistics, running statistics updated in place on the device) and eval mode
//! (running statistics), with the backward for the input, weight and bias.
//! Kernels: shaders/batchnorm.wgsl.
//!
//! Fused in the norm's own passes, each with its composition of single ops as the reference:
//! relu(bn(x) + residual) ([`Tensor::batch_norm_act`]); in train mode a ResNet block's two
//! last norms, relu(bn(x) + bn2(x2)) ([`Tensor::batch_norm_sum_relu`]), and a norm followed by
//! its ReLU and a 2x2 average pool ([`Tensor::batch_norm_relu_avg_pool2`]).
//!
//! x (with its residual and gradients, and so y and dx) may be stored as f32 or f16; weight,
//! bias, the running and batch statistics, every sum and the parameter gradients are f32 either
//! way, as the kernels' arithmetic is.

use super::conv2d::ChannelMoments;
use super::shader;
use crate::dtype::Dtype;
use crate::error::{Error, Result};
use crate::gpu::family::kernel_family;
use crate::gpu::{Gpu, ShaderSource, Template, grid_1d};
use crate::tensor::{Tensor, numel};
use std::sync::OnceLock;

/// Mode and constants, PyTorch's defaults.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BatchNormOptions {
    /// Normalise with the batch statistics (and update the running ones); otherwise use the
    /// running statistics.
    pub training: bool,
    /// Weight of the new batch value in the running-statistics update.
    pub momentum: f32,
    pub eps: f32,
    /// Train mode: combine the per-channel partial sums inside the element pass that follows
    /// (two passes each way) rather than in a pass of their own (three), where fusion is on
    /// and the adapter binds enough storage buffers. Off: the three-pass reference.
    pub finish_in_pass: bool,
    /// Load and store four elements at a time where H*W is a multiple of 4 (the default; on
    /// lavapipe 1.2-2.2x faster per pass); off, or DECISIONNCE_BN_VEC4=off for the whole process:
    /// one at a time, the reference.
    pub vectorize: bool,
}

impl Default for BatchNormOptions {
    fn default() -> Self {
        Self { training: true, momentum: 0.1, eps: 1e-5, finish_in_pass: true, vectorize: true }
    }
}

impl BatchNormOptions {
    pub fn eval() -> Self {
        Self { training: false, ..Self::default() }
    }
}

kernel_family! {
    /// How the per-channel partial sums are reduced inside a workgroup.
    pub enum BatchNormKernel {
        /// One subgroup per workgroup, `subgroupAdd` (default on CPU adapters with fixed-width
        /// subgroups, where workgroup barriers are software context switches).
        Subgroup = "subgroup",
        /// 256 threads and a tree in workgroup memory (default on GPUs).
        Workgroup = "workgroup",
    }
    op: "batch_norm", gpu: Workgroup, cpu: Workgroup, subgroup: Subgroup on [4, 8, 16, 32, 64],
}

/// Each thread of a pass handles at least this many elements of its channel: 16 on GPUs; on
/// CPU adapters, where every workgroup costs a software launch, 128 (measured on lavapipe: a
/// train-mode forward and backward of [128, 64, 4, 4] 3x faster than at 16).
fn min_per_thread(gpu: &Gpu) -> usize {
    if gpu.is_software() { 128 } else { 16 }
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    c: u32,
    hw: u32,
    count: u32,
    chunk: u32,
    chunks: u32,
    step_q: u32,
    step_r: u32,
    flags: u32,
    eps: f32,
    momentum: f32,
    /// The pooling passes: items per input row and their walk over output units (see
    /// shaders/batchnorm.wgsl); 0 elsewhere.
    row4: u32,
    out_hw: u32,
    out_count: u32,
    out_chunk: u32,
    /// Partials per channel the finishing passes combine: `chunks`, or 1 where
    /// `stats_from_tiles` combined a convolution's [`ChannelMoments`] first.
    parts: u32,
    _pad: u32,
}

/// Whether DECISIONNCE_BN_VEC4 leaves the vectorised passes on (anything but `off`, `0`, `false`).
fn vec4_allowed() -> bool {
    static OFF: OnceLock<bool> = OnceLock::new();
    !super::switched_off(&OFF, "DECISIONNCE_BN_VEC4")
}

/// The sizes of one batchnorm (batch, channels, elements per channel per image) and the
/// program that runs it (its partial-pass workgroup width; `subgroup`: the lanes of the
/// generated subgroup variant, `None` for shaders/batchnorm.wgsl as it stands; `storage`: the
/// activations' dtype; `vw`: elements per storage item, 4 in the vectorised variant).
#[derive(Clone, Debug)]
struct Dims {
    n: usize,
    c: usize,
    hw: usize,
    wg: usize,
    subgroup: Option<u32>,
    min_per_thread: usize,
    storage: Dtype,
    vw: usize,
    software: bool,
    /// Channels one workgroup walks together: [`CHANNEL_GROUP`] in the `*_grouped` passes
    /// ([`Dims::grouped_by_channels`]), else 1.
    group: usize,
}

/// Channels a `*_grouped` pass walks together (`G` in shaders/batchnorm.wgsl).
const CHANNEL_GROUP: usize = 4;

/// Whether DECISIONNCE_BN_CHANNEL_GROUPS leaves the grouped passes on (anything but `off`, `0`,
/// `false`), for comparison.
fn channel_groups_allowed() -> bool {
    static OFF: OnceLock<bool> = OnceLock::new();
    !super::switched_off(&OFF, "DECISIONNCE_BN_CHANNEL_GROUPS")
}

impl Dims {
    fn new(
        shape: &[usize],
        gpu: &Gpu,
        kernel: BatchNormKernel,
        storage: Dtype,
        opts: &BatchNormOptions,
    ) -> Result<Self> {
        if storage == Dtype::F16 {
            gpu.require_f16("batch_norm")?;
        }
        let (wg, subgroup) = match (kernel, BatchNormKernel::FAMILY.lanes(gpu)) {
            (BatchNormKernel::Subgroup, Some(lanes)) => (lanes as usize, Some(lanes)),
            (BatchNormKernel::Subgroup, None) => {
                return Err(Error::invalid("batch_norm", "the subgroup variant needs fixed-width subgroups"));
            }
            (BatchNormKernel::Workgroup, _) => (256, None),
        };
        let hw = numel(&shape[2..]);
        // An item of four must stay inside one (image, channel) plane.
        let vw = if opts.vectorize && vec4_allowed() && hw.is_multiple_of(4) && hw > 0 { 4 } else { 1 };
        Ok(Self {
            n: shape[0],
            c: shape[1],
            hw,
            wg,
            subgroup,
            min_per_thread: min_per_thread(gpu),
            storage,
            vw,
            software: gpu.is_software(),
            group: 1,
        })
    }
    /// These dims for the `*_grouped` passes where they pay: on a CPU adapter, planes of
    /// exactly one workgroup step (H * W / VW == the workgroup's width: 8x8 maps in lavapipe's
    /// 16-lane vec4 variant) and whole groups of channels. There a channel's own walk reads
    /// one 256-byte plane an image; measured on lavapipe, the pair's backward on [128, 64, 8, 8]
    /// ran at 1.3-1.5 GB/s where [128, 16, 16, 16] (1 KB planes, the same bytes) ran at 2.8.
    fn grouped_by_channels(mut self) -> Self {
        let plane_is_a_step = self.hw.is_multiple_of(self.vw) && self.hw / self.vw == self.wg;
        if self.software
            && channel_groups_allowed()
            && plane_is_a_step
            && self.c.is_multiple_of(CHANNEL_GROUP)
            && self.n > 0
        {
            self.group = CHANNEL_GROUP;
        }
        self
    }
    /// Elements per channel.
    fn count(&self) -> usize {
        self.n * self.hw
    }
    /// Storage items per channel (what the passes walk).
    fn items(&self) -> usize {
        self.count() / self.vw
    }
    /// Chunks of a channel's items: enough workgroups in all, each with real work per thread.
    /// Grouped, chunks of images: each image is `group` items a thread.
    fn chunks(&self) -> (usize, usize) {
        if self.group > 1 {
            let per_group = (self.min_per_thread / self.group).max(1);
            let chunks = self.n.div_ceil(per_group).clamp(1, 4096);
            let chunk = self.n.div_ceil(chunks);
            return (chunk, self.n.div_ceil(chunk));
        }
        let count = self.items().max(1);
        let chunks = count.div_ceil(self.wg * self.min_per_thread).clamp(1, 4096);
        let chunk = count.div_ceil(chunks);
        (chunk, count.div_ceil(chunk))
    }
    fn params(&self, opts: &BatchNormOptions) -> Params {
        let (chunk, chunks) = self.chunks();
        let hw = (self.hw / self.vw).max(1);
        Params {
            c: self.c as u32,
            hw: hw as u32,
            count: self.items() as u32,
            chunk: chunk as u32,
            chunks: chunks as u32,
            step_q: (self.wg / hw) as u32,
            step_r: (self.wg % hw) as u32,
            flags: opts.training as u32,
            eps: opts.eps,
            momentum: opts.momentum,
            row4: 0,
            out_hw: 0,
            out_count: 0,
            out_chunk: 0,
            parts: chunks as u32,
            _pad: 0,
        }
    }
    /// The grid of every pass over the elements: (chunk, channel), or (chunk, channel group).
    fn groups(&self) -> [u32; 3] {
        [self.chunks().1 as u32, (self.c / self.group) as u32, 1]
    }
    /// `entry`, or its `*_grouped` form when these dims walk channels in groups.
    fn entry(&self, entry: &'static str, grouped: &'static str) -> &'static str {
        if self.group > 1 { grouped } else { entry }
    }
    fn dispatch(
        &self,
        entry: &'static str,
        p: &Params,
        bindings: &[(u32, &Tensor)],
        groups: [u32; 3],
    ) -> Result<()> {
        let gpu = bindings[0].1.gpu();
        let v = Variant { lanes: self.subgroup, storage: self.storage, vw: self.vw };
        let kernel = match v {
            Variant { lanes: None, storage: Dtype::F32, vw: 1 } => gpu.kernel(shader("batchnorm"), entry)?,
            _ => gpu.generated_kernel(&v.key(), entry, || v.source())?,
        };
        let b: Vec<_> = bindings.iter().map(|(slot, t)| t.bind(*slot)).collect();
        // The profile's shape: the input's (slot 1), as `bench batchnorm` writes it.
        let shape = || match bindings.iter().find(|(slot, _)| *slot == 1) {
            Some((_, x)) => crate::tensor::shape_label(x.shape()),
            None => format!("{}x{}x{}", self.n, self.c, self.hw),
        };
        gpu.dispatch_shaped(&kernel, bytemuck::bytes_of(p), &b, groups, 0, &shape)
    }
}

/// One program of shaders/batchnorm.wgsl: with `lanes`, workgroups of one subgroup reduced by
/// `subgroupAdd`; the activations stored as `storage`; `vw` elements per storage item (1 or 4).
#[derive(Clone, Copy, Debug, PartialEq)]
struct Variant {
    lanes: Option<u32>,
    storage: Dtype,
    vw: usize,
}

impl Variant {
    /// The cache key (the scalar keys as they were before the vectorised variant).
    fn key(&self) -> String {
        let vec = if self.vw == 4 { " vec4" } else { "" };
        match (self.lanes, self.storage) {
            (Some(lanes), Dtype::F32) => format!("batchnorm[subgroup {lanes}{vec}]"),
            (Some(lanes), storage) => format!("batchnorm[subgroup {lanes} {storage}{vec}]"),
            (None, storage) => format!("batchnorm[{storage}{vec}]"),
        }
    }

    fn source(&self) -> ShaderSource {
        let mut t = Template::new(shader("batchnorm"), self.key()).storage(self.storage);
        if let Some(lanes) = self.lanes {
            t = t.set_u32("WG", lanes).fill(
                "REDUCE",
                "fn workgroup_sum(tid: u32, v: vec2<f32>) -> vec2<f32> {\n    return subgroupAdd(v);\n}\n\n\
                 fn workgroup_sum_all(tid: u32, v: vec2<f32>) -> vec2<f32> {\n    return subgroupAdd(v);\n}\n\n\
                 fn workgroup_sum4_all(tid: u32, v: vec4<f32>) -> vec4<f32> {\n    return subgroupAdd(v);\n}\n",
            );
        }
        if self.vw == 4 {
            t = t.set_u32("VW", 4).set("SV", "vec4<S>").set("V", "vec4<f32>").fill(
                "ITEM",
                "fn item_sum(v: V) -> f32 {\n    return dot(v, V(1.0));\n}\n\n\
                 fn first(v: SV) -> f32 {\n    return f32(v.x);\n}\n\n\
                 fn item4(v: SV) -> vec4<f32> {\n    return vec4<f32>(v);\n}\n\n\
                 fn from4(v: vec4<f32>) -> V {\n    return v;\n}\n",
            );
        }
        t.build()
    }
}

/// Every generated batchnorm program (for shader validation tests).
pub fn all_variants() -> Vec<ShaderSource> {
    let mut out = Vec::new();
    for vw in [1, 4] {
        for (lanes, storage) in
            [(Some(8), Dtype::F32), (None, Dtype::F16), (Some(8), Dtype::F16), (None, Dtype::F32)]
        {
            if (lanes, storage, vw) != (None, Dtype::F32, 1) {
                out.push(Variant { lanes, storage, vw }.source());
            }
        }
    }
    out
}

/// The per-(chunk, channel) partial sums of x that the statistics combine.
fn partial_sums(x: &Tensor, d: &Dims, p: &Params) -> Result<Tensor> {
    let part = Tensor::empty(x.gpu(), &[d.c, p.chunks as usize, 2])?;
    d.dispatch(d.entry("stats_partial", "stats_partial_grouped"), p, &[(1, x), (7, &part)], d.groups())?;
    Ok(part)
}

/// The most tiles one lane of `stats_from_tiles` walks on a software adapter.
const SOFTWARE_MAX_TILE_WALK: usize = 50_000;

/// The moments' [C, tiles, 4] tensor, checked against the input `x` they must describe.
fn moment_tiles<'a>(x: &Tensor, c: usize, m: &'a ChannelMoments) -> Result<&'a Tensor> {
    let t = &m.tiles;
    if !m.describe(x) {
        return Err(Error::invalid("batch_norm", "the channel moments given are another tensor's"));
    }
    if t.shape().len() != 3 || t.shape()[0] != c || t.shape()[2] != 4 || t.dtype() != Dtype::F32 {
        return Err(Error::shape(
            "batch_norm",
            format!("channel moments must be f32 [{c}, tiles, 4], got {:?} {}", t.shape(), t.dtype()),
        ));
    }
    Ok(t)
}

/// The partial sums the finishing passes combine: x's own (`stats_partial`, one pass over x),
/// or, where the producing convolution left its output's moments, those combined into one
/// partial a channel (`stats_from_tiles`, a few reads a channel; `p.parts` becomes 1). `pair`:
/// the second norm's input and moments too, its rows after the first's.
fn channel_partials(
    x: &Tensor,
    moments: Option<&ChannelMoments>,
    pair: Option<(&Tensor, Option<&ChannelMoments>)>,
    d: &Dims,
    p: &mut Params,
) -> Result<Tensor> {
    let gpu = x.gpu();
    let first = moments.map(|m| moment_tiles(x, d.c, m)).transpose()?;
    let second = match pair {
        Some((x2, m2)) => Some((x2, m2.map(|m| moment_tiles(x2, d.c, m)).transpose()?)),
        None => None,
    };
    // On a software adapter a lane of `stats_from_tiles` walks tiles / lanes of them, which must
    // stay inside lavapipe's loop limit (about 65535 iterations an invocation, past which the
    // sum would end early): beyond it (some 13 M outputs a channel) x's own partial sums instead.
    let walkable = |t: &Tensor| !gpu.is_software() || t.shape()[1].div_ceil(d.wg) <= SOFTWARE_MAX_TILE_WALK;
    let first = first.filter(|t| walkable(t));
    let second = second.map(|(x2, t2)| (x2, t2.filter(|t| walkable(t))));
    match (first, second) {
        (Some(t), None) => {
            let part = Tensor::empty(gpu, &[d.c, 1, 2])?;
            // The pair's slot, unread for one norm's rows, bound to the first's.
            let b = [(29, t), (30, t), (7, &part)];
            d.dispatch("stats_from_tiles", p, &b, [1, d.c as u32, 1])?;
            p.parts = 1;
            Ok(part)
        }
        (Some(t), Some((_, Some(t2)))) => {
            let part = Tensor::empty(gpu, &[2 * d.c, 1, 2])?;
            let b = [(29, t), (30, t2), (7, &part)];
            d.dispatch("stats_from_tiles", p, &b, [1, 2 * d.c as u32, 1])?;
            p.parts = 1;
            Ok(part)
        }
        (_, None) => partial_sums(x, d, p),
        (_, Some((x2, _))) => {
            let part = Tensor::empty(gpu, &[2 * d.c, p.chunks as usize, 2])?;
            let [chunks, c, _] = d.groups();
            let entry = d.entry("stats_partial_pair", "stats_partial_pair_grouped");
            d.dispatch(entry, p, &[(1, x), (19, x2), (7, &part)], [chunks, 2 * c, 1])?;
            Ok(part)
        }
    }
}

/// Params flag: a ReLU after the norm (the forward passes apply it; the grouped backward passes
/// mask the gradient by it, recomputed from x).
const RELU_AFTER: u32 = 2;

/// Params flag: the finishing passes update the running statistics they are given.
const UPDATE_RUNNING: u32 = 4;

/// The running statistics a finishing pass binds: `running`, with the flag that updates them, or
/// where there are none to update (a train-mode forward replayed under frozen running
/// statistics, as gradient caching's second pass is) two scratch buffers of [C] it never writes.
fn running_or_scratch(
    gpu: &Gpu,
    c: usize,
    running: Option<(&Tensor, &Tensor)>,
    p: &mut Params,
) -> Result<(Tensor, Tensor)> {
    match running {
        Some((m, v)) => {
            p.flags |= UPDATE_RUNNING;
            Ok((m.clone(), v.clone()))
        }
        None => Ok((Tensor::empty(gpu, &[c])?, Tensor::empty(gpu, &[c])?)),
    }
}

/// Storage buffers the widest finishing pass binds (`grad_input_masked_add_finishing`).
const FINISHING_BUFFERS: u32 = 10;

/// Whether a train-mode pass finishes its channel's statistics itself (see
/// [`BatchNormOptions::finish_in_pass`]): where it can, unless fusion is off for comparison.
fn finishing(gpu: &Gpu, opts: &BatchNormOptions) -> bool {
    super::fusion::enabled() && finishing_refusal(gpu, opts).is_none()
}

/// Why the finishing passes cannot run, if they cannot. Whether they should (`fusion::enabled()`)
/// is the caller's choice: the fused chains' `_fused` entry points run them either way.
fn finishing_refusal(gpu: &Gpu, opts: &BatchNormOptions) -> Option<String> {
    let buffers = gpu.limits().max_storage_buffers_per_shader_stage;
    if !opts.training {
        Some("it runs in train mode only".into())
    } else if !opts.finish_in_pass {
        Some("BatchNormOptions::finish_in_pass is off".into())
    } else if buffers < FINISHING_BUFFERS {
        Some(format!(
            "the adapter binds {buffers} storage buffers per shader stage, {FINISHING_BUFFERS} are needed"
        ))
    } else {
        None
    }
}

/// Per-channel (mean, invstd, scale, shift): from the batch (updating `running` when given) in
/// train mode, from `running` in eval mode.
fn stats_raw(
    x: &Tensor,
    d: &Dims,
    weight: &Tensor,
    bias: &Tensor,
    running: Option<(&Tensor, &Tensor)>,
    opts: &BatchNormOptions,
) -> Result<Tensor> {
    let gpu = x.gpu();
    let p = d.params(opts);
    let stats = Tensor::empty(gpu, &[d.c, 4])?;
    let per_channel = grid_1d(d.c, 64);
    if !opts.training {
        let (rm, rv) =
            running.ok_or_else(|| Error::invalid("batch_norm", "eval mode needs running statistics"))?;
        let b = [(3, weight), (4, bias), (9, rm), (10, rv), (8, &stats)];
        d.dispatch("stats_eval", &p, &b, per_channel)?;
        return Ok(stats);
    }
    let part = partial_sums(x, d, &p)?;
    match running {
        Some((rm, rv)) => {
            let b = [(1, x), (5, &part), (3, weight), (4, bias), (9, rm), (10, rv), (8, &stats)];
            d.dispatch("stats_finish_running", &p, &b, per_channel)?;
        }
        None => {
            d.dispatch(
                "stats_finish",
                &p,
                &[(1, x), (5, &part), (3, weight), (4, bias), (8, &stats)],
                per_channel,
            )?;
        }
    }
    Ok(stats)
}

/// The gradients of one batchnorm and its epilogue.
pub(crate) struct Grads {
    pub dx: Option<Tensor>,
    pub dweight: Option<Tensor>,
    pub dbias: Option<Tensor>,
    pub dresidual: Option<Tensor>,
}

/// Where the backward of a ReLU epilogue finds its mask (y > 0).
#[derive(Clone, Copy)]
enum Mask<'a> {
    /// No ReLU: dy as it is.
    None,
    /// Read from the forward's output y.
    Output(&'a Tensor),
    /// Recomputed from x and the forward statistics (x * scale + shift > 0): a norm without a
    /// residual, whose y is exactly that before the ReLU. One tensor fewer to read.
    Input,
}

/// Per (chunk, channel): (sum of dy, sum of dy * (x - mean)), dy masked as `mask` says.
fn grad_partial_sums(
    x: &Tensor,
    gy: &Tensor,
    mask: Mask,
    stats: &Tensor,
    d: &Dims,
    p: &Params,
) -> Result<Tensor> {
    let part = Tensor::empty(x.gpu(), &[d.c, p.chunks as usize, 2])?;
    let b = [(1, x), (2, gy), (6, stats), (7, &part)];
    match mask {
        Mask::Output(y) => {
            let b = [(1, x), (2, gy), (14, y), (6, stats), (7, &part)];
            d.dispatch("grad_partial_masked", p, &b, d.groups())?
        }
        // The grouped pass masks by flags (`RELU_AFTER`, which the caller sets with `Mask::Input`).
        Mask::Input => d.dispatch(d.entry("grad_partial_relu", "grad_partial_grouped"), p, &b, d.groups())?,
        Mask::None => d.dispatch(d.entry("grad_partial", "grad_partial_grouped"), p, &b, d.groups())?,
    }
    Ok(part)
}

/// Gradients of one batchnorm: dx (when `want_dx`), dweight and dbias (when `want_params`), and
/// with an epilogue the residual's. `y` is the forward's output, which a ReLU epilogue's mask
/// (y > 0) is read from; the mask is applied inside the passes, never materialised. With
/// `no_forward_residual` (the forward added none, so y > 0 is x * scale + shift > 0) the passes
/// that hold the forward statistics recompute the mask from x instead of reading y.
#[allow(clippy::too_many_arguments)]
pub(crate) fn backward_raw(
    x: &Tensor,
    gy: &Tensor,
    weight: &Tensor,
    stats: &Tensor,
    opts: &BatchNormOptions,
    kernel: BatchNormKernel,
    epilogue: Epilogue,
    y: Option<&Tensor>,
    no_forward_residual: bool,
    want_dx: bool,
    want_params: bool,
) -> Result<Grads> {
    let gpu = x.gpu();
    let d = &Dims::new(x.shape(), gpu, kernel, x.dtype(), opts)?;
    let p = d.params(opts);
    same_storage(x, &[("output gradient", Some(gy)), ("output", y)])?;
    let masked = match (epilogue.relu, y) {
        (false, _) => None,
        (true, Some(y)) => Some(y),
        (true, None) => {
            return Err(Error::invalid("batch_norm", "the ReLU backward needs the forward's output"));
        }
    };
    // Without a ReLU the residual's gradient is the output's.
    let pass_through = (epilogue.residual && masked.is_none()).then(|| gy.clone());
    let want_masked_residual = epilogue.residual && masked.is_some();
    // The partial sums always have the forward statistics at hand.
    let partial_mask = match masked {
        None => Mask::None,
        Some(_) if no_forward_residual => Mask::Input,
        Some(y) => Mask::Output(y),
    };
    let per_channel = grid_1d(d.c, 64);
    if finishing(gpu, opts) && (want_dx || want_masked_residual) {
        // The passes that read neither y nor a residual have channel-grouped forms.
        let plain = !want_masked_residual && matches!(partial_mask, Mask::None | Mask::Input);
        let d = &if plain { d.clone().grouped_by_channels() } else { d.clone() };
        let mut p = d.params(opts);
        if matches!(partial_mask, Mask::Input) {
            p.flags |= RELU_AFTER; // read only by the grouped passes, which mask by it
        }
        let part = grad_partial_sums(x, gy, partial_mask, stats, d, &p)?;
        let (gw, gb) = (Tensor::empty(gpu, &[d.c])?, Tensor::empty(gpu, &[d.c])?);
        let dx = Tensor::empty_dtype(gpu, x.shape(), x.dtype())?;
        let mut b =
            vec![(1, x), (2, gy), (3, weight), (5, &part), (6, stats), (11, &dx), (12, &gw), (13, &gb)];
        let mut dresidual = pass_through;
        let dr;
        let entry = match masked {
            Some(y) if want_masked_residual => {
                dr = Tensor::empty_dtype(gpu, x.shape(), x.dtype())?;
                b.extend([(14, y), (15, &dr)]);
                dresidual = Some(dr.clone());
                "grad_input_masked_add_finishing"
            }
            Some(_) if no_forward_residual => {
                d.entry("grad_input_relu_finishing", "grad_input_finishing_grouped")
            }
            Some(y) => {
                b.push((14, y));
                "grad_input_masked_finishing"
            }
            None => d.entry("grad_input_finishing", "grad_input_finishing_grouped"),
        };
        d.dispatch(entry, &p, &b, d.groups())?;
        let (dweight, dbias) = if want_params { (Some(gw), Some(gb)) } else { (None, None) };
        return Ok(Grads { dx: want_dx.then_some(dx), dweight, dbias, dresidual });
    }
    let coef = Tensor::empty(gpu, &[d.c, 4])?;
    let (mut dw, mut db) = (None, None);
    if want_params || opts.training {
        let part = grad_partial_sums(x, gy, partial_mask, stats, d, &p)?;
        let (gw, gb) = (Tensor::empty(gpu, &[d.c])?, Tensor::empty(gpu, &[d.c])?);
        let b = [(5, &part), (6, stats), (3, weight), (8, &coef), (12, &gw), (13, &gb)];
        d.dispatch("grad_finish", &p, &b, per_channel)?;
        if want_params {
            (dw, db) = (Some(gw), Some(gb));
        }
    } else {
        d.dispatch("grad_coef_eval", &p, &[(6, stats), (8, &coef)], per_channel)?;
    }
    let groups = d.groups();
    let mut dresidual = pass_through;
    let dx = if want_dx || want_masked_residual {
        let dx = Tensor::empty_dtype(gpu, x.shape(), x.dtype())?;
        match masked {
            Some(y) if want_masked_residual => {
                let dr = Tensor::empty_dtype(gpu, x.shape(), x.dtype())?;
                let b = [(1, x), (2, gy), (14, y), (6, &coef), (11, &dx), (15, &dr)];
                d.dispatch("grad_input_masked_add", &p, &b, groups)?;
                dresidual = Some(dr);
            }
            Some(y) => d.dispatch(
                "grad_input_masked",
                &p,
                &[(1, x), (2, gy), (14, y), (6, &coef), (11, &dx)],
                groups,
            )?,
            None => d.dispatch("grad_input", &p, &[(1, x), (2, gy), (6, &coef), (11, &dx)], groups)?,
        }
        want_dx.then_some(dx)
    } else {
        None
    };
    Ok(Grads { dx, dweight: dw, dbias: db, dresidual })
}

/// An eval-mode batchnorm folded into the bias-free convolution `conv_weight` [C, ...] before
/// it: (W', b') with conv(x, W') + b' = batch_norm(conv(x, W)) under the running statistics.
/// Two small dispatches (the statistics, then the fold), off the tape.
pub(crate) fn fold_into_conv(
    conv_weight: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    running: (&Tensor, &Tensor),
    opts: &BatchNormOptions,
) -> Result<(Tensor, Tensor)> {
    let gpu = conv_weight.gpu();
    if conv_weight.dtype() != Dtype::F32 {
        return Err(Error::invalid(
            "batch_norm",
            format!("folds into an f32 conv weight (cast the folded pair), got {}", conv_weight.dtype()),
        ));
    }
    let c = conv_weight.shape().first().copied().unwrap_or(0);
    // Eval-mode statistics and one thread per weight: nothing to vectorise.
    let opts = &BatchNormOptions { vectorize: false, ..*opts };
    let d = &check(
        &conv_weight.detach().reshape(&[1, c, conv_weight.numel() / c.max(1)])?,
        weight,
        bias,
        Some(running),
        opts,
        BatchNormKernel::Workgroup,
    )?;
    let stats = stats_raw(conv_weight, d, weight, bias, Some(running), opts)?;
    let (folded_weight, folded_bias) = (Tensor::empty(gpu, conv_weight.shape())?, Tensor::empty(gpu, &[c])?);
    let groups = grid_1d(conv_weight.numel(), 64);
    let mut p = d.params(opts);
    (p.count, p.hw, p.chunk) = (conv_weight.numel() as u32, d.hw as u32, groups[0] * 64);
    let b = [(6, &stats), (16, conv_weight), (17, &folded_weight), (18, &folded_bias)];
    d.dispatch("fold_into_conv", &p, &b, groups)?;
    Ok((folded_weight, folded_bias))
}

/// Checks the arguments of a batchnorm of `x` and returns its sizes.
fn check(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    running: Option<(&Tensor, &Tensor)>,
    opts: &BatchNormOptions,
    kernel: BatchNormKernel,
) -> Result<Dims> {
    let op = "batch_norm";
    let shape = x.shape();
    if shape.len() < 2 {
        return Err(Error::shape(op, format!("input must be [N, C, ...], got {shape:?}")));
    }
    let d = Dims::new(shape, x.gpu(), kernel, x.dtype(), opts)?;
    for (what, t) in [("weight", weight), ("bias", bias)]
        .into_iter()
        .chain(running.into_iter().flat_map(|(m, v)| [("running mean", m), ("running var", v)]))
    {
        if t.shape() != [d.c] {
            return Err(Error::shape(
                op,
                format!("{what} must be [{}] for input {shape:?}, got {:?}", d.c, t.shape()),
            ));
        }
        // The statistics and their updates are f32 whatever x is stored as.
        if t.dtype() != Dtype::F32 {
            return Err(Error::invalid(
                op,
                format!("{what} must be f32 (for {} input too), got {}", x.dtype(), t.dtype()),
            ));
        }
    }
    // The running statistics are written in place: they may share storage with nothing the
    // same launch reads.
    if let Some((rm, rv)) = running {
        let read = [x, weight, bias];
        if rm.same_storage(rv) || read.iter().any(|t| t.same_storage(rm) || t.same_storage(rv)) {
            return Err(Error::invalid(
                op,
                "running mean and var must be two buffers of their own (they are updated in place)",
            ));
        }
    }
    if opts.training && d.count() <= 1 {
        return Err(Error::invalid(
            op,
            format!("train mode needs more than one value per channel, input {shape:?} has {}", d.count()),
        ));
    }
    if x.numel() > u32::MAX as usize / 2 || d.n > 65535 || d.c > 65535 {
        return Err(Error::invalid(op, format!("input {shape:?} is too large for one launch")));
    }
    Ok(d)
}

/// An error unless every given tensor is stored as `x` is: the activations of one launch share
/// the kernel's storage type.
fn same_storage(x: &Tensor, others: &[(&str, Option<&Tensor>)]) -> Result<()> {
    match others.iter().find_map(|&(what, t)| t.filter(|t| t.dtype() != x.dtype()).map(|t| (what, t))) {
        Some((what, t)) => Err(Error::invalid(
            "batch_norm",
            format!("the {what} must be stored as the input is ({}), got {}", x.dtype(), t.dtype()),
        )),
        None => Ok(()),
    }
}

/// What the normalising pass applies after the affine map: y = relu(bn(x) + residual), each
/// part optional.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Epilogue {
    pub residual: bool,
    pub relu: bool,
}

impl Epilogue {
    fn params(&self, d: &Dims, opts: &BatchNormOptions) -> Params {
        let mut p = d.params(opts);
        if self.relu {
            p.flags |= RELU_AFTER;
        }
        p
    }
}

/// The normalised output (with the epilogue applied) and the per-channel statistics it used
/// (what backward needs).
#[allow(clippy::too_many_arguments)] // the op's own arguments, each optional part spelled out
pub(crate) fn forward_raw(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    running: Option<(&Tensor, &Tensor)>,
    opts: &BatchNormOptions,
    kernel: BatchNormKernel,
    residual: Option<&Tensor>,
    relu: bool,
    moments: Option<&ChannelMoments>,
) -> Result<(Tensor, Tensor)> {
    let d = &check(x, weight, bias, running, opts, kernel)?;
    if let Some(r) = residual
        && r.shape() != x.shape()
    {
        return Err(Error::shape(
            "batch_norm",
            format!("the residual must have the input's shape {:?}, got {:?}", x.shape(), r.shape()),
        ));
    }
    same_storage(x, &[("residual", residual)])?;
    let out = Tensor::empty_dtype(x.gpu(), x.shape(), x.dtype())?;
    if finishing(x.gpu(), opts) {
        // Without a residual both passes have channel-grouped forms.
        let d = &if residual.is_none() { d.clone().grouped_by_channels() } else { d.clone() };
        let mut p = Epilogue { residual: residual.is_some(), relu }.params(d, opts);
        let stats = Tensor::empty(x.gpu(), &[d.c, 4])?;
        let part = channel_partials(x, moments, None, d, &mut p)?;
        let (rm, rv) = &running_or_scratch(x.gpu(), d.c, running, &mut p)?;
        let mut b =
            vec![(1, x), (3, weight), (4, bias), (5, &part), (8, &stats), (9, rm), (10, rv), (11, &out)];
        let entry = match residual {
            Some(r) => {
                b.push((14, r));
                "normalize_add_finishing"
            }
            None => d.entry("normalize_finishing", "normalize_finishing_grouped"),
        };
        d.dispatch(entry, &p, &b, d.groups())?;
        return Ok((out, stats));
    }
    let p = Epilogue { residual: residual.is_some(), relu }.params(d, opts);
    let stats = stats_raw(x, d, weight, bias, running, opts)?;
    match residual {
        Some(r) => {
            d.dispatch("normalize_add", &p, &[(1, x), (6, &stats), (14, r), (11, &out)], d.groups())?
        }
        None => d.dispatch("normalize", &p, &[(1, x), (6, &stats), (11, &out)], d.groups())?,
    }
    Ok((out, stats))
}

/// One norm's affine parameters (`[C]` each) and, when they are to be updated, its running (mean, var).
#[derive(Clone, Copy)]
pub struct NormParams<'a> {
    pub weight: &'a Tensor,
    pub bias: &'a Tensor,
    pub running: Option<(&'a Tensor, &'a Tensor)>,
    /// The input's moments as the convolution that wrote it summed them
    /// ([`Tensor::conv2d_moments`]): a train-mode norm's finishing passes then combine these
    /// instead of reading the input once more for its statistics. Ignored elsewhere.
    pub moments: Option<&'a ChannelMoments>,
}

/// Storage buffers the widest pair pass binds (`normalize_pair_finishing`).
const PAIR_BUFFERS: u32 = 13;

/// Whether `relu(bn(x) + bn2(x2))` runs as the fused pair here: train mode with finishing
/// passes on, both norms' running statistics updated or neither's, and an adapter that binds
/// the pair passes' buffers.
fn pair_fuses(gpu: &Gpu, first: &NormParams, second: &NormParams, opts: &BatchNormOptions) -> bool {
    pair_refusal(gpu, first, second, opts).is_none()
}

/// Why the fused pair cannot run, if it cannot.
fn pair_refusal(
    gpu: &Gpu,
    first: &NormParams,
    second: &NormParams,
    opts: &BatchNormOptions,
) -> Option<String> {
    let buffers = gpu.limits().max_storage_buffers_per_shader_stage;
    finishing_refusal(gpu, opts).or_else(|| {
        if first.running.is_some() != second.running.is_some() {
            Some("both norms' running statistics are updated or neither's: one was given".into())
        } else if buffers < PAIR_BUFFERS {
            Some(format!(
                "the adapter binds {buffers} storage buffers per shader stage, {PAIR_BUFFERS} are needed"
            ))
        } else {
            None
        }
    })
}

/// The pair's output y = relu(bn(x) + bn2(x2)) and both norms' statistics as one [2C, 4]
/// tensor (the first's rows, then the second's), from two passes: both norms' partial sums in
/// one launch, then one pass that finishes both and writes y. The second norm's output is never
/// stored.
pub(crate) fn pair_forward_raw(
    x: &Tensor,
    first: &NormParams,
    x2: &Tensor,
    second: &NormParams,
    opts: &BatchNormOptions,
    kernel: BatchNormKernel,
) -> Result<(Tensor, Tensor)> {
    let op = "batch_norm";
    let gpu = x.gpu();
    if let Some(why) = pair_refusal(gpu, first, second, opts) {
        return Err(Error::invalid(op, format!("the fused pair cannot run: {why}")));
    }
    if x2.shape() != x.shape() {
        return Err(Error::shape(
            op,
            format!(
                "the pair's second input must have the first's shape {:?}, got {:?}",
                x.shape(),
                x2.shape()
            ),
        ));
    }
    same_storage(x, &[("second input", Some(x2))])?;
    let d = &check(x, first.weight, first.bias, first.running, opts, kernel)?.grouped_by_channels();
    check(x2, second.weight, second.bias, second.running, opts, kernel)?;
    if 2 * d.c > 65535 {
        return Err(Error::invalid(op, format!("a pair of {} channels is too many for one launch", d.c)));
    }
    let mut p = d.params(opts);
    let (rm, rv) = &running_or_scratch(gpu, d.c, first.running, &mut p)?;
    let (rm2, rv2) = &running_or_scratch(gpu, d.c, second.running, &mut p)?;
    // Both norms' running statistics are written in the same launch that reads the other's
    // parameters and inputs.
    let read = [x, x2, first.weight, first.bias, second.weight, second.bias];
    if [rm, rv].iter().any(|a| [rm2, rv2].iter().any(|b| a.same_storage(b)))
        || read.iter().any(|t| [rm2, rv2, rm, rv].iter().any(|r| t.same_storage(r)))
    {
        return Err(Error::invalid(
            op,
            "the two norms' running statistics must be four buffers of their own",
        ));
    }
    let part = channel_partials(x, first.moments, Some((x2, second.moments)), d, &mut p)?;
    let stats = Tensor::empty(gpu, &[2 * d.c, 4])?;
    let out = Tensor::empty_dtype(gpu, x.shape(), x.dtype())?;
    let b = [
        (1, x),
        (19, x2),
        (3, first.weight),
        (4, first.bias),
        (20, second.weight),
        (21, second.bias),
        (5, &part),
        (8, &stats),
        (9, rm),
        (10, rv),
        (22, rm2),
        (23, rv2),
        (11, &out),
    ];
    d.dispatch(d.entry("normalize_pair_finishing", "normalize_pair_finishing_grouped"), &p, &b, d.groups())?;
    Ok((out, stats))
}

/// The pair's gradients (dx, dweight, dbias, dx2, dweight2, dbias2) from the output gradient
/// `gy` and the forward's [2C, 4] statistics: one pass for both norms' sums of the masked
/// gradient, one for both input gradients. The ReLU's mask is recomputed from both inputs,
/// which those passes read anyway, rather than read from the stored output.
pub(crate) fn pair_backward_raw(
    x: &Tensor,
    x2: &Tensor,
    gy: &Tensor,
    stats: &Tensor,
    opts: &BatchNormOptions,
    kernel: BatchNormKernel,
) -> Result<[Tensor; 6]> {
    let gpu = x.gpu();
    let d = &Dims::new(x.shape(), gpu, kernel, x.dtype(), opts)?.grouped_by_channels();
    same_storage(x, &[("output gradient", Some(gy))])?;
    let p = d.params(opts);
    let part = Tensor::empty(gpu, &[2 * d.c, p.chunks as usize, 2])?;
    let b = [(1, x), (19, x2), (2, gy), (6, stats), (7, &part)];
    d.dispatch(d.entry("grad_partial_pair", "grad_partial_pair_grouped"), &p, &b, d.groups())?;
    let dx = Tensor::empty_dtype(gpu, x.shape(), x.dtype())?;
    let dx2 = Tensor::empty_dtype(gpu, x.shape(), x.dtype())?;
    let [dw, db, dw2, db2] = [(); 4].map(|_| Tensor::empty(gpu, &[d.c]));
    let (dw, db, dw2, db2) = (dw?, db?, dw2?, db2?);
    let b = [
        (1, x),
        (19, x2),
        (2, gy),
        (5, &part),
        (6, stats),
        (11, &dx),
        (24, &dx2),
        (12, &dw),
        (13, &db),
        (25, &dw2),
        (26, &db2),
    ];
    d.dispatch(
        d.entry("grad_input_pair_finishing", "grad_input_pair_finishing_grouped"),
        &p,
        &b,
        d.groups(),
    )?;
    Ok([dx, dw, db, dx2, dw2, db2])
}

/// Whether avgpool2(relu(bn(x))) runs as the pooling passes here: train mode with finishing
/// passes on, an [N, C, H, W] input with H even and W a multiple of 4, in the vectorised layout
/// (a unit of the pooled pass is one item of two rows).
fn pool_fuses(x: &Tensor, opts: &BatchNormOptions, kernel: BatchNormKernel) -> bool {
    pool_refusal(x, opts, kernel).is_none()
}

/// Why the pooling passes cannot take `x`, if they cannot.
fn pool_refusal(x: &Tensor, opts: &BatchNormOptions, kernel: BatchNormKernel) -> Option<String> {
    let s = x.shape();
    if s.len() != 4 || !s[2].is_multiple_of(2) || !s[3].is_multiple_of(4) {
        return Some(format!("they need [N, C, H, W] with H even and W a multiple of 4, got {s:?}"));
    }
    finishing_refusal(x.gpu(), opts).or_else(|| {
        let vectorised = Dims::new(s, x.gpu(), kernel, x.dtype(), opts).is_ok_and(|d| d.vw == 4);
        (!vectorised).then(|| {
            "the vectorised passes are off (BatchNormOptions::vectorize, DECISIONNCE_BN_VEC4)".into()
        })
    })
}

impl Dims {
    /// `p` with the pooling passes' fields: units of two pooled outputs over the same number of
    /// workgroups per channel as the other passes.
    fn pool_params(&self, mut p: Params, width: usize) -> Params {
        p.row4 = (width / 4) as u32;
        p.out_hw = p.hw / 2;
        p.out_count = (self.n * (p.out_hw as usize)) as u32;
        p.out_chunk = p.out_count.div_ceil(p.chunks);
        p
    }
}

/// avgpool2(relu(bn(x))) and the statistics (what backward needs): the partial sums, then one
/// pass that finishes them and writes the pooled output (relu(bn(x)) is never stored).
pub(crate) fn relu_pool_forward_raw(
    x: &Tensor,
    norm: &NormParams,
    opts: &BatchNormOptions,
    kernel: BatchNormKernel,
) -> Result<(Tensor, Tensor)> {
    let d = &check(x, norm.weight, norm.bias, norm.running, opts, kernel)?;
    if let Some(why) = pool_refusal(x, opts, kernel) {
        return Err(Error::invalid("batch_norm", format!("the pooling passes cannot run: {why}")));
    }
    let (h, w) = (x.shape()[2], x.shape()[3]);
    let mut p = d.pool_params(Epilogue { residual: false, relu: true }.params(d, opts), w);
    let part = channel_partials(x, norm.moments, None, d, &mut p)?;
    let (rm, rv) = &running_or_scratch(x.gpu(), d.c, norm.running, &mut p)?;
    let stats = Tensor::empty(x.gpu(), &[d.c, 4])?;
    let out = Tensor::empty_dtype(x.gpu(), &[d.n, d.c, h / 2, w / 2], x.dtype())?;
    let b =
        [(1, x), (3, norm.weight), (4, norm.bias), (5, &part), (8, &stats), (9, rm), (10, rv), (27, &out)];
    d.dispatch("normalize_relu_pool_finishing", &p, &b, d.groups())?;
    Ok((out, stats))
}

/// The gradients (dx, dweight, dbias) of avgpool2(relu(bn(x))) from the pooled output's `gp`.
pub(crate) fn relu_pool_backward_raw(
    x: &Tensor,
    gp: &Tensor,
    weight: &Tensor,
    stats: &Tensor,
    opts: &BatchNormOptions,
    kernel: BatchNormKernel,
) -> Result<[Tensor; 3]> {
    let gpu = x.gpu();
    let d = &Dims::new(x.shape(), gpu, kernel, x.dtype(), opts)?.grouped_by_channels();
    same_storage(x, &[("output gradient", Some(gp))])?;
    let p = d.pool_params(d.params(opts), x.shape()[3]);
    let part = Tensor::empty(gpu, &[d.c, p.chunks as usize, 2])?;
    let entry = d.entry("grad_partial_relu_pool", "grad_partial_relu_pool_grouped");
    d.dispatch(entry, &p, &[(1, x), (6, stats), (7, &part), (28, gp)], d.groups())?;
    let dx = Tensor::empty_dtype(gpu, x.shape(), x.dtype())?;
    let (dw, db) = (Tensor::empty(gpu, &[d.c])?, Tensor::empty(gpu, &[d.c])?);
    let b = [(1, x), (3, weight), (5, &part), (6, stats), (11, &dx), (12, &dw), (13, &db), (28, gp)];
    let entry = d.entry("grad_input_relu_pool_finishing", "grad_input_relu_pool_finishing_grouped");
    d.dispatch(entry, &p, &b, d.groups())?;
    Ok([dx, dw, db])
}

impl Tensor {
    /// `avg_pool2d(relu(batch_norm(self)), 2)`: a ResNet stem's last norm and its pool, or a
    /// stride-2 block's middle norm and its pool. In train mode with fusion on, on maps with H
    /// even and W a multiple of 4, in the norm's own passes (relu(bn(x)) is never stored, the
    /// backward reads the pooled gradient); otherwise [`Tensor::batch_norm_act`] then
    /// [`Tensor::avg_pool2d`] (the reference).
    pub fn batch_norm_relu_avg_pool2(&self, norm: NormParams, opts: BatchNormOptions) -> Result<Tensor> {
        let kernel = BatchNormKernel::for_gpu(self.gpu());
        if super::fusion::enabled() && pool_fuses(self, &opts, kernel) {
            return self.batch_norm_relu_pool_fused(norm, opts, kernel);
        }
        self.batch_norm_act(norm.weight, norm.bias, norm.running, opts, None, true)?.avg_pool2d(2)
    }

    /// The pooling passes of [`Tensor::batch_norm_relu_avg_pool2`] on a chosen reduction
    /// variant, whatever `fusion::enabled()` says (for tests and benchmarks); an error where
    /// they cannot run.
    pub fn batch_norm_relu_pool_fused(
        &self,
        norm: NormParams,
        opts: BatchNormOptions,
        kernel: BatchNormKernel,
    ) -> Result<Tensor> {
        let (out, stats) = relu_pool_forward_raw(self, &norm, &opts, kernel)?;
        let (x, w) = (self.clone(), norm.weight.clone());
        Ok(out.record(
            "batch_norm_relu_pool",
            &[self, norm.weight, norm.bias],
            Box::new(move |gp, needs| {
                let grads = relu_pool_backward_raw(&x, gp, &w, &stats, &opts, kernel)?;
                Ok(grads.into_iter().zip(needs).map(|(g, &need)| need.then_some(g)).collect())
            }),
        ))
    }

    /// `relu(batch_norm(self) + batch_norm(x2))` with two norms of one shape: a ResNet block's
    /// last norm and its downsample branch's. In train mode with both running statistics to
    /// update and fusion on, two passes each way for both norms (the branch's output is never
    /// stored, and one backward pass writes both input gradients); otherwise the composition
    /// of two [`Tensor::batch_norm_act`] (the reference).
    pub fn batch_norm_sum_relu(
        &self,
        first: NormParams,
        x2: &Tensor,
        second: NormParams,
        opts: BatchNormOptions,
    ) -> Result<Tensor> {
        if super::fusion::enabled() && pair_fuses(self.gpu(), &first, &second, &opts) {
            let kernel = BatchNormKernel::for_gpu(self.gpu());
            return self.batch_norm_pair_fused(first, x2, second, opts, kernel);
        }
        let branch = x2.batch_norm_act(second.weight, second.bias, second.running, opts, None, false)?;
        self.batch_norm_act(first.weight, first.bias, first.running, opts, Some(&branch), true)
    }

    /// The fused pair of [`Tensor::batch_norm_sum_relu`] on a chosen reduction variant, whatever
    /// `fusion::enabled()` says (for tests and benchmarks); an error where it cannot run (eval
    /// mode, a norm without running statistics, too few storage buffers).
    pub fn batch_norm_pair_fused(
        &self,
        first: NormParams,
        x2: &Tensor,
        second: NormParams,
        opts: BatchNormOptions,
        kernel: BatchNormKernel,
    ) -> Result<Tensor> {
        let (out, stats) = pair_forward_raw(self, &first, x2, &second, &opts, kernel)?;
        let (x, x2c) = (self.clone(), x2.clone());
        let inputs = [self, first.weight, first.bias, x2, second.weight, second.bias];
        Ok(out.record(
            "batch_norm_pair",
            &inputs,
            Box::new(move |gy, needs| {
                let grads = pair_backward_raw(&x, &x2c, gy, &stats, &opts, kernel)?;
                Ok(grads.into_iter().zip(needs).map(|(g, &need)| need.then_some(g)).collect())
            }),
        ))
    }

    /// Batch normalisation of this [N, C, ...] tensor over all but the channel dimension, as
    /// PyTorch's `batch_norm`: y = (x - mean) / sqrt(var + eps) * weight + bias.
    ///
    /// In train mode mean and var are the batch's (biased variance), and `running` = (mean, var),
    /// when given, is updated in place with `momentum` and the unbiased variance. In eval mode
    /// `running` is required and used. The running tensors are buffers: never on the tape.
    pub fn batch_norm(
        &self,
        weight: &Tensor,
        bias: &Tensor,
        running: Option<(&Tensor, &Tensor)>,
        opts: BatchNormOptions,
    ) -> Result<Tensor> {
        self.batch_norm_with(weight, bias, running, opts, BatchNormKernel::for_gpu(self.gpu()))
    }

    /// As [`Tensor::batch_norm`] on a chosen reduction variant (for benchmarks and tests).
    pub fn batch_norm_with(
        &self,
        weight: &Tensor,
        bias: &Tensor,
        running: Option<(&Tensor, &Tensor)>,
        opts: BatchNormOptions,
        kernel: BatchNormKernel,
    ) -> Result<Tensor> {
        self.batch_norm_fused(weight, bias, running, opts, kernel, None, false)
    }

    /// `relu(batch_norm(x) + residual)` (each part optional) in the normalising pass itself,
    /// with a backward that applies the ReLU's mask inside its passes: as many dispatches as a
    /// plain batchnorm, where the composition takes two more each way. A ResNet's
    /// conv-BN-ReLU and its block's last BN + shortcut + ReLU. With `fusion::enabled()` off,
    /// the composition of single ops instead (the reference).
    pub fn batch_norm_act(
        &self,
        weight: &Tensor,
        bias: &Tensor,
        running: Option<(&Tensor, &Tensor)>,
        opts: BatchNormOptions,
        residual: Option<&Tensor>,
        relu: bool,
    ) -> Result<Tensor> {
        let kernel = BatchNormKernel::for_gpu(self.gpu());
        if super::fusion::enabled() {
            return self.batch_norm_fused(weight, bias, running, opts, kernel, residual, relu);
        }
        let mut y = self.batch_norm_with(weight, bias, running, opts, kernel)?;
        if let Some(r) = residual {
            y = y.add(r)?;
        }
        if relu { y.relu() } else { Ok(y) }
    }

    /// [`Tensor::batch_norm_act`] with one norm's [`NormParams`]: in the fused passes, a
    /// train-mode norm combines the `moments` the convolution that wrote this input left
    /// ([`Tensor::conv2d_moments`]) instead of reading the input once more for its statistics.
    pub fn batch_norm_params_act(
        &self,
        norm: NormParams,
        opts: BatchNormOptions,
        residual: Option<&Tensor>,
        relu: bool,
    ) -> Result<Tensor> {
        if super::fusion::enabled() {
            let kernel = BatchNormKernel::for_gpu(self.gpu());
            return self.norm_act_fused(norm, opts, kernel, residual, relu);
        }
        self.batch_norm_act(norm.weight, norm.bias, norm.running, opts, residual, relu)
    }

    /// The fused kernels of [`Tensor::batch_norm_act`] on a chosen reduction variant, whatever
    /// `fusion::enabled()` says (for tests and benchmarks).
    #[allow(clippy::too_many_arguments)]
    pub fn batch_norm_fused(
        &self,
        weight: &Tensor,
        bias: &Tensor,
        running: Option<(&Tensor, &Tensor)>,
        opts: BatchNormOptions,
        kernel: BatchNormKernel,
        residual: Option<&Tensor>,
        relu: bool,
    ) -> Result<Tensor> {
        let norm = NormParams { weight, bias, running, moments: None };
        self.norm_act_fused(norm, opts, kernel, residual, relu)
    }

    /// [`Tensor::batch_norm_fused`] with one norm's [`NormParams`], moments included.
    pub fn norm_act_fused(
        &self,
        norm: NormParams,
        opts: BatchNormOptions,
        kernel: BatchNormKernel,
        residual: Option<&Tensor>,
        relu: bool,
    ) -> Result<Tensor> {
        let NormParams { weight, bias, running, moments } = norm;
        let (out, stats) = forward_raw(self, weight, bias, running, &opts, kernel, residual, relu, moments)?;
        let epilogue = Epilogue { residual: residual.is_some(), relu };
        let no_forward_residual = residual.is_none();
        let (x, w) = (self.clone(), weight.clone());
        // The ReLU's mask comes from the output (detached: no cycle through its own node).
        let y = relu.then(|| out.detach());
        let mut inputs = vec![self, weight, bias];
        inputs.extend(residual);
        Ok(out.record(
            "batch_norm",
            &inputs,
            Box::new(move |gy, needs| {
                let want_residual = needs.get(3).copied().unwrap_or(false);
                let epilogue = Epilogue { residual: want_residual, ..epilogue };
                let g = backward_raw(
                    &x,
                    gy,
                    &w,
                    &stats,
                    &opts,
                    kernel,
                    epilogue,
                    y.as_ref(),
                    no_forward_residual,
                    needs[0],
                    needs[1] || needs[2],
                )?;
                let mut grads = vec![g.dx, g.dweight.filter(|_| needs[1]), g.dbias.filter(|_| needs[2])];
                if needs.len() > 3 {
                    grads.push(g.dresidual);
                }
                Ok(grads)
            }),
        ))
    }
}

/// Plain-CPU references (f64 accumulation) for x viewed as [N, C, HW].
pub mod cpu {
    /// Per-channel mean and biased variance.
    pub fn moments(x: &[f32], n: usize, c: usize, hw: usize) -> (Vec<f64>, Vec<f64>) {
        let m = (n * hw) as f64;
        let mut mean = vec![0.0; c];
        let mut var = vec![0.0; c];
        for ch in 0..c {
            let vals = (0..n).flat_map(|b| (0..hw).map(move |i| (b * c + ch) * hw + i));
            let mu = vals.clone().map(|k| x[k] as f64).sum::<f64>() / m;
            var[ch] = vals.map(|k| (x[k] as f64 - mu).powi(2)).sum::<f64>() / m;
            mean[ch] = mu;
        }
        (mean, var)
    }

    /// y = (x - mean) / sqrt(var + eps) * weight + bias with the given per-channel statistics.
    #[allow(clippy::too_many_arguments)]
    pub fn normalize(
        x: &[f32],
        n: usize,
        c: usize,
        hw: usize,
        mean: &[f64],
        var: &[f64],
        weight: &[f32],
        bias: &[f32],
        eps: f32,
    ) -> Vec<f32> {
        let _ = n;
        x.iter()
            .enumerate()
            .map(|(k, &v)| {
                let ch = (k / hw) % c;
                ((v as f64 - mean[ch]) / (var[ch] + eps as f64).sqrt() * weight[ch] as f64 + bias[ch] as f64)
                    as f32
            })
            .collect()
    }

    /// PyTorch's running update: r = (1 - momentum) r + momentum * batch value, unbiased variance.
    pub fn running_update(
        running_mean: &mut [f32],
        running_var: &mut [f32],
        mean: &[f64],
        var_biased: &[f64],
        count: usize,
        momentum: f32,
    ) {
        let m = momentum as f64;
        let unbias = count as f64 / (count as f64 - 1.0);
        for ch in 0..running_mean.len() {
            running_mean[ch] = ((1.0 - m) * running_mean[ch] as f64 + m * mean[ch]) as f32;
            running_var[ch] = ((1.0 - m) * running_var[ch] as f64 + m * var_biased[ch] * unbias) as f32;
        }
    }

    /// (dx, dweight, dbias) given the statistics used in the forward; `training` says whether
    /// they were the batch's (so depend on x).
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        x: &[f32],
        gy: &[f32],
        n: usize,
        c: usize,
        hw: usize,
        mean: &[f64],
        var: &[f64],
        weight: &[f32],
        eps: f32,
        training: bool,
    ) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let m = (n * hw) as f64;
        let mut dx = vec![0.0; x.len()];
        let (mut dw, mut db) = (vec![0.0; c], vec![0.0; c]);
        for ch in 0..c {
            let idx: Vec<usize> = (0..n).flat_map(|b| (0..hw).map(move |i| (b * c + ch) * hw + i)).collect();
            let invstd = 1.0 / (var[ch] + eps as f64).sqrt();
            let xhat = |k: usize| (x[k] as f64 - mean[ch]) * invstd;
            let sum_g: f64 = idx.iter().map(|&k| gy[k] as f64).sum();
            let sum_gx: f64 = idx.iter().map(|&k| gy[k] as f64 * xhat(k)).sum();
            let g = weight[ch] as f64 * invstd;
            for &k in &idx {
                dx[k] = if training {
                    (g * (gy[k] as f64 - sum_g / m - xhat(k) * sum_gx / m)) as f32
                } else {
                    (g * gy[k] as f64) as f32
                };
            }
            dw[ch] = sum_gx as f32;
            db[ch] = sum_g as f32;
        }
        (dx, dw, db)
    }
}
