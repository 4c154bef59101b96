//! One variant trained with one seed: the run's loss curve, its validation points and its
//! early-stopped step, where the unseen test templates are scored (and at the last step).
use super::config::{ExperimentConfig, Variant};
use super::data::Dataset;
use super::eval::EvalSets;
use super::trainer::{EvalPoint, LossPoint, Progress, Trainer, TrainingLog};
use std::collections::BTreeMap;
use std::time::Instant;
use tgraph::geometry::metrics::NMetrics;
use tgraph::gpu::Engine;
use tgraph::{Error, Result};

/// The outcome of training one variant with one seed.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct SeedRun {
    /// The model seed (initial weights and training batches).
    pub seed: u64,
    /// λ (T-Graph variants).
    pub lambda: Option<f64>,
    /// Test accuracies per n at the early-stopped step (best validation score).
    pub metrics: BTreeMap<usize, NMetrics>,
    /// The early-stopped step.
    pub best_step: usize,
    /// Test accuracies per n at the last step.
    pub last: BTreeMap<usize, NMetrics>,
    /// Training-probe accuracies per n at the early-stopped step.
    pub train_metrics: BTreeMap<usize, NMetrics>,
    /// Every validation point.
    pub evals: Vec<EvalPoint>,
    /// Losses logged every `log_every` steps.
    pub losses: Vec<LossPoint>,
    /// Wall-clock seconds of training and scoring.
    pub train_seconds: f64,
}

impl SeedRun {
    /// The fit ratio (protocol amendment 1): `L_T-Graph` summed over the last fifth of the
    /// logged points over the per-n constant's loss summed over the same points (clearly
    /// below 1 means the head learnt its targets beyond what n alone tells).
    pub fn tgraph_fit(&self) -> Option<f64> {
        let pts: Vec<(f64, f64)> =
            self.losses.iter().filter_map(|p| Some((p.l_tgraph? as f64, p.l_tgraph_const? as f64))).collect();
        super::fit::fit_ratio(&pts)
    }
}

/// Trains one variant with one seed and picks its early-stopped step (the per-n constant
/// from `constants`, a cache for `data` and `cfg`).
#[allow(clippy::too_many_arguments)]
pub fn run_one(
    engine: &Engine,
    data: &Dataset,
    cfg: &ExperimentConfig,
    sets: &EvalSets,
    variant: Variant,
    lambda: f64,
    seed: u64,
    constants: &super::fit::ConstantCache,
    progress: &mut dyn FnMut(Progress),
) -> Result<(SeedRun, Trainer)> {
    let mut trainer = Trainer::new(engine, cfg, variant, lambda, seed)?;
    if let Some(head) = &trainer.head {
        let c = head.config();
        // The same for every variant of the seed with this representation (same batches).
        trainer.constant = Some(constants.get(data, cfg, seed, c.repr, c.reduction)?);
    }
    let t0 = Instant::now();
    let TrainingLog { losses, evals } = trainer.train(data, cfg, sets, seed, progress)?;
    engine.wait()?;
    let train_seconds = t0.elapsed().as_secs_f64();
    // The first point with the highest validation score (ties keep the earlier step).
    let best = evals
        .iter()
        .enumerate()
        .fold(None::<(usize, f64)>, |acc, (i, e)| match acc {
            Some((_, s)) if s >= e.val_score => acc,
            _ => Some((i, e.val_score)),
        })
        .map(|(i, _)| i)
        .ok_or_else(|| Error::InvalidInput("no validation point".into()))?;
    let (b, last) = (&evals[best], &evals[evals.len() - 1]);
    let run = SeedRun {
        seed,
        lambda: variant.repr().map(|_| lambda),
        metrics: b.test.clone(),
        best_step: b.step,
        last: last.test.clone(),
        train_metrics: b.train.clone(),
        losses,
        train_seconds,
        evals,
    };
    Ok((run, trainer))
}
