// @ENABLE
// Elementwise kernels on vec4s, for the common layouts whose innermost size is a multiple of 4
// (the launcher in src/ops/elementwise.rs picks them per launch; shaders/elementwise.wgsl has the
// general strided kernels). p.n counts vec4s. One vec4 load per operand instead of four scalar
// loads, and no index arithmetic per element: the broadcast kernels divide once per thread and
// then step a counter.

// The maps of the shared part work on vec4s here, stored as vec4s of S (f16 in the f16 variant,
// which src/ops/elementwise.rs generates: it also enables f16 at the file's first line).
alias V = vec4<f32>;
alias S = f32;
alias SV = vec4<S>;

// @part elementwise_ops

// The channel kernel's per-channel vector, one scalar per channel (any count).
@group(0) @binding(4) var<storage, read> channel: array<S>;

// vec4s per thread in the broadcast kernels (launchers size their grids with it).
const VEC_PER_THREAD: u32 = 4u;

// x (op) y where x is the full operand and y the broadcast one, or y (op) x when p.swap is 1.
fn broadcast_op(x: vec4<f32>, y: vec4<f32>) -> vec4<f32> {
    let swap = p.swap == 1u;
    return binary(p.op, select(x, y, swap), select(y, x, swap));
}

// out = a (op) b, all three of the output's shape.
@compute @workgroup_size(256)
fn binary_same(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = linear(gid);
    if (i >= p.n) { return; }
    out[i] = SV(binary(p.op, V(a[i]), V(b[i])));
}

// Rows [R, W] (a) against one row [W] (b), W = 4 * p.shape[0].x: b's index is the column, kept
// as a counter that wraps at the row's end.
@compute @workgroup_size(256)
fn binary_row(@builtin(global_invocation_id) gid: vec3<u32>) {
    let start = linear(gid) * VEC_PER_THREAD;
    if (start >= p.n) { return; }
    let end = min(start + VEC_PER_THREAD, p.n);
    let width = p.shape[0].x;
    var j = start % width;
    for (var i = start; i < end; i = i + 1u) {
        out[i] = SV(broadcast_op(V(a[i]), V(b[j])));
        j = j + 1u;
        if (j == width) { j = 0u; }
    }
}

// Planes [N, C, P] (a) against one value per channel [C] (channel), P = 4 * p.shape[0].x and
// C = p.shape[0].y: the channel is fixed along a plane and advances at its end.
@compute @workgroup_size(256)
fn binary_channel(@builtin(global_invocation_id) gid: vec3<u32>) {
    let start = linear(gid) * VEC_PER_THREAD;
    if (start >= p.n) { return; }
    let end = min(start + VEC_PER_THREAD, p.n);
    let plane = p.shape[0].x;
    let channels = p.shape[0].y;
    let q = start / plane;
    var r = start - q * plane;
    var c = q % channels;
    var y = vec4<f32>(f32(channel[c]));
    for (var i = start; i < end; i = i + 1u) {
        out[i] = SV(broadcast_op(V(a[i]), y));
        r = r + 1u;
        if (r == plane) {
            r = 0u;
            c = c + 1u;
            if (c == channels) { c = 0u; }
            if (i + 1u < end) { y = vec4<f32>(f32(channel[c])); }
        }
    }
}

@compute @workgroup_size(256)
fn fill(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = linear(gid);
    if (i >= p.n) { return; }
    out[i] = SV(vec4<f32>(p.alpha));
}
