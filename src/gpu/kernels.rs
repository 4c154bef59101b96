//! What a kernel family is — one WGSL module whose entry points share one binding layout and
//! one uniform parameter struct — and the cache of compiled pipelines. The families
//! themselves live with their ops (`ops::FAMILIES` lists them); this module knows none.
use std::collections::{HashMap, HashSet};
use std::sync::{Arc, Mutex};

/// How a family's binding is declared: binding 0 is always the uniform parameter block.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Bind {
    /// A uniform buffer (the params struct, binding 0).
    Uniform,
    /// A read-only storage buffer.
    Read,
    /// A read-write storage buffer.
    ReadWrite,
}

/// The Rust side of a family's uniform parameter struct: its size and each field's name and
/// byte offset, in declaration order (checked against the WGSL struct by the tests).
#[derive(Clone, Copy, Debug)]
pub struct ParamsLayout {
    /// The Rust struct's name.
    pub rust_type: &'static str,
    /// Its size in bytes.
    pub size: usize,
    /// Its fields and their byte offsets, in order.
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
    /// The family's name (its WGSL file's).
    pub name: &'static str,
    /// The WGSL source.
    pub source: &'static str,
    /// The bindings, in order.
    pub layout: &'static [Bind],
    /// The params struct's layout.
    pub params: ParamsLayout,
    /// Device features its entry points need.
    pub requires: wgpu::Features,
}

/// One entry point of one family.
#[derive(Clone, Copy)]
pub struct Kernel {
    /// The family.
    pub family: &'static Family,
    /// The entry point.
    pub entry: &'static str,
}

/// What one entry point asks of the device's limits: the storage buffers its family's layout
/// binds (per shader stage), its workgroup size, and the bytes of the `var<workgroup>`
/// arrays it uses. Read from the WGSL by naga, so it cannot drift from the kernel.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct KernelNeeds {
    /// Storage buffers it binds.
    pub storage_buffers: u32,
    /// Its workgroup size.
    pub workgroup_size: [u32; 3],
    /// Workgroup memory it declares, in bytes.
    pub workgroup_bytes: u64,
}

impl KernelNeeds {
    /// Invocations per workgroup.
    pub fn invocations(&self) -> u64 {
        self.workgroup_size.iter().map(|&d| d as u64).product()
    }

    /// Every limit of `limits` this does not fit: (the `wgpu::Limits` field, needed, allowed).
    pub fn misfits(&self, limits: &wgpu::Limits) -> Vec<(&'static str, u64, u64)> {
        let [x, y, z] = self.workgroup_size.map(|d| d as u64);
        [
            (
                "max_storage_buffers_per_shader_stage",
                self.storage_buffers as u64,
                limits.max_storage_buffers_per_shader_stage as u64,
            ),
            (
                "max_compute_invocations_per_workgroup",
                self.invocations(),
                limits.max_compute_invocations_per_workgroup as u64,
            ),
            ("max_compute_workgroup_size_x", x, limits.max_compute_workgroup_size_x as u64),
            ("max_compute_workgroup_size_y", y, limits.max_compute_workgroup_size_y as u64),
            ("max_compute_workgroup_size_z", z, limits.max_compute_workgroup_size_z as u64),
            (
                "max_compute_workgroup_storage_size",
                self.workgroup_bytes,
                limits.max_compute_workgroup_storage_size as u64,
            ),
        ]
        .into_iter()
        .filter(|&(_, need, allowed)| need > allowed)
        .collect()
    }
}

/// The device features whose WGSL needs an `enable` directive, and the extension each enables
/// (the WGSL specification's enable-extensions; the render-only ones are here for
/// completeness).
const ENABLE_EXTENSIONS: &[(wgpu::Features, &str)] = &[
    (wgpu::Features::SHADER_F16, "f16"),
    (wgpu::Features::SUBGROUP, "subgroups"),
    (wgpu::Features::CLIP_DISTANCES, "clip_distances"),
    (wgpu::Features::DUAL_SOURCE_BLENDING, "dual_source_blending"),
    (wgpu::Features::PRIMITIVE_INDEX, "primitive_index"),
];

/// Whether `source` already declares `enable NAME;` (possibly among other extensions).
fn enables(source: &str, name: &str) -> bool {
    source.lines().map(str::trim_start).filter_map(|l| l.strip_prefix("enable ")).any(|rest| {
        let list = rest.split(';').next().unwrap_or("");
        list.split(',').any(|e| e.trim() == name)
    })
}

impl Family {
    /// The WGSL to hand to a WebGPU implementation (Dawn, a browser): [`Family::source`] with
    /// the `enable` directive the WGSL specification asks for in front of it for each of
    /// [`Family::requires`]'s features that has one (`enable subgroups;` for
    /// `Features::SUBGROUP`, `enable f16;` for `Features::SHADER_F16`), unless the source
    /// declares it already. Each directive is one line, so a line `n` of the source is line
    /// `n + k` here for `k` directives.
    ///
    /// Two sources because the compilers disagree: naga 30, which wgpu's native backends feed
    /// [`Family::source`] to, rejects `enable subgroups;` (an enable extension it lists but
    /// does not implement, gfx-rs/wgpu#5555) and takes the subgroup builtins without it, while
    /// WebGPU implementations refuse those builtins without it (Tint: "cannot call built-in
    /// function 'subgroupBroadcast' without extension 'subgroups'"). A family without such a
    /// feature gets its source back unchanged (borrowed).
    pub fn webgpu_source(&self) -> std::borrow::Cow<'static, str> {
        let directives: String = ENABLE_EXTENSIONS
            .iter()
            .filter(|(feature, name)| self.requires.contains(*feature) && !enables(self.source, name))
            .map(|(_, name)| format!("enable {name};\n"))
            .collect();
        if directives.is_empty() {
            std::borrow::Cow::Borrowed(self.source)
        } else {
            std::borrow::Cow::Owned(directives + self.source)
        }
    }

    /// Storage buffers its layout binds (every binding but the uniform at 0).
    pub fn storage_buffers(&self) -> u32 {
        self.layout.iter().filter(|b| **b != Bind::Uniform).count() as u32
    }

    /// The [`KernelNeeds`] of every entry point, by name, from naga's reflection of the module.
    pub fn needs(&self) -> Result<Vec<(String, KernelNeeds)>, String> {
        let module = naga::front::wgsl::parse_str(self.source).map_err(|e| e.emit_to_string(self.source))?;
        let info = naga::valid::Validator::new(
            naga::valid::ValidationFlags::empty(),
            naga::valid::Capabilities::all(),
        )
        .validate(&module)
        .map_err(|e| e.emit_to_string(self.source))?;
        let ctx = module.to_ctx();
        Ok(module
            .entry_points
            .iter()
            .enumerate()
            .map(|(i, ep)| {
                let uses = info.get_entry_point(i);
                let workgroup_bytes = module
                    .global_variables
                    .iter()
                    .filter(|(h, g)| g.space == naga::AddressSpace::WorkGroup && !uses[*h].is_empty())
                    .map(|(_, g)| module.types[g.ty].inner.size(ctx) as u64)
                    .sum();
                let needs = KernelNeeds {
                    storage_buffers: self.storage_buffers(),
                    workgroup_size: ep.workgroup_size,
                    workgroup_bytes,
                };
                (ep.name.clone(), needs)
            })
            .collect())
    }
}

impl Kernel {
    /// The entry point `entry` of `family`.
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

/// Each entry point's name and needs, in the module's order.
pub(crate) type EntryNeeds = Vec<(String, KernelNeeds)>;

/// A family's compiled module and its layouts.
#[derive(Clone)]
pub(crate) struct CompiledModule {
    pub module: wgpu::ShaderModule,
    pub bind_group_layout: wgpu::BindGroupLayout,
    pub pipeline_layout: wgpu::PipelineLayout,
}

/// A compiled entry point with its family's bind-group layout (shared by the family's
/// entry points, so one bind group serves any of them).
pub(crate) struct Compiled {
    pub pipeline: wgpu::ComputePipeline,
    pub bind_group_layout: wgpu::BindGroupLayout,
}

/// Compiled modules (one per family) and pipelines (one per entry point), filled on first use.
#[derive(Default)]
pub(crate) struct KernelCache {
    pub modules: Mutex<HashMap<&'static str, CompiledModule>>,
    pub pipelines: Mutex<HashMap<Kernel, Arc<Compiled>>>,
    /// Each family's entry points' needs, reflected once.
    pub needs: Mutex<HashMap<&'static str, Arc<EntryNeeds>>>,
    /// Kernels whose background compilation has started (the threads doing it are in
    /// `context::COMPILERS`, for the whole process).
    pub background: Mutex<HashSet<Kernel>>,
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

#[cfg(test)]
mod tests {
    use super::*;

    fn family(source: &'static str, requires: wgpu::Features) -> Family {
        Family {
            name: "t",
            source,
            layout: &[Bind::Uniform],
            params: ParamsLayout { rust_type: "P", size: 16, fields: &[] },
            requires,
        }
    }

    #[test]
    fn webgpu_source_prepends_the_enable_directives_the_features_need() {
        let src = "// k\n@compute @workgroup_size(1) fn main() {}\n";
        let plain = family(src, wgpu::Features::empty()).webgpu_source();
        assert!(matches!(plain, std::borrow::Cow::Borrowed(s) if s == src));
        // A feature without a directive adds none.
        let ts = family(src, wgpu::Features::TIMESTAMP_QUERY).webgpu_source();
        assert_eq!(ts, src);
        let sg = family(src, wgpu::Features::SUBGROUP).webgpu_source();
        assert_eq!(sg, format!("enable subgroups;\n{src}"));
        let both = family(src, wgpu::Features::SUBGROUP | wgpu::Features::SHADER_F16).webgpu_source();
        assert_eq!(both, format!("enable f16;\nenable subgroups;\n{src}"));
        // A directive the source has already is not repeated.
        let has = "enable f16;\n@compute @workgroup_size(1) fn main() {}\n";
        let f16 = family(has, wgpu::Features::SHADER_F16 | wgpu::Features::SUBGROUP).webgpu_source();
        assert_eq!(f16, format!("enable subgroups;\n{has}"));
        assert!(enables("enable f16, subgroups;", "subgroups"));
        assert!(!enables("// enable subgroups;", "subgroups"));
    }
}
