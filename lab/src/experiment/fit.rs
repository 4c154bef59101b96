//! The fit bar of protocol amendment 1 (item 1 of docs/experiment.md): the best per-n
//! constant.
//!
//! For each n and coordinate, the L1-optimal constant over a seed's own training batches of
//! that n: the weighted median of the unmasked targets, each row weighted by the loss's
//! per-sequence scale (the paper's k scaling, `tgraph_scales`). It is computed once per seed
//! and representation before training; every variant of a seed sees the same batches, so
//! the bar is the same for all. A head's fit ratio is its T-Graph loss over the last fifth
//! of the logged steps divided by this constant's loss on the same batches.
use super::batches::training_batch;
use super::config::ExperimentConfig;
use super::data::Dataset;
use std::collections::{BTreeMap, HashMap};
use std::sync::{Arc, Mutex};
use tgraph::geometry::targets::{build_targets, TargetOptions};
use tgraph::tgraph_scales;
use tgraph::Repr;
use tgraph::{BatchLayout, Reduction, Result};

/// The weighted median of `(value, weight)` pairs: the smallest value whose cumulative
/// weight (values sorted) reaches half the total — a minimiser of `Σ w |v − c|`. 0 for no
/// pairs or no positive weight.
pub fn weighted_median(pairs: &mut [(f64, f64)]) -> f64 {
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
    let total: f64 = pairs.iter().map(|p| p.1.max(0.0)).sum();
    if total <= 0.0 {
        return 0.0;
    }
    let mut cum = 0.0;
    for &(v, w) in pairs.iter() {
        cum += w.max(0.0);
        if cum >= 0.5 * total {
            return v;
        }
    }
    pairs.last().map_or(0.0, |p| p.0)
}

/// The best per-n constant of one representation.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct PerNConstant {
    /// The representation.
    pub repr: Repr,
    /// Per n, the constant's three coordinates.
    pub by_n: BTreeMap<usize, [f64; 3]>,
}

/// Collects the weighted rows of batches, per n and coordinate.
#[derive(Default)]
pub struct ConstantBuilder {
    rows: BTreeMap<usize, [Vec<(f64, f64)>; 3]>,
}

impl ConstantBuilder {
    /// Adds one batch's targets (`[R, 3]`), mask (`[R]`) and layout (every sequence of one
    /// batch may have its own n).
    pub fn add(
        &mut self,
        layout: &BatchLayout,
        repr: Repr,
        reduction: Reduction,
        targets: &[f32],
        mask: &[f32],
    ) {
        let scales = tgraph_scales(layout, repr, reduction);
        let offs = layout.row_offsets(repr);
        for s in 0..layout.num_sequences() {
            let per_k = self.rows.entry(layout.n(s)).or_default();
            for r in offs[s]..offs[s + 1] {
                if mask[r] > 0.0 {
                    for (k, v) in per_k.iter_mut().enumerate() {
                        v.push((targets[3 * r + k] as f64, scales[s]));
                    }
                }
            }
        }
    }

    /// The weighted medians.
    pub fn finish(mut self, repr: Repr) -> PerNConstant {
        let by_n = self
            .rows
            .iter_mut()
            .map(|(n, per_k)| (*n, [0, 1, 2].map(|k| weighted_median(&mut per_k[k]))))
            .collect();
        PerNConstant { repr, by_n }
    }
}

/// The per-n constants of one rig's seeds under one configuration, each computed once — by
/// the first job that needs it — and shared by every other job of that seed and
/// representation (every λ, the oracle's), as protocol amendment 1 says. Jobs on other
/// workers that need the same constant wait for it rather than compute it again.
#[derive(Default)]
pub struct ConstantCache {
    slots: Mutex<HashMap<(u64, Repr, Reduction), Arc<ConstantSlot>>>,
}

/// One constant of a [`ConstantCache`], empty until its first job computes it.
type ConstantSlot = Mutex<Option<Arc<PerNConstant>>>;

impl ConstantCache {
    /// The constant of seed `seed`'s training batches of `data` under `cfg`
    /// ([`PerNConstant::of_seed`]); a cache is for one data set and configuration.
    pub fn get(
        &self,
        data: &Dataset,
        cfg: &ExperimentConfig,
        seed: u64,
        repr: Repr,
        reduction: Reduction,
    ) -> Result<Arc<PerNConstant>> {
        let slot = {
            let mut slots = self.slots.lock().unwrap_or_else(|p| p.into_inner());
            slots.entry((seed, repr, reduction)).or_default().clone()
        };
        let mut slot = slot.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(c) = slot.as_ref() {
            return Ok(c.clone());
        }
        let c = Arc::new(PerNConstant::of_seed(data, cfg, seed, repr, reduction)?);
        *slot = Some(c.clone());
        Ok(c)
    }

    /// Constants computed so far.
    pub fn computed(&self) -> usize {
        let slots = self.slots.lock().unwrap_or_else(|p| p.into_inner());
        slots.values().filter(|s| s.lock().map(|c| c.is_some()).unwrap_or(false)).count()
    }
}

impl PerNConstant {
    /// The constant of seed `seed`'s training batches (all `cfg.train.steps` of them).
    pub fn of_seed(
        data: &Dataset,
        cfg: &ExperimentConfig,
        seed: u64,
        repr: Repr,
        reduction: Reduction,
    ) -> Result<PerNConstant> {
        let mut b = ConstantBuilder::default();
        for step in 0..cfg.train.steps {
            let batch = training_batch(data, cfg, seed, step)?;
            let t = build_targets(&batch.poses, &batch.layout, repr, &TargetOptions::default())?;
            b.add(&batch.layout, repr, reduction, &t.targets, &t.mask);
        }
        Ok(b.finish(repr))
    }

    /// This constant's T-Graph loss on one batch, by the head's loss formula (mask,
    /// per-sequence scales). An n the constant has not seen predicts 0.
    pub fn loss(&self, layout: &BatchLayout, reduction: Reduction, targets: &[f32], mask: &[f32]) -> f64 {
        let scales = tgraph_scales(layout, self.repr, reduction);
        let offs = layout.row_offsets(self.repr);
        let mut loss = 0.0;
        for s in 0..layout.num_sequences() {
            let c = self.by_n.get(&layout.n(s)).copied().unwrap_or([0.0; 3]);
            for r in offs[s]..offs[s + 1] {
                if mask[r] > 0.0 {
                    loss += scales[s] * (0..3).map(|k| (targets[3 * r + k] as f64 - c[k]).abs()).sum::<f64>();
                }
            }
        }
        loss
    }
}

/// The fit ratio of a run's logged `(head loss, constant loss)` pairs: the sum of the head's
/// losses over the last fifth of the points divided by the sum of the constant's (None for
/// no points or a zero constant loss).
pub fn fit_ratio(points: &[(f64, f64)]) -> Option<f64> {
    if points.is_empty() {
        return None;
    }
    let tail = &points[points.len() - (points.len() / 5).max(1)..];
    let (l, c) = tail.iter().fold((0.0, 0.0), |(a, b), (l, c)| (a + l, b + c));
    (c > 0.0).then(|| l / c)
}
