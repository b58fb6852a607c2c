// C = alpha * sum over a run of images of A[i] B[i]^T, with A[i] [M, K] and B[i] [N, K] both
// contiguous along K, for a C of few rows and columns: a 1x1 convolution's weight gradient over
// a small ResNet's 4-32 channels, dW = sum over images of dY[n] X[n]^T. For CPU adapters with
// subgroups (lavapipe); one workgroup is one subgroup.
//
// Why this shape: the subgroup matmul (matmul_subgroup.wgsl) spreads C's columns over its lanes,
// four a lane, so an 8x8 C leaves 14 of 16 lanes loading and multiplying padding every K step,
// and on lavapipe the loads are what costs. Here the lanes split the reduction instead: lane j of
// lane group g takes the vec4 positions j, j + LK, ... of images g, g + G, ... of the run (LK * G =
// LANES, LK fitted to an image's K / 4 so that small maps keep every lane busy), loads its vec4 of
// each of the block's rows of A and B once, and adds their dot products into every cell of the
// block. One subgroupAdd per cell ends the workgroup. Each float of A and B is loaded once per
// block of C, and no lane loads padding except the clamped rows of a block past C's edge.
//
// This file is a template: src/ops/matmul/sum_small.rs writes the straight-line code at the
// three `@...` markers (the block's row offsets and accumulators, one step of loads and dot
// products, the sums and stores) and the constants below for each block. As it stands it is
// valid WGSL that computes nothing.
const LANES: u32 = 8u;
const ROWS: u32 = 4u;  // rows of C a workgroup sums
const COLS: u32 = 4u;  // columns of C a workgroup sums

// Mirrored by `Params` in src/ops/matmul/sum_small.rs.
struct Params {
    m: u32,
    n: u32,
    k4: u32,       // K / 4: vec4s in a row of A or B
    batch_a: u32,  // vec4s between consecutive A matrices
    batch_b: u32,
    images: u32,   // images one workgroup z sums (the last run may have fewer)
    batch: u32,
    lk: u32,       // lanes along K, a power of two dividing LANES; LANES / lk lane groups
    alpha: f32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> b: array<vec4<f32>>;
// [runs, M, N]: run z's partial sum (src/ops/matmul adds the runs after).
@group(0) @binding(3) var<storage, read_write> c: array<f32>;

@compute @workgroup_size(LANES, 1, 1)
fn matmul_sum_small(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(subgroup_invocation_id) lane: u32,
) {
    let row0 = wg.y * ROWS;
    let col0 = wg.x * COLS;
    let groups = LANES / p.lk;
    let j = lane % p.lk;
    let g = lane / p.lk;
    let img0 = wg.z * p.images;
    let img_end = min(img0 + p.images, p.batch);
    // @DECLARE
    // Both loops' bounds are the same for every lane (the subgroupAdds after them need all
    // lanes): a lane past its run's last image or its row's end loads a clamped vec4 of B and
    // multiplies zeros instead.
    for (var i = img0; i < img_end; i = i + groups) {
        let img = min(i + g, img_end - 1u);
        let live_img = i + g < img_end;
        for (var k0 = 0u; k0 < p.k4; k0 = k0 + p.lk) {
            let live = live_img && k0 + j < p.k4;
            let kk = min(k0 + j, p.k4 - 1u);
            let ao = img * p.batch_a + kk;
            let bo = img * p.batch_b + kk;
            // @STEP
        }
    }
    // @STORE
}
