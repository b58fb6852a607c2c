// Shared part (spliced in at `// @part conv2d_params`): the uniform and bindings of both conv2d
// kernel families. Mirrored by `Params` in src/ops/conv2d.rs; the pipeline cache checks the sizes
// agree.

struct Params {
    batch: u32,
    cin: u32,
    h: u32,
    w: u32,
    cout: u32,
    oh: u32,
    ow: u32,
    kh: u32,
    kw: u32,
    stride: u32,
    pad: u32,
    has_bias: u32,
    m: u32,       // GEMM rows of this launch
    n: u32,       // GEMM columns
    k: u32,       // reduction length (backward-weight: per wg.z split)
    k_total: u32, // whole reduction length (backward-weight: batch * oh * ow)
    gx: u32,      // forward and backward-data: column tile = wg.x + wg.z * gx
    flags: u32,   // forward: bit 0 adds the residual (bound in gy's slot), bit 1 applies ReLU
    _pad1: u32,
    _pad2: u32,
}

// Storage of the inputs (S) and of the output (O): f16 in the f16 variants (src/ops/conv2d.rs,
// which also enables f16 at the file's `// @ENABLE`), except that backward-weight's partial sums
// stay f32 (O = f32) to be summed over the splits in f32. Loads convert to f32 and stores from
// it, so every accumulator is f32.
alias S = f32;
alias O = f32;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<S>;
@group(0) @binding(2) var<storage, read> wt: array<S>;
@group(0) @binding(3) var<storage, read> gy: array<S>;
@group(0) @binding(4) var<storage, read> bias: array<S>;
@group(0) @binding(5) var<storage, read_write> out: array<O>;

// The forward's store at output index `idx` of channel `row`: the bias, the residual, ReLU (a
// ResNet block's end with its BatchNorm folded into the weights and bias).
fn forward_epilogue(idx: u32, row: u32, v: f32) -> f32 {
    var y = v;
    if (p.has_bias != 0u) {
        y = y + f32(bias[row]);
    }
    if ((p.flags & 1u) != 0u) {
        y = y + f32(gy[idx]);
    }
    if ((p.flags & 2u) != 0u) {
        y = max(y, 0.0);
    }
    return y;
}
