// Shared part (spliced in at `// @part matmul_vec4`): the operands of the matmul kernels that
// load A and B as vec4s (regblock, subgroup), and scalar access to them for the edges.

@group(0) @binding(1) var<storage, read> a: array<vec4<S>>;
@group(0) @binding(2) var<storage, read> b: array<vec4<S>>;
@group(0) @binding(3) var<storage, read_write> c: array<S>;

// The vec4 at vec4 index `i`, and the element at element index `i`, in f32.
fn a_vec4(i: u32) -> vec4<f32> {
    return vec4<f32>(a[i]);
}
fn b_vec4(i: u32) -> vec4<f32> {
    return vec4<f32>(b[i]);
}
fn a_scalar(i: u32) -> f32 {
    return f32(a[i >> 2u][i & 3u]);
}
fn b_scalar(i: u32) -> f32 {
    return f32(b[i >> 2u][i & 3u]);
}
