// The DecisionNCE objective's own kernels: L2-normalise-and-combine (the per-segment vector that is
// compared with the text) and the symmetric cross-entropy over a [B, B] logit matrix, each with its
// backward next to it. The similarity matrix between them is the engine's matmul.
//
// combine_*: x is viewed as [rows, frames, dim]. A segment yields `count` vectors v_k: the frames
// themselves (transitions == 0, count == frames) or the consecutive differences
// x_{k+1} - x_k (transitions == 1, count == frames - 1). Its output row is
//     u = sum_k w_k v_k / (|v_k| + eps),   w_k = -scale for k < neg_end, +scale for k >= pos_begin,
// and vectors in between are skipped. Plain row normalisation is frames == 1, pos_begin == 0.
// One workgroup per segment: lanes stride over dim, the norms come from workgroup reductions.
// The norms are scale-safe: each vector is divided by its largest |component| m before it is
// squared, |v| = m |v / m|, so values near 1e30 do not overflow and values near 1e-30 do not
// underflow in f32, and the coefficients are arranged so that no intermediate is |v|^2 or |v|^3.
// A zero vector (m = 0) contributes 0 when eps > 0; with eps == 0 it has no direction and gives
// NaN, as the plain division x / |x| of the official code does. Both are chosen explicitly rather
// than left to 0 / 0, whose result WGSL leaves to the implementation.
// x, g and out hold V values: f32, or vec4<f32> in the variant the launcher generates when dim
// is a multiple of 4 (then `dim` counts vec4s), so each load brings four floats.
//
// ce_*: loss = (sum_i (lse_row_i - L_ii) + sum_j (lse_col_j - L_jj)) / (2 B), the mean of the
// cross-entropy over rows (each segment against every instruction) and over columns (each
// instruction against every segment), with diagonal labels. Every log-sum-exp is the stable one.
// With `reversed`, each column's softmax also runs over the B segments played backwards, whose
// logits are -L_ij (P's and T's segment vector changes sign when its frames are reversed).

struct Params {
    rows: u32,        // segments (combine) or B (ce)
    frames: u32,      // frames per segment
    dim: u32,         // embedding width
    count: u32,       // vectors per segment: frames, or frames - 1 for transitions
    transitions: u32, // 1: combine consecutive differences instead of the frames
    neg_end: u32,     // vectors [0, neg_end) enter with weight -scale
    pos_begin: u32,   // vectors [pos_begin, count) enter with weight +scale
    nx: u32,          // workgroups in x of the grid (workgroup index = x + y * nx)
    row: u32,         // threads per grid row (one-thread-per-element entries)
    eps: f32,         // added to each norm
    scale: f32,
    nan_bits: u32,    // the bits of a quiet NaN (a runtime value, so no compiler folds it away)
    reversed: u32,    // ce: 1 adds the reversed segments (logits -L) to every column's softmax
}

@group(0) @binding(0) var<uniform> p: Params;
// The combine kernels' element: f32 here, vec4<f32> in the variant for widths that are a multiple
// of 4 (ops/infonce.rs sets the alias and fills the region below).
alias V = f32;
// @LANES_BEGIN
// Sum of the components of a V.
fn hsum(v: V) -> f32 { return v; }
// Largest component of a V.
fn hmax(v: V) -> f32 { return v; }
// @LANES_END

// combine
@group(0) @binding(1) var<storage, read> x: array<V>;
@group(0) @binding(2) var<storage, read> g: array<V>;
@group(0) @binding(3) var<storage, read_write> out: array<V>;
// ce
@group(0) @binding(4) var<storage, read> logits: array<f32>;
@group(0) @binding(5) var<storage, read_write> lse_out: array<f32>;
@group(0) @binding(6) var<storage, read> lse: array<f32>;
@group(0) @binding(7) var<storage, read> gout: array<f32>;
@group(0) @binding(8) var<storage, read_write> ce_out: array<f32>;

const WG: u32 = 64u;
const MAX_VECTORS: u32 = 64u;
// Columns per workgroup in the column log-sum-exp: 8 consecutive floats are one 32-byte sector.
const TILE: u32 = 8u;
const NEG_BIG: f32 = -3.0e38;

var<workgroup> red: array<vec2<f32>, WG>;
var<workgroup> coef_a: array<f32, MAX_VECTORS>;
var<workgroup> coef_b: array<f32, MAX_VECTORS>;
// What vector k is divided by before its coefficients apply: its largest |component|, or 1 for a
// zero vector.
var<workgroup> coef_m: array<f32, MAX_VECTORS>;

fn used(k: u32) -> bool {
    return k < p.neg_end || k >= p.pos_begin;
}

fn weight(k: u32) -> f32 {
    return select(p.scale, -p.scale, k < p.neg_end);
}

// Component d of vector k of the segment whose frames start at `base`.
fn vec_at(base: u32, k: u32, d: u32) -> V {
    let v = x[base + k * p.dim + d];
    if (p.transitions == 1u) {
        return x[base + (k + 1u) * p.dim + d] - v;
    }
    return v;
}

// Sum of `v` over the workgroup (every lane gets it). Leaves `red` free for the next call.
fn reduce_sum(t: u32, v: vec2<f32>) -> vec2<f32> {
    red[t] = v;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s = s >> 1u) {
        if (t < s) {
            red[t] = red[t] + red[t + s];
        }
        workgroupBarrier();
    }
    let r = red[0];
    workgroupBarrier();
    return r;
}

// The combine kernels' workgroup: CWG = WG threads reducing through workgroup memory, or in the
// variant for CPU adapters with fixed-width subgroups (ops/infonce.rs) one subgroup of CWG lanes
// reducing with subgroup operations (there each workgroup barrier is a software context switch).
const CWG: u32 = 64u;

// @COMBINE_REDUCE_BEGIN
// Sum of `v` over the combine workgroup (every lane gets it).
fn combine_sum(t: u32, v: vec2<f32>) -> vec2<f32> {
    return reduce_sum(t, v);
}

// Largest `m` over the combine workgroup (every lane gets it).
fn combine_max(t: u32, m: f32) -> f32 {
    red[t] = vec2<f32>(m, 0.0);
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s = s >> 1u) {
        if (t < s) {
            red[t] = max(red[t], red[t + s]);
        }
        workgroupBarrier();
    }
    let r = red[0].x;
    workgroupBarrier();
    return r;
}
// @COMBINE_REDUCE_END

// Largest |component| of vector k over the workgroup (every lane gets it).
fn max_abs(t: u32, base: u32, k: u32) -> f32 {
    var m = 0.0;
    for (var d = t; d < p.dim; d += CWG) {
        m = max(m, hmax(abs(vec_at(base, k, d))));
    }
    return combine_max(t, m);
}

@compute @workgroup_size(CWG)
fn combine_forward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) t: u32) {
    let s = wid.x + wid.y * p.nx;
    if (s >= p.rows) {
        return;
    }
    let base = s * p.frames * p.dim;
    for (var k = 0u; k < p.count; k++) {
        if (!used(k)) {
            continue;
        }
        let m = max_abs(t, base, k);
        let div = select(m, 1.0, m == 0.0);
        var ss = 0.0;
        for (var d = t; d < p.dim; d += CWG) {
            let v = vec_at(base, k, d) / div;
            ss += hsum(v * v);
        }
        let nh = sqrt(combine_sum(t, vec2<f32>(ss, 0.0)).x);
        if (t == 0u) {
            // w v / (|v| + eps) = w / (|v / m| + eps / m) * (v / m).
            let nan = bitcast<f32>(p.nan_bits);
            coef_a[k] = select(weight(k) / (nh + p.eps / m), select(0.0, nan, p.eps == 0.0), m == 0.0);
            coef_m[k] = div;
        }
    }
    workgroupBarrier();
    for (var d = t; d < p.dim; d += CWG) {
        var acc = V(0.0);
        for (var k = 0u; k < p.count; k++) {
            if (used(k)) {
                acc += coef_a[k] * (vec_at(base, k, d) / coef_m[k]);
            }
        }
        out[s * p.dim + d] = acc;
    }
}

// g = d loss / d u [rows, dim] -> out = d loss / d x [rows, frames, dim]. For y = v / (|v| + eps):
//     dv = w (g / (|v| + eps) - v <v, g> / (|v| (|v| + eps)^2)),
// the second term taken as 0 where v = 0 (as PyTorch's norm backward does). With m the largest
// |component|, q = |v / m| + eps / m and h = v / m (so |v| + eps = m q), the two terms are
//     (w / q) / m * g   and   ((w <h, g> / |h|) / q^2) / m * h.
@compute @workgroup_size(CWG)
fn combine_backward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) t: u32) {
    let s = wid.x + wid.y * p.nx;
    if (s >= p.rows) {
        return;
    }
    let base = s * p.frames * p.dim;
    let gbase = s * p.dim;
    for (var k = 0u; k < p.count; k++) {
        if (!used(k)) {
            continue;
        }
        let m = max_abs(t, base, k);
        let div = select(m, 1.0, m == 0.0);
        var ss = 0.0;
        var dot = 0.0;
        for (var d = t; d < p.dim; d += CWG) {
            let h = vec_at(base, k, d) / div;
            ss += hsum(h * h);
            dot += hsum(h * g[gbase + d]);
        }
        let r = combine_sum(t, vec2<f32>(ss, dot));
        if (t == 0u) {
            let nh = sqrt(r.x);
            let q = nh + p.eps / m;
            let w = weight(k);
            let nan = bitcast<f32>(p.nan_bits);
            coef_a[k] = select((w / q) / m, select(w / p.eps, nan, p.eps == 0.0), m == 0.0);
            coef_b[k] = select(0.0, ((w * r.y / nh) / (q * q)) / m, m > 0.0);
            coef_m[k] = div;
        }
    }
    workgroupBarrier();
    for (var d = t; d < p.dim; d += CWG) {
        let gd = g[gbase + d];
        if (p.transitions == 1u) {
            // Vector k = x_{k+1} - x_k: frame f gets dv_{f-1} - dv_f.
            var prev = V(0.0);
            var xc = x[base + d];
            for (var f = 0u; f < p.frames; f++) {
                var cur = V(0.0);
                if (f < p.count) {
                    let xn = x[base + (f + 1u) * p.dim + d];
                    if (used(f)) {
                        cur = coef_a[f] * gd - coef_b[f] * ((xn - xc) / coef_m[f]);
                    }
                    xc = xn;
                }
                out[base + f * p.dim + d] = prev - cur;
                prev = cur;
            }
        } else {
            for (var f = 0u; f < p.frames; f++) {
                var v = V(0.0);
                if (used(f)) {
                    v = coef_a[f] * gd - coef_b[f] * (x[base + f * p.dim + d] / coef_m[f]);
                }
                out[base + f * p.dim + d] = v;
            }
        }
    }
}

// Running (max, sum of exp(. - max)) with one exp per value.
fn lse_push(acc: vec2<f32>, v: f32) -> vec2<f32> {
    let e = exp(-abs(v - acc.x));
    if (v > acc.x) {
        return vec2<f32>(v, acc.y * e + 1.0);
    }
    return vec2<f32>(acc.x, acc.y + e);
}

fn lse_merge(a: vec2<f32>, b: vec2<f32>) -> vec2<f32> {
    let m = max(a.x, b.x);
    return vec2<f32>(m, a.y * exp(a.x - m) + b.y * exp(b.x - m));
}

// Workgroups [0, B) take a row each (lanes stride along it); the next ceil(B / TILE) take TILE
// consecutive columns each (lane t reads column t % TILE, rows t / TILE + 8 i), so every load of a
// column pass is part of a contiguous run. lse_out[0, B) gets the row log-sum-exps, [B, 2B) the
// column ones.
@compute @workgroup_size(64)
fn ce_lse(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) t: u32) {
    let w = wid.x + wid.y * p.nx;
    let n = p.rows;
    if (w < n) {
        var acc = vec2<f32>(NEG_BIG, 0.0);
        let base = w * n;
        for (var j = t; j < n; j += WG) {
            acc = lse_push(acc, logits[base + j]);
        }
        red[t] = acc;
        workgroupBarrier();
        for (var s = WG / 2u; s > 0u; s = s >> 1u) {
            if (t < s) {
                red[t] = lse_merge(red[t], red[t + s]);
            }
            workgroupBarrier();
        }
        if (t == 0u) {
            lse_out[w] = red[0].x + log(red[0].y);
        }
        return;
    }
    let tile = w - n;
    if (tile * TILE >= n) {
        return;
    }
    let c = tile * TILE + t % TILE;
    var acc = vec2<f32>(NEG_BIG, 0.0);
    if (c < n) {
        for (var i = t / TILE; i < n; i += WG / TILE) {
            let l = logits[i * n + c];
            acc = lse_push(acc, l);
            if (p.reversed != 0u) {
                acc = lse_push(acc, -l);
            }
        }
    }
    red[t] = acc;
    workgroupBarrier();
    for (var s = WG / 2u; s >= TILE; s = s >> 1u) {
        if (t < s) {
            red[t] = lse_merge(red[t], red[t + s]);
        }
        workgroupBarrier();
    }
    if (t < TILE && c < n) {
        lse_out[n + c] = red[t].x + log(red[t].y);
    }
}

// One workgroup: ce_out[0] = the loss.
@compute @workgroup_size(64)
fn ce_loss(@builtin(local_invocation_index) t: u32) {
    let n = p.rows;
    var s = 0.0;
    for (var i = t; i < n; i += WG) {
        s += (lse[i] - logits[i * n + i]) + (lse[n + i] - logits[i * n + i]);
    }
    let r = reduce_sum(t, vec2<f32>(s, 0.0));
    if (t == 0u) {
        ce_out[0] = r.x / (2.0 * f32(n));
    }
}

// d loss / d L_ij = gout (softmax_row_i(j) + softmax_col_j(i) - 2 [i == j]) / (2 B), one thread
// per element, from the saved log-sum-exps; with `reversed`, minus the column softmax's weight
// on the reversed segment, exp(-L_ij - lse_col_j).
@compute @workgroup_size(256)
fn ce_backward(@builtin(global_invocation_id) gid: vec3<u32>) {
    let n = p.rows;
    let e = gid.x + gid.y * p.row;
    if (e >= n * n) {
        return;
    }
    let i = e / n;
    let j = e - i * n;
    let l = logits[e];
    var v = exp(l - lse[i]) + exp(l - lse[n + j]);
    if (p.reversed != 0u) {
        v -= exp(-l - lse[n + j]);
    }
    if (i == j) {
        v -= 2.0;
    }
    ce_out[e] = v * (gout[0] / (2.0 * f32(n)));
}
