// @ENABLE
// Softmax over the last dimension of a tensor viewed as [rows, width], with an optional scale
// and causal mask (the "scaled masked softmax" of attention scores): y = softmax(scale * x + mask)
// where, when `causal_len` > 0, row r is query (r % causal_len) and columns past it are masked
// (y = 0 there).
//
// Two shapes of the same maths (see ops::rows::RowKernel): `softmax_*` runs one workgroup per
// row, its threads striding over the row and combining partial max/sum through workgroup
// memory (GPUs); `softmax_*_rows` runs one thread per row with no barriers or cross-lane
// traffic, which is what CPU adapters want (their lanes pay per lane for every load anyway).
// Tensors are stored as S (f16 in the f16 variant, src/ops/softmax.rs); the maths is f32.

const WG: u32 = 64u;
alias S = f32;

struct Params {
    rows: u32,
    width: u32,
    groups_x: u32,   // workgroups per grid row (rows may exceed one grid dimension)
    causal_len: u32, // 0: no mask; else query count of each [causal_len, width] block
    scale: f32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<S>;    // forward input
@group(0) @binding(2) var<storage, read> y_in: array<S>; // backward: the forward output
@group(0) @binding(3) var<storage, read> g: array<S>;    // backward: gradient of the output
@group(0) @binding(4) var<storage, read_write> out: array<S>;

// row_sum / row_max and their workgroup memory: shaders/row_reduce.wgsl, spliced in at the end.

// Columns [0, end) of the row take part; the rest are masked.
fn row_end(row: u32) -> u32 {
    if (p.causal_len == 0u) {
        return p.width;
    }
    return min(p.width, row % p.causal_len + 1u);
}

const ROWS_WG: u32 = 64u;

@compute @workgroup_size(ROWS_WG)
fn softmax_forward_rows(@builtin(global_invocation_id) gid: vec3<u32>) {
    let row = gid.x + gid.y * p.groups_x * ROWS_WG;
    if (row >= p.rows) {
        return;
    }
    let base = row * p.width;
    let end = row_end(row);
    // One pass for max and sum together (an online softmax): a load costs more than an exp on
    // the adapters that use this entry point.
    var m = -3.0e38;
    var s = 0.0;
    for (var i = 0u; i < end; i = i + 1u) {
        let v = p.scale * f32(x[base + i]);
        let mx = max(m, v);
        s = s * exp(m - mx) + exp(v - mx);
        m = mx;
    }
    let inv = 1.0 / s;
    for (var i = 0u; i < end; i = i + 1u) {
        out[base + i] = S(exp(p.scale * f32(x[base + i]) - m) * inv);
    }
    for (var i = end; i < p.width; i = i + 1u) {
        out[base + i] = S(0.0);
    }
}

@compute @workgroup_size(ROWS_WG)
fn softmax_backward_rows(@builtin(global_invocation_id) gid: vec3<u32>) {
    let row = gid.x + gid.y * p.groups_x * ROWS_WG;
    if (row >= p.rows) {
        return;
    }
    let base = row * p.width;
    var d = 0.0;
    for (var i = 0u; i < p.width; i = i + 1u) {
        d = d + f32(g[base + i]) * f32(y_in[base + i]);
    }
    for (var i = 0u; i < p.width; i = i + 1u) {
        let y = f32(y_in[base + i]);
        out[base + i] = S(p.scale * y * (f32(g[base + i]) - d));
    }
}

@compute @workgroup_size(WG)
fn softmax_forward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) tid: u32) {
    let row = wg.x + wg.y * p.groups_x;
    if (row >= p.rows) {
        return; // the whole workgroup leaves together
    }
    let base = row * p.width;
    let end = row_end(row);
    var m = -3.0e38;
    for (var i = tid; i < end; i = i + WG) {
        m = max(m, p.scale * f32(x[base + i]));
    }
    m = row_max(m, tid);
    var s = 0.0;
    for (var i = tid; i < end; i = i + WG) {
        s = s + exp(p.scale * f32(x[base + i]) - m);
    }
    s = row_sum(s, tid);
    let inv = 1.0 / s;
    for (var i = tid; i < p.width; i = i + WG) {
        var v = 0.0;
        if (i < end) {
            v = exp(p.scale * f32(x[base + i]) - m) * inv;
        }
        out[base + i] = S(v);
    }
}

// dx = scale * y * (g - sum(g * y)); masked entries have y = 0 and get no gradient.
@compute @workgroup_size(WG)
fn softmax_backward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) tid: u32) {
    let row = wg.x + wg.y * p.groups_x;
    if (row >= p.rows) {
        return;
    }
    let base = row * p.width;
    var d = 0.0;
    for (var i = tid; i < p.width; i = i + WG) {
        d = d + f32(g[base + i]) * f32(y_in[base + i]);
    }
    d = row_sum(d, tid);
    for (var i = tid; i < p.width; i = i + WG) {
        let y = f32(y_in[base + i]);
        out[base + i] = S(p.scale * y * (f32(g[base + i]) - d));
    }
}

// @part row_reduce
