// @ENABLE
// Batched C = op(A) op(B) with workgroup-memory tiles: the variant for GPUs.
//
// 256 threads (16x16) compute a 64x64 tile of C, each thread a 4x4 block. Per step the workgroup
// stages a 64x16 slice of op(A) and a 16x64 slice of op(B) in workgroup memory (each thread loads
// 4 + 4 elements, zero past the edges), so any shape and either transpose is correct; global
// loads are coalesced along whichever dimension is contiguous in memory.

const BM: u32 = 64u;
const BN: u32 = 64u;
const BK: u32 = 16u;
const TRANS_A: bool = false;  // A is stored [K, M]
const TRANS_B: bool = false;  // B is stored [N, K]

// @part matmul_params
@group(0) @binding(1) var<storage, read> a: array<S>;
@group(0) @binding(2) var<storage, read> b: array<S>;
@group(0) @binding(3) var<storage, read_write> c: array<S>;

// As[k][m] and Bs[k][n]: threads read a row of each per k, broadcast-free across the tile.
var<workgroup> As: array<array<f32, 64>, 16>;
var<workgroup> Bs: array<array<f32, 64>, 16>;

fn load_a(a_off: u32, row: u32, k: u32) -> f32 {
    if (row >= p.m || k >= p.k) {
        return 0.0;
    }
    if (TRANS_A) {
        return f32(a[a_off + k * p.m + row]);
    }
    return f32(a[a_off + row * p.k + k]);
}

fn load_b(b_off: u32, k: u32, col: u32) -> f32 {
    if (col >= p.n || k >= p.k) {
        return 0.0;
    }
    if (TRANS_B) {
        return f32(b[b_off + col * p.k + k]);
    }
    return f32(b[b_off + k * p.n + col]);
}

@compute @workgroup_size(16, 16, 1)
fn matmul(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(local_invocation_index) tid: u32,
) {
    let tile_row = wg.y * BM;
    let tile_col = wg.x * BN;
    let a_off = wg.z * p.batch_a;
    let b_off = wg.z * p.batch_b;
    let c_off = wg.z * p.batch_c;

    var acc: array<array<f32, 4>, 4>;
    for (var k0 = 0u; k0 < p.k; k0 = k0 + BK) {
        // 1024 elements of each slice, 4 per thread. Consecutive threads take consecutive
        // elements along the operand's contiguous dimension.
        for (var r = 0u; r < 4u; r = r + 1u) {
            let e = tid + 256u * r;
            if (TRANS_A) {
                let kk = e / BM;
                let mm = e % BM;
                As[kk][mm] = load_a(a_off, tile_row + mm, k0 + kk);
            } else {
                let mm = e / BK;
                let kk = e % BK;
                As[kk][mm] = load_a(a_off, tile_row + mm, k0 + kk);
            }
            if (TRANS_B) {
                let nn = e / BK;
                let kk = e % BK;
                Bs[kk][nn] = load_b(b_off, k0 + kk, tile_col + nn);
            } else {
                let kk = e / BN;
                let nn = e % BN;
                Bs[kk][nn] = load_b(b_off, k0 + kk, tile_col + nn);
            }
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
    }

    // Rows and columns 16 apart: neighbouring threads write neighbouring columns.
    for (var i = 0u; i < 4u; i = i + 1u) {
        let row = tile_row + lid.y + 16u * i;
        for (var j = 0u; j < 4u; j = j + 1u) {
            let col = tile_col + lid.x + 16u * j;
            if (row < p.m && col < p.n) {
                write_c(c_off + row * p.n + col, col, acc[i][j]);
            }
        }
    }
}
