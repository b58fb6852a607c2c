// @ENABLE
// Layer normalisation over the last dimension of a tensor viewed as [rows, width]:
// y = (x - mean) * rstd * weight + bias, rstd = 1 / sqrt(var + eps), var biased.
// Forward and the input gradient come in two shapes (see ops::rows::RowKernel): one workgroup
// per row, threads striding over the row and combining partial sums through workgroup memory
// (GPUs), or `*_rows`, one thread per row with no barriers (CPU adapters; `*_rows4` where the
// width is a multiple of 4, reading fours). The forward saves mean and rstd per row.
// Activations (x, g, y and the add variant's delta and sum) are stored as S: f16 in the f16
// variants (src/ops/layernorm.rs). Weight, bias, mean, rstd and every sum stay f32.
// The weight and bias gradients are column sums over rows: `layernorm_params_partial` sums a
// chunk of rows per thread and column, and the launcher reduces the chunks on the device.

const WG: u32 = 64u;
alias S = f32;

struct Params {
    rows: u32,
    width: u32,
    groups_x: u32, // workgroups per grid row (rows may exceed one grid dimension)
    eps: f32,
    chunk: u32,    // params_partial: rows per chunk
    chunks: u32,
    row: u32,      // params_partial: threads per grid row
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<S>;
@group(0) @binding(2) var<storage, read> weight: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read> g: array<S>;         // backward: output gradient
@group(0) @binding(5) var<storage, read_write> y: array<S>;   // forward output / input gradient
@group(0) @binding(6) var<storage, read_write> mean: array<f32>;
@group(0) @binding(7) var<storage, read_write> rstd: array<f32>;
@group(0) @binding(8) var<storage, read_write> dweight: array<f32>; // [chunks, width] partials
@group(0) @binding(9) var<storage, read_write> dbias: array<f32>;
// The same tensors as fours, for the `*_rows4` entry points (rows whose width is a multiple of 4):
// each of a thread's loads then brings four values, where a CPU adapter's SIMD lanes pay per lane
// for every load.
@group(0) @binding(12) var<storage, read> x4: array<vec4<S>>;
@group(0) @binding(13) var<storage, read> weight4: array<vec4<f32>>;
@group(0) @binding(14) var<storage, read> bias4: array<vec4<f32>>;
@group(0) @binding(15) var<storage, read> g4: array<vec4<S>>;
@group(0) @binding(16) var<storage, read_write> y4: array<vec4<S>>;

// row_sum / row_max and their workgroup memory: shaders/row_reduce.wgsl, spliced in at the end.

// The forward's input: `first_x` in its first pass over a row, `again_x` after (each thread
// reads again exactly the elements it read first). The variant with a residual add
// (src/ops/layernorm.rs) replaces this region: its first pass writes x + delta, the block's new
// residual stream, and the later passes read that back.
// @INPUT_BEGIN
fn first_x(i: u32) -> f32 {
    return f32(x[i]);
}
fn again_x(i: u32) -> f32 {
    return f32(x[i]);
}
fn first_x4(i: u32) -> vec4<f32> {
    return vec4<f32>(x4[i]);
}
fn again_x4(i: u32) -> vec4<f32> {
    return vec4<f32>(x4[i]);
}
// @INPUT_END

const ROWS_WG: u32 = 64u;

@compute @workgroup_size(ROWS_WG)
fn layernorm_forward_rows(@builtin(global_invocation_id) gid: vec3<u32>) {
    let row = gid.x + gid.y * p.groups_x * ROWS_WG;
    if (row >= p.rows) {
        return;
    }
    let base = row * p.width;
    let inv_n = 1.0 / f32(p.width);
    // One pass for mean and variance, on data shifted by the row's first value so that a large
    // common offset costs no precision (a load costs more than the arithmetic here).
    let k = first_x(base);
    var s = 0.0;
    var q = 0.0;
    for (var i = 0u; i < p.width; i = i + 1u) {
        let d = first_x(base + i) - k;
        s = s + d;
        q = q + d * d;
    }
    let ms = s * inv_n;
    let mu = k + ms;
    q = max(q - s * ms, 0.0);
    let r = inverseSqrt(q * inv_n + p.eps);
    for (var i = 0u; i < p.width; i = i + 1u) {
        y[base + i] = S((again_x(base + i) - mu) * r * weight[i] + bias[i]);
    }
    mean[row] = mu;
    rstd[row] = r;
}

@compute @workgroup_size(ROWS_WG)
fn layernorm_backward_rows(@builtin(global_invocation_id) gid: vec3<u32>) {
    let row = gid.x + gid.y * p.groups_x * ROWS_WG;
    if (row >= p.rows) {
        return;
    }
    let base = row * p.width;
    let mu = mean[row];
    let r = rstd[row];
    var a = 0.0;
    var b = 0.0;
    for (var i = 0u; i < p.width; i = i + 1u) {
        let gw = f32(g[base + i]) * weight[i];
        a = a + gw;
        b = b + gw * (f32(x[base + i]) - mu) * r;
    }
    let inv_n = 1.0 / f32(p.width);
    let ma = a * inv_n;
    let mb = b * inv_n;
    for (var i = 0u; i < p.width; i = i + 1u) {
        let xhat = (f32(x[base + i]) - mu) * r;
        y[base + i] = S(r * (f32(g[base + i]) * weight[i] - ma - xhat * mb));
    }
}

// `layernorm_forward_rows` on rows of whole fours, read and written as vec4s (index i4 counts
// fours): the same one pass for the moments, on four running sums per thread.
@compute @workgroup_size(ROWS_WG)
fn layernorm_forward_rows4(@builtin(global_invocation_id) gid: vec3<u32>) {
    let row = gid.x + gid.y * p.groups_x * ROWS_WG;
    if (row >= p.rows) {
        return;
    }
    let n4 = p.width / 4u;
    let base = row * n4;
    let inv_n = 1.0 / f32(p.width);
    let k = vec4<f32>(first_x4(base).x);
    var s = vec4<f32>(0.0);
    var q = vec4<f32>(0.0);
    for (var i = 0u; i < n4; i = i + 1u) {
        let d = first_x4(base + i) - k;
        s = s + d;
        q = q + d * d;
    }
    let st = (s.x + s.y) + (s.z + s.w);
    let ms = st * inv_n;
    let mu = k.x + ms;
    let qt = max(((q.x + q.y) + (q.z + q.w)) - st * ms, 0.0);
    let r = inverseSqrt(qt * inv_n + p.eps);
    for (var i = 0u; i < n4; i = i + 1u) {
        y4[base + i] = vec4<S>((again_x4(base + i) - vec4<f32>(mu)) * r * weight4[i] + bias4[i]);
    }
    mean[row] = mu;
    rstd[row] = r;
}

// `layernorm_backward_rows` on rows of whole fours, read and written as vec4s.
@compute @workgroup_size(ROWS_WG)
fn layernorm_backward_rows4(@builtin(global_invocation_id) gid: vec3<u32>) {
    let row = gid.x + gid.y * p.groups_x * ROWS_WG;
    if (row >= p.rows) {
        return;
    }
    let n4 = p.width / 4u;
    let base = row * n4;
    let mu = vec4<f32>(mean[row]);
    let r = rstd[row];
    var a = vec4<f32>(0.0);
    var b = vec4<f32>(0.0);
    for (var i = 0u; i < n4; i = i + 1u) {
        let gw = vec4<f32>(g4[base + i]) * weight4[i];
        a = a + gw;
        b = b + gw * (vec4<f32>(x4[base + i]) - mu) * r;
    }
    let inv_n = 1.0 / f32(p.width);
    let ma = vec4<f32>(((a.x + a.y) + (a.z + a.w)) * inv_n);
    let mb = ((b.x + b.y) + (b.z + b.w)) * inv_n;
    for (var i = 0u; i < n4; i = i + 1u) {
        let xhat = (vec4<f32>(x4[base + i]) - mu) * r;
        y4[base + i] = vec4<S>(r * (vec4<f32>(g4[base + i]) * weight4[i] - ma - xhat * mb));
    }
}

@compute @workgroup_size(WG)
fn layernorm_forward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) tid: u32) {
    let row = wg.x + wg.y * p.groups_x;
    if (row >= p.rows) {
        return; // the whole workgroup leaves together
    }
    let base = row * p.width;
    let inv_n = 1.0 / f32(p.width);
    var s = 0.0;
    for (var i = tid; i < p.width; i = i + WG) {
        s = s + first_x(base + i);
    }
    let mu = row_sum(s, tid) * inv_n;
    // Two passes (mean, then squared deviations) so a large mean costs no precision.
    var q = 0.0;
    for (var i = tid; i < p.width; i = i + WG) {
        let d = again_x(base + i) - mu;
        q = q + d * d;
    }
    let r = inverseSqrt(row_sum(q, tid) * inv_n + p.eps);
    for (var i = tid; i < p.width; i = i + WG) {
        y[base + i] = S((again_x(base + i) - mu) * r * weight[i] + bias[i]);
    }
    if (tid == 0u) {
        mean[row] = mu;
        rstd[row] = r;
    }
}

// dx = rstd * (gw - mean(gw) - xhat * mean(gw * xhat)) with gw = g * weight.
@compute @workgroup_size(WG)
fn layernorm_backward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) tid: u32) {
    let row = wg.x + wg.y * p.groups_x;
    if (row >= p.rows) {
        return;
    }
    let base = row * p.width;
    let mu = mean[row];
    let r = rstd[row];
    var a = 0.0;
    var b = 0.0;
    for (var i = tid; i < p.width; i = i + WG) {
        let gw = f32(g[base + i]) * weight[i];
        a = a + gw;
        b = b + gw * (f32(x[base + i]) - mu) * r;
    }
    let inv_n = 1.0 / f32(p.width);
    let ma = row_sum(a, tid) * inv_n;
    let mb = row_sum(b, tid) * inv_n;
    for (var i = tid; i < p.width; i = i + WG) {
        let xhat = (f32(x[base + i]) - mu) * r;
        y[base + i] = S(r * (f32(g[base + i]) * weight[i] - ma - xhat * mb));
    }
}

// One thread per (chunk, column): partial sums of g * xhat (weight) and g (bias) over the
// chunk's rows. Neighbouring threads read neighbouring columns.
@compute @workgroup_size(256)
fn layernorm_params_partial(@builtin(global_invocation_id) gid: vec3<u32>) {
    let t = gid.x + gid.y * p.row;
    if (t >= p.chunks * p.width) {
        return;
    }
    let col = t % p.width;
    let c = t / p.width;
    let begin = c * p.chunk;
    let end = min(p.rows, begin + p.chunk);
    var dw = 0.0;
    var db = 0.0;
    for (var row = begin; row < end; row = row + 1u) {
        let i = row * p.width + col;
        let gi = f32(g[i]);
        dw = dw + gi * (f32(x[i]) - mean[row]) * rstd[row];
        db = db + gi;
    }
    dweight[t] = dw;
    dbias[t] = db;
}

// `layernorm_params_partial` for rows of whole fours: one thread per (chunk, four columns).
@group(0) @binding(19) var<storage, read_write> dweight4: array<vec4<f32>>;
@group(0) @binding(20) var<storage, read_write> dbias4: array<vec4<f32>>;

@compute @workgroup_size(256)
fn layernorm_params_partial4(@builtin(global_invocation_id) gid: vec3<u32>) {
    let n4 = p.width / 4u;
    let t = gid.x + gid.y * p.row;
    if (t >= p.chunks * n4) {
        return;
    }
    let col = t % n4;
    let c = t / n4;
    let begin = c * p.chunk;
    let end = min(p.rows, begin + p.chunk);
    var dw = vec4<f32>(0.0);
    var db = vec4<f32>(0.0);
    for (var row = begin; row < end; row = row + 1u) {
        let i = row * n4 + col;
        let gi = vec4<f32>(g4[i]);
        dw = dw + gi * (vec4<f32>(x4[i]) - vec4<f32>(mean[row])) * rstd[row];
        db = db + gi;
    }
    dweight4[t] = dw;
    dbias4[t] = db;
}

// @part row_reduce
