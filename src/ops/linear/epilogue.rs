//! What a dense layer applies to each complete output element before storing it, and the
//! rules that say which product may carry which epilogue: its flag bits, which operands it
//! reads or writes at C's indices, which CPU-tuned kernel applies it, and what it cannot be
//! combined with. The kernels apply the steps in the order of shaders/linear_common.wgsl's
//! `epilogue` (residual add, activation, derivative, added gradient; the dual store last).
use super::families::{ACT, ADD_AUX, DUAL, GATE, RESIDUAL};
use super::{cs, layout_error, rs};
use crate::error::Result;
use crate::tensor::TensorView;
use std::sync::Arc;

/// What the kernel applies to each complete output element before storing it.
#[derive(Clone, Copy, Debug)]
pub enum Epilogue<'a> {
    /// Store the product (plus bias) as it is.
    None,
    /// `y = v > 0 ? v : slope·v` (a forward layer with its activation).
    LeakyRelu(f32),
    /// `v · (g > 0 ? 1 : slope) (+ r)` with `g` the element of `gate` and `r` that of `res`
    /// at the output's position (both with C's offset and row stride, `res` in another
    /// buffer than C): the dX of a layer whose input is a leaky ReLU's output `g`, which for
    /// `slope ≥ 0` has the sign of the activation's input, so the derivative is exact; `res`
    /// is a gradient already there for the activation's input (from a residual). Not with
    /// accumulation or a bias. `(·) + r` is the accumulating backward's arithmetic, so results
    /// agree bitwise.
    LeakyReluGrad {
        /// The activation's negative slope.
        slope: f32,
        /// The activation's output, read for its sign.
        gate: &'a TensorView,
        /// A gradient to add after the derivative (a residual's share).
        res: Option<&'a TensorView>,
    },
    /// `y = v` into C and `lrelu(v)` into `act` (laid out like C, in another buffer): a layer
    /// whose output is read both as it is (a residual) and through its activation. Not with
    /// accumulation.
    DualLeakyRelu {
        /// The activation's negative slope.
        slope: f32,
        /// Where the activated copy goes.
        act: &'a TensorView,
    },
    /// `y = lrelu(v + r)` with `r` the element of `res` at the output's position (`res`
    /// has C's offset and row stride): the residual block's add and activation. Needs the
    /// bias in B's buffer (a forward's weights and bias in one parameter buffer); not with
    /// accumulation. `v + r` is the element-wise add's arithmetic, so results agree bitwise.
    ResidualLeakyRelu {
        /// The activation's negative slope.
        slope: f32,
        /// The residual to add before the activation.
        res: &'a TensorView,
    },
}

/// The derivative epilogue of a dX whose layer reads a leaky ReLU's output `gate` (see
/// [`Epilogue::LeakyReluGrad`]): `dZ = (dY W) ⊙ lrelu'(gate) (+ res)`.
#[derive(Clone, Copy, Debug)]
pub struct ActGrad<'a> {
    /// The leaky ReLU's slope (≥ 0: the derivative is read from the output's sign).
    pub slope: f32,
    /// The activation's output, laid out like dZ.
    pub gate: &'a TensorView,
    /// A gradient the activation's input already has (a residual's share), laid out like dZ.
    pub res: Option<&'a TensorView>,
}

/// The CPU-tuned kernel an epilogue needs (shaders/linear_cpu.rs writes the activation
/// steps into the forward and the derivative steps into dX only).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Applies {
    /// Any product.
    Anywhere,
    /// The forward (`CpuOp::Fwd`).
    Forward,
    /// The input gradient (`CpuOp::Dx`).
    InputGrad,
}

/// `x` has C's offset and row stride and is row-major: read or written at C's indices.
pub(super) fn laid_out_like(x: &TensorView, c: &TensorView) -> bool {
    x.offset == c.offset && rs(x) == rs(c) && cs(x) == 1
}

impl Epilogue<'_> {
    /// The kernels' flag bits for this epilogue (shaders/prelude.rs).
    pub(super) fn flag(&self) -> u32 {
        match self {
            Epilogue::None => 0,
            Epilogue::LeakyRelu(_) => ACT,
            Epilogue::LeakyReluGrad { res: None, .. } => GATE,
            Epilogue::LeakyReluGrad { res: Some(_), .. } => GATE | ADD_AUX,
            Epilogue::ResidualLeakyRelu { .. } => RESIDUAL | ACT,
            Epilogue::DualLeakyRelu { .. } => DUAL,
        }
    }

    pub(super) fn slope(&self) -> f32 {
        match self {
            Epilogue::None => 0.0,
            Epilogue::LeakyRelu(s)
            | Epilogue::LeakyReluGrad { slope: s, .. }
            | Epilogue::ResidualLeakyRelu { slope: s, .. }
            | Epilogue::DualLeakyRelu { slope: s, .. } => *s,
        }
    }

    /// Where the CPU-tuned kernels apply it.
    pub(super) fn applies(&self) -> Applies {
        match self {
            Epilogue::None => Applies::Anywhere,
            Epilogue::LeakyRelu(_) | Epilogue::ResidualLeakyRelu { .. } | Epilogue::DualLeakyRelu { .. } => {
                Applies::Forward
            }
            Epilogue::LeakyReluGrad { .. } => Applies::InputGrad,
        }
    }

    /// The view read through the bias binding at C's indices: the residual or the gate.
    pub(super) fn side(&self) -> Option<&TensorView> {
        match self {
            Epilogue::ResidualLeakyRelu { res, .. } => Some(res),
            Epilogue::LeakyReluGrad { gate, .. } => Some(gate),
            _ => None,
        }
    }

    /// What the aux binding holds: the second output or the added gradient (else C again,
    /// unused).
    pub(super) fn aux(&self) -> Option<&TensorView> {
        match self {
            Epilogue::LeakyReluGrad { res, .. } => *res,
            Epilogue::DualLeakyRelu { act, .. } => Some(act),
            _ => None,
        }
    }

    /// Checks the epilogue's operands against the product `C (+)= A·B (+ bias)` it ends:
    /// each has C's shape; what it reads or writes at C's indices is laid out like C; it
    /// writes a fresh C; a residual's bias comes through B; a derivative has no bias; a second
    /// output or an added gradient is another buffer than C (the CPU kernels hold partial
    /// sums in C while the aux binding is read or written).
    pub(super) fn check(
        &self,
        b: &TensorView,
        c: &TensorView,
        bias: Option<&TensorView>,
        accumulate: bool,
    ) -> Result<()> {
        let (m, n) = (c.rows(), c.cols());
        for x in [self.side(), self.aux()].into_iter().flatten() {
            x.expect_shape("epilogue operand (C's shape)", m, n)?;
        }
        if let Epilogue::ResidualLeakyRelu { res, .. } = self {
            let bias_in_b = bias.is_none_or(|x| Arc::ptr_eq(&x.buffer, &b.buffer));
            if accumulate || !bias_in_b || !laid_out_like(res, c) {
                return Err(layout_error(
                    "a fused residual needs a fresh output, the bias in the weights' buffer, and a \
                     residual laid out like the output",
                ));
            }
        }
        if let Epilogue::LeakyReluGrad { gate, .. } = self {
            if accumulate || bias.is_some() || !laid_out_like(gate, c) {
                return Err(layout_error(
                    "a fused activation derivative needs a fresh output without a bias, and a gate \
                     laid out like it",
                ));
            }
        }
        if let Some(x) = self.aux() {
            if accumulate || !laid_out_like(x, c) || Arc::ptr_eq(&x.buffer, &c.buffer) {
                return Err(layout_error(
                    "a second output or an added gradient needs a fresh output and another buffer \
                     laid out like it",
                ));
            }
        }
        Ok(())
    }
}
