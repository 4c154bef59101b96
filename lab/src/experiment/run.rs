//! Training and evaluation: every variant of one rig sees the same training batches, the
//! same initial host weights and the same hyper-parameters per seed; validation on held-out
//! tracks of the training templates picks the early-stopped step, where the unseen test
//! templates are scored (and at the last step).
//!
//! One training step — host, T-Graph head, forward, backward and every AdamW step — is one
//! GPU submission; losses are read back only every `log_every` steps.
use super::data::DataConfig;
use super::data::{Batch, Dataset, Split};
use super::host::{TransformerConfig, TransformerHost};
use super::model::{Baseline, ModelConfig, OriLoss, PoseTargets};
use super::observe::ObserveConfig;
use super::scene::{SceneConfig, MAX_VIEWS};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;
use std::fmt;
use std::str::FromStr;
use std::time::Instant;
use tgraph::batch::Repr;
use tgraph::geometry::metrics::{aggregate_by_n, sequence_metrics, NMetrics, Thresholds};
use tgraph::geometry::pose::Pose;
use tgraph::geometry::targets::{build_targets, TargetOptions};
use tgraph::gpu::{Commands, Engine};
use tgraph::head::{HeadConfig, TGraphHead};
use tgraph::ops::adamw::AdamWConfig;
use tgraph::ops::l1_loss::tgraph_scales;
use tgraph::tape::{Tape, Var};
use tgraph::{Error, Result, Tensor};

/// A training variant: the baseline alone or with a T-Graph branch.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Variant {
    /// `L_ori` only.
    None,
    /// `L_ori + λ L_T-Graph` with pair-t targets.
    PairT,
    /// `L_ori + λ L_T-Graph` with relative-t targets.
    RelativeT,
}

impl Variant {
    /// All variants in table order.
    pub const ALL: [Variant; 3] = [Variant::None, Variant::PairT, Variant::RelativeT];

    /// `none`, `pair-t` or `relative-t` (the JSON keys; the T-Graph ones are the reprs').
    pub fn as_str(self) -> &'static str {
        self.repr().map_or("none", Repr::as_str)
    }

    /// The T-Graph representation, if any.
    pub fn repr(self) -> Option<Repr> {
        match self {
            Variant::None => None,
            Variant::PairT => Some(Repr::PairT),
            Variant::RelativeT => Some(Repr::RelativeT),
        }
    }
}

impl fmt::Display for Variant {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Variant {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        let s = s.trim();
        Variant::ALL.into_iter().find(|v| v.as_str() == s).ok_or_else(|| {
            Error::InvalidInput(format!("unknown variant {s:?} (expected none, pair-t or relative-t)"))
        })
    }
}

impl serde::Serialize for Variant {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.serialize_str(self.as_str())
    }
}

/// The host pose estimator (`--host`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum HostKind {
    /// RelPose++ in miniature: a transformer over the views of each sequence (the default).
    Transformer,
    /// The per-camera MLP baseline (the ablation: features never see the other views).
    Mlp,
}

impl HostKind {
    /// `transformer` or `mlp`.
    pub fn as_str(self) -> &'static str {
        match self {
            HostKind::Transformer => "transformer",
            HostKind::Mlp => "mlp",
        }
    }
}

impl FromStr for HostKind {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.trim() {
            "transformer" => Ok(HostKind::Transformer),
            "mlp" => Ok(HostKind::Mlp),
            other => {
                Err(Error::InvalidInput(format!("unknown host {other:?} (expected transformer or mlp)")))
            }
        }
    }
}

/// Which features the T-Graph head reads (`--tgraph-features`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum FeatureTap {
    /// After the transformer and its final LayerNorm, as the official code (the default).
    Post,
    /// The tokens before the transformer (the ablation).
    Pre,
    /// The oracle features (`super::oracle`): detached ground truth, no host features.
    Oracle,
}

impl FromStr for FeatureTap {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.trim() {
            "post" => Ok(FeatureTap::Post),
            "pre" => Ok(FeatureTap::Pre),
            "oracle" => Ok(FeatureTap::Oracle),
            other => Err(Error::InvalidInput(format!(
                "unknown --tgraph-features {other:?} (expected post, pre or oracle)"
            ))),
        }
    }
}

/// Hyper-parameters of training and evaluation (identical for every variant).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct TrainConfig {
    /// Optimiser steps per variant and seed.
    pub steps: usize,
    /// Sequences per batch B (all of one n, drawn per batch from `n_min..=n_max`).
    pub batch_size: usize,
    /// Fewest views per sequence.
    pub n_min: usize,
    /// Most views per sequence.
    pub n_max: usize,
    /// AdamW learning rate (host and head).
    pub lr: f64,
    /// AdamW weight decay.
    pub weight_decay: f64,
    /// The learning rate is multiplied by 0.1 after this share of the steps.
    pub lr_drop_at: f64,
    /// Linear learning-rate warm-up over the first this many steps (0: none).
    pub warmup_steps: usize,
    /// λ of `L_full = L_ori + λ L_T-Graph` (one training run per value).
    pub lambdas: Vec<f64>,
    /// The T-Graph head's H1 and H2 (official 1024 and 512).
    pub tgraph_hidden: (usize, usize),
    /// Read the losses back every this many steps.
    pub log_every: usize,
    /// Validation (and test) scoring points over the run (the last step is always one).
    pub evals: usize,
    /// Test sequences per n (unseen templates).
    pub eval_sequences: usize,
    /// Validation sequences per n (held-out tracks of the training templates), also the
    /// size of the training-set probe that measures the train–test gap.
    pub val_sequences: usize,
}

impl TrainConfig {
    /// The quick default (both rigs within minutes on lavapipe; see `docs/experiment.md`).
    pub fn quick() -> Self {
        TrainConfig {
            steps: 600,
            batch_size: 16,
            n_min: 2,
            n_max: MAX_VIEWS,
            lr: 5e-4,
            weight_decay: 0.01,
            lr_drop_at: 0.8,
            warmup_steps: 100,
            lambdas: vec![1.0],
            tgraph_hidden: (128, 64),
            log_every: 10,
            evals: 6,
            eval_sequences: 40,
            val_sequences: 24,
        }
    }

    /// The longer run of `--full`.
    pub fn full() -> Self {
        TrainConfig { eval_sequences: 80, ..Self::quick() }
    }

    /// Checks ranges.
    pub fn validate(&self) -> Result<()> {
        if self.batch_size == 0 || self.log_every == 0 || self.eval_sequences == 0 || self.val_sequences == 0
        {
            return Err(Error::InvalidInput(
                "batch size, log interval, test and validation sequences must be ≥ 1".into(),
            ));
        }
        if self.evals == 0 {
            return Err(Error::InvalidInput("at least one validation point is needed".into()));
        }
        if !(2 <= self.n_min && self.n_min <= self.n_max && self.n_max <= MAX_VIEWS) {
            return Err(Error::InvalidInput(format!(
                "n range {}..={} must lie within 2..={MAX_VIEWS}",
                self.n_min, self.n_max
            )));
        }
        if self.tgraph_hidden.0 == 0 || self.tgraph_hidden.1 == 0 {
            return Err(Error::InvalidInput("T-Graph widths must be positive".into()));
        }
        if self.lambdas.is_empty() {
            return Err(Error::InvalidInput("--lambda needs at least one value".into()));
        }
        let f = [self.lr, self.weight_decay, self.lr_drop_at];
        if f.iter().chain(&self.lambdas).any(|v| !v.is_finite() || *v < 0.0) {
            return Err(Error::InvalidInput("lr, weight decay, lr drop and λ must be finite and ≥ 0".into()));
        }
        Ok(())
    }

    /// The learning rate of `step` (0-based): the linear warm-up, then `lr`, then 0.1 `lr`
    /// from `lr_drop_at` of the steps on.
    pub fn lr_at(&self, step: usize) -> f64 {
        let drop = (step as f64) >= self.lr_drop_at * self.steps as f64;
        // Warm-up: a transformer trained with AdamW at its full rate from the first step
        // sat on a mean-pose plateau for a seed-dependent number of steps (docs/experiment.md).
        let warm = if step < self.warmup_steps { (step + 1) as f64 / self.warmup_steps as f64 } else { 1.0 };
        warm * if drop { 0.1 * self.lr } else { self.lr }
    }

    /// AdamW's settings at `step`.
    pub fn adamw(&self, step: usize) -> AdamWConfig {
        AdamWConfig { lr: self.lr_at(step), weight_decay: self.weight_decay, ..Default::default() }
    }

    /// The steps after which validation and test are scored: `evals` points evenly spread,
    /// the last step always included.
    pub fn eval_steps(&self) -> Vec<usize> {
        let mut v: Vec<usize> = (1..=self.evals).map(|i| (i * self.steps).div_ceil(self.evals)).collect();
        v.retain(|s| *s >= 1);
        v.dedup();
        v
    }
}

/// Everything that defines one rig's experiment.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct ExperimentConfig {
    /// Scene families and camera rules.
    pub scene: SceneConfig,
    /// The finite data's sizes.
    pub data: DataConfig,
    /// Observation noise.
    pub observe: ObserveConfig,
    /// Optimisation and evaluation.
    pub train: TrainConfig,
    /// The host.
    pub host: HostKind,
    /// What the T-Graph head reads.
    pub tgraph_features: FeatureTap,
    /// Transformer sizes (`input_dim` follows `scene.landmarks`).
    pub transformer: TransformerConfig,
    /// MLP-host sizes (`input_dim` follows `scene.landmarks`).
    pub mlp: ModelConfig,
}

impl ExperimentConfig {
    /// The quick default.
    pub fn quick() -> Self {
        let scene = SceneConfig::default();
        let d_in = super::observe::input_dim(scene.landmarks);
        ExperimentConfig {
            scene,
            data: DataConfig::default(),
            observe: ObserveConfig::default(),
            train: TrainConfig::quick(),
            host: HostKind::Transformer,
            tgraph_features: FeatureTap::Post,
            transformer: TransformerConfig::new(d_in),
            mlp: ModelConfig::new(d_in),
        }
    }

    /// Keeps the hosts' input widths in step with the landmark count.
    pub fn sync_input_dim(&mut self) {
        let d_in = super::observe::input_dim(self.scene.landmarks);
        self.transformer.input_dim = d_in;
        self.mlp.input_dim = d_in;
    }

    /// Feature width D the T-Graph head reads.
    pub fn feature_dim(&self) -> usize {
        match self.host {
            HostKind::Transformer => self.transformer.width,
            HostKind::Mlp => self.mlp.feature_dim,
        }
    }

    /// Parameters of the host.
    pub fn host_params(&self) -> usize {
        match self.host {
            HostKind::Transformer => self.transformer.num_params(),
            HostKind::Mlp => self.mlp.num_params(),
        }
    }

    /// Checks every part.
    pub fn validate(&self) -> Result<()> {
        self.scene.validate()?;
        self.data.validate()?;
        self.observe.validate()?;
        self.train.validate()?;
        let d_in = super::observe::input_dim(self.scene.landmarks);
        if self.transformer.input_dim != d_in || self.mlp.input_dim != d_in {
            return Err(Error::InvalidInput(format!(
                "host input width must be 3 × {} landmarks = {d_in}",
                self.scene.landmarks
            )));
        }
        if self.host == HostKind::Mlp && self.tgraph_features == FeatureTap::Pre {
            return Err(Error::InvalidInput(
                "--tgraph-features pre needs --host transformer (the mlp host has no transformer)".into(),
            ));
        }
        if self.tgraph_features == FeatureTap::Oracle && self.feature_dim() < super::oracle::ORACLE_FEATURES {
            return Err(Error::InvalidInput(format!(
                "--tgraph-features oracle needs a feature width of at least {} (got {})",
                super::oracle::ORACLE_FEATURES,
                self.feature_dim()
            )));
        }
        self.transformer.validate()?;
        self.mlp.validate()
    }
}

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

/// Seed of step `step`'s batch for model seed `seed` (SplitMix64 of both, so neighbouring
/// seeds and steps give unrelated streams).
pub fn batch_seed(seed: u64, step: u64) -> u64 {
    let mut z = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ step.wrapping_add(0x632b_e59b_d9b4_e019);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The training batch of step `step` for model seed `seed` (the same for every variant).
pub fn training_batch(data: &Dataset, cfg: &ExperimentConfig, seed: u64, step: usize) -> Result<Batch> {
    let t = &cfg.train;
    let mut rng = ChaCha8Rng::seed_from_u64(batch_seed(seed, step as u64));
    let n = rng.random_range(t.n_min..=t.n_max);
    data.train.batch(n, t.batch_size, cfg.scene.random_world, &mut rng)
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

/// `(L_ori, L_T-Graph, L_const)` of one step's batch: the host's loss, and for the T-Graph
/// variants the head's (unweighted) loss and the best constant prediction's.
pub type StepLosses = (f32, Option<f32>, Option<f32>);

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
    /// variants; set by [`run_one`]).
    pub constant: Option<super::fit::PerNConstant>,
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
                Some(TGraphHead::new(engine, hc)?)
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
                cmds.readback(&tape.value(ori.rotation).exact_binding())?,
                cmds.readback(&tape.value(ori.translation).exact_binding())?,
            ];
            if let Some(t0) = ori.translation0 {
                parts.push(cmds.readback(&tape.value(t0).exact_binding())?);
            }
            let g = match tg_loss {
                Some(v) => Some(cmds.readback(&tape.value(v).exact_binding())?),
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
        Ok(Some((l_ori, l_tg, l_const)))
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
    ) -> Result<(Vec<LossPoint>, Vec<EvalPoint>)> {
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
        Ok(self.run_steps(data, cfg, None, seed, progress)?.0)
    }

    fn run_steps(
        &mut self,
        data: &Dataset,
        cfg: &ExperimentConfig,
        sets: Option<&EvalSets>,
        seed: u64,
        progress: &mut dyn FnMut(Progress),
    ) -> Result<(Vec<LossPoint>, Vec<EvalPoint>)> {
        let steps = self.cfg.steps;
        let eval_steps = if sets.is_some() { self.cfg.eval_steps() } else { Vec::new() };
        let mut losses = Vec::new();
        let mut evals = Vec::new();
        for step in 0..steps {
            let batch = training_batch(data, cfg, seed, step)?;
            let read = step % self.cfg.log_every == 0 || step + 1 == steps;
            if let Some((l_ori, l_tgraph, l_tgraph_const)) = self.step(&batch, step, read)? {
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
        Ok((losses, evals))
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

/// One variant's runs per seed.
pub type VariantRuns = BTreeMap<Variant, Vec<SeedRun>>;

/// All runs of one rig.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct RigRun {
    /// The rig's name (`orbit`, `facade` or the file).
    pub rig: String,
    /// The configuration every variant used.
    pub config: ExperimentConfig,
    /// Seeds used (0..K).
    pub seeds: Vec<u64>,
    /// The data seed of each model seed (it follows the model seed: seed s trains, validates
    /// and tests on data realised with data seed s).
    pub data_seeds: Vec<u64>,
    /// Training and unseen test templates.
    pub split: (usize, usize),
    /// Per λ (in the order given), every variant's runs; `none` does not depend on λ and is
    /// trained once, the same runs under every λ.
    pub by_lambda: Vec<(f64, VariantRuns)>,
    /// Test accuracies of the untrained host (seed 0), for reference.
    pub untrained: BTreeMap<usize, NMetrics>,
    /// Share of visible landmark slots in the test observations.
    pub visible_share: f64,
    /// Whether `pair-t` with λ = 0 gave bitwise the host parameters and test accuracies of
    /// `none` (seed 0, a short run), when checked.
    pub lambda_zero_bitwise: Option<bool>,
    /// Per T-Graph variant of the run, the oracle ratio: the fit ratio of the head trained
    /// alone on the oracle features (seed 0, the run's steps and batches, no host).
    pub oracle_ratio: BTreeMap<Variant, f64>,
}

impl RigRun {
    /// The runs of the first λ.
    pub fn runs(&self) -> &VariantRuns {
        static EMPTY: std::sync::OnceLock<VariantRuns> = std::sync::OnceLock::new();
        self.by_lambda.first().map(|(_, r)| r).unwrap_or_else(|| EMPTY.get_or_init(BTreeMap::new))
    }
}

/// Trains one variant with one seed and picks its early-stopped step.
#[allow(clippy::too_many_arguments)]
pub fn run_one(
    engine: &Engine,
    data: &Dataset,
    cfg: &ExperimentConfig,
    sets: &EvalSets,
    variant: Variant,
    lambda: f64,
    seed: u64,
    progress: &mut dyn FnMut(Progress),
) -> Result<(SeedRun, Trainer)> {
    let mut trainer = Trainer::new(engine, cfg, variant, lambda, seed)?;
    if let Some(head) = &trainer.head {
        let c = head.config();
        // The same for every variant of the seed with this representation (same batches).
        trainer.constant = Some(super::fit::PerNConstant::of_seed(data, cfg, seed, c.repr, c.reduction)?);
    }
    let t0 = Instant::now();
    let (losses, evals) = trainer.train(data, cfg, sets, seed, progress)?;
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

/// The data seed of model seed `seed` (data version 3: it follows the model seed).
pub fn data_seed(seed: u64) -> u64 {
    seed
}

/// Steps of the λ = 0 bitwise check.
pub const LAMBDA_ZERO_STEPS: usize = 20;

/// One unit of work of [`run_rigs`].
#[derive(Clone, Copy)]
enum Job {
    /// One variant, λ (index into `train.lambdas`; 0 for `none`) and seed on one rig.
    Train { rig: usize, variant: Variant, lambda: usize, seed: u64 },
    /// The untrained host's test accuracies (seed 0).
    Untrained { rig: usize },
    /// [`lambda_zero_check`].
    LambdaZero { rig: usize },
    /// The oracle ratio of one T-Graph variant (`super::oracle::oracle_ratio`, seed 0).
    Oracle { rig: usize, variant: Variant },
}

enum JobOut {
    Train(SeedRun),
    Untrained(BTreeMap<usize, NMetrics>),
    LambdaZero(bool),
    Oracle(f64),
}

/// Relative cost of a variant's training (the T-Graph head adds to the host's step): the
/// jobs start longest first, so the last ones to finish are short.
fn cost_rank(v: Variant) -> usize {
    match v {
        Variant::PairT => 0,
        Variant::RelativeT => 1,
        Variant::None => 2,
    }
}

/// Runs every variant × seed × λ on one rig: identical data, seeds and hyper-parameters.
/// [`run_rigs`] with one rig.
pub fn run_rig(
    engines: &[Engine],
    data: &Dataset,
    cfg: &ExperimentConfig,
    variants: &[Variant],
    seeds: usize,
    check_lambda_zero: bool,
    progress: &(dyn Fn(usize, Progress) + Sync),
) -> Result<RigRun> {
    let mut runs = run_rigs(engines, &[data], cfg, variants, seeds, check_lambda_zero, progress)?;
    runs.pop().ok_or_else(|| Error::InvalidInput("no rig".into()))
}

/// Runs every variant × seed × λ on every rig, the trainings spread over one worker per
/// engine (see [`super::workers`]; the runs do not depend on the number of workers).
/// `progress(worker, event)` hears each worker's jobs and steps.
pub fn run_rigs(
    engines: &[Engine],
    datasets: &[&Dataset],
    cfg: &ExperimentConfig,
    variants: &[Variant],
    seeds: usize,
    check_lambda_zero: bool,
    progress: &(dyn Fn(usize, Progress) + Sync),
) -> Result<Vec<RigRun>> {
    cfg.validate()?;
    if variants.is_empty() || seeds == 0 || datasets.is_empty() {
        return Err(Error::InvalidInput("need at least one rig, one variant and one seed".into()));
    }
    // Data version 3: seed s has its own realisation of the data and its own evaluation sets.
    let per_seed: Vec<Vec<Dataset>> = datasets
        .iter()
        .map(|d| (0..seeds as u64).map(|s| d.reseeded(data_seed(s))).collect::<Result<Vec<_>>>())
        .collect::<Result<_>>()?;
    let sets: Vec<Vec<EvalSets>> = per_seed
        .iter()
        .map(|ds| ds.iter().map(|d| EvalSets::new(d, cfg)).collect::<Result<Vec<_>>>())
        .collect::<Result<_>>()?;
    let lambdas = &cfg.train.lambdas;
    let mut jobs = Vec::new();
    let mut order: Vec<Variant> = variants.to_vec();
    order.sort_by_key(|v| cost_rank(*v));
    for &variant in &order {
        for seed in 0..seeds as u64 {
            for rig in 0..datasets.len() {
                let per_lambda = if variant.repr().is_some() { lambdas.len() } else { 1 };
                jobs.extend((0..per_lambda).map(|lambda| Job::Train { rig, variant, lambda, seed }));
            }
        }
    }
    for rig in 0..datasets.len() {
        jobs.push(Job::Untrained { rig });
        if check_lambda_zero {
            jobs.push(Job::LambdaZero { rig });
        }
        // The oracle features need 20 numbers; a narrower host has no oracle ratio (the
        // verdict is then never `untestable`).
        if cfg.feature_dim() >= super::oracle::ORACLE_FEATURES {
            for &variant in variants.iter().filter(|v| v.repr().is_some()) {
                jobs.push(Job::Oracle { rig, variant });
            }
        }
    }
    let done = std::sync::atomic::AtomicUsize::new(0);
    let total = jobs.len();
    let outs = super::workers::run_jobs(engines, &jobs, |engine, worker, job| {
        let out = match *job {
            Job::Train { rig, variant, lambda, seed } => {
                let l = variant.repr().map(|_| lambdas[lambda]);
                let label = format!(
                    "{} {variant}{} s{seed}",
                    datasets[rig].choice().slug(),
                    l.map(|l| format!(" λ{l}")).unwrap_or_default()
                );
                progress(worker, Progress::Start { label, steps: cfg.train.steps });
                let mut on_step = |p: Progress| progress(worker, p);
                let (run, _) = run_one(
                    engine,
                    &per_seed[rig][seed as usize],
                    cfg,
                    &sets[rig][seed as usize],
                    variant,
                    l.unwrap_or(0.0),
                    seed,
                    &mut on_step,
                )?;
                JobOut::Train(run)
            }
            Job::Untrained { rig } => JobOut::Untrained(
                Trainer::new(engine, cfg, Variant::None, 0.0, 0)?.evaluate(&sets[rig][0].test)?,
            ),
            Job::LambdaZero { rig } => {
                let label = format!("{} λ = 0 check", datasets[rig].choice().slug());
                progress(worker, Progress::Start { label, steps: 0 });
                JobOut::LambdaZero(lambda_zero_check(engine, &per_seed[rig][0], cfg, &sets[rig][0])?)
            }
            Job::Oracle { rig, variant } => {
                let label = format!("{} {variant} oracle", datasets[rig].choice().slug());
                progress(worker, Progress::Start { label, steps: 0 });
                let repr = variant.repr().ok_or_else(|| Error::InvalidInput("oracle of none".into()))?;
                JobOut::Oracle(super::oracle::oracle_ratio(engine, &per_seed[rig][0], cfg, repr, 0)?)
            }
        };
        let d = done.fetch_add(1, std::sync::atomic::Ordering::SeqCst) + 1;
        progress(worker, Progress::Done { done: d, total });
        Ok(out)
    })?;
    let mut rigs: Vec<RigRun> = per_seed
        .iter()
        .map(|ds| &ds[0])
        .map(|data| RigRun {
            rig: data.choice().name(),
            config: cfg.clone(),
            seeds: (0..seeds as u64).collect(),
            data_seeds: (0..seeds as u64).map(data_seed).collect(),
            split: (data.train_templates, data.test_templates),
            by_lambda: lambdas.iter().map(|&l| (l, BTreeMap::new())).collect(),
            untrained: BTreeMap::new(),
            visible_share: data.test.visible_share(),
            lambda_zero_bitwise: None,
            oracle_ratio: BTreeMap::new(),
        })
        .collect();
    // The results come in job order, and a variant's jobs are listed in seed order.
    for (job, out) in jobs.iter().zip(outs) {
        match (*job, out) {
            (Job::Train { rig, variant, lambda, .. }, JobOut::Train(run)) => {
                if variant.repr().is_none() {
                    // `none` does not depend on λ: the same runs under every λ.
                    for (_, runs) in &mut rigs[rig].by_lambda {
                        runs.entry(variant).or_default().push(run.clone());
                    }
                } else {
                    rigs[rig].by_lambda[lambda].1.entry(variant).or_default().push(run);
                }
            }
            (Job::Untrained { rig }, JobOut::Untrained(m)) => rigs[rig].untrained = m,
            (Job::LambdaZero { rig }, JobOut::LambdaZero(ok)) => rigs[rig].lambda_zero_bitwise = Some(ok),
            (Job::Oracle { rig, variant }, JobOut::Oracle(r)) => {
                rigs[rig].oracle_ratio.insert(variant, r);
            }
            _ => unreachable!("run_jobs returns each job's own result"),
        }
    }
    Ok(rigs)
}

/// `pair-t` and `relative-t` with λ = 0 against `none` over [`LAMBDA_ZERO_STEPS`] steps,
/// seed 0: the host parameters and the test accuracies must agree bitwise.
pub fn lambda_zero_check(
    engine: &Engine,
    data: &Dataset,
    cfg: &ExperimentConfig,
    sets: &EvalSets,
) -> Result<bool> {
    let mut short = cfg.clone();
    short.train.steps = LAMBDA_ZERO_STEPS.min(cfg.train.steps);
    short.train.evals = 1;
    let mut quiet = |_: Progress| {};
    let (a, ta) = run_one(engine, data, &short, sets, Variant::None, 0.0, 0, &mut quiet)?;
    let pa = ta.host.flat_values()?;
    for v in [Variant::PairT, Variant::RelativeT] {
        let (b, tb) = run_one(engine, data, &short, sets, v, 0.0, 0, &mut quiet)?;
        let pb = tb.host.flat_values()?;
        let same_params = pa.len() == pb.len()
            && pa.iter().zip(&pb).all(|(x, y)| x.to_bits() == y.to_bits() || (*x == 0.0 && *y == 0.0));
        let same_metrics = a.metrics.iter().zip(&b.metrics).all(|((n, x), (m, y))| {
            n == m
                && x.rotation_acc.to_bits() == y.rotation_acc.to_bits()
                && x.camera_center_acc.to_bits() == y.camera_center_acc.to_bits()
                && x.translation_acc.to_bits() == y.translation_acc.to_bits()
        });
        if !(same_params && same_metrics) {
            return Ok(false);
        }
    }
    Ok(true)
}
