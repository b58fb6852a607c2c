// @ENABLE
// Batched C = op(A) op(B), register-blocked with no workgroup memory: the variant for CPU
// adapters (lavapipe). There a workgroup runs on one core with invocations as SIMD lanes,
// barriers are expensive, and a storage load is cheap only when its address is the same for
// every lane (the compiler proves that from workgroup_id and loop counters; anything derived
// from local_invocation_id is a per-lane gather). So:
//
// - every thread of a workgroup shares the same TM rows of C: loads of op(A) are uniform;
// - thread x owns NV vec4 column groups, WG*4 columns apart, so its op(B) loads are one vec4
//   per group per k, neighbouring lanes on neighbouring vec4s;
// - K advances by 4: a uniform vec4 of A serves four FMA steps.
//
// Out-of-range rows and columns are clamped on load and skipped on store, so every shape is
// correct. The constants are rewritten per variant by src/ops/matmul.rs (the file as it stands is
// the default variant and validates on its own).
const TM: u32 = 4u;           // rows of C per workgroup (and per thread)
const NV: u32 = 2u;           // vec4 column groups of C per thread
const WG: u32 = 16u;          // threads per workgroup
const TRANS_A: bool = false;  // A is stored [K, M]
const TRANS_B: bool = false;  // B is stored [N, K]
const A_VEC: bool = true;     // A's contiguous dim (K, or M when transposed) is a multiple of 4
const B_VEC: bool = true;     // B's contiguous dim (N, or K when transposed) is a multiple of 4

// @part matmul_params
// @part matmul_vec4

// op(A)[row, k .. k+4], zero past K (uniform across the workgroup).
fn load_a_row(a_off: u32, row: u32, k: u32) -> vec4<f32> {
    if (!TRANS_A && A_VEC) {
        return a_vec4((a_off + row * p.k + k) >> 2u);
    }
    var v = vec4<f32>(0.0);
    for (var t = 0u; t < 4u; t = t + 1u) {
        let kk = min(k + t, p.k - 1u);
        var x: f32;
        if (TRANS_A) {
            x = a_scalar(a_off + kk * p.m + row);
        } else {
            x = a_scalar(a_off + row * p.k + kk);
        }
        v[t] = select(0.0, x, k + t < p.k);
    }
    return v;
}

// op(B)[k, col .. col+4], zero past K; columns already clamped in range by the caller.
fn load_b_row(b_off: u32, k: u32, col: u32) -> vec4<f32> {
    let kk = min(k, p.k - 1u);
    var v: vec4<f32>;
    if (!TRANS_B && B_VEC) {
        v = b_vec4((b_off + kk * p.n + col) >> 2u);
    } else {
        for (var t = 0u; t < 4u; t = t + 1u) {
            let cc = min(col + t, p.n - 1u);
            if (TRANS_B) {
                v[t] = b_scalar(b_off + cc * p.k + kk);
            } else {
                v[t] = b_scalar(b_off + kk * p.n + cc);
            }
        }
    }
    return select(vec4<f32>(0.0), v, k < p.k);
}

@compute @workgroup_size(WG, 1, 1)
fn matmul(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(local_invocation_id) lid: vec3<u32>,
) {
    let row0 = wg.y * TM;
    // No early return for out-of-range lanes: the uniform-load path needs every lane active.
    let col0 = wg.x * (WG * 4u * NV) + lid.x * 4u;
    let a_off = wg.z * p.batch_a;
    let b_off = wg.z * p.batch_b;
    let c_off = wg.z * p.batch_c;

    var cols: array<u32, NV>;
    for (var j = 0u; j < NV; j = j + 1u) {
        // A vec4 load needs 4 columns in range; N % 4 == 0 there, so clamping keeps alignment.
        cols[j] = min(col0 + WG * 4u * j, select(p.n - 1u, p.n - 4u, B_VEC && !TRANS_B));
    }

    var acc: array<array<vec4<f32>, NV>, TM>;
    for (var k = 0u; k < p.k; k = k + 4u) {
        var av: array<vec4<f32>, TM>;
        if (TRANS_A && A_VEC && TM % 4u == 0u) {
            // A stored [K, M] with M % 4 == 0: one vec4 holds 4 rows at one k.
            for (var q = 0u; q < TM / 4u; q = q + 1u) {
                for (var t = 0u; t < 4u; t = t + 1u) {
                    let kk = min(k + t, p.k - 1u);
                    var v = a_vec4((a_off + kk * p.m + min(row0 + 4u * q, p.m - 4u)) >> 2u);
                    v = select(vec4<f32>(0.0), v, k + t < p.k);
                    av[4u * q][t] = v.x;
                    av[4u * q + 1u][t] = v.y;
                    av[4u * q + 2u][t] = v.z;
                    av[4u * q + 3u][t] = v.w;
                }
            }
        } else {
            for (var i = 0u; i < TM; i = i + 1u) {
                av[i] = load_a_row(a_off, min(row0 + i, p.m - 1u), k);
            }
        }
        // B stored [N, K] with K % 4 == 0: one vec4 holds 4 k of one column; load the 4x4
        // block of each column group once per k step and pick its components below.
        var bt: array<array<vec4<f32>, 4>, NV>;
        if (TRANS_B && B_VEC) {
            for (var j = 0u; j < NV; j = j + 1u) {
                for (var u = 0u; u < 4u; u = u + 1u) {
                    bt[j][u] = b_vec4((b_off + min(cols[j] + u, p.n - 1u) * p.k + k) >> 2u);
                }
            }
        }
        for (var t = 0u; t < 4u; t = t + 1u) {
            var bv: array<vec4<f32>, NV>;
            for (var j = 0u; j < NV; j = j + 1u) {
                if (TRANS_B && B_VEC) {
                    bv[j] = vec4<f32>(bt[j][0][t], bt[j][1][t], bt[j][2][t], bt[j][3][t]);
                } else {
                    bv[j] = load_b_row(b_off, k + t, cols[j]);
                }
            }
            for (var i = 0u; i < TM; i = i + 1u) {
                let s = vec4<f32>(av[i][t]);
                for (var j = 0u; j < NV; j = j + 1u) {
                    acc[i][j] = fma(s, bv[j], acc[i][j]);
                }
            }
        }
    }

    for (var i = 0u; i < TM; i = i + 1u) {
        let row = row0 + i;
        if (row >= p.m) {
            break;
        }
        for (var j = 0u; j < NV; j = j + 1u) {
            let col = col0 + WG * 4u * j;
            for (var u = 0u; u < 4u; u = u + 1u) {
                if (col + u < p.n) {
                    write_c(c_off + row * p.n + col + u, col + u, acc[i][j][u]);
                }
            }
        }
    }
}
