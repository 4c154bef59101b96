//! The WGSL sources (one file per kernel family in `shaders/`) and a cache of compiled
//! pipelines: each entry point is compiled the first time it is dispatched, then reused.
use crate::error::Result;
use crate::gpu::context::Engine;
use std::collections::HashMap;
use std::sync::{Arc, Mutex};

/// How a family's binding is declared: binding 0 is always the uniform parameter block.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Bind {
    Uniform,
    Read,
    ReadWrite,
}

use Bind::{Read as R, ReadWrite as W, Uniform as U};

/// A kernel family: one WGSL file whose entry points all share one binding layout, so a
/// dispatch binds the same slots whichever entry point it runs.
pub struct Family {
    pub name: &'static str,
    pub source: &'static str,
    pub layout: &'static [Bind],
}

/// Every kernel family, by file name.
pub const SHADERS: &[Family] = &[
    Family { name: "linear", source: include_str!("../../shaders/linear.wgsl"), layout: &[U, R, R, R, W] },
    Family {
        name: "activation",
        source: include_str!("../../shaders/activation.wgsl"),
        layout: &[U, R, R, W],
    },
    Family {
        name: "pair_gather",
        source: include_str!("../../shaders/pair_gather.wgsl"),
        layout: &[U, R, R, R, W],
    },
    Family {
        name: "l1_loss",
        source: include_str!("../../shaders/l1_loss.wgsl"),
        layout: &[U, R, R, R, R, R, W, W],
    },
    Family {
        name: "adamw",
        source: include_str!("../../shaders/adamw.wgsl"),
        layout: &[U, W, R, W, W, W, R],
    },
    Family { name: "peak", source: include_str!("../../shaders/peak.wgsl"), layout: &[U, R, W] },
];

/// One entry point of one shader family.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Kernel {
    pub family: &'static str,
    pub entry: &'static str,
}

impl Kernel {
    pub const fn new(family: &'static str, entry: &'static str) -> Self {
        Kernel { family, entry }
    }
}

#[derive(Default)]
pub(crate) struct KernelCache {
    modules: Mutex<HashMap<&'static str, (wgpu::ShaderModule, wgpu::PipelineLayout)>>,
    pipelines: Mutex<HashMap<Kernel, Arc<wgpu::ComputePipeline>>>,
}

pub fn family(name: &str) -> Option<&'static Family> {
    SHADERS.iter().find(|f| f.name == name)
}

fn layout_entries(layout: &[Bind]) -> Vec<wgpu::BindGroupLayoutEntry> {
    layout
        .iter()
        .enumerate()
        .map(|(k, b)| wgpu::BindGroupLayoutEntry {
            binding: k as u32,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: match b {
                    Bind::Uniform => wgpu::BufferBindingType::Uniform,
                    Bind::Read => wgpu::BufferBindingType::Storage { read_only: true },
                    Bind::ReadWrite => wgpu::BufferBindingType::Storage { read_only: false },
                },
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        })
        .collect()
}

impl Engine {
    /// Compiles `k` now (normally done on first dispatch).
    pub fn compile(&self, k: Kernel) -> Result<()> {
        self.pipeline(k).map(|_| ())
    }

    /// The compiled pipeline of `k`, compiling (and caching) it on first use.
    pub(crate) fn pipeline(&self, k: Kernel) -> Result<Arc<wgpu::ComputePipeline>> {
        let cache = &self.inner.kernels;
        if let Some(p) = cache.pipelines.lock().ok().and_then(|m| m.get(&k).cloned()) {
            return Ok(p);
        }
        let label = format!("{}::{}", k.family, k.entry);
        let fam = family(k.family).ok_or_else(|| crate::Error::Validation {
            op: label.clone(),
            msg: "no such shader family".into(),
        })?;
        let device = self.device();
        let (module, layout) = {
            let mut modules = cache
                .modules
                .lock()
                .map_err(|_| crate::Error::Validation { op: label.clone(), msg: "poisoned".into() })?;
            match modules.get(k.family) {
                Some(m) => m.clone(),
                None => {
                    let m = self.scoped(&label, || {
                        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
                            label: Some(k.family),
                            source: wgpu::ShaderSource::Wgsl(fam.source.into()),
                        });
                        let bgl = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                            label: Some(k.family),
                            entries: &layout_entries(fam.layout),
                        });
                        let layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                            label: Some(k.family),
                            bind_group_layouts: &[Some(&bgl)],
                            immediate_size: 0,
                        });
                        (module, layout)
                    })?;
                    modules.insert(k.family, m.clone());
                    m
                }
            }
        };
        let pipeline = self.scoped(&label, || {
            device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(&label),
                layout: Some(&layout),
                module: &module,
                entry_point: Some(k.entry),
                compilation_options: Default::default(),
                cache: None,
            })
        })?;
        let pipeline = Arc::new(pipeline);
        if let Ok(mut m) = cache.pipelines.lock() {
            m.insert(k, pipeline.clone());
        }
        Ok(pipeline)
    }
}
