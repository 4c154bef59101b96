//! LayerNorm over the last dimension, as `torch.nn.LayerNorm` (biased variance), and its
//! backward: dX, and dγ, dβ added into the parameter set's gradients
//! (`shaders/layer_norm.wgsl`).
use super::{f32_reach, u32_of};
use crate::error::{Error, Result};
use crate::gpu::kernels::{params_layout, Bind::*, Family, Kernel};
use crate::gpu::{grid_1d, invocations, Binding, Commands};
use crate::grad_out::GradOut;
use crate::tensor::{Norm, Param, TensorView};
use std::sync::Arc;

pub(crate) const FAMILY: Family = Family {
    name: "layer_norm",
    source: include_str!("../../shaders/layer_norm.wgsl"),
    layout: &[Uniform, Read, Read, Read, Read, ReadWrite],
    params: params_layout!(NormParams { rows, d, g_off, b_off, eps, flags, _p0, _p1 }),
    requires: wgpu::Features::empty(),
};

const STATS: Kernel = Kernel::new(&FAMILY, "stats");
const FORWARD: Kernel = Kernel::new(&FAMILY, "forward");
const BACKWARD_INPUT: Kernel = Kernel::new(&FAMILY, "backward_input");
const BACKWARD_PARAMS: Kernel = Kernel::new(&FAMILY, "backward_params");

/// Invocations per workgroup (`@workgroup_size(64)`).
const WG: usize = 64;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct NormParams {
    rows: u32,
    d: u32,
    g_off: u32,
    b_off: u32,
    eps: f32,
    flags: u32,
    _p0: u32,
    _p1: u32,
}

/// Checks `p` (γ and β contiguous `[1, d]` rows of one buffer) and `x` `[rows, d]`, and
/// returns the kernels' parameters.
fn params(x: &TensorView, p: &Norm, eps: f32, accumulate: bool) -> Result<NormParams> {
    if !(eps > 0.0 && eps.is_finite()) {
        return Err(Error::InvalidInput(format!("layer norm eps must be positive and finite, got {eps}")));
    }
    let d = p.width();
    p.bias.expect_shape("layer norm bias (β)", 1, d)?;
    p.gain.expect_shape("layer norm gain (γ)", 1, d)?;
    let contiguous = |v: &TensorView| d <= 1 || v.strides[1] == 1;
    if !Arc::ptr_eq(&p.gain.buffer, &p.bias.buffer) || !contiguous(&p.gain) || !contiguous(&p.bias) {
        return Err(Error::Layout {
            op: "layer_norm".into(),
            msg: "γ and β must be contiguous rows of one buffer".into(),
        });
    }
    x.expect_shape("layer norm input", x.rows(), d)?;
    Ok(NormParams {
        rows: u32_of("rows", x.rows())?,
        d: u32_of("columns", d)?,
        g_off: u32_of("offset", p.gain.offset)?,
        b_off: u32_of("offset", p.bias.offset)?,
        eps,
        flags: accumulate as u32,
        _p0: 0,
        _p1: 0,
    })
}

/// What the invocations of `k` can touch of x, prm, dy, stats and out (bytes): rows
/// `r < min(rows, invocations)` (columns `j < min(d, invocations)` for the parameter pass),
/// all d columns of each, γ and β up to the later of the two.
fn reach(k: Kernel, p: &NormParams, groups: [u32; 3]) -> [u64; 5] {
    let inv = invocations(groups, WG as u64);
    let (rows, d) = (p.rows as u64, p.d as u64);
    let (r, cols) = if k == BACKWARD_PARAMS { (rows, d.min(inv)) } else { (rows.min(inv), d) };
    let last = |n: u64| if n == 0 || cols == 0 { None } else { Some(n - 1) };
    let x = f32_reach(last(r * d));
    let st = f32_reach(if r == 0 { None } else { Some(2 * r - 1) });
    let prm = f32_reach(last(p.g_off.max(p.b_off) as u64 + cols));
    if k == STATS {
        [x, 0, 0, 0, st]
    } else if k == FORWARD {
        [x, prm, 0, st, x]
    } else if k == BACKWARD_INPUT {
        [x, prm, x, st, x]
    } else {
        [x, 0, x, st, prm]
    }
}

fn run(
    cmds: &mut Commands,
    k: Kernel,
    p: &NormParams,
    bindings: [&Binding; 5],
    groups: [u32; 3],
) -> Result<()> {
    let bindings: Vec<Binding> = bindings.into_iter().cloned().collect();
    cmds.dispatch(k, p, &bindings, &reach(k, p, groups), groups)
}

/// Elements of the per-row statistics [`forward`] stores for the backward: `[rows, 2]` f32.
pub fn stats_len(rows: usize) -> usize {
    2 * rows
}

/// Shapes: x `[rows, d]`, γ/β `[1, d]` in `p`, y `[rows, d]`, stats `[rows, 2]` (mean,
/// rstd), x, stats and y dense. `y = (x − mean)/sqrt(var + eps)·γ + β`; `stats` is kept for
/// [`backward`].
pub fn forward(
    cmds: &mut Commands,
    p: &Norm,
    eps: f32,
    x: &TensorView,
    stats: &TensorView,
    y: &TensorView,
) -> Result<()> {
    let prm = params(x, p, eps, false)?;
    let rows = x.rows();
    stats.expect_shape("layer norm statistics", rows, 2)?;
    y.expect_shape("layer norm output", rows, p.width())?;
    let (x, stats, y) =
        (x.dense_binding("layer_norm")?, stats.dense_binding("layer_norm")?, y.dense_binding("layer_norm")?);
    let vals = p.gain.whole_binding();
    let grid = grid_1d(rows, WG);
    // Unused read slots bind x again (read-only aliasing is allowed).
    run(cmds, STATS, &prm, [&x, &x, &x, &x, &stats], grid)?;
    run(cmds, FORWARD, &prm, [&x, &vals, &x, &stats, &y], grid)
}

/// Backward of [`forward`]: `dx (+)= rstd·(g − mean(g) − x̂·mean(g·x̂))` with `g = dy·γ`
/// (only if `dx` is given, written or added as its mode says), and `dγ += Σ_rows dy·x̂`, `dβ += Σ_rows dy`
/// into `p.grads`.
pub fn backward(
    cmds: &mut Commands,
    p: &Param<Norm>,
    eps: f32,
    x: &TensorView,
    stats: &TensorView,
    dy: &TensorView,
    dx: Option<&GradOut>,
) -> Result<()> {
    let prm = params(x, &p.values, eps, false)?;
    let gprm = params(x, &p.grads, eps, false)?;
    if (gprm.g_off, gprm.b_off) != (prm.g_off, prm.b_off) {
        return Err(Error::Layout {
            op: "layer_norm".into(),
            msg: "the gradients' γ and β must sit at the values' offsets".into(),
        });
    }
    let (rows, d) = (x.rows(), p.values.width());
    stats.expect_shape("layer norm statistics", rows, 2)?;
    dy.expect_shape("layer norm output gradient", rows, d)?;
    let (xb, sb, dyb) =
        (x.dense_binding("layer_norm")?, stats.dense_binding("layer_norm")?, dy.dense_binding("layer_norm")?);
    let grads = p.grads.gain.whole_binding();
    run(cmds, BACKWARD_PARAMS, &prm, [&xb, &xb, &dyb, &sb, &grads], grid_1d(d, WG))?;
    if let Some(dx) = dx {
        dx.view.expect_shape("layer norm input gradient", rows, d)?;
        let prm = NormParams { flags: dx.accumulates() as u32, ..prm };
        let vals = p.values.gain.whole_binding();
        run(
            cmds,
            BACKWARD_INPUT,
            &prm,
            [&xb, &vals, &dyb, &sb, &dx.view.dense_binding("layer_norm")?],
            grid_1d(rows, WG),
        )?;
    }
    Ok(())
}

/// f64 references, row-major `[rows, d]`.
#[doc(hidden)] // the tests' f64 oracle, not part of the API
pub mod cpu {
    fn row_stats(x: &[f64], eps: f64) -> (f64, f64) {
        let d = x.len() as f64;
        let mean = x.iter().sum::<f64>() / d;
        let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / d;
        (mean, 1.0 / (var + eps).sqrt())
    }

    pub fn forward(x: &[f64], gamma: &[f64], beta: &[f64], d: usize, eps: f64) -> Vec<f64> {
        let mut y = Vec::with_capacity(x.len());
        for row in x.chunks(d) {
            let (mean, rstd) = row_stats(row, eps);
            y.extend(row.iter().enumerate().map(|(j, v)| (v - mean) * rstd * gamma[j] + beta[j]));
        }
        y
    }

    /// `(dx, dγ, dβ)`.
    pub fn backward(
        x: &[f64],
        gamma: &[f64],
        dy: &[f64],
        d: usize,
        eps: f64,
    ) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let (mut dx, mut dg, mut db) = (Vec::with_capacity(x.len()), vec![0.0; d], vec![0.0; d]);
        for (row, g_row) in x.chunks(d).zip(dy.chunks(d)) {
            let (mean, rstd) = row_stats(row, eps);
            let xhat: Vec<f64> = row.iter().map(|v| (v - mean) * rstd).collect();
            let g: Vec<f64> = g_row.iter().zip(gamma).map(|(a, b)| a * b).collect();
            let m1 = g.iter().sum::<f64>() / d as f64;
            let m2 = g.iter().zip(&xhat).map(|(a, b)| a * b).sum::<f64>() / d as f64;
            dx.extend((0..d).map(|j| rstd * (g[j] - m1 - xhat[j] * m2)));
            for j in 0..d {
                dg[j] += g_row[j] * xhat[j];
                db[j] += g_row[j];
            }
        }
        (dx, dg, db)
    }
}
