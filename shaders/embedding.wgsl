// @ENABLE
// Embedding lookup and per-sequence row gather, with their backward passes. One thread per
// output element; the grid may be 2-D (see gpu::grid_1d).
//
// embedding:  out[p, c] = table[ids[p], c] for positions p.
//   backward: d_table[v, c] = sum of g[p, c] over the positions p with ids[p] = v. The launcher
//   groups the positions by id on the host (it has the ids there already), so one thread per
//   (distinct id, column) sums its own list: no float atomics, no conflicts, a fixed order.
//   Rows of ids that do not occur are zero (filled first).
// gather:     out[b, c] = x[b, index[b], c] for x of shape [B, L, W] (CLIP pools the text at
//   its end-of-text position). backward: d_x[b, index[b], c] = g[b, c], zero elsewhere.
// Storage (src/ops/embedding.rs sets both per variant): T is the source's element (table or x),
// S the output's and its gradient's. The table's gradient is always f32, summed in f32.

alias T = f32;
alias S = f32;

struct Params {
    n: u32,      // threads
    width: u32,  // W
    row: u32,    // threads per grid row
    len: u32,    // gather: L
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> src: array<T>;      // table, or x for the gather
@group(0) @binding(2) var<storage, read> index: array<u32>;  // ids, distinct ids, or positions
@group(0) @binding(3) var<storage, read_write> out: array<S>;
@group(0) @binding(4) var<storage, read> g: array<S>;        // output gradient
@group(0) @binding(5) var<storage, read> order: array<u32>;  // positions grouped by id
@group(0) @binding(6) var<storage, read> starts: array<u32>; // group u is order[starts[u]..starts[u + 1]]
@group(0) @binding(7) var<storage, read_write> dtable: array<f32>; // embedding backward

fn linear(gid: vec3<u32>) -> u32 {
    return gid.x + gid.y * p.row;
}

@compute @workgroup_size(256)
fn embedding_forward(@builtin(global_invocation_id) gid: vec3<u32>) {
    let t = linear(gid);
    if (t >= p.n) {
        return;
    }
    let c = t % p.width;
    out[t] = S(src[index[t / p.width] * p.width + c]);
}

@compute @workgroup_size(256)
fn embedding_backward(@builtin(global_invocation_id) gid: vec3<u32>) {
    let t = linear(gid);
    if (t >= p.n) {
        return;
    }
    let u = t / p.width;
    let c = t % p.width;
    var s = 0.0;
    for (var k = starts[u]; k < starts[u + 1u]; k = k + 1u) {
        s = s + f32(g[order[k] * p.width + c]);
    }
    dtable[index[u] * p.width + c] = s;
}

@compute @workgroup_size(256)
fn gather_forward(@builtin(global_invocation_id) gid: vec3<u32>) {
    let t = linear(gid);
    if (t >= p.n) {
        return;
    }
    let b = t / p.width;
    let c = t % p.width;
    out[t] = S(src[(b * p.len + index[b]) * p.width + c]);
}

@compute @workgroup_size(256)
fn gather_backward(@builtin(global_invocation_id) gid: vec3<u32>) {
    let t = linear(gid);
    if (t >= p.n) {
        return;
    }
    let b = t / p.width;
    let c = t % p.width;
    out[(b * p.len + index[b]) * p.width + c] = g[t];
}
