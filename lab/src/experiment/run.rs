//! Training and evaluation: every variant of one rig sees the same training batches, the
//! same initial encoder / pose-head weights and the same hyper-parameters per seed, and is
//! evaluated on one fixed held-out set.
//!
//! One training step — encoder, pose head, T-Graph head, forward, backward and every AdamW
//! step — is one GPU submission; losses are read back only every `log_every` steps.
use super::model::{Baseline, ModelConfig, PoseTargets};
use super::observe::{input_dim, observe, ObserveConfig};
use super::scene::{SceneConfig, SceneSource, Split, MAX_VIEWS};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;
use std::fmt;
use std::str::FromStr;
use std::time::Instant;
use tgraph::batch::{BatchLayout, Repr};
use tgraph::error::{Error, Result};
use tgraph::geometry::metrics::{aggregate_by_n, sequence_metrics, NMetrics, Thresholds};
use tgraph::geometry::pose::Pose;
use tgraph::geometry::targets::{build_targets, TargetOptions};
use tgraph::gpu::Engine;
use tgraph::head::{HeadConfig, TGraphHead};
use tgraph::ops::adamw::AdamWConfig;
use tgraph::tape::Tape;
use tgraph::tensor::Tensor;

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

/// Hyper-parameters of training and evaluation (identical for every variant).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct TrainConfig {
    /// Optimiser steps per variant and seed.
    pub steps: usize,
    /// Sequences per batch B (all of one n, drawn per batch from `n_min..=n_max`).
    pub batch_size: usize,
    /// Fewest views per sequence (n is drawn per batch from `n_min..=n_max`).
    pub n_min: usize,
    /// Most views per sequence.
    pub n_max: usize,
    /// AdamW learning rate (all three parameter sets).
    pub lr: f64,
    /// AdamW weight decay.
    pub weight_decay: f64,
    /// The learning rate is multiplied by 0.1 after this share of the steps.
    pub lr_drop_at: f64,
    /// λ of `L_full = L_ori + λ L_T-Graph`.
    pub lambda: f64,
    /// The T-Graph head's H1 and H2 (official 1024 and 512).
    pub tgraph_hidden: (usize, usize),
    /// Read the losses back every this many steps.
    pub log_every: usize,
    /// Held-out sequences per n.
    pub eval_sequences: usize,
}

impl TrainConfig {
    /// The quick default (one seed, both rigs within minutes on lavapipe; see the README).
    pub fn quick() -> Self {
        TrainConfig {
            steps: 800,
            batch_size: 16,
            n_min: 2,
            n_max: MAX_VIEWS,
            lr: 1e-3,
            weight_decay: 0.01,
            lr_drop_at: 0.8,
            lambda: 1.0,
            tgraph_hidden: (128, 64),
            log_every: 10,
            eval_sequences: 60,
        }
    }

    /// The longer run of `--full`.
    pub fn full() -> Self {
        TrainConfig { steps: 3000, eval_sequences: 200, ..Self::quick() }
    }

    /// Checks ranges.
    pub fn validate(&self) -> Result<()> {
        if self.batch_size == 0 || self.log_every == 0 || self.eval_sequences == 0 {
            return Err(Error::InvalidInput(
                "batch size, log interval and eval sequences must be ≥ 1".into(),
            ));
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
        let f = [self.lr, self.weight_decay, self.lr_drop_at, self.lambda];
        if f.iter().any(|v| !v.is_finite() || *v < 0.0) {
            return Err(Error::InvalidInput("lr, weight decay, lr drop and λ must be finite and ≥ 0".into()));
        }
        Ok(())
    }

    fn adamw(&self, step: usize) -> AdamWConfig {
        let drop = (step as f64) >= self.lr_drop_at * self.steps as f64;
        AdamWConfig {
            lr: if drop { 0.1 * self.lr } else { self.lr },
            weight_decay: self.weight_decay,
            ..Default::default()
        }
    }
}

/// Everything that defines one rig's experiment.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct ExperimentConfig {
    /// Rigs and landmarks.
    pub scene: SceneConfig,
    /// Observation noise.
    pub observe: ObserveConfig,
    /// Optimisation and evaluation.
    pub train: TrainConfig,
    /// Encoder / pose-head widths (`input_dim` follows `scene.landmarks`).
    pub encoder_hidden: usize,
    /// Feature width D (the T-Graph head's per-camera input).
    pub feature_dim: usize,
    /// Pose-head hidden width.
    pub pose_hidden: usize,
}

impl ExperimentConfig {
    /// The quick default.
    pub fn quick() -> Self {
        let m = ModelConfig::new(0);
        ExperimentConfig {
            scene: SceneConfig::default(),
            observe: ObserveConfig::default(),
            train: TrainConfig::quick(),
            encoder_hidden: m.encoder_hidden,
            feature_dim: m.feature_dim,
            pose_hidden: m.pose_hidden,
        }
    }

    /// The baseline's sizes.
    pub fn model(&self) -> ModelConfig {
        ModelConfig {
            input_dim: input_dim(self.scene.landmarks),
            encoder_hidden: self.encoder_hidden,
            feature_dim: self.feature_dim,
            pose_hidden: self.pose_hidden,
            negative_slope: 0.01,
        }
    }

    /// Checks every part.
    pub fn validate(&self) -> Result<()> {
        self.scene.validate()?;
        self.observe.validate()?;
        self.train.validate()?;
        self.model().validate()
    }
}

/// A batch of scenes ready for the GPU.
#[derive(Clone, Debug)]
pub struct Batch {
    /// `B` sequences of `n` cameras.
    pub layout: BatchLayout,
    /// `[N, D_in]`.
    pub observations: Vec<f32>,
    /// Ground truth, in each scene's random world frame.
    pub poses: Vec<Pose>,
    /// Camera 0's distance to the scene centre, per sequence.
    pub scales: Vec<f64>,
}

impl Batch {
    /// `b` fresh scenes of `n` cameras each.
    pub fn draw(
        source: &SceneSource,
        observe_cfg: &ObserveConfig,
        n: usize,
        b: usize,
        split: Split,
        rng: &mut ChaCha8Rng,
    ) -> Result<Batch> {
        let mut observations = Vec::new();
        let mut poses = Vec::with_capacity(n * b);
        let mut scales = Vec::with_capacity(b);
        for _ in 0..b {
            let scene = source.scene(n, split, rng)?;
            observe(&scene, source.config(), observe_cfg, rng, &mut observations);
            scales.push(scene.scale());
            poses.extend_from_slice(&scene.poses);
        }
        Ok(Batch { layout: BatchLayout::uniform(b, n)?, observations, poses, scales })
    }
}

/// The fixed held-out set: `count` test scenes for each n in `n_min..=n_max`.
#[derive(Clone, Debug)]
pub struct EvalSet {
    /// One batch per n, in increasing n.
    pub batches: Vec<Batch>,
}

/// Seed of the held-out set: the same for every variant and model seed.
pub const EVAL_SEED: u64 = 0x0e7a_15e7;

impl EvalSet {
    /// Draws the held-out set (seeded by [`EVAL_SEED`], split [`Split::Test`]).
    pub fn new(source: &SceneSource, observe_cfg: &ObserveConfig, train: &TrainConfig) -> Result<EvalSet> {
        let mut rng = ChaCha8Rng::seed_from_u64(EVAL_SEED);
        let batches = (train.n_min..=train.n_max)
            .map(|n| Batch::draw(source, observe_cfg, n, train.eval_sequences, Split::Test, &mut rng))
            .collect::<Result<_>>()?;
        Ok(EvalSet { batches })
    }
}

/// One logged point of a loss curve (losses of the batch before that step's update).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct LossPoint {
    /// Step index (0-based).
    pub step: usize,
    /// Views per sequence of that batch (the losses depend on n: `L_T-Graph` carries
    /// k = n / P, and more views make `L_ori` no easier).
    pub n: usize,
    /// `L_ori` (rotation + translation).
    pub l_ori: f32,
    /// `L_T-Graph` (unweighted), for the T-Graph variants.
    pub l_tgraph: Option<f32>,
}

/// The outcome of training one variant with one seed.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct SeedRun {
    /// The model seed (initial weights and training batches).
    pub seed: u64,
    /// Held-out accuracies per n.
    pub metrics: BTreeMap<usize, NMetrics>,
    /// Losses logged every `log_every` steps.
    pub losses: Vec<LossPoint>,
    /// Wall-clock seconds of training (evaluation excluded).
    pub train_seconds: f64,
}

/// What the caller hears during training.
#[derive(Clone, Copy, Debug)]
pub enum Progress {
    /// A training step was recorded.
    Step {
        /// 1-based index of the step.
        step: usize,
        /// Steps of this run.
        steps: usize,
    },
}

/// Seed of step `step`'s batch for model seed `seed` (SplitMix64 of both, so neighbouring
/// seeds and steps give unrelated streams).
fn batch_seed(seed: u64, step: u64) -> u64 {
    let mut z = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ step.wrapping_add(0x632b_e59b_d9b4_e019);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The model being trained: the baseline and, for the T-Graph variants, the head.
pub struct Trainer {
    engine: Engine,
    /// Which variant this trainer trains.
    pub variant: Variant,
    /// Encoder and pose head.
    pub baseline: Baseline,
    /// The T-Graph head (T-Graph variants only).
    pub head: Option<TGraphHead>,
    cfg: TrainConfig,
}

impl Trainer {
    /// Fresh weights for `seed`: the baseline's initialisation depends on the seed only, so
    /// every variant starts from the same encoder and pose head.
    pub fn new(engine: &Engine, cfg: &ExperimentConfig, variant: Variant, seed: u64) -> Result<Trainer> {
        cfg.validate()?;
        let t = &cfg.train;
        let baseline = Baseline::new(engine, cfg.model(), t.adamw(0), batch_seed(seed, u64::MAX))?;
        let head = match variant.repr() {
            None => None,
            Some(repr) => {
                let mut hc = HeadConfig::new(cfg.feature_dim, t.tgraph_hidden.0, t.tgraph_hidden.1, repr);
                hc.loss_weight = t.lambda;
                hc.adamw = t.adamw(0);
                hc.seed = batch_seed(seed, u64::MAX - 1);
                Some(TGraphHead::new(engine, hc)?)
            }
        };
        Ok(Trainer { engine: engine.clone(), variant, baseline, head, cfg: t.clone() })
    }

    /// One training step (one submission). Returns `(L_ori, L_T-Graph)` when `read` is set.
    pub fn step(&mut self, batch: &Batch, step: usize, read: bool) -> Result<Option<(f32, Option<f32>)>> {
        let adamw = self.cfg.adamw(step);
        self.baseline.set_adamw(adamw);
        let targets = PoseTargets::new(&batch.poses, &batch.layout, &batch.scales)?;
        let tg = match (&self.head, self.variant.repr()) {
            (Some(_), Some(repr)) => {
                Some(build_targets(&batch.poses, &batch.layout, repr, &TargetOptions::default())?)
            }
            _ => None,
        };
        let n = batch.layout.num_cameras();
        let d_in = self.baseline.config().input_dim;
        let mut cmds = self.engine.commands("experiment step");
        let mut tape = Tape::new(&self.engine);
        let x = tape.input(Tensor::from_host(&self.engine, &batch.observations, n, d_in)?, false);
        let (fwd, ori) = self.baseline.record_loss(&mut tape, &mut cmds, x, &batch.layout, &targets)?;
        let tg_loss = match (&mut self.head, &tg) {
            (Some(head), Some(t)) => {
                head.set_adamw(adamw);
                Some(head.record_loss(
                    &mut tape,
                    &mut cmds,
                    fwd.features,
                    &batch.layout,
                    &t.targets,
                    &t.mask,
                )?)
            }
            _ => None,
        };
        tape.backward(&mut cmds)?;
        self.baseline.update(&mut cmds)?;
        if let Some(head) = &mut self.head {
            head.update(&mut cmds)?;
        }
        let ids = if read {
            let r = cmds.readback(&tape.value(ori.rotation).exact_binding())?;
            let t = cmds.readback(&tape.value(ori.translation).exact_binding())?;
            let g = match tg_loss {
                Some(v) => Some(cmds.readback(&tape.value(v).exact_binding())?),
                None => None,
            };
            Some((r, t, g))
        } else {
            None
        };
        let done = cmds.submit()?;
        let Some((r, t, g)) = ids else { return Ok(None) };
        let first = |v: Vec<f32>| v.first().copied().unwrap_or(f32::NAN);
        let l_ori = first(done.read_f32(r)?) + first(done.read_f32(t)?);
        let l_tg = match g {
            Some(id) => Some(first(done.read_f32(id)?)),
            None => None,
        };
        Ok(Some((l_ori, l_tg)))
    }

    /// Trains for `cfg.steps` steps on the batches of `seed`, logging losses.
    pub fn train(
        &mut self,
        source: &SceneSource,
        observe_cfg: &ObserveConfig,
        seed: u64,
        progress: &mut dyn FnMut(Progress),
    ) -> Result<Vec<LossPoint>> {
        let steps = self.cfg.steps;
        let mut losses = Vec::new();
        for step in 0..steps {
            let mut rng = ChaCha8Rng::seed_from_u64(batch_seed(seed, step as u64));
            let n = rng.random_range(self.cfg.n_min..=self.cfg.n_max);
            let batch = Batch::draw(source, observe_cfg, n, self.cfg.batch_size, Split::Train, &mut rng)?;
            let read = step % self.cfg.log_every == 0 || step + 1 == steps;
            if let Some((l_ori, l_tgraph)) = self.step(&batch, step, read)? {
                if !l_ori.is_finite() {
                    return Err(Error::Anomaly {
                        op: "experiment step".into(),
                        tensor: format!("L_ori = {l_ori} at step {step}"),
                        phase: "forward".into(),
                    });
                }
                losses.push(LossPoint { step, n, l_ori, l_tgraph });
            }
            progress(Progress::Step { step: step + 1, steps });
        }
        Ok(losses)
    }

    /// Held-out accuracies per n of the baseline's predictions (the T-Graph head is a
    /// training-time branch; it does not predict poses).
    pub fn evaluate(&mut self, eval: &EvalSet) -> Result<BTreeMap<usize, NMetrics>> {
        let th = Thresholds::default();
        let mut seqs = Vec::new();
        for b in &eval.batches {
            let pred = self.baseline.predict(&b.layout, &b.observations)?;
            for s in 0..b.layout.num_sequences() {
                let c = b.layout.cameras(s);
                seqs.push(sequence_metrics(&pred[c.clone()], &b.poses[c], &th, None)?);
            }
        }
        Ok(aggregate_by_n(&seqs))
    }
}

/// All runs of one rig.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct RigRun {
    /// The rig's name (`orbit`, `facade` or the file).
    pub rig: String,
    /// The configuration every variant used.
    pub config: ExperimentConfig,
    /// Seeds used (0..K).
    pub seeds: Vec<u64>,
    /// Per variant, one run per seed.
    pub runs: BTreeMap<Variant, Vec<SeedRun>>,
    /// Accuracies of the untrained model (seed 0), for reference.
    pub untrained: BTreeMap<usize, NMetrics>,
    /// Share of visible landmark slots in the held-out observations.
    pub visible_share: f64,
}

impl serde::Serialize for Variant {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.serialize_str(self.as_str())
    }
}

/// Runs every variant × seed on one rig: identical data, seeds and hyper-parameters.
pub fn run_rig(
    engine: &Engine,
    source: &SceneSource,
    cfg: &ExperimentConfig,
    variants: &[Variant],
    seeds: usize,
    on_start: &mut dyn FnMut(Variant, u64),
    progress: &mut dyn FnMut(Progress),
) -> Result<RigRun> {
    cfg.validate()?;
    if variants.is_empty() || seeds == 0 {
        return Err(Error::InvalidInput("need at least one variant and one seed".into()));
    }
    let eval = EvalSet::new(source, &cfg.observe, &cfg.train)?;
    let visible_share = visible_share(&eval);
    let untrained = Trainer::new(engine, cfg, Variant::None, 0)?.evaluate(&eval)?;
    let mut runs: BTreeMap<Variant, Vec<SeedRun>> = BTreeMap::new();
    for seed in 0..seeds as u64 {
        for &v in variants {
            on_start(v, seed);
            let mut trainer = Trainer::new(engine, cfg, v, seed)?;
            let t0 = Instant::now();
            let losses = trainer.train(source, &cfg.observe, seed, progress)?;
            // Wait for the queue so the time covers the GPU work too.
            engine.wait()?;
            let train_seconds = t0.elapsed().as_secs_f64();
            let metrics = trainer.evaluate(&eval)?;
            runs.entry(v).or_default().push(SeedRun { seed, metrics, losses, train_seconds });
        }
    }
    Ok(RigRun {
        rig: source.choice().name(),
        config: cfg.clone(),
        seeds: (0..seeds as u64).collect(),
        runs,
        untrained,
        visible_share,
    })
}

fn visible_share(eval: &EvalSet) -> f64 {
    let (mut vis, mut all) = (0usize, 0usize);
    for b in &eval.batches {
        for flag in b.observations.iter().skip(2).step_by(3) {
            vis += (*flag > 0.5) as usize;
            all += 1;
        }
    }
    vis as f64 / all.max(1) as f64
}
