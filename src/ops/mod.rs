//! Ops: one module per kernel family. Each holds the launch code, the backward rule recorded on
//! the tape, and a plain-CPU reference (`cpu`) that the tests compare the kernels with.

pub mod attention;
pub mod batchnorm;
pub mod concat;
pub mod conv2d;
pub mod elementwise;
pub mod embedding;
pub mod infonce;
pub mod layernorm;
pub mod matmul;
pub mod pool;
pub mod reduce;
pub mod rows;
pub mod shape;
pub mod softmax;

pub use batchnorm::{BatchNormKernel, BatchNormOptions};
pub use conv2d::{Conv2dKernel, Conv2dOptions};
pub use elementwise::Unary;
pub use matmul::{MatmulKernel, MatmulOptions};

use crate::gpu::ShaderSource;

/// Every WGSL program file of the engine, by name, with the shared parts it uses appended
/// (WGSL has no includes; module-scope declarations may come in any order).
pub const SHADER_FILES: &[(&str, &str)] = &[
    ("elementwise", include_str!("../../shaders/elementwise.wgsl")),
    ("reduce", include_str!("../../shaders/reduce.wgsl")),
    ("matmul_regblock", include_str!("../../shaders/matmul_regblock.wgsl")),
    ("matmul_tiled", include_str!("../../shaders/matmul_tiled.wgsl")),
    ("matmul_subgroup", include_str!("../../shaders/matmul_subgroup.wgsl")),
    ("infonce", include_str!("../../shaders/infonce.wgsl")),
    ("optim", include_str!("../../shaders/optim.wgsl")),
    ("conv2d", include_str!("../../shaders/conv2d.wgsl")),
    ("conv2d_subgroup", include_str!("../../shaders/conv2d_subgroup.wgsl")),
    ("batchnorm", include_str!("../../shaders/batchnorm.wgsl")),
    ("pool", include_str!("../../shaders/pool.wgsl")),
    ("concat", include_str!("../../shaders/concat.wgsl")),
    (
        "layernorm",
        concat!(include_str!("../../shaders/layernorm.wgsl"), include_str!("../../shaders/row_reduce.wgsl")),
    ),
    ("attention", include_str!("../../shaders/attention.wgsl")),
    ("attention_subgroup", include_str!("../../shaders/attention_subgroup.wgsl")),
    ("embedding", include_str!("../../shaders/embedding.wgsl")),
    (
        "softmax",
        concat!(include_str!("../../shaders/softmax.wgsl"), include_str!("../../shaders/row_reduce.wgsl")),
    ),
];

/// WGSL files that are parts of other files' programs, not programs of their own.
pub const SHADER_PARTS: &[&str] = &["row_reduce"];

/// The source of a shader file that has no generated variants.
pub fn shader(name: &'static str) -> &'static ShaderSource {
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
    out.extend(infonce::all_variants());
    out.extend(conv2d::all_variants());
    out.extend(batchnorm::all_variants());
    out.extend(attention::all_variants());
    out
}

// The families' name tables are tested here (see `variant_tests`).
#[cfg(test)]
use crate::gpu::family::{parse_variant, variant_name};

/// `N` positive integers from a comma-separated environment variable (kernel tuning overrides
/// such as `DECISIONNCE_SUBGROUP_BLOCK=4,1`); `None` when unset or malformed.
pub(crate) fn env_tuning<const N: usize>(var: &str) -> Option<[u32; N]> {
    let text = std::env::var(var).ok()?;
    let values: Vec<u32> = text.split(',').map(|x| x.trim().parse().ok()).collect::<Option<_>>()?;
    let values: [u32; N] = values.try_into().ok()?;
    values.iter().all(|&v| v > 0).then_some(values)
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

#[cfg(test)]
mod variant_tests {
    use super::{MatmulKernel, parse_variant, variant_name};

    #[test]
    fn kernel_names_parse_back_and_errors_list_them() {
        for (name, k) in MatmulKernel::NAMES {
            assert_eq!(MatmulKernel::parse(&format!(" {} ", name.to_uppercase())).unwrap(), k);
            assert_eq!(variant_name(k, &MatmulKernel::NAMES), name);
        }
        let err = parse_variant("matmul", "fast", &MatmulKernel::NAMES).unwrap_err().to_string();
        assert!(err.contains("unknown kernel 'fast': expected subgroup, regblock or tiled"), "{err}");
        let err = parse_variant("x", "b", &[("a", 1)]).unwrap_err().to_string();
        assert!(err.contains("expected a"), "{err}");
    }
}
