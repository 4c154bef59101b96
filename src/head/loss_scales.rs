//! The T-Graph loss's policy: how the per-element errors of a sequence reduce (`mean`, the
//! official code's; `sum`, the paper's equation) and the per-sequence scale `k_s = n_s / r_s`
//! of the paper. The L1 kernels only apply the scales they are given (`ops::l1_loss`).
use crate::batch::{BatchLayout, Repr};
use crate::error::{Error, Result};
use std::fmt;
use std::str::FromStr;

/// How per-element errors become the loss (docs/spec.md §4).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Reduction {
    /// `(1/B) Σ_s k_s · Σ |·| / (3 r_s)`: the official code's mean for uniform n.
    #[default]
    Mean,
    /// `Σ_s k_s · Σ |·|`: the paper's equation.
    Sum,
}

impl Reduction {
    /// The name used in configurations and files: `mean` or `sum`.
    pub fn as_str(self) -> &'static str {
        match self {
            Reduction::Mean => "mean",
            Reduction::Sum => "sum",
        }
    }
}

impl fmt::Display for Reduction {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Reduction {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "mean" => Ok(Reduction::Mean),
            "sum" => Ok(Reduction::Sum),
            o => Err(Error::InvalidInput(format!("unknown reduction {o:?} (expected \"mean\" or \"sum\")"))),
        }
    }
}

/// Per-sequence multipliers of the T-Graph loss: `k_s / (3 r_s B)` (mean) or `k_s` (sum),
/// with `k_s = n_s / r_s`.
pub fn tgraph_scales(layout: &BatchLayout, repr: Repr, reduction: Reduction) -> Vec<f64> {
    let b = layout.num_sequences() as f64;
    (0..layout.num_sequences())
        .map(|s| {
            let k = layout.k(s, repr);
            let r = (crate::batch::num_pairs(layout.n(s)) * repr.rows_per_pair()) as f64;
            match reduction {
                Reduction::Mean => k / (3.0 * r * b),
                Reduction::Sum => k,
            }
        })
        .collect()
}
