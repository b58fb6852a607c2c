// @ENABLE
// Fused multi-head attention for heads with few query rows, on CPU adapters: one invocation per
// (batch, head) walks all of that head's rows itself, so 64 heads fill a workgroup whatever their
// length. The other families give a workgroup to each block of 32-64 query rows of one head, which
// the attention pools' single query (the mean token against the grid) and a short instruction's
// 7 tokens leave mostly idle. The same maths, passes, bindings and numerics as
// shaders/attention.wgsl (base-2 scores from Q pre-scaled by log2(e) / sqrt(d), an online softmax,
// lse in natural units; the backward recomputes the probabilities from lse and takes delta =
// rowsum(dO * O) from `attention_delta` there), with the rows' vectors held in function memory.
//
// Layout: shaders/attention.wgsl's (each tensor's rows where `placement` says); lse and delta [BH, LQ].
// Causal masks key j for query i when j > i (LQ == LK). D is the exact head dimension, set per
// variant by src/ops/attention/mod.rs; Q, K, V, O and their gradients are stored as S (f16 in
// the f16 variants), every score, statistic and accumulator is f32.

const D: u32 = 64u;   // head dimension
const WG: u32 = 8u;   // heads per workgroup (SHORT_WG in src/ops/attention/mod.rs sets it)
alias S = f32;
// @part attention_params
// @part attention_rows

// This invocation's (batch, head): workgroups run along x, then y (p.ny of them per row of the grid).
fn head_of(wg: vec3<u32>, t: u32) -> u32 {
    return (wg.x + wg.y * p.ny) * WG + t;
}

// The last key query i may see, plus one.
fn key_end(i: u32) -> u32 {
    return select(p.lk, i + 1u, p.causal != 0u);
}

@compute @workgroup_size(WG)
fn attention_forward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) t: u32) {
    let head = head_of(wg, t);
    if (head >= p.bh) {
        return;
    }
    let hr = head_rows(head);
    var qv: array<f32, D>;
    var acc: array<f32, D>;
    for (var i = 0u; i < p.lq; i = i + 1u) {
        let qrow = (hr.qb + i * hr.qs) * D;
        for (var c = 0u; c < D; c = c + 1u) {
            qv[c] = f32(q[qrow + c]) * p.qscale;
            acc[c] = 0.0;
        }
        var m = MASKED;
        var l = 0.0;
        for (var j = 0u; j < key_end(i); j = j + 1u) {
            let krow = (hr.kb + j * hr.ks) * D;
            let vrow = (hr.vb + j * hr.vs) * D;
            var s = 0.0;
            for (var c = 0u; c < D; c = c + 1u) {
                s = fma(qv[c], f32(k[krow + c]), s);
            }
            let m_new = max(m, s);
            let corr = exp2(m - m_new);
            let e = exp2(s - m_new);
            l = fma(l, corr, e);
            for (var c = 0u; c < D; c = c + 1u) {
                acc[c] = fma(e, f32(v[vrow + c]), acc[c] * corr);
            }
            m = m_new;
        }
        let inv = 1.0 / l;
        for (var c = 0u; c < D; c = c + 1u) {
            o[(hr.ob + i * hr.os) * D + c] = S(acc[c] * inv);
        }
        lse[head * p.lq + i] = (m + log2(l)) * LN2;
    }
}

// dQ[i] = scale * sum_j P[i, j] (dO[i] . V[j] - delta[i]) K[j].
@compute @workgroup_size(WG)
fn attention_backward_q(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) t: u32) {
    let head = head_of(wg, t);
    if (head >= p.bh) {
        return;
    }
    let hr = head_rows(head);
    var qv: array<f32, D>;
    var gv: array<f32, D>;
    var acc: array<f32, D>;
    for (var i = 0u; i < p.lq; i = i + 1u) {
        let r = head * p.lq + i;
        let qrow = (hr.qb + i * hr.qs) * D;
        let orow = (hr.ob + i * hr.os) * D;
        for (var c = 0u; c < D; c = c + 1u) {
            qv[c] = f32(q[qrow + c]) * p.qscale;
            gv[c] = f32(d_o[orow + c]);
            acc[c] = 0.0;
        }
        let lse2 = lse[r] * LOG2E;
        let dl = delta[r];
        for (var j = 0u; j < key_end(i); j = j + 1u) {
            let krow = (hr.kb + j * hr.ks) * D;
            let vrow = (hr.vb + j * hr.vs) * D;
            var s = 0.0;
            var dp = 0.0;
            for (var c = 0u; c < D; c = c + 1u) {
                s = fma(qv[c], f32(k[krow + c]), s);
                dp = fma(gv[c], f32(v[vrow + c]), dp);
            }
            let ds = exp2(s - lse2) * (dp - dl);
            for (var c = 0u; c < D; c = c + 1u) {
                acc[c] = fma(ds, f32(k[krow + c]), acc[c]);
            }
        }
        for (var c = 0u; c < D; c = c + 1u) {
            dq[qrow + c] = S(acc[c] * p.scale);
        }
    }
}

// dV[j] = sum_i P[i, j] dO[i]; dK[j] = scale * sum_i P[i, j] (dO[i] . V[j] - delta[i]) Q[i].
@compute @workgroup_size(WG)
fn attention_backward_kv(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) t: u32) {
    let head = head_of(wg, t);
    if (head >= p.bh) {
        return;
    }
    var kv: array<f32, D>;
    var vv: array<f32, D>;
    var dka: array<f32, D>;
    var dva: array<f32, D>;
    let hr = head_rows(head);
    for (var j = 0u; j < p.lk; j = j + 1u) {
        let krow = (hr.kb + j * hr.ks) * D;
        let vrow = (hr.vb + j * hr.vs) * D;
        for (var c = 0u; c < D; c = c + 1u) {
            kv[c] = f32(k[krow + c]);
            vv[c] = f32(v[vrow + c]);
            dka[c] = 0.0;
            dva[c] = 0.0;
        }
        // Under a causal mask only queries i >= j see key j.
        for (var i = select(0u, j, p.causal != 0u); i < p.lq; i = i + 1u) {
            let r = head * p.lq + i;
            let qrow = (hr.qb + i * hr.qs) * D;
            let orow = (hr.ob + i * hr.os) * D;
            var s = 0.0;
            var dp = 0.0;
            for (var c = 0u; c < D; c = c + 1u) {
                s = fma(f32(q[qrow + c]) * p.qscale, kv[c], s);
                dp = fma(vv[c], f32(d_o[orow + c]), dp);
            }
            let pij = exp2(s - lse[r] * LOG2E);
            let ds = pij * (dp - delta[r]);
            for (var c = 0u; c < D; c = c + 1u) {
                dva[c] = fma(pij, f32(d_o[orow + c]), dva[c]);
                dka[c] = fma(ds, f32(q[qrow + c]), dka[c]);
            }
        }
        for (var c = 0u; c < D; c = c + 1u) {
            dk[krow + c] = S(dka[c] * p.scale);
            dv[vrow + c] = S(dva[c]);
        }
    }
}
