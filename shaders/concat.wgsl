// @ENABLE
// Block copy between two tensors viewed as [outer, *, inner]: for every outer index o,
// dst[o * dst_stride + dst_off + r] = src[o * src_stride + src_off + r] for r < block.
// `cat` copies each input into its slice of the output; `narrow` (and cat's backward) copies a
// slice out. The outer index comes from the grid's y and z axes (no division per element); x
// strides over the block. Elements are S: f16 in the f16 variant (src/ops/concat.rs), copied
// bit for bit.

alias S = f32;

struct Params {
    block: u32,
    src_stride: u32,
    src_off: u32,
    dst_stride: u32,
    dst_off: u32,
    outer: u32,
    gy: u32, // workgroups along y: o = wg.y + wg.z * gy
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> src: array<S>;
@group(0) @binding(2) var<storage, read_write> dst: array<S>;

@compute @workgroup_size(256)
fn copy_block(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) groups: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let o = wg.y + wg.z * p.gy;
    if (o >= p.outer) {
        return;
    }
    let s = o * p.src_stride + p.src_off;
    let d = o * p.dst_stride + p.dst_off;
    for (var r = wg.x * 256u + lid; r < p.block; r = r + groups.x * 256u) {
        dst[d + r] = src[s + r];
    }
}
