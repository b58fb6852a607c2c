// Shared part (spliced in at `// @part matmul_params`): the uniform of every matmul kernel.
// Mirrored by `Params` in src/ops/matmul/mod.rs; the pipeline cache checks the sizes agree.

// Storage type of A, B, C, the bias and the kept pre-activation: f16 in the f16 variants
// (src/ops/matmul, which also enables f16 at the file's `// @ENABLE`). Loads convert to f32 and
// stores from it, so every accumulator is f32 whatever the storage.
alias S = f32;

struct Params {
    m: u32,
    n: u32,
    k: u32,
    batch_a: u32, // elements between consecutive A matrices (0 broadcasts A)
    batch_b: u32,
    batch_c: u32,
    alpha: f32,
    flags: u32, // bit 0: add bias[col]
    // Matrices one workgroup sums into its C (1: one product per batch entry). The subgroup
    // kernel's weight-gradient form: workgroup z sums products z * images .. (z + 1) * images,
    // clipped to `batch`, into C[z]. The other kernels take one product per z.
    images: u32,
    batch: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(4) var<storage, read> bias: array<S>;

// alpha * (A B)[row, col], plus the bias of its column when there is one: a linear layer's
// y = x W^T + b in the GEMM's own stores.
fn pre_activation(col: u32, v: f32) -> f32 {
    var z = p.alpha * v;
    if ((p.flags & 1u) != 0u) {
        z = z + f32(bias[col]);
    }
    return z;
}

// Every kernel's store of C at flat index `idx`. The QuickGELU variant (src/ops/matmul)
// replaces this region: it stores the activation and keeps the pre-activation for the backward.
// @EPILOGUE_BEGIN
fn write_c(idx: u32, col: u32, v: f32) {
    c[idx] = S(pre_activation(col, v));
}
// @EPILOGUE_END
