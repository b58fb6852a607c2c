// @ENABLE
// conv2d (NCHW, stride, zero padding, no groups) forward, backward-data and backward-weight as
// implicit GEMMs, for CPU adapters with fixed-width subgroups (lavapipe). The GEMM operands are
// gathered from the tensors on the fly; no im2col buffer is ever written.
//
//   forward        Y[co, (n,oh,ow)]   = sum over (kh,kw,ci) of  W[co, ci, kh, kw] X[n, ci, ih, iw]
//   backward-data  dX[ci, (n,ih,iw)]  = sum over (kh,kw,co) of  W[co, ci, kh, kw] dY[n, co, oh, ow]
//   backward-wt    dW[co, (ci,kh,kw)] = sum over (n,oh,ow)  of  dY[n, co, oh, ow] X[n, ci, ih, iw]
//
// The tiling is the subgroup matmul's (shaders/matmul_subgroup.wgsl): one workgroup is one
// subgroup; each lane loads a different slice of the row operand and shares it across the
// subgroup with subgroupBroadcast, and owns its own columns of the column operand, so every float
// loaded (on lavapipe a per-lane loop of several cycles) feeds many FMAs. A workgroup computes
// ROWS = LANES*RA rows by COLS = 4*LANES*NB columns.
//
// The reduction loops are ordered so that the gather index arithmetic leaves the inner loop:
// forward and backward-data walk the kernel taps (kh, kw) outside and the channels inside, so a
// column's input offset and padding test are computed once per tap; backward-weight walks the
// output positions with a carried (n, oh, ow) counter instead of dividing.
//
// This file is a template: src/ops/conv2d.rs writes the straight-line code at the `@...` markers
// (per-column setup, accumulators, one reduction step, stores) and the constants below. As it
// stands it is valid WGSL that computes nothing.
const LANES: u32 = 8u;
const ROWS: u32 = 32u;        // LANES * RA
const COLS: u32 = 32u;        // 4 * LANES * NB

// @part conv2d_params

// ---- forward: columns are output positions (n, oh, ow) ----

struct FwdCol {
    ok: bool,
    xbase: u32, // n * cin * h * w
    ybase: u32, // n * cout * oh * ow + oh_ * ow + ow_
    ih0: i32,
    iw0: i32,
}

fn fwd_col(col: u32) -> FwdCol {
    let plane = p.oh * p.ow;
    let c = min(col, p.n - 1u);
    let n = c / plane;
    let pos = c % plane;
    let oy = pos / p.ow;
    let ox = pos % p.ow;
    return FwdCol(
        col < p.n,
        n * p.cin * p.h * p.w,
        n * p.cout * plane + pos,
        i32(oy * p.stride) - i32(p.pad),
        i32(ox * p.stride) - i32(p.pad),
    );
}

struct Tap {
    ok: bool,
    off: u32,
}

fn fwd_tap(c: FwdCol, kh: u32, kw: u32) -> Tap {
    let ih = c.ih0 + i32(kh);
    let iw = c.iw0 + i32(kw);
    let ok = c.ok && ih >= 0 && ih < i32(p.h) && iw >= 0 && iw < i32(p.w);
    return Tap(ok, select(0u, c.xbase + u32(ih) * p.w + u32(iw), ok));
}

// X[n, ci, ih, iw] at a tap; `cof` = min(ci, cin-1) * h * w, `cin_ok` = ci < cin (both uniform).
fn fwd_b(t: Tap, cof: u32, cin_ok: bool) -> f32 {
    return select(0.0, f32(x[t.off + cof]), t.ok && cin_ok);
}

// W[row, ci, tap] with `arow` = min(row, m-1) * cin * kh * kw, `wof` = min(ci, cin-1) * kh * kw + tap.
fn fwd_a(arow: u32, wof: u32) -> f32 {
    return f32(wt[arow + wof]);
}

fn fwd_store(c: FwdCol, row: u32, v: f32) {
    if (row < p.m && c.ok) {
        let idx = c.ybase + row * p.oh * p.ow;
        out[idx] = O(forward_epilogue(idx, row, v));
    }
}

@compute @workgroup_size(LANES, 1, 1)
fn conv2d_forward(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(subgroup_invocation_id) lane: u32,
) {
    // Every lane stays active to the end: subgroupBroadcast needs all of them.
    let row0 = wg.y * ROWS;
    let col0 = (wg.x + wg.z * p.gx) * COLS + lane * 4u;
    let taps = p.kh * p.kw;
    // @FWD_SETUP
    // @DECLARE
    for (var kh = 0u; kh < p.kh; kh = kh + 1u) {
        for (var kw = 0u; kw < p.kw; kw = kw + 1u) {
            let tap = kh * p.kw + kw;
            // @FWD_TAP
            for (var ci = 0u; ci < p.cin; ci = ci + 4u) {
                // @FWD_STEP
            }
        }
    }
    // @FWD_STORE
}

// ---- backward-data: columns are input positions (n, ih, iw) ----

struct BdCol {
    ok: bool,
    gbase: u32, // n * cout * oh * ow
    xout: u32,  // n * cin * h * w + ih * w + iw
    ih: i32,
    iw: i32,
}

fn bd_col(col: u32) -> BdCol {
    let plane = p.h * p.w;
    let c = min(col, p.n - 1u);
    let n = c / plane;
    let pos = c % plane;
    return BdCol(
        col < p.n,
        n * p.cout * p.oh * p.ow,
        n * p.cin * plane + pos,
        i32(pos / p.w) + i32(p.pad),
        i32(pos % p.w) + i32(p.pad),
    );
}

// The output position that tap (kh, kw) of input position (ih, iw) came from, if any:
// oh * stride - pad + kh = ih.
fn bd_tap(c: BdCol, kh: u32, kw: u32) -> Tap {
    let ny = c.ih - i32(kh);
    let nx = c.iw - i32(kw);
    let s = i32(p.stride);
    var oy = ny;
    var ox = nx;
    var ok = c.ok && ny >= 0 && nx >= 0;
    if (p.stride != 1u) {
        oy = ny / s;
        ox = nx / s;
        ok = ok && oy * s == ny && ox * s == nx;
    }
    ok = ok && oy < i32(p.oh) && ox < i32(p.ow);
    return Tap(ok, select(0u, c.gbase + u32(oy) * p.ow + u32(ox), ok));
}

// dY[n, co, oh, ow] at a tap; `cof` = min(co, cout-1) * oh * ow.
fn bd_b(t: Tap, cof: u32, co_ok: bool) -> f32 {
    return select(0.0, f32(gy[t.off + cof]), t.ok && co_ok);
}

// W[co, row, tap] with `arow` = min(row, m-1) * kh * kw, `wof` = min(co, cout-1) * cin * kh * kw + tap.
fn bd_a(arow: u32, wof: u32) -> f32 {
    return f32(wt[arow + wof]);
}

fn bd_store(c: BdCol, row: u32, v: f32) {
    if (row < p.m && c.ok) {
        out[c.xout + row * p.h * p.w] = O(v);
    }
}

@compute @workgroup_size(LANES, 1, 1)
fn conv2d_backward_data(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(subgroup_invocation_id) lane: u32,
) {
    let row0 = wg.y * ROWS;
    let col0 = (wg.x + wg.z * p.gx) * COLS + lane * 4u;
    let taps = p.kh * p.kw;
    // @BD_SETUP
    // @DECLARE
    for (var kh = 0u; kh < p.kh; kh = kh + 1u) {
        for (var kw = 0u; kw < p.kw; kw = kw + 1u) {
            let tap = kh * p.kw + kw;
            // @BD_TAP
            for (var co = 0u; co < p.cout; co = co + 4u) {
                // @BD_STEP
            }
        }
    }
    // @BD_STORE
}

// ---- whole fours ----
//
// Where a lane's 4 columns are 4 consecutive elements of one row or plane (the vector windows,
// and the gathering passes' `Quads` in src/ops/conv2d.rs), the kernels read X and dY and write
// the output as vec4s: the same tensors bound a second time, as arrays of fours.

@group(0) @binding(6) var<storage, read> x4: array<vec4<S>>;
@group(0) @binding(7) var<storage, read> gy4: array<vec4<S>>;
@group(0) @binding(8) var<storage, read_write> out4: array<vec4<O>>;

// X at a tap of 4 consecutive columns of one plane (a 1x1 stride-1 unpadded forward), from
// the first column's tap; `cof` and `cin_ok` as fwd_b's.
fn fwd_b4(t: Tap, cof: u32, cin_ok: bool) -> vec4<f32> {
    let ok = t.ok && cin_ok;
    return select(vec4<f32>(0.0), vec4<f32>(x4[select(0u, t.off + cof, ok) / 4u]), ok);
}

// dY at the tap of 4 consecutive columns (a 1x1 stride-1 unpadded data gradient).
fn bd_b4(t: Tap, cof: u32, co_ok: bool) -> vec4<f32> {
    let ok = t.ok && co_ok;
    return select(vec4<f32>(0.0), vec4<f32>(gy4[select(0u, t.off + cof, ok) / 4u]), ok);
}

// The stores of 4 consecutive outputs, whole and aligned, as one vec4: fwd_store's epilogue on
// four outputs (the residual, bound in gy's slot, read as a vec4 too), and bd_store's.
fn fwd_store4(c: FwdCol, row: u32, v: vec4<f32>) {
    if (row < p.m && c.ok) {
        let i = (c.ybase + row * p.oh * p.ow) / 4u;
        var y = v;
        if (p.has_bias != 0u) {
            y = y + vec4<f32>(f32(bias[row]));
        }
        if ((p.flags & 1u) != 0u) {
            y = y + vec4<f32>(gy4[i]);
        }
        if ((p.flags & 2u) != 0u) {
            y = max(y, vec4<f32>(0.0));
        }
        out4[i] = vec4<O>(y);
    }
}

fn bd_store4(c: BdCol, row: u32, v: vec4<f32>) {
    if (row < p.m && c.ok) {
        out4[(c.xout + row * p.h * p.w) / 4u] = vec4<O>(v);
    }
}

// @MOMENTS_BEGIN
// ---- the output's moments for a train-mode BatchNorm that follows (src/ops/conv2d.rs,
// `ChannelMoments`; kept only by the programs generated with them) ----
// @part output_moments
// @MOMENTS_END

// @WINDOW_BEGIN
// ---- forward and (stride 1) backward-data with a sliding window ----
//
// When a lane's 4 columns are 4 consecutive positions of one row (the row width a multiple of
// 4: ow forward, w backward-data), the KW taps of one kernel row read only 3 * stride + KW
// distinct values per channel, where the entry points above gather 4 * KW. These walk kh
// outside, the channels in the middle and the KW taps (unrolled, KW and the stride fixed per
// program) inside: each channel's window is loaded once per kh and slid across the taps. The
// window elements' bounds tests are made once per kh. Only programs generated with a window
// keep this region, and the backward-data part only at stride 1.

// The backward-data window element dx columns from (ih, iw) (stride 1): the output position
// (ih - kh, iw + dx), with pad already in (ih, iw).
fn bd_win(c: BdCol, kh: u32, dx: i32) -> Tap {
    let ny = c.ih - i32(kh);
    let nx = c.iw + dx;
    let ok = c.ok && ny >= 0 && nx >= 0 && ny < i32(p.oh) && nx < i32(p.ow);
    return Tap(ok, select(0u, c.gbase + u32(ny) * p.ow + u32(nx), ok));
}

// ---- vector windows (src/ops/conv2d.rs, VectorWindow) ----
//
// Where the row read is the row written times the stride, a lane's own inputs of one row (4 *
// stride of them, starting at `col` = its first column * stride) are whole aligned fours, loaded
// as vectors; the values left and right of them are its neighbour lanes' (subgroup shuffles), or
// the row's zero padding (`left`, `right` false), or at the tile's edges loaded one by one.
// The same tensors are bound a second time as vectors (x4, gy4, above).

struct VRow {
    ok: bool,
    base: u32,   // index of the lane's first own element (plane offset 0)
    left: bool,  // values exist left of the lane's own (not the row's padding)
    right: bool, // values exist right of them
}

fn fwd_vrow(c: FwdCol, kh: u32) -> VRow {
    let ih = c.ih0 + i32(kh);
    let ok = c.ok && ih >= 0 && ih < i32(p.h);
    let col = u32(c.iw0 + i32(p.pad));
    return VRow(ok, select(0u, c.xbase + u32(ih) * p.w + col, ok), col > 0u, col + 4u * p.stride < p.w);
}

// The lane's k-th own four of channel plane `cof` (zero outside the map or past the channels).
fn fwd_v(r: VRow, cof: u32, cok: bool, k: u32) -> vec4<f32> {
    return select(vec4<f32>(0.0), vec4<f32>(x4[(r.base + cof) / 4u + k]), r.ok && cok);
}

// Element e left of the lane's own (`first`, the tile's first lane) or right of them.
fn fwd_edge(r: VRow, cof: u32, cok: bool, first: bool, e: u32) -> f32 {
    let ok = r.ok && cok && select(r.right, r.left, first);
    let idx = select(r.base + 4u * p.stride + e, r.base + e - p.pad, first) + cof;
    return select(0.0, f32(x[select(0u, idx, ok)]), ok);
}

// The data gradient's (stride 1): dY's row ih - kh (pad in ih), from column iw.
fn bd_vrow(c: BdCol, kh: u32) -> VRow {
    let ny = c.ih - i32(kh);
    let ok = c.ok && ny >= 0 && ny < i32(p.oh);
    let col = u32(c.iw - i32(p.pad));
    return VRow(ok, select(0u, c.gbase + u32(ny) * p.ow + col, ok), col > 0u, col + 4u < p.ow);
}

fn bd_v(r: VRow, cof: u32, cok: bool, k: u32) -> vec4<f32> {
    return select(vec4<f32>(0.0), vec4<f32>(gy4[(r.base + cof) / 4u + k]), r.ok && cok);
}

fn bd_edge(r: VRow, cof: u32, cok: bool, first: bool, e: u32) -> f32 {
    let ok = r.ok && cok && select(r.right, r.left, first);
    let idx = select(r.base + 4u + e, r.base + e - p.pad, first) + cof;
    return select(0.0, f32(gy[select(0u, idx, ok)]), ok);
}


@compute @workgroup_size(LANES, 1, 1)
fn conv2d_forward_window(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(subgroup_invocation_id) lane: u32,
) {
    let row0 = wg.y * ROWS;
    let col0 = (wg.x + wg.z * p.gx) * COLS + lane * 4u;
    let taps = p.kh * p.kw;
    // @FWD_SETUP
    // @DECLARE
    for (var kh = 0u; kh < p.kh; kh = kh + 1u) {
        let tap = kh * p.kw;
        // @FWDW_ROW
        for (var ci = 0u; ci < p.cin; ci = ci + 4u) {
            // @FWDW_STEP
        }
    }
    // @FWDW_STORE
}

// @BDWIN_BEGIN
@compute @workgroup_size(LANES, 1, 1)
fn conv2d_backward_data_window(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(subgroup_invocation_id) lane: u32,
) {
    let row0 = wg.y * ROWS;
    let col0 = (wg.x + wg.z * p.gx) * COLS + lane * 4u;
    let taps = p.kh * p.kw;
    // @BD_SETUP
    // @DECLARE
    for (var kh = 0u; kh < p.kh; kh = kh + 1u) {
        let tap = kh * p.kw;
        // @BDW_ROW
        for (var co = 0u; co < p.cout; co = co + 4u) {
            // @BDW_STEP
        }
    }
    // @BDW_STORE
}
// @BDWIN_END
// @WINDOW_END

// ---- backward-weight: columns are weight entries (ci, kh, kw), K runs over (n, oh, ow) ----

struct BwCol {
    ok: bool,
    xoff: u32, // ci * h * w
    kh: i32,
    kw: i32,
}

fn bw_col(col: u32) -> BwCol {
    let taps = p.kh * p.kw;
    let c = min(col, p.n - 1u);
    let tap = c % taps;
    return BwCol(col < p.n, (c / taps) * p.h * p.w, i32(tap / p.kw) - i32(p.pad), i32(tap % p.kw) - i32(p.pad));
}

// One output position of the reduction, carried from step to step without division.
struct Pos {
    ok: bool,
    n: u32,
    oy: u32,
    ox: u32,
}

fn pos_at(k: u32) -> Pos {
    let plane = p.oh * p.ow;
    let kk = min(k, p.k_total - 1u);
    let r = kk % plane;
    return Pos(k < p.k_total, kk / plane, r / p.ow, r % p.ow);
}

// The position `by` on from q (1, or 4 for the window kernels, whose steps start at a multiple
// of 4 in rows of a multiple of 4, so they never cross a row's end).
fn pos_next(q: Pos, by: u32, end: u32, k: u32) -> Pos {
    var r = q;
    r.ox = r.ox + by;
    if (r.ox == p.ow) {
        r.ox = 0u;
        r.oy = r.oy + 1u;
        if (r.oy == p.oh) {
            r.oy = 0u;
            r.n = r.n + 1u;
        }
    }
    r.ok = k < end;
    return r;
}

// dY[n, row, oy, ox] with `arow` = min(row, m-1) * oh * ow; `qoff` = n * cout * oh * ow + oy * ow + ox.
fn bw_a(arow: u32, qoff: u32) -> f32 {
    return f32(gy[arow + qoff]);
}

// X[n, ci, oy * s - pad + kh, ox * s - pad + kw]; `nbase` = n * cin * h * w, (iy0, ix0) = (oy, ox) * s.
fn bw_b(c: BwCol, q: Pos, nbase: u32, iy0: i32, ix0: i32) -> f32 {
    let ih = iy0 + c.kh;
    let iw = ix0 + c.kw;
    let ok = c.ok && q.ok && ih >= 0 && ih < i32(p.h) && iw >= 0 && iw < i32(p.w);
    return select(0.0, f32(x[select(0u, nbase + c.xoff + u32(ih) * p.w + u32(iw), ok)]), ok);
}

fn bw_store(split: u32, row: u32, col: u32, v: f32) {
    if (row < p.m && col < p.n) {
        out[(split * p.m + row) * p.n + col] = O(v);
    }
}

@compute @workgroup_size(LANES, 1, 1)
fn conv2d_backward_weight(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(subgroup_invocation_id) lane: u32,
) {
    let row0 = wg.y * ROWS;
    let col0 = wg.x * COLS + lane * 4u;
    // This workgroup reduces k in [kbeg, kend) and writes split wg.z of the partial results.
    let kbeg = wg.z * p.k;
    let kend = min(kbeg + p.k, p.k_total);
    let plane = p.oh * p.ow;
    // @BW_SETUP
    // @DECLARE
    var q = pos_at(kbeg);
    for (var k = kbeg; k < kend; k = k + 4u) {
        // @BW_STEP
    }
    // @BW_STORE
}

// @WINDOW_BEGIN
// ---- backward-weight with a sliding window ----
//
// Columns padded to four per kernel row: column 4 * (ci * kh + r) + u is the weight entry
// (ci, r, u), u < KW <= 4 (the rest compute nothing and are not stored), so that a lane's 4
// columns are one kernel row's taps. When the 4 positions of one reduction step are consecutive
// in a row (ow a multiple of 4, steps aligned to 4), the 16 values (position t, tap u) a lane
// needs per step are X at column (ox + t) * stride + u - pad: 3 * stride + 4 distinct ones,
// loaded once, with one bounds test each.

struct BwwCol {
    ok: bool,
    xoff: u32, // ci * h * w
    kh: i32,   // r - pad
}

fn bww_col(col: u32) -> BwwCol {
    let g = min(col, p.n - 1u) / 4u;
    return BwwCol(col < p.n, (g / p.kh) * p.h * p.w, i32(g % p.kh) - i32(p.pad));
}

// X[n, ci, oy * stride - pad + r, ox * stride - pad + e]; `nbase` = n * cin * h * w.
fn bww_b(c: BwwCol, q: Pos, nbase: u32, e: i32) -> f32 {
    let ih = i32(q.oy * p.stride) + c.kh;
    let iw = i32(q.ox * p.stride) - i32(p.pad) + e;
    let ok = c.ok && q.ok && ih >= 0 && ih < i32(p.h) && iw >= 0 && iw < i32(p.w);
    return select(0.0, f32(x[select(0u, nbase + c.xoff + u32(ih) * p.w + u32(iw), ok)]), ok);
}

// The vector window's (src/ops/conv2d.rs, VectorWindow): dY at 4 consecutive positions of one
// row (`qoff` their first, a multiple of 4), and the k-th four of X from column ox * stride.
fn bww_a4(arow: u32, qoff: u32) -> vec4<f32> {
    return vec4<f32>(gy4[(arow + qoff) / 4u]);
}

fn bww_b4(c: BwwCol, q: Pos, nbase: u32, k: u32) -> vec4<f32> {
    let ih = i32(q.oy * p.stride) + c.kh;
    let ok = c.ok && q.ok && ih >= 0 && ih < i32(p.h);
    let idx = nbase + c.xoff + u32(ih) * p.w + q.ox * p.stride;
    return select(vec4<f32>(0.0), vec4<f32>(x4[select(0u, idx, ok) / 4u + k]), ok);
}

fn bww_store(split: u32, row: u32, col: u32, v: f32) {
    let u = col % 4u;
    if (row < p.m && col < p.n && u < p.kw) {
        let entries = p.cin * p.kh * p.kw;
        out[(split * p.m + row) * entries + col / 4u * p.kw + u] = O(v);
    }
}

@compute @workgroup_size(LANES, 1, 1)
fn conv2d_backward_weight_window(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(subgroup_invocation_id) lane: u32,
) {
    let row0 = wg.y * ROWS;
    let col0 = wg.x * COLS + lane * 4u;
    let kbeg = wg.z * p.k;
    let kend = min(kbeg + p.k, p.k_total);
    let plane = p.oh * p.ow;
    // @BWW_SETUP
    // @DECLARE
    var q = pos_at(kbeg);
    for (var k = kbeg; k < kend; k = k + 4u) {
        // @BWW_STEP
    }
    // @BWW_STORE
}
// @WINDOW_END
