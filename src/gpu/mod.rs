//! The only place that talks to wgpu: device, pipelines, buffers, command recording.
//! Generic machinery only: the kernel families belong to their ops (`crate::ops`).
//! Dependencies run one way: `commands` → `context` → `kernels`, `pool`.
mod bind_groups;
pub(crate) mod commands;
pub(crate) mod context;
pub(crate) mod kernels;
pub(crate) mod pool;
#[cfg(not(target_arch = "wasm32"))]
mod shared;
pub(crate) mod wait;

pub(crate) use bind_groups::Binding;
pub use commands::{Commands, DispatchTime, ReadbackId, Submitted};
#[cfg(not(target_arch = "wasm32"))]
pub use context::{best_adapter_index, list_adapters, select_adapter};
pub use context::{
    best_adapter_index_async, finish_background_compiles, list_adapters_async,
    quiet_device_select_without_display, select_adapter_async, AdapterChoice, AdapterReport, Engine,
    EngineOptions, KernelOverrides, KernelTier, Kernels, LimitsRequest, LinearPath, PortableGemm,
    ENGINE_VARS, LAVAPIPE_HINT,
};
pub(crate) use kernels::ParamsLayout;
pub use pool::GpuBuffer;
#[cfg(not(target_arch = "wasm32"))]
pub use shared::{shared_engine, shared_engine_with};

/// Workgroups for a 1-D kernel of `len` invocations in groups of `wg`, folded into 2-D
/// when it exceeds the 65 535-per-dimension limit (kernels rebuild the flat index).
pub fn grid_1d(len: usize, wg: usize) -> [u32; 3] {
    let groups = len.div_ceil(wg).max(1);
    let x = groups.min(65_535);
    [x as u32, groups.div_ceil(x) as u32, 1]
}

/// Invocations a dispatch of `groups` workgroups of `wg` invocations each runs.
pub fn invocations(groups: [u32; 3], wg: u64) -> u64 {
    groups.iter().map(|&g| g as u64).product::<u64>() * wg
}
