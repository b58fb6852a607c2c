//! Compute pipelines, created once per (shader, entry point, variant) and cached.
//!
//! Bind-group layouts come from the pipeline itself (`layout: None`); which bindings an entry point
//! uses is read off the shader with naga, so forward and backward entry points can share one file's
//! declarations and each binds only what it touches. The same reflection gives the byte size of
//! the uniform struct an entry point reads, which every dispatch's params must match: the
//! `Params` structs are mirrored by hand between Rust and WGSL, and this is what keeps a field
//! added on one side only from going unnoticed.

use super::Binding;
use crate::dtype::Dtype;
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
    /// Byte size of the uniform struct at binding 0, where the entry point reads it.
    pub(crate) uniform_size: Option<u64>,
    /// The storage bindings among `bindings` declared `read_write` (for profiles' bytes written).
    pub(crate) writable: Vec<u32>,
    /// Index of the kernel's family in [`super::profile::FAMILIES`].
    pub(crate) family: u8,
    /// The float type of each storage binding's elements, where it is one (f32 or f16, scalar or
    /// vector); bindings of integers are not listed. Dispatches check tensors' dtypes with it.
    pub(crate) floats: Vec<(u32, Dtype)>,
}

impl Kernel {
    /// An error naming the kernel when a tensor's dtype is not the float type the kernel
    /// declares at its binding: how every op without a variant for a dtype refuses it.
    pub fn check_dtypes(&self, storage: &[Binding<'_>]) -> Result<()> {
        for b in storage {
            let (Some(got), Some(&(_, want))) = (b.dtype, self.floats.iter().find(|(s, _)| *s == b.slot))
            else {
                continue;
            };
            if got != want {
                let op = self.name.split(['[', ':']).next().unwrap_or(&self.name);
                return Err(Error::invalid(
                    "dtype",
                    format!(
                        "kernel {} reads {want} at binding {}, but was given an {got} tensor: {op} does not take {got} input here (convert with to_dtype)",
                        self.name, b.slot
                    ),
                ));
            }
        }
        Ok(())
    }

    /// `params` as the uniform of a dispatch: an error naming the kernel unless its size is the
    /// size of the uniform struct the entry point reads.
    pub fn check_params(&self, params: &[u8]) -> Result<()> {
        match self.uniform_size {
            Some(size) if params.len() as u64 != size => Err(Error::Gpu(format!(
                "kernel {}: params are {} bytes, but its uniform struct is {size} bytes",
                self.name,
                params.len()
            ))),
            _ => Ok(()),
        }
    }
}

/// What an entry point binds: group-0 binding numbers (ascending) and the size of its uniform.
struct Reflection {
    bindings: Vec<u32>,
    uniform_size: Option<u64>,
    writable: Vec<u32>,
    floats: Vec<(u32, Dtype)>,
}

/// The float type of the elements of a storage variable of type `ty` (an array or a scalar/vector).
fn float_elements(module: &naga::Module, ty: naga::Handle<naga::Type>) -> Option<Dtype> {
    use naga::{Scalar, ScalarKind, TypeInner};
    let scalar = |s: Scalar| match (s.kind, s.width) {
        (ScalarKind::Float, 4) => Some(Dtype::F32),
        (ScalarKind::Float, 2) => Some(Dtype::F16),
        _ => None,
    };
    match &module.types[ty].inner {
        TypeInner::Array { base, .. } => float_elements(module, *base),
        TypeInner::Scalar(s) | TypeInner::Vector { scalar: s, .. } => scalar(*s),
        _ => None,
    }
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

/// The group-0 bindings `entry` uses, and the size of the uniform at binding 0 if it uses one.
fn reflect(key: &str, code: &str, entry: &str) -> Result<Reflection> {
    let (module, info) = parse_and_validate(key, code)?;
    let index = module
        .entry_points
        .iter()
        .position(|e| e.name == entry)
        .ok_or_else(|| Error::Gpu(format!("shader {key} has no entry point '{entry}'")))?;
    let uses = info.get_entry_point(index);
    let used: Vec<&naga::GlobalVariable> = module
        .global_variables
        .iter()
        .filter(|(handle, _)| !uses[*handle].is_empty())
        .map(|(_, var)| var)
        .filter(|var| var.binding.as_ref().is_some_and(|b| b.group == 0))
        .collect();
    let mut bindings: Vec<u32> =
        used.iter().filter_map(|var| var.binding.as_ref()).map(|b| b.binding).collect();
    bindings.sort_unstable();
    bindings.dedup();
    let uniform_size = used
        .iter()
        .find(|var| {
            var.space == naga::AddressSpace::Uniform && var.binding.as_ref().is_some_and(|b| b.binding == 0)
        })
        .map(|var| module.types[var.ty].inner.size(module.to_ctx()) as u64);
    let mut writable: Vec<u32> = used
        .iter()
        .filter(|var| {
            matches!(var.space, naga::AddressSpace::Storage { access } if access.contains(naga::StorageAccess::STORE))
        })
        .filter_map(|var| var.binding.as_ref().map(|b| b.binding))
        .collect();
    writable.sort_unstable();
    writable.dedup();
    let floats = used
        .iter()
        .filter(|var| matches!(var.space, naga::AddressSpace::Storage { .. }))
        .filter_map(|var| Some((var.binding.as_ref()?.binding, float_elements(&module, var.ty)?)))
        .collect();
    Ok(Reflection { bindings, uniform_size, writable, floats })
}

pub(crate) fn compile(device: &wgpu::Device, source: &ShaderSource, entry: &str) -> Result<Kernel> {
    let Reflection { bindings, uniform_size, writable, floats } = reflect(&source.key, &source.code, entry)?;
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
    Ok(Kernel {
        name: format!("{}::{entry}", source.key),
        pipeline,
        layout,
        bindings,
        uniform_size,
        writable,
        family: super::profile::family_of(&source.key, entry),
        floats,
    })
}

#[cfg(test)]
mod tests {
    use super::reflect;

    #[test]
    fn reflection_reads_the_uniform_size_an_entry_point_uses() {
        let code = "struct P { a: u32, b: f32, c: vec2<u32> }\n\
                    @group(0) @binding(0) var<uniform> p: P;\n\
                    @group(0) @binding(2) var<storage, read_write> x: array<f32>;\n\
                    @compute @workgroup_size(1) fn with_p() { x[0] = p.b; }\n\
                    @compute @workgroup_size(1) fn without_p() { x[0] = 1.0; }\n";
        let r = reflect("t", code, "with_p").unwrap();
        assert_eq!((r.bindings, r.uniform_size, r.writable), (vec![0, 2], Some(16), vec![2]));
        let r = reflect("t", code, "without_p").unwrap();
        assert_eq!((r.bindings, r.uniform_size), (vec![2], None));
        assert_eq!(r.floats, vec![(2, super::Dtype::F32)]);
    }

    #[test]
    fn reflection_reads_the_float_type_of_each_storage_binding() {
        let code = "enable f16;\n\
                    @group(0) @binding(1) var<storage, read> h: array<vec4<f16>>;\n\
                    @group(0) @binding(2) var<storage, read> ids: array<u32>;\n\
                    @group(0) @binding(3) var<storage, read_write> y: array<f32>;\n\
                    @compute @workgroup_size(1) fn main() { y[ids[0]] = f32(h[0].x); }\n";
        let mut r = reflect("t", code, "main").unwrap();
        r.floats.sort_unstable_by_key(|f| f.0);
        assert_eq!(r.floats, vec![(1, super::Dtype::F16), (3, super::Dtype::F32)]);
    }
}
