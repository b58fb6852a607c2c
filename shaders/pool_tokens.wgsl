// @ENABLE
// The attention pool's tokens (CLIP's AttentionPool2d): x [N, C, HW] becomes seq [N, 1 + HW, C],
// seq[n, 0, :] the spatial mean and seq[n, 1 + i, :] position i, each plus the positional
// embedding pos [1 + HW, C]. One pass instead of five (permute, mean, two cat copies, add).
//
// One thread per (n, c) plane: it reads its plane once (the mean needs all of it) and writes one
// channel of every token, so neighbouring threads write neighbouring addresses. The backward is
// the same walk: dx[n, c, i] = dseq[n, 1 + i, c] + dseq[n, 0, c] / HW. The positional
// embedding's gradient, dseq summed over n, is a reduction the launcher runs.

struct Params {
    planes: u32, // N * C
    c: u32,
    hw: u32,
    row: u32,    // threads per grid row
    inv_hw: f32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

// Storage of x, seq and their gradients: f16 in the f16 variant. The positional embedding is a
// parameter and stays f32; the sums are f32.
alias S = f32;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<S>;
@group(0) @binding(2) var<storage, read> pos: array<f32>;
@group(0) @binding(3) var<storage, read_write> seq: array<S>;
@group(0) @binding(4) var<storage, read> dseq: array<S>;
@group(0) @binding(5) var<storage, read_write> dx: array<S>;

@compute @workgroup_size(64)
fn tokens_forward(@builtin(global_invocation_id) gid: vec3<u32>) {
    let plane = gid.x + gid.y * p.row;
    if (plane >= p.planes) {
        return;
    }
    let n = plane / p.c;
    let ch = plane - n * p.c;
    let first = n * (p.hw + 1u) * p.c + ch; // seq[n, 0, ch]
    var s = 0.0;
    for (var i = 0u; i < p.hw; i = i + 1u) {
        let v = f32(x[plane * p.hw + i]);
        s = s + v;
        seq[first + (i + 1u) * p.c] = S(v + pos[(i + 1u) * p.c + ch]);
    }
    seq[first] = S(s * p.inv_hw + pos[ch]);
}

@compute @workgroup_size(64)
fn tokens_backward(@builtin(global_invocation_id) gid: vec3<u32>) {
    let plane = gid.x + gid.y * p.row;
    if (plane >= p.planes) {
        return;
    }
    let n = plane / p.c;
    let ch = plane - n * p.c;
    let first = n * (p.hw + 1u) * p.c + ch;
    let from_mean = f32(dseq[first]) * p.inv_hw;
    for (var i = 0u; i < p.hw; i = i + 1u) {
        dx[plane * p.hw + i] = S(f32(dseq[first + (i + 1u) * p.c]) + from_mean);
    }
}
