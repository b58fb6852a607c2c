// Optimizer kernels: one Adam/AdamW step over a parameter tensor, and the global-norm clipping
// coefficient. The coefficient lives in a one-element device buffer so clipping needs no host
// round trip: the step kernel multiplies every gradient by it.

struct Params {
    n: u32,
    row: u32,          // threads per grid row
    decoupled: u32,    // 1: AdamW (decay the weight), 0: Adam with L2 added to the gradient
    _pad0: u32,
    lr: f32,
    beta1: f32,
    beta2: f32,
    eps: f32,
    weight_decay: f32,
    bias_correction1: f32,      // 1 - beta1^t
    bias_correction2_sqrt: f32, // sqrt(1 - beta2^t)
    max_norm: f32,              // clip_scale only
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read_write> param: array<f32>;
@group(0) @binding(2) var<storage, read> grad: array<f32>;
@group(0) @binding(3) var<storage, read_write> exp_avg: array<f32>;
@group(0) @binding(4) var<storage, read_write> exp_avg_sq: array<f32>;
@group(0) @binding(5) var<storage, read> grad_scale: array<f32>;
@group(0) @binding(6) var<storage, read> sum_squares: array<f32>;
@group(0) @binding(7) var<storage, read_write> scale_out: array<f32>;

// The same arithmetic, in the same order, as torch.optim.Adam / AdamW (single-tensor path).
@compute @workgroup_size(256)
fn adam_step(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x + gid.y * p.row;
    if (i >= p.n) { return; }
    var w = param[i];
    var g = grad[i] * grad_scale[0];
    if (p.decoupled == 1u) {
        w = w * (1.0 - p.lr * p.weight_decay);
    } else {
        g = g + p.weight_decay * w;
    }
    let m = exp_avg[i] + (g - exp_avg[i]) * (1.0 - p.beta1);
    let v = exp_avg_sq[i] * p.beta2 + (1.0 - p.beta2) * g * g;
    exp_avg[i] = m;
    exp_avg_sq[i] = v;
    let denom = sqrt(v) / p.bias_correction2_sqrt + p.eps;
    param[i] = w - (p.lr / p.bias_correction1) * (m / denom);
}

// scale = min(1, max_norm / (||g|| + 1e-6)), as torch.nn.utils.clip_grad_norm_.
@compute @workgroup_size(1)
fn clip_scale() {
    scale_out[0] = min(1.0, p.max_norm / (sqrt(sum_squares[0]) + 1e-6));
}
