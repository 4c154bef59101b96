//! The plots of an experiment: accuracies per n, the paired differences with their
//! intervals, the training curves; and the file names they are written under.
use super::config::Variant;
use super::eval::mean_3_8;
use super::report::{lambda_label, summarize, Metric};
use super::scheduler::RigRun;
use super::verdict;
use crate::plot::{BarChart, Chart, Color, Figure, LineChart, Series, PALETTE};
use std::path::Path;

/// Accuracy vs n (unseen test templates, early-stopped step, first λ): one row of three
/// panels per rig, a line per variant with ± std error bars.
pub fn accuracy_figure(runs: &[RigRun]) -> Figure {
    let mut charts = Vec::new();
    for run in runs {
        let summary = summarize(run.runs());
        for (mi, m) in Metric::ALL.iter().enumerate() {
            let short = match m {
                Metric::Rotation => "rotation acc @15°",
                Metric::CameraCenter => "camera centre acc @0.2",
                Metric::Translation => "translation acc @0.2",
            };
            let mut chart = LineChart::new(format!("{}: {short}", run.rig_label()), "n (views)", "accuracy")
                .x_ticks((run.config.train.n_min..=run.config.train.n_max).map(|n| n as f64).collect());
            for (v, per_n) in &summary {
                let pts: Vec<(f64, f64)> = per_n.iter().map(|(n, s)| (*n as f64, s[mi].mean)).collect();
                let err: Vec<f64> = per_n.values().map(|s| s[mi].std).collect();
                chart = chart.series(Series::new(v.as_str(), pts).with_error(err).color(color(*v)));
            }
            charts.push(Chart::Line(chart));
        }
    }
    Figure::new(charts).columns(3).title("unseen test templates, early-stopped step (mean ± std over seeds)")
}

/// Same-seed differences to `none` with their 95 % intervals: per rig, one panel per
/// accuracy, one group per T-Graph variant (and λ).
pub fn paired_figure(runs: &[RigRun]) -> Figure {
    let mut charts = Vec::new();
    for run in runs {
        let mut groups = Vec::new();
        let mut vals: [Vec<f64>; 3] = Default::default();
        let mut errs: [Vec<f64>; 3] = Default::default();
        for (l, r) in &run.by_lambda {
            for (v, p) in verdict::paired(r) {
                groups.push(if run.by_lambda.len() > 1 {
                    format!("{v} λ{}", lambda_label(*l))
                } else {
                    v.as_str().to_string()
                });
                for (k, i) in [&p.camera_center, &p.rotation, &p.translation].into_iter().enumerate() {
                    vals[k].push(i.mean);
                    errs[k].push(if i.ci95[1].is_finite() { i.ci95[1] - i.mean } else { 0.0 });
                }
            }
        }
        let mut chart = BarChart::new(
            format!("{}: difference to none (95 % CI)", run.rig_label()),
            "variant",
            "Δ accuracy",
            groups,
        );
        for (k, name) in ["camera centre", "rotation", "translation"].iter().enumerate() {
            chart = chart.series(*name, vals[k].clone(), Some(errs[k].clone()));
        }
        // The y range holds the whole error bars (and 0), not only the bars.
        let ends = (0..3).flat_map(|k| vals[k].iter().zip(&errs[k]).flat_map(|(v, e)| [v - e, v + e]));
        let (lo, hi) =
            ends.filter(|x| x.is_finite()).fold((0.0f64, 0.0f64), |(a, b), x| (a.min(x), b.max(x)));
        if hi > lo {
            let pad = 0.05 * (hi - lo);
            chart = chart.y_range(lo - pad, hi + pad);
        }
        charts.push(Chart::Bar(chart));
    }
    Figure::new(charts).columns(2).panel_size(600, 360)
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

/// Training curves of seed 0 per rig: `L_ori` of every variant (log scale, moving average of
/// [`LOSS_SMOOTHING`] logged points) and the validation score with the test camera-centre
/// accuracy at every validation point (where early stopping looks).
pub fn loss_figure(runs: &[RigRun]) -> Figure {
    let mut charts = Vec::new();
    for run in runs {
        let title = |what: &str| format!("{}: {what}", run.rig_label());
        let mut ori = LineChart::new(title("L_ori"), "step", "loss").log_y();
        let mut val = LineChart::new(title("validation score / test centre acc"), "step", "accuracy");
        for (v, seeds) in run.runs() {
            let Some(s) = seeds.first() else { continue };
            let pts: Vec<(f64, f64)> = s.losses.iter().map(|p| (p.step as f64, p.l_ori as f64)).collect();
            ori = ori.series(
                Series::new(v.as_str(), smooth(&pts, LOSS_SMOOTHING)).without_markers().color(color(*v)),
            );
            let vs: Vec<(f64, f64)> = s.evals.iter().map(|e| (e.step as f64, e.val_score)).collect();
            let ts: Vec<(f64, f64)> =
                s.evals.iter().map(|e| (e.step as f64, mean_3_8(&e.test, |x| x.camera_center_acc))).collect();
            val = val.series(Series::new(format!("{v} val"), vs).color(color(*v)));
            val = val.series(Series::new(format!("{v} test cc"), ts).without_markers().color(color(*v)));
        }
        charts.push(Chart::Line(ori));
        charts.push(Chart::Line(val));
    }
    let every = runs.first().map(|r| r.config.train.log_every * LOSS_SMOOTHING).unwrap_or(0);
    Figure::new(charts)
        .columns(2)
        .panel_size(600, 360)
        .title(format!("training, seed 0 (L_ori: moving mean over {every} steps)"))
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

/// `OUT.png` → `OUT-loss.png` (the training curves next to the accuracy plot).
pub fn loss_path(plot: &Path) -> std::path::PathBuf {
    with_suffix(plot, "loss")
}

/// `OUT.png` → `OUT-paired.png` (the paired differences).
pub fn paired_path(plot: &Path) -> std::path::PathBuf {
    with_suffix(plot, "paired")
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
