//! What the engine sees and what it chose: every adapter wgpu finds, the one a [`Gpu`] runs on,
//! the features the engine uses, the key limits and the matmul kernel family. `decisionnce info`
//! prints it; the Python package's `adapter_info()` returns it as a dict.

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
    /// The key limits, by wgpu's names.
    pub limits: Vec<(&'static str, LimitValue)>,
    /// The matmul kernel family this adapter runs.
    pub matmul_kernel: &'static str,
}

/// A description of every adapter a fresh wgpu instance finds ([`adapter::describe`]).
pub fn adapters_found() -> Vec<String> {
    let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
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
            limits,
            matmul_kernel: MatmulKernel::for_gpu(gpu).name(),
        }
    }
}
