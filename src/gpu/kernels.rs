//! Compute pipelines, created once per (shader, entry point, variant) and cached.
//!
//! Bind-group layouts come from the pipeline itself (`layout: None`); which bindings an entry point
//! uses is read off the shader with naga, so forward and backward entry points can share one file's
//! declarations and each binds only what it touches.

use crate::error::{Error, Result};

/// A WGSL program: a cache key that names it and its text (generated variants have their own key).
#[derive(Clone, Debug)]
pub struct ShaderSource {
    pub key: String,
    pub code: String,
}

impl ShaderSource {
    pub fn new(key: impl Into<String>, code: impl Into<String>) -> Self {
        Self { key: key.into(), code: code.into() }
    }
}

/// One compiled entry point.
pub struct Kernel {
    pub(crate) name: String,
    pub(crate) pipeline: wgpu::ComputePipeline,
    pub(crate) layout: wgpu::BindGroupLayout,
    /// Binding numbers (group 0) the entry point reads or writes, ascending.
    pub(crate) bindings: Vec<u32>,
}

/// Parses and validates WGSL with naga; returns the module and its validation info.
pub fn parse_and_validate(key: &str, code: &str) -> Result<(naga::Module, naga::valid::ModuleInfo)> {
    let module = naga::front::wgsl::parse_str(code)
        .map_err(|e| Error::Gpu(format!("shader {key}: {}", e.emit_to_string(code))))?;
    let info =
        naga::valid::Validator::new(naga::valid::ValidationFlags::all(), naga::valid::Capabilities::all())
            .validate(&module)
            .map_err(|e| Error::Gpu(format!("shader {key}: {}", e.emit_to_string(code))))?;
    Ok((module, info))
}

/// Binding numbers in group 0 that `entry` uses.
fn used_bindings(key: &str, code: &str, entry: &str) -> Result<Vec<u32>> {
    let (module, info) = parse_and_validate(key, code)?;
    let index = module
        .entry_points
        .iter()
        .position(|e| e.name == entry)
        .ok_or_else(|| Error::Gpu(format!("shader {key} has no entry point '{entry}'")))?;
    let uses = info.get_entry_point(index);
    let mut bindings: Vec<u32> = module
        .global_variables
        .iter()
        .filter(|(handle, _)| !uses[*handle].is_empty())
        .filter_map(|(_, var)| var.binding.as_ref())
        .filter(|b| b.group == 0)
        .map(|b| b.binding)
        .collect();
    bindings.sort_unstable();
    bindings.dedup();
    Ok(bindings)
}

pub(crate) fn compile(device: &wgpu::Device, source: &ShaderSource, entry: &str) -> Result<Kernel> {
    let bindings = used_bindings(&source.key, &source.code, entry)?;
    let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: Some(&source.key),
        source: wgpu::ShaderSource::Wgsl(source.code.as_str().into()),
    });
    let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some(entry),
        layout: None,
        module: &module,
        entry_point: Some(entry),
        compilation_options: wgpu::PipelineCompilationOptions {
            constants: &[],
            // Kernels initialise their own workgroup memory.
            zero_initialize_workgroup_memory: false,
        },
        cache: None,
    });
    let layout = pipeline.get_bind_group_layout(0);
    Ok(Kernel { name: format!("{}::{entry}", source.key), pipeline, layout, bindings })
}
