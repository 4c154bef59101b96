//! The plateau, a secondary measure pre-registered in protocol amendment 1 (item 6 of
//! docs/experiment.md): whether a run's host has left the mean-pose plateau by step S, and
//! the two-sided Fisher exact test of the fractions of seeds that left it, `none` against a
//! T-Graph variant.
//!
//! A run *has left the plateau by step S* if its mean training `L_ori` over the logged steps
//! in (S − 50, S] is at most [`PLATEAU_DROP`] × its mean over the logged steps in (100, 150]
//! (the plateau's own level in that run, after the warm-up). S = 400 for the 600-step
//! schedule, 2/3 of the steps otherwise. Steps are the 0-based step indices of the logged
//! points (`LossPoint::step`).
use super::config::{ExperimentConfig, Variant};
use super::data::Dataset;
use super::scheduler::data_seed;
use super::trainer::{LossPoint, Progress, Trainer};
use std::collections::BTreeMap;
use tgraph::gpu::Engine;
use tgraph::{Error, Result};

/// "Left" means the late mean is at most this share of the plateau's level.
pub const PLATEAU_DROP: f64 = 0.75;
/// The window of the plateau's level, logged steps in (lo, hi].
pub const PLATEAU_LEVEL: (usize, usize) = (100, 150);
/// The width of the window ending at S.
pub const PLATEAU_WINDOW: usize = 50;
/// The test's level.
pub const PLATEAU_ALPHA: f64 = 0.05;

/// S for a schedule of `steps` steps: 2/3 of the steps (400 for 600), rounded.
pub fn plateau_step(steps: usize) -> usize {
    (2 * steps + 1) / 3
}

fn mean_in(losses: &[LossPoint], lo: usize, hi: usize) -> Option<f64> {
    let v: Vec<f64> = losses.iter().filter(|p| p.step > lo && p.step <= hi).map(|p| p.l_ori as f64).collect();
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

/// Whether the run's `L_ori` curve left the plateau by step `s` (None when a window holds no
/// logged step).
pub fn left_plateau(losses: &[LossPoint], s: usize) -> Option<bool> {
    let level = mean_in(losses, PLATEAU_LEVEL.0, PLATEAU_LEVEL.1)?;
    let late = mean_in(losses, s.saturating_sub(PLATEAU_WINDOW), s)?;
    Some(late <= PLATEAU_DROP * level)
}

/// `ln C(n, k)`.
fn ln_choose(n: u64, k: u64) -> f64 {
    if k > n {
        return f64::NEG_INFINITY;
    }
    let k = k.min(n - k);
    (0..k).map(|i| ((n - i) as f64).ln() - ((i + 1) as f64).ln()).sum()
}

/// The two-sided Fisher exact test of the 2×2 table `[[a, b], [c, d]]` (rows: groups,
/// columns: left / stayed): the probability, under the hypergeometric law with the margins
/// fixed, of every table no more probable than the observed one (relative tolerance 1e-7,
/// as R's `fisher.test`).
pub fn fisher_exact(a: u64, b: u64, c: u64, d: u64) -> f64 {
    let (r1, c1, n) = (a + b, a + c, a + b + c + d);
    let lo = c1.saturating_sub(n - r1);
    let hi = r1.min(c1);
    let ln_p = |x: u64| ln_choose(r1, x) + ln_choose(n - r1, c1 - x) - ln_choose(n, c1);
    let observed = ln_p(a);
    let p: f64 = (lo..=hi).map(ln_p).filter(|&l| l <= observed + 1e-7_f64.ln_1p()).map(f64::exp).sum();
    p.min(1.0)
}

/// One seed's training curve and its plateau measure.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct PlateauSeed {
    /// The model seed (its data seed is the same).
    pub seed: u64,
    /// Mean `L_ori` over the logged steps in (100, 150].
    pub level: Option<f64>,
    /// Mean `L_ori` over the logged steps in (S − 50, S].
    pub late: Option<f64>,
    /// Whether the host left the plateau by step S.
    pub left: Option<bool>,
    /// The logged training losses.
    pub losses: Vec<LossPoint>,
}

/// The plateau measure of a set of runs.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct PlateauResult {
    /// The rig.
    pub rig: String,
    /// Steps of each run.
    pub steps: usize,
    /// S.
    pub s: usize,
    /// λ of the T-Graph variant.
    pub lambda: f64,
    /// Per variant (`none` first), every seed.
    pub runs: BTreeMap<Variant, Vec<PlateauSeed>>,
}

/// Of one variant's seeds: how many left the plateau, of how many measured (a seed whose
/// windows hold no logged step is not measured).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LeftCount {
    /// Seeds that left the plateau.
    pub left: u64,
    /// Seeds measured.
    pub measured: u64,
}

impl PlateauResult {
    /// Seeds that left the plateau, and seeds measured, of one variant.
    pub fn left(&self, v: Variant) -> LeftCount {
        let seeds = self.runs.get(&v).map(Vec::as_slice).unwrap_or(&[]);
        let measured = seeds.iter().filter_map(|s| s.left).collect::<Vec<_>>();
        LeftCount { left: measured.iter().filter(|l| **l).count() as u64, measured: measured.len() as u64 }
    }

    /// The two-sided Fisher exact test of `none` against the T-Graph variant (None without
    /// both).
    pub fn fisher_p(&self) -> Option<f64> {
        let mut vs = self.runs.keys().copied();
        let (a, b) = (vs.next()?, vs.next()?);
        let (LeftCount { left: la, measured: na }, LeftCount { left: lb, measured: nb }) =
            (self.left(a), self.left(b));
        Some(fisher_exact(la, na - la, lb, nb - lb))
    }

    /// The table printed by `tgraph experiment --plateau`.
    pub fn text(&self) -> String {
        use std::fmt::Write;
        let mut o = format!(
            "plateau ({}; pre-registered secondary measure): a run left the mean-pose plateau by step S = {} if its mean training L_ori over the logged steps in ({}, {}] is at most {} × its mean over ({}, {}]; {} steps, λ = {}\n",
            self.rig,
            self.s,
            self.s.saturating_sub(PLATEAU_WINDOW),
            self.s,
            PLATEAU_DROP,
            PLATEAU_LEVEL.0,
            PLATEAU_LEVEL.1,
            self.steps,
            self.lambda
        );
        for (v, seeds) in &self.runs {
            let LeftCount { left: l, measured: n } = self.left(*v);
            let marks: Vec<String> = seeds
                .iter()
                .map(|s| match (s.left, s.level, s.late) {
                    (Some(left), Some(a), Some(b)) => {
                        format!("s{} {} ({:.3} → {:.3})", s.seed, if left { "left" } else { "stayed" }, a, b)
                    }
                    _ => format!("s{} -", s.seed),
                })
                .collect();
            let _ = writeln!(o, "  {:<11} left {l} of {n}: {}", v.as_str(), marks.join(", "));
        }
        if let Some(p) = self.fisher_p() {
            let _ = writeln!(
                o,
                "  two-sided Fisher exact test: p = {p:.4} ({} at {PLATEAU_ALPHA})",
                if p < PLATEAU_ALPHA { "significant" } else { "not significant" }
            );
        }
        o
    }

    /// The JSON of `--plateau --json`.
    pub fn json(&self) -> serde_json::Value {
        let mut variants = serde_json::Map::new();
        for (v, seeds) in &self.runs {
            let LeftCount { left: l, measured: n } = self.left(*v);
            variants.insert(
                v.as_str().into(),
                serde_json::json!({
                    "left": l,
                    "seeds": n,
                    "per_seed": seeds.iter().map(|s| serde_json::json!({
                        "seed": s.seed, "left": s.left, "level": s.level, "late": s.late,
                    })).collect::<Vec<_>>(),
                }),
            );
        }
        let p = self.fisher_p();
        serde_json::json!({
            "rig": self.rig,
            "steps": self.steps,
            "S": self.s,
            "lambda": self.lambda,
            "definition": {
                "level_steps": [PLATEAU_LEVEL.0, PLATEAU_LEVEL.1],
                "window": PLATEAU_WINDOW,
                "drop": PLATEAU_DROP,
            },
            "variants": serde_json::Value::Object(variants),
            "fisher_p": p,
            "alpha": PLATEAU_ALPHA,
            "significant": p.map(|p| p < PLATEAU_ALPHA),
            "curves": self.runs.iter().map(|(v, s)| (v.as_str().to_string(), s.iter().map(|x| &x.losses).collect::<Vec<_>>())).collect::<BTreeMap<_, _>>(),
        })
    }
}

/// Trains `variants` (with the first λ) for `seeds` seeds on `data` (seed s on data seed s),
/// training curves only, and measures the plateau.
pub fn run_plateau(
    engines: &[Engine],
    data: &Dataset,
    cfg: &ExperimentConfig,
    variants: &[Variant],
    seeds: usize,
    progress: &(dyn Fn(usize, Progress) + Sync),
) -> Result<PlateauResult> {
    cfg.validate()?;
    if variants.is_empty() || seeds == 0 {
        return Err(Error::InvalidInput("the plateau needs at least one variant and one seed".into()));
    }
    let lambda = cfg.train.lambdas.first().copied().unwrap_or(1.0);
    let per_seed: Vec<Dataset> =
        (0..seeds as u64).map(|s| data.reseeded(data_seed(s))).collect::<Result<_>>()?;
    let jobs: Vec<(Variant, u64)> =
        variants.iter().flat_map(|v| (0..seeds as u64).map(move |s| (*v, s))).collect();
    let s_step = plateau_step(cfg.train.steps);
    let done = std::sync::atomic::AtomicUsize::new(0);
    let outs = super::workers::run_jobs(engines, &jobs, |engine, worker, &(variant, seed)| {
        let label = format!("{} {variant} s{seed} (curve)", data.choice().slug());
        progress(worker, Progress::Start { label, steps: cfg.train.steps });
        let l = if variant.repr().is_some() { lambda } else { 0.0 };
        let mut trainer = Trainer::new(engine, cfg, variant, l, seed)?;
        let mut on_step = |p: Progress| progress(worker, p);
        let losses = trainer.train_curves(&per_seed[seed as usize], cfg, seed, &mut on_step)?;
        let d = done.fetch_add(1, std::sync::atomic::Ordering::SeqCst) + 1;
        progress(worker, Progress::Done { done: d, total: jobs.len() });
        let level = mean_in(&losses, PLATEAU_LEVEL.0, PLATEAU_LEVEL.1);
        let late = mean_in(&losses, s_step.saturating_sub(PLATEAU_WINDOW), s_step);
        Ok(PlateauSeed { seed, level, late, left: left_plateau(&losses, s_step), losses })
    })?;
    let mut runs: BTreeMap<Variant, Vec<PlateauSeed>> = BTreeMap::new();
    for ((v, _), out) in jobs.iter().zip(outs) {
        runs.entry(*v).or_default().push(out);
    }
    Ok(PlateauResult { rig: data.choice().name(), steps: cfg.train.steps, s: s_step, lambda, runs })
}
