//! Where a backward puts a gradient: [`GradOut`], one type for every op's backward and for
//! the tape's slots. A gradient that several ops feed is written by the first and added to
//! by the rest; the mode says which, so no op needs to know its place in the walk. A kernel that
//! can only overwrite its output goes through [`crate::ops::activation::deposit`].
use crate::tensor::TensorView;

/// Whether a backward writes its gradient or adds it to what the output holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GradMode {
    /// The output holds nothing yet: overwrite it.
    Write,
    /// The output holds another op's contribution: add to it.
    Accumulate,
}

/// A gradient's destination: a view and whether to write or add into it.
#[derive(Clone, Debug)]
pub struct GradOut {
    /// The gradient's elements.
    pub view: TensorView,
    /// Write or accumulate.
    pub mode: GradMode,
}

impl GradOut {
    /// Overwrites `view`.
    pub fn write(view: TensorView) -> GradOut {
        GradOut { view, mode: GradMode::Write }
    }
    /// Adds into `view`.
    pub fn accumulate(view: TensorView) -> GradOut {
        GradOut { view, mode: GradMode::Accumulate }
    }
    /// Whether the backward adds rather than writes.
    pub fn accumulates(&self) -> bool {
        self.mode == GradMode::Accumulate
    }
}
