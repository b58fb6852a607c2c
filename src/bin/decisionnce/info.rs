//! `decisionnce info`: what the engine sees and what it chose.

use decisionnce::gpu::{ENGINE_FEATURES, adapter};
use decisionnce::ops::MatmulKernel;
use decisionnce::{AdapterChoice, Result};

pub fn run(choice: AdapterChoice) -> Result<()> {
    let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
    let adapters = adapter::enumerate(&instance);
    outln!("adapters found: {}", adapters.len())?;
    for a in &adapters {
        outln!("  - {}", adapter::describe(&a.get_info()))?;
    }
    let gpu = crate::open_gpu(choice)?;
    outln!("chosen ({choice}): {}", gpu.adapter_description())?;
    if let Some(hint) = adapter::gl_software_hint(gpu.adapter_info()) {
        outln!("  note: {hint}")?;
    }
    outln!("features the engine uses:")?;
    let supported = gpu.adapter_features();
    let enabled = gpu.features();
    for (flag, name) in ENGINE_FEATURES {
        let state = if enabled.contains(flag) {
            "yes (enabled)"
        } else if supported.contains(flag) {
            "yes"
        } else {
            "no"
        };
        outln!("  {name:<16} {state}")?;
    }
    let l = gpu.limits();
    outln!("key limits:")?;
    outln!("  max_storage_buffer_binding_size   {} MiB", l.max_storage_buffer_binding_size >> 20)?;
    outln!("  max_buffer_size                   {} MiB", l.max_buffer_size >> 20)?;
    outln!("  max_compute_workgroup_storage     {} KiB", l.max_compute_workgroup_storage_size >> 10)?;
    outln!("  max_compute_invocations_per_wg    {}", l.max_compute_invocations_per_workgroup)?;
    outln!(
        "  max_compute_workgroup_size        {} x {} x {}",
        l.max_compute_workgroup_size_x,
        l.max_compute_workgroup_size_y,
        l.max_compute_workgroup_size_z
    )?;
    outln!("  max_compute_workgroups_per_dim    {}", l.max_compute_workgroups_per_dimension)?;
    outln!("  max_storage_buffers_per_stage     {}", l.max_storage_buffers_per_shader_stage)?;
    outln!(
        "  min_subgroup_size..max            {}..{}",
        gpu.adapter_info().subgroup_min_size,
        gpu.adapter_info().subgroup_max_size
    )?;
    outln!("matmul kernel: {}", MatmulKernel::for_gpu(&gpu).name())?;
    Ok(())
}
