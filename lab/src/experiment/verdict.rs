//! The pre-registered verdict (see `docs/experiment.md`, fixed before any T-Graph run).
//!
//! Primary measure: per seed, the difference to `none` (same seed, same batches, same initial
//! host) of the camera-centre accuracy @0.2 averaged over n = 3..8 on the unseen test
//! templates at the early-stopped step; its mean over seeds with a 95 % t-interval. Rotation
//! and translation accuracy likewise. The rule, in this order:
//!
//! 1. **reproduced** if the interval lies above 0 and neither rotation nor translation shows
//!    a significant loss (an interval entirely below 0);
//! 2. else **refuted** if the interval lies below +0.01 while the checks hold: the baseline
//!    overfits (training-probe camera-centre accuracy at least [`OVERFIT_GAP`] above test)
//!    and is not saturated (test accuracy at most [`SATURATED`]), the T-Graph head fits its
//!    training targets clearly better than a constant (loss ratio below [`FIT_RATIO`]), and
//!    λ = 0 reproduces `none` bitwise;
//! 3. else **untestable** if the variant's oracle ratio (the head trained alone on the
//!    ground-truth features, protocol amendment 1) is at least [`FIT_RATIO`]: its targets
//!    cannot be learnt here even from the ground truth;
//! 4. else **inconclusive**, with the number of seeds that would resolve it at the observed
//!    spread.
//!
//! The fit ratios (head and oracle) compare with the best per-n constant (`super::fit`).
use super::config::Variant;
use super::eval::mean_3_8;
use super::scheduler::VariantRuns;
use super::seed_run::SeedRun;
use std::collections::BTreeMap;
use tgraph::geometry::metrics::NMetrics;

/// The smallest effect worth having: "refuted" needs the interval below this.
pub const MIN_EFFECT: f64 = 0.01;
/// The baseline overfits when its training-probe camera-centre accuracy exceeds the test one
/// by at least this much.
pub const OVERFIT_GAP: f64 = 0.05;
/// The baseline is saturated above this test camera-centre accuracy.
pub const SATURATED: f64 = 0.9;
/// The head fits its targets "clearly better than a constant" below this loss ratio.
pub const FIT_RATIO: f64 = 0.8;
/// Seeds beyond which "would resolve" is not worth stating.
pub const MAX_SEEDS: usize = 1000;

/// The verdict of one variant.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Verdict {
    /// The 95 % interval lies above 0, no significant loss in rotation or translation.
    Reproduced,
    /// The interval lies below +0.01 and every check holds.
    Refuted,
    /// Neither, and the oracle ratio is at least [`FIT_RATIO`].
    Untestable,
    /// None of the above.
    Inconclusive,
}

impl Verdict {
    /// `reproduced`, `refuted`, `untestable` or `inconclusive`.
    pub fn as_str(self) -> &'static str {
        match self {
            Verdict::Reproduced => "reproduced",
            Verdict::Refuted => "refuted",
            Verdict::Untestable => "untestable",
            Verdict::Inconclusive => "inconclusive",
        }
    }
}

/// A mean over seeds with its 95 % t-interval.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Interval {
    /// Mean of the per-seed differences.
    pub mean: f64,
    /// Sample standard deviation (NaN for one seed).
    pub std: f64,
    /// `[lo, hi]` (infinite for one seed).
    pub ci95: [f64; 2],
    /// Seeds.
    pub k: usize,
}

/// The two-sided 95 % quantile of Student's t with `df` degrees of freedom.
pub fn t975(df: usize) -> f64 {
    const T: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145,
        2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048,
        2.045, 2.042,
    ];
    match df {
        0 => f64::INFINITY,
        d if d <= 30 => T[d - 1],
        // Beyond the table: the normal quantile plus the first correction term.
        d => 1.959_964 + 2.37 / d as f64,
    }
}

/// Mean and 95 % t-interval of `values`.
pub fn interval(values: &[f64]) -> Interval {
    let k = values.len();
    let mean = values.iter().sum::<f64>() / k.max(1) as f64;
    if k < 2 {
        return Interval { mean, std: f64::NAN, ci95: [f64::NEG_INFINITY, f64::INFINITY], k };
    }
    let std = (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (k - 1) as f64).sqrt();
    let h = t975(k - 1) * std / (k as f64).sqrt();
    Interval { mean, std, ci95: [mean - h, mean + h], k }
}

/// Which accuracy.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Acc {
    /// Rotation @15°.
    Rotation,
    /// Camera centre @0.2.
    CameraCenter,
    /// Translation @0.2.
    Translation,
}

impl Acc {
    /// In JSON order.
    pub const ALL: [Acc; 3] = [Acc::CameraCenter, Acc::Rotation, Acc::Translation];

    /// The JSON key.
    pub fn key(self) -> &'static str {
        match self {
            Acc::Rotation => "rotation_acc",
            Acc::CameraCenter => "camera_center_acc",
            Acc::Translation => "translation_acc",
        }
    }

    /// The value in one n's metrics.
    pub fn of(self, m: &NMetrics) -> f64 {
        match self {
            Acc::Rotation => m.rotation_acc,
            Acc::CameraCenter => m.camera_center_acc,
            Acc::Translation => m.translation_acc,
        }
    }
}

/// One accuracy of one run averaged over n = 3..8 (test, early-stopped step).
pub fn summary(run: &SeedRun, acc: Acc) -> f64 {
    mean_3_8(&run.metrics, |m| acc.of(m))
}

/// The paired differences of one variant to `none`.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Paired {
    /// Camera-centre accuracy (the primary measure).
    pub camera_center: Interval,
    /// Rotation accuracy.
    pub rotation: Interval,
    /// Translation accuracy.
    pub translation: Interval,
    /// Per-seed camera-centre differences.
    pub per_seed: Vec<f64>,
}

/// The checks the rule needs besides the intervals.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Checks {
    /// `none`'s test camera-centre accuracy (mean over n = 3..8 and seeds).
    pub baseline_test: f64,
    /// `none`'s training-probe camera-centre accuracy at the same step.
    pub baseline_train: f64,
    /// Training probe − test ≥ [`OVERFIT_GAP`].
    pub overfits: bool,
    /// Test ≤ [`SATURATED`].
    pub not_saturated: bool,
    /// Per variant: `L_T-Graph` / the per-n constant's loss over the last fifth of training
    /// (mean over seeds).
    pub fit_ratio: BTreeMap<Variant, f64>,
    /// Per variant: the oracle ratio (the head alone on the oracle features, seed 0).
    pub oracle_ratio: BTreeMap<Variant, f64>,
    /// λ = 0 reproduced `none` bitwise (None: not checked in this run).
    pub lambda_zero_bitwise: Option<bool>,
}

/// Verdict of one variant with its reason.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Decision {
    /// The verdict.
    pub verdict: Verdict,
    /// Why, in a sentence.
    pub reason: String,
    /// Seeds that would resolve an inconclusive result at the observed mean and spread
    /// (None: not inconclusive, or more seeds would not help).
    pub seeds_needed: Option<usize>,
}

impl Decision {
    /// A verdict the rule settles on (no seeds needed): the camera-centre interval, then `rest`.
    fn settled(verdict: Verdict, cc: &Interval, rest: &str) -> Decision {
        Decision { verdict, reason: interval_text(cc) + rest, seeds_needed: None }
    }
}

/// How every decision's reason begins: the camera-centre interval.
fn interval_text(cc: &Interval) -> String {
    format!("95 % interval [{:+.4}, {:+.4}]", cc.ci95[0], cc.ci95[1])
}

/// Same-seed differences to `none` of every T-Graph variant.
pub fn paired(runs: &VariantRuns) -> BTreeMap<Variant, Paired> {
    let mut out = BTreeMap::new();
    let Some(base) = runs.get(&Variant::None) else { return out };
    for (v, seeds) in runs {
        if v.repr().is_none() {
            continue;
        }
        let diffs = |acc: Acc| -> Vec<f64> {
            seeds
                .iter()
                .filter_map(|r| {
                    base.iter().find(|b| b.seed == r.seed).map(|b| summary(r, acc) - summary(b, acc))
                })
                .collect()
        };
        let cc = diffs(Acc::CameraCenter);
        out.insert(
            *v,
            Paired {
                camera_center: interval(&cc),
                rotation: interval(&diffs(Acc::Rotation)),
                translation: interval(&diffs(Acc::Translation)),
                per_seed: cc,
            },
        );
    }
    out
}

/// The checks of one set of runs.
pub fn checks(
    runs: &VariantRuns,
    lambda_zero_bitwise: Option<bool>,
    oracle_ratio: &BTreeMap<Variant, f64>,
) -> Checks {
    let base = runs.get(&Variant::None).map(Vec::as_slice).unwrap_or(&[]);
    let k = base.len().max(1) as f64;
    let baseline_test = base.iter().map(|r| summary(r, Acc::CameraCenter)).sum::<f64>() / k;
    let baseline_train =
        base.iter().map(|r| mean_3_8(&r.train_metrics, |m| m.camera_center_acc)).sum::<f64>() / k;
    let fit_ratio = runs
        .iter()
        .filter(|(v, _)| v.repr().is_some())
        .filter_map(|(v, seeds)| {
            let r: Vec<f64> = seeds.iter().filter_map(SeedRun::tgraph_fit).collect();
            (!r.is_empty()).then(|| (*v, r.iter().sum::<f64>() / r.len() as f64))
        })
        .collect();
    Checks {
        baseline_test,
        baseline_train,
        overfits: !base.is_empty() && baseline_train - baseline_test >= OVERFIT_GAP,
        not_saturated: !base.is_empty() && baseline_test <= SATURATED,
        fit_ratio,
        oracle_ratio: oracle_ratio.clone(),
        lambda_zero_bitwise,
    }
}

/// Seeds k at which the 95 % half-width `t(k−1) σ / √k` falls below `margin` (None beyond
/// [`MAX_SEEDS`] or for a spread that is not finite).
pub fn seeds_for(std: f64, margin: f64) -> Option<usize> {
    if !(std.is_finite() && margin > 0.0) {
        return None;
    }
    (2..=MAX_SEEDS).find(|&k| t975(k - 1) * std / (k as f64).sqrt() < margin)
}

/// Applies the rule to one variant.
pub fn decide(p: &Paired, c: &Checks, v: Variant) -> Decision {
    let cc = &p.camera_center;
    let loss = |i: &Interval| i.ci95[1] < 0.0;
    if cc.ci95[0] > 0.0 && !loss(&p.rotation) && !loss(&p.translation) {
        return Decision::settled(
            Verdict::Reproduced,
            cc,
            " above 0, no significant rotation or translation loss",
        );
    }
    let fit = c.fit_ratio.get(&v).copied();
    let mut failed = Vec::new();
    if !c.overfits {
        failed.push(format!(
            "the baseline does not overfit (train {:.3} vs test {:.3})",
            c.baseline_train, c.baseline_test
        ));
    }
    if !c.not_saturated {
        failed.push(format!("the baseline is saturated (test {:.3})", c.baseline_test));
    }
    match fit {
        Some(f) if f < FIT_RATIO => {}
        Some(f) => failed
            .push(format!("the T-Graph head fits no better than the per-n constant (loss ratio {f:.2})")),
        None => failed.push("the T-Graph head's fit was not measured".into()),
    }
    match c.lambda_zero_bitwise {
        Some(true) => {}
        Some(false) => failed.push("λ = 0 did not reproduce none bitwise".into()),
        None => failed.push("λ = 0 was not checked".into()),
    }
    if cc.ci95[1] < MIN_EFFECT && failed.is_empty() {
        return Decision::settled(Verdict::Refuted, cc, &format!(" below +{MIN_EFFECT}, every check holds"));
    }
    if let Some(o) = c.oracle_ratio.get(&v).copied().filter(|o| *o >= FIT_RATIO) {
        return Decision::settled(
            Verdict::Untestable,
            cc,
            &format!(
                "; the oracle ratio {o:.2} is not below {FIT_RATIO}: even from the ground truth the head fits its targets no better than the per-n constant here"
            ),
        );
    }
    // Seeds that would move the interval past 0 (towards reproduced) or below +0.01
    // (towards refuted) at the observed mean and spread.
    let up = (cc.mean > 0.0).then(|| seeds_for(cc.std, cc.mean)).flatten();
    let down = (cc.mean < MIN_EFFECT && failed.is_empty())
        .then(|| seeds_for(cc.std, MIN_EFFECT - cc.mean))
        .flatten();
    let seeds_needed = match (up, down) {
        (Some(a), Some(b)) => Some(a.min(b)),
        (a, b) => a.or(b),
    }
    .filter(|k| *k > cc.k);
    let mut reason = interval_text(cc);
    if cc.ci95[0] > 0.0 {
        reason.push_str(" above 0 but a significant rotation or translation loss");
    }
    if !failed.is_empty() {
        reason.push_str(&format!("; checks fail: {}", failed.join("; ")));
    }
    match seeds_needed {
        Some(k) => reason.push_str(&format!("; about {k} seeds would resolve it at this spread")),
        None if failed.is_empty() => reason.push_str("; more seeds would not resolve it at this spread"),
        None => {}
    }
    Decision { verdict: Verdict::Inconclusive, reason, seeds_needed }
}
