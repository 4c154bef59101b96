//! Training one model: every variant of one rig sees the same training batches, the same
//! initial host weights and the same hyper-parameters per seed.
//!
//! One training step — host, T-Graph head, forward, backward and every AdamW step — is one
//! GPU submission; losses are read back only every `log_every` steps.
pub use super::batches::{batch_seed, training_batch};
use super::config::{ExperimentConfig, FeatureTap, HostKind, TrainConfig, Variant};
use super::data::{Batch, Dataset};
use super::eval::{score, EvalSet, EvalSets};
use super::host::TransformerHost;
use super::model::{Baseline, OriLoss, PoseTargets};
use std::collections::BTreeMap;
use tgraph::geometry::metrics::{aggregate_by_n, sequence_metrics, NMetrics, Thresholds};
use tgraph::geometry::pose::Pose;
use tgraph::geometry::targets::{build_targets, TargetOptions};
use tgraph::gpu::{Commands, Engine};
use tgraph::ops::adamw::AdamWConfig;
use tgraph::{Error, Result, Tensor};
use tgraph::{HeadConfig, TGraphHead};
use tgraph::{Tape, Var};

/// One logged point of a loss curve (losses of the batch before that step's update).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct LossPoint {
    /// Step index (0-based).
    pub step: usize,
    /// Views per sequence of that batch.
    pub n: usize,
    /// `L_ori` (rotation + translation).
    pub l_ori: f32,
    /// `L_T-Graph` (unweighted), for the T-Graph variants.
    pub l_tgraph: Option<f32>,
    /// The T-Graph loss of the best per-n constant (`super::fit`, the seed's own training
    /// batches) on the same batch, for the T-Graph variants.
    pub l_tgraph_const: Option<f32>,
}

/// Scores at one validation point.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct EvalPoint {
    /// Steps trained.
    pub step: usize,
    /// Validation score: mean of the three accuracies over n = 3..8 (what early stopping maximises).
    pub val_score: f64,
    /// Test accuracies per n.
    pub test: BTreeMap<usize, NMetrics>,
    /// Validation accuracies per n.
    pub val: BTreeMap<usize, NMetrics>,
    /// Training-probe accuracies per n.
    pub train: BTreeMap<usize, NMetrics>,
}

/// What the caller hears during training.
#[derive(Clone, Debug)]
pub enum Progress {
    /// A job started: a label such as `orbit pair-t λ1 s0` and its training steps (0 for a
    /// check).
    Start {
        /// What is being trained.
        label: String,
        /// Steps it will take.
        steps: usize,
    },
    /// A training step was recorded.
    Step {
        /// 1-based index of the step.
        step: usize,
        /// Steps of this run.
        steps: usize,
    },
    /// A job finished: `done` of `total`.
    Done {
        /// Jobs finished so far, on every worker.
        done: usize,
        /// Jobs of the run.
        total: usize,
    },
}

/// The host being trained.
pub enum Host {
    /// The per-camera MLP baseline.
    Mlp(Baseline),
    /// The transformer.
    Transformer(TransformerHost),
}

impl Host {
    fn new(engine: &Engine, cfg: &ExperimentConfig, adamw: AdamWConfig, seed: u64) -> Result<Host> {
        Ok(match cfg.host {
            HostKind::Mlp => Host::Mlp(Baseline::new(engine, cfg.mlp.clone(), adamw, seed)?),
            HostKind::Transformer => {
                Host::Transformer(TransformerHost::new(engine, cfg.transformer.clone(), adamw, seed)?)
            }
        })
    }

    fn set_adamw(&mut self, c: AdamWConfig) {
        match self {
            Host::Mlp(b) => b.set_adamw(c),
            Host::Transformer(t) => t.set_adamw(c),
        }
    }

    /// Zeroes gradients, records forward and `L_ori`; returns the features the T-Graph head reads.
    fn record_loss(
        &mut self,
        tape: &mut Tape,
        cmds: &mut Commands,
        batch: &Batch,
        tap: FeatureTap,
    ) -> Result<(Var, OriLoss)> {
        match self {
            Host::Mlp(b) => {
                let engine = b.engine().clone();
                let n = batch.layout.num_cameras();
                let d = b.config().input_dim;
                let x = tape.input(Tensor::from_host(&engine, &batch.observations, n, d)?, false);
                let targets = PoseTargets::new(&batch.poses, &batch.layout, &batch.scales)?;
                let (fwd, ori) = b.record_loss(tape, cmds, x, &batch.layout, &targets)?;
                Ok((fwd.features, ori))
            }
            Host::Transformer(t) => {
                let (fwd, ori) = t.record_loss(tape, cmds, batch)?;
                Ok((if tap == FeatureTap::Pre { fwd.tokens } else { fwd.features }, ori))
            }
        }
    }

    fn update(&mut self, cmds: &mut Commands) -> Result<()> {
        match self {
            Host::Mlp(b) => b.update(cmds),
            Host::Transformer(t) => t.update(cmds),
        }
    }

    fn predict(&mut self, batch: &Batch) -> Result<Vec<Pose>> {
        match self {
            Host::Mlp(b) => b.predict(&batch.layout, &batch.observations),
            Host::Transformer(t) => t.predict(batch),
        }
    }

    /// Host parameters, flat (for bitwise comparisons).
    pub fn flat_values(&self) -> Result<Vec<f32>> {
        match self {
            Host::Mlp(b) => b.flat_values(),
            Host::Transformer(t) => t.flat_values(),
        }
    }
}

/// The losses of one step's batch (as [`LossPoint`] logs them).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepLosses {
    /// `L_ori`: the host's loss (rotation + translation).
    pub l_ori: f32,
    /// `L_T-Graph`, unweighted, for the T-Graph variants.
    pub l_tgraph: Option<f32>,
    /// The T-Graph loss of the best per-n constant on the same batch, for the T-Graph
    /// variants.
    pub l_tgraph_const: Option<f32>,
}

/// What a training run logged: the loss curve and the validation points.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainingLog {
    /// Losses logged every `log_every` steps (and at the last step).
    pub losses: Vec<LossPoint>,
    /// Every validation point (none when nothing was scored).
    pub evals: Vec<EvalPoint>,
}

/// The model being trained: the host and, for the T-Graph variants, the head.
pub struct Trainer {
    engine: Engine,
    /// Which variant this trainer trains.
    pub variant: Variant,
    /// The host.
    pub host: Host,
    /// The T-Graph head (T-Graph variants only).
    pub head: Option<TGraphHead>,
    tap: FeatureTap,
    cfg: TrainConfig,
    /// The fit bar: the best per-n constant of this seed's training batches (T-Graph
    /// variants; set by [`run_one`](super::seed_run::run_one)).
    pub constant: Option<std::sync::Arc<super::fit::PerNConstant>>,
}

impl Trainer {
    /// Fresh weights for `seed`: the host's initialisation depends on the seed only, so
    /// every variant starts from the same host.
    pub fn new(
        engine: &Engine,
        cfg: &ExperimentConfig,
        variant: Variant,
        lambda: f64,
        seed: u64,
    ) -> Result<Trainer> {
        cfg.validate()?;
        let t = &cfg.train;
        let host = Host::new(engine, cfg, t.adamw(0), batch_seed(seed, u64::MAX))?;
        let head = match variant.repr() {
            None => None,
            Some(repr) => {
                let mut hc = HeadConfig::new(cfg.feature_dim(), t.tgraph_hidden.0, t.tgraph_hidden.1, repr);
                hc.loss_weight = lambda;
                hc.adamw = t.adamw(0);
                hc.seed = batch_seed(seed, u64::MAX - 1);
                Some(TGraphHead::with_options(engine, hc, cfg.head_options)?)
            }
        };
        Ok(Trainer {
            engine: engine.clone(),
            variant,
            host,
            head,
            tap: cfg.tgraph_features,
            cfg: t.clone(),
            constant: None,
        })
    }

    /// One training step (one submission). Returns the losses when `read` is set.
    pub fn step(&mut self, batch: &Batch, step: usize, read: bool) -> Result<Option<StepLosses>> {
        let adamw = self.cfg.adamw(step);
        self.host.set_adamw(adamw);
        let tg = match (&self.head, self.variant.repr()) {
            (Some(_), Some(repr)) => {
                Some(build_targets(&batch.poses, &batch.layout, repr, &TargetOptions::default())?)
            }
            _ => None,
        };
        let mut cmds = self.engine.commands("experiment step");
        let mut tape = Tape::new(&self.engine);
        let (features, ori) = self.host.record_loss(&mut tape, &mut cmds, batch, self.tap)?;
        let tg_loss = match (&mut self.head, &tg) {
            (Some(head), Some(t)) => {
                head.set_adamw(adamw);
                let f = if self.tap == FeatureTap::Oracle {
                    let d = head.config().feature_dim;
                    let x = super::oracle::oracle_features(batch, t.repr, d)?;
                    tape.input(Tensor::from_host(&self.engine, &x, batch.layout.num_cameras(), d)?, false)
                } else {
                    features
                };
                Some(head.record_loss(&mut tape, &mut cmds, f, &batch.layout, &t.targets, &t.mask)?)
            }
            _ => None,
        };
        tape.backward(&mut cmds)?;
        self.host.update(&mut cmds)?;
        if let Some(head) = &mut self.head {
            head.update(&mut cmds)?;
        }
        let ids = if read {
            let mut parts = vec![
                tape.value(ori.rotation).readback(&mut cmds)?,
                tape.value(ori.translation).readback(&mut cmds)?,
            ];
            if let Some(t0) = ori.translation0 {
                parts.push(tape.value(t0).readback(&mut cmds)?);
            }
            let g = match tg_loss {
                Some(v) => Some(tape.value(v).readback(&mut cmds)?),
                None => None,
            };
            Some((parts, g))
        } else {
            None
        };
        let done = cmds.submit()?;
        let Some((parts, g)) = ids else { return Ok(None) };
        let first = |v: Vec<f32>| v.first().copied().unwrap_or(f32::NAN);
        let mut l_ori = 0.0;
        for id in parts {
            l_ori += first(done.read_f32(id)?);
        }
        let l_tg = match g {
            Some(id) => Some(first(done.read_f32(id)?)),
            None => None,
        };
        let l_const = match (&self.head, &tg, &self.constant) {
            (Some(head), Some(t), Some(k)) => {
                Some(k.loss(&batch.layout, head.config().reduction, &t.targets, &t.mask) as f32)
            }
            _ => None,
        };
        Ok(Some(StepLosses { l_ori, l_tgraph: l_tg, l_tgraph_const: l_const }))
    }

    /// Accuracies per n of the host's predictions on one set (the T-Graph head is a
    /// training-time branch; it does not predict poses).
    pub fn evaluate(&mut self, set: &EvalSet) -> Result<BTreeMap<usize, NMetrics>> {
        let th = Thresholds::default();
        let mut seqs = Vec::new();
        for b in &set.batches {
            let pred = self.host.predict(b)?;
            for s in 0..b.layout.num_sequences() {
                let c = b.layout.cameras(s);
                seqs.push(sequence_metrics(&pred[c.clone()], &b.poses[c], &th, None)?);
            }
        }
        Ok(aggregate_by_n(&seqs))
    }

    /// Trains for `cfg.steps` steps on the batches of `seed`, scoring validation, test and
    /// the training probe at every validation point.
    pub fn train(
        &mut self,
        data: &Dataset,
        cfg: &ExperimentConfig,
        sets: &EvalSets,
        seed: u64,
        progress: &mut dyn FnMut(Progress),
    ) -> Result<TrainingLog> {
        self.run_steps(data, cfg, Some(sets), seed, progress)
    }

    /// Trains like [`Trainer::train`] without scoring anything: the training curves only
    /// (the plateau measure, `super::plateau`).
    pub fn train_curves(
        &mut self,
        data: &Dataset,
        cfg: &ExperimentConfig,
        seed: u64,
        progress: &mut dyn FnMut(Progress),
    ) -> Result<Vec<LossPoint>> {
        Ok(self.run_steps(data, cfg, None, seed, progress)?.losses)
    }

    fn run_steps(
        &mut self,
        data: &Dataset,
        cfg: &ExperimentConfig,
        sets: Option<&EvalSets>,
        seed: u64,
        progress: &mut dyn FnMut(Progress),
    ) -> Result<TrainingLog> {
        let steps = self.cfg.steps;
        let eval_steps = if sets.is_some() { self.cfg.eval_steps() } else { Vec::new() };
        let mut losses = Vec::new();
        let mut evals = Vec::new();
        for step in 0..steps {
            let batch = training_batch(data, cfg, seed, step)?;
            let read = step % self.cfg.log_every == 0 || step + 1 == steps;
            if let Some(StepLosses { l_ori, l_tgraph, l_tgraph_const }) = self.step(&batch, step, read)? {
                if !l_ori.is_finite() {
                    return Err(Error::Anomaly {
                        op: "experiment step".into(),
                        tensor: format!("L_ori = {l_ori} at step {step}"),
                        phase: tgraph::Phase::Forward,
                    });
                }
                losses.push(LossPoint { step, n: batch.layout.n(0), l_ori, l_tgraph, l_tgraph_const });
            }
            if let Some(sets) = sets.filter(|_| eval_steps.contains(&(step + 1))) {
                let val = self.evaluate(&sets.val)?;
                evals.push(EvalPoint {
                    step: step + 1,
                    val_score: score(&val),
                    test: self.evaluate(&sets.test)?,
                    train: self.evaluate(&sets.train)?,
                    val,
                });
            }
            progress(Progress::Step { step: step + 1, steps });
        }
        Ok(TrainingLog { losses, evals })
    }
}
