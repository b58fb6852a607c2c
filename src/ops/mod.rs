//! Ops: one module per kernel family. Each holds the launch code, the backward rule recorded on
//! the tape, and a plain-CPU reference (`cpu`) that the tests compare the kernels with.

pub mod attention;
pub mod elementwise;
pub mod embedding;
pub mod layernorm;
pub mod matmul;
pub mod reduce;
pub mod rows;
pub mod shape;
pub mod softmax;

pub use elementwise::Unary;
pub use matmul::{MatmulKernel, MatmulOptions};

use crate::gpu::ShaderSource;

/// Every WGSL file of the engine, by name.
pub const SHADER_FILES: &[(&str, &str)] = &[
    ("elementwise", include_str!("../../shaders/elementwise.wgsl")),
    ("reduce", include_str!("../../shaders/reduce.wgsl")),
    ("matmul_regblock", include_str!("../../shaders/matmul_regblock.wgsl")),
    ("matmul_tiled", include_str!("../../shaders/matmul_tiled.wgsl")),
    ("matmul_subgroup", include_str!("../../shaders/matmul_subgroup.wgsl")),
    ("layernorm", include_str!("../../shaders/layernorm.wgsl")),
    ("attention", include_str!("../../shaders/attention.wgsl")),
    ("attention_subgroup", include_str!("../../shaders/attention_subgroup.wgsl")),
    ("embedding", include_str!("../../shaders/embedding.wgsl")),
    ("softmax", include_str!("../../shaders/softmax.wgsl")),
];

/// The source of a shader file that has no generated variants.
pub(crate) fn shader(name: &'static str) -> &'static ShaderSource {
    use std::sync::OnceLock;
    static SOURCES: OnceLock<Vec<ShaderSource>> = OnceLock::new();
    let all =
        SOURCES.get_or_init(|| SHADER_FILES.iter().map(|(n, code)| ShaderSource::new(*n, *code)).collect());
    all.iter().find(|s| s.key == name).expect("shader name is one of SHADER_FILES")
}

/// Every shader program the engine can build, generated variants included (for validation).
pub fn all_shader_programs() -> Vec<ShaderSource> {
    let mut out: Vec<ShaderSource> =
        SHADER_FILES.iter().map(|(n, code)| ShaderSource::new(*n, *code)).collect();
    out.extend(matmul::all_variants());
    out.extend(attention::all_variants());
    out
}

/// Workgroup size of the one-thread-per-element kernels.
pub(crate) const WG: u32 = 256;

/// Threads per grid row for a launch of `groups` (see `gpu::grid_1d`).
pub(crate) fn row_threads(groups: [u32; 3]) -> u32 {
    groups[0] * WG
}

/// Row-major element strides of `shape`.
pub fn contiguous_strides(shape: &[usize]) -> Vec<usize> {
    let mut strides = vec![1; shape.len()];
    for d in (0..shape.len().saturating_sub(1)).rev() {
        strides[d] = strides[d + 1] * shape[d + 1];
    }
    strides
}
