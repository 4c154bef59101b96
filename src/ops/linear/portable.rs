//! The portable kernels, which every WebGPU adapter runs: the workgroup-tiled products
//! (shaders/linear_tiled.wgsl, 64 × 64 tiles, whole or split along K), the strided 32 × 32
//! kernel and the skinny one for at most 4 output columns (shaders/linear.wgsl). Which of them
//! a product takes, and how each is recorded.
use super::families::{
    GemmParams, GEMM, SKINNY, SPLIT_SUM, TILE, TILED, TILED128_FAMILY, TILED128_VEC4_FAMILY, TILED_BK,
    TILED_FAMILY, TILED_VEC4_FAMILY,
};
use super::product::Product;
use super::reach::{reach_gemm, reach_skinny, reach_split_sum, reach_tiled};
use super::{cs, rs, whole};
use crate::error::Result;
use crate::gpu::kernels::Kernel;
use crate::gpu::pool::GpuBuffer;
use crate::gpu::{grid_1d, Binding, Commands, LinearPath};
use crate::ops::u32_of;
use std::sync::Arc;

pub use crate::gpu::PortableGemm;

/// Bytes of workgroup memory the tiled kernels use: two 16-step tiles of 64 values, each
/// row padded by a vec4.
pub const TILED_WORKGROUP_BYTES: u32 = 2 * 16 * (64 / 4 + 1) * 16;

/// Split-K: slices until about this many workgroups run, each of at least this many
/// reduction steps, at most this many slices.
const SPLIT_TARGET: usize = 128;
const SPLIT_MIN_K: usize = 256;
const SPLIT_MAX: usize = 16;
/// Rows per chunk of the parallel bias gradient, and the most rows summed serially.
pub(super) const COL_CHUNK: usize = 32;
pub(super) const COL_SERIAL: usize = 256;

impl PortableGemm {
    /// The kernels an adapter with these limits runs: the 256-invocation tiles where it
    /// allows them (every WebGPU adapter does), the 128-invocation ones where it allows
    /// those (GLES 3.1), else the strided kernel (64 invocations).
    pub fn for_limits(invocations_per_workgroup: u32, workgroup_memory: u32) -> Self {
        match invocations_per_workgroup {
            _ if workgroup_memory < TILED_WORKGROUP_BYTES => PortableGemm::Strided,
            256.. => PortableGemm::Tiled256,
            128.. => PortableGemm::Tiled128,
            _ => PortableGemm::Strided,
        }
    }

    /// What `tgraph adapters` prints: the tile, invocations, split-K rule and bias gradient.
    pub fn describe(self) -> String {
        let tiles = match self {
            PortableGemm::Tiled256 => "tiled 64x64, K-step 16, 256 invocations (16x16, 4x4 outputs each)",
            PortableGemm::Tiled128 => "tiled 64x64, K-step 16, 128 invocations (16x8, 8x4 outputs each)",
            PortableGemm::Strided => {
                return "strided 32x32, 64 invocations (8x8, 4x4 outputs each), no split-K".into()
            }
        };
        format!(
            "{tiles}, vec4 global loads where the views' offsets and strides are multiples of 4; split-K to about {SPLIT_TARGET} workgroups where K allows slices of >= {SPLIT_MIN_K} \
             (at most {SPLIT_MAX} slices, summed in order); bias gradient in row chunks of {COL_CHUNK} over {COL_SERIAL} rows"
        )
    }
}

/// The portable kernels one product runs.
pub(super) enum Kernels {
    /// A tiled kernel, A and B bound as `ab` (whole vec4s for the vec4 loads), whole or in
    /// `split` slices along K.
    Tiled { kernel: Kernel, ab: [Binding; 2], grid: [u32; 3], split: Option<Split> },
    /// `gemm_skinny`: one invocation per row (at most 4 output columns, the decode layer),
    /// which keeps every SIMD lane busy where 4 × 4 tiles would leave all but one idle.
    Skinny,
    /// The strided 32 × 32 kernel.
    Strided,
}

/// Split-K: `splits` slices of `k_split` reduction steps summed by `split_sum`.
pub(super) struct Split {
    k_split: usize,
    splits: usize,
    scratch_bytes: u64,
}

/// The recording engine's choice of kernel: its `KernelOverrides` where they name one (tests
/// and benchmarks comparing the variants; engines on the CPU-tuned path keep that path where
/// it applies and use that kernel where it does not); else from its limits on the portable
/// path (a 16-wide workgroup of `max_compute_workgroup_size_y` rows bounds the invocations
/// too); on the CPU-tuned paths, whose fallback for the shapes their kernels do not take is
/// the strided kernel, that one.
fn portable_gemm(engine: &crate::gpu::Engine) -> PortableGemm {
    engine.overrides().portable_gemm.unwrap_or_else(|| {
        let l = engine.limits();
        if engine.linear_path() == LinearPath::Portable {
            PortableGemm::for_limits(
                l.max_compute_invocations_per_workgroup
                    .min(l.max_compute_workgroup_size_y.saturating_mul(16)),
                l.max_compute_workgroup_storage_size,
            )
        } else {
            PortableGemm::Strided
        }
    })
}

/// The kernels for product `p` with parameters `params`: tiled where the engine runs tiles,
/// the views' layout has a tiled entry point and there are more than 4 columns, with vec4
/// loads where the views allow them; else the skinny or the strided kernel.
pub(super) fn choose(cmds: &Commands, p: &Product, params: &GemmParams) -> Kernels {
    let engine = cmds.engine();
    let families = match portable_gemm(engine) {
        PortableGemm::Tiled256 => Some((&TILED_FAMILY, &TILED_VEC4_FAMILY)),
        PortableGemm::Tiled128 => Some((&TILED128_FAMILY, &TILED128_VEC4_FAMILY)),
        PortableGemm::Strided => None,
    };
    let (Some((scalar, vec4)), Some(entry), true) = (families, tiled_layout(p.a, p.b), p.n > 4) else {
        return if p.n <= 4 { Kernels::Skinny } else { Kernels::Strided };
    };
    let max_binding = engine.max_binding();
    let wide = (
        vec4_fit(entry, params),
        wide_binding(&p.a.buffer, max_binding),
        wide_binding(&p.b.buffer, max_binding),
    );
    let (family, ab) = match wide {
        (true, Some(wa), Some(wb)) if crate::ops::vec4_loads(cmds, true) => (vec4, [wa, wb]),
        _ => (scalar, [whole(&p.a.buffer), whole(&p.b.buffer)]),
    };
    let grid = [p.n.div_ceil(TILED) as u32, p.m.div_ceil(TILED) as u32, 1];
    Kernels::Tiled { kernel: Kernel::new(family, entry), ab, grid, split: split(engine, p) }
}

/// The split-K slices of a tiled product, if it splits: the engine's forced count or the
/// rule, in slices of whole K-steps, with a scratch that fits one binding.
fn split(engine: &crate::gpu::Engine, p: &Product) -> Option<Split> {
    let (m, n, k) = (p.m, p.n, p.k);
    let tiles = m.div_ceil(TILED) * n.div_ceil(TILED);
    let splits =
        engine.overrides().splits.unwrap_or_else(|| split_k(tiles, k)).clamp(1, k.div_ceil(TILED_BK).max(1));
    let k_split = k.div_ceil(splits).div_ceil(TILED_BK) * TILED_BK;
    let splits = k.div_ceil(k_split.max(1)).max(1);
    let scratch_bytes = (splits * m * n * 4) as u64;
    (splits >= 2 && scratch_bytes <= engine.max_binding()).then_some(Split { k_split, splits, scratch_bytes })
}

/// Records product `p` on `kernels` (the bias slot's unused fallback is A here).
pub(super) fn record(cmds: &mut Commands, p: &Product, params: GemmParams, kernels: Kernels) -> Result<()> {
    let (side_buf, aux_buf) = (p.side_slot(p.a), p.aux_slot());
    let c = &p.c.buffer;
    match kernels {
        Kernels::Tiled { kernel, ab: [a, b], grid, split: None } => {
            let reach = reach_tiled(&params, grid);
            cmds.dispatch(kernel, &params, &[a, b, whole(side_buf), whole(c), whole(aux_buf)], &reach, grid)
        }
        Kernels::Tiled { kernel, ab: [a, b], grid, split: Some(s) } => {
            // Raw slice sums into a scratch buffer, then `split_sum` adds them in order with
            // the bias and the epilogue.
            let scratch = cmds.engine().storage(s.scratch_bytes)?;
            let partial = GemmParams {
                flags: 0,
                c_off: 0,
                c_rs: params.n,
                k_split: u32_of("gemm depth", s.k_split)?,
                ..params
            };
            let groups = [grid[0], grid[1], s.splits as u32];
            let bind = [a, b, whole(side_buf), whole(&scratch), whole(&scratch)];
            cmds.dispatch(kernel, &partial, &bind, &reach_tiled(&partial, groups), groups)?;
            split_sum(cmds, &scratch, s.splits, params, [&p.b.buffer, side_buf, c, aux_buf])
        }
        Kernels::Skinny | Kernels::Strided => {
            let (kernel, groups, reach) = if matches!(kernels, Kernels::Skinny) {
                let groups = grid_1d(p.m, 64);
                (SKINNY, groups, reach_skinny(&params, groups))
            } else {
                let groups = [p.n.div_ceil(TILE) as u32, p.m.div_ceil(TILE) as u32, 1];
                (GEMM, groups, reach_gemm(&params, groups))
            };
            let bind = [whole(&p.a.buffer), whole(&p.b.buffer), whole(side_buf), whole(c), whole(aux_buf)];
            cmds.dispatch(kernel, &params, &bind, &reach, groups)
        }
    }
}

/// `split_sum`: `C (+)= Σ_z scratch[z·m·n + e] (+ bias)` and `params`' epilogue, for slices
/// laid out as the tiled kernels write them (`params` those of the whole product), binding
/// `[b, bias, c, aux]` as the product does.
pub(super) fn split_sum(
    cmds: &mut Commands,
    scratch: &Arc<GpuBuffer>,
    splits: usize,
    params: GemmParams,
    [b, bias, c, aux]: [&Arc<GpuBuffer>; 4],
) -> Result<()> {
    let p = GemmParams { a_off: 0, k_split: 0, splits: u32_of("splits", splits)?, ..params };
    let groups = grid_1d(p.m as usize * p.n as usize, 64);
    cmds.dispatch(
        SPLIT_SUM,
        &p,
        &[whole(scratch), whole(b), whole(bias), whole(c), whole(aux)],
        &reach_split_sum(&p, groups),
        groups,
    )
}

/// The tiled kernels' entry point for these views' layout, if one fits: A k- or
/// m-contiguous, B k- or n-contiguous (C is always row-major).
fn tiled_layout(a: &crate::tensor::TensorView, b: &crate::tensor::TensorView) -> Option<&'static str> {
    match (cs(a) == 1, rs(a) == 1, rs(b) == 1, cs(b) == 1) {
        (true, _, true, _) => Some("tiled_fwd"),
        (true, _, _, true) => Some("tiled_dx"),
        (_, true, _, true) => Some("tiled_dw"),
        _ => None,
    }
}

/// Whether the tiled entry point `entry` can load A and B as vec4s for `p`: the offsets, the
/// strides between the vectors (rows of a k-contiguous operand, reduction steps of an m- or
/// n-contiguous one) and the contiguous extent (k, m or n) multiples of 4, so every vec4
/// starts at a multiple of 4 and lies wholly inside the view or wholly past its edge.
fn vec4_fit(entry: &str, p: &GemmParams) -> bool {
    let quads = match entry {
        "tiled_fwd" => [p.a_off, p.b_off, p.k, p.a_rs, p.b_cs, 0],
        "tiled_dx" => [p.a_off, p.b_off, p.k, p.a_rs, p.n, p.b_rs],
        "tiled_dw" => [p.a_off, p.b_off, p.m, p.a_cs, p.n, p.b_rs],
        _ => return false,
    };
    quads.iter().all(|q| q % 4 == 0)
}

/// A binding of the whole buffer rounded up to whole vec4s (the pool's buffers are, past the
/// bytes asked for; a host's buffer may not be: then `None`).
fn wide_binding(buf: &Arc<GpuBuffer>, max_binding: u64) -> Option<Binding> {
    let size = buf.size().div_ceil(16) * 16;
    (size <= buf.raw().size() && size <= max_binding).then(|| Binding { buf: buf.clone(), offset: 0, size })
}

/// The split-K rule: slices for a product of `tiles` workgroup tiles over `k` steps.
fn split_k(tiles: usize, k: usize) -> usize {
    SPLIT_TARGET.div_ceil(tiles.max(1)).min(k / SPLIT_MIN_K).clamp(1, SPLIT_MAX)
}
