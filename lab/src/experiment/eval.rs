//! The fixed evaluation sets (unseen test templates, held-out validation tracks, the
//! training probe) and the scores read from them: the validation score early stopping
//! maximises and the T-Graph loss of the best constant prediction.
use super::config::{ExperimentConfig, TrainConfig};
use super::data::{Batch, Dataset, Split};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;
use tgraph::geometry::metrics::NMetrics;
use tgraph::tgraph_scales;
use tgraph::Repr;
use tgraph::Result;

/// A fixed set of sequences: `count` per n of one part, in increasing n.
#[derive(Clone, Debug)]
pub struct EvalSet {
    /// One batch per n.
    pub batches: Vec<Batch>,
}

/// Seed of the evaluation sets, mixed with the data's seed (the same for every variant; data
/// version 3: each model seed has its own data and test sequences).
pub const EVAL_SEED: u64 = 0x0e7a_15e7;

impl EvalSet {
    /// `count` sequences per n in `n_min..=n_max` from one part of the data.
    pub fn new(
        data: &Dataset,
        split: Split,
        train: &TrainConfig,
        count: usize,
        random_world: bool,
    ) -> Result<EvalSet> {
        let salt = match split {
            Split::Train => 1,
            Split::Val => 2,
            Split::Test => 3,
        };
        let mut rng =
            ChaCha8Rng::seed_from_u64(super::scene::seeded_salt(EVAL_SEED, data.data_seed()) ^ salt);
        let batches = (train.n_min..=train.n_max)
            .map(|n| data.part(split).batch(n, count, random_world, &mut rng))
            .collect::<Result<_>>()?;
        Ok(EvalSet { batches })
    }
}

/// The three evaluation sets of one rig.
#[derive(Clone, Debug)]
pub struct EvalSets {
    /// Unseen test templates.
    pub test: EvalSet,
    /// Held-out tracks of the training templates (early stopping).
    pub val: EvalSet,
    /// Training tracks (the train–test gap).
    pub train: EvalSet,
}

impl EvalSets {
    /// The fixed sets of a configuration.
    pub fn new(data: &Dataset, cfg: &ExperimentConfig) -> Result<EvalSets> {
        let t = &cfg.train;
        let rw = cfg.scene.random_world;
        Ok(EvalSets {
            test: EvalSet::new(data, Split::Test, t, t.eval_sequences, rw)?,
            val: EvalSet::new(data, Split::Val, t, t.val_sequences, rw)?,
            train: EvalSet::new(data, Split::Train, t, t.val_sequences, rw)?,
        })
    }
}

/// Mean over n = 3..8 of one metric (n = 2's camera-centre accuracy is 1 for any prediction).
pub fn mean_3_8(m: &BTreeMap<usize, NMetrics>, f: impl Fn(&NMetrics) -> f64) -> f64 {
    let v: Vec<f64> = m.iter().filter(|(n, _)| **n >= 3).map(|(_, x)| f(x)).collect();
    if v.is_empty() {
        // Only n = 2 evaluated (a tiny configuration): fall back to every n.
        let all: Vec<f64> = m.values().map(f).collect();
        return all.iter().sum::<f64>() / all.len().max(1) as f64;
    }
    v.iter().sum::<f64>() / v.len() as f64
}

/// The validation score early stopping maximises: the mean of the three accuracies over n = 3..8.
pub fn score(m: &BTreeMap<usize, NMetrics>) -> f64 {
    mean_3_8(m, |x| (x.rotation_acc + x.camera_center_acc + x.translation_acc) / 3.0)
}

/// The T-Graph loss of the best constant prediction on a batch: per coordinate the median of
/// the unmasked targets, scored by the head's loss formula (mask, per-sequence scales).
pub fn constant_loss(
    layout: &tgraph::BatchLayout,
    repr: Repr,
    reduction: tgraph::Reduction,
    targets: &[f32],
    mask: &[f32],
) -> f64 {
    let scales = tgraph_scales(layout, repr, reduction);
    let offs = layout.row_offsets(repr);
    let mut c = [0.0f64; 3];
    for (k, ck) in c.iter_mut().enumerate() {
        let mut v: Vec<f64> =
            (0..mask.len()).filter(|&r| mask[r] > 0.0).map(|r| targets[3 * r + k] as f64).collect();
        v.sort_by(f64::total_cmp);
        *ck = v.get(v.len() / 2).copied().unwrap_or(0.0);
    }
    let mut loss = 0.0;
    for s in 0..layout.num_sequences() {
        for r in offs[s]..offs[s + 1] {
            if mask[r] > 0.0 {
                loss += scales[s] * (0..3).map(|k| (targets[3 * r + k] as f64 - c[k]).abs()).sum::<f64>();
            }
        }
    }
    loss
}
