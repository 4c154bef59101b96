//! The CPU-tuned kernels (shaders/linear_cpu.rs, for llvmpipe-like implementations): which
//! products they take, and how one is recorded. One workgroup — one SIMD vector — computes
//! 64 output columns, streaming every row; A's reduction runs in blocks of `rb` steps.
use super::epilogue::Applies;
use super::families::{CpuOp, CpuParams, GemmParams, CPU_FAMILY, CPU_NOSG_FAMILY, PACK_BLOCKS};
use super::product::Product;
use super::reach::{reach_cpu, reach_pack};
use super::{cs, rs, whole};
use crate::error::Result;
use crate::gpu::kernels::Kernel;
use crate::gpu::pool::GpuBuffer;
use crate::gpu::{grid_1d, Commands, LinearPath};
use crate::ops::{shapes, u32_of};
use bytemuck::Zeroable;
use std::sync::Arc;

/// Reduction blocks of the two tiers (build.rs compiles both).
const QUICK_RB: usize = shapes::LINEAR_CPU_QUICK_RB;
pub(super) const BEST_RB: usize = shapes::LINEAR_CPU_BEST_RB;

/// Bytes of dYᵀ packed into blocks of `rb` reduction steps (`pack_blocks`), for an
/// `m`-row result over a reduction of length `k`.
pub(super) fn packed_bytes(m: usize, k: usize, rb: usize) -> u64 {
    (k.div_ceil(rb).max(1) * m * rb * 4) as u64
}

/// Whether kernel `op` applies an epilogue that `applies` there.
fn takes(op: CpuOp, applies: Applies) -> bool {
    match applies {
        Applies::Anywhere => true,
        Applies::Forward => op == CpuOp::Fwd,
        Applies::InputGrad => op == CpuOp::Dx,
    }
}

fn aligned(v: usize) -> bool {
    v.is_multiple_of(4)
}

/// The CPU kernel that computes this product, if the views fit its vec4 layout and the
/// kernel applies the product's epilogue and bias.
pub(super) fn cpu_op(p: &Product) -> Option<CpuOp> {
    let (n, k, a, b, c) = (p.n, p.k, p.a, p.b, p.c);
    let out_ok = aligned(n) && aligned(rs(c)) && aligned(c.offset) && cs(c) == 1;
    let a_rows = cs(a) == 1 && aligned(rs(a)) && aligned(a.offset) && aligned(k);
    let op = if a_rows && rs(b) == 1 && aligned(cs(b)) && aligned(b.offset) {
        CpuOp::Fwd
    } else if a_rows && cs(b) == 1 && aligned(rs(b)) && aligned(b.offset) {
        CpuOp::Dx
    } else if rs(a) == 1 && cs(b) == 1 && aligned(rs(b)) && aligned(b.offset) {
        CpuOp::Dw
    } else {
        return None;
    };
    // Only the forward adds a bias, its offset vec4-aligned too.
    let bias_ok = p.bias.is_none_or(|x| op == CpuOp::Fwd && aligned(x.offset));
    (takes(op, p.epi.applies()) && bias_ok && out_ok).then_some(op)
}

/// `C (+)= A·B (+ bias)` on the CPU-tuned kernels: the quick tier until the best one has
/// compiled in the background (the same bits).
pub(super) fn record(cmds: &mut Commands, op: CpuOp, p: &Product) -> Result<()> {
    let (m, n, k, a, b, c) = (p.m, p.n, p.k, p.a, p.b, p.c);
    let engine = cmds.engine().clone();
    let family = match engine.linear_path() {
        LinearPath::CpuSubgroup => &CPU_FAMILY,
        _ => &CPU_NOSG_FAMILY,
    };
    let quick = Kernel::new(family, shapes::LINEAR_CPU_QUICK[op.index()]);
    let best = Kernel::new(family, shapes::LINEAR_CPU_BEST[op.index()]);
    let kernel = engine.choose_tier(quick, best)?;
    let rb = if kernel == quick { QUICK_RB } else { BEST_RB };
    let (a_buf, a_off, lda) =
        if op == CpuOp::Dw { (pack_blocks(cmds, p, rb)?, 0, 0) } else { (a.buffer.clone(), a.offset, rs(a)) };
    let ldb = if op == CpuOp::Fwd { cs(b) } else { rs(b) };
    let params = CpuParams {
        m: u32_of("gemm rows", m)?,
        k: u32_of("gemm depth", k)?,
        n: u32_of("gemm columns", n)?,
        flags: p.flags(),
        lda: u32_of("stride", lda)?,
        ldb: u32_of("stride", ldb)?,
        ldc: u32_of("stride", rs(c))?,
        a_off: u32_of("offset", a_off)?,
        b_off: u32_of("offset", b.offset)?,
        c_off: u32_of("offset", c.offset)?,
        bias_off: u32_of("offset", p.bias.map(|x| x.offset).unwrap_or(0))?,
        slope: p.epi.slope(),
    };
    let (side_buf, aux_buf) = (p.side_slot(b), p.aux_slot());
    cmds.dispatch(
        kernel,
        &params,
        &[whole(&a_buf), whole(&b.buffer), whole(side_buf), whole(&c.buffer), whole(aux_buf)],
        &reach_cpu(&params, op, rb),
        [n.div_ceil(64) as u32, 1, 1],
    )
}

/// dW streams dYᵀ in blocks of `rb` reduction steps: packs A (dYᵀ) into a pooled scratch
/// buffer, returned.
fn pack_blocks(cmds: &mut Commands, p: &Product, rb: usize) -> Result<Arc<GpuBuffer>> {
    let (m, k, a) = (p.m, p.k, p.a);
    let blocks = k.div_ceil(rb).max(1);
    let packed = cmds.engine().storage(packed_bytes(m, k, rb))?;
    let params = GemmParams {
        m: u32_of("gemm rows", m)?,
        n: u32_of("block", rb)?,
        k: u32_of("gemm depth", k)?,
        a_off: u32_of("offset", a.offset)?,
        a_rs: u32_of("stride", rs(a))?,
        a_cs: u32_of("stride", cs(a))?,
        ..GemmParams::zeroed()
    };
    let bind = [whole(&a.buffer), whole(&a.buffer), whole(&a.buffer), whole(&packed), whole(&packed)];
    let groups = grid_1d(blocks * m * rb, 64);
    cmds.dispatch(PACK_BLOCKS, &params, &bind, &reach_pack(&params, groups), groups)?;
    Ok(packed)
}
