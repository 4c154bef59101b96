//! The factorised first layer (docs/spec.md §3), fused: with `W = [W_a | W_b]` (`[H, 2D]`),
//! `y[r] = W_a f_a + W_b f_b + b` for the cameras (a, b) of each row, computed as per-camera
//! projections `[A | B] = F [W_a; W_b]ᵀ` gathered per row — equal to
//! `linear(pair_gather(f))`, with Σn instead of 2P products. No kernels of its own: dense
//! layers (`linear`) and the gather-add and its scatter (`pair_gather`).
use super::linear;
use super::pair_gather::{self, PairIndex};
use crate::error::{Error, Result};
use crate::gpu::Commands;
use crate::grad_out::GradOut;
use crate::tensor::{Linear, Param, TensorView};

/// The two `[H, D]` halves `[W_a | W_b]` of a `[H, 2D]` weight.
fn halves(w: &TensorView) -> [TensorView; 2] {
    let d = w.cols() / 2;
    [w.columns(0, d), w.columns(d, d)]
}

/// Checks `f` `[ix.cameras, d]` dense and the layer's weight `[H, 2d]` with a bias `[1, H]`;
/// returns the bias.
fn check<'a>(ix: &PairIndex, f: &TensorView, layer: &'a Linear) -> Result<&'a TensorView> {
    let d = f.cols();
    if layer.in_features() != 2 * d {
        return Err(Error::shape("pair_embed input columns", layer.in_features(), 2 * d));
    }
    if f.rows() != ix.cameras {
        return Err(Error::shape("pair_embed feature rows (cameras)", ix.cameras, f.rows()));
    }
    f.dense_binding("pair_embed")?;
    layer
        .bias
        .as_ref()
        .ok_or_else(|| Error::Layout { op: "pair_embed".into(), msg: "the layer needs a bias".into() })
}

/// Forward: `f: [cams, d]` dense, `y: [ix.rows, H]` dense (`H` the layer's outputs).
pub fn forward(
    cmds: &mut Commands,
    ix: &PairIndex,
    f: &TensorView,
    layer: &Linear,
    y: &TensorView,
) -> Result<()> {
    forward_act(cmds, ix, f, layer, y, None)
}

/// [`forward`], with `slope` given followed by the leaky ReLU in the gather-add's epilogue:
/// `y = lrelu(embed(x))`. Its derivative is applied where the gradient w.r.t. `y` is
/// produced (the dX of the dense layer reading `y`), so [`backward`] takes `dy` w.r.t. the
/// activation's input either way.
pub fn forward_act(
    cmds: &mut Commands,
    ix: &PairIndex,
    f: &TensorView,
    layer: &Linear,
    y: &TensorView,
    slope: Option<f32>,
) -> Result<()> {
    let bias = check(ix, f, layer)?;
    let (cams, h) = (ix.cameras, layer.out_features());
    y.expect_shape("pair_embed output", ix.rows, h)?;
    // [A | B] = F [W_a; W_b]ᵀ: [cams, 2H], a scratch buffer that lives until the submission.
    let ab = cmds.engine().storage((cams * 2 * h * 4) as u64)?;
    let abv = TensorView::row_major(&ab, 0, cams, 2 * h);
    for (half, w) in halves(&layer.weight).iter().enumerate() {
        linear::gemm(cmds, f, &w.t(), &abv.columns(half * h, h), None, false)?;
    }
    pair_gather::gather_add_act(cmds, ix, &abv, bias, y, slope)
}

/// Backward of [`forward`] for `dy: [ix.rows, H]`: `dW += [dAᵀ F | dBᵀ F]` and `db += Σ dy`
/// into `layer.grads`, and `dF (+)= dA W_a + dB W_b` into `df` if given (written or added as its mode says),
/// where `dA`, `dB` are the per-camera sums of the rows' gradients.
pub fn backward(
    cmds: &mut Commands,
    ix: &PairIndex,
    f: &TensorView,
    dy: &TensorView,
    layer: &Param<Linear>,
    df: Option<&GradOut>,
) -> Result<()> {
    check(ix, f, &layer.values)?;
    let db = check(ix, f, &layer.grads)?;
    let (cams, h) = (ix.cameras, layer.values.out_features());
    dy.expect_shape("pair_embed output gradient", ix.rows, h)?;
    let dab = cmds.engine().storage((cams * 2 * h * 4) as u64)?;
    let dabv = TensorView::row_major(&dab, 0, cams, 2 * h);
    pair_gather::gather_add_backward(cmds, ix, dy, &dabv)?;
    linear::col_sum(cmds, dy, &GradOut::accumulate(db.clone()))?;
    for (half, dw) in halves(&layer.grads.weight).iter().enumerate() {
        // dW_a = dAᵀ F, dW_b = dBᵀ F, written in place into [dW_a | dW_b].
        linear::gemm(cmds, &dabv.columns(half * h, h).t(), f, dw, None, true)?;
    }
    if let Some(df) = df {
        // dF = dA W_a + dB W_b.
        for (half, w) in halves(&layer.values.weight).iter().enumerate() {
            linear::gemm(cmds, &dabv.columns(half * h, h), w, &df.view, None, df.accumulates() || half == 1)?;
        }
    }
    Ok(())
}
