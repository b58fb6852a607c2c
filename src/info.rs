//! What the engine sees and what it chose: every adapter wgpu finds, the one a [`Gpu`] runs on,
//! the features the engine uses, the precisions its kernels run in there, the adapter's matrix
//! units (cooperative matrices), the key limits and the matmul kernel family. `decisionnce info`
//! prints it; the Python package's `adapter_info()` returns it as a dict.

use crate::dtype::Dtype;
use crate::gpu::{ENGINE_FEATURES, Gpu, adapter};
use crate::ops::MatmulKernel;
use std::fmt;

/// One device feature the engine uses where present.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Feature {
    pub name: &'static str,
    /// The adapter offers it.
    pub supported: bool,
    /// The device was opened with it.
    pub enabled: bool,
}

impl Feature {
    /// `yes (enabled)`, `yes` or `no`.
    pub fn state(&self) -> &'static str {
        match (self.enabled, self.supported) {
            (true, _) => "yes (enabled)",
            (false, true) => "yes",
            (false, false) => "no",
        }
    }
}

/// One cooperative-matrix configuration the adapter offers: C (m x n, `cr`) += A (m x k, `ab`)
/// B (k x n, `ab`) per subgroup.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct MatrixShape {
    pub m: u32,
    pub n: u32,
    pub k: u32,
    pub ab: &'static str,
    pub cr: &'static str,
    pub saturating: bool,
}

impl MatrixShape {
    fn of(p: &wgpu::CooperativeMatrixProperties) -> Self {
        let name = |t: wgpu::CooperativeScalarType| match t {
            wgpu::CooperativeScalarType::F32 => "f32",
            wgpu::CooperativeScalarType::F16 => "f16",
            wgpu::CooperativeScalarType::I32 => "i32",
            wgpu::CooperativeScalarType::U32 => "u32",
        };
        Self {
            m: p.m_size,
            n: p.n_size,
            k: p.k_size,
            ab: name(p.ab_type),
            cr: name(p.cr_type),
            saturating: p.saturating_accumulation,
        }
    }
}

impl fmt::Display for MatrixShape {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}x{}x{} {} -> {}", self.m, self.n, self.k, self.ab, self.cr)?;
        if self.saturating {
            f.write_str(" (saturating)")?;
        }
        Ok(())
    }
}

/// A limit's value, with the unit it is shown in.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LimitValue {
    /// Bytes, shown in MiB.
    Mebibytes(u64),
    /// Bytes, shown in KiB.
    Kibibytes(u64),
    Count(u64),
    /// Three sizes (x, y, z).
    Size3([u32; 3]),
    /// The smallest and largest.
    Range(u32, u32),
}

impl fmt::Display for LimitValue {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            Self::Mebibytes(b) => write!(f, "{} MiB", b >> 20),
            Self::Kibibytes(b) => write!(f, "{} KiB", b >> 10),
            Self::Count(n) => write!(f, "{n}"),
            Self::Size3([x, y, z]) => write!(f, "{x} x {y} x {z}"),
            Self::Range(lo, hi) => write!(f, "{lo}..{hi}"),
        }
    }
}

/// Everything `decisionnce info` says.
#[derive(Clone, Debug)]
pub struct AdapterReport {
    /// Every adapter found, one description each ([`adapter::describe`]).
    pub adapters: Vec<String>,
    /// The chosen adapter's description, and its parts.
    pub chosen: String,
    pub name: String,
    pub backend: String,
    pub device_type: String,
    pub driver: String,
    pub software: bool,
    /// Set when `auto` fell back to the software adapter.
    pub fallback_note: Option<String>,
    /// Set for the software adapter reached through GL: what that costs and what to install.
    pub gl_hint: Option<String>,
    pub features: Vec<Feature>,
    /// The storage precisions the engine's kernels run in on this device: f32 always, f16 where
    /// the device has SHADER_F16.
    pub precisions: Vec<Dtype>,
    /// Whether the adapter offers EXPERIMENTAL_COOPERATIVE_MATRIX (the engine has no kernels on
    /// matrix units yet: this says what a port to them could use).
    pub cooperative_matrix: bool,
    /// Its configurations, when it does.
    pub matrix_shapes: Vec<MatrixShape>,
    /// The key limits, by wgpu's names.
    pub limits: Vec<(&'static str, LimitValue)>,
    /// The matmul kernel family this adapter runs.
    pub matmul_kernel: &'static str,
    /// On a software adapter: `LP_NATIVE_VECTOR_WIDTH` as the process has it and whether the
    /// engine set it ([`crate::gpu::software`]).
    pub software_vector_width: Option<(String, bool)>,
}

/// A description of every adapter a fresh wgpu instance finds ([`adapter::describe`]).
pub fn adapters_found() -> Vec<String> {
    let instance = crate::gpu::new_instance();
    adapter::enumerate(&instance).iter().map(|a| adapter::describe(&a.get_info())).collect()
}

impl AdapterReport {
    /// The report for `gpu`, with `adapters` (from [`adapters_found`]) as the adapters found.
    pub fn gather(gpu: &Gpu, adapters: Vec<String>) -> Self {
        let info = gpu.adapter_info();
        let (supported, enabled) = (gpu.adapter_features(), gpu.features());
        let features = ENGINE_FEATURES
            .iter()
            .map(|&(flag, name)| Feature {
                name,
                supported: supported.contains(flag),
                enabled: enabled.contains(flag),
            })
            .collect();
        let l = gpu.limits();
        let limits = vec![
            ("max_storage_buffer_binding_size", LimitValue::Mebibytes(l.max_storage_buffer_binding_size)),
            ("max_buffer_size", LimitValue::Mebibytes(l.max_buffer_size)),
            (
                "max_compute_workgroup_storage",
                LimitValue::Kibibytes(l.max_compute_workgroup_storage_size.into()),
            ),
            (
                "max_compute_invocations_per_wg",
                LimitValue::Count(l.max_compute_invocations_per_workgroup.into()),
            ),
            (
                "max_compute_workgroup_size",
                LimitValue::Size3([
                    l.max_compute_workgroup_size_x,
                    l.max_compute_workgroup_size_y,
                    l.max_compute_workgroup_size_z,
                ]),
            ),
            (
                "max_compute_workgroups_per_dim",
                LimitValue::Count(l.max_compute_workgroups_per_dimension.into()),
            ),
            (
                "max_storage_buffers_per_stage",
                LimitValue::Count(l.max_storage_buffers_per_shader_stage.into()),
            ),
            ("min_subgroup_size..max", LimitValue::Range(info.subgroup_min_size, info.subgroup_max_size)),
        ];
        Self {
            adapters,
            chosen: gpu.adapter_description(),
            name: info.name.clone(),
            backend: format!("{:?}", info.backend),
            device_type: format!("{:?}", info.device_type),
            driver: info.driver.clone(),
            software: gpu.is_software(),
            fallback_note: gpu.fallback_note().map(str::to_owned),
            gl_hint: adapter::gl_software_hint(info),
            features,
            precisions: Dtype::NAMES
                .iter()
                .map(|&(_, d)| d)
                .filter(|&d| d != Dtype::F16 || gpu.supports_f16())
                .collect(),
            cooperative_matrix: supported.contains(wgpu::Features::EXPERIMENTAL_COOPERATIVE_MATRIX),
            matrix_shapes: gpu.cooperative_matrix_properties().iter().map(MatrixShape::of).collect(),
            limits,
            matmul_kernel: MatmulKernel::for_gpu(gpu).name(),
            software_vector_width: gpu
                .is_software()
                .then(crate::gpu::software::vector_width_setting)
                .flatten(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::MatrixShape;

    #[test]
    fn matrix_shapes_read_as_m_n_k_and_types() {
        let p = wgpu::CooperativeMatrixProperties {
            m_size: 16,
            n_size: 8,
            k_size: 16,
            ab_type: wgpu::CooperativeScalarType::F16,
            cr_type: wgpu::CooperativeScalarType::F32,
            saturating_accumulation: false,
        };
        assert_eq!(MatrixShape::of(&p).to_string(), "16x8x16 f16 -> f32");
        let sat = wgpu::CooperativeMatrixProperties { saturating_accumulation: true, ..p };
        assert_eq!(MatrixShape::of(&sat).to_string(), "16x8x16 f16 -> f32 (saturating)");
    }
}
