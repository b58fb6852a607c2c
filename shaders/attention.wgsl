// @ENABLE
// Fused multi-head scaled dot-product attention, O = softmax(Q K^T / sqrt(d) + mask) V, and its
// backward, for GPUs: workgroup-memory tiles of K/V (Q/dO in the key-side backward) shared by a
// block of rows held one per thread. The L x L score matrix is never written: the forward runs an
// online softmax over key tiles and saves the log-sum-exp of each query row, and the backward
// recomputes the probabilities from it (flash-attention style).
//
// Layout: each of Q, K, V and O holds BH = batch * heads heads of rows of D elements (LQ rows
// for Q and O, LK for K and V), where attention_params.wgsl's `placement` says (offset, strides):
// [batch, heads, len, D] contiguous, or [batch, len, heads, D] as projections leave them, or a
// third of one packed [batch, len, 3, heads, D]. lse and delta are [BH, LQ]. Causal masks key j for query i when j > i (needs LQ == LK).
// Scores are kept in base 2: Q is pre-multiplied by log2(e) / sqrt(d) and exp2 is used; lse is
// stored in natural units.
//
// D, TK and BQ are set per variant by src/ops/attention/mod.rs (D is the exact head dimension).
// `attention_delta` (delta = rowsum(dO * O), the backward's first pass) serves every variant.
// Q, K, V, O and their gradients are stored as S (f16 in the f16 variants); tiles, scores,
// softmax statistics, lse, delta and accumulators are f32.

const D: u32 = 64u;   // head dimension
const TK: u32 = 31u;  // rows per workgroup-memory tile (two tiles and tile_r within 16 KiB)
const BQ: u32 = 64u;  // rows per workgroup, one per thread
alias S = f32;
alias Row = S; // the stored element (attention_rows.wgsl)
// @part attention_params
// @part attention_rows

var<workgroup> tile_a: array<f32, TK * D>;
var<workgroup> tile_b: array<f32, TK * D>;
var<workgroup> tile_r: array<f32, 2u * TK>;

// delta[r] = sum_c dO[r, c] * O[r, c], one thread per row.
@compute @workgroup_size(256)
fn attention_delta(@builtin(global_invocation_id) gid: vec3<u32>) {
    let r = gid.x + gid.y * p.row;
    if (r >= p.rows) {
        return;
    }
    let bh = r / p.lq;
    let hr = head_rows(bh);
    let base = (hr.ob + (r - bh * p.lq) * hr.os) * p.d;
    var s = 0.0;
    for (var c = 0u; c < p.d; c = c + 1u) {
        s = s + f32(d_o[base + c]) * f32(o[base + c]);
    }
    delta[r] = s;
}

// Copies key rows [r0, r0 + TK) of K and V at `head` (clamped to the last row) into the tiles.
fn load_kv_tile(t: u32, hr: HeadRows, r0: u32) {
    for (var i = t; i < TK * D; i = i + BQ) {
        let r = min(r0 + i / D, p.lk - 1u);
        tile_a[i] = f32(k[(hr.kb + r * hr.ks) * D + i % D]);
        tile_b[i] = f32(v[(hr.vb + r * hr.vs) * D + i % D]);
    }
}

// Keys past `kend` are masked for every query of the block, so the loop stops there.
fn key_end(q0: u32) -> u32 {
    if (p.causal != 0u) {
        return min(p.lk, min(q0 + BQ, p.lq));
    }
    return p.lk;
}

@compute @workgroup_size(BQ)
fn attention_forward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) t: u32) {
    let head = wg.y + wg.z * p.ny;
    if (head >= p.bh) {
        return; // the whole workgroup leaves together
    }
    let hr = head_rows(head);
    let q0 = wg.x * BQ;
    let qi = q0 + t;
    let qrow = (hr.qb + min(qi, p.lq - 1u) * hr.qs) * D;
    let orow = (hr.ob + min(qi, p.lq - 1u) * hr.os) * D;
    // The last key this query may see.
    let lim = select(p.lk - 1u, min(qi, p.lk - 1u), p.causal != 0u);
    var qr: array<f32, D>;
    var acc: array<f32, D>;
    for (var c = 0u; c < D; c = c + 1u) {
        qr[c] = f32(q[qrow + c]) * p.qscale;
        acc[c] = 0.0;
    }
    var m = MASKED;
    var l = 0.0;
    let kend = key_end(q0);
    for (var j0 = 0u; j0 < kend; j0 = j0 + TK) {
        workgroupBarrier();
        load_kv_tile(t, hr, j0);
        workgroupBarrier();
        var s: array<f32, TK>;
        var mx = m;
        for (var jj = 0u; jj < TK; jj = jj + 1u) {
            var sc = 0.0;
            for (var c = 0u; c < D; c = c + 1u) {
                sc = fma(qr[c], tile_a[jj * D + c], sc);
            }
            s[jj] = select(MASKED, sc, j0 + jj <= lim);
            mx = max(mx, s[jj]);
        }
        let corr = exp2(m - mx);
        l = l * corr;
        for (var c = 0u; c < D; c = c + 1u) {
            acc[c] = acc[c] * corr;
        }
        for (var jj = 0u; jj < TK; jj = jj + 1u) {
            let pj = select(0.0, exp2(s[jj] - mx), j0 + jj <= lim);
            l = l + pj;
            for (var c = 0u; c < D; c = c + 1u) {
                acc[c] = fma(pj, tile_b[jj * D + c], acc[c]);
            }
        }
        m = mx;
    }
    if (qi < p.lq) {
        let inv = 1.0 / l;
        for (var c = 0u; c < D; c = c + 1u) {
            o[orow + c] = S(acc[c] * inv);
        }
        lse[head * p.lq + qi] = (m + log2(l)) * LN2;
    }
}

// dQ = scale * sum_j P_ij (dP_ij - delta_i) K_j with dP_ij = dO_i . V_j, one query per thread.
@compute @workgroup_size(BQ)
fn attention_backward_q(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) t: u32) {
    let head = wg.y + wg.z * p.ny;
    if (head >= p.bh) {
        return; // the whole workgroup leaves together
    }
    let hr = head_rows(head);
    let q0 = wg.x * BQ;
    let qi = q0 + t;
    let ri = head * p.lq + min(qi, p.lq - 1u);
    let qrow = (hr.qb + min(qi, p.lq - 1u) * hr.qs) * D;
    let orow = (hr.ob + min(qi, p.lq - 1u) * hr.os) * D;
    let lim = select(p.lk - 1u, min(qi, p.lk - 1u), p.causal != 0u);
    var qr: array<f32, D>;
    var gr: array<f32, D>;
    var acc: array<f32, D>;
    for (var c = 0u; c < D; c = c + 1u) {
        qr[c] = f32(q[qrow + c]) * p.qscale;
        gr[c] = f32(d_o[orow + c]);
        acc[c] = 0.0;
    }
    let l2 = lse[ri] * LOG2E;
    let di = delta[ri];
    let kend = key_end(q0);
    for (var j0 = 0u; j0 < kend; j0 = j0 + TK) {
        workgroupBarrier();
        load_kv_tile(t, hr, j0);
        workgroupBarrier();
        for (var jj = 0u; jj < TK; jj = jj + 1u) {
            var sc = 0.0;
            var dp = 0.0;
            for (var c = 0u; c < D; c = c + 1u) {
                sc = fma(qr[c], tile_a[jj * D + c], sc);
                dp = fma(gr[c], tile_b[jj * D + c], dp);
            }
            let pj = select(0.0, exp2(sc - l2), j0 + jj <= lim);
            let ds = pj * (dp - di);
            for (var c = 0u; c < D; c = c + 1u) {
                acc[c] = fma(ds, tile_a[jj * D + c], acc[c]);
            }
        }
    }
    if (qi < p.lq) {
        for (var c = 0u; c < D; c = c + 1u) {
            dq[qrow + c] = S(acc[c] * p.scale);
        }
    }
}

// dV_j = sum_i P_ij dO_i and dK_j = scale * sum_i dS_ij Q_i, one key per thread, with tiles of
// (scaled) Q and dO rows and their lse and delta.
@compute @workgroup_size(BQ)
fn attention_backward_kv(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) t: u32) {
    let head = wg.y + wg.z * p.ny;
    if (head >= p.bh) {
        return; // the whole workgroup leaves together
    }
    let hr = head_rows(head);
    let k0 = wg.x * BQ;
    let kj = k0 + t;
    let krow = (hr.kb + min(kj, p.lk - 1u) * hr.ks) * D;
    let vrow = (hr.vb + min(kj, p.lk - 1u) * hr.vs) * D;
    var kr: array<f32, D>;
    var vr: array<f32, D>;
    var gk: array<f32, D>;
    var gv: array<f32, D>;
    for (var c = 0u; c < D; c = c + 1u) {
        kr[c] = f32(k[krow + c]);
        vr[c] = f32(v[vrow + c]);
        gk[c] = 0.0;
        gv[c] = 0.0;
    }
    // With a causal mask, queries before the block's first key see none of its keys.
    let first = select(0u, k0, p.causal != 0u);
    let kmin = select(0u, kj, p.causal != 0u);
    for (var i0 = first; i0 < p.lq; i0 = i0 + TK) {
        workgroupBarrier();
        for (var i = t; i < TK * D; i = i + BQ) {
            let r = min(i0 + i / D, p.lq - 1u);
            tile_a[i] = f32(q[(hr.qb + r * hr.qs) * D + i % D]) * p.qscale;
            tile_b[i] = f32(d_o[(hr.ob + r * hr.os) * D + i % D]);
        }
        for (var i = t; i < TK; i = i + BQ) {
            let r = head * p.lq + min(i0 + i, p.lq - 1u);
            tile_r[i] = lse[r] * LOG2E;
            tile_r[TK + i] = delta[r];
        }
        workgroupBarrier();
        for (var ii = 0u; ii < TK; ii = ii + 1u) {
            let i = i0 + ii;
            var sc = 0.0;
            var dp = 0.0;
            for (var c = 0u; c < D; c = c + 1u) {
                sc = fma(tile_a[ii * D + c], kr[c], sc);
                dp = fma(tile_b[ii * D + c], vr[c], dp);
            }
            let pj = select(0.0, exp2(sc - tile_r[ii]), i < p.lq && kmin <= i);
            let ds = pj * (dp - tile_r[TK + ii]);
            for (var c = 0u; c < D; c = c + 1u) {
                gv[c] = fma(pj, tile_b[ii * D + c], gv[c]);
                gk[c] = fma(ds, tile_a[ii * D + c], gk[c]);
            }
        }
    }
    if (kj < p.lk) {
        // Q was scaled by log2(e) / sqrt(d); dK wants 1 / sqrt(d).
        for (var c = 0u; c < D; c = c + 1u) {
            dk[krow + c] = S(gk[c] * LN2);
            dv[vrow + c] = S(gv[c]);
        }
    }
}
