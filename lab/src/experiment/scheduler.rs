//! The runs of an experiment: every variant × seed × λ on every rig on identical data, seeds
//! and hyper-parameters, spread over the workers, with the untrained host, the λ = 0 check
//! and the oracle ratios.
use super::config::{ExperimentConfig, Variant};
use super::data::Dataset;
use super::eval::EvalSets;
use super::fit::ConstantCache;
use super::lambda_zero::lambda_zero_check;
use super::seed_run::{run_one, SeedRun};
use super::trainer::{Progress, Trainer};
use std::collections::BTreeMap;
use tgraph::geometry::metrics::NMetrics;
use tgraph::gpu::Engine;
use tgraph::{Error, Result};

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

/// The data seed of model seed `seed` (data version 3: it follows the model seed).
pub fn data_seed(seed: u64) -> u64 {
    seed
}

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
    // Each seed's per-n constant, once per representation for all its jobs (one cache a rig).
    let constants: Vec<ConstantCache> = datasets.iter().map(|_| ConstantCache::default()).collect();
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
                    &constants[rig],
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
                JobOut::Oracle(super::oracle::oracle_ratio(
                    engine,
                    &per_seed[rig][0],
                    cfg,
                    repr,
                    0,
                    &constants[rig],
                )?)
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
