//! The PyTorch fixture checks of tgraph as library code, so that the native test suites and a
//! browser page (wasm32, WebGPU) run the same comparisons with the same tolerances on whatever
//! engine they hold.
//!
//! Two kinds of fixture live in `tests/fixtures/` (written by the scripts there):
//!
//! * op fixtures ([`OP_FIXTURES`], `NAME.op.safetensors`): one op family against PyTorch —
//!   the dense layer (plain and with the leaky ReLU after it), the leaky ReLU, AdamW, the
//!   T-Graph L1 loss, LayerNorm and ragged attention — checked by [`op_fixture`];
//! * parity fixtures ([`PARITY_FIXTURES`], `NAME.in.safetensors` and
//!   `NAME.expected.safetensors`): a whole training run of the head replayed
//!   ([`replay::ReplayInput`]) and compared with PyTorch's, checked by [`parity_fixture`].
//!
//! Inputs are the files' bytes (the caller reads or fetches them), every wait on the GPU is a
//! future, and nothing here blocks, spawns a thread or touches a file system, so the crate
//! builds for `wasm32-unknown-unknown`. A check returns one [`Deviation`] per compared tensor
//! (ok or not) rather than asserting; a failing one names the fixture, the tensor and the
//! kernels (dispatch labels, `family::entry`) that produced it. An `Err` is a fixture that
//! cannot be read or run at all (bad bytes, unknown op, shapes that disagree, a GPU error).
//!
//! ```no_run
//! # async fn check(engine: &tgraph::Engine, bytes: &[u8]) -> tgraph::Result<()> {
//! let devs = tgraph_conformance::op_fixture(engine, "layer_norm_d20", bytes).await?;
//! for d in devs.iter().filter(|d| !d.ok()) {
//!     eprintln!("{d}");
//! }
//! # Ok(()) }
//! ```
use std::fmt;

mod ops;
pub mod replay;

pub use ops::op_fixture;
pub use replay::parity_fixture;

/// The op fixtures, `tests/fixtures/NAME.op.safetensors` ([`op_fixture`]).
pub const OP_FIXTURES: &[&str] = &[
    "adamw_5steps",
    "attention_long",
    "attention_mixed",
    "l1_loss_pair_t_mean",
    "l1_loss_relative_t_sum",
    "layer_norm_d20",
    "layer_norm_d7_eps",
    "leaky_relu_s0",
    "leaky_relu_s001",
    "linear_r17_i13_o7",
    "linear_r33_i40_o24_lrelu",
];

/// The parity fixtures, `tests/fixtures/NAME.in.safetensors` with
/// `NAME.expected.safetensors` ([`parity_fixture`]).
pub const PARITY_FIXTURES: &[&str] = &[
    "pair_t_mean_adamw",
    "pair_t_mean_masked",
    "pair_t_mean_uniform",
    "pair_t_sum_ragged",
    "relative_t_mean_betas",
    "relative_t_mean_slope",
    "relative_t_mean_uniform",
    "relative_t_sum_ragged",
];

/// Op fixtures: float32 on both sides, outputs and gradients to 1e-5 of each tensor's largest
/// magnitude (the fixture script checks its float32 run against float64 to 1e-6).
pub const OP_TOL: f64 = 1e-5;

/// Parity fixtures: the loss of every step, relative to its own magnitude.
pub const LOSS_TOL: f64 = 1e-5;

/// Parity fixtures: dL/dfeatures and the parameter gradients at step 0, relative to each
/// tensor's largest magnitude (sums over many pair rows, in another order than PyTorch's).
pub const GRAD_TOL: f64 = 1e-4;

/// Parity fixtures: the parameters after the last step, relative to each tensor's largest
/// magnitude.
pub const FINAL_TOL: f64 = 1e-5;

/// How far one computed tensor is from the fixture's.
#[derive(Clone, Debug, PartialEq)]
pub struct Deviation {
    /// The fixture (its name; for a parity fixture with the first layer it ran).
    pub fixture: String,
    /// The tensor compared, as the fixture names it (`grad.x`, `final.block1.0.weight`, …).
    pub tensor: String,
    /// The dispatch labels (`family::entry`, as `Commands::dispatch_labels` gives them) of the
    /// kernels that produced the tensor, in dispatch order, each once.
    pub kernels: Vec<String>,
    /// max |got − want| over max |want| for a tensor (the loss of a parity fixture: the
    /// largest relative error over the steps; a counter: the absolute difference); infinite
    /// when an output is not finite.
    pub err: f64,
    /// The largest `err` that passes.
    pub tol: f64,
}

impl Deviation {
    /// Whether the tensor passes: a finite error within the tolerance.
    pub fn ok(&self) -> bool {
        self.err.is_finite() && self.err <= self.tol
    }
}

impl fmt::Display for Deviation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}: ", self.fixture, self.tensor)?;
        if self.err.is_finite() {
            let cmp = if self.ok() { "≤" } else { ">" };
            write!(f, "error {:.3e} {cmp} tolerance {:.1e}", self.err, self.tol)?;
        } else {
            write!(f, "non-finite output (error {}, tolerance {:.1e})", self.err, self.tol)?;
        }
        if !self.kernels.is_empty() {
            write!(f, "; kernels: {}", self.kernels.join(", "))?;
        }
        Ok(())
    }
}

/// max |a − b| over max |b| (absolute when `b` is all zeros); infinite when any `a` is not
/// finite (a NaN never wins a max-fold, so it would otherwise read as no error at all).
pub fn rel_err(a: &[f32], b: &[f64]) -> f64 {
    if a.iter().any(|x| !x.is_finite()) {
        return f64::INFINITY;
    }
    let scale = b.iter().fold(0.0f64, |m, x| m.max(x.abs())).max(1e-30);
    a.iter().zip(b).fold(0.0f64, |m, (x, y)| m.max((*x as f64 - y).abs())) / scale
}

/// The deviations of one fixture, collected as its tensors are compared.
pub(crate) struct Report {
    fixture: String,
    out: Vec<Deviation>,
}

impl Report {
    pub(crate) fn new(fixture: impl Into<String>) -> Self {
        Report { fixture: fixture.into(), out: Vec::new() }
    }

    /// Compares `got` with `want` by [`rel_err`]; tensors of different lengths are an error.
    pub(crate) fn tensor(
        &mut self,
        tensor: impl Into<String>,
        got: &[f32],
        want: &[f64],
        kernels: &[String],
        tol: f64,
    ) -> tgraph::Result<()> {
        let tensor = tensor.into();
        if got.len() != want.len() {
            return Err(tgraph::Error::shape(
                format!("{}: {tensor}", self.fixture),
                format!("{} values (the fixture's)", want.len()),
                got.len(),
            ));
        }
        self.push(tensor, rel_err(got, want), kernels, tol);
        Ok(())
    }

    /// Records a deviation measured otherwise.
    pub(crate) fn push(&mut self, tensor: impl Into<String>, err: f64, kernels: &[String], tol: f64) {
        self.out.push(Deviation {
            fixture: self.fixture.clone(),
            tensor: tensor.into(),
            kernels: dedup(kernels),
            err,
            tol,
        });
    }

    pub(crate) fn finish(self) -> Vec<Deviation> {
        self.out
    }
}

/// Each label once, in the order of its first dispatch.
fn dedup(labels: &[String]) -> Vec<String> {
    let mut out: Vec<String> = Vec::with_capacity(labels.len());
    for l in labels {
        if !out.contains(l) {
            out.push(l.clone());
        }
    }
    out
}

/// The labels of the dispatches `c` recorded from the `from`-th on.
pub(crate) fn labels_since(c: &tgraph::gpu::Commands, from: usize) -> Vec<String> {
    c.dispatch_labels()[from..].iter().map(|s| s.to_string()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The lists name exactly the fixtures committed in tests/fixtures.
    #[test]
    fn the_lists_are_the_committed_fixtures() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures");
        let mut ops = Vec::new();
        let mut parity = Vec::new();
        for entry in std::fs::read_dir(&dir).expect("tests/fixtures is readable").flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            if let Some(stem) = name.strip_suffix(".op.safetensors") {
                ops.push(stem.to_string());
            } else if let Some(stem) = name.strip_suffix(".in.safetensors") {
                assert!(
                    dir.join(format!("{stem}.expected.safetensors")).is_file(),
                    "{stem}: no expected file"
                );
                parity.push(stem.to_string());
            }
        }
        ops.sort();
        parity.sort();
        assert_eq!(ops, OP_FIXTURES);
        assert_eq!(parity, PARITY_FIXTURES);
    }

    #[test]
    fn a_deviation_names_fixture_tensor_and_kernels() {
        let mut r = Report::new("linear_r17_i13_o7");
        let k = ["linear::forward".to_string(), "linear::forward".to_string(), "activation::add".to_string()];
        r.tensor("y", &[1.0, 2.5], &[1.0, 2.0], &k, OP_TOL).unwrap();
        r.tensor("grad.x", &[f32::NAN], &[1.0], &[], OP_TOL).unwrap();
        r.tensor("grad.bias", &[1.0], &[1.0], &[], OP_TOL).unwrap();
        assert!(r.tensor("grad.weight", &[1.0], &[1.0, 2.0], &[], OP_TOL).is_err());
        let d = r.finish();
        assert!(!d[0].ok() && !d[1].ok() && d[2].ok());
        assert_eq!(d[0].kernels, ["linear::forward", "activation::add"]);
        assert_eq!(
            d[0].to_string(),
            "linear_r17_i13_o7: y: error 2.500e-1 > tolerance 1.0e-5; kernels: linear::forward, activation::add"
        );
        assert!(d[1].to_string().contains("non-finite"), "{}", d[1]);
    }
}
