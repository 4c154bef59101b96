//! LayerNorm over the last dimension, as `torch.nn.LayerNorm` (biased variance), and its
//! backward: dX, and dγ, dβ added into the parameter set's gradients
//! (`shaders/layer_norm.wgsl`).
use super::{f32_reach, u32_of};
use crate::error::{Error, Result};
use crate::gpu::kernels::{params_layout, Bind::*, Family, Kernel};
use crate::gpu::{grid_1d, invocations, Binding, Commands};
use crate::params::NormParam;

pub const FAMILY: Family = Family {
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

fn params(rows: usize, p: &NormParam, eps: f32, accumulate: bool) -> Result<NormParams> {
    if !(eps > 0.0 && eps.is_finite()) {
        return Err(Error::InvalidInput(format!("layer norm eps must be positive and finite, got {eps}")));
    }
    Ok(NormParams {
        rows: u32_of("rows", rows)?,
        d: u32_of("columns", p.d)?,
        g_off: u32_of("offset", p.g)?,
        b_off: u32_of("offset", p.b)?,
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

/// Shapes: x `[rows, d]`, γ/β `[d]` in `p`, y `[rows, d]`, stats `[rows, 2]` (mean, rstd).
/// `y = (x − mean)/sqrt(var + eps)·γ + β`; `stats` is kept for [`backward`].
pub fn forward(
    cmds: &mut Commands,
    rows: usize,
    p: &NormParam,
    eps: f32,
    x: &Binding,
    stats: &Binding,
    y: &Binding,
) -> Result<()> {
    let prm = params(rows, p, eps, false)?;
    let vals = Binding::whole(&p.values);
    let grid = grid_1d(rows, WG);
    // Unused read slots bind x again (read-only aliasing is allowed).
    run(cmds, STATS, &prm, [x, x, x, x, stats], grid)?;
    run(cmds, FORWARD, &prm, [x, &vals, x, stats, y], grid)
}

/// Backward of [`forward`]: `dx (+)= rstd·(g − mean(g) − x̂·mean(g·x̂))` with `g = dy·γ`
/// (only if `dx` is given), and `dγ += Σ_rows dy·x̂`, `dβ += Σ_rows dy` into `p.grads`.
#[allow(clippy::too_many_arguments)]
pub fn backward(
    cmds: &mut Commands,
    rows: usize,
    p: &NormParam,
    eps: f32,
    x: &Binding,
    stats: &Binding,
    dy: &Binding,
    dx: Option<(&Binding, bool)>,
) -> Result<()> {
    let prm = params(rows, p, eps, false)?;
    let grads = Binding::whole(&p.grads);
    run(cmds, BACKWARD_PARAMS, &prm, [x, x, dy, stats, &grads], grid_1d(p.d, WG))?;
    if let Some((dx, accumulate)) = dx {
        let prm = params(rows, p, eps, accumulate)?;
        let vals = Binding::whole(&p.values);
        run(cmds, BACKWARD_INPUT, &prm, [x, &vals, dy, stats, dx], grid_1d(rows, WG))?;
    }
    Ok(())
}

/// f64 references, row-major `[rows, d]`.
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
