//! Paper-style tables, the JSON result and the plots of an experiment.
//!
//! Statistics over seeds: the mean and the sample standard deviation (n − 1 in the
//! denominator; 0 for a single seed) of each per-n accuracy.
use super::run::{RigRun, Variant};
use crate::plot::{Chart, Color, Figure, LineChart, Series, PALETTE};
use serde_json::{json, Map, Value};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;
use tgraph::error::{Error, Result};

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
        match self {
            Metric::Rotation => "rotation_acc",
            Metric::CameraCenter => "camera_center_acc",
            Metric::Translation => "translation_acc",
        }
    }

    /// The table heading.
    pub fn title(self) -> &'static str {
        match self {
            Metric::Rotation => "rotation accuracy @15°",
            Metric::CameraCenter => "camera-centre accuracy @0.2",
            Metric::Translation => "translation accuracy @0.2",
        }
    }

    fn of(self, m: &tgraph::geometry::metrics::NMetrics) -> f64 {
        match self {
            Metric::Rotation => m.rotation_acc,
            Metric::CameraCenter => m.camera_center_acc,
            Metric::Translation => m.translation_acc,
        }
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

fn stat(values: &[f64]) -> Stat {
    let k = values.len();
    if k == 0 {
        return Stat { mean: f64::NAN, std: f64::NAN };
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

/// Mean ± std over seeds of every accuracy, per variant and n.
pub fn summarize(run: &RigRun) -> Summary {
    let mut out = Summary::new();
    for (v, seeds) in &run.runs {
        let ns: Vec<usize> = seeds.first().map(|s| s.metrics.keys().copied().collect()).unwrap_or_default();
        let per_n = out.entry(*v).or_default();
        for n in ns {
            let stats = Metric::ALL.map(|m| {
                let vals: Vec<f64> =
                    seeds.iter().filter_map(|s| s.metrics.get(&n)).map(|x| m.of(x)).collect();
                stat(&vals)
            });
            per_n.insert(n, stats);
        }
    }
    out
}

/// Values within this of the best count as tied (printed accuracies have 3 decimals).
const TIE: f64 = 5e-4;

/// The paper-style table: one block per metric, variants as rows, n = 2..8 as columns plus
/// the mean over n; the best value of each column is marked with `*`.
pub fn table(run: &RigRun) -> String {
    let summary = summarize(run);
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
        "{} — {} step(s), {} seed(s), batch {}, {} held-out sequences per n (mean{} over seeds; * = best in column)",
        run.rig,
        t.steps,
        seeds,
        t.batch_size,
        t.eval_sequences,
        if seeds > 1 { " ± std" } else { "" }
    );
    for (mi, metric) in Metric::ALL.iter().enumerate() {
        let _ = writeln!(out, "\n{}", metric.title());
        let mut head = format!("{:<12}", "n");
        for n in &ns {
            let _ = write!(head, " {:>w$}", n, w = width + 1);
        }
        let _ = write!(head, " {:>w$}", "mean", w = width + 1);
        let _ = writeln!(out, "{head}");
        // Column values (per n, then the mean over n) for every variant.
        let cols: Vec<Vec<(Variant, Stat)>> = (0..=ns.len())
            .map(|c| {
                summary
                    .iter()
                    .map(|(v, per_n)| {
                        let s = if c < ns.len() {
                            per_n.get(&ns[c]).map(|x| x[mi]).unwrap_or(Stat { mean: f64::NAN, std: f64::NAN })
                        } else {
                            mean_over_n(run, *v, *metric)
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
                let s = col
                    .iter()
                    .find(|(w, _)| w == v)
                    .map(|(_, s)| *s)
                    .unwrap_or(Stat { mean: f64::NAN, std: 0.0 });
                let mark = if col.len() > 1 && s.mean >= best - TIE { "*" } else { " " };
                let _ = write!(line, " {:>w$}{mark}", cell(s), w = width);
            }
            let _ = writeln!(out, "{line}");
        }
    }
    let u = &run.untrained;
    if !u.is_empty() {
        let avg = |m: Metric| u.values().map(|x| m.of(x)).sum::<f64>() / u.len() as f64;
        let _ = writeln!(
            out,
            "\nuntrained model (mean over n): rotation {:.3}, camera centre {:.3}, translation {:.3}; visible landmarks {:.0}%",
            avg(Metric::Rotation),
            avg(Metric::CameraCenter),
            avg(Metric::Translation),
            100.0 * run.visible_share
        );
    }
    out
}

/// The mean over n of one metric, then mean ± std over seeds.
fn mean_over_n(run: &RigRun, v: Variant, m: Metric) -> Stat {
    let per_seed: Vec<f64> = run
        .runs
        .get(&v)
        .map(|seeds| {
            seeds
                .iter()
                .map(|s| s.metrics.values().map(|x| m.of(x)).sum::<f64>() / s.metrics.len().max(1) as f64)
                .collect()
        })
        .unwrap_or_default();
    stat(&per_seed)
}

/// The JSON of one rig: `{"rig", "steps", "seeds", "results": {VARIANT: {N: {…, "std":
/// {…}}}}}` with N as strings "2".."8", plus `"details"` (configuration, per-seed metrics,
/// loss curves, training times, the untrained model's accuracies).
pub fn json(run: &RigRun) -> Result<Value> {
    let summary = summarize(run);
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
    let details = json!({
        "config": run.config,
        "runs": run.runs,
        "untrained": run.untrained.iter().map(|(n, m)| (n.to_string(), m)).collect::<BTreeMap<_, _>>(),
        "visible_share": run.visible_share,
    });
    Ok(json!({
        "rig": run.rig,
        "steps": run.config.train.steps,
        "seeds": run.seeds.len(),
        "results": Value::Object(results),
        "details": details,
    }))
}

/// Writes `value` as pretty JSON (atomically, see [`tgraph::io::write_atomic`]).
pub fn write_json(path: &Path, value: &Value) -> Result<()> {
    let text = serde_json::to_string_pretty(value).map_err(|e| Error::InvalidInput(format!("JSON: {e}")))?;
    tgraph::io::write_file(path, (text + "\n").as_bytes())
}

/// Accuracy vs n: one row of three panels (rotation, camera centre, translation) per rig,
/// a line per variant with ± std error bars.
pub fn accuracy_figure(runs: &[RigRun]) -> Figure {
    let mut charts = Vec::new();
    for run in runs {
        let summary = summarize(run);
        for (mi, m) in Metric::ALL.iter().enumerate() {
            let short = match m {
                Metric::Rotation => "rotation acc @15°",
                Metric::CameraCenter => "camera centre acc @0.2",
                Metric::Translation => "translation acc @0.2",
            };
            let mut chart = LineChart::new(format!("{}: {short}", run.rig_label()), "n (views)", "accuracy")
                .x_ticks((2..=8).map(|n| n as f64).collect());
            for (v, per_n) in &summary {
                let pts: Vec<(f64, f64)> = per_n.iter().map(|(n, s)| (*n as f64, s[mi].mean)).collect();
                let err: Vec<f64> = per_n.values().map(|s| s[mi].std).collect();
                chart = chart.series(Series::new(v.as_str(), pts).with_error(err).color(color(*v)));
            }
            charts.push(Chart::Line(chart));
        }
    }
    Figure::new(charts).columns(3)
}

/// Logged points averaged per window in the loss plots: n changes from batch to batch and
/// the loss with it (the T-Graph loss scales with k = n / P), so raw points jump.
pub const LOSS_SMOOTHING: usize = 5;

/// Centred moving average over `w` points (shorter at the ends).
fn smooth(points: &[(f64, f64)], w: usize) -> Vec<(f64, f64)> {
    let h = w / 2;
    (0..points.len())
        .map(|i| {
            let (a, b) = (i.saturating_sub(h), (i + h + 1).min(points.len()));
            let mean = points[a..b].iter().map(|p| p.1).sum::<f64>() / (b - a) as f64;
            (points[i].0, mean)
        })
        .collect()
}

/// Training loss curves: per rig, `L_ori` of every variant and `L_T-Graph` of the T-Graph
/// variants (seed 0), log scale, moving average of [`LOSS_SMOOTHING`] logged points.
pub fn loss_figure(runs: &[RigRun]) -> Figure {
    let mut charts = Vec::new();
    for run in runs {
        let title = |what: &str| format!("{}: {what}", run.rig_label());
        let mut ori = LineChart::new(title("L_ori"), "step", "loss").log_y();
        let mut tg = LineChart::new(title("L_T-Graph"), "step", "loss").log_y();
        for (v, seeds) in &run.runs {
            let Some(s) = seeds.first() else { continue };
            let pts: Vec<(f64, f64)> = s.losses.iter().map(|p| (p.step as f64, p.l_ori as f64)).collect();
            let pts = smooth(&pts, LOSS_SMOOTHING);
            ori = ori.series(Series::new(v.as_str(), pts).without_markers().color(color(*v)));
            let tpts: Vec<(f64, f64)> =
                s.losses.iter().filter_map(|p| p.l_tgraph.map(|l| (p.step as f64, l as f64))).collect();
            let tpts = smooth(&tpts, LOSS_SMOOTHING);
            if !tpts.is_empty() {
                tg = tg.series(Series::new(v.as_str(), tpts).without_markers().color(color(*v)));
            }
        }
        charts.push(Chart::Line(ori));
        charts.push(Chart::Line(tg));
    }
    let every = runs.first().map(|r| r.config.train.log_every * LOSS_SMOOTHING).unwrap_or(0);
    Figure::new(charts)
        .columns(2)
        .panel_size(600, 360)
        .title(format!("training losses, seed 0 (moving mean over {every} steps)"))
}

/// One colour per variant in every plot.
fn color(v: Variant) -> Color {
    let k = Variant::ALL.iter().position(|w| *w == v).unwrap_or(0);
    PALETTE[k % PALETTE.len()]
}

impl RigRun {
    /// The rig's name for plots: a file's stem, at most 14 characters, so panel titles fit.
    pub fn rig_label(&self) -> String {
        let stem = Path::new(&self.rig).file_stem().map(|s| s.to_string_lossy().to_string());
        let name = stem.unwrap_or_else(|| self.rig.clone());
        if name.chars().count() > 14 {
            name.chars().take(12).chain("..".chars()).collect()
        } else {
            name
        }
    }
}

/// `OUT.png` → `OUT-loss.png` (the loss curves next to the accuracy plot).
pub fn loss_path(plot: &Path) -> std::path::PathBuf {
    with_suffix(plot, "loss")
}

/// `OUT.ext` → `OUT-suffix.ext`.
pub fn with_suffix(path: &Path, suffix: &str) -> std::path::PathBuf {
    let stem = path.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_default();
    let name = match path.extension() {
        Some(ext) => format!("{stem}-{suffix}.{}", ext.to_string_lossy()),
        None => format!("{stem}-{suffix}"),
    };
    path.with_file_name(name)
}
