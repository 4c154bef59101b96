//! One file per op family, mirroring `shaders/`: each holds the GPU dispatch of the forward
//! and backward side by side, and an f64 CPU reference (`cpu`) the tests check them against.
pub mod activation;
pub mod adamw;
pub mod attention;
pub mod l1_loss;
pub mod layer_norm;
pub mod linear;
pub mod pair_gather;

use crate::gpu::pool::GpuBuffer;
use std::sync::Arc;

/// A strided matrix view into a buffer: element (i, j) lives at `off + i·rs + j·cs` (f32s).
#[derive(Clone, Debug)]
pub struct View {
    pub buf: Arc<GpuBuffer>,
    pub off: usize,
    pub rs: usize,
    pub cs: usize,
}

impl View {
    /// A dense row-major matrix with `cols` columns starting at element `off`.
    pub fn rows(buf: &Arc<GpuBuffer>, off: usize, cols: usize) -> View {
        View { buf: buf.clone(), off, rs: cols, cs: 1 }
    }
    /// The transpose of a dense row-major matrix with `cols` columns.
    pub fn cols(buf: &Arc<GpuBuffer>, off: usize, cols: usize) -> View {
        View { buf: buf.clone(), off, rs: 1, cs: cols }
    }
}

/// Converts a size to the u32 the kernels index with.
pub(crate) fn u32_of(what: &str, v: usize) -> crate::Result<u32> {
    u32::try_from(v).map_err(|_| crate::Error::TooLarge {
        what: what.to_string(),
        bytes: v as u64,
        limit: u32::MAX as u64,
    })
}
