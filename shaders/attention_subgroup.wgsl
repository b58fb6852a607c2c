// @ENABLE
// Fused attention for CPU adapters with fixed-width subgroups (lavapipe): the same maths and
// layout as shaders/attention.wgsl (read its header), shaped for a driver that runs one
// subgroup as one SIMD vector and pays several cycles per float per lane for every storage
// load, while register shuffles are cheap.
//
// A workgroup is one subgroup of LANES lanes and owns OWN = 4 * LANES * GROUPS rows (queries in
// the forward and dQ passes, keys in the dK/dV pass); each lane holds 4 * GROUPS of them,
// transposed: one vec4 per head-dimension column c holds column c of 4 rows. The other side is
// streamed LANES rows at a time: each lane loads one whole row, and subgroupBroadcast hands each
// value to every lane, where it feeds one vec4 FMA per group. So every float loaded from memory
// serves 4 * LANES * GROUPS rows, and the softmax of an owned row never leaves its lane.
//
// This file is a template: src/ops/attention/subgroup.rs writes the straight-line body of one
// entry point at its `@...` marker (unrolled over the head dimension and the lanes, so that every
// value is a named register and every broadcast takes a literal lane) and sets the constants and
// the row element type (vec4 when the head dimension is a multiple of 4). As it stands it is
// valid WGSL that computes nothing. The f16 variants store q, k, v, o and their gradients as
// f16 rows (S = f16) and convert each load to f32: every register, broadcast and sum is f32.
const LANES: u32 = 8u;
const OWN: u32 = 32u; // 4 * LANES * GROUPS
alias S = f32;
// @part attention_params

alias Row = vec4<f32>; // a row of q, k, v and their gradients: f32 when d is not a multiple of 4
// @part attention_rows

// Every lane stays active to the end of each entry point: subgroupBroadcast needs all of them.

@compute @workgroup_size(LANES, 1, 1)
fn attention_forward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let head = wg.y + wg.z * p.ny;
    if (head >= p.bh) {
        return; // the whole subgroup leaves together
    }
    // @FORWARD
}

@compute @workgroup_size(LANES, 1, 1)
fn attention_backward_q(@builtin(workgroup_id) wg: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let head = wg.y + wg.z * p.ny;
    if (head >= p.bh) {
        return;
    }
    // @BACKWARD_Q
}

@compute @workgroup_size(LANES, 1, 1)
fn attention_backward_kv(@builtin(workgroup_id) wg: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let head = wg.y + wg.z * p.ny;
    if (head >= p.bh) {
        return;
    }
    // @BACKWARD_KV
}
