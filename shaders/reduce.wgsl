// Sum over one axis of a tensor viewed as [outer, len, inner], in chunks: each thread sums at
// most `chunk` consecutive entries of the axis for one (outer, inner) pair and writes
// out[outer, len / chunk, inner]. The launcher repeats the pass until one chunk remains, so long
// axes with few outputs (a full sum) still spread over many threads; scale turns the last pass
// into a mean.
//
// This file is also a template: with V = vec4<f32> (src/ops/reduce.rs, for an inner size that is
// a multiple of 4) each thread sums four adjacent inner columns, the sizes counting vec4s: the
// same additions in the same order per column, a quarter of the load instructions.

struct Params {
    outer: u32,
    len: u32,
    inner: u32,
    chunk: u32,
    chunks: u32, // ceil(len / chunk)
    n: u32,      // outer * chunks * inner threads
    row: u32,    // threads per grid row
    scale: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
alias V = f32; // one element: a column, or four adjacent ones
@group(0) @binding(1) var<storage, read> x: array<V>;
@group(0) @binding(2) var<storage, read_write> out: array<V>;

@compute @workgroup_size(256)
fn sum_chunks(@builtin(global_invocation_id) gid: vec3<u32>) {
    let t = gid.x + gid.y * p.row;
    if (t >= p.n) { return; }
    let i = t % p.inner;
    let c = (t / p.inner) % p.chunks;
    let o = t / (p.inner * p.chunks);
    let begin = c * p.chunk;
    let end = min(p.len, begin + p.chunk);
    var base = (o * p.len + begin) * p.inner + i;
    // Four partial sums: shorter dependency chains and less rounding error on long axes.
    var s0 = V(0.0);
    var s1 = V(0.0);
    var s2 = V(0.0);
    var s3 = V(0.0);
    var l = begin;
    for (; l + 4u <= end; l = l + 4u) {
        s0 = s0 + x[base];
        s1 = s1 + x[base + p.inner];
        s2 = s2 + x[base + 2u * p.inner];
        s3 = s3 + x[base + 3u * p.inner];
        base = base + 4u * p.inner;
    }
    for (; l < end; l = l + 1u) {
        s0 = s0 + x[base];
        base = base + p.inner;
    }
    out[t] = ((s0 + s1) + (s2 + s3)) * p.scale;
}
