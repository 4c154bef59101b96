//! The factorised first layer (docs/spec.md §3), fused: with `W = [W_a | W_b]` (`[H, 2D]`),
//! `y[r] = W_a f_a + W_b f_b + b` for the cameras (a, b) of each row, computed as per-camera
//! projections `[A | B] = F [W_a; W_b]ᵀ` gathered per row — equal to
//! `linear(pair_gather(f))`, with Σn instead of 2P products. No kernels of its own: dense
//! layers (`linear`) and the gather-add and its scatter (`pair_gather`).
use super::linear::{self, WeightView};
use super::pair_gather::{self, PairIndex};
use super::View;
use crate::error::{Error, Result};
use crate::gpu::pool::GpuBuffer;
use crate::gpu::{Binding, Commands};
use std::sync::Arc;

/// The layer's weight `w` (`[H, 2D]`) and bias (`[H]` at element `bias_off`) inside a flat
/// parameter buffer.
#[derive(Clone, Copy, Debug)]
pub struct EmbedWeight {
    pub w: WeightView,
    pub bias_off: usize,
}

/// The two `[H, D]` halves `[W_a | W_b]` of a `[H, 2D]` weight, as strided views.
fn halves(w: WeightView) -> [WeightView; 2] {
    let d = w.inp / 2;
    [
        WeightView { off: w.off, out: w.out, inp: d, ld: w.ld },
        WeightView { off: w.off + d, out: w.out, inp: d, ld: w.ld },
    ]
}

fn check(p: &EmbedWeight, d: usize) -> Result<()> {
    if p.w.inp != 2 * d {
        return Err(Error::shape("pair_embed input columns", p.w.inp, 2 * d));
    }
    Ok(())
}

/// Forward: `f: [cams, d]` row-major, `y: [ix.rows, H]` (`H = p.w.out`).
pub fn forward(
    cmds: &mut Commands,
    ix: &PairIndex,
    f: &Arc<GpuBuffer>,
    d: usize,
    params: &Arc<GpuBuffer>,
    p: EmbedWeight,
    y: &Binding,
) -> Result<()> {
    forward_act(cmds, ix, f, d, params, p, y, None)
}

/// [`forward`], with `slope` given followed by the leaky ReLU in the gather-add's epilogue:
/// `y = lrelu(embed(x))`. Its derivative is applied where the gradient w.r.t. `y` is
/// produced (the dX of the dense layer reading `y`), so [`backward`] takes `dy` w.r.t. the
/// activation's input either way.
#[allow(clippy::too_many_arguments)]
pub fn forward_act(
    cmds: &mut Commands,
    ix: &PairIndex,
    f: &Arc<GpuBuffer>,
    d: usize,
    params: &Arc<GpuBuffer>,
    p: EmbedWeight,
    y: &Binding,
    slope: Option<f32>,
) -> Result<()> {
    check(&p, d)?;
    let (cams, h) = (ix.cameras, p.w.out);
    // [A | B] = F [W_a; W_b]ᵀ: [cams, 2H], a scratch buffer that lives until the submission.
    let ab = cmds.engine().storage((cams * 2 * h * 4) as u64)?;
    for (half, w) in halves(p.w).into_iter().enumerate() {
        let wt = View { buf: params.clone(), off: w.off, rs: 1, cs: w.ld };
        let c = View { buf: ab.clone(), off: half * h, rs: 2 * h, cs: 1 };
        linear::gemm(cmds, cams, h, d, &View::rows(f, 0, d), &wt, &c, None, false)?;
    }
    pair_gather::gather_add_act(
        cmds,
        ix,
        &Binding::whole(&ab),
        h,
        &Binding::whole(params),
        p.bias_off,
        y,
        slope,
    )
}

/// Backward of [`forward`] for `dy: [ix.rows, H]`: `dW += [dAᵀ F | dBᵀ F]` and `db += Σ dy`
/// into `grads`, and `dF (+)= dA W_a + dB W_b` into `df` if given (`(buffer, accumulate)`),
/// where `dA`, `dB` are the per-camera sums of the rows' gradients.
#[allow(clippy::too_many_arguments)]
pub fn backward(
    cmds: &mut Commands,
    ix: &PairIndex,
    f: &Arc<GpuBuffer>,
    d: usize,
    dy: &Arc<GpuBuffer>,
    params: &Arc<GpuBuffer>,
    grads: &Arc<GpuBuffer>,
    p: EmbedWeight,
    df: Option<(&Arc<GpuBuffer>, bool)>,
) -> Result<()> {
    check(&p, d)?;
    let (cams, h) = (ix.cameras, p.w.out);
    let dab = cmds.engine().storage((cams * 2 * h * 4) as u64)?;
    pair_gather::gather_add_backward(cmds, ix, &Binding::whole(dy), h, &Binding::whole(&dab))?;
    linear::col_sum(cmds, &View::rows(dy, 0, h), ix.rows, h, grads, p.bias_off, true)?;
    let halves = halves(p.w);
    for (half, w) in halves.iter().enumerate() {
        // dW_a = dAᵀ F, dW_b = dBᵀ F, written in place into [dW_a | dW_b].
        let dt = View { buf: dab.clone(), off: half * h, rs: 1, cs: 2 * h };
        let dw = View { buf: grads.clone(), off: w.off, rs: w.ld, cs: 1 };
        linear::gemm(cmds, h, d, cams, &dt, &View::rows(f, 0, d), &dw, None, true)?;
    }
    if let Some((df, acc)) = df {
        // dF = dA W_a + dB W_b.
        for (half, w) in halves.iter().enumerate() {
            let da = View { buf: dab.clone(), off: half * h, rs: 2 * h, cs: 1 };
            let wv = View { buf: params.clone(), off: w.off, rs: w.ld, cs: 1 };
            linear::gemm(cmds, cams, d, h, &da, &wv, &View::rows(df, 0, d), None, acc || half == 1)?;
        }
    }
    Ok(())
}
