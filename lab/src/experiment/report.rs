//! Paper-style tables, the verdict and the JSON result of an experiment (its plots:
//! figures.rs).
//!
//! Statistics over seeds: the mean and the sample standard deviation (n − 1 in the
//! denominator; 0 for a single seed) of each per-n accuracy; paired differences and their
//! 95 % t-intervals in `super::verdict`.
use super::config::Variant;
use super::eval::mean_3_8;
use super::scheduler::{RigRun, VariantRuns};
use super::seed_run::SeedRun;
use super::verdict::{self, Acc, Checks, Decision, Interval, Paired, Verdict};
use serde_json::{json, Map, Value};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;
use tgraph::geometry::metrics::NMetrics;
use tgraph::{Error, Result};

/// The three accuracies, in table order.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Metric {
    /// Rotation accuracy @15°.
    Rotation,
    /// Camera-centre accuracy @0.2.
    CameraCenter,
    /// Translation accuracy @0.2.
    Translation,
}

impl Metric {
    /// All metrics in table order.
    pub const ALL: [Metric; 3] = [Metric::Rotation, Metric::CameraCenter, Metric::Translation];

    /// The JSON key.
    pub fn key(self) -> &'static str {
        self.acc().key()
    }

    /// The table heading.
    pub fn title(self) -> &'static str {
        match self {
            Metric::Rotation => "rotation accuracy @15°",
            Metric::CameraCenter => "camera-centre accuracy @0.2",
            Metric::Translation => "translation accuracy @0.2",
        }
    }

    fn acc(self) -> Acc {
        match self {
            Metric::Rotation => Acc::Rotation,
            Metric::CameraCenter => Acc::CameraCenter,
            Metric::Translation => Acc::Translation,
        }
    }

    fn of(self, m: &NMetrics) -> f64 {
        self.acc().of(m)
    }
}

/// Mean and sample standard deviation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Stat {
    /// Mean over seeds.
    pub mean: f64,
    /// Sample standard deviation over seeds (0 for one seed).
    pub std: f64,
}

const NAN_STAT: Stat = Stat { mean: f64::NAN, std: f64::NAN };

fn stat(values: &[f64]) -> Stat {
    let k = values.len();
    if k == 0 {
        return NAN_STAT;
    }
    let mean = values.iter().sum::<f64>() / k as f64;
    let std = if k > 1 {
        (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (k - 1) as f64).sqrt()
    } else {
        0.0
    };
    Stat { mean, std }
}

/// `summary[variant][n][metric]` over seeds.
pub type Summary = BTreeMap<Variant, BTreeMap<usize, [Stat; 3]>>;

/// Mean ± std over seeds of every accuracy, per variant and n, of the metrics `pick` selects
/// (test at the early-stopped step: `|r| &r.metrics`).
pub fn summarize_by(runs: &VariantRuns, pick: impl Fn(&SeedRun) -> &BTreeMap<usize, NMetrics>) -> Summary {
    let mut out = Summary::new();
    for (v, seeds) in runs {
        let ns: Vec<usize> = seeds.first().map(|s| pick(s).keys().copied().collect()).unwrap_or_default();
        let per_n = out.entry(*v).or_default();
        for n in ns {
            let stats = Metric::ALL.map(|m| {
                let vals: Vec<f64> = seeds.iter().filter_map(|s| pick(s).get(&n)).map(|x| m.of(x)).collect();
                stat(&vals)
            });
            per_n.insert(n, stats);
        }
    }
    out
}

/// Test accuracies at the early-stopped step.
pub fn summarize(runs: &VariantRuns) -> Summary {
    summarize_by(runs, |r| &r.metrics)
}

/// Values within this of the best count as tied (printed accuracies have 3 decimals).
const TIE: f64 = 5e-4;

/// The mean over n = 3..8 of one metric per seed, then mean ± std over seeds.
fn mean_over_n(seeds: &[SeedRun], pick: impl Fn(&SeedRun) -> &BTreeMap<usize, NMetrics>, m: Metric) -> Stat {
    stat(&seeds.iter().map(|s| mean_3_8(pick(s), |x| m.of(x))).collect::<Vec<_>>())
}

pub(super) fn lambda_label(l: f64) -> String {
    // "1", "0.3", "3": the shortest text that reads back as the same value.
    let s = format!("{l}");
    s
}

/// The paper-style table of one λ: one block per metric (unseen test templates, early-stopped
/// step), variants as rows, n = 2..8 as columns plus the mean over n = 3..8; the best value of
/// each column is marked with `*`. Then the last step, the training probe and the steps
/// early stopping chose.
pub fn table_of(run: &RigRun, lambda: f64, runs: &VariantRuns) -> String {
    let summary = summarize(runs);
    let seeds = run.seeds.len();
    let ns: Vec<usize> = summary.values().next().map(|m| m.keys().copied().collect()).unwrap_or_default();
    let cell = |s: Stat| {
        if seeds > 1 {
            format!("{:.3}±{:.3}", s.mean, s.std)
        } else {
            format!("{:.3}", s.mean)
        }
    };
    let width = if seeds > 1 { 13 } else { 7 };
    let t = &run.config.train;
    let mut out = String::new();
    let _ = writeln!(
        out,
        "{} — host {}, {} step(s), {} seed(s), batch {}, λ = {}, T-Graph reads {} features; {} training / {} unseen test templates, {} test sequences per n (unseen templates, early-stopped step; mean{} over seeds; * = best in column)",
        run.rig,
        run.config.host.as_str(),
        t.steps,
        seeds,
        t.batch_size,
        lambda_label(lambda),
        match run.config.tgraph_features {
            super::config::FeatureTap::Post => "post-transformer",
            super::config::FeatureTap::Pre => "pre-transformer",
            super::config::FeatureTap::Oracle => "oracle",
        },
        run.split.0,
        run.split.1,
        t.eval_sequences,
        if seeds > 1 { " ± std" } else { "" }
    );
    for (mi, metric) in Metric::ALL.iter().enumerate() {
        let _ = writeln!(out, "\n{}", metric.title());
        let mut head = format!("{:<12}", "n");
        for n in &ns {
            let _ = write!(head, " {:>w$}", n, w = width + 1);
        }
        let _ = write!(head, " {:>w$}", "mean 3-8", w = width + 1);
        let _ = writeln!(out, "{head}");
        let cols: Vec<Vec<(Variant, Stat)>> = (0..=ns.len())
            .map(|c| {
                summary
                    .iter()
                    .map(|(v, per_n)| {
                        let s = if c < ns.len() {
                            per_n.get(&ns[c]).map(|x| x[mi]).unwrap_or(NAN_STAT)
                        } else {
                            mean_over_n(
                                runs.get(v).map(Vec::as_slice).unwrap_or(&[]),
                                |r| &r.metrics,
                                *metric,
                            )
                        };
                        (*v, s)
                    })
                    .collect()
            })
            .collect();
        for v in summary.keys() {
            let mut line = format!("{:<12}", v.as_str());
            for col in &cols {
                let best = col.iter().map(|(_, s)| s.mean).fold(f64::NEG_INFINITY, f64::max);
                let s = col.iter().find(|(w, _)| w == v).map(|(_, s)| *s).unwrap_or(NAN_STAT);
                let mark = if col.len() > 1 && s.mean >= best - TIE { "*" } else { " " };
                let _ = write!(line, " {:>w$}{mark}", cell(s), w = width);
            }
            let _ = writeln!(out, "{line}");
        }
    }
    let _ = writeln!(
        out,
        "\nmeans over n = 3..8 (rotation / camera centre / translation): test at the early-stopped step | test at the last step | training probe at the early-stopped step; early-stopped steps"
    );
    for (v, seeds) in runs {
        let f = |pick: &dyn Fn(&SeedRun) -> &BTreeMap<usize, NMetrics>| {
            Metric::ALL.map(|m| mean_over_n(seeds, pick, m).mean).map(|x| format!("{x:.3}")).join(" / ")
        };
        let steps: Vec<String> = seeds.iter().map(|s| s.best_step.to_string()).collect();
        let _ = writeln!(
            out,
            "{:<12} {} | {} | {}; steps {}",
            v.as_str(),
            f(&|r| &r.metrics),
            f(&|r| &r.last),
            f(&|r| &r.train_metrics),
            steps.join(", ")
        );
    }
    let u = &run.untrained;
    if !u.is_empty() {
        let _ = writeln!(
            out,
            "untrained host (mean over n = 3..8): rotation {:.3}, camera centre {:.3}, translation {:.3}; visible landmarks {:.0}%",
            mean_3_8(u, |x| x.rotation_acc),
            mean_3_8(u, |x| x.camera_center_acc),
            mean_3_8(u, |x| x.translation_acc),
            100.0 * run.visible_share
        );
    }
    out
}

/// Every λ's table.
pub fn table(run: &RigRun) -> String {
    run.by_lambda.iter().map(|(l, r)| table_of(run, *l, r)).collect::<Vec<_>>().join("\n")
}

/// Paired statistics, checks and decisions of one λ.
pub struct Judgement {
    /// Per T-Graph variant.
    pub paired: BTreeMap<Variant, Paired>,
    /// The checks.
    pub checks: Checks,
    /// Per T-Graph variant.
    pub decisions: BTreeMap<Variant, Decision>,
}

/// Applies the pre-registered rule to one λ's runs.
pub fn judge(run: &RigRun, runs: &VariantRuns) -> Judgement {
    let paired = verdict::paired(runs);
    let checks = verdict::checks(runs, run.lambda_zero_bitwise, &run.oracle_ratio);
    let decisions = paired.iter().map(|(v, p)| (*v, verdict::decide(p, &checks, *v))).collect();
    Judgement { paired, checks, decisions }
}

fn iv(i: &Interval) -> String {
    format!("{:+.4} [{:+.4}, {:+.4}]", i.mean, i.ci95[0], i.ci95[1])
}

/// The verdict block printed after the tables: the rule, the paired differences with their
/// intervals, the checks and each variant's verdict.
pub fn verdict_text(run: &RigRun) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "verdict ({}; rule fixed in advance): same-seed difference to none, mean over n = 3..8, unseen test templates, early-stopped step, 95 % t-interval over {} seed(s).\n  reproduced: camera-centre interval above 0 and no significant rotation or translation loss; else refuted: interval below +{} and the checks hold; else untestable: oracle ratio ≥ {}; else inconclusive.",
        run.rig,
        run.seeds.len(),
        verdict::MIN_EFFECT,
        verdict::FIT_RATIO
    );
    for (lambda, runs) in &run.by_lambda {
        let j = judge(run, runs);
        let c = &j.checks;
        let fits: Vec<String> = c
            .fit_ratio
            .iter()
            .map(|(v, r)| match c.oracle_ratio.get(v) {
                Some(o) => format!("{v} {r:.2} (oracle {o:.2})"),
                None => format!("{v} {r:.2}"),
            })
            .collect();
        let _ = writeln!(
            out,
            "  λ = {}: checks — baseline test {:.3}, training probe {:.3} (overfits: {}; not saturated: {}); L_T-Graph / per-n constant {} (< {} needed; an oracle ratio ≥ {} makes it untestable); λ = 0 bitwise: {}",
            lambda_label(*lambda),
            c.baseline_test,
            c.baseline_train,
            yes(c.overfits),
            yes(c.not_saturated),
            if fits.is_empty() { "-".to_string() } else { fits.join(", ") },
            verdict::FIT_RATIO,
            verdict::FIT_RATIO,
            c.lambda_zero_bitwise.map_or("not checked", |b| if b { "yes" } else { "no" })
        );
        for (v, p) in &j.paired {
            let d = &j.decisions[v];
            let _ = writeln!(
                out,
                "  {:<11} Δ camera centre {}  Δ rotation {}  Δ translation {}  → {}: {}",
                v.as_str(),
                iv(&p.camera_center),
                iv(&p.rotation),
                iv(&p.translation),
                d.verdict.as_str().to_uppercase(),
                d.reason
            );
        }
    }
    out
}

fn yes(b: bool) -> &'static str {
    if b {
        "yes"
    } else {
        "no"
    }
}

fn interval_json(i: &Interval) -> Value {
    json!({"mean": finite(i.mean), "ci95": [finite(i.ci95[0]), finite(i.ci95[1])]})
}

/// JSON numbers must be finite: an interval of one seed is unbounded and written as null.
fn finite(x: f64) -> Value {
    if x.is_finite() {
        json!(x)
    } else {
        Value::Null
    }
}

/// The JSON of one λ: `{"rig", "steps", "seeds", "host", "split", "results", "paired",
/// "verdict", "details"}`.
fn json_of(run: &RigRun, lambda: f64, runs: &VariantRuns) -> Value {
    let summary = summarize(runs);
    let mut results = Map::new();
    for (v, per_n) in &summary {
        let mut by_n = Map::new();
        for (n, stats) in per_n {
            let mut entry = Map::new();
            let mut std = Map::new();
            for (k, m) in Metric::ALL.iter().enumerate() {
                entry.insert(m.key().into(), json!(stats[k].mean));
                std.insert(m.key().into(), json!(stats[k].std));
            }
            entry.insert("std".into(), Value::Object(std));
            by_n.insert(n.to_string(), Value::Object(entry));
        }
        results.insert(v.as_str().into(), Value::Object(by_n));
    }
    let j = judge(run, runs);
    let mut paired = Map::new();
    let mut verdicts = Map::new();
    let mut decisions = Map::new();
    for (v, p) in &j.paired {
        paired.insert(
            v.as_str().into(),
            json!({
                "camera_center_acc": interval_json(&p.camera_center),
                "rotation_acc": interval_json(&p.rotation),
                "translation_acc": interval_json(&p.translation),
            }),
        );
        let d = &j.decisions[v];
        verdicts.insert(v.as_str().into(), json!(d.verdict.as_str()));
        decisions.insert(
            v.as_str().into(),
            json!({"reason": d.reason, "seeds_needed": d.seeds_needed, "per_seed_camera_center": p.per_seed}),
        );
    }
    let mut fit = Map::new();
    for v in j.paired.keys() {
        fit.insert(
            v.as_str().into(),
            json!({
                "ratio": j.checks.fit_ratio.get(v).copied().map(finite),
                "oracle_ratio": j.checks.oracle_ratio.get(v).copied().map(finite),
                "constant": "per-n",
            }),
        );
    }
    let details = json!({
        "lambda": lambda,
        "config": run.config,
        "runs": runs,
        "untrained": run.untrained.iter().map(|(n, m)| (n.to_string(), m)).collect::<BTreeMap<_, _>>(),
        "visible_share": run.visible_share,
        "checks": j.checks,
        "decisions": decisions,
    });
    json!({
        "rig": run.rig,
        "steps": run.config.train.steps,
        "seeds": run.seeds.len(),
        "host": run.config.host.as_str(),
        "split": {"train_templates": run.split.0, "test_templates": run.split.1, "data_seeds": run.data_seeds},
        "results": Value::Object(results),
        "paired": Value::Object(paired),
        "verdict": Value::Object(verdicts),
        "fit": Value::Object(fit),
        "details": details,
    })
}

/// The JSON of one rig: the first λ's object (see `json_of`), and with several λ every λ's
/// object under `"by_lambda"`, keyed by the λ as written ("0.3", "1", "3").
pub fn json(run: &RigRun) -> Result<Value> {
    let (l0, r0) = run.by_lambda.first().ok_or_else(|| Error::InvalidInput("no runs".into()))?;
    let mut top = json_of(run, *l0, r0);
    if run.by_lambda.len() > 1 {
        let by: Map<String, Value> =
            run.by_lambda.iter().map(|(l, r)| (lambda_label(*l), json_of(run, *l, r))).collect();
        if let Value::Object(m) = &mut top {
            m.insert("by_lambda".into(), Value::Object(by));
        }
    }
    Ok(top)
}

/// The verdict strings of one rig's first λ (for summaries).
pub fn verdicts(run: &RigRun) -> BTreeMap<Variant, Verdict> {
    run.by_lambda
        .first()
        .map(|(_, r)| judge(run, r).decisions.into_iter().map(|(v, d)| (v, d.verdict)).collect())
        .unwrap_or_default()
}

/// Writes `value` as pretty JSON (atomically).
pub fn write_json(path: &Path, value: &Value) -> Result<()> {
    let text = serde_json::to_string_pretty(value).map_err(|e| Error::InvalidInput(format!("JSON: {e}")))?;
    tgraph::io::write_file(path, (text + "\n").as_bytes())
}
