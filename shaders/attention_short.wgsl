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
// Lane t holds units t, t + LANES, ... of every row it touches (CPL of them, in registers: the
// loops over them have a constant count and unroll; a unit is a channel, or four where D is a
// multiple of 4); a score is the lanes' partial dot products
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
const DR: u32 = 64u;    // a row's units: D, or D / 4 where rows are read as vec4s
const CPL: u32 = 64u;   // units per lane: ceil(DR / LANES)
alias S = f32;
// A unit of a row as stored (Row) and as held (F): one value, or four where D is a multiple of 4
// (the variant sets both), so that each load brings four floats: on lavapipe a load is a per-lane
// loop, a vec4 one costing about what two scalar ones do.
alias Row = S;
alias F = f32;
// @part attention_params
// @part attention_rows

// @HSUM_BEGIN
// The sum of a unit's values.
fn hsum(x: F) -> f32 {
    return x;
}
// @HSUM_END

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

// Lane t's unit u, and where it is read (units past DR, where DR is not a multiple of LANES,
// read the row's last one and are never stored).
fn chan(t: u32, u: u32) -> u32 {
    return t + LANES * u;
}

fn at(row: u32, c: u32) -> u32 {
    return row + min(c, DR - 1u);
}

@compute @workgroup_size(LANES)
fn attention_forward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) t: u32) {
    let head = head_of(wg);
    if (head >= p.bh) {
        return;
    }
    let hr = head_rows(head);
    var qv: array<F, CPL>;
    var acc: array<F, CPL>;
    for (var i = 0u; i < p.lq; i = i + 1u) {
        let qrow = (hr.qb + i * hr.qs) * DR;
        for (var u = 0u; u < CPL; u = u + 1u) {
            let c = chan(t, u);
            // Channels past D score nothing.
            qv[u] = select(F(0.0), F(q[at(qrow, c)]) * p.qscale, c < DR);
            acc[u] = F(0.0);
        }
        var m = MASKED;
        var l = 0.0;
        for (var j = 0u; j < key_end(i); j = j + 1u) {
            let krow = (hr.kb + j * hr.ks) * DR;
            let vrow = (hr.vb + j * hr.vs) * DR;
            var part = F(0.0);
            for (var u = 0u; u < CPL; u = u + 1u) {
                part = fma(qv[u], F(k[at(krow, chan(t, u))]), part);
            }
            let s = lanes_sum(hsum(part));
            let m_new = max(m, s);
            let corr = exp2(m - m_new);
            let e = exp2(s - m_new);
            l = fma(l, corr, e);
            for (var u = 0u; u < CPL; u = u + 1u) {
                acc[u] = fma(F(e), F(v[at(vrow, chan(t, u))]), acc[u] * corr);
            }
            m = m_new;
        }
        let inv = 1.0 / l;
        let orow = (hr.ob + i * hr.os) * DR;
        for (var u = 0u; u < CPL; u = u + 1u) {
            let c = chan(t, u);
            if (c < DR) {
                o[orow + c] = Row(acc[u] * inv);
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
    var qv: array<F, CPL>;
    var gv: array<F, CPL>;
    var acc: array<F, CPL>;
    for (var i = 0u; i < p.lq; i = i + 1u) {
        let r = head * p.lq + i;
        let qrow = (hr.qb + i * hr.qs) * DR;
        let orow = (hr.ob + i * hr.os) * DR;
        for (var u = 0u; u < CPL; u = u + 1u) {
            let c = chan(t, u);
            qv[u] = select(F(0.0), F(q[at(qrow, c)]) * p.qscale, c < DR);
            gv[u] = select(F(0.0), F(d_o[at(orow, c)]), c < DR);
            acc[u] = F(0.0);
        }
        let lse2 = lse[r] * LOG2E;
        let dl = delta[r];
        for (var j = 0u; j < key_end(i); j = j + 1u) {
            let krow = (hr.kb + j * hr.ks) * DR;
            let vrow = (hr.vb + j * hr.vs) * DR;
            var kj: array<F, CPL>;
            var ps = F(0.0);
            var pdp = F(0.0);
            for (var u = 0u; u < CPL; u = u + 1u) {
                let c = chan(t, u);
                kj[u] = F(k[at(krow, c)]);
                ps = fma(qv[u], kj[u], ps);
                pdp = fma(gv[u], F(v[at(vrow, c)]), pdp);
            }
            let sdp = lanes_sum2(vec2<f32>(hsum(ps), hsum(pdp)));
            let ds = exp2(sdp.x - lse2) * (sdp.y - dl);
            for (var u = 0u; u < CPL; u = u + 1u) {
                acc[u] = fma(F(ds), kj[u], acc[u]);
            }
        }
        for (var u = 0u; u < CPL; u = u + 1u) {
            let c = chan(t, u);
            if (c < DR) {
                dq[qrow + c] = Row(acc[u] * p.scale);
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
    var kv: array<F, CPL>;
    var vv: array<F, CPL>;
    var dka: array<F, CPL>;
    var dva: array<F, CPL>;
    let hr = head_rows(head);
    for (var j = 0u; j < p.lk; j = j + 1u) {
        let krow = (hr.kb + j * hr.ks) * DR;
        let vrow = (hr.vb + j * hr.vs) * DR;
        for (var u = 0u; u < CPL; u = u + 1u) {
            let c = chan(t, u);
            kv[u] = select(F(0.0), F(k[at(krow, c)]), c < DR);
            vv[u] = select(F(0.0), F(v[at(vrow, c)]), c < DR);
            dka[u] = F(0.0);
            dva[u] = F(0.0);
        }
        // Under a causal mask only queries i >= j see key j.
        for (var i = select(0u, j, p.causal != 0u); i < p.lq; i = i + 1u) {
            let r = head * p.lq + i;
            let qrow = (hr.qb + i * hr.qs) * DR;
            let orow = (hr.ob + i * hr.os) * DR;
            var qi: array<F, CPL>;
            var gi: array<F, CPL>;
            var ps = F(0.0);
            var pdp = F(0.0);
            for (var u = 0u; u < CPL; u = u + 1u) {
                let c = chan(t, u);
                qi[u] = F(q[at(qrow, c)]);
                gi[u] = F(d_o[at(orow, c)]);
                ps = fma(qi[u] * p.qscale, kv[u], ps);
                pdp = fma(vv[u], gi[u], pdp);
            }
            let sdp = lanes_sum2(vec2<f32>(hsum(ps), hsum(pdp)));
            let pij = exp2(sdp.x - lse[r] * LOG2E);
            let ds = pij * (sdp.y - delta[r]);
            for (var u = 0u; u < CPL; u = u + 1u) {
                dva[u] = fma(F(pij), gi[u], dva[u]);
                dka[u] = fma(F(ds), qi[u], dka[u]);
            }
        }
        for (var u = 0u; u < CPL; u = u + 1u) {
            let c = chan(t, u);
            if (c < DR) {
                dk[krow + c] = Row(dka[u] * p.scale);
                dv[vrow + c] = Row(dva[u]);
            }
        }
    }
}
