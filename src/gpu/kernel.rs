//! A kernel: one WGSL file, its bindings declared once, one compute
//! pipeline per entry point, all sharing one layout.

use super::shaders::{Entry, Shader};
use crate::error::{Error, Result};
use std::collections::HashMap;

/// How a binding slot is used; slot numbers are the list positions.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Binding {
    Uniform,
    ReadOnly,
    ReadWrite,
}

/// Pipelines of one shader file.
#[derive(Debug)]
pub struct Kernel {
    pub(crate) shader: Shader,
    pub(crate) layout: wgpu::BindGroupLayout,
    pub(crate) pipelines: HashMap<Entry, wgpu::ComputePipeline>,
}

/// What `GpuContext::kernel` takes: a
/// [`Shader`] handle (`shaders::SBVH`), or, until every call site has moved
/// to the handles, the shader's name. A name that is no shader is an
/// [`Error::Gpu`], not a panic.
pub(crate) trait ShaderRef {
    fn shader(self) -> Result<Shader>;
}

impl ShaderRef for Shader {
    fn shader(self) -> Result<Shader> {
        Ok(self)
    }
}

impl ShaderRef for &str {
    /// Deprecated: name the [`Shader`] constant instead.
    fn shader(self) -> Result<Shader> {
        Shader::by_name(self)
            .ok_or_else(|| Error::Gpu { stage: "kernel", what: format!("no shader named {self:?}") })
    }
}

/// What `GpuContext::dispatch` takes: an
/// [`Entry`] handle (`shaders::sbvh::DECIDE_8`), or, until every call site
/// has moved to the handles, its name in the kernel's shader (`"decide@8"`).
pub(crate) trait EntryRef {
    fn entry(self, shader: &Shader) -> Result<Entry>;
}

impl EntryRef for Entry {
    fn entry(self, _: &Shader) -> Result<Entry> {
        Ok(self)
    }
}

impl EntryRef for &str {
    /// Deprecated: name the [`Entry`] constant instead.
    fn entry(self, shader: &Shader) -> Result<Entry> {
        shader.entry(self).ok_or_else(|| Error::Gpu {
            stage: shader.name,
            what: format!("{}.wgsl has no entry point {self:?}", shader.name),
        })
    }
}

impl Kernel {
    pub(crate) fn new(device: &wgpu::Device, shader: Shader) -> Kernel {
        let name = shader.name;
        let layout_entries: Vec<wgpu::BindGroupLayoutEntry> = shader
            .bindings
            .iter()
            .enumerate()
            .map(|(i, b)| wgpu::BindGroupLayoutEntry {
                binding: i as u32,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer {
                    ty: match b {
                        Binding::Uniform => wgpu::BufferBindingType::Uniform,
                        Binding::ReadOnly => wgpu::BufferBindingType::Storage { read_only: true },
                        Binding::ReadWrite => wgpu::BufferBindingType::Storage { read_only: false },
                    },
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            })
            .collect();
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some(name),
            entries: &layout_entries,
        });
        let pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some(name),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some(name),
            source: wgpu::ShaderSource::Wgsl(shader.source().into()),
        });
        // An entry with `wg` is compiled with the override constant WG = wg.
        let pipelines = shader
            .entries
            .iter()
            .map(|&e| {
                let constants: Vec<(&str, f64)> = e.wg.map(|w| ("WG", w as f64)).into_iter().collect();
                let label = e.to_string();
                let p = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                    label: Some(&label),
                    layout: Some(&pl),
                    module: &module,
                    entry_point: Some(e.name),
                    compilation_options: wgpu::PipelineCompilationOptions {
                        constants: &constants,
                        ..Default::default()
                    },
                    cache: None,
                });
                (e, p)
            })
            .collect();
        Kernel { shader, layout, pipelines }
    }

    /// The pipeline of `entry`; an entry of another shader is an error.
    pub(crate) fn pipeline(&self, entry: Entry) -> Result<&wgpu::ComputePipeline> {
        self.pipelines.get(&entry).ok_or_else(|| Error::Gpu {
            stage: self.shader.name,
            what: format!("entry {entry} dispatched on the {} kernel", self.shader.name),
        })
    }
}

#[cfg(test)]
mod tests {
    use crate::gpu::shaders::{SBVH, SCAN, sbvh, scan};
    use crate::{Error, GpuContext, GpuOptions};

    #[test]
    fn handles_and_names_reach_the_same_kernel_and_typos_are_errors() {
        let ctx = match GpuContext::new(GpuOptions::default()) {
            Ok(ctx) => ctx,
            Err(e @ (Error::NoAdapter(_) | Error::Device(_))) if !crate::require_gpu() => {
                eprintln!("SKIPPED (no GPU adapter): {e}");
                return;
            }
            Err(e) => panic!("{e}"),
        };
        let k = ctx.kernel(SCAN).unwrap();
        assert!(std::sync::Arc::ptr_eq(&k, &ctx.kernel("scan").unwrap()), "one cached kernel");
        assert!(matches!(ctx.kernel("scna"), Err(Error::Gpu { .. })));
        assert_eq!(k.pipelines.len(), SCAN.entries.len());
        let buf = ctx.buffer("test", 16).unwrap();
        let params = ctx.uniform("test", &[0u32; 4]).unwrap();
        let mut enc = ctx.encoder();
        ctx.dispatch(&mut enc, &k, scan::REDUCE, &[&params, &buf, &buf], 0).unwrap();
        ctx.dispatch(&mut enc, &k, "scan_blocks", &[&params, &buf, &buf], 0).unwrap();
        // Another shader's entry, or a name the shader lacks, is refused.
        assert!(ctx.dispatch(&mut enc, &k, sbvh::DECIDE, &[&params, &buf, &buf], 1).is_err());
        assert!(ctx.dispatch(&mut enc, &k, "scan_block", &[&params, &buf, &buf], 1).is_err());
        assert_eq!(SBVH.entry("decide@8"), Some(sbvh::DECIDE_8));
    }
}
