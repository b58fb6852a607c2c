// @ENABLE
// conv2d (NCHW, stride, zero padding, no groups) forward, backward-data and backward-weight as
// implicit GEMMs with workgroup-memory tiles: the variant for GPUs. The operands are gathered from
// the tensors while the tiles are staged, so no im2col buffer is ever written.
//
//   forward        Y[co, (n,oh,ow)]   = sum over k=(ci,kh,kw) of W[co, k] X[n, ci, ih, iw]
//   backward-data  dX[ci, (n,ih,iw)]  = sum over k=(co,kh,kw) of W[co, ci, kh, kw] dY[n, co, oh, ow]
//   backward-wt    dW[co, (ci,kh,kw)] = sum over k=(n,oh,ow)  of dY[n, co, oh, ow] X[n, ci, ih, iw]
//
// The tiling is shaders/matmul_tiled.wgsl's: 256 threads (16x16) compute a 64x64 tile, each a
// 4x4 block, staging 64x16 of the row operand and 16x64 of the column operand per step. Each
// thread's staged rows and columns are fixed, so their index decomposition happens once; what a
// reduction index k means (which channel, which tap, which output position) is decomposed once
// per workgroup per step by 16 threads into workgroup memory, one step ahead, so the gathers do
// no division. Backward-weight splits its long reduction over wg.z (partials summed after).

const BM: u32 = 64u;
const BN: u32 = 64u;
const BK: u32 = 16u;

const FWD: u32 = 0u;
const BD: u32 = 1u;
const BW: u32 = 2u;

// @part conv2d_params

// What one reduction index means: validity, its offset into the row operand, its offset into
// the column operand, and its spatial contribution (a tap, or an output position times stride).
struct KInfo {
    ok: u32,
    a: u32,
    b: u32,
    y: i32,
    x: i32,
}

// One GEMM column: validity, base offset into the column operand, spatial origin, output offset.
struct ColInfo {
    ok: bool,
    base: u32,
    y: i32,
    x: i32,
    out: u32,
}

// As is padded to 65 columns: the staging stores walk k fastest, which would otherwise hit
// one bank per 64 floats.
var<workgroup> As: array<array<f32, 65>, 16>;
var<workgroup> Bs: array<array<f32, 64>, 16>;
var<workgroup> Ks: array<array<KInfo, 16>, 2>;

fn k_info(mode: u32, k: u32, kend: u32) -> KInfo {
    let taps = p.kh * p.kw;
    let kk = min(k, max(kend, 1u) - 1u);
    var r: KInfo;
    r.ok = u32(k < kend);
    if (mode == FWD) {
        // k = (ci, kh, kw): W is contiguous along k.
        let tap = kk % taps;
        r.a = kk;
        r.b = (kk / taps) * p.h * p.w;
        r.y = i32(tap / p.kw);
        r.x = i32(tap % p.kw);
    } else if (mode == BD) {
        // k = (co, kh, kw)
        let co = kk / taps;
        let tap = kk % taps;
        r.a = co * p.cin * taps + tap;
        r.b = co * p.oh * p.ow;
        r.y = i32(tap / p.kw);
        r.x = i32(tap % p.kw);
    } else {
        // k = (n, oh, ow)
        let plane = p.oh * p.ow;
        let n = kk / plane;
        let pos = kk % plane;
        r.a = n * p.cout * plane + pos;
        r.b = n * p.cin * p.h * p.w;
        r.y = i32((pos / p.ow) * p.stride);
        r.x = i32((pos % p.ow) * p.stride);
    }
    return r;
}

fn col_info(mode: u32, col: u32) -> ColInfo {
    let c = min(col, p.n - 1u);
    var r: ColInfo;
    r.ok = col < p.n;
    if (mode == FWD) {
        let plane = p.oh * p.ow;
        let n = c / plane;
        let pos = c % plane;
        r.base = n * p.cin * p.h * p.w;
        r.y = i32((pos / p.ow) * p.stride) - i32(p.pad);
        r.x = i32((pos % p.ow) * p.stride) - i32(p.pad);
        r.out = n * p.cout * plane + pos;
    } else if (mode == BD) {
        let plane = p.h * p.w;
        let n = c / plane;
        let pos = c % plane;
        r.base = n * p.cout * p.oh * p.ow;
        r.y = i32(pos / p.w) + i32(p.pad);
        r.x = i32(pos % p.w) + i32(p.pad);
        r.out = n * p.cin * plane + pos;
    } else {
        let taps = p.kh * p.kw;
        let tap = c % taps;
        r.base = (c / taps) * p.h * p.w;
        r.y = i32(tap / p.kw) - i32(p.pad);
        r.x = i32(tap % p.kw) - i32(p.pad);
        r.out = c;
    }
    return r;
}

// Offset of a GEMM row in the row operand (W for forward and backward-data, dY for backward-weight).
fn row_off(mode: u32, row: u32) -> u32 {
    if (mode == FWD) {
        return row * p.cin * p.kh * p.kw;
    } else if (mode == BD) {
        return row * p.kh * p.kw;
    }
    return row * p.oh * p.ow;
}

fn a_val(mode: u32, row: u32, roff: u32, k: KInfo) -> f32 {
    if (row >= p.m || k.ok == 0u) {
        return 0.0;
    }
    if (mode == BW) {
        return f32(gy[roff + k.a]);
    }
    return f32(wt[roff + k.a]);
}

fn b_val(mode: u32, c: ColInfo, k: KInfo) -> f32 {
    if (!c.ok || k.ok == 0u) {
        return 0.0;
    }
    if (mode == BD) {
        // The output position whose tap (kh, kw) lands on this input position.
        let ny = c.y - k.y;
        let nx = c.x - k.x;
        let s = i32(p.stride);
        if (ny < 0 || nx < 0) {
            return 0.0;
        }
        let oy = ny / s;
        let ox = nx / s;
        if (oy * s != ny || ox * s != nx || oy >= i32(p.oh) || ox >= i32(p.ow)) {
            return 0.0;
        }
        return f32(gy[c.base + k.b + u32(oy) * p.ow + u32(ox)]);
    }
    let ih = c.y + k.y;
    let iw = c.x + k.x;
    if (ih < 0 || ih >= i32(p.h) || iw < 0 || iw >= i32(p.w)) {
        return 0.0;
    }
    return f32(x[c.base + k.b + u32(ih) * p.w + u32(iw)]);
}

// The 4x4 block of this thread: rows tile_row + lid.y + 16 i, columns tile_col + lid.x + 16 j.
fn tile_product(mode: u32, wg: vec3<u32>, lid: vec3<u32>, tid: u32) -> array<array<f32, 4>, 4> {
    let tile_row = wg.y * BM;
    let tile_col = wg.x * BN;
    let kbeg = wg.z * p.k;
    let kend = min(kbeg + p.k, p.k_total);
    // Staged rows tid/16 + 16r at k tid%16; staged column tid%64 at k tid/64 + 4r.
    let akk = tid % BK;
    var rows: array<u32, 4>;
    var roffs: array<u32, 4>;
    for (var r = 0u; r < 4u; r = r + 1u) {
        rows[r] = tile_row + tid / BK + 16u * r;
        roffs[r] = row_off(mode, min(rows[r], p.m - 1u));
    }
    let col = col_info(mode, tile_col + tid % BN);
    if (tid < BK) {
        Ks[0][tid] = k_info(mode, kbeg + tid, kend);
    }
    workgroupBarrier();

    var acc: array<array<f32, 4>, 4>;
    var buf = 0u;
    for (var k0 = kbeg; k0 < kend; k0 = k0 + BK) {
        for (var r = 0u; r < 4u; r = r + 1u) {
            As[akk][tid / BK + 16u * r] = a_val(mode, rows[r], roffs[r], Ks[buf][akk]);
            let bkk = tid / BN + 4u * r;
            Bs[bkk][tid % BN] = b_val(mode, col, Ks[buf][bkk]);
        }
        // The next step's reduction indices, into the other buffer (last read two barriers ago).
        if (tid < BK) {
            Ks[1u - buf][tid] = k_info(mode, k0 + BK + tid, kend);
        }
        workgroupBarrier();
        for (var kk = 0u; kk < BK; kk = kk + 1u) {
            var av: array<f32, 4>;
            var bv: array<f32, 4>;
            for (var i = 0u; i < 4u; i = i + 1u) {
                av[i] = As[kk][lid.y + 16u * i];
                bv[i] = Bs[kk][lid.x + 16u * i];
            }
            for (var i = 0u; i < 4u; i = i + 1u) {
                for (var j = 0u; j < 4u; j = j + 1u) {
                    acc[i][j] = fma(av[i], bv[j], acc[i][j]);
                }
            }
        }
        workgroupBarrier();
        buf = 1u - buf;
    }
    return acc;
}

@compute @workgroup_size(16, 16, 1)
fn conv2d_forward(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(local_invocation_index) tid: u32,
) {
    let t = vec3<u32>(wg.x + wg.z * p.gx, wg.y, 0u);
    forward_stores(t, lid, tile_product(FWD, t, lid, tid));
}

// The forward's stores of this thread's 4x4 block of tile t; whether each of its 4 columns is
// a real output.
fn forward_stores(t: vec3<u32>, lid: vec3<u32>, acc: array<array<f32, 4>, 4>) -> array<bool, 4> {
    let plane = p.oh * p.ow;
    var ok: array<bool, 4>;
    for (var j = 0u; j < 4u; j = j + 1u) {
        let c = col_info(FWD, t.x * BN + lid.x + 16u * j);
        ok[j] = c.ok;
        for (var i = 0u; i < 4u; i = i + 1u) {
            let row = t.y * BM + lid.y + 16u * i;
            if (row < p.m && c.ok) {
                let idx = c.out + row * plane;
                out[idx] = O(forward_epilogue(idx, row, acc[i][j]));
            }
        }
    }
    return ok;
}

// ---- the forward with its output's moments (src/ops/conv2d.rs, `ChannelMoments`) ----
//
// `conv2d_forward`'s stores, then per output channel of the tile its moments about the tile's
// first output (shaders/output_moments.wgsl): each thread sums its 4 columns of each of its 4
// rows, and the 16 threads of a row add theirs in workgroup memory.

// @part output_moments

var<workgroup> pivots: array<f32, 64>;
var<workgroup> row_sums: array<array<vec2<f32>, 16>, 64>;

@compute @workgroup_size(16, 16, 1)
fn conv2d_forward_moments(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(local_invocation_index) tid: u32,
) {
    let t = vec3<u32>(wg.x + wg.z * p.gx, wg.y, 0u);
    let acc = tile_product(FWD, t, lid, tid);
    let ok = forward_stores(t, lid, acc);
    // Column 0 of the tile (thread x 0, j 0) is a real output in every tile the grid has.
    if (lid.x == 0u) {
        for (var i = 0u; i < 4u; i = i + 1u) {
            pivots[lid.y + 16u * i] = stored(acc[i][0]);
        }
    }
    workgroupBarrier();
    for (var i = 0u; i < 4u; i = i + 1u) {
        let r = lid.y + 16u * i;
        var s = vec2<f32>(0.0);
        for (var j = 0u; j < 4u; j = j + 1u) {
            s = s + moment(ok[j], acc[i][j], pivots[r]);
        }
        row_sums[r][lid.x] = s;
    }
    workgroupBarrier();
    let tiles = (p.n + BN - 1u) / BN;
    if (lid.x == 0u) {
        for (var i = 0u; i < 4u; i = i + 1u) {
            let r = lid.y + 16u * i;
            var s = vec2<f32>(0.0);
            for (var x = 0u; x < 16u; x = x + 1u) {
                s = s + row_sums[r][x];
            }
            let count = min(BN, p.n - min(t.x * BN, p.n));
            moments_store(wg.y * BM + r, t.x, tiles, count, s, pivots[r]);
        }
    }
}

@compute @workgroup_size(16, 16, 1)
fn conv2d_backward_data(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(local_invocation_index) tid: u32,
) {
    let t = vec3<u32>(wg.x + wg.z * p.gx, wg.y, 0u);
    let acc = tile_product(BD, t, lid, tid);
    let plane = p.h * p.w;
    for (var j = 0u; j < 4u; j = j + 1u) {
        let c = col_info(BD, t.x * BN + lid.x + 16u * j);
        for (var i = 0u; i < 4u; i = i + 1u) {
            let row = wg.y * BM + lid.y + 16u * i;
            if (row < p.m && c.ok) {
                out[c.out + row * plane] = O(acc[i][j]);
            }
        }
    }
}

@compute @workgroup_size(16, 16, 1)
fn conv2d_backward_weight(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(local_invocation_index) tid: u32,
) {
    let acc = tile_product(BW, wg, lid, tid);
    for (var j = 0u; j < 4u; j = j + 1u) {
        let col = wg.x * BN + lid.x + 16u * j;
        for (var i = 0u; i < 4u; i = i + 1u) {
            let row = wg.y * BM + lid.y + 16u * i;
            if (row < p.m && col < p.n) {
                out[(wg.z * p.m + row) * p.n + col] = O(acc[i][j]);
            }
        }
    }
}
