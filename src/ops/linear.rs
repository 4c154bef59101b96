//! Dense layers: `Y = X Wᵀ + b` and its backward `dX = dY W`, `dW = dYᵀ X`, `db = Σ dY`,
//! all through one strided GEMM kernel (`shaders/linear.wgsl`).
use super::{u32_of, View};
use crate::error::Result;
use crate::gpu::kernels::{self, Kernel};
use crate::gpu::pool::GpuBuffer;
use crate::gpu::{Binding, Commands, LinearPath};
use bytemuck::Zeroable;
use std::sync::Arc;

const GEMM: Kernel = Kernel::new("linear", "gemm");
const COL_SUM: Kernel = Kernel::new("linear", "col_sum");
const PACK_BLOCKS: Kernel = Kernel::new("linear", "pack_blocks");
const SKINNY: Kernel = Kernel::new("linear", "gemm_skinny");
/// Each workgroup covers a 32 × 32 tile of C (8 × 8 invocations, 4 × 4 outputs each).
const TILE: usize = 32;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct GemmParams {
    m: u32,
    n: u32,
    k: u32,
    flags: u32,
    a_off: u32,
    a_rs: u32,
    a_cs: u32,
    bias_off: u32,
    b_off: u32,
    b_rs: u32,
    b_cs: u32,
    _p1: u32,
    c_off: u32,
    c_rs: u32,
    _p2: u32,
    _p3: u32,
}

const ACCUMULATE: u32 = 1;
const BIAS: u32 = 2;

/// A weight matrix `[out, inp]` inside a flat buffer: row `o` starts at `off + o·ld`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct WeightView {
    pub off: usize,
    pub out: usize,
    pub inp: usize,
    pub ld: usize,
}

fn whole(buf: &Arc<GpuBuffer>) -> Binding {
    Binding::whole(buf)
}

/// The three shapes of product the CPU kernels (shaders/linear_cpu.rs) are written for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum CpuOp {
    /// A row-major, B(r, j) = W[j, r]: the forward.
    Fwd,
    /// A row-major, B row-major: dX.
    Dx,
    /// A transposed (packed first), B row-major: dW.
    Dw,
}

/// Reduction blocks of the two tiers (build.rs compiles both).
const QUICK_RB: usize = kernels::LINEAR_CPU_QUICK_RB;
const BEST_RB: usize = kernels::LINEAR_CPU_BEST_RB;

impl CpuOp {
    /// Position in the generated entry-name arrays.
    fn index(self) -> usize {
        match self {
            CpuOp::Fwd => 0,
            CpuOp::Dx => 1,
            CpuOp::Dw => 2,
        }
    }
}

/// Bytes of dYᵀ packed into blocks of `rb` reduction steps (`pack_blocks`), for an
/// `m`-row result over a reduction of length `k`.
fn packed_bytes(m: usize, k: usize, rb: usize) -> u64 {
    (k.div_ceil(rb).max(1) * m * rb * 4) as u64
}

fn aligned(v: usize) -> bool {
    v.is_multiple_of(4)
}

/// The CPU kernel that computes this product, if the views fit its vec4 layout.
fn cpu_op(n: usize, k: usize, a: &View, b: &View, c: &View, bias: Option<usize>) -> Option<CpuOp> {
    let out_ok = aligned(n) && aligned(c.rs) && aligned(c.off) && c.cs == 1;
    let a_rows = a.cs == 1 && aligned(a.rs) && aligned(a.off) && aligned(k);
    let op = if a_rows && b.rs == 1 && aligned(b.cs) && aligned(b.off) {
        CpuOp::Fwd
    } else if a_rows && b.cs == 1 && aligned(b.rs) && aligned(b.off) {
        CpuOp::Dx
    } else if a.rs == 1 && b.cs == 1 && aligned(b.rs) && aligned(b.off) {
        CpuOp::Dw
    } else {
        return None;
    };
    // Only the forward adds a bias; its offset must be vec4-aligned too.
    match bias {
        Some(off) if op != CpuOp::Fwd || !aligned(off) => None,
        _ if out_ok => Some(op),
        _ => None,
    }
}

/// `C (+)= A·B (+ bias)` on the CPU-tuned kernels.
#[allow(clippy::too_many_arguments)]
fn gemm_cpu(
    cmds: &mut Commands,
    op: CpuOp,
    m: usize,
    n: usize,
    k: usize,
    a: &View,
    b: &View,
    c: &View,
    bias: Option<(&Arc<GpuBuffer>, usize)>,
    accumulate: bool,
) -> Result<()> {
    let engine = cmds.engine().clone();
    let family = match engine.linear_path() {
        LinearPath::CpuSubgroup => "linear_cpu",
        _ => "linear_cpu_nosg",
    };
    let quick = Kernel::new(family, kernels::LINEAR_CPU_QUICK[op.index()]);
    let best = Kernel::new(family, kernels::LINEAR_CPU_BEST[op.index()]);
    let kernel = engine.choose_tier(quick, best)?;
    let rb = if kernel == quick { QUICK_RB } else { BEST_RB };
    // dW streams dYᵀ in blocks of rb reduction steps: pack it first (a pooled scratch buffer).
    let (a_buf, a_off, lda) = if op == CpuOp::Dw {
        let blocks = k.div_ceil(rb).max(1);
        let packed = engine.storage(packed_bytes(m, k, rb))?;
        let params = GemmParams {
            m: u32_of("gemm rows", m)?,
            n: u32_of("block", rb)?,
            k: u32_of("gemm depth", k)?,
            a_off: u32_of("offset", a.off)?,
            a_rs: u32_of("stride", a.rs)?,
            a_cs: u32_of("stride", a.cs)?,
            ..GemmParams::zeroed()
        };
        let bind = [whole(&a.buf), whole(&a.buf), whole(&a.buf), whole(&packed)];
        cmds.dispatch(PACK_BLOCKS, &params, &bind, crate::gpu::grid_1d(blocks * m * rb, 64))?;
        (packed, 0, 0)
    } else {
        (a.buf.clone(), a.off, a.rs)
    };
    let (ldb, b_off) = if op == CpuOp::Fwd { (b.cs, b.off) } else { (b.rs, b.off) };
    let params = CpuParams {
        m: u32_of("gemm rows", m)?,
        k: u32_of("gemm depth", k)?,
        n: u32_of("gemm columns", n)?,
        flags: accumulate as u32,
        lda: u32_of("stride", lda)?,
        ldb: u32_of("stride", ldb)?,
        ldc: u32_of("stride", c.rs)?,
        a_off: u32_of("offset", a_off)?,
        b_off: u32_of("offset", b_off)?,
        c_off: u32_of("offset", c.off)?,
        bias_off: u32_of("offset", bias.map(|x| x.1).unwrap_or(0))?,
        _p0: 0,
    };
    let bias_buf = bias.map(|x| x.0.clone()).unwrap_or_else(|| b.buf.clone());
    // One workgroup (one SIMD vector) per 64 output columns, streaming every row.
    cmds.dispatch(
        kernel,
        &params,
        &[whole(&a_buf), whole(&b.buf), whole(&bias_buf), whole(&c.buf)],
        [n.div_ceil(64) as u32, 1, 1],
    )
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct CpuParams {
    m: u32,
    k: u32,
    n: u32,
    flags: u32,
    lda: u32,
    ldb: u32,
    ldc: u32,
    a_off: u32,
    b_off: u32,
    c_off: u32,
    bias_off: u32,
    _p0: u32,
}

/// `C[m, n] (+)= Σ_k A[m, k] B[k, n] (+ bias[n])`; C must be row-major (`c.cs == 1`).
/// Runs the engine's dense-layer path: the CPU-tuned kernels where the views allow, else
/// the portable strided kernel.
#[allow(clippy::too_many_arguments)]
pub fn gemm(
    cmds: &mut Commands,
    m: usize,
    n: usize,
    k: usize,
    a: &View,
    b: &View,
    c: &View,
    bias: Option<(&Arc<GpuBuffer>, usize)>,
    accumulate: bool,
) -> Result<()> {
    debug_assert_eq!(c.cs, 1);
    if cmds.engine().linear_path() != LinearPath::Portable {
        if let Some(op) = cpu_op(n, k, a, b, c, bias.map(|x| x.1)) {
            // dW packs dYᵀ into a scratch buffer first; where that would not fit in one
            // binding (checked for the best tier, whose blocks pad the most), the portable
            // kernel reads dY in place instead.
            if op != CpuOp::Dw || packed_bytes(m, k, BEST_RB) <= cmds.engine().max_binding() {
                return gemm_cpu(cmds, op, m, n, k, a, b, c, bias, accumulate);
            }
        }
    }
    let mut flags = if accumulate { ACCUMULATE } else { 0 };
    if bias.is_some() {
        flags |= BIAS;
    }
    // At most 4 output columns (the decode layer): one invocation per row keeps every SIMD
    // lane busy, where 4×4 tiles would leave all but one column tile idle.
    let (kernel, groups) = if n <= 4 {
        (SKINNY, crate::gpu::grid_1d(m, 64))
    } else {
        (GEMM, [n.div_ceil(TILE) as u32, m.div_ceil(TILE) as u32, 1])
    };
    let params = GemmParams {
        m: u32_of("gemm rows", m)?,
        n: u32_of("gemm columns", n)?,
        k: u32_of("gemm depth", k)?,
        flags,
        a_off: u32_of("offset", a.off)?,
        a_rs: u32_of("stride", a.rs)?,
        a_cs: u32_of("stride", a.cs)?,
        bias_off: u32_of("offset", bias.map(|b| b.1).unwrap_or(0))?,
        b_off: u32_of("offset", b.off)?,
        b_rs: u32_of("stride", b.rs)?,
        b_cs: u32_of("stride", b.cs)?,
        _p1: 0,
        c_off: u32_of("offset", c.off)?,
        c_rs: u32_of("stride", c.rs)?,
        _p2: 0,
        _p3: 0,
    };
    // Unused bias slot: bind A again (read-only aliasing is allowed).
    let bias_buf = bias.map(|b| b.0).unwrap_or(&a.buf);
    cmds.dispatch(kernel, &params, &[whole(&a.buf), whole(&b.buf), whole(bias_buf), whole(&c.buf)], groups)
}

/// `Y = X Wᵀ + b` for `x: [rows, w.inp]`, `y: [rows, w.out]`; W and b live in `params`.
pub fn forward(
    cmds: &mut Commands,
    x: &View,
    rows: usize,
    params: &Arc<GpuBuffer>,
    w: WeightView,
    bias_off: usize,
    y: &View,
) -> Result<()> {
    let wt = View { buf: params.clone(), off: w.off, rs: 1, cs: w.ld };
    gemm(cmds, rows, w.out, w.inp, x, &wt, y, Some((params, bias_off)), false)
}

/// `dX (+)= dY W` for `dy: [rows, w.out]`, `dx: [rows, w.inp]`.
pub fn backward_input(
    cmds: &mut Commands,
    dy: &View,
    rows: usize,
    params: &Arc<GpuBuffer>,
    w: WeightView,
    dx: &View,
    accumulate: bool,
) -> Result<()> {
    let wv = View { buf: params.clone(), off: w.off, rs: w.ld, cs: 1 };
    gemm(cmds, rows, w.inp, w.out, dy, &wv, dx, None, accumulate)
}

/// `dW += dYᵀ X` into the gradient buffer at `w`'s layout, and `db += Σ_rows dY` if given.
#[allow(clippy::too_many_arguments)]
pub fn backward_weight(
    cmds: &mut Commands,
    dy: &View,
    x: &View,
    rows: usize,
    grads: &Arc<GpuBuffer>,
    w: WeightView,
    bias_off: Option<usize>,
) -> Result<()> {
    let dyt = View { buf: dy.buf.clone(), off: dy.off, rs: dy.cs, cs: dy.rs };
    let dw = View { buf: grads.clone(), off: w.off, rs: w.ld, cs: 1 };
    gemm(cmds, w.out, w.inp, rows, &dyt, x, &dw, None, true)?;
    if let Some(b) = bias_off {
        col_sum(cmds, dy, rows, w.out, grads, b, true)?;
    }
    Ok(())
}

/// `dst[n] (+)= Σ_m src[m, n]` for a row-major view `src` (`src.cs == 1`).
pub fn col_sum(
    cmds: &mut Commands,
    src: &View,
    rows: usize,
    cols: usize,
    dst: &Arc<GpuBuffer>,
    dst_off: usize,
    accumulate: bool,
) -> Result<()> {
    debug_assert_eq!(src.cs, 1);
    let params = GemmParams {
        m: u32_of("rows", rows)?,
        n: u32_of("columns", cols)?,
        k: 0,
        flags: if accumulate { ACCUMULATE } else { 0 },
        a_off: u32_of("offset", src.off)?,
        a_rs: u32_of("stride", src.rs)?,
        a_cs: 1,
        bias_off: 0,
        b_off: 0,
        b_rs: 0,
        b_cs: 0,
        _p1: 0,
        c_off: u32_of("offset", dst_off)?,
        c_rs: 0,
        _p2: 0,
        _p3: 0,
    };
    cmds.dispatch(
        COL_SUM,
        &params,
        &[whole(&src.buf), whole(&src.buf), whole(&src.buf), whole(dst)],
        [cols.div_ceil(64) as u32, 1, 1],
    )
}

/// f64 references on row-major host matrices.
pub mod cpu {
    /// `y[m, n] = Σ_k x[m, k] w[n, k] + b[n]`.
    pub fn forward(x: &[f64], w: &[f64], b: &[f64], rows: usize, inp: usize, out: usize) -> Vec<f64> {
        let mut y = vec![0.0; rows * out];
        for m in 0..rows {
            for n in 0..out {
                let mut s = b[n];
                for k in 0..inp {
                    s += x[m * inp + k] * w[n * inp + k];
                }
                y[m * out + n] = s;
            }
        }
        y
    }

    /// `dx[m, k] = Σ_n dy[m, n] w[n, k]`.
    pub fn backward_input(dy: &[f64], w: &[f64], rows: usize, inp: usize, out: usize) -> Vec<f64> {
        let mut dx = vec![0.0; rows * inp];
        for m in 0..rows {
            for n in 0..out {
                let g = dy[m * out + n];
                for k in 0..inp {
                    dx[m * inp + k] += g * w[n * inp + k];
                }
            }
        }
        dx
    }

    /// `(dw[n, k] = Σ_m dy[m, n] x[m, k], db[n] = Σ_m dy[m, n])`.
    pub fn backward_weight(
        dy: &[f64],
        x: &[f64],
        rows: usize,
        inp: usize,
        out: usize,
    ) -> (Vec<f64>, Vec<f64>) {
        let mut dw = vec![0.0; out * inp];
        let mut db = vec![0.0; out];
        for m in 0..rows {
            for n in 0..out {
                let g = dy[m * out + n];
                db[n] += g;
                for k in 0..inp {
                    dw[n * inp + k] += g * x[m * inp + k];
                }
            }
        }
        (dw, db)
    }
}
