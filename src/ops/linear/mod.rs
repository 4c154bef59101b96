//! Dense layers: `Y = X Wᵀ + b` and its backward `dX = dY W`, `dW = dYᵀ X`, `db = Σ dY`,
//! all through one strided GEMM kernel (`shaders/linear.wgsl`) or the CPU-tuned kernels;
//! with a leaky ReLU fused into the forward's epilogue (`Y = lrelu(X Wᵀ + b)`) and its
//! derivative into the epilogue of the dX that feeds it (`dZ = (dY W) ⊙ lrelu'(Y)`); and the
//! residual block's last layer with its residual add and activation in the epilogue
//! (`Y = lrelu(X Wᵀ + b + R)`); a layer whose output feeds a residual and an activation
//! writes both (`H = X Wᵀ + b`, `A = lrelu(H)`), and the dX of the layer reading `A` adds the
//! residual's share of `H`'s gradient in its epilogue (`dH = (dY W) ⊙ lrelu'(A) + R`).
//!
//! This file is the API. A product is validated ([`product`]: the views, and the epilogue's
//! rules in [`epilogue`]), planned ([`plan`]: the CPU-tuned kernels of [`cpu_path`] where
//! the engine runs them and the views fit, else the portable kernels of [`portable`]), and
//! recorded. [`families`] holds the kernel families and their parameter blocks, [`reach`]
//! what each kernel can touch, [`col_sum`] the bias gradient.
mod col_sum;
mod cpu_path;
mod epilogue;
mod families;
mod plan;
mod portable;
mod product;
mod reach;

pub use col_sum::col_sum;
pub use epilogue::{ActGrad, Epilogue};
pub(crate) use families::{
    CPU_FAMILY, CPU_NOSG_FAMILY, FAMILY, TILED128_FAMILY, TILED128_VEC4_FAMILY, TILED_FAMILY,
    TILED_VEC4_FAMILY,
};
pub use portable::{PortableGemm, TILED_WORKGROUP_BYTES};

/// f64 references on row-major host matrices.
#[doc(hidden)] // the tests' f64 oracle, not part of the API
#[path = "reference.rs"]
pub mod cpu;

use crate::error::{Error, Result};
use crate::gpu::pool::GpuBuffer;
use crate::gpu::{Binding, Commands};
use crate::grad_out::GradOut;
use crate::tensor::{Linear, TensorView};
use plan::Plan;
use product::Product;
use std::sync::Arc;

/// The dense layer's layout errors (every file of the folder raises them).
fn layout_error(msg: impl Into<String>) -> Error {
    Error::Layout { op: "linear".into(), msg: msg.into() }
}

/// A view's row and column strides.
fn rs(v: &TensorView) -> usize {
    v.strides[0]
}
fn cs(v: &TensorView) -> usize {
    v.strides[1]
}

/// A binding of a whole buffer.
fn whole(buf: &Arc<GpuBuffer>) -> Binding {
    Binding::whole(buf)
}

/// `C[m, n] (+)= Σ_k A[m, k] B[k, n] (+ bias[n])` for A `[m, k]`, B `[k, n]`, a row-major
/// C `[m, n]` and a bias `[1, n]` (shapes checked). Runs the engine's dense-layer path: the
/// CPU-tuned kernels where the views allow, else the portable strided kernel.
pub fn gemm(
    cmds: &mut Commands,
    a: &TensorView,
    b: &TensorView,
    c: &TensorView,
    bias: Option<&TensorView>,
    accumulate: bool,
) -> Result<()> {
    gemm_with(cmds, a, b, c, bias, accumulate, &Epilogue::None)
}

/// [`gemm`] with an epilogue applied to each complete output element.
pub fn gemm_with(
    cmds: &mut Commands,
    a: &TensorView,
    b: &TensorView,
    c: &TensorView,
    bias: Option<&TensorView>,
    accumulate: bool,
    epi: &Epilogue,
) -> Result<()> {
    let product = Product::new((a, b, c), bias, accumulate, epi)?;
    let plan = Plan::choose(cmds, &product)?;
    plan.record(cmds, &product)
}

/// `Y = epi(X Wᵀ + b)` for `x: [rows, inp]`, `y: [rows, out]` and `layer`'s weight
/// `[out, inp]` and bias `[1, out]` (shapes checked). The epilogue is applied in the same
/// kernel: [`Epilogue::None`] the plain layer, [`Epilogue::LeakyRelu`] with its activation,
/// [`Epilogue::ResidualLeakyRelu`] the residual block's last layer (`lrelu(X Wᵀ + b + R)`,
/// `R` laid out like `y`), [`Epilogue::DualLeakyRelu`] a layer whose output feeds a residual
/// and an activation (`H` into `y`, `lrelu(H)` into the epilogue's view).
pub fn forward(
    cmds: &mut Commands,
    x: &TensorView,
    layer: &Linear,
    y: &TensorView,
    epi: &Epilogue,
) -> Result<()> {
    gemm_with(cmds, x, &layer.weight.t(), y, layer.bias.as_ref(), false, epi)
}

/// `dX (+)= dY W` for `dy: [rows, out]`, `dx: [rows, inp]`.
pub fn backward_input(cmds: &mut Commands, dy: &TensorView, layer: &Linear, dx: &GradOut) -> Result<()> {
    gemm(cmds, dy, &layer.weight, &dx.view, None, dx.accumulates())
}

/// `dZ = (dY W) ⊙ lrelu'(gate) (+ res)` for a layer whose input `act.gate` is a leaky ReLU's
/// output (slope ≥ 0): the gradient w.r.t. the activation's input, in the dX kernel's
/// epilogue, plus a gradient `act.res` that input already has (a residual's share), in
/// another buffer. `dz` is written (never accumulated); `gate` and `res` are laid out like it.
pub fn backward_input_act(
    cmds: &mut Commands,
    dy: &TensorView,
    layer: &Linear,
    dz: &TensorView,
    act: &ActGrad,
) -> Result<()> {
    let epi = Epilogue::LeakyReluGrad { slope: act.slope, gate: act.gate, res: act.res };
    gemm_with(cmds, dy, &layer.weight, dz, None, false, &epi)
}

/// `dW += dYᵀ X` into `grad.weight`, and `db += Σ_rows dY` into `grad.bias` if it has one
/// (`grad`: the layer's views on the gradients).
pub fn backward_weight(cmds: &mut Commands, dy: &TensorView, x: &TensorView, grad: &Linear) -> Result<()> {
    gemm(cmds, &dy.t(), x, &grad.weight, None, true)?;
    if let Some(db) = &grad.bias {
        col_sum(cmds, dy, &GradOut::accumulate(db.clone()))?;
    }
    Ok(())
}

// The flags with their WGSL names, for the prelude's test (src/ops/prelude.rs).
#[cfg(test)]
pub(crate) use families::GEMM_FLAGS;
