// @ENABLE
// batchnorm2d over x[N, C, HW]: per-channel statistics, normalisation, and their backward.
//
// Statistics are a two-stage reduction so that few channels with a large N*HW still spread over
// many workgroups: `*_partial` has one workgroup per (chunk of N*HW, channel) and writes one
// partial pair per workgroup; `*_finish` has one thread per channel and combines the chunks.
// Forward sums are shifted by the channel's first element (a cheap guard against cancellation
// in E[x^2] - E[x]^2). The elementwise passes (`normalize`, `grad_input`) walk the same chunks
// of the same channel, so the per-channel coefficients are uniform loads and a workgroup never
// idles on a small feature map.
//
// stats[c] = (mean, invstd, scale, shift) with y = x * scale + shift; train mode uses the batch
// statistics (biased variance), eval mode the running ones. coef[c] = (k1, k2, k3, 0) with
// dx = k1 * dy + k2 * x + k3.
//
// In train mode the finish can also run inside the element pass that follows (`*_finishing`):
// every workgroup of that pass combines its channel's partials itself (its lanes share the
// chunks, then one workgroup sum) and the channel's first workgroup writes what the finish would
// have (stats and running statistics, or dweight and dbias), so a train-mode batchnorm is two
// passes each way instead of three.
//
// The fused epilogue (flags bit 1: ReLU; `normalize_add`: a residual added before it) gives
// y = relu(bn(x) + residual) in one pass; its backward masks dy by y > 0 inside the same passes
// (`*_masked`, y bound as `aux`), and `grad_input_masked_add` also writes the masked gradient,
// which is the residual's. Without a residual y > 0 is x * scale + shift > 0, which the passes that
// have the forward's statistics at hand (`grad_partial_relu`, `grad_input_relu_finishing`) recompute
// from the x they load anyway, so they never read y: one stream of three fewer.
//
// The pair passes (`*_pair*`) run two norms of one shape whose outputs are summed before a ReLU,
// y = relu(bn(x) + bn2(x2)) (a ResNet block's last norm and its downsample branch's): the
// branch's normalised output is never stored, and one backward pass writes both input
// gradients from the masked gradient they share. The second norm's partials and statistics sit
// after the first's in the same buffers (rows C .. 2C).

const WG: u32 = 256u;   // threads per partial workgroup (the subgroup width in the subgroup variant)
// Storage of the activations and their gradients (x, dy, out, aux, dresidual): f16 in the f16
// variants, which load into f32 and keep every sum, statistic and parameter in f32.
alias S = f32;
// Elements per storage item: 1, or 4 in the vectorised variants (`SV` = vec4<S>, `V` =
// vec4<f32>), which src/ops/batchnorm.rs picks when H*W is a multiple of 4, so that an item never
// straddles two (image, channel) planes. Params' hw, count, chunk and steps then count items:
// a lane loads and stores 16 bytes at a time, a quarter of the index arithmetic per element.
const VW: u32 = 1u;
alias SV = S;   // one storage item
alias V = f32;  // one item in f32

struct Params {
    c: u32,
    hw: u32,     // items per (image, channel) plane: H * W / VW
    count: u32,  // N * hw, items per channel
    chunk: u32,  // items per partial workgroup
    chunks: u32,
    step_q: u32, // WG / hw: whole images a stride of WG items crosses
    step_r: u32, // WG % hw
    flags: u32,  // bit 0: training (batch statistics in the input gradient); bit 1: ReLU after;
                 // bit 2: the finishing passes update the running statistics
    eps: f32,
    momentum: f32,
    // The pooling passes (`*_pool*`): items per input row, and their walk over output units.
    row4: u32,
    out_hw: u32,    // units per (image, channel) plane: (H / 2) * row4
    out_count: u32, // N * out_hw
    out_chunk: u32, // units per workgroup
    parts: u32,     // partials per channel the statistics combine (`chunks`, or 1 after `stats_from_tiles`)
    _pad0: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<SV>;
@group(0) @binding(2) var<storage, read> dy: array<SV>;
@group(0) @binding(3) var<storage, read> weight: array<f32>;
@group(0) @binding(4) var<storage, read> bias: array<f32>;
@group(0) @binding(5) var<storage, read> part_in: array<vec2<f32>>;
@group(0) @binding(6) var<storage, read> stats_in: array<vec4<f32>>;
@group(0) @binding(7) var<storage, read_write> part: array<vec2<f32>>;
@group(0) @binding(8) var<storage, read_write> stats: array<vec4<f32>>;
@group(0) @binding(9) var<storage, read_write> running_mean: array<f32>;
@group(0) @binding(10) var<storage, read_write> running_var: array<f32>;
@group(0) @binding(11) var<storage, read_write> out: array<SV>;
@group(0) @binding(12) var<storage, read_write> dweight: array<f32>;
@group(0) @binding(13) var<storage, read_write> dbias: array<f32>;
@group(0) @binding(14) var<storage, read> aux: array<SV>;           // residual, or the output y
@group(0) @binding(15) var<storage, read_write> dresidual: array<SV>;
@group(0) @binding(16) var<storage, read> conv_weight: array<f32>;
@group(0) @binding(17) var<storage, read_write> folded_weight: array<f32>;
@group(0) @binding(18) var<storage, read_write> folded_bias: array<f32>;
// The second norm of the pair passes.
@group(0) @binding(19) var<storage, read> x2: array<SV>;
@group(0) @binding(20) var<storage, read> weight2: array<f32>;
@group(0) @binding(21) var<storage, read> bias2: array<f32>;
@group(0) @binding(22) var<storage, read_write> running_mean2: array<f32>;
@group(0) @binding(23) var<storage, read_write> running_var2: array<f32>;
@group(0) @binding(24) var<storage, read_write> dx2: array<SV>;
@group(0) @binding(25) var<storage, read_write> dweight2: array<f32>;
@group(0) @binding(26) var<storage, read_write> dbias2: array<f32>;
// The pooling passes' output, and its gradient: two pooled values per unit.
@group(0) @binding(27) var<storage, read_write> out2: array<vec2<S>>;
@group(0) @binding(28) var<storage, read> dy2: array<vec2<S>>;
// The producing convolution's per-(channel, column tile) moments (`stats_from_tiles`), for x
// and for the pair's x2.
@group(0) @binding(29) var<storage, read> tile_part: array<vec4<f32>>;
@group(0) @binding(30) var<storage, read> tile_part2: array<vec4<f32>>;

// Sums v over the workgroup (the result is valid in thread 0). This block is the variant for
// GPUs: a tree in workgroup memory. On CPU adapters with subgroups, src/ops/batchnorm.rs swaps
// it for one subgroupAdd over a workgroup that is exactly one subgroup: there every barrier
// switches between the workgroup's invocations in software and costs more than the sums.
// @REDUCE_BEGIN
var<workgroup> red: array<vec4<f32>, WG>;

// Two pairs summed at once (the pair passes' two norms), in every thread: the tree's last
// barrier makes red[0] final for all of them, and one more keeps a following sum (the grouped
// passes run one per channel) from overwriting it before every thread has read it.
fn workgroup_sum4_all(tid: u32, v: vec4<f32>) -> vec4<f32> {
    red[tid] = v;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s = s >> 1u) {
        if (tid < s) {
            red[tid] = red[tid] + red[tid + s];
        }
        workgroupBarrier();
    }
    let total = red[0];
    workgroupBarrier();
    return total;
}

// The sum of one pair (the result is valid in thread 0).
fn workgroup_sum(tid: u32, v: vec2<f32>) -> vec2<f32> {
    return workgroup_sum4_all(tid, vec4<f32>(v, 0.0, 0.0)).xy;
}

// The sum in every thread.
fn workgroup_sum_all(tid: u32, v: vec2<f32>) -> vec2<f32> {
    return workgroup_sum(tid, v);
}
// @REDUCE_END

// The sum of an item's elements, and its first element (the vectorised variant replaces these).
// @ITEM_BEGIN
fn item_sum(v: V) -> f32 {
    return v;
}

fn first(v: SV) -> f32 {
    return f32(v);
}

// An item as four floats (a scalar item is splatted) and back (the first of the four).
fn item4(v: SV) -> vec4<f32> {
    return vec4<f32>(f32(v));
}

fn from4(v: vec4<f32>) -> V {
    return v.x;
}
// @ITEM_END

// Elements per channel, N * H * W.
fn elements() -> f32 {
    return f32(p.count) * f32(VW);
}

// The element positions of one partial workgroup: chunk wg.x of channel wg.y. Returns the first
// index (n*C + c)*hw + i of this thread, or the end marker; walk with `advance`.
struct Walk {
    e: u32,   // flattened position in [0, count)
    n: u32,
    i: u32,
    end: u32,
}

fn walk_start(chunk: u32, tid: u32) -> Walk {
    return walk_over(chunk * p.chunk, p.chunk, p.count, p.hw, tid);
}

fn advance(w: Walk) -> Walk {
    return step_over(w, p.hw, p.step_q, p.step_r);
}

// A walk over `count` positions of planes of `hw`, this workgroup's `len` from `begin`.
fn walk_over(begin: u32, len: u32, count: u32, hw: u32, tid: u32) -> Walk {
    let e = begin + tid;
    return Walk(e, e / hw, e % hw, min(begin + len, count));
}

// The walk's next position, WG on: sq = WG / hw whole planes and sr = WG % hw more.
fn step_over(w: Walk, hw: u32, sq: u32, sr: u32) -> Walk {
    var r = w;
    r.e = r.e + WG;
    r.n = r.n + sq;
    r.i = r.i + sr;
    if (r.i >= hw) {
        r.i = r.i - hw;
        r.n = r.n + 1u;
    }
    return r;
}

fn at(w: Walk, c: u32) -> u32 {
    return (w.n * p.c + c) * p.hw + w.i;
}

// A partial workgroup's sums s, summed over the workgroup, as partial `chunk` of row `row`.
fn write_partial(row: u32, chunk: u32, tid: u32, s: vec2<f32>) {
    let total = workgroup_sum(tid, s);
    if (tid == 0u) {
        part[row * p.chunks + chunk] = total;
    }
}

// `write_partial` of the G channels row .. row + G - 1 of a channel group.
fn write_group_partials(row: u32, chunk: u32, tid: u32, s: array<vec2<f32>, G>) {
    for (var g = 0u; g < G; g = g + 1u) {
        write_partial(row + g, chunk, tid, s[g]);
    }
}

// Per (chunk, channel): (sum of x - pivot, sum of (x - pivot)^2), pivot = the channel's first element.
@compute @workgroup_size(WG)
fn stats_partial(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) tid: u32) {
    let c = wg.y;
    let pivot = first(x[c * p.hw]);
    var s = vec2<f32>(0.0);
    for (var w = walk_start(wg.x, tid); w.e < w.end; w = advance(w)) {
        s = s + moment_item(V(x[at(w, c)]), pivot);
    }
    write_partial(c, wg.x, tid, s);
}

// `stats_partial` of both norms of a pair in one launch: grid rows 0 .. C are x's channels,
// C .. 2C x2's (each workgroup reads one of the two; one loop per buffer, as WGSL cannot hand a
// storage buffer to a function).
@compute @workgroup_size(WG)
fn stats_partial_pair(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) tid: u32) {
    var s = vec2<f32>(0.0);
    if (wg.y < p.c) {
        let c = wg.y;
        let pivot = first(x[c * p.hw]);
        for (var w = walk_start(wg.x, tid); w.e < w.end; w = advance(w)) {
            s = s + moment_item(V(x[at(w, c)]), pivot);
        }
    } else {
        let c = wg.y - p.c;
        let pivot = first(x2[c * p.hw]);
        for (var w = walk_start(wg.x, tid); w.e < w.end; w = advance(w)) {
            s = s + moment_item(V(x2[at(w, c)]), pivot);
        }
    }
    write_partial(wg.y, wg.x, tid, s);
}

// An item's share of its channel's (sum of x - pivot, sum of (x - pivot)^2).
fn moment_item(v: V, pivot: f32) -> vec2<f32> {
    let d = v - V(pivot);
    return vec2<f32>(item_sum(d), item_sum(d * d));
}

// Channel groups (`*_grouped`): where one (image, channel) plane is exactly
// one step of the workgroup (H * W / VW == WG items: 8x8 maps in lavapipe's 16-lane vec4
// variant), workgroup (chunk, group) walks the G channels G group .. G group + G - 1 image by
// image, images [chunk * p.chunk, ..) (p.chunk counts images here), so that it reads G planes
// in a row, where a channel's own walk reads 256 bytes and jumps to the next image: on a CPU
// adapter every step then lands on a page of its own beyond the prefetchers' reach, and such
// passes ran at half the rate of 16x16 maps of the same size. The partials and statistics are
// the per-channel ones the other passes write and read. The loops over a group's G channels have
// a constant count, so the compiler unrolls them and their arrays stay in registers (measured on
// lavapipe: as fast as the same loops written out by hand).
const G: u32 = 4u;

// The images of a grouped workgroup's chunk.
struct Span {
    n0: u32,
    n1: u32,
}

fn group_span(chunk: u32) -> Span {
    let n0 = chunk * p.chunk;
    return Span(n0, min(n0 + p.chunk, p.count / p.hw));
}

// Item tid of the plane (image n, channel c).
fn plane_item(n: u32, c: u32, tid: u32) -> u32 {
    return (n * p.c + c) * p.hw + tid;
}

// `stats_partial_pair` by channel groups: grid rows 0 .. C / G are x's groups, the rest x2's.
@compute @workgroup_size(WG)
fn stats_partial_pair_grouped(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) tid: u32) {
    let row = wg.y * G;
    let span = group_span(wg.x);
    var s: array<vec2<f32>, G>;
    var q: array<f32, G>;
    if (row < p.c) {
        for (var g = 0u; g < G; g = g + 1u) {
            q[g] = first(x[(row + g) * p.hw]);
        }
        for (var n = span.n0; n < span.n1; n = n + 1u) {
            let k = plane_item(n, row, tid);
            for (var g = 0u; g < G; g = g + 1u) {
                s[g] = s[g] + moment_item(V(x[k + g * p.hw]), q[g]);
            }
        }
    } else {
        let c = row - p.c;
        for (var g = 0u; g < G; g = g + 1u) {
            q[g] = first(x2[(c + g) * p.hw]);
        }
        for (var n = span.n0; n < span.n1; n = n + 1u) {
            let k = plane_item(n, c, tid);
            for (var g = 0u; g < G; g = g + 1u) {
                s[g] = s[g] + moment_item(V(x2[k + g * p.hw]), q[g]);
            }
        }
    }
    write_group_partials(row, wg.x, tid, s);
}

// `stats_partial` by channel groups.
@compute @workgroup_size(WG)
fn stats_partial_grouped(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) tid: u32) {
    let c = wg.y * G;
    let span = group_span(wg.x);
    var q: array<f32, G>;
    for (var g = 0u; g < G; g = g + 1u) {
        q[g] = first(x[(c + g) * p.hw]);
    }
    var s: array<vec2<f32>, G>;
    for (var n = span.n0; n < span.n1; n = n + 1u) {
        let k = plane_item(n, c, tid);
        for (var g = 0u; g < G; g = g + 1u) {
            s[g] = s[g] + moment_item(V(x[k + g * p.hw]), q[g]);
        }
    }
    write_group_partials(c, wg.x, tid, s);
}

// Statistics from the producing convolution's stores (src/ops/conv2d.rs, `ChannelMoments`,
// [C, tiles, 4]; the pair's two may have different tiles): each of its column tiles left, per channel, (sum of v - q, sum of (v - q)^2, q, count) about
// a pivot q of its own. One workgroup per channel (rows C .. 2C: the pair's x2, from
// tile_part2) moves them all onto the pivot the other passes use, the channel's first element
// P (sums of v - P = s + n d and of (v - P)^2 = s2 + 2 d s + n d^2, d = q - P), and writes them
// as the channel's one partial: the passes that follow then run with `parts` = 1 and never
// read x for its moments. P is tile 0's own pivot: the first output of the channel in tile 0
// is output 0 of image 0, as stored, which is exactly x's first element of the channel.
@compute @workgroup_size(WG)
fn stats_from_tiles(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) tid: u32) {
    var s = vec2<f32>(0.0);
    if (wg.y < p.c) {
        let c = wg.y;
        let tiles = arrayLength(&tile_part) / p.c;
        let pivot = tile_part[c * tiles].z;
        for (var k = tid; k < tiles; k = k + WG) {
            s = s + repivot(tile_part[c * tiles + k], pivot);
        }
    } else {
        let c = wg.y - p.c;
        let tiles = arrayLength(&tile_part2) / p.c;
        let pivot = tile_part2[c * tiles].z;
        for (var k = tid; k < tiles; k = k + WG) {
            s = s + repivot(tile_part2[c * tiles + k], pivot);
        }
    }
    let total = workgroup_sum(tid, s);
    if (tid == 0u) {
        part[wg.y] = total;
    }
}

// A tile's (sum of v - q, sum of (v - q)^2, q, n) as sums about `pivot` instead.
fn repivot(t: vec4<f32>, pivot: f32) -> vec2<f32> {
    let d = t.z - pivot;
    return vec2<f32>(t.x + t.w * d, t.y + d * (2.0 * t.x + t.w * d));
}

// Mean and biased variance of channel c from its partials.
fn channel_moments(c: u32) -> vec2<f32> {
    var s = vec2<f32>(0.0);
    for (var k = 0u; k < p.parts; k = k + 1u) {
        s = s + part_in[c * p.parts + k];
    }
    let m = elements();
    let d = s.x / m;
    return vec2<f32>(first(x[c * p.hw]) + d, max(s.y / m - d * d, 0.0));
}

fn write_stats(c: u32, mean: f32, var_: f32) {
    stats[c] = stats_of(c, mean, var_);
}

// Mean and biased variance of channel c from its partials, with the workgroup's lanes sharing
// the chunks; every thread of the workgroup gets them.
fn channel_moments_wg(c: u32, tid: u32) -> vec2<f32> {
    return moments(channel_sums_wg(c, tid), first(x[c * p.hw]));
}

// Row c of the partials summed, the workgroup's lanes sharing the chunks; in every thread.
fn channel_sums_wg(c: u32, tid: u32) -> vec2<f32> {
    var s = vec2<f32>(0.0);
    for (var k = tid; k < p.parts; k = k + WG) {
        s = s + part_in[c * p.parts + k];
    }
    return workgroup_sum_all(tid, s);
}

// Rows c (the pair's first norm) and C + c (its second) of the partials summed, as
// `channel_sums_wg` does for one.
fn pair_sums_wg(c: u32, tid: u32) -> vec4<f32> {
    var s = vec4<f32>(0.0);
    for (var k = tid; k < p.parts; k = k + WG) {
        s = s + vec4<f32>(part_in[c * p.parts + k], part_in[(p.c + c) * p.parts + k]);
    }
    return workgroup_sum4_all(tid, s);
}

// Mean and biased variance from a channel's summed partials t = (sum of x - pivot, sum of
// (x - pivot)^2).
fn moments(t: vec2<f32>, pivot: f32) -> vec2<f32> {
    let m = elements();
    let d = t.x / m;
    return vec2<f32>(pivot + d, max(t.y / m - d * d, 0.0));
}

fn stats_of(c: u32, mean: f32, var_: f32) -> vec4<f32> {
    return affine_stats(weight[c], bias[c], mean, var_);
}

// (mean, invstd, scale, shift) of a norm with this weight and bias.
fn affine_stats(w: f32, b: f32, mean: f32, var_: f32) -> vec4<f32> {
    let invstd = inverseSqrt(var_ + p.eps);
    let scale = w * invstd;
    return vec4<f32>(mean, invstd, scale, b - mean * scale);
}

// Channel c's running statistics after this batch's moments mv.
fn update_running(c: u32, mv: vec2<f32>) {
    let r = running_after(vec2<f32>(running_mean[c], running_var[c]), mv);
    running_mean[c] = r.x;
    running_var[c] = r.y;
}

// A running (mean, var) after this batch's moments mv: the unbiased variance, as PyTorch.
fn running_after(r: vec2<f32>, mv: vec2<f32>) -> vec2<f32> {
    let m = elements();
    let unbiased = mv.y * m / max(m - 1.0, 1.0);
    return vec2<f32>(
        (1.0 - p.momentum) * r.x + p.momentum * mv.x,
        (1.0 - p.momentum) * r.y + p.momentum * unbiased,
    );
}

// What `stats_finish_running` does for channel c, from inside an element pass: the channel's
// statistics for every thread; the first workgroup's thread 0 stores them and updates the
// running statistics (unless flags bit 2 is off: a replayed forward leaves them alone).
fn finish_running_in_pass(c: u32, chunk: u32, tid: u32) -> vec4<f32> {
    let mv = channel_moments_wg(c, tid);
    let s = stats_of(c, mv.x, mv.y);
    if (chunk == 0u && tid == 0u) {
        stats[c] = s;
        if ((p.flags & 4u) != 0u) {
            update_running(c, mv);
        }
    }
    return s;
}

// Train mode: batch statistics.
@compute @workgroup_size(64)
fn stats_finish(@builtin(global_invocation_id) gid: vec3<u32>) {
    let c = gid.x;
    if (c >= p.c) {
        return;
    }
    let mv = channel_moments(c);
    write_stats(c, mv.x, mv.y);
}

// Train mode with running statistics: also r = (1 - momentum) r + momentum * batch value, with
// the unbiased variance, as PyTorch does.
@compute @workgroup_size(64)
fn stats_finish_running(@builtin(global_invocation_id) gid: vec3<u32>) {
    let c = gid.x;
    if (c >= p.c) {
        return;
    }
    let mv = channel_moments(c);
    write_stats(c, mv.x, mv.y);
    update_running(c, mv);
}

// Eval mode: the running statistics.
@compute @workgroup_size(64)
fn stats_eval(@builtin(global_invocation_id) gid: vec3<u32>) {
    let c = gid.x;
    if (c >= p.c) {
        return;
    }
    write_stats(c, running_mean[c], running_var[c]);
}

fn activate(v: V) -> V {
    return select(v, max(v, V(0.0)), (p.flags & 2u) != 0u);
}

// y = act(x * scale[c] + shift[c]); grid as the partial passes', (chunk, channel).
@compute @workgroup_size(WG)
fn normalize(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) tid: u32) {
    let s = stats_in[wg.y];
    for (var w = walk_start(wg.x, tid); w.e < w.end; w = advance(w)) {
        let k = at(w, wg.y);
        out[k] = SV(activate(fma(V(x[k]), V(s.z), V(s.w))));
    }
}

// y = act(x * scale[c] + shift[c] + residual); grid as `normalize`.
@compute @workgroup_size(WG)
fn normalize_add(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) tid: u32) {
    let s = stats_in[wg.y];
    for (var w = walk_start(wg.x, tid); w.e < w.end; w = advance(w)) {
        let k = at(w, wg.y);
        out[k] = SV(activate(fma(V(x[k]), V(s.z), V(s.w)) + V(aux[k])));
    }
}

// `stats_finish_running` + `normalize` in one pass.
@compute @workgroup_size(WG)
fn normalize_finishing(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) tid: u32) {
    let s = finish_running_in_pass(wg.y, wg.x, tid);
    for (var w = walk_start(wg.x, tid); w.e < w.end; w = advance(w)) {
        normalize_item(at(w, wg.y), s);
    }
}

// out[k] = activate(bn(x)) at item k, with channel statistics s.
fn normalize_item(k: u32, s: vec4<f32>) {
    out[k] = SV(activate(fma(V(x[k]), V(s.z), V(s.w))));
}

// `normalize_finishing` by channel groups.
@compute @workgroup_size(WG)
fn normalize_finishing_grouped(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) tid: u32) {
    let c = wg.y * G;
    var st: array<vec4<f32>, G>;
    for (var g = 0u; g < G; g = g + 1u) {
        st[g] = finish_running_in_pass(c + g, wg.x, tid);
    }
    let span = group_span(wg.x);
    for (var n = span.n0; n < span.n1; n = n + 1u) {
        let k = plane_item(n, c, tid);
        for (var g = 0u; g < G; g = g + 1u) {
            normalize_item(k + g * p.hw, st[g]);
        }
    }
}

// `stats_finish_running` + `normalize_add` in one pass.
@compute @workgroup_size(WG)
fn normalize_add_finishing(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) tid: u32) {
    let s = finish_running_in_pass(wg.y, wg.x, tid);
    for (var w = walk_start(wg.x, tid); w.e < w.end; w = advance(w)) {
        let k = at(w, wg.y);
        out[k] = SV(activate(fma(V(x[k]), V(s.z), V(s.w)) + V(aux[k])));
    }
}

// y = relu(bn(x) + bn2(x2)) with both norms' statistics finished in the pass (the first's as
// `finish_running_in_pass`; the second's stored at stats[C + c]); grid as `normalize`, over C.
@compute @workgroup_size(WG)
fn normalize_pair_finishing(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) tid: u32) {
    let c = wg.y;
    let s = pair_stats_in_pass(c, wg.x, tid);
    for (var w = walk_start(wg.x, tid); w.e < w.end; w = advance(w)) {
        pair_out(at(w, c), s);
    }
}

// Both norms' statistics of a pair, (first, second).
struct PairStats {
    a: vec4<f32>,
    b: vec4<f32>,
}

// Channel c's pair statistics from its partials, for every thread; the chunk-0 workgroup's
// thread 0 stores them (the second's at stats[C + c]) and updates the running statistics.
fn pair_stats_in_pass(c: u32, chunk: u32, tid: u32) -> PairStats {
    let t = pair_sums_wg(c, tid);
    let mv = moments(t.xy, first(x[c * p.hw]));
    let mv2 = moments(t.zw, first(x2[c * p.hw]));
    let s1 = stats_of(c, mv.x, mv.y);
    let s2 = affine_stats(weight2[c], bias2[c], mv2.x, mv2.y);
    if (chunk == 0u && tid == 0u) {
        stats[c] = s1;
        stats[p.c + c] = s2;
        if ((p.flags & 4u) != 0u) {
            update_running(c, mv);
            let r2 = running_after(vec2<f32>(running_mean2[c], running_var2[c]), mv2);
            running_mean2[c] = r2.x;
            running_var2[c] = r2.y;
        }
    }
    return PairStats(s1, s2);
}

// out[k] = relu(bn(x) + bn2(x2)) at item k.
fn pair_out(k: u32, s: PairStats) {
    let z = fma(V(x2[k]), V(s.b.z), V(s.b.w));
    out[k] = SV(max(fma(V(x[k]), V(s.a.z), V(s.a.w)) + z, V(0.0)));
}

// `normalize_pair_finishing` by channel groups.
@compute @workgroup_size(WG)
fn normalize_pair_finishing_grouped(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) tid: u32) {
    let c = wg.y * G;
    var st: array<PairStats, G>;
    for (var g = 0u; g < G; g = g + 1u) {
        st[g] = pair_stats_in_pass(c + g, wg.x, tid);
    }
    let span = group_span(wg.x);
    for (var n = span.n0; n < span.n1; n = n + 1u) {
        let k = plane_item(n, c, tid);
        for (var g = 0u; g < G; g = g + 1u) {
            pair_out(k + g * p.hw, st[g]);
        }
    }
}

// Per (chunk, channel): (sum of dy, sum of dy * (x - mean)).
@compute @workgroup_size(WG)
fn grad_partial(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) tid: u32) {
    let c = wg.y;
    let st = stats_in[c];
    var s = vec2<f32>(0.0);
    for (var w = walk_start(wg.x, tid); w.e < w.end; w = advance(w)) {
        s = s + grad_item(at(w, c), st);
    }
    write_partial(c, wg.x, tid, s);
}

// Item k's share of (sum of dy, sum of dy * (x - mean)), st the forward statistics.
fn grad_item(k: u32, st: vec4<f32>) -> vec2<f32> {
    let g = V(dy[k]);
    return vec2<f32>(item_sum(g), item_sum(g * (V(x[k]) - V(st.x))));
}

// `grad_item`, or with `relu` `relu_grad_item`.
fn grad_item_relu_if(k: u32, st: vec4<f32>, relu: bool) -> vec2<f32> {
    let xv = V(x[k]);
    let d = V(dy[k]);
    let g = select(d, select(V(0.0), d, fma(xv, V(st.z), V(st.w)) > V(0.0)), relu);
    return vec2<f32>(item_sum(g), item_sum(g * (xv - V(st.x))));
}

// The statistics of the G channels c .. c + G - 1 of a channel group.
fn group_stats(c: u32) -> array<vec4<f32>, G> {
    var st: array<vec4<f32>, G>;
    for (var g = 0u; g < G; g = g + 1u) {
        st[g] = stats_in[c + g];
    }
    return st;
}

// `grad_partial` by channel groups, and with flags bit 1 `grad_partial_relu`'s: the mask is
// one select on the two loads both read.
@compute @workgroup_size(WG)
fn grad_partial_grouped(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) tid: u32) {
    let c = wg.y * G;
    let relu = (p.flags & 2u) != 0u;
    let st = group_stats(c);
    var s: array<vec2<f32>, G>;
    let span = group_span(wg.x);
    for (var n = span.n0; n < span.n1; n = n + 1u) {
        let k = plane_item(n, c, tid);
        for (var g = 0u; g < G; g = g + 1u) {
            s[g] = s[g] + grad_item_relu_if(k + g * p.hw, st[g], relu);
        }
    }
    write_group_partials(c, wg.x, tid, s);
}

// dy where the ReLU after the norm passed it (y > 0), else 0.
fn masked_dy(k: u32) -> V {
    return select(V(0.0), V(dy[k]), V(aux[k]) > V(0.0));
}

// `masked_dy` of a norm without a residual, from its input xv = x[k] and forward statistics s:
// y > 0 exactly where the forward's fma(x, scale, shift) was, so the mask is the forward's.
fn relu_dy(k: u32, xv: V, s: vec4<f32>) -> V {
    return select(V(0.0), V(dy[k]), fma(xv, V(s.z), V(s.w)) > V(0.0));
}

// `masked_dy` of the pair relu(bn(x) + bn2(x2)) from both inputs and both norms' forward
// statistics, in `normalize_pair_finishing`'s order of operations: the same mask as the stored
// output's, without reading it.
fn pair_dy(k: u32, xv: V, x2v: V, s: vec4<f32>, s2: vec4<f32>) -> V {
    let z = fma(x2v, V(s2.z), V(s2.w));
    return select(V(0.0), V(dy[k]), fma(xv, V(s.z), V(s.w)) + z > V(0.0));
}

// `grad_partial` of the masked gradient.
@compute @workgroup_size(WG)
fn grad_partial_masked(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) tid: u32) {
    let c = wg.y;
    let mean = stats_in[c].x;
    var s = vec2<f32>(0.0);
    for (var w = walk_start(wg.x, tid); w.e < w.end; w = advance(w)) {
        let k = at(w, c);
        let g = masked_dy(k);
        s = s + vec2<f32>(item_sum(g), item_sum(g * (V(x[k]) - V(mean))));
    }
    write_partial(c, wg.x, tid, s);
}

// `grad_partial_masked` without a residual: the mask from x (`relu_dy`), no y.
@compute @workgroup_size(WG)
fn grad_partial_relu(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) tid: u32) {
    let c = wg.y;
    let st = stats_in[c];
    var s = vec2<f32>(0.0);
    for (var w = walk_start(wg.x, tid); w.e < w.end; w = advance(w)) {
        s = s + relu_grad_item(at(w, c), st);
    }
    write_partial(c, wg.x, tid, s);
}

// `grad_item` of the gradient masked by the ReLU the forward's statistics st recompute.
fn relu_grad_item(k: u32, st: vec4<f32>) -> vec2<f32> {
    let xv = V(x[k]);
    let g = relu_dy(k, xv, st);
    return vec2<f32>(item_sum(g), item_sum(g * (xv - V(st.x))));
}

// Both norms of a pair (train mode): the masked gradient g = dy where y > 0 is both norms'
// output gradient, so per (chunk, channel) (sum of g, sum of g * (x - mean)) at row c and
// (sum of g, sum of g * (x2 - mean2)) at row C + c, from one read of dy and y.
@compute @workgroup_size(WG)
fn grad_partial_pair(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) tid: u32) {
    let c = wg.y;
    let st = pair_stats(c);
    var s = vec4<f32>(0.0);
    for (var w = walk_start(wg.x, tid); w.e < w.end; w = advance(w)) {
        s = s + pair_grad_item(at(w, c), st);
    }
    write_pair_partial(c, wg.x, tid, s);
}

// Item k's share of both norms' (sum of g, sum of g * (x - mean)), g the masked gradient.
fn pair_grad_item(k: u32, s: PairStats) -> vec4<f32> {
    let xv = V(x[k]);
    let x2v = V(x2[k]);
    let g = pair_dy(k, xv, x2v, s.a, s.b);
    let gs = item_sum(g);
    return vec4<f32>(gs, item_sum(g * (xv - V(s.a.x))), gs, item_sum(g * (x2v - V(s.b.x))));
}

// A workgroup's pair sums s as partial `chunk` of rows c and C + c.
fn write_pair_partial(c: u32, chunk: u32, tid: u32, s: vec4<f32>) {
    let total = workgroup_sum4_all(tid, s);
    if (tid == 0u) {
        part[c * p.chunks + chunk] = total.xy;
        part[(p.c + c) * p.chunks + chunk] = total.zw;
    }
}

// The forward statistics of channel c's pair.
fn pair_stats(c: u32) -> PairStats {
    return PairStats(stats_in[c], stats_in[p.c + c]);
}

// `grad_partial_pair` by channel groups.
@compute @workgroup_size(WG)
fn grad_partial_pair_grouped(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) tid: u32) {
    let c = wg.y * G;
    var st: array<PairStats, G>;
    for (var g = 0u; g < G; g = g + 1u) {
        st[g] = pair_stats(c + g);
    }
    var s: array<vec4<f32>, G>;
    let span = group_span(wg.x);
    for (var n = span.n0; n < span.n1; n = n + 1u) {
        let k = plane_item(n, c, tid);
        for (var g = 0u; g < G; g = g + 1u) {
            s[g] = s[g] + pair_grad_item(k + g * p.hw, st[g]);
        }
    }
    for (var g = 0u; g < G; g = g + 1u) {
        write_pair_partial(c + g, wg.x, tid, s[g]);
    }
}

// The input-gradient coefficients of channel c from its gradient sums s = (sum dy, sum dy *
// (x - mean)) and dw = sum dy * xhat.
fn grad_coef(c: u32, s: vec2<f32>, dw: f32) -> vec4<f32> {
    let st = stats_in[c];
    let k1 = weight[c] * st.y;
    if ((p.flags & 1u) == 0u) {
        return vec4<f32>(k1, 0.0, 0.0, 0.0);
    }
    return train_coef(st, k1, s, dw);
}

// Train mode's coefficients from the forward statistics st, k1 = weight * invstd and the sums:
// dx = k1 (dy - mean(dy) - xhat mean(dy xhat)), xhat = (x - mean) invstd.
fn train_coef(st: vec4<f32>, k1: f32, s: vec2<f32>, dw: f32) -> vec4<f32> {
    let m = elements();
    let k2 = -k1 * st.y * dw / m;
    return vec4<f32>(k1, k2, -k1 * s.x / m - k2 * st.x, 0.0);
}

// dbias = sum dy, dweight = sum dy * xhat, and the input-gradient coefficients per channel.
@compute @workgroup_size(64)
fn grad_finish(@builtin(global_invocation_id) gid: vec3<u32>) {
    let c = gid.x;
    if (c >= p.c) {
        return;
    }
    var s = vec2<f32>(0.0);
    for (var k = 0u; k < p.parts; k = k + 1u) {
        s = s + part_in[c * p.parts + k];
    }
    let dw = s.y * stats_in[c].y;
    dweight[c] = dw;
    dbias[c] = s.x;
    stats[c] = grad_coef(c, s, dw);
}

// What `grad_finish` does for channel c, from inside an element pass: the coefficients for
// every thread; the first workgroup's thread 0 stores dweight and dbias.
fn grad_finish_in_pass(c: u32, chunk: u32, tid: u32) -> vec4<f32> {
    let t = channel_sums_wg(c, tid);
    let dw = t.y * stats_in[c].y;
    if (chunk == 0u && tid == 0u) {
        dweight[c] = dw;
        dbias[c] = t.x;
    }
    return grad_coef(c, t, dw);
}

// Eval mode without parameter gradients: only dx = dy * scale.
@compute @workgroup_size(64)
fn grad_coef_eval(@builtin(global_invocation_id) gid: vec3<u32>) {
    let c = gid.x;
    if (c >= p.c) {
        return;
    }
    stats[c] = vec4<f32>(stats_in[c].z, 0.0, 0.0, 0.0);
}

// dx = k1 dy + k2 x + k3; grid as `normalize`.
@compute @workgroup_size(WG)
fn grad_input(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) tid: u32) {
    let c = stats_in[wg.y];
    for (var w = walk_start(wg.x, tid); w.e < w.end; w = advance(w)) {
        let k = at(w, wg.y);
        out[k] = SV(fma(V(c.x), V(dy[k]), fma(V(c.y), V(x[k]), V(c.z))));
    }
}

// `grad_input` of the masked gradient.
@compute @workgroup_size(WG)
fn grad_input_masked(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) tid: u32) {
    let c = stats_in[wg.y];
    for (var w = walk_start(wg.x, tid); w.e < w.end; w = advance(w)) {
        let k = at(w, wg.y);
        out[k] = SV(fma(V(c.x), masked_dy(k), fma(V(c.y), V(x[k]), V(c.z))));
    }
}

// `grad_input_masked`, and the masked gradient itself as the residual's gradient.
@compute @workgroup_size(WG)
fn grad_input_masked_add(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) tid: u32) {
    let c = stats_in[wg.y];
    for (var w = walk_start(wg.x, tid); w.e < w.end; w = advance(w)) {
        let k = at(w, wg.y);
        let g = masked_dy(k);
        out[k] = SV(fma(V(c.x), g, fma(V(c.y), V(x[k]), V(c.z))));
        dresidual[k] = SV(g);
    }
}

// `grad_finish` + `grad_input` in one pass.
@compute @workgroup_size(WG)
fn grad_input_finishing(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) tid: u32) {
    let c = grad_finish_in_pass(wg.y, wg.x, tid);
    for (var w = walk_start(wg.x, tid); w.e < w.end; w = advance(w)) {
        grad_input_item(at(w, wg.y), c);
    }
}

// dx = k1 dy + k2 x + k3 at item k, c = (k1, k2, k3).
fn grad_input_item(k: u32, c: vec4<f32>) {
    out[k] = SV(fma(V(c.x), V(dy[k]), fma(V(c.y), V(x[k]), V(c.z))));
}

// What a grouped input-gradient pass keeps of each channel c .. c + G - 1 of its group: the
// finished coefficients (k1, k2, k3) of `grad_finish_in_pass` and the channel's statistics.
struct GroupGrad {
    f: array<vec4<f32>, G>,
    st: array<vec4<f32>, G>,
}

fn group_grad(c: u32, chunk: u32, tid: u32) -> GroupGrad {
    var f: array<vec4<f32>, G>;
    for (var g = 0u; g < G; g = g + 1u) {
        f[g] = grad_finish_in_pass(c + g, chunk, tid);
    }
    return GroupGrad(f, group_stats(c));
}

// `grad_input_finishing` by channel groups, and with flags bit 1 `grad_input_relu_finishing`'s.
@compute @workgroup_size(WG)
fn grad_input_finishing_grouped(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) tid: u32) {
    let c = wg.y * G;
    let relu = (p.flags & 2u) != 0u;
    let gg = group_grad(c, wg.x, tid);
    let span = group_span(wg.x);
    for (var n = span.n0; n < span.n1; n = n + 1u) {
        let k = plane_item(n, c, tid);
        for (var g = 0u; g < G; g = g + 1u) {
            grad_input_item_relu_if(k + g * p.hw, gg.f[g], gg.st[g], relu);
        }
    }
}

// `grad_input_item`, or with `relu` `relu_grad_input_item`.
fn grad_input_item_relu_if(k: u32, c: vec4<f32>, st: vec4<f32>, relu: bool) {
    let xv = V(x[k]);
    let d = V(dy[k]);
    let g = select(d, select(V(0.0), d, fma(xv, V(st.z), V(st.w)) > V(0.0)), relu);
    out[k] = SV(fma(V(c.x), g, fma(V(c.y), xv, V(c.z))));
}

// `grad_finish` + `grad_input_masked` in one pass.
@compute @workgroup_size(WG)
fn grad_input_masked_finishing(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) tid: u32) {
    let c = grad_finish_in_pass(wg.y, wg.x, tid);
    for (var w = walk_start(wg.x, tid); w.e < w.end; w = advance(w)) {
        let k = at(w, wg.y);
        out[k] = SV(fma(V(c.x), masked_dy(k), fma(V(c.y), V(x[k]), V(c.z))));
    }
}

// `grad_input_masked_finishing` without a residual: the mask from x (`relu_dy`), no y.
@compute @workgroup_size(WG)
fn grad_input_relu_finishing(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) tid: u32) {
    let c = grad_finish_in_pass(wg.y, wg.x, tid);
    let st = stats_in[wg.y];
    for (var w = walk_start(wg.x, tid); w.e < w.end; w = advance(w)) {
        relu_grad_input_item(at(w, wg.y), c, st);
    }
}

// `grad_input_item` of the gradient masked by the ReLU that st recomputes.
fn relu_grad_input_item(k: u32, c: vec4<f32>, st: vec4<f32>) {
    let xv = V(x[k]);
    out[k] = SV(fma(V(c.x), relu_dy(k, xv, st), fma(V(c.y), xv, V(c.z))));
}

// `grad_finish` + `grad_input_masked_add` in one pass.
@compute @workgroup_size(WG)
fn grad_input_masked_add_finishing(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(local_invocation_index) tid: u32,
) {
    let c = grad_finish_in_pass(wg.y, wg.x, tid);
    for (var w = walk_start(wg.x, tid); w.e < w.end; w = advance(w)) {
        let k = at(w, wg.y);
        let g = masked_dy(k);
        out[k] = SV(fma(V(c.x), g, fma(V(c.y), V(x[k]), V(c.z))));
        dresidual[k] = SV(g);
    }
}

// Both input gradients of a pair, dx and dx2, from the masked gradient, with both norms'
// sums finished in the pass (dweight, dbias, dweight2, dbias2 from each channel's first
// workgroup); grid as `normalize`, over C. k1 = weight * invstd is the forward's scale.
@compute @workgroup_size(WG)
fn grad_input_pair_finishing(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) tid: u32) {
    let c = wg.y;
    let f = pair_coef_in_pass(c, wg.x, tid);
    for (var w = walk_start(wg.x, tid); w.e < w.end; w = advance(w)) {
        pair_grad_input(at(w, c), f);
    }
}

// A pair channel's forward statistics and input-gradient coefficients.
struct PairCoef {
    st: PairStats,
    k: vec4<f32>,
    k2: vec4<f32>,
}

// Channel c's pair coefficients from its gradient partials, for every thread; the chunk-0
// workgroup's thread 0 stores both norms' dweight and dbias.
fn pair_coef_in_pass(c: u32, chunk: u32, tid: u32) -> PairCoef {
    let t = pair_sums_wg(c, tid);
    let st = pair_stats(c);
    let dw = t.y * st.a.y;
    let dw2 = t.w * st.b.y;
    if (chunk == 0u && tid == 0u) {
        dweight[c] = dw;
        dbias[c] = t.x;
        dweight2[c] = dw2;
        dbias2[c] = t.z;
    }
    return PairCoef(st, train_coef(st.a, st.a.z, t.xy, dw), train_coef(st.b, st.b.z, t.zw, dw2));
}

// Both input gradients at item i.
fn pair_grad_input(i: u32, f: PairCoef) {
    let xv = V(x[i]);
    let x2v = V(x2[i]);
    let g = pair_dy(i, xv, x2v, f.st.a, f.st.b);
    out[i] = SV(fma(V(f.k.x), g, fma(V(f.k.y), xv, V(f.k.z))));
    dx2[i] = SV(fma(V(f.k2.x), g, fma(V(f.k2.y), x2v, V(f.k2.z))));
}

// `grad_input_pair_finishing` by channel groups.
@compute @workgroup_size(WG)
fn grad_input_pair_finishing_grouped(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) tid: u32) {
    let c = wg.y * G;
    var f: array<PairCoef, G>;
    for (var g = 0u; g < G; g = g + 1u) {
        f[g] = pair_coef_in_pass(c + g, wg.x, tid);
    }
    let span = group_span(wg.x);
    for (var n = span.n0; n < span.n1; n = n + 1u) {
        let k = plane_item(n, c, tid);
        for (var g = 0u; g < G; g = g + 1u) {
            pair_grad_input(k + g * p.hw, f[g]);
        }
    }
}

// 2x2 average pooling after a norm and its ReLU, y = avgpool2(relu(bn(x))), in the norm's own
// passes (a ResNet stem's last norm, a stride-2 block's middle one): relu(bn(x)) is never
// stored, and the backward reads the pooled gradient (a quarter of each to its 2x2 inputs)
// instead of a full-size one. A unit is one input item, four columns, of rows 2 ph and 2 ph + 1:
// two pooled outputs. src/ops/batchnorm.rs runs these passes only in the vectorised variants (W a
// multiple of 4, H even); in the scalar ones they compile (`item4` splats) but never run.

fn pool_walk_start(chunk: u32, tid: u32) -> Walk {
    return walk_over(chunk * p.out_chunk, p.out_chunk, p.out_count, p.out_hw, tid);
}

// `stats_finish_running` + y = avgpool2(relu(x * scale + shift)); grid as `normalize`.
@compute @workgroup_size(WG)
fn normalize_relu_pool_finishing(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) tid: u32) {
    let c = wg.y;
    let s = finish_running_in_pass(c, wg.x, tid);
    let scale = vec4<f32>(s.z);
    let shift = vec4<f32>(s.w);
    let sq = WG / p.out_hw;
    let sr = WG % p.out_hw;
    for (var w = pool_walk_start(wg.x, tid); w.e < w.end; w = step_over(w, p.out_hw, sq, sr)) {
        // Unit (ph, q) = i reads items 2 ph * row4 + q and the one a row below.
        let top = (w.n * p.c + c) * p.hw + 2u * w.i - w.i % p.row4;
        let a = max(fma(item4(x[top]), scale, shift), vec4<f32>(0.0));
        let b = max(fma(item4(x[top + p.row4]), scale, shift), vec4<f32>(0.0));
        let t = a + b;
        out2[(w.n * p.c + c) * p.out_hw + w.i] = vec2<S>(vec2<f32>(t.x + t.y, t.z + t.w) * 0.25);
    }
}

// The gradient of relu(bn(x)) at item (n, i) of channel c from the pooled gradient, masked
// where the forward's x * scale + shift was not positive.
fn pooled_relu_dy(n: u32, i: u32, c: u32, xv: vec4<f32>, st: vec4<f32>) -> vec4<f32> {
    let h = i / p.row4;
    let q = i - h * p.row4;
    let g = vec2<f32>(dy2[(n * p.c + c) * p.out_hw + (h >> 1u) * p.row4 + q]) * 0.25;
    let on = fma(xv, vec4<f32>(st.z), vec4<f32>(st.w)) > vec4<f32>(0.0);
    return select(vec4<f32>(0.0), vec4<f32>(g.x, g.x, g.y, g.y), on);
}

// `grad_partial_relu` with the gradient from the pooled one.
@compute @workgroup_size(WG)
fn grad_partial_relu_pool(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) tid: u32) {
    let c = wg.y;
    let st = stats_in[c];
    var s = vec2<f32>(0.0);
    for (var w = walk_start(wg.x, tid); w.e < w.end; w = advance(w)) {
        s = s + pooled_grad_item(at(w, c), w.n, w.i, c, st);
    }
    write_partial(c, wg.x, tid, s);
}

// Item k = (image n, item i) of channel c's share of its pooled gradient sums.
fn pooled_grad_item(k: u32, n: u32, i: u32, c: u32, st: vec4<f32>) -> vec2<f32> {
    let xv = item4(x[k]);
    let g = pooled_relu_dy(n, i, c, xv, st);
    return vec2<f32>(dot(g, vec4<f32>(1.0)), dot(g, xv - vec4<f32>(st.x)));
}

// `grad_partial_relu_pool` by channel groups (a plane of one workgroup step: item i = tid).
@compute @workgroup_size(WG)
fn grad_partial_relu_pool_grouped(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) tid: u32) {
    let c = wg.y * G;
    let st = group_stats(c);
    var s: array<vec2<f32>, G>;
    let span = group_span(wg.x);
    for (var n = span.n0; n < span.n1; n = n + 1u) {
        let k = plane_item(n, c, tid);
        for (var g = 0u; g < G; g = g + 1u) {
            s[g] = s[g] + pooled_grad_item(k + g * p.hw, n, tid, c + g, st[g]);
        }
    }
    write_group_partials(c, wg.x, tid, s);
}

// `grad_input_relu_finishing` with the gradient from the pooled one.
@compute @workgroup_size(WG)
fn grad_input_relu_pool_finishing(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) tid: u32) {
    let c = wg.y;
    let k = grad_finish_in_pass(c, wg.x, tid);
    let st = stats_in[c];
    for (var w = walk_start(wg.x, tid); w.e < w.end; w = advance(w)) {
        pooled_grad_input_item(at(w, c), w.n, w.i, c, k, st);
    }
}

// dx at item k = (image n, item i) of channel c from the pooled gradient, coefficients k.
fn pooled_grad_input_item(k: u32, n: u32, i: u32, c: u32, f: vec4<f32>, st: vec4<f32>) {
    let xv = item4(x[k]);
    let g = pooled_relu_dy(n, i, c, xv, st);
    out[k] = SV(from4(fma(vec4<f32>(f.x), g, fma(vec4<f32>(f.y), xv, vec4<f32>(f.z)))));
}

// `grad_input_relu_pool_finishing` by channel groups.
@compute @workgroup_size(WG)
fn grad_input_relu_pool_finishing_grouped(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) tid: u32) {
    let c = wg.y * G;
    let gg = group_grad(c, wg.x, tid);
    let span = group_span(wg.x);
    for (var n = span.n0; n < span.n1; n = n + 1u) {
        let k = plane_item(n, c, tid);
        for (var g = 0u; g < G; g = g + 1u) {
            pooled_grad_input_item(k + g * p.hw, n, tid, c + g, gg.f[g], gg.st[g]);
        }
    }
}

// An eval-mode norm folded into the convolution before it (no bias of its own):
// W'[c, ...] = W[c, ...] * scale[c] and b'[c] = shift[c], so conv(x, W') + b' = bn(conv(x, W)).
// One thread per weight element: p.count of them, p.hw per output channel, p.chunk per grid row.
@compute @workgroup_size(64)
fn fold_into_conv(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x + gid.y * p.chunk;
    if (i >= p.count) {
        return;
    }
    let c = i / p.hw;
    let s = stats_in[c];
    folded_weight[i] = conv_weight[i] * s.z;
    if (i % p.hw == 0u) {
        folded_bias[c] = s.w;
    }
}
