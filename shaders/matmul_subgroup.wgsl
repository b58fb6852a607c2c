// @ENABLE
// Batched C = op(A) op(B) for CPU adapters with subgroups (lavapipe): one workgroup is exactly
// one subgroup, LANES invocations wide, which the driver runs as one SIMD vector.
//
// Why this shape: on lavapipe every storage load is a loop over the SIMD lanes, costing several
// cycles per float whether or not the lanes share an address, while FMAs are nearly free. So
// each float loaded must feed as many FMAs as possible. Each lane loads a different slice of
// op(A) (RA vec4s: rows x 4 k) and its own vec4 column groups of op(B); the A values are then
// shared across the subgroup with subgroupBroadcast (a register shuffle) instead of being loaded
// again by every lane. A workgroup computes (LANES*RA) rows x (4*LANES*NB) columns of C.
//
// This file is a template: src/ops/matmul/subgroup.rs writes the straight-line code at the
// three `@...` markers (accumulators, one K step of loads/broadcasts/FMAs, stores) and the
// constants below for each variant. As it stands it is valid WGSL that computes nothing.
const LANES: u32 = 8u;
const ROWS: u32 = 16u;        // LANES * RA
const COLS: u32 = 32u;        // 4 * LANES * NB

// @part matmul_params
// @part matmul_vec4

// @MOMENTS_BEGIN
// The output's moments (a 1x1 convolution's for the train-mode BatchNorm that follows; kept only
// by the programs generated with them): C's rows are its channels, one image's positions its
// columns, one image a grid z.
alias O = S;
// @part output_moments
// @MOMENTS_END

// @STORE4_BEGIN
// Four bounds-checked stores of one vec4 of C at (row, col .. col+4). Where N is a multiple of 4
// src/ops/matmul/subgroup.rs replaces this region with one vec4 store (lavapipe's per-lane store
// loop then runs once for the four floats, not four times: a small-K product of a small ResNet's
// 1x1 convolutions, 8x256x4 a workgroup, spent about 40% of its time in its stores).
fn store4(c_off: u32, row: u32, col: u32, v: vec4<f32>) {
    if (row >= p.m) {
        return;
    }
    let base = c_off + row * p.n;
    for (var u = 0u; u < 4u; u = u + 1u) {
        if (col + u < p.n) {
            write_c(base + col + u, col + u, v[u]);
        }
    }
}
// @STORE4_END

@compute @workgroup_size(LANES, 1, 1)
fn matmul(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(subgroup_invocation_id) lane: u32,
) {
    // Every lane stays active to the end: subgroupBroadcast needs all of them.
    let row0 = wg.y * ROWS;
    let col0 = wg.x * COLS + lane * 4u;
    let img0 = wg.z * p.images;
    let img_end = min(img0 + p.images, p.batch);
    let c_off = wg.z * p.batch_c;
    // @DECLARE
    for (var img = img0; img < img_end; img = img + 1u) {
        let a_off = img * p.batch_a;
        let b_off = img * p.batch_b;
        for (var k = 0u; k < p.k; k = k + 4u) {
            // @STEP
        }
    }
    // @STORE
}
