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

    /// The pipeline of `entry`. Every entry of this kernel's shader has
    /// one; an entry of another shader is a bug of mlbvh's
    /// ([`Error::Internal`]): the handles cannot name a missing entry, only
    /// pair one with the wrong kernel.
    pub(crate) fn pipeline(&self, entry: Entry) -> Result<&wgpu::ComputePipeline> {
        self.pipelines.get(&entry).ok_or_else(|| Error::Internal {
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
    fn one_cached_kernel_per_shader_and_entries_of_another_shader_are_refused() {
        let ctx = match GpuContext::new(GpuOptions::default()) {
            Ok(ctx) => ctx,
            Err(e @ (Error::NoAdapter(_) | Error::Device(_))) if !crate::require_gpu() => {
                eprintln!("SKIPPED (no GPU adapter): {e}");
                return;
            }
            Err(e) => panic!("{e}"),
        };
        let k = ctx.kernel(SCAN).unwrap();
        assert!(std::sync::Arc::ptr_eq(&k, &ctx.kernel(SCAN).unwrap()), "one cached kernel");
        assert!(!std::sync::Arc::ptr_eq(&k, &ctx.kernel(SBVH).unwrap()));
        assert_eq!(k.pipelines.len(), SCAN.entries.len());
        let buf = ctx.buffer("test", 16).unwrap();
        let params = ctx.uniform("test", &[0u32; 4]).unwrap();
        let mut enc = ctx.encoder();
        for &e in SCAN.entries {
            ctx.dispatch(&mut enc, &k, e, &[&params, &buf, &buf], 0).unwrap();
        }
        assert!(k.pipeline(scan::SCAN_BLOCKS).is_ok());
        // Another shader's entry is a bug of ours, refused (not dispatched).
        let wrong = ctx.dispatch(&mut enc, &k, sbvh::DECIDE, &[&params, &buf, &buf], 1);
        assert!(matches!(wrong, Err(Error::Internal { stage: "scan", .. })), "{wrong:?}");
    }
}
