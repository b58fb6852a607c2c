//! Ops: one module per kernel family. Each holds the launch code, the backward rule recorded on
//! the tape, and a plain-CPU reference (`cpu`) that the tests compare the kernels with.

pub mod attention;
pub mod batchnorm;
pub mod cast;
pub mod concat;
pub mod conv2d;
pub mod elementwise;
pub mod embedding;
pub mod fusion;
pub mod infonce;
pub mod layernorm;
pub mod linear;
pub mod matmul;
pub(crate) mod output_moments;
pub mod pool;
pub mod reduce;
pub mod rows;
pub mod shape;
pub mod similarity;
pub mod softmax;

pub use batchnorm::{BatchNormKernel, BatchNormOptions, NormParams};
pub use conv2d::{ChannelMoments, Conv2dKernel, Conv2dOptions};
pub use elementwise::Unary;
pub use linear::Activation;
pub use matmul::{MatmulKernel, MatmulOptions};

use crate::gpu::ShaderSource;

/// `(name, text)` of shaders/NAME.wgsl for each name.
macro_rules! wgsl_files {
    ($($name:literal),+ $(,)?) => {
        &[$(($name, include_str!(concat!("../../shaders/", $name, ".wgsl")))),+]
    };
}

/// Every WGSL program file of the engine, by name. A line `// @part NAME` in one stands for the
/// shared part NAME ([`SHADER_PARTS`]), spliced in by [`shader`].
pub const SHADER_FILES: &[(&str, &str)] = wgsl_files![
    "elementwise",
    "elementwise_vec4",
    "elementwise_cast",
    "reduce",
    "matmul_regblock",
    "matmul_tiled",
    "matmul_subgroup",
    "matmul_sum_small",
    "infonce",
    "optim",
    "optim_group",
    "conv2d",
    "conv2d_subgroup",
    "batchnorm",
    "pool",
    "pool_tokens",
    "concat",
    "layernorm",
    "attention",
    "attention_subgroup",
    "attention_short",
    "embedding",
    "softmax",
    "similarity",
];

/// WGSL files that are parts of other files' programs, not programs of their own: declarations
/// several programs share (a family's `Params` and bindings, helpers).
const PART_FILES: &[(&str, &str)] = wgsl_files![
    "row_reduce",
    "elementwise_ops",
    "matmul_params",
    "matmul_vec4",
    "conv2d_params",
    "attention_params",
    "attention_rows",
    "output_moments"
];

/// The names of the shared parts.
pub const SHADER_PARTS: &[&str] = &part_names::<{ PART_FILES.len() }>();

const fn part_names<const N: usize>() -> [&'static str; N] {
    let mut out = [""; N];
    let mut i = 0;
    while i < N {
        out[i] = PART_FILES[i].0;
        i += 1;
    }
    out
}

/// The program of shader file `name` as it stands (its parts spliced in): the default variant,
/// and the base every generated variant starts from.
pub fn shader(name: &'static str) -> &'static ShaderSource {
    use std::sync::OnceLock;
    static SOURCES: OnceLock<Vec<ShaderSource>> = OnceLock::new();
    let all = SOURCES.get_or_init(|| {
        SHADER_FILES
            .iter()
            .map(|(n, code)| ShaderSource::new(*n, crate::gpu::template::splice_parts(code, PART_FILES)))
            .collect()
    });
    all.iter().find(|s| s.key == name).expect("shader name is one of SHADER_FILES")
}

/// Shader file `file` storing its tensors as f16 (`Template::storage`), cached as `FILE[f16]`:
/// the one variant of the files whose only variant is their storage dtype.
pub(crate) fn f16_program(file: &'static str) -> ShaderSource {
    crate::gpu::Template::new(shader(file), f16_key(file)).storage(crate::dtype::Dtype::F16).build()
}

fn f16_key(file: &str) -> String {
    format!("{file}[f16]")
}

/// Entry point `entry` of shader file `file` on `dtype` storage: the file as it stands for f32,
/// [`f16_program`] for f16, which needs SHADER_F16 (an error naming `op` where it is missing).
pub(crate) fn storage_kernel(
    gpu: &crate::gpu::Gpu,
    file: &'static str,
    entry: &str,
    dtype: crate::dtype::Dtype,
    op: &'static str,
) -> crate::error::Result<std::sync::Arc<crate::gpu::Kernel>> {
    match dtype {
        crate::dtype::Dtype::F32 => gpu.kernel(shader(file), entry),
        crate::dtype::Dtype::F16 => {
            gpu.require_f16(op)?;
            gpu.generated_kernel(&f16_key(file), entry, || f16_program(file))
        }
    }
}

/// Every shader program the engine can build, generated variants included (for validation).
pub fn all_shader_programs() -> Vec<ShaderSource> {
    let mut out: Vec<ShaderSource> = SHADER_FILES.iter().map(|(n, _)| shader(n).clone()).collect();
    out.extend(matmul::all_variants());
    out.extend(elementwise::all_variants());
    out.extend(infonce::all_variants());
    out.extend(conv2d::all_variants());
    out.extend(batchnorm::all_variants());
    out.extend(pool::all_variants());
    out.extend(layernorm::all_variants());
    out.extend(attention::all_variants());
    out.extend(softmax::all_variants());
    out.extend(concat::all_variants());
    out.extend(reduce::all_variants());
    out.extend(embedding::all_variants());
    out.extend(crate::train::optim_group::all_variants());
    out
}

// The families' name tables are tested here (see `variant_tests`).
#[cfg(test)]
use crate::gpu::family::{parse_variant, variant_name};

/// Whether environment variable `var` says `off`, `0` or `false` (any case): the switches that
/// run an older or unfused path instead, for comparison.
pub(crate) fn env_says_off(var: &str) -> bool {
    std::env::var(var).is_ok_and(|v| matches!(v.trim().to_ascii_lowercase().as_str(), "off" | "0" | "false"))
}

/// [`env_says_off`] of `var`, read once per process into `cell`.
pub(crate) fn switched_off(cell: &'static std::sync::OnceLock<bool>, var: &str) -> bool {
    *cell.get_or_init(|| env_says_off(var))
}

/// `N` positive integers from a comma-separated environment variable (kernel tuning overrides
/// such as `DECISIONNCE_SUBGROUP_BLOCK=4,1`); `None` when unset or malformed.
pub(crate) fn env_tuning<const N: usize>(var: &str) -> Option<[u32; N]> {
    let text = std::env::var(var).ok()?;
    let values: Vec<u32> = text.split(',').map(|x| x.trim().parse().ok()).collect::<Option<_>>()?;
    let values: [u32; N] = values.try_into().ok()?;
    values.iter().all(|&v| v > 0).then_some(values)
}

/// The default register block (RA row registers, NB column groups per lane) of the subgroup
/// GEMM kernels, matmul's and conv2d's, at `lanes` lanes: a workgroup tile of 32 rows and one
/// column group. Measured on lavapipe (AMD EPYC, 2 cores, RN50 shapes at 16 images): at 8 lanes
/// (256-bit vectors) (4, 1) is the fastest block; at 16 lanes (512-bit) (2, 1) beat (4, 1) by
/// 1.14-1.16x in matmul and 1.2-1.9x in conv2d's three passes, and (2, 2), (1, 2) and (4, 2) by
/// 1.1-1.5x.
pub(crate) fn subgroup_gemm_block(lanes: u32) -> (u32, u32) {
    ((32 / lanes.max(1)).clamp(1, 4), 1)
}

/// A kernel tuning override read once per process into `cell` ([`env_tuning`] of `var`), or
/// `None` when unset or malformed.
pub(crate) fn tuning_override<const N: usize>(
    cell: &'static std::sync::OnceLock<Option<[u32; N]>>,
    var: &str,
) -> Option<[u32; N]> {
    *cell.get_or_init(|| env_tuning(var))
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
