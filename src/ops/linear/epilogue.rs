//! What a dense layer applies to each complete output element before storing it, and the
//! rules that say which product may carry which epilogue. The steps themselves — their flag,
//! the operand each reads at C's indices, the product that may carry it, their WGSL and their
//! order — are one table, `EPILOGUE_STEPS` in shaders/prelude.rs, which build.rs turns into
//! the kernels' WGSL and which this file reads for the CPU path's legality, the accumulation
//! rule and the reach of the side and aux bindings.
use super::families::{ACT, ADD_AUX, DUAL, GATE, RESIDUAL};
use super::{cs, layout_error, rs};
use crate::error::Result;
use crate::tensor::TensorView;
use std::sync::Arc;

/// The table build.rs generates the kernels' epilogues from (its generators are unused here).
#[allow(dead_code)]
#[path = "../../../shaders/prelude.rs"]
mod table;
pub(super) use table::{Applies as StepApplies, EpilogueStep, DUAL_STORE, EPILOGUE_STEPS, GEMM_FLAGS};

/// The bit of flag `name` in the kernels' `flags` (its index in the table of flags).
fn bit(name: &str) -> u32 {
    GEMM_FLAGS.iter().position(|(n, _)| *n == name).map_or(0, |k| 1 << k)
}

/// The epilogue steps whose flags are set in `flags`, in the kernels' order, the dual store
/// last.
pub(super) fn steps_of(flags: u32) -> impl Iterator<Item = &'static EpilogueStep> {
    EPILOGUE_STEPS.iter().chain(std::iter::once(&DUAL_STORE)).filter(move |s| flags & bit(s.flag) != 0)
}

/// The product that may carry the epilogue steps of `flags` (each epilogue's steps belong to
/// one product, which a unit test checks).
fn applies_of(flags: u32) -> Applies {
    let mut applies = Applies::Anywhere;
    for step in steps_of(flags) {
        applies = match step.applies {
            StepApplies::Forward => Applies::Forward,
            StepApplies::InputGrad => Applies::InputGrad,
        };
    }
    applies
}

/// Whether the steps of `flags` read an operand at C's indices through the side binding.
pub(super) fn reads_side(flags: u32) -> bool {
    steps_of(flags).any(|s| s.operand.in_side_binding())
}

/// Whether the steps of `flags` read or write the aux binding at C's indices.
pub(super) fn uses_aux(flags: u32) -> bool {
    steps_of(flags).any(|s| s.operand.in_aux_binding() || std::ptr::eq(s, &DUAL_STORE))
}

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

    /// Where the CPU-tuned kernels apply it: where its steps (the table's) may be carried.
    pub(super) fn applies(&self) -> Applies {
        applies_of(self.flag())
    }

    /// The residual, read through the side binding at C's indices.
    pub(super) fn residual(&self) -> Option<&TensorView> {
        match self {
            Epilogue::ResidualLeakyRelu { res, .. } => Some(res),
            _ => None,
        }
    }

    /// The gate, read through the side binding at C's indices.
    pub(super) fn gate(&self) -> Option<&TensorView> {
        match self {
            Epilogue::LeakyReluGrad { gate, .. } => Some(gate),
            _ => None,
        }
    }

    /// The view read through the side binding at C's indices (the residual or the gate), where
    /// one of its steps reads there.
    pub(super) fn side(&self) -> Option<&TensorView> {
        self.residual().or(self.gate())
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
        // Every step acts on the complete sum, which an accumulating product never holds.
        let accumulate = accumulate && steps_of(self.flag()).next().is_some();
        if let Some(res) = self.residual() {
            let bias_in_b = bias.is_none_or(|x| Arc::ptr_eq(&x.buffer, &b.buffer));
            if accumulate || !bias_in_b || !laid_out_like(res, c) {
                return Err(layout_error(
                    "a fused residual needs a fresh output, the bias in the weights' buffer, and a \
                     residual laid out like the output",
                ));
            }
        }
        if let Some(gate) = self.gate() {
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The table names flags that exist, each step once, and every epilogue's steps are carried
    /// by one product (the CPU path's legality reads that).
    #[test]
    fn the_epilogue_table_names_real_flags_and_one_product_per_epilogue() {
        let mut seen = 0;
        for step in EPILOGUE_STEPS.iter().chain(std::iter::once(&DUAL_STORE)) {
            let b = bit(step.flag);
            assert!(b != 0, "{} is not a flag", step.flag);
            assert!(seen & b == 0, "{} appears twice", step.flag);
            seen |= b;
        }
        // The flags of each epilogue (`Epilogue::flag`) and the product that carries it.
        let cases = [
            (0, Applies::Anywhere),
            (ACT, Applies::Forward),
            (RESIDUAL | ACT, Applies::Forward),
            (DUAL, Applies::Forward),
            (GATE, Applies::InputGrad),
            (GATE | ADD_AUX, Applies::InputGrad),
        ];
        for (flags, want) in cases {
            assert_eq!(applies_of(flags), want, "flags {flags:#b}");
            let steps: Vec<_> = steps_of(flags).map(|s| s.applies).collect();
            assert!(steps.windows(2).all(|w| w[0] == w[1]), "flags {flags:#b}: steps for two products");
        }
    }
}
