//! One product `C (+)= A·B (+ bias)` with its epilogue, in three steps: validate the views
//! ([`Product::new`]), plan which kernels compute it ([`Plan::choose`]), record them
//! ([`Plan::record`]).
use super::cpu_path::{self, cpu_op, packed_bytes, BEST_RB};
use super::families::{CpuOp, GemmParams};
use super::portable::{self, Kernels};
use super::product::Product;
use crate::error::Result;
use crate::gpu::{Commands, LinearPath};

/// Which kernels compute a product.
pub(super) enum Plan {
    /// A CPU-tuned kernel (dW after packing dYᵀ).
    Cpu(CpuOp),
    /// An empty output on the portable kernels: nothing to record.
    Empty,
    /// Portable kernels, with the product's parameters.
    Portable(GemmParams, Kernels),
}

impl Plan {
    /// The CPU-tuned kernels where the engine runs them and the views fit (dW's packed dYᵀ
    /// in one binding, checked for the best tier, whose blocks pad the most; else the
    /// portable kernel reads dY in place), else the portable ones.
    pub(super) fn choose(cmds: &Commands, p: &Product) -> Result<Plan> {
        let engine = cmds.engine();
        if engine.linear_path() != LinearPath::Portable {
            if let Some(op) = cpu_op(p) {
                if op != CpuOp::Dw || packed_bytes(p.m, p.k, BEST_RB) <= engine.max_binding() {
                    return Ok(Plan::Cpu(op));
                }
            }
        }
        if p.m == 0 || p.n == 0 {
            return Ok(Plan::Empty);
        }
        let params = p.gemm_params()?;
        let kernels = portable::choose(cmds, p, &params);
        Ok(Plan::Portable(params, kernels))
    }

    /// Records the planned kernels into `cmds`.
    pub(super) fn record(self, cmds: &mut Commands, p: &Product) -> Result<()> {
        match self {
            Plan::Cpu(op) => cpu_path::record(cmds, op, p),
            Plan::Empty => Ok(()),
            Plan::Portable(params, kernels) => portable::record(cmds, p, params, kernels),
        }
    }
}
