// @ENABLE
// Elementwise kernels: unary maps and their backward, broadcasting binary maps, strided copies
// (expand, permute, transpose) and fill. One thread per output element; the grid may be 2-D
// (see gpu::grid_1d), so the linear index is rebuilt from both dimensions.

// The maps of the shared part work on scalars here, stored as S (f16 in the f16 variant, which
// src/ops/elementwise.rs generates: it also enables f16 at the file's first line).
alias V = f32;
alias S = f32;
alias SV = S;

// @part elementwise_ops

// out = a (op) b, broadcasting through strides; PER_THREAD consecutive outputs per thread.
@compute @workgroup_size(256)
fn binary_forward(@builtin(global_invocation_id) gid: vec3<u32>) {
    let start = linear(gid) * PER_THREAD;
    if (start >= p.n) { return; }
    let end = min(start + PER_THREAD, p.n);
    if (p.contiguous == 1u) {
        for (var i = start; i < end; i = i + 1u) {
            out[i] = SV(binary(p.op, V(a[i]), V(b[i])));
        }
        return;
    }
    let last = p.rank - 1u;
    let size = dim(p.shape, last);
    let step_a = dim(p.sa, last);
    let step_b = dim(p.sb, last);
    var c = cursor(start);
    for (var i = start; i < end; i = i + 1u) {
        out[i] = SV(binary(p.op, V(a[c.oa]), V(b[c.ob])));
        c.last = c.last + 1u;
        c.oa = c.oa + step_a;
        c.ob = c.ob + step_b;
        if (c.last == size && i + 1u < end) {
            c = cursor(i + 1u);
        }
    }
}

@compute @workgroup_size(256)
fn fill(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = linear(gid);
    if (i >= p.n) { return; }
    out[i] = SV(p.alpha);
}
