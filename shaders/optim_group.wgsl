// Adam/AdamW over a group of parameter tensors in one dispatch (the optimizer's multi-tensor
// path): the same arithmetic as shaders/optim.wgsl's `adam_update`, in the same order, for up to
// SLOTS tensors, each with its own length, learning rate and weight decay.
//
// Each slot's tensors have bindings of their own (WGSL cannot index bindings), so a workgroup
// finds its slot from the first workgroup of each slot and then one uniform `switch` picks the
// slot's arrays. Workgroups never straddle two tensors.
//
// This file is a template: src/train/optim.rs sets SLOTS and repeats the slot-0 bindings and the
// slot-0 case for every slot (`_0` renamed, binding numbers shifted by 4 per slot). As it stands
// it is the one-slot program. The one-slot program also comes vectorised (V = vec4<f32>, the
// slot's n and threads counting vec4s) for a tensor whose length is a multiple of 4: the same
// arithmetic on four elements per load and store.

const SLOTS: u32 = 1u;
const WG: u32 = 256u;
alias V = f32;  // one element of the slots' arrays

struct Slot {
    n: u32,
    first: u32,      // the slot's first workgroup
    _pad0: u32,
    _pad1: u32,
    lr: f32,
    weight_decay: f32,
    _pad2: u32,
    _pad3: u32,
}

struct Params {
    gx: u32,         // workgroups along x: workgroup = wg.x + wg.y * gx
    decoupled: u32,  // 1: AdamW (decay the weight), 0: Adam with L2 added to the gradient
    _pad0: u32,
    _pad1: u32,
    beta1: f32,
    beta2: f32,
    eps: f32,
    bias_correction1: f32,      // 1 - beta1^t (unscaled steps)
    bias_correction2_sqrt: f32, // sqrt(1 - beta2^t) (unscaled steps)
    _pad2: u32,
    _pad3: u32,
    _pad4: u32,
    slot: array<Slot, SLOTS>,
}

// shaders/optim.wgsl's `Scaler`.
struct Scaler {
    scale: f32,
    good_steps: u32,
    skipped: u32,
    applied: u32,
    mult: f32,
    bc1: f32,
    bc2_sqrt: f32,
    skip: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> grad_scale: array<f32>;
@group(0) @binding(2) var<storage, read> scaler_step: Scaler;
// @BINDINGS_BEGIN
@group(0) @binding(3) var<storage, read_write> param_0: array<V>;
@group(0) @binding(4) var<storage, read> grad_0: array<V>;
@group(0) @binding(5) var<storage, read_write> exp_avg_0: array<V>;
@group(0) @binding(6) var<storage, read_write> exp_avg_sq_0: array<V>;
// @BINDINGS_END

// Where a workgroup works: its slot and the element of this thread in that slot's tensors.
struct At {
    slot: u32,
    i: u32,
    ok: bool,
}

fn at(wg: vec3<u32>, lid: u32) -> At {
    let w = wg.x + wg.y * p.gx;
    var j = 0u;
    for (var k = 1u; k < SLOTS; k = k + 1u) {
        if (w >= p.slot[k].first) {
            j = k;
        }
    }
    let i = (w - p.slot[j].first) * WG + lid;
    return At(j, i, i < p.slot[j].n);
}

struct Updated {
    w: V,
    m: V,
    v: V,
}

// Adam's moments and weight from the gradient g (already multiplied by its factor), for the
// slot's arrays. The order of operations is optim.wgsl's.
fn adam(w_in: V, g_in: V, m_in: V, v_in: V, lr: f32, weight_decay: f32, bc1: f32, bc2_sqrt: f32) -> Updated {
    var w = w_in;
    var g = g_in;
    if (p.decoupled == 1u) {
        w = w * (1.0 - lr * weight_decay);
    } else {
        g = g + weight_decay * w;
    }
    let m = m_in + (g - m_in) * (1.0 - p.beta1);
    let v = v_in * p.beta2 + (1.0 - p.beta2) * g * g;
    let denom = sqrt(v) / bc2_sqrt + p.eps;
    return Updated(w - (lr / bc1) * (m / denom), m, v);
}

// One slot's update: the gradient times `mult`, at the given bias corrections.
fn slot_update(a: At, mult: f32, bc1: f32, bc2_sqrt: f32) {
    let s = p.slot[a.slot];
    switch a.slot {
        // @CASES_BEGIN
        case 0u: {
            let r = adam(param_0[a.i], grad_0[a.i] * mult, exp_avg_0[a.i], exp_avg_sq_0[a.i], s.lr, s.weight_decay, bc1, bc2_sqrt);
            param_0[a.i] = r.w;
            exp_avg_0[a.i] = r.m;
            exp_avg_sq_0[a.i] = r.v;
        }
        // @CASES_END
        default: {}
    }
}

// Unscaled: every gradient times the clipping coefficient (1 without clipping).
@compute @workgroup_size(WG)
fn adam_group(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let a = at(wg, lid);
    if (!a.ok) { return; }
    slot_update(a, grad_scale[0], p.bias_correction1, p.bias_correction2_sqrt);
}

// Under loss scaling: the factor and bias corrections scaler_update left, nothing on a skip.
@compute @workgroup_size(WG)
fn adam_group_scaled(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let a = at(wg, lid);
    if (!a.ok || scaler_step.skip != 0u) { return; }
    slot_update(a, scaler_step.mult, scaler_step.bc1, scaler_step.bc2_sqrt);
}
