// Shared part (spliced in at `// @part elementwise_ops`): the parameters of the elementwise
// kernels (shaders/elementwise.wgsl, scalar; shaders/elementwise_vec4.wgsl, vec4) and the
// maps, bindings, strided copy and unary kernels both use.

struct Params {
    n: u32,          // output elements (vec4s in the vec4 kernels)
    op: u32,         // which map (see the constants below)
    rank: u32,       // dimensions used in shape/sa/sb
    row: u32,        // threads per grid row: workgroups in x times 256
    alpha: f32,
    beta: f32,
    contiguous: u32, // scalar kernels: 1 when a and b have the output's shape, no index arithmetic
    swap: u32,       // vec4 broadcast kernels: 1 when the broadcast operand is the left one
    shape: array<vec4<u32>, 2>, // output shape, up to 8 dims (vec4 broadcast kernels: [0].x the row
                                // or plane in vec4s, [0].y the channels)
    sa: array<vec4<u32>, 2>,    // element strides of a (0 on broadcast dims)
    sb: array<vec4<u32>, 2>,    // element strides of b
}

@group(0) @binding(0) var<uniform> p: Params;

const U_IDENTITY: u32 = 0u;
const U_NEG: u32 = 1u;
const U_EXP: u32 = 2u;
const U_LOG: u32 = 3u;
const U_RELU: u32 = 4u;
const U_SIGMOID: u32 = 5u;
const U_TANH: u32 = 6u;
const U_SQRT: u32 = 7u;
const U_ABS: u32 = 8u;
const U_SQUARE: u32 = 9u;
const U_AFFINE: u32 = 10u;   // alpha * x + beta
const U_RECIP: u32 = 11u;
const U_POW: u32 = 12u;      // x ^ alpha
const U_QUICK_GELU: u32 = 13u; // x * sigmoid(1.702 x), CLIP's activation

const B_ADD: u32 = 0u;
const B_SUB: u32 = 1u;
const B_MUL: u32 = 2u;
const B_DIV: u32 = 3u;
const B_MAX: u32 = 4u;
const B_MIN: u32 = 5u;
const B_GE: u32 = 6u;      // 1 where a >= b, else 0

fn linear(gid: vec3<u32>) -> u32 {
    return gid.x + gid.y * p.row;
}

// The operands and output, in units of SV: V as stored (each file says what SV is: V, or in the
// f16 variants V's f16 twin). Loads convert to V and stores from it, so the maps run in f32.
@group(0) @binding(1) var<storage, read> a: array<SV>;
@group(0) @binding(2) var<storage, read> b: array<SV>;
@group(0) @binding(3) var<storage, read_write> out: array<SV>;

// The maps, on V: each file that splices this part in says what V is (f32 in the strided
// kernels, vec4<f32> in the vec4 ones), so the two kernels share one definition of every map.

fn sigmoid(x: V) -> V {
    // exp of a non-positive argument never overflows; the two forms are the two branches of sigmoid.
    let e = exp(-abs(x));
    return select(e / (1.0 + e), 1.0 / (1.0 + e), x >= V(0.0));
}

fn unary(op: u32, x: V) -> V {
    switch op {
        case U_IDENTITY: { return x; }
        case U_NEG: { return -x; }
        case U_EXP: { return exp(x); }
        case U_LOG: { return log(x); }
        case U_RELU: { return max(x, V(0.0)); }
        case U_SIGMOID: { return sigmoid(x); }
        case U_TANH: { return tanh(x); }
        case U_SQRT: { return sqrt(x); }
        case U_ABS: { return abs(x); }
        case U_SQUARE: { return x * x; }
        case U_AFFINE: { return p.alpha * x + p.beta; }
        case U_RECIP: { return 1.0 / x; }
        case U_POW: { return pow(x, V(p.alpha)); }
        case U_QUICK_GELU: { return x * sigmoid(1.702 * x); }
        default: { return x; }
    }
}

// d unary(op, x) / dx.
fn unary_derivative(op: u32, x: V) -> V {
    switch op {
        case U_IDENTITY: { return V(1.0); }
        case U_NEG: { return V(-1.0); }
        case U_EXP: { return exp(x); }
        case U_LOG: { return 1.0 / x; }
        case U_RELU: { return select(V(0.0), V(1.0), x > V(0.0)); }
        case U_SIGMOID: { let s = sigmoid(x); return s * (1.0 - s); }
        case U_TANH: { let t = tanh(x); return 1.0 - t * t; }
        case U_SQRT: { return 0.5 / sqrt(x); }
        case U_ABS: { return sign(x); }
        case U_SQUARE: { return 2.0 * x; }
        case U_AFFINE: { return V(p.alpha); }
        case U_RECIP: { return -1.0 / (x * x); }
        case U_POW: { return p.alpha * pow(x, V(p.alpha - 1.0)); }
        case U_QUICK_GELU: { let s = sigmoid(1.702 * x); return s + 1.702 * x * s * (1.0 - s); }
        default: { return V(1.0); }
    }
}

fn binary(op: u32, x: V, y: V) -> V {
    switch op {
        case B_ADD: { return x + y; }
        case B_SUB: { return x - y; }
        case B_MUL: { return x * y; }
        case B_DIV: { return x / y; }
        case B_MAX: { return max(x, y); }
        case B_MIN: { return min(x, y); }
        default: { return select(V(0.0), V(1.0), x >= y); }
    }
}

// out = unary(a); p.n counts V's.
@compute @workgroup_size(256)
fn unary_forward(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = linear(gid);
    if (i >= p.n) { return; }
    out[i] = SV(unary(p.op, V(a[i])));
}

// out = b * unary'(a): a is the forward input, b the output gradient.
@compute @workgroup_size(256)
fn unary_backward(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = linear(gid);
    if (i >= p.n) { return; }
    out[i] = SV(V(b[i]) * unary_derivative(p.op, V(a[i])));
}

fn dim(v: array<vec4<u32>, 2>, d: u32) -> u32 {
    return v[d / 4u][d % 4u];
}

// Offsets into a and b for output linear index i, and i's coordinate along the last dimension.
// Integer division is slow on CPU adapters (no vector divide), so strided kernels call this once
// per run of consecutive outputs and then step the offsets along the last dimension.
struct Cursor {
    oa: u32,
    ob: u32,
    last: u32,
}

fn cursor(i: u32) -> Cursor {
    var rem = i;
    var c = Cursor(0u, 0u, 0u);
    for (var d = i32(p.rank) - 1; d >= 0; d = d - 1) {
        let size = dim(p.shape, u32(d));
        let coord = rem % size;
        if (u32(d) == p.rank - 1u) {
            c.last = coord;
        }
        c.oa = c.oa + coord * dim(p.sa, u32(d));
        c.ob = c.ob + coord * dim(p.sb, u32(d));
        rem = rem / size;
    }
    return c;
}

// Outputs per thread in the strided kernels (launchers size their grids with it).
const PER_THREAD: u32 = 8u;

// out[i] = alpha * a[strided(i)]: broadcast (stride 0), permute and transpose are all this one
// gather; PER_THREAD consecutive outputs per thread. On vec4s (shaders/elementwise_vec4.wgsl) where
// the innermost dimension is contiguous in both and a multiple of 4: shape and strides count vec4s.
@compute @workgroup_size(256)
fn strided_copy(@builtin(global_invocation_id) gid: vec3<u32>) {
    let start = linear(gid) * PER_THREAD;
    if (start >= p.n) { return; }
    let end = min(start + PER_THREAD, p.n);
    let last = p.rank - 1u;
    let size = dim(p.shape, last);
    let step_a = dim(p.sa, last);
    var c = cursor(start);
    for (var i = start; i < end; i = i + 1u) {
        out[i] = SV(p.alpha * V(a[c.oa]));
        c.last = c.last + 1u;
        c.oa = c.oa + step_a;
        if (c.last == size && i + 1u < end) {
            c = cursor(i + 1u);
        }
    }
}
