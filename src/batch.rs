//! The layout of a ragged batch (docs/spec.md §1): CSR offsets over cameras, the official pair order,
//! and how many loss rows each sequence contributes for a representation.
//! Shared by the geometry (targets) and the GPU side (pair gather), so both agree by construction.
use crate::error::{Error, Result};
use std::fmt;
use std::str::FromStr;

/// Which pairwise translation the head regresses (docs/spec.md §2–§3).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum Repr {
    /// Two rows per pair: the optical-axes meeting point in camera i's and j's frames.
    #[serde(rename = "pair-t")]
    PairT,
    /// One row per pair: t_ij with x_cj = R_ij x_ci + t_ij.
    #[serde(rename = "relative-t")]
    RelativeT,
}

impl Repr {
    /// Loss rows per unordered pair.
    pub fn rows_per_pair(self) -> usize {
        match self {
            Repr::PairT => 2,
            Repr::RelativeT => 1,
        }
    }
    /// Added to the z component of the decode's prediction: the + e3 of pair-t
    /// (docs/spec.md §3), none for relative-t.
    pub fn z_offset(self) -> f32 {
        match self {
            Repr::PairT => 1.0,
            Repr::RelativeT => 0.0,
        }
    }
    /// The name used on the command line and in files: `relative-t` or `pair-t`.
    pub fn as_str(self) -> &'static str {
        match self {
            Repr::PairT => "pair-t",
            Repr::RelativeT => "relative-t",
        }
    }
}

impl fmt::Display for Repr {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Repr {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "pair-t" => Ok(Repr::PairT),
            "relative-t" => Ok(Repr::RelativeT),
            other => Err(Error::InvalidInput(format!(
                "unknown representation {other:?} (expected \"pair-t\" or \"relative-t\")"
            ))),
        }
    }
}

/// Number of unordered pairs of n cameras, C(n, 2).
pub fn num_pairs(n: usize) -> usize {
    n * n.saturating_sub(1) / 2
}

/// The official pair order: `for j in 1..n { for i in 0..j { (i, j) } }`.
/// The first C(m, 2) pairs are exactly the pairs of the first m cameras.
pub fn pairs(n: usize) -> impl Iterator<Item = (usize, usize)> {
    (1..n).flat_map(|j| (0..j).map(move |i| (i, j)))
}

/// Validated CSR offsets of a ragged batch: sequence s owns cameras `offsets[s]..offsets[s+1]`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct BatchLayout {
    offsets: Vec<usize>,
}

impl BatchLayout {
    /// Checks that offsets start at 0, increase by at least 2 (n ≥ 2) and end at `num_cameras`.
    pub fn new(offsets: &[usize], num_cameras: usize) -> Result<Self> {
        if offsets.len() < 2 {
            return Err(Error::InvalidInput(format!(
                "empty batch: offsets must hold B+1 ≥ 2 entries, got {}",
                offsets.len()
            )));
        }
        if offsets[0] != 0 {
            return Err(Error::InvalidInput(format!("offsets must start at 0, got {}", offsets[0])));
        }
        for (s, w) in offsets.windows(2).enumerate() {
            if w[1] <= w[0] {
                return Err(Error::InvalidInput(format!(
                    "offsets must increase: offsets[{}] = {} ≥ offsets[{}] = {}",
                    s,
                    w[0],
                    s + 1,
                    w[1]
                )));
            }
            if w[1] - w[0] < 2 {
                return Err(Error::InvalidInput(format!(
                    "sequence {s} has n = {} cameras; T-Graph needs n ≥ 2",
                    w[1] - w[0]
                )));
            }
        }
        let last = offsets[offsets.len() - 1];
        if last != num_cameras {
            return Err(Error::InvalidInput(format!(
                "offsets end at {last} but there are {num_cameras} camera rows"
            )));
        }
        Ok(BatchLayout { offsets: offsets.to_vec() })
    }

    /// Same as [`BatchLayout::new`] for offsets stored as i64 (the safetensors layout).
    pub fn from_i64(offsets: &[i64], num_cameras: usize) -> Result<Self> {
        let mut v = Vec::with_capacity(offsets.len());
        for (k, &o) in offsets.iter().enumerate() {
            if o < 0 {
                return Err(Error::InvalidInput(format!("offsets[{k}] = {o} is negative")));
            }
            v.push(o as usize);
        }
        Self::new(&v, num_cameras)
    }

    /// A batch of `b` sequences of `n` cameras each.
    pub fn uniform(b: usize, n: usize) -> Result<Self> {
        let offsets: Vec<usize> = (0..=b).map(|s| s * n).collect();
        Self::new(&offsets, b * n)
    }

    /// Where each sequence starts, with the total camera count last (`B + 1` entries).
    pub fn offsets(&self) -> &[usize] {
        &self.offsets
    }
    /// Sequences in the batch (B).
    pub fn num_sequences(&self) -> usize {
        self.offsets.len() - 1
    }
    /// Cameras in the batch (N, over all sequences).
    pub fn num_cameras(&self) -> usize {
        self.offsets[self.offsets.len() - 1]
    }
    /// Number of cameras of sequence s.
    pub fn n(&self, s: usize) -> usize {
        self.offsets[s + 1] - self.offsets[s]
    }
    /// Camera rows of sequence s.
    pub fn cameras(&self, s: usize) -> std::ops::Range<usize> {
        self.offsets[s]..self.offsets[s + 1]
    }
    /// Total unordered pairs Σ C(n_s, 2).
    pub fn num_pairs(&self) -> usize {
        (0..self.num_sequences()).map(|s| num_pairs(self.n(s))).sum()
    }
    /// Total loss rows R for a representation.
    pub fn num_rows(&self, repr: Repr) -> usize {
        self.num_pairs() * repr.rows_per_pair()
    }
    /// CSR offsets over loss rows, `[B+1]`.
    pub fn row_offsets(&self, repr: Repr) -> Vec<usize> {
        let mut out = Vec::with_capacity(self.offsets.len());
        let mut acc = 0;
        out.push(0);
        for s in 0..self.num_sequences() {
            acc += num_pairs(self.n(s)) * repr.rows_per_pair();
            out.push(acc);
        }
        out
    }
    /// The paper's k scaling (k1 = n / 2C(n,2) for pair-t, k2 = n / C(n,2) for relative-t).
    pub fn k(&self, s: usize, repr: Repr) -> f64 {
        let n = self.n(s);
        n as f64 / (num_pairs(n) * repr.rows_per_pair()) as f64
    }
    /// Global camera indices (a, b) of every loss row, in the order of docs/spec.md §2:
    /// relative-t row p = (i, j); pair-t rows 2p = (i, j) → t_ki, 2p+1 = (j, i) → t_kj.
    pub fn row_cameras(&self, repr: Repr) -> Vec<(usize, usize)> {
        let mut rows = Vec::with_capacity(self.num_rows(repr));
        for s in 0..self.num_sequences() {
            let o = self.offsets[s];
            for (i, j) in pairs(self.n(s)) {
                rows.push((o + i, o + j));
                if repr == Repr::PairT {
                    rows.push((o + j, o + i));
                }
            }
        }
        rows
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pair_order_is_official() {
        let p: Vec<_> = pairs(4).collect();
        assert_eq!(p, vec![(0, 1), (0, 2), (1, 2), (0, 3), (1, 3), (2, 3)]);
        assert_eq!(pairs(5).count(), num_pairs(5));
    }

    #[test]
    fn layout_rejects_bad_offsets() {
        assert!(BatchLayout::new(&[0], 0).is_err());
        assert!(BatchLayout::new(&[1, 3], 3).is_err());
        assert!(BatchLayout::new(&[0, 1], 1).is_err());
        assert!(BatchLayout::new(&[0, 3, 3], 3).is_err());
        assert!(BatchLayout::new(&[0, 3, 5], 6).is_err());
        let l = BatchLayout::new(&[0, 3, 5], 5).unwrap();
        assert_eq!(l.num_pairs(), 4);
        assert_eq!(l.row_offsets(Repr::PairT), vec![0, 6, 8]);
        assert_eq!(l.row_cameras(Repr::PairT)[..4], [(0, 1), (1, 0), (0, 2), (2, 0)]);
        assert_eq!(l.row_cameras(Repr::RelativeT)[3], (3, 4));
    }
}
