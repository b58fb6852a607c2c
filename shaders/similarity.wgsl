// The kernels of the paper's baselines (VIP, LIV, R3M), each with its backward next to it.
//
// pair_*: similarities of shifted row pairs. a and b are [B, D]; shift k (of S) pairs row
// j = (i + shifts[k]) mod B of a with row i of b:
//     out[k, i] = -|a_j - b_i|    (metric 0: negative L2 distance, not squared, as VIP and R3M)
//     out[k, i] = <a_j, b_i>      (metric 1: dot product; cosine on normalised rows, as LIV)
// Shift 0 is the matching pair; shifts 1.. pair each goal with other clips' frames, the
// deterministic negatives. One workgroup per output, lanes stride over D.
//
// log_mean_exp: log(eps + mean_n exp(x_n)) over all of x, the stable way, as VIP's
//     log(epsilon + torch.mean(torch.exp(...))).
//
// contrast_*: for each row r of x [R, K] with its positive in column 0,
//     loss_r = -log(eps + exp(x_r0) / (eps + sum_k exp(x_rk))),
// R3M's time-contrastive and language terms with their epsilon = 1e-8 in both places.

struct Params {
    rows: u32,   // B (pair), N (log_mean_exp), R (contrast)
    dim: u32,    // D (pair), K (contrast)
    shifts: u32, // S
    metric: u32, // 0: -L2, 1: dot
    nx: u32,     // workgroups in x of the grid (workgroup index = x + y * nx)
    row: u32,    // threads per grid row (one-thread-per-element entries)
    eps: f32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read> shift: array<u32>;
// The forward's output (pair: the similarities; log_mean_exp: the result), read by the backward.
@group(0) @binding(4) var<storage, read> saved: array<f32>;
@group(0) @binding(5) var<storage, read> gout: array<f32>;
@group(0) @binding(6) var<storage, read_write> out: array<f32>;
@group(0) @binding(7) var<storage, read_write> out_b: array<f32>;

const WG: u32 = 64u;
// row_sum, row_max: workgroup-wide reductions.
// @part row_reduce

// out [S, B].
@compute @workgroup_size(64)
fn pair_forward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) t: u32) {
    let o = wid.x + wid.y * p.nx;
    if (o >= p.shifts * p.rows) {
        return;
    }
    let k = o / p.rows;
    let i = o - k * p.rows;
    let j = (i + shift[k]) % p.rows;
    var acc = 0.0;
    for (var d = t; d < p.dim; d += WG) {
        let x = a[j * p.dim + d];
        let y = b[i * p.dim + d];
        if (p.metric == 0u) {
            acc += (x - y) * (x - y);
        } else {
            acc += x * y;
        }
    }
    let s = row_sum(acc, t);
    if (t == 0u) {
        out[o] = select(s, -sqrt(s), p.metric == 0u);
    }
}

// d sim / d a_j for one pair (d sim / d b_i is its negative for -L2, a_j for dot): for -L2,
// -(a_j - b_i) / |a_j - b_i|, taken as 0 where the rows are equal (as PyTorch's norm backward).
fn pair_grad_a(k: u32, i: u32, j: u32, d: u32) -> f32 {
    let g = gout[k * p.rows + i];
    if (p.metric == 1u) {
        return g * b[i * p.dim + d];
    }
    let dist = -saved[k * p.rows + i];
    if (dist == 0.0) {
        return 0.0;
    }
    return -g * (a[j * p.dim + d] - b[i * p.dim + d]) / dist;
}

// One thread per element of grad_a [B, D] (out) and of grad_b [B, D] (out_b): each sums over
// the S pairs its row is in, so no two threads write one element.
@compute @workgroup_size(256)
fn pair_backward(@builtin(global_invocation_id) gid: vec3<u32>) {
    let e = gid.x + gid.y * p.row;
    let n = p.rows * p.dim;
    if (e >= 2u * n) {
        return;
    }
    if (e < n) {
        let r = e / p.dim;
        let d = e - r * p.dim;
        var acc = 0.0;
        for (var k = 0u; k < p.shifts; k++) {
            // Row r of a meets row i = (r - shift) mod B of b.
            let i = (r + p.rows - shift[k]) % p.rows;
            acc += pair_grad_a(k, i, r, d);
        }
        out[e] = acc;
        return;
    }
    let f = e - n;
    let i = f / p.dim;
    let d = f - i * p.dim;
    var acc = 0.0;
    for (var k = 0u; k < p.shifts; k++) {
        let j = (i + shift[k]) % p.rows;
        if (p.metric == 1u) {
            acc += gout[k * p.rows + i] * a[j * p.dim + d];
        } else {
            acc -= pair_grad_a(k, i, j, d);
        }
    }
    out_b[f] = acc;
}

// One workgroup: out[0] = log(eps + mean exp(a)), as logaddexp(log eps, m + log(mean exp(a - m)))
// with m the largest value, so neither large nor very negative values overflow.
@compute @workgroup_size(64)
fn lme_forward(@builtin(local_invocation_index) t: u32) {
    let n = p.rows;
    var m = -3.0e38;
    for (var e = t; e < n; e += WG) {
        m = max(m, a[e]);
    }
    m = row_max(m, t);
    var s = 0.0;
    for (var e = t; e < n; e += WG) {
        s += exp(a[e] - m);
    }
    s = row_sum(s, t);
    if (t == 0u) {
        let lm = m + log(s / f32(n));
        let le = log(p.eps);
        out[0] = max(lm, le) + log(1.0 + exp(-abs(lm - le)));
    }
}

// d/dx_e = exp(x_e) / (N (eps + mean exp x)) = exp(x_e - result) / N.
@compute @workgroup_size(256)
fn lme_backward(@builtin(global_invocation_id) gid: vec3<u32>) {
    let e = gid.x + gid.y * p.row;
    if (e >= p.rows) {
        return;
    }
    out[e] = gout[0] * exp(a[e] - saved[0]) / f32(p.rows);
}

// Row r's probability of its positive, p = exp(x0) / (eps + sum exp x), and the
// normaliser z = eps exp(-m) + sum exp(x - m) with m the row's largest value, so that
// q_k = exp(x_k - m) / z.
fn contrast_row(r: u32) -> vec3<f32> {
    let base = r * p.dim;
    var m = a[base];
    for (var k = 1u; k < p.dim; k++) {
        m = max(m, a[base + k]);
    }
    var s = 0.0;
    for (var k = 0u; k < p.dim; k++) {
        s += exp(a[base + k] - m);
    }
    // exp(-m) may overflow for very negative rows: then eps dominates and p is 0, as it should.
    let z = p.eps * exp(-m) + s;
    return vec3<f32>(exp(a[base] - m) / z, z, m);
}

// out [R]: each row's loss.
@compute @workgroup_size(64)
fn contrast_forward(@builtin(global_invocation_id) gid: vec3<u32>) {
    let r = gid.x + gid.y * p.row;
    if (r >= p.rows) {
        return;
    }
    out[r] = -log(p.eps + contrast_row(r).x);
}

// d loss_r / d x_rk = -(p / (eps + p)) ([k == 0] - q_k), one thread per row.
@compute @workgroup_size(64)
fn contrast_backward(@builtin(global_invocation_id) gid: vec3<u32>) {
    let r = gid.x + gid.y * p.row;
    if (r >= p.rows) {
        return;
    }
    let c = contrast_row(r);
    let w = -gout[r] * c.x / (p.eps + c.x);
    let base = r * p.dim;
    for (var k = 0u; k < p.dim; k++) {
        let q = exp(a[base + k] - c.z) / c.y;
        out[base + k] = w * (select(0.0, 1.0, k == 0u) - q);
    }
}
