// Optimizer kernels: one Adam/AdamW step over a parameter tensor, the global-norm clipping
// coefficient, and dynamic loss scaling. The coefficient lives in a one-element device buffer so
// clipping needs no host round trip: the step kernel multiplies every gradient by it.
//
// Loss scaling (adam_step_scaled) keeps the same rule: the backward started from the scale S
// instead of 1, find_non_finite flags any inf or NaN gradient, scaler_update turns the flag and
// the scaler's state into this step's gradient factor (1 / S, times the clipping coefficient of
// the unscaled norm) and skip bit and moves the scale on, and every tensor's update reads them
// from the device. The whole step stays one batch of device work, as without scaling.

struct Params {
    n: u32,
    row: u32,          // threads per grid row
    decoupled: u32,    // 1: AdamW (decay the weight), 0: Adam with L2 added to the gradient
    clip: u32,         // scaler_update: 1 to clip the global norm to max_norm
    lr: f32,
    beta1: f32,
    beta2: f32,
    eps: f32,
    weight_decay: f32,
    bias_correction1: f32,      // 1 - beta1^t
    bias_correction2_sqrt: f32, // sqrt(1 - beta2^t)
    max_norm: f32,              // clip_scale, scaler_update
    growth: f32,                // scaler_update: factor after growth_interval good steps
    backoff: f32,               // scaler_update: factor after a non-finite gradient
    growth_interval: u32,       // scaler_update: 0 never grows
    corrections: u32,           // scaler_update: entries (t = 1 ..) of the bias-correction table
    checked: array<vec4<u32>, 2>, // find_non_finite: the length of check0 .. check6
}

// The loss scaler's state on the device (src/train/scaler.rs mirrors it). The counters are u32
// so they stay exact however long the run; the step fields are what this step's updates read.
struct Scaler {
    scale: f32,
    good_steps: u32, // consecutive steps without a non-finite gradient since the last change
    skipped: u32,    // steps skipped so far
    applied: u32,    // updates applied so far (Adam's t for bias correction)
    mult: f32,       // this step: the factor every gradient is multiplied by
    bc1: f32,        // this step: 1 - beta1^t
    bc2_sqrt: f32,   // this step: sqrt(1 - beta2^t)
    skip: u32,       // this step: 1 when its update is skipped
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read_write> param: array<f32>;
@group(0) @binding(2) var<storage, read> grad: array<f32>;
@group(0) @binding(3) var<storage, read_write> exp_avg: array<f32>;
@group(0) @binding(4) var<storage, read_write> exp_avg_sq: array<f32>;
@group(0) @binding(5) var<storage, read> grad_scale: array<f32>;
@group(0) @binding(6) var<storage, read> sum_squares: array<f32>;
@group(0) @binding(7) var<storage, read_write> scale_out: array<f32>;
@group(0) @binding(8) var<storage, read_write> found_non_finite: array<atomic<u32>>;
@group(0) @binding(9) var<storage, read_write> scaler: Scaler;
@group(0) @binding(10) var<storage, read> bias_corrections: array<f32>; // (bc1, bc2_sqrt) for t = 1 ..
@group(0) @binding(11) var<storage, read> scaler_step: Scaler;
// find_non_finite: seven gradients a launch (with the flag, the eight storage bindings every
// adapter offers), their lengths in p.checked (a binding may be longer); a launch with fewer
// binds one again with length 0.
@group(0) @binding(12) var<storage, read> check0: array<f32>;
@group(0) @binding(13) var<storage, read> check1: array<f32>;
@group(0) @binding(14) var<storage, read> check2: array<f32>;
@group(0) @binding(15) var<storage, read> check3: array<f32>;
@group(0) @binding(16) var<storage, read> check4: array<f32>;
@group(0) @binding(17) var<storage, read> check5: array<f32>;
@group(0) @binding(18) var<storage, read> check6: array<f32>;

// The same arithmetic, in the same order, as torch.optim.Adam / AdamW (single-tensor path), on
// the gradient already multiplied by its factor.
fn adam_update(i: u32, g_in: f32, bias_correction1: f32, bias_correction2_sqrt: f32) {
    var w = param[i];
    var g = g_in;
    if (p.decoupled == 1u) {
        w = w * (1.0 - p.lr * p.weight_decay);
    } else {
        g = g + p.weight_decay * w;
    }
    let m = exp_avg[i] + (g - exp_avg[i]) * (1.0 - p.beta1);
    let v = exp_avg_sq[i] * p.beta2 + (1.0 - p.beta2) * g * g;
    exp_avg[i] = m;
    exp_avg_sq[i] = v;
    let denom = sqrt(v) / bias_correction2_sqrt + p.eps;
    param[i] = w - (p.lr / bias_correction1) * (m / denom);
}

@compute @workgroup_size(256)
fn adam_step(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x + gid.y * p.row;
    if (i >= p.n) { return; }
    adam_update(i, grad[i] * grad_scale[0], p.bias_correction1, p.bias_correction2_sqrt);
}

// scale = min(1, max_norm / (||g|| + 1e-6)), as torch.nn.utils.clip_grad_norm_.
@compute @workgroup_size(1)
fn clip_scale() {
    scale_out[0] = min(1.0, p.max_norm / (sqrt(sum_squares[0]) + 1e-6));
}

// Infinity or NaN: every exponent bit set. Read off the bits, which a compiler that assumes
// floats finite cannot fold away as it may `x != x`.
fn non_finite(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x7f800000u) == 0x7f800000u;
}

fn flag_non_finite(x: f32) {
    if (non_finite(x)) {
        atomicStore(&found_non_finite[0], 1u);
    }
}

// Raises the flag when any element of seven gradients is infinite or NaN (thread i reads element
// i of each that long; the grid covers the longest). Only such elements write, so finite
// gradients cost one read per element and no atomic traffic.
@compute @workgroup_size(256)
fn find_non_finite(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x + gid.y * p.row;
    if (i < p.checked[0].x) { flag_non_finite(check0[i]); }
    if (i < p.checked[0].y) { flag_non_finite(check1[i]); }
    if (i < p.checked[0].z) { flag_non_finite(check2[i]); }
    if (i < p.checked[0].w) { flag_non_finite(check3[i]); }
    if (i < p.checked[1].x) { flag_non_finite(check4[i]); }
    if (i < p.checked[1].y) { flag_non_finite(check5[i]); }
    if (i < p.checked[1].z) { flag_non_finite(check6[i]); }
}

// find_non_finite for one large gradient (check0): one test a thread, where the seven-way kernel
// makes every thread test seven lengths.
@compute @workgroup_size(256)
fn find_non_finite_one(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x + gid.y * p.row;
    if (i < p.checked[0].x) { flag_non_finite(check0[i]); }
}

// After every gradient was checked and before any update: this step's factor, bias corrections
// and skip bit, then the scale moved on as torch.amp.GradScaler.update moves it (halved on a
// non-finite gradient, grown after growth_interval good steps in a row, kept when growing would
// overflow), and the flag lowered for the next step. One thread: a handful of scalars.
@compute @workgroup_size(1)
fn scaler_update() {
    let skip = atomicLoad(&found_non_finite[0]) != 0u;
    atomicStore(&found_non_finite[0], 0u);
    let s = scaler.scale;
    // 1 / S is exact for the powers of two dynamic scaling uses, so the unscaled gradient is the
    // one an unscaled backward gives. Clipping sees the unscaled norm: ||S g|| / S.
    let inv = 1.0 / s;
    var mult = inv;
    if (p.clip == 1u) {
        mult = inv * min(1.0, p.max_norm / (sqrt(sum_squares[0]) * inv + 1e-6));
    }
    scaler.mult = mult;
    if (skip) {
        scaler.skip = 1u;
        scaler.scale = s * p.backoff;
        scaler.good_steps = 0u;
        scaler.skipped = scaler.skipped + 1u;
        return;
    }
    scaler.skip = 0u;
    // The host computed 1 - beta^t for every t it may reach, as the unscaled step computes them,
    // so a skipped step leaves the bias corrections of the next ones as if it never ran.
    let t = min(scaler.applied + 1u, max(p.corrections, 1u));
    scaler.bc1 = bias_corrections[2u * (t - 1u)];
    scaler.bc2_sqrt = bias_corrections[2u * (t - 1u) + 1u];
    scaler.applied = scaler.applied + 1u;
    let good = scaler.good_steps + 1u;
    if (p.growth_interval > 0u && good >= p.growth_interval) {
        let grown = s * p.growth;
        if (!non_finite(grown)) {
            scaler.scale = grown;
        }
        scaler.good_steps = 0u;
    } else {
        scaler.good_steps = good;
    }
}

// One tensor's update under loss scaling: nothing at all (weight, moments) on a skipped step.
@compute @workgroup_size(256)
fn adam_step_scaled(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x + gid.y * p.row;
    if (i >= p.n || scaler_step.skip != 0u) { return; }
    adam_update(i, grad[i] * scaler_step.mult, scaler_step.bc1, scaler_step.bc2_sqrt);
}
