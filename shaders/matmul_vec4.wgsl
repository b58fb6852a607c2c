// Shared part (spliced in at `// @part matmul_vec4`): the operands of the matmul kernels that
// load A and B as vec4s (regblock, subgroup), and scalar access to them for the edges.

@group(0) @binding(1) var<storage, read> a: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> b: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> c: array<f32>;

fn a_scalar(i: u32) -> f32 {
    return a[i >> 2u][i & 3u];
}
fn b_scalar(i: u32) -> f32 {
    return b[i >> 2u][i & 3u];
}
