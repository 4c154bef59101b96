//! The spread statistic of protocol amendment 1 (docs/experiment.md): how much a rig's
//! normalised T-Graph targets vary around a per-n constant.
//!
//! For one n: the mean absolute deviation of the normalised targets (valid rows only) from
//! their per-coordinate median, divided by their mean magnitude — both in the L1 norm of
//! the loss, `Σ_rows Σ_k |t_k − med_k| / Σ_rows Σ_k |t_k|`. Rows are those of
//! [`SPREAD_SEQUENCES`] random sequences of n views of the rig (a synthetic family: its
//! training part; a rig file: all its frames, with the rig's minimum gap).
use super::data::Dataset;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tgraph::geometry::pose::Pose;
use tgraph::geometry::rigs::Rig;
use tgraph::geometry::sample::{sample_sequences, SampleOptions};
use tgraph::geometry::targets::{build_targets, TargetOptions};
use tgraph::Repr;
use tgraph::{BatchLayout, Error, Result};

/// The n the statistic is reported for.
pub const SPREAD_NS: [usize; 3] = [3, 5, 8];
/// Sequences per n.
pub const SPREAD_SEQUENCES: usize = 2000;

/// The statistic of a set of 3-vectors: `Σ Σ_k |x_k − med_k| / Σ Σ_k |x_k|` (NaN when there
/// are no rows or every row is 0). The median of an even count is the mean of the middle two.
pub fn spread_of(rows: &[[f64; 3]]) -> f64 {
    let med = per_coordinate_median(rows);
    let dev: f64 = rows.iter().map(|r| (0..3).map(|k| (r[k] - med[k]).abs()).sum::<f64>()).sum();
    let mag: f64 = rows.iter().map(|r| r.iter().map(|x| x.abs()).sum::<f64>()).sum();
    if rows.is_empty() || mag <= 0.0 {
        return f64::NAN;
    }
    dev / mag
}

fn per_coordinate_median(rows: &[[f64; 3]]) -> [f64; 3] {
    let mut med = [0.0; 3];
    for (k, m) in med.iter_mut().enumerate() {
        let mut v: Vec<f64> = rows.iter().map(|r| r[k]).collect();
        v.sort_by(f64::total_cmp);
        let h = v.len() / 2;
        *m = match v.len() {
            0 => 0.0,
            l if l % 2 == 1 => v[h],
            _ => 0.5 * (v[h - 1] + v[h]),
        };
    }
    med
}

/// The valid normalised target rows of sequences of poses, `poses` holding `count`
/// sequences of `n` cameras each.
pub fn target_rows(poses: &[Pose], count: usize, n: usize, repr: Repr) -> Result<Vec<[f64; 3]>> {
    let layout = BatchLayout::uniform(count, n)?;
    let t = build_targets(poses, &layout, repr, &TargetOptions::default())?;
    Ok((0..t.num_rows())
        .filter(|&r| t.mask[r] > 0.0)
        .map(|r| [t.targets[3 * r] as f64, t.targets[3 * r + 1] as f64, t.targets[3 * r + 2] as f64])
        .collect())
}

/// The statistic of a synthetic family (its training part), `sequences` sequences of n views.
pub fn family_spread(data: &Dataset, repr: Repr, n: usize, sequences: usize, seed: u64) -> Result<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ (n as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15));
    let batch = data.train.batch(n, sequences, true, &mut rng)?;
    Ok(spread_of(&target_rows(&batch.poses, sequences, n, repr)?))
}

/// The statistic of a rig file, `sequences` random sequences of n of its frames.
pub fn rig_spread(
    rig: &Rig,
    repr: Repr,
    n: usize,
    sequences: usize,
    seed: u64,
    opts: &SampleOptions,
) -> Result<f64> {
    let seqs = sample_sequences(rig, n..=n, sequences, seed, opts)?;
    if seqs.is_empty() {
        return Err(Error::InvalidInput(format!("the rig gave no sequence of n = {n}")));
    }
    let poses: Vec<Pose> = seqs.iter().flat_map(|s| s.iter().map(|&f| rig.poses[f])).collect();
    Ok(spread_of(&target_rows(&poses, seqs.len(), n, repr)?))
}
