// Shared part (spliced in at `// @part matmul_params`): the uniform of every matmul kernel.
// Mirrored by `Params` in src/ops/matmul/mod.rs; the pipeline cache checks the sizes agree.

struct Params {
    m: u32,
    n: u32,
    k: u32,
    batch_a: u32, // elements between consecutive A matrices (0 broadcasts A)
    batch_b: u32,
    batch_c: u32,
    alpha: f32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
