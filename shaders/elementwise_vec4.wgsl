// Elementwise kernels on vec4s, for the common layouts whose innermost size is a multiple of 4
// (the launcher in src/ops/elementwise.rs picks them per launch; shaders/elementwise.wgsl has the
// general strided kernels). p.n counts vec4s. One vec4 load per operand instead of four scalar
// loads, and no index arithmetic per element: the broadcast kernels divide once per thread and
// then step a counter.

// @part elementwise_ops

@group(0) @binding(1) var<storage, read> a: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> b: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> out: array<vec4<f32>>;
// The channel kernel's per-channel vector, one scalar per channel (any count).
@group(0) @binding(4) var<storage, read> channel: array<f32>;

// vec4s per thread in the broadcast kernels (launchers size their grids with it).
const VEC_PER_THREAD: u32 = 4u;

fn sigmoid4(x: vec4<f32>) -> vec4<f32> {
    // exp of a non-positive argument never overflows; the two forms are the two branches of sigmoid.
    let e = exp(-abs(x));
    return select(e / (1.0 + e), 1.0 / (1.0 + e), x >= vec4<f32>(0.0));
}

fn unary4(op: u32, x: vec4<f32>) -> vec4<f32> {
    switch op {
        case U_IDENTITY: { return x; }
        case U_NEG: { return -x; }
        case U_EXP: { return exp(x); }
        case U_LOG: { return log(x); }
        case U_RELU: { return max(x, vec4<f32>(0.0)); }
        case U_SIGMOID: { return sigmoid4(x); }
        case U_TANH: { return tanh(x); }
        case U_SQRT: { return sqrt(x); }
        case U_ABS: { return abs(x); }
        case U_SQUARE: { return x * x; }
        case U_AFFINE: { return p.alpha * x + p.beta; }
        case U_RECIP: { return 1.0 / x; }
        case U_POW: { return pow(x, vec4<f32>(p.alpha)); }
        case U_QUICK_GELU: { return x * sigmoid4(1.702 * x); }
        default: { return x; }
    }
}

fn unary_derivative4(op: u32, x: vec4<f32>) -> vec4<f32> {
    switch op {
        case U_IDENTITY: { return vec4<f32>(1.0); }
        case U_NEG: { return vec4<f32>(-1.0); }
        case U_EXP: { return exp(x); }
        case U_LOG: { return 1.0 / x; }
        case U_RELU: { return select(vec4<f32>(0.0), vec4<f32>(1.0), x > vec4<f32>(0.0)); }
        case U_SIGMOID: { let s = sigmoid4(x); return s * (1.0 - s); }
        case U_TANH: { let t = tanh(x); return 1.0 - t * t; }
        case U_SQRT: { return 0.5 / sqrt(x); }
        case U_ABS: { return sign(x); }
        case U_SQUARE: { return 2.0 * x; }
        case U_AFFINE: { return vec4<f32>(p.alpha); }
        case U_RECIP: { return -1.0 / (x * x); }
        case U_POW: { return p.alpha * pow(x, vec4<f32>(p.alpha - 1.0)); }
        case U_QUICK_GELU: {
            let s = sigmoid4(1.702 * x);
            return s + 1.702 * x * s * (1.0 - s);
        }
        default: { return vec4<f32>(1.0); }
    }
}

fn binary4(op: u32, x: vec4<f32>, y: vec4<f32>) -> vec4<f32> {
    switch op {
        case B_ADD: { return x + y; }
        case B_SUB: { return x - y; }
        case B_MUL: { return x * y; }
        case B_DIV: { return x / y; }
        case B_MAX: { return max(x, y); }
        case B_MIN: { return min(x, y); }
        default: { return select(vec4<f32>(0.0), vec4<f32>(1.0), x >= y); }
    }
}

// x (op) y where x is the full operand and y the broadcast one, or y (op) x when p.swap is 1.
fn broadcast_op(x: vec4<f32>, y: vec4<f32>) -> vec4<f32> {
    let swap = p.swap == 1u;
    return binary4(p.op, select(x, y, swap), select(y, x, swap));
}

// out = unary(a)
@compute @workgroup_size(256)
fn unary_forward(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = linear(gid);
    if (i >= p.n) { return; }
    out[i] = unary4(p.op, a[i]);
}

// out = b * unary'(a): a is the forward input, b the output gradient.
@compute @workgroup_size(256)
fn unary_backward(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = linear(gid);
    if (i >= p.n) { return; }
    out[i] = b[i] * unary_derivative4(p.op, a[i]);
}

// out = a (op) b, all three of the output's shape.
@compute @workgroup_size(256)
fn binary_same(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = linear(gid);
    if (i >= p.n) { return; }
    out[i] = binary4(p.op, a[i], b[i]);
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
        out[i] = broadcast_op(a[i], b[j]);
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
    var y = vec4<f32>(channel[c]);
    for (var i = start; i < end; i = i + 1u) {
        out[i] = broadcast_op(a[i], y);
        r = r + 1u;
        if (r == plane) {
            r = 0u;
            c = c + 1u;
            if (c == channels) { c = 0u; }
            if (i + 1u < end) { y = vec4<f32>(channel[c]); }
        }
    }
}

@compute @workgroup_size(256)
fn fill(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = linear(gid);
    if (i >= p.n) { return; }
    out[i] = vec4<f32>(p.alpha);
}
