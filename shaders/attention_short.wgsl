// @ENABLE
// Fused multi-head attention for heads with few query rows, on CPU adapters: one workgroup of
// LANES invocations (one subgroup) per (batch, head), its lanes splitting the head dimension, so
// a head of one query fills a whole subgroup whatever its length. The other families give a
// workgroup to each block of 32-64 query rows of one head, which the attention pools' single
// query (the mean token against the grid) leaves mostly idle. The same maths, passes, bindings and
// numerics as shaders/attention.wgsl (base-2 scores from Q pre-scaled by log2(e) / sqrt(d), an
// online softmax, lse in natural units; the backward recomputes the probabilities from lse and
// takes delta = rowsum(dO * O) from `attention_delta` there).
//
// Lane t holds channels t, t + LANES, ... (CPL of them, in registers: the loops over them have a
// constant count and unroll) of every row it touches; a score is the lanes' partial dot products
// summed across the subgroup (`lanes_sum`), so every lane holds the same scores and softmax
// statistics, and each stores its own channels. As the file stands LANES is 1 (one invocation
// walks the whole head, no subgroup operations): the program adapters without fixed-width
// subgroups run when the kernel is named.
//
// Layout: shaders/attention.wgsl's (each tensor's rows where `placement` says); lse and delta [BH, LQ].
// Causal masks key j for query i when j > i (LQ == LK). D is the exact head dimension, set per
// variant by src/ops/attention/mod.rs; Q, K, V, O and their gradients are stored as S (f16 in
// the f16 variants), every score, statistic and accumulator is f32.

const D: u32 = 64u;     // head dimension
const LANES: u32 = 1u;  // invocations per head (the subgroup width in the subgroup variant)
const CPL: u32 = 64u;   // channels per lane: ceil(D / LANES)
alias S = f32;
// @part attention_params
// @part attention_rows

// @REDUCE_BEGIN
// Sum over the head's lanes, in every lane.
fn lanes_sum(v: f32) -> f32 {
    return v;
}

fn lanes_sum2(v: vec2<f32>) -> vec2<f32> {
    return v;
}
// @REDUCE_END

// This workgroup's (batch, head): workgroups run along x, then y (p.ny of them per row of the grid).
fn head_of(wg: vec3<u32>) -> u32 {
    return wg.x + wg.y * p.ny;
}

// The last key query i may see, plus one.
fn key_end(i: u32) -> u32 {
    return select(p.lk, i + 1u, p.causal != 0u);
}

// Lane t's channel u, and where it is read (channels past D, where D is not a multiple of LANES,
// read the row's last one and are never stored).
fn chan(t: u32, u: u32) -> u32 {
    return t + LANES * u;
}

fn at(row: u32, c: u32) -> u32 {
    return row + min(c, D - 1u);
}

@compute @workgroup_size(LANES)
fn attention_forward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) t: u32) {
    let head = head_of(wg);
    if (head >= p.bh) {
        return;
    }
    let hr = head_rows(head);
    var qv: array<f32, CPL>;
    var acc: array<f32, CPL>;
    for (var i = 0u; i < p.lq; i = i + 1u) {
        let qrow = (hr.qb + i * hr.qs) * D;
        for (var u = 0u; u < CPL; u = u + 1u) {
            let c = chan(t, u);
            // Channels past D score nothing.
            qv[u] = select(0.0, f32(q[at(qrow, c)]) * p.qscale, c < D);
            acc[u] = 0.0;
        }
        var m = MASKED;
        var l = 0.0;
        for (var j = 0u; j < key_end(i); j = j + 1u) {
            let krow = (hr.kb + j * hr.ks) * D;
            let vrow = (hr.vb + j * hr.vs) * D;
            var part = 0.0;
            for (var u = 0u; u < CPL; u = u + 1u) {
                part = fma(qv[u], f32(k[at(krow, chan(t, u))]), part);
            }
            let s = lanes_sum(part);
            let m_new = max(m, s);
            let corr = exp2(m - m_new);
            let e = exp2(s - m_new);
            l = fma(l, corr, e);
            for (var u = 0u; u < CPL; u = u + 1u) {
                acc[u] = fma(e, f32(v[at(vrow, chan(t, u))]), acc[u] * corr);
            }
            m = m_new;
        }
        let inv = 1.0 / l;
        let orow = (hr.ob + i * hr.os) * D;
        for (var u = 0u; u < CPL; u = u + 1u) {
            let c = chan(t, u);
            if (c < D) {
                o[orow + c] = S(acc[u] * inv);
            }
        }
        if (t == 0u) {
            lse[head * p.lq + i] = (m + log2(l)) * LN2;
        }
    }
}

// dQ[i] = scale * sum_j P[i, j] (dO[i] . V[j] - delta[i]) K[j].
@compute @workgroup_size(LANES)
fn attention_backward_q(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) t: u32) {
    let head = head_of(wg);
    if (head >= p.bh) {
        return;
    }
    let hr = head_rows(head);
    var qv: array<f32, CPL>;
    var gv: array<f32, CPL>;
    var acc: array<f32, CPL>;
    for (var i = 0u; i < p.lq; i = i + 1u) {
        let r = head * p.lq + i;
        let qrow = (hr.qb + i * hr.qs) * D;
        let orow = (hr.ob + i * hr.os) * D;
        for (var u = 0u; u < CPL; u = u + 1u) {
            let c = chan(t, u);
            qv[u] = select(0.0, f32(q[at(qrow, c)]) * p.qscale, c < D);
            gv[u] = select(0.0, f32(d_o[at(orow, c)]), c < D);
            acc[u] = 0.0;
        }
        let lse2 = lse[r] * LOG2E;
        let dl = delta[r];
        for (var j = 0u; j < key_end(i); j = j + 1u) {
            let krow = (hr.kb + j * hr.ks) * D;
            let vrow = (hr.vb + j * hr.vs) * D;
            var kj: array<f32, CPL>;
            var part = vec2<f32>(0.0);
            for (var u = 0u; u < CPL; u = u + 1u) {
                let c = chan(t, u);
                kj[u] = f32(k[at(krow, c)]);
                part = vec2<f32>(fma(qv[u], kj[u], part.x), fma(gv[u], f32(v[at(vrow, c)]), part.y));
            }
            let sdp = lanes_sum2(part);
            let ds = exp2(sdp.x - lse2) * (sdp.y - dl);
            for (var u = 0u; u < CPL; u = u + 1u) {
                acc[u] = fma(ds, kj[u], acc[u]);
            }
        }
        for (var u = 0u; u < CPL; u = u + 1u) {
            let c = chan(t, u);
            if (c < D) {
                dq[qrow + c] = S(acc[u] * p.scale);
            }
        }
    }
}

// dV[j] = sum_i P[i, j] dO[i]; dK[j] = scale * sum_i P[i, j] (dO[i] . V[j] - delta[i]) Q[i].
@compute @workgroup_size(LANES)
fn attention_backward_kv(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) t: u32) {
    let head = head_of(wg);
    if (head >= p.bh) {
        return;
    }
    var kv: array<f32, CPL>;
    var vv: array<f32, CPL>;
    var dka: array<f32, CPL>;
    var dva: array<f32, CPL>;
    let hr = head_rows(head);
    for (var j = 0u; j < p.lk; j = j + 1u) {
        let krow = (hr.kb + j * hr.ks) * D;
        let vrow = (hr.vb + j * hr.vs) * D;
        for (var u = 0u; u < CPL; u = u + 1u) {
            let c = chan(t, u);
            kv[u] = select(0.0, f32(k[at(krow, c)]), c < D);
            vv[u] = select(0.0, f32(v[at(vrow, c)]), c < D);
            dka[u] = 0.0;
            dva[u] = 0.0;
        }
        // Under a causal mask only queries i >= j see key j.
        for (var i = select(0u, j, p.causal != 0u); i < p.lq; i = i + 1u) {
            let r = head * p.lq + i;
            let qrow = (hr.qb + i * hr.qs) * D;
            let orow = (hr.ob + i * hr.os) * D;
            var qi: array<f32, CPL>;
            var gi: array<f32, CPL>;
            var part = vec2<f32>(0.0);
            for (var u = 0u; u < CPL; u = u + 1u) {
                let c = chan(t, u);
                qi[u] = f32(q[at(qrow, c)]);
                gi[u] = f32(d_o[at(orow, c)]);
                part = vec2<f32>(fma(qi[u] * p.qscale, kv[u], part.x), fma(vv[u], gi[u], part.y));
            }
            let sdp = lanes_sum2(part);
            let pij = exp2(sdp.x - lse[r] * LOG2E);
            let ds = pij * (sdp.y - delta[r]);
            for (var u = 0u; u < CPL; u = u + 1u) {
                dva[u] = fma(pij, gi[u], dva[u]);
                dka[u] = fma(ds, qi[u], dka[u]);
            }
        }
        for (var u = 0u; u < CPL; u = u + 1u) {
            let c = chan(t, u);
            if (c < D) {
                dk[krow + c] = S(dka[u] * p.scale);
                dv[vrow + c] = S(dva[u]);
            }
        }
    }
}
