//! What a kernel family is — one WGSL module whose entry points share one binding layout and
//! one uniform parameter struct — and the cache of compiled pipelines. The families
//! themselves live with their ops (`ops::FAMILIES` lists them); this module knows none.
use std::collections::{HashMap, HashSet};
use std::sync::{Arc, Mutex};

/// How a family's binding is declared: binding 0 is always the uniform parameter block.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Bind {
    Uniform,
    Read,
    ReadWrite,
}

/// The Rust side of a family's uniform parameter struct: its size and each field's name and
/// byte offset, in declaration order (checked against the WGSL struct by the tests).
#[derive(Clone, Copy, Debug)]
pub struct ParamsLayout {
    pub rust_type: &'static str,
    pub size: usize,
    pub fields: &'static [(&'static str, usize)],
}

/// The [`ParamsLayout`] of a `#[repr(C)]` struct, naming its fields in order:
/// `params_layout!(EltParams { len, flags, slope, _p0 })`.
macro_rules! params_layout {
    ($t:ident { $($f:ident),* $(,)? }) => {
        $crate::gpu::kernels::ParamsLayout {
            rust_type: stringify!($t),
            size: ::core::mem::size_of::<$t>(),
            fields: &[$((stringify!($f), ::core::mem::offset_of!($t, $f))),*],
        }
    };
}
pub(crate) use params_layout;

/// A kernel family: one WGSL module whose entry points all share one binding layout and one
/// parameter struct, so a dispatch binds the same slots whichever entry point it runs.
#[derive(Debug)]
pub struct Family {
    pub name: &'static str,
    pub source: &'static str,
    pub layout: &'static [Bind],
    pub params: ParamsLayout,
    /// Device features its entry points need.
    pub requires: wgpu::Features,
}

/// One entry point of one family.
#[derive(Clone, Copy)]
pub struct Kernel {
    pub family: &'static Family,
    pub entry: &'static str,
}

impl Kernel {
    pub const fn new(family: &'static Family, entry: &'static str) -> Self {
        Kernel { family, entry }
    }
    /// `family::entry`, as in error messages and profiles.
    pub fn label(&self) -> String {
        format!("{}::{}", self.family.name, self.entry)
    }
    /// The pipeline-overridable constants (WGSL `override`s) the engine builds this kernel
    /// with: the pipeline cache passes them to wgpu, and tests/backends.rs translates every
    /// entry point of every family with them. None so far (every `override` would take its
    /// WGSL initializer); a kernel specialised by constants returns them here.
    pub fn constants(&self) -> &'static [(&'static str, f64)] {
        &[]
    }
}

// Family names are unique (the tests check it), so a kernel is its two names.
impl PartialEq for Kernel {
    fn eq(&self, o: &Self) -> bool {
        self.family.name == o.family.name && self.entry == o.entry
    }
}
impl Eq for Kernel {}
impl std::hash::Hash for Kernel {
    fn hash<H: std::hash::Hasher>(&self, h: &mut H) {
        self.family.name.hash(h);
        self.entry.hash(h);
    }
}
impl std::fmt::Debug for Kernel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.label())
    }
}

/// Compiled modules (one per family) and pipelines (one per entry point), filled on first use.
#[derive(Default)]
pub(crate) struct KernelCache {
    pub modules: Mutex<HashMap<&'static str, (wgpu::ShaderModule, wgpu::PipelineLayout)>>,
    pub pipelines: Mutex<HashMap<Kernel, Arc<wgpu::ComputePipeline>>>,
    /// Kernels whose background compilation has started, and the threads doing it.
    pub background: Mutex<HashSet<Kernel>>,
    pub compilers: Mutex<Vec<std::thread::JoinHandle<()>>>,
}

/// The bind-group layout entries of a family's bindings.
pub fn layout_entries(layout: &[Bind]) -> Vec<wgpu::BindGroupLayoutEntry> {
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
