// Shared part (spliced in at `// @part attention_params`): the constants and the uniform of both
// attention kernel families. Mirrored by `Params` in src/ops/attention/mod.rs; the pipeline cache
// checks the sizes agree.

const LN2: f32 = 0.6931471805599453;
const LOG2E: f32 = 1.4426950408889634;
const MASKED: f32 = -1.0e30;

struct Params {
    bh: u32,
    lq: u32,
    lk: u32,
    d: u32,
    ny: u32,      // workgroups in y: the (batch, head) index is wg.y + wg.z * ny
    causal: u32,
    qscale: f32,  // log2(e) / sqrt(d)
    scale: f32,   // 1 / sqrt(d)
    rows: u32,    // attention_delta: BH * LQ
    row: u32,     // attention_delta: threads per grid row
    heads: u32,   // heads per batch item: (batch, head) index = batch * heads + head
    order: u32,   // how the tensors keep their rows: `placement`
}

@group(0) @binding(0) var<uniform> p: Params;

// (batch, head) of the (batch, head) index bh: one division, which the callers make once per
// head (a CPU adapter divides lane by lane, and the short kernel's heads are a few dozen FMAs).
fn batch_and_head(bh: u32) -> vec2<u32> {
    let n = bh / p.heads;
    return vec2<u32>(n, bh - n * p.heads);
}

// Where a tensor keeps the rows of each head, counted in rows of D elements: (offset, batch
// stride, head stride, row stride), for `part` 0 (Q and dQ), 1 (K, dK), 2 (V, dV) or 3 (O, dO),
// of `len` rows a head. Order 0: four [batch, heads, len, D] tensors; 1: four
// [batch, len, heads, D]; 2: Q, K and V the thirds of one [batch, len, 3, heads, D], O
// [batch, len, heads, D] (`Layout` in src/ops/attention/mod.rs). Derived here from two numbers
// rather than sent as sixteen: the uniform struct stays at 48 bytes.
fn placement(part: u32, len: u32) -> vec4<u32> {
    let h = p.heads;
    let heads_major = vec4<u32>(0u, h * len, len, 1u);
    let token_major = vec4<u32>(0u, len * h, 1u, h);
    let packed = vec4<u32>(part * h, 3u * len * h, 1u, 3u * h);
    return select(select(token_major, packed, p.order == 2u && part < 3u), heads_major, p.order == 0u);
}

// The first row of head nh = (batch, head) in a tensor placed as `at`; its row r is
// head_base(at, nh) + r * at.w.
fn head_base(at: vec4<u32>, nh: vec2<u32>) -> u32 {
    return at.x + nh.x * at.y + nh.y * at.z;
}

// Where the rows of one head are in each tensor, in rows of D elements: the first (`*b`) and the
// stride from one to the next (`*s`), for Q (and dQ), K, V and O (and dO).
struct HeadRows {
    qb: u32,
    kb: u32,
    vb: u32,
    ob: u32,
    qs: u32,
    ks: u32,
    vs: u32,
    os: u32,
}

fn head_rows(bh: u32) -> HeadRows {
    let nh = batch_and_head(bh);
    let q = placement(0u, p.lq);
    let k = placement(1u, p.lk);
    let v = placement(2u, p.lk);
    let o = placement(3u, p.lq);
    return HeadRows(head_base(q, nh), head_base(k, nh), head_base(v, nh), head_base(o, nh), q.w, k.w, v.w, o.w);
}
