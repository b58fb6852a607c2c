// @ENABLE
// Average pooling with kernel = stride = k over [planes = N*C, H, W] (CLIP's anti-aliased
// downsampling), floor mode: trailing rows and columns that do not fill a window are dropped,
// and their input gradient is zero.
//
// One thread per output window. A workgroup's 64 lanes cover 2^row_log2 windows of one output
// row and as many consecutive output rows (counted across planes) as that leaves, so the small
// maps of a ResNet's last stages (2x2 outputs) fill whole workgroups instead of a lane or two
// each, and no lane divides: the row and the window come from shifts and masks. The backward
// writes each window's k*k input gradients (windows do not overlap); the launcher zeroes the input
// gradient first when H or W is not a multiple of k, so the dropped edge gets zeros.

struct Params {
    planes: u32,
    h: u32,
    w: u32,
    oh: u32,
    ow: u32,
    k: u32,
    gy: u32,       // row groups along y: group = wg.y + wg.z * gy
    scale: f32,    // 1 / (k * k)
    row_log2: u32, // lanes per output row, log2: the row's windows (or pairs) rounded up, at most 64
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

// Storage of src and dst: f16 in the f16 variant; the window sums stay f32.
alias S = f32;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> src: array<S>;
@group(0) @binding(2) var<storage, read_write> dst: array<S>;
// The same tensors seen four (inputs) and two (outputs) elements at a time, for `avgpool2_*`.
@group(0) @binding(3) var<storage, read> src4: array<vec4<S>>;
@group(0) @binding(4) var<storage, read_write> dst2: array<vec2<S>>;
@group(0) @binding(5) var<storage, read> src2: array<vec2<S>>;
@group(0) @binding(6) var<storage, read_write> dst4: array<vec4<S>>;

// This lane's output row r (flat over planes x OH) and its place j in that row (the window, or
// the pair of windows), with `ok` false past the last row or the row's `per_row` entries.
struct Spot {
    ok: bool,
    r: u32,
    j: u32,
}

fn spot(wg: vec3<u32>, lid: u32, per_row: u32) -> Spot {
    let r = (wg.y + wg.z * p.gy) * (64u >> p.row_log2) + (lid >> p.row_log2);
    let j = (wg.x << p.row_log2) + (lid & ((1u << p.row_log2) - 1u));
    return Spot(r < p.planes * p.oh && j < per_row, r, j);
}

// The input row (flat over planes x H) of output row r's top inputs: r * k when H is whole
// windows (no division), else past the plane's dropped bottom rows.
fn input_row(r: u32) -> u32 {
    if (p.h == p.k * p.oh) {
        return r * p.k;
    }
    let plane = r / p.oh;
    return plane * p.h + (r - plane * p.oh) * p.k;
}

struct Window {
    ok: bool,
    out: u32, // output index
    at: u32,  // index of the window's top-left input
}

fn window(wg: vec3<u32>, lid: u32) -> Window {
    let s = spot(wg, lid, p.ow);
    return Window(s.ok, s.r * p.ow + s.j, input_row(s.r) * p.w + s.j * p.k);
}

@compute @workgroup_size(64)
fn avgpool_forward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let win = window(wg, lid);
    if (!win.ok) {
        return;
    }
    var acc = 0.0;
    for (var a = 0u; a < p.k; a = a + 1u) {
        let row = win.at + a * p.w;
        for (var b = 0u; b < p.k; b = b + 1u) {
            acc = acc + f32(src[row + b]);
        }
    }
    dst[win.out] = S(acc * p.scale);
}

// src = dY [planes, oh, ow], dst = dX [planes, h, w].
@compute @workgroup_size(64)
fn avgpool_backward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let win = window(wg, lid);
    if (!win.ok) {
        return;
    }
    let g = S(f32(src[win.out]) * p.scale);
    for (var a = 0u; a < p.k; a = a + 1u) {
        let row = win.at + a * p.w;
        for (var b = 0u; b < p.k; b = b + 1u) {
            dst[row + b] = g;
        }
    }
}

// k = 2 with W a multiple of 4 (every 2x2 pool of CLIP's ResNets but the 14x14 one): one thread
// per pair of neighbouring windows, which read one vec4 from each of their two input rows and
// write one vec2, so a lane moves 16 bytes per load where the kernels above move 4. Sums in
// the same order as `avgpool_forward`'s.
struct Pair {
    ok: bool,
    out: u32, // vec2 index of the two outputs
    at: u32,  // vec4 index of the top row's four inputs; the bottom row's is at + w / 4
}

fn pair(wg: vec3<u32>, lid: u32) -> Pair {
    let per_row = p.ow / 2u;
    let s = spot(wg, lid, per_row);
    return Pair(s.ok, s.r * per_row + s.j, input_row(s.r) * (p.w / 4u) + s.j);
}

@compute @workgroup_size(64)
fn avgpool2_forward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let q = pair(wg, lid);
    if (!q.ok) {
        return;
    }
    let t = vec4<f32>(src4[q.at]);
    let b = vec4<f32>(src4[q.at + p.w / 4u]);
    let sums = vec2<f32>(((t.x + t.y) + b.x) + b.y, ((t.z + t.w) + b.z) + b.w);
    dst2[q.out] = vec2<S>(sums * p.scale);
}

// src2 = dY [planes, oh, ow / 2] as pairs, dst4 = dX [planes, h, w / 4] as fours.
@compute @workgroup_size(64)
fn avgpool2_backward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let q = pair(wg, lid);
    if (!q.ok) {
        return;
    }
    let g = vec2<S>(vec2<f32>(src2[q.out]) * p.scale);
    let four = vec4<S>(g.x, g.x, g.y, g.y);
    dst4[q.at] = four;
    dst4[q.at + p.w / 4u] = four;
}
