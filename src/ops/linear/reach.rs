//! What each dense-layer kernel can touch of its bindings `[A, B, bias, C, aux]` for given
//! parameters and grid, in bytes past each binding's start: the engine checks every
//! dispatch's reach against its bindings before recording it, so a kernel on an adapter
//! without robust buffer access never reads or writes past a view. Each function mirrors its
//! shader's indexing.
use super::epilogue::{reads_side, steps_of, uses_aux, EpilogueStep, StepApplies};
use super::families::{CpuOp, CpuParams, GemmParams, BIAS, TILED};
use crate::gpu::invocations;
use crate::ops::f32_reach;

/// What a CPU-tuned kernel can touch of A, B, the bias (or the gate, at C's indices), C and
/// aux (at C's indices) (shaders/linear_cpu.rs): its vec4 loads clamp every index into the
/// views, so the reach is the views' last elements — with A the packed blocks for dW —
/// whatever the grid.
pub(super) fn reach_cpu(p: &CpuParams, op: CpuOp, rb: usize) -> [u64; 5] {
    let (m, n, k) = (p.m as u64, p.n as u64, p.k as u64);
    if n == 0 || k == 0 {
        return [0; 5];
    }
    let rows = m.checked_sub(1);
    let a = match op {
        CpuOp::Dw => rows.map(|_| p.a_off as u64 + k.div_ceil(rb as u64) * m * rb as u64 - 1),
        _ => rows.map(|i| p.a_off as u64 + i * p.lda as u64 + k - 1),
    };
    let mut b = match op {
        CpuOp::Fwd => p.b_off as u64 + (n - 1) * p.ldb as u64 + k - 1,
        _ => p.b_off as u64 + (k - 1) * p.ldb as u64 + n - 1,
    };
    let c = rows.map(|i| p.c_off as u64 + i * p.ldc as u64 + n - 1);
    // The epilogue steps this kernel applies (the table's: the forward's or dX's).
    let applied = |s: &EpilogueStep| match op {
        CpuOp::Fwd => s.applies == StepApplies::Forward,
        CpuOp::Dx => s.applies == StepApplies::InputGrad,
        CpuOp::Dw => false,
    };
    let side_at_c = steps_of(p.flags).any(|s| applied(s) && s.operand.in_side_binding());
    let with_bias = op == CpuOp::Fwd && p.flags & BIAS != 0;
    if side_at_c && with_bias {
        // The bias, through B (the side binding holds the residual).
        b = b.max(p.bias_off as u64 + n - 1);
    }
    let side = if side_at_c {
        f32_reach(c)
    } else if with_bias {
        f32_reach(Some(p.bias_off as u64 + n - 1))
    } else {
        0
    };
    let c = f32_reach(c);
    [f32_reach(a), f32_reach(Some(b)), side, c, aux_reach(p.flags, c)]
}

/// The aux binding's reach: C's own (`c`) where an epilogue step uses it.
fn aux_reach(flags: u32, c: u64) -> u64 {
    if uses_aux(flags) {
        c
    } else {
        0
    }
}

/// The last element of a strided view that rows `< rows` and columns `< cols` reach.
fn last(off: u32, rows: u64, rs: u32, cols: u64, cs: u32) -> Option<u64> {
    (rows > 0 && cols > 0).then(|| off as u64 + (rows - 1) * rs as u64 + (cols - 1) * cs as u64)
}

/// `gemm` (8 × 8 invocations of 4 × 4 outputs): rows below `min(m, 32·groups.y)`, columns
/// below `min(n, 32·groups.x)` (edge indices are clamped to those), the whole reduction.
pub(super) fn reach_gemm(p: &GemmParams, groups: [u32; 3]) -> [u64; 5] {
    let m = (p.m as u64).min(32 * groups[1] as u64);
    let n = (p.n as u64).min(32 * groups[0] as u64);
    let k = p.k as u64;
    let c = f32_reach(last(p.c_off, m, p.c_rs, n, 1));
    let bias = side_reach(p, n, c);
    let b = f32_reach(last(p.b_off, k, p.b_rs, n, p.b_cs)).max(bias_in_b(p, n));
    [f32_reach(last(p.a_off, m, p.a_rs, k, p.a_cs)), b, bias, c, aux_reach(p.flags, c)]
}

/// The tiled kernels: rows below `min(m, 64·groups.y)`, columns below `min(n, 64·groups.x)`
/// (loads past the edges are guarded, the bias index clamped), the whole reduction; with
/// split-K (`k_split > 0`) C is the scratch, slice z at rows z·m.., for z below groups.z.
pub(super) fn reach_tiled(p: &GemmParams, groups: [u32; 3]) -> [u64; 5] {
    let m = (p.m as u64).min(TILED as u64 * groups[1] as u64);
    let n = (p.n as u64).min(TILED as u64 * groups[0] as u64);
    let k = p.k as u64;
    let a = f32_reach(last(p.a_off, m, p.a_rs, k, p.a_cs));
    let b = f32_reach(last(p.b_off, k, p.b_rs, n, p.b_cs));
    if p.k_split != 0 {
        let rows = if m == 0 { 0 } else { (groups[2] as u64 - 1) * p.m as u64 + m };
        return [a, b, 0, f32_reach(last(p.c_off, rows, p.c_rs, n, 1)), 0];
    }
    let c = f32_reach(last(p.c_off, m, p.c_rs, n, 1));
    [a, b.max(bias_in_b(p, n)), side_reach(p, n, c), c, aux_reach(p.flags, c)]
}

/// `split_sum`: elements `e` below `min(m·n, invocations)` of C, each reading slices
/// `z < splits` of A at `a_off + z·m·n + e`.
pub(super) fn reach_split_sum(p: &GemmParams, groups: [u32; 3]) -> [u64; 5] {
    let (m, n) = (p.m as u64, p.n as u64);
    let e = (m * n).min(invocations(groups, 64));
    if e == 0 || p.splits == 0 {
        return [0; 5];
    }
    let a = f32_reach(Some(p.a_off as u64 + (p.splits as u64 - 1) * m * n + e - 1));
    let rows = e.div_ceil(n);
    let c = f32_reach(last(p.c_off, rows, p.c_rs, if rows > 1 { n } else { e }, 1));
    [a, bias_in_b(p, n), side_reach(p, n, c), c, aux_reach(p.flags, c)]
}

/// `col_partial`: columns below `min(n, 64·groups.x)` of rows below m, chunk sums written
/// at `c_off + chunk·n + col` for chunks below groups.y.
pub(super) fn reach_col_partial(p: &GemmParams, groups: [u32; 3]) -> [u64; 5] {
    let n = (p.n as u64).min(64 * groups[0] as u64);
    let a = f32_reach(last(p.a_off, p.m as u64, p.a_rs, n, 1));
    [a, 0, 0, f32_reach(last(p.c_off, groups[1] as u64, p.n, n, 1)), 0]
}

/// `gemm_skinny`: one invocation per row below `min(m, invocations)`, the first
/// `min(n, 4)` columns of B (the kernel's vec4) and `n` columns of C.
pub(super) fn reach_skinny(p: &GemmParams, groups: [u32; 3]) -> [u64; 5] {
    let m = (p.m as u64).min(invocations(groups, 64));
    let (n, k) = (p.n as u64, p.k as u64);
    let b = if m == 0 { None } else { last(p.b_off, k, p.b_rs, n.min(4), p.b_cs) };
    let c = f32_reach(last(p.c_off, m, p.c_rs, n, 1));
    let b = if m == 0 { 0 } else { f32_reach(b).max(bias_in_b(p, n)) };
    [f32_reach(last(p.a_off, m, p.a_rs, k, p.a_cs)), b, side_reach(p, n, c), c, aux_reach(p.flags, c)]
}

/// With an operand in the side binding (the residual), the bias's `n` elements are read
/// through B.
fn bias_in_b(p: &GemmParams, n: u64) -> u64 {
    if reads_side(p.flags) && p.flags & BIAS != 0 {
        f32_reach(last(p.bias_off, 1, 0, n, 1))
    } else {
        0
    }
}

/// The side binding's reach: C's own (`c`) where an epilogue step reads its operand there
/// (the residual or the gate), else the bias's `n` elements.
fn side_reach(p: &GemmParams, n: u64, c: u64) -> u64 {
    if reads_side(p.flags) {
        c
    } else if p.flags & BIAS != 0 {
        f32_reach(last(p.bias_off, 1, 0, n, 1))
    } else {
        0
    }
}

/// `pack_blocks`: output elements below `min(blocks·m·rb, invocations)`, all of the A view.
pub(super) fn reach_pack(p: &GemmParams, groups: [u32; 3]) -> [u64; 5] {
    let (m, k, rb) = (p.m as u64, p.k as u64, p.n as u64);
    let e = (k.div_ceil(rb) * m * rb).min(invocations(groups, 64));
    let a = if e == 0 { None } else { last(p.a_off, m, p.a_rs, k, p.a_cs) };
    [f32_reach(a), 0, 0, f32_reach(e.checked_sub(1).map(|l| p.c_off as u64 + l)), 0]
}

/// `col_sum`: columns below `min(n, invocations)`, every row.
pub(super) fn reach_col_sum(p: &GemmParams, groups: [u32; 3]) -> [u64; 5] {
    let n = (p.n as u64).min(invocations(groups, 64));
    let a = if n == 0 { None } else { last(p.a_off, p.m as u64, p.a_rs, n, 1) };
    [f32_reach(a), 0, 0, f32_reach(last(p.c_off, 1, 0, n, 1)), 0]
}
