//! Dense layers: `Y = X Wᵀ + b` and its backward `dX = dY W`, `dW = dYᵀ X`, `db = Σ dY`,
//! all through one strided GEMM kernel (`shaders/linear.wgsl`).
use super::{u32_of, View};
use crate::error::Result;
use crate::gpu::kernels::Kernel;
use crate::gpu::pool::GpuBuffer;
use crate::gpu::{Binding, Commands};
use std::sync::Arc;

const GEMM: Kernel = Kernel::new("linear", "gemm");
const COL_SUM: Kernel = Kernel::new("linear", "col_sum");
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

/// `C[m, n] (+)= Σ_k A[m, k] B[k, n] (+ bias[n])`; C must be row-major (`c.cs == 1`).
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
    let mut flags = if accumulate { ACCUMULATE } else { 0 };
    if bias.is_some() {
        flags |= BIAS;
    }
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
    cmds.dispatch(
        GEMM,
        &params,
        &[whole(&a.buf), whole(&b.buf), whole(bias_buf), whole(&c.buf)],
        [n.div_ceil(TILE) as u32, m.div_ceil(TILE) as u32, 1],
    )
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
