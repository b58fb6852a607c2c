//! The optimizer's multi-tensor path: Adam over groups of parameter tensors, one dispatch per
//! group (shaders/optim_group.wgsl). A model of a hundred tensors takes a dozen dispatches where
//! the per-tensor path takes a hundred; the arithmetic is the per-tensor kernel's, in the same
//! order. (The loss scaler's non-finite check groups its gradients itself, in shaders/optim.wgsl.)
//!
//! Each tensor of a group has four bindings of its own (weight, gradient, two moments), so the
//! group size follows the adapter's storage-buffer limit: up to [`MAX_SLOTS`], at least 1.

use crate::error::Result;
use crate::gpu::{Binding, Gpu, ShaderSource, Template};
use crate::ops::shader;
use crate::tensor::Tensor;

/// The most tensors one dispatch updates.
pub const MAX_SLOTS: usize = 8;
/// Tensors of this many elements or more get a dispatch of their own: the launch is cheap
/// beside their update, and the one-slot program runs at the per-tensor kernel's speed, where
/// the slot `switch` costs a CPU adapter about 3x on the same elements (lavapipe: the tiny
/// model's token embedding in a group took its optimizer from 23 to 68 ms a step).
pub const GROUPED_BELOW: usize = 1 << 14;
/// Storage bindings before the slots' (gradient factor, scaler state).
const SHARED_BUFFERS: u32 = 2;
const WG: usize = 256;

/// Tensors per group on `gpu`: as many as its storage-buffer limit binds, up to [`MAX_SLOTS`].
pub fn slots_for(gpu: &Gpu) -> usize {
    let limit = gpu.limits().max_storage_buffers_per_shader_stage;
    ((limit.saturating_sub(SHARED_BUFFERS) / 4) as usize).clamp(1, MAX_SLOTS)
}

#[repr(C)]
#[derive(Clone, Copy, Default, bytemuck::Pod, bytemuck::Zeroable)]
struct Slot {
    n: u32,
    first: u32,
    _pad0: [u32; 2],
    lr: f32,
    weight_decay: f32,
    _pad1: [u32; 2],
}

#[repr(C)]
#[derive(Clone, Copy, Default, bytemuck::Pod, bytemuck::Zeroable)]
struct Header {
    gx: u32,
    decoupled: u32,
    _pad0: [u32; 2],
    beta1: f32,
    beta2: f32,
    eps: f32,
    bias_correction1: f32,
    bias_correction2_sqrt: f32,
    _pad1: [u32; 3],
}

/// What every tensor of a step shares.
#[derive(Clone, Copy)]
pub(crate) struct Shared {
    pub decoupled: bool,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    pub bias_correction1: f32,
    pub bias_correction2_sqrt: f32,
}

/// One tensor of a group: its weight, gradient, moments, learning rate and weight decay.
pub(crate) struct Member<'a> {
    pub param: &'a Tensor,
    pub grad: &'a Tensor,
    pub exp_avg: &'a Tensor,
    pub exp_avg_sq: &'a Tensor,
    pub lr: f32,
    pub weight_decay: f32,
}

/// Which of the template's entry points a dispatch runs, and the shared buffer it reads.
#[derive(Clone, Copy)]
pub(crate) enum Pass<'a> {
    /// Unscaled Adam, every gradient times `grad_scale` [1] (the clipping coefficient, or 1).
    Adam { grad_scale: &'a Tensor },
    /// Adam under loss scaling, reading the scaler's step fields.
    AdamScaled { scaler: &'a Tensor },
}

fn key(slots: usize) -> String {
    format!("optim_group[{slots}]")
}

/// shaders/optim_group.wgsl for `slots` tensors.
fn source(slots: usize) -> ShaderSource {
    let base = shader("optim_group");
    let region = |name: &str| -> String {
        let code = &base.code;
        let begin = code.find(&format!("// @{name}_BEGIN")).expect("a template region");
        let begin = code[begin..].find('\n').map_or(begin, |n| begin + n + 1);
        let end = code.find(&format!("// @{name}_END")).expect("a template region");
        let end = code[..end].rfind('\n').map_or(end, |n| n + 1);
        code[begin..end].to_string()
    };
    let (bindings, cases) = (region("BINDINGS"), region("CASES"));
    let mut all_bindings = String::new();
    let mut all_cases = String::new();
    for j in 0..slots {
        let mut b = bindings.clone();
        for k in (0..4u32).rev() {
            let slot = SHARED_BUFFERS + 1 + k;
            b = b.replace(&format!("@binding({slot})"), &format!("@binding({})", slot + 4 * j as u32));
        }
        all_bindings += &b.replace("_0:", &format!("_{j}:"));
        let rename = |s: &str| s.replace("_0[", &format!("_{j}[")).replace("case 0u", &format!("case {j}u"));
        all_cases += &rename(&cases);
    }
    Template::new(base, key(slots))
        .set_u32("SLOTS", slots as u32)
        .fill("BINDINGS", all_bindings)
        .fill("CASES", all_cases)
        .build()
}

const VEC4_KEY: &str = "optim_group[vec4]";

/// The one-slot program on vec4 elements.
fn vec4_source() -> ShaderSource {
    Template::new(shader("optim_group"), VEC4_KEY).set("V", "vec4<f32>").build()
}

/// Every generated group program (for shader validation tests).
pub fn all_variants() -> Vec<ShaderSource> {
    let mut out: Vec<_> = (2..=MAX_SLOTS).map(source).collect();
    out.push(vec4_source());
    out
}

/// One dispatch of `pass` over `members` (at most [`slots_for`] of them).
pub(crate) fn dispatch(gpu: &Gpu, pass: Pass<'_>, shared: Shared, members: &[&Member<'_>]) -> Result<()> {
    let slots = members.len();
    if slots == 0 {
        return Ok(());
    }
    // A tensor of its own whose length is a multiple of 4 runs on vec4 elements (on lavapipe the
    // tiny model's token embedding, 3.2 M weights, 1.9x faster); the slot then counts vec4s.
    let vw = if slots == 1 && members[0].param.numel().is_multiple_of(4) { 4 } else { 1 };
    let mut table = vec![Slot::default(); slots];
    let mut first = 0usize;
    for (slot, m) in table.iter_mut().zip(members) {
        let n = m.param.numel() / vw;
        *slot = Slot {
            n: n as u32,
            first: first as u32,
            lr: m.lr,
            weight_decay: m.weight_decay,
            ..Slot::default()
        };
        first += n.div_ceil(WG);
    }
    let groups = crate::gpu::grid_1d(first * WG, WG as u32);
    let header = Header {
        gx: groups[0],
        decoupled: shared.decoupled as u32,
        beta1: shared.beta1,
        beta2: shared.beta2,
        eps: shared.eps,
        bias_correction1: shared.bias_correction1,
        bias_correction2_sqrt: shared.bias_correction2_sqrt,
        ..Header::default()
    };
    let mut uniform = bytemuck::bytes_of(&header).to_vec();
    uniform.extend_from_slice(bytemuck::cast_slice(&table));
    let (entry, shared_binding) = match pass {
        Pass::Adam { grad_scale } => ("adam_group", grad_scale.bind(1)),
        Pass::AdamScaled { scaler } => ("adam_group_scaled", scaler.bind(2)),
    };
    let mut bindings: Vec<Binding<'_>> = vec![shared_binding];
    for (j, m) in members.iter().enumerate() {
        let base = SHARED_BUFFERS + 1 + 4 * j as u32;
        bindings.extend([
            m.param.bind(base),
            m.grad.bind(base + 1),
            m.exp_avg.bind(base + 2),
            m.exp_avg_sq.bind(base + 3),
        ]);
    }
    let kernel = if vw == 4 {
        gpu.generated_kernel(VEC4_KEY, entry, vec4_source)?
    } else if slots == 1 {
        gpu.kernel(shader("optim_group"), entry)?
    } else {
        gpu.generated_kernel(&key(slots), entry, || source(slots))?
    };
    gpu.dispatch(&kernel, &uniform, &bindings, groups)
}
