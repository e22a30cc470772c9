//! A kernel: one WGSL file, its bindings declared once, one compute
//! pipeline per entry point, all sharing one layout.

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
    pub(crate) name: &'static str,
    pub(crate) layout: wgpu::BindGroupLayout,
    pub(crate) bindings: &'static [Binding],
    pub(crate) pipelines: HashMap<&'static str, wgpu::ComputePipeline>,
}

impl Kernel {
    pub(crate) fn new(
        device: &wgpu::Device,
        name: &'static str,
        source: &str,
        bindings: &'static [Binding],
        entries: &[&'static str],
    ) -> Kernel {
        let layout_entries: Vec<wgpu::BindGroupLayoutEntry> = bindings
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
            source: wgpu::ShaderSource::Wgsl(source.into()),
        });
        // "name@N" is entry `name` with the override constant WG = N.
        let pipelines = entries
            .iter()
            .map(|&e| {
                let (entry, wg) = match e.split_once('@') {
                    Some((n, w)) => (n, w.parse::<f64>().ok()),
                    None => (e, None),
                };
                let constants: Vec<(&str, f64)> = wg.map(|w| ("WG", w)).into_iter().collect();
                let p = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                    label: Some(e),
                    layout: Some(&pl),
                    module: &module,
                    entry_point: Some(entry),
                    compilation_options: wgpu::PipelineCompilationOptions {
                        constants: &constants,
                        ..Default::default()
                    },
                    cache: None,
                });
                (e, p)
            })
            .collect();
        Kernel { name, layout, bindings, pipelines }
    }
}
