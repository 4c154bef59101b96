//! What defines an experiment: the variants, the host, the features the T-Graph head reads,
//! the training and evaluation hyper-parameters (identical for every variant) and one rig's
//! whole configuration.
use super::data::DataConfig;
use super::host::TransformerConfig;
use super::model::ModelConfig;
use super::observe::ObserveConfig;
use super::scene::{SceneConfig, MAX_VIEWS};
use std::fmt;
use std::str::FromStr;
use tgraph::ops::adamw::AdamWConfig;
use tgraph::Repr;
use tgraph::{Error, Result};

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

/// Numbers of the oracle features (`oracle::oracle_features`) before the zero padding:
/// 9 + 3 + 1 + 7.
pub const ORACLE_FEATURES: usize = 9 + 3 + 1 + (MAX_VIEWS - 1);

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
    /// How the T-Graph heads record their steps (fusion): not part of the experiment, which
    /// comes out the same either way (docs/performance.md), so not in its JSON. The CLI sets
    /// it from `TGRAPH_FUSED`.
    #[serde(skip)]
    pub head_options: tgraph::HeadOptions,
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
            head_options: tgraph::HeadOptions::default(),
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
        if self.tgraph_features == FeatureTap::Oracle && self.feature_dim() < ORACLE_FEATURES {
            return Err(Error::InvalidInput(format!(
                "--tgraph-features oracle needs a feature width of at least {} (got {})",
                ORACLE_FEATURES,
                self.feature_dim()
            )));
        }
        self.transformer.validate()?;
        self.mlp.validate()
    }
}
