//! The only place that talks to wgpu: device, pipelines, buffers, command recording.
pub mod commands;
pub mod context;
pub mod kernels;
pub mod pool;

pub use commands::{Binding, Commands, DispatchTime, ReadbackId, Submitted};
pub use context::{
    list_adapters, AdapterChoice, AdapterReport, Engine, EngineOptions, KernelTier, LinearPath, LAVAPIPE_HINT,
};

/// Workgroups for a 1-D kernel of `len` invocations in groups of `wg`, folded into 2-D
/// when it exceeds the 65 535-per-dimension limit (kernels rebuild the flat index).
pub fn grid_1d(len: usize, wg: usize) -> [u32; 3] {
    let groups = len.div_ceil(wg).max(1);
    let x = groups.min(65_535);
    [x as u32, groups.div_ceil(x) as u32, 1]
}
