//! Seeded sampling of sparse-view sequences (sets of n frame indices) from a rig.
//!
//! Unordered rigs: n distinct frames drawn uniformly. Trajectories: n frames that are also
//! pairwise at least `min_gap` frames apart, because neighbouring frames of a 100 Hz
//! trajectory are nearly the same camera and a sequence of them has vanishing baselines
//! (TUM fr1/xyz moves ~1 cm per 10 frames). The default gap of 100 frames is 1 s at TUM's
//! 100 Hz, where the rig README measures a median axis angle of ~7°.
//!
//! Everything is reproducible: one `ChaCha8Rng::seed_from_u64(seed)` drives the whole draw.
use super::rigs::{Rig, RigKind};
use crate::error::{Error, Result};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::ops::RangeInclusive;

/// Default minimum frame gap inside a trajectory sequence (1 s at 100 Hz).
pub const DEFAULT_MIN_GAP: usize = 100;

/// Sampling options.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SampleOptions {
    /// Minimum index distance between any two frames of a sequence drawn from a
    /// [`RigKind::Trajectory`] rig (ignored for unordered rigs). `None` = [`DEFAULT_MIN_GAP`].
    pub min_gap: Option<usize>,
    /// Attempts per sequence before giving up on a gap constraint that is too tight.
    pub max_tries: usize,
}

impl Default for SampleOptions {
    fn default() -> Self {
        SampleOptions { min_gap: None, max_tries: 64 }
    }
}

impl SampleOptions {
    /// The gap that applies to a rig of this kind (1 = no constraint).
    pub fn effective_gap(&self, kind: RigKind) -> usize {
        match kind {
            RigKind::Unordered => 1,
            RigKind::Trajectory => self.min_gap.unwrap_or(DEFAULT_MIN_GAP).max(1),
        }
    }
}

/// Draws `count` sequences of n ∈ `n` frames (n uniform in the range) from the whole rig.
/// Frame indices are in draw order (random), not sorted.
pub fn sample_sequences(
    rig: &Rig,
    n: RangeInclusive<usize>,
    count: usize,
    seed: u64,
    opts: &SampleOptions,
) -> Result<Vec<Vec<usize>>> {
    let frames: Vec<usize> = (0..rig.len()).collect();
    sample_sequences_from(rig, &frames, n, count, seed, opts)
}

/// Like [`sample_sequences`] but only from the given frames (e.g. the train or the test
/// part of a [`split_frames`]). The gap is measured in rig frame indices.
pub fn sample_sequences_from(
    rig: &Rig,
    frames: &[usize],
    n: RangeInclusive<usize>,
    count: usize,
    seed: u64,
    opts: &SampleOptions,
) -> Result<Vec<Vec<usize>>> {
    let (n_lo, n_hi) = (*n.start(), *n.end());
    if n_lo < 2 || n_lo > n_hi {
        return Err(Error::InvalidInput(format!(
            "sequence length range {n_lo}..={n_hi} is invalid: T-Graph needs 2 ≤ n_min ≤ n_max"
        )));
    }
    if let Some(&f) = frames.iter().find(|&&f| f >= rig.len()) {
        return Err(Error::InvalidInput(format!(
            "frame {f} is out of range: the rig has {} frames",
            rig.len()
        )));
    }
    let mut pool = frames.to_vec();
    pool.sort_unstable();
    pool.dedup();
    let gap = opts.effective_gap(rig.kind);
    let capacity = max_spaced(&pool, gap);
    if capacity < n_hi {
        return Err(Error::InvalidInput(format!(
            "cannot draw {n_hi} frames from {} available frames{}; at most {capacity} fit",
            pool.len(),
            if gap > 1 { format!(" at least {gap} frames apart (lower --min-gap)") } else { String::new() }
        )));
    }

    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::with_capacity(count);
    for _ in 0..count {
        let n = rng.random_range(n_lo..=n_hi);
        out.push(draw_one(&pool, n, gap, opts.max_tries.max(1), &mut rng)?);
    }
    Ok(out)
}

/// The most frames of a sorted pool that can be pairwise ≥ gap apart (greedy is optimal on
/// a line).
fn max_spaced(pool: &[usize], gap: usize) -> usize {
    let mut count = 0;
    let mut last: Option<usize> = None;
    for &f in pool {
        if last.is_none_or(|l| f - l >= gap) {
            count += 1;
            last = Some(f);
        }
    }
    count
}

fn draw_one(pool: &[usize], n: usize, gap: usize, tries: usize, rng: &mut ChaCha8Rng) -> Result<Vec<usize>> {
    if gap <= 1 {
        let picked = rand::seq::index::sample(rng, pool.len(), n);
        return Ok(picked.into_iter().map(|k| pool[k]).collect());
    }
    // Rejection-free in the common case: visit the pool in random order and keep each frame
    // that respects the gap to those kept so far. Tight constraints may stall; retry.
    for _ in 0..tries {
        let mut order = pool.to_vec();
        order.shuffle(rng);
        let mut kept: Vec<usize> = Vec::with_capacity(n);
        for f in order {
            if kept.iter().all(|&k| f.abs_diff(k) >= gap) {
                kept.push(f);
                if kept.len() == n {
                    return Ok(kept);
                }
            }
        }
    }
    // Guaranteed to exist (capacity was checked): fall back to a random shift of the
    // greedy spaced set, still seeded.
    let mut spaced = Vec::new();
    for &f in pool {
        if spaced.last().is_none_or(|&l: &usize| f - l >= gap) {
            spaced.push(f);
        }
    }
    let start = rng.random_range(0..=spaced.len() - n);
    let mut seq = spaced[start..start + n].to_vec();
    seq.shuffle(rng);
    Ok(seq)
}

/// Splits a rig's frames into disjoint (train, test) sets with about `test_fraction` of the
/// frames in test, seeded.
///
/// Unordered rigs are split frame by frame. Trajectories are cut into blocks of
/// `block` consecutive frames (so near-duplicate neighbours never straddle the split more
/// than at block borders), and whole blocks are assigned.
pub fn split_frames(
    rig: &Rig,
    test_fraction: f64,
    block: usize,
    seed: u64,
) -> Result<(Vec<usize>, Vec<usize>)> {
    if !(0.0..=1.0).contains(&test_fraction) {
        return Err(Error::InvalidInput(format!("test fraction must lie in [0, 1], got {test_fraction}")));
    }
    let unit = match rig.kind {
        RigKind::Unordered => 1,
        RigKind::Trajectory => block.max(1),
    };
    let blocks = rig.len().div_ceil(unit);
    let n_test = (test_fraction * blocks as f64).round() as usize;
    let mut order: Vec<usize> = (0..blocks).collect();
    order.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
    let mut is_test = vec![false; blocks];
    for &b in &order[..n_test.min(blocks)] {
        is_test[b] = true;
    }
    let (mut train, mut test) = (Vec::new(), Vec::new());
    for f in 0..rig.len() {
        if is_test[f / unit] {
            test.push(f);
        } else {
            train.push(f);
        }
    }
    Ok((train, test))
}
