//! Saved bench reports, read leniently, and set side by side (`tgraph bench --compare`): one
//! row per kernel or step that any of them has, per adapter its time and its share of that
//! adapter's own peak, as each run recorded it; and its chart, those shares side by side.
use super::{AdapterResult, BenchReport, ExperimentStepResult, KernelResult, StepResult};
use anyhow::{anyhow, Context};
use serde_json::Value;
use std::path::Path;

/// Reads a bench JSON (`tgraph bench --json`, or a page that writes the same schema).
///
/// Lenient: unknown keys are ignored, optional sections may be missing, and a top-level
/// `meta` object stands for the entries' own where they have none. A file that is not bench
/// JSON is one error naming the file and what it lacks.
pub fn read_report(path: &Path) -> anyhow::Result<BenchReport> {
    let file = path.display();
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {file}"))?;
    let value: Value = serde_json::from_str(&text).map_err(|e| anyhow!("{file}: not JSON ({e})"))?;
    parse_report(&value).map_err(|what| anyhow!("{file}: not bench JSON: {what}"))
}

/// The report in `value`, or what is missing from it.
fn parse_report(value: &Value) -> Result<BenchReport, String> {
    let Some(adapters) = value.get("adapters") else {
        return Err("no \"adapters\" list".into());
    };
    let Some(adapters) = adapters.as_array() else {
        return Err("\"adapters\" is not a list".into());
    };
    if adapters.is_empty() {
        return Err("the \"adapters\" list is empty".into());
    }
    let shared_meta = value.get("meta").filter(|m| m.is_object());
    let mut report = BenchReport::default();
    for (i, a) in adapters.iter().enumerate() {
        let at = format!("adapters[{i}]");
        let Some(obj) = a.as_object() else {
            return Err(format!("{at} is not an object"));
        };
        // Each row on its own first, so that the message says which one.
        check_rows::<KernelResult>(a, "kernels", &at)?;
        check_rows::<StepResult>(a, "steps", &at)?;
        check_rows::<ExperimentStepResult>(a, "experiment_steps", &at)?;
        let mut a = a.clone();
        if let (Some(meta), None) = (shared_meta, obj.get("meta")) {
            a["meta"] = meta.clone();
        }
        let result: AdapterResult = serde_json::from_value(a).map_err(|e| format!("{at}: {e}"))?;
        if result.kernels.is_empty() && result.steps.is_empty() && result.experiment_steps.is_empty() {
            return Err(format!("{at} has no \"kernels\" or \"steps\" rows"));
        }
        report.adapters.push(result);
    }
    Ok(report)
}

/// Whether every entry of `a[key]` (where present) reads as a `T`.
fn check_rows<T: serde::de::DeserializeOwned>(a: &Value, key: &str, at: &str) -> Result<(), String> {
    let Some(rows) = a.get(key) else { return Ok(()) };
    let Some(rows) = rows.as_array() else {
        return Err(format!("{at}.{key} is not a list"));
    };
    for (j, row) in rows.iter().enumerate() {
        serde_json::from_value::<T>(row.clone()).map_err(|e| {
            let name =
                row.get("name").and_then(Value::as_str).map(|n| format!(" ({n:?})")).unwrap_or_default();
            format!("{at}.{key}[{j}]{name}: {e}")
        })?;
    }
    Ok(())
}

/// What a row measures, and so what its share is of.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RowKind {
    /// A kernel with a FLOP count: % of the FMA probe.
    Compute,
    /// A memory-bound kernel: % of the copy probe.
    Memory,
    /// A training step: useful FLOP/s over the FMA probe.
    Step,
    /// The experiment's own step: a time, no share.
    ExperimentStep,
}

impl RowKind {
    /// The probe its share is of (`FMA`, `copy`), or empty.
    pub fn peak(self) -> &'static str {
        match self {
            RowKind::Compute | RowKind::Step => "FMA",
            RowKind::Memory => "copy",
            RowKind::ExperimentStep => "",
        }
    }
}

/// One adapter's figures for a row.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Cell {
    /// Fastest repetition, ms.
    pub ms: f64,
    /// Percent of the adapter's own peak, as its run recorded it (`pct_of_peak`, or 100 ×
    /// `efficiency` for a step); `None` for a row without one.
    pub pct: Option<f64>,
    /// Above its probe: not a result (`probe!`, as the bench prints it).
    pub probe_failure: bool,
}

/// A kernel or step, and each adapter's figures for it (`None` where that run lacks it).
#[derive(Clone, Debug, PartialEq)]
pub struct Row {
    pub name: String,
    pub kind: RowKind,
    /// The chart's panel (a compute kernel's layer; empty for the rest) and bar label.
    pub panel: String,
    pub label: String,
    pub cells: Vec<Option<Cell>>,
}

/// One adapter of one file.
#[derive(Clone, Debug)]
pub struct Column {
    /// The file it came from, as named on the command line.
    pub file: String,
    /// Which of the file's adapters (from 1), where it has several.
    pub entry: Option<usize>,
    pub adapter: AdapterResult,
}

impl Column {
    /// The file, and `#k` where the file holds several adapters.
    pub fn source(&self) -> String {
        match self.entry {
            Some(k) => format!("{} #{k}", self.file),
            None => self.file.clone(),
        }
    }

    /// The legend entry: the file's name and the adapter, short.
    pub fn label(&self) -> String {
        let name = Path::new(&self.file).file_name().map(|n| n.to_string_lossy().into_owned());
        let name = name.unwrap_or_else(|| self.file.clone());
        let entry = self.entry.map(|k| format!(" #{k}")).unwrap_or_default();
        let a = &self.adapter;
        let short = a.name.split(" (").next().unwrap_or(&a.name);
        format!("{name}{entry}: {short} {}", a.backend)
    }

    /// The header line: the adapter, implementation and date from the run's metadata (the
    /// file alone where it has none), and the peaks the shares are of.
    pub fn header(&self) -> String {
        let a = &self.adapter;
        let who = match &a.meta {
            Some(m) => {
                let or = |s: &str, other: &str| if s.is_empty() { other.to_string() } else { s.to_string() };
                let mut parts = vec![
                    format!("{}, {}", or(&m.adapter, &a.name), or(&m.backend, &a.backend)),
                    or(&m.implementation, "implementation unknown"),
                    or(&m.date, "date unknown"),
                ];
                if !m.driver.is_empty() {
                    parts.push(format!("driver {}", m.driver));
                }
                if !m.kernel_path.is_empty() {
                    parts.push(format!("kernels {}", m.kernel_path));
                }
                if !m.commit.is_empty() {
                    parts.push(format!("commit {}", m.commit));
                }
                if let Some(t) = &m.torch {
                    parts.push(format!("torch {t}"));
                }
                format!("{}: {}", self.source(), parts.join(", "))
            }
            None => format!("{} (no meta): {}, {}, driver {}", self.source(), a.name, a.backend, a.driver),
        };
        format!("{who}; peak {:.1} GFLOP/s FMA, {:.2} GB/s copy", a.peak_gflops, a.peak_gbps)
    }
}

/// Several runs side by side.
#[derive(Clone, Debug)]
pub struct Comparison {
    pub columns: Vec<Column>,
    /// Every row of any run: in the first run's order, a row another run adds placed after
    /// the row it follows there, and a dense layer's rows on other paths (`… [cpu] dX`) next
    /// to the same row without the path or on another one.
    pub rows: Vec<Row>,
}

impl Comparison {
    /// `reports`: each file's name and its report.
    pub fn new(reports: &[(String, BenchReport)]) -> Comparison {
        let mut columns = Vec::new();
        for (file, report) in reports {
            let several = report.adapters.len() > 1;
            for (k, a) in report.adapters.iter().enumerate() {
                columns.push(Column {
                    file: file.clone(),
                    entry: several.then_some(k + 1),
                    adapter: a.clone(),
                });
            }
        }
        let n = columns.len();
        let mut rows: Vec<Row> = Vec::new();
        for (c, col) in columns.iter().enumerate() {
            let mut last: Option<usize> = None;
            for (row, cell) in rows_of(&col.adapter) {
                let i = match rows.iter().position(|r| r.name == row.name) {
                    Some(i) => i,
                    None => {
                        let at = insertion_point(&rows, &row.name, last);
                        rows.insert(at, Row { cells: vec![None; n], ..row });
                        at
                    }
                };
                if rows[i].cells[c].is_none() {
                    rows[i].cells[c] = Some(cell);
                }
                last = Some(i);
            }
        }
        Comparison { columns, rows }
    }

    /// The table `tgraph bench --compare` prints: the runs, then a row per kernel and step
    /// with each run's time and share of its own peak (blank where the run lacks the row).
    pub fn table(&self) -> String {
        use std::fmt::Write;
        let mut out = String::new();
        for (c, col) in self.columns.iter().enumerate() {
            let _ = writeln!(out, "[{}] {}", c + 1, col.header());
        }
        let width = self.rows.iter().map(|r| r.name.chars().count()).max().unwrap_or(0).max(20);
        let mut head = format!("{:<width$} {:<4}", "kernel / step", "peak");
        for c in 0..self.columns.len() {
            let _ = write!(head, " {:>10} {:>7}", format!("[{}] ms", c + 1), format!("[{}] %", c + 1));
        }
        let _ = writeln!(out, "{}", head.trim_end());
        for r in &self.rows {
            let mut line = format!("{:<width$} {:<4}", r.name, r.kind.peak());
            for cell in &r.cells {
                let (ms, pct) = match cell {
                    None => (String::new(), String::new()),
                    Some(cell) => {
                        let ms = match r.kind {
                            RowKind::Compute | RowKind::Memory => format!("{:.3}", cell.ms),
                            RowKind::Step | RowKind::ExperimentStep => format!("{:.1}", cell.ms),
                        };
                        let pct = match cell.pct {
                            _ if cell.probe_failure => "probe!".to_string(),
                            Some(p) => format!("{p:.1}%"),
                            None => String::new(),
                        };
                        (ms, pct)
                    }
                };
                let _ = write!(line, " {ms:>10} {pct:>7}");
            }
            let _ = writeln!(out, "{}", line.trim_end());
        }
        out.push_str(
            "(% of each adapter's own peak: the FMA probe for compute kernels and steps, the copy\n",
        );
        out.push_str(" probe for memory-bound kernels, as each run recorded it; probe!: above it)\n");
        out
    }
}

/// `name` without the dense-layer path (`block1.1 pair-t [cpu] dX` → `block1.1 pair-t dX`).
fn untagged(name: &str) -> String {
    let words: Vec<&str> = name.split(' ').filter(|w| !(w.starts_with('[') && w.ends_with(']'))).collect();
    words.join(" ")
}

/// Where a row new to the table goes: after the last row that is the same but for the path,
/// else after the row it follows in its own run (and that row's path variants), else last.
fn insertion_point(rows: &[Row], name: &str, last: Option<usize>) -> usize {
    let key = untagged(name);
    if let Some(i) = rows.iter().rposition(|r| untagged(&r.name) == key) {
        return i + 1;
    }
    match last {
        Some(p) => {
            let prev = untagged(&rows[p].name);
            let mut i = p + 1;
            while i < rows.len() && untagged(&rows[i].name) == prev {
                i += 1;
            }
            i
        }
        None => rows.len(),
    }
}

/// A run's rows in order: kernels, steps, the experiment's steps.
fn rows_of(a: &AdapterResult) -> Vec<(Row, Cell)> {
    let mut out = Vec::new();
    let row = |name: String, kind: RowKind, (panel, label): (String, String)| Row {
        name,
        kind,
        panel,
        label,
        cells: Vec::new(),
    };
    for k in &a.kernels {
        let kind = if k.gflops.is_some() { RowKind::Compute } else { RowKind::Memory };
        let cell = Cell { ms: k.ms, pct: Some(k.pct_of_peak), probe_failure: k.probe_failure };
        out.push((row(k.name.clone(), kind, kernel_slot(&k.name, kind)), cell));
    }
    for s in &a.steps {
        let name = format!(
            "step {} B={} n={} {} {}",
            s.repr,
            s.b,
            s.n,
            if s.factorized { "factorised" } else { "naive" },
            if s.fused { "fused" } else { "unfused" }
        );
        // Over the FMA peak is a probe failure, as the bench's own report counts it.
        let cell = Cell { ms: s.ms, pct: Some(100.0 * s.efficiency), probe_failure: s.efficiency > 1.0 };
        out.push((row(name, RowKind::Step, step_slot(s)), cell));
    }
    for s in &a.experiment_steps {
        let name = format!("experiment {} ({}) B={} n={}", s.variant, s.host, s.b, s.n);
        let cell = Cell { ms: s.ms, pct: None, probe_failure: false };
        out.push((row(name, RowKind::ExperimentStep, (String::new(), s.variant.clone())), cell));
    }
    // A name twice in one run (not written by the bench): the first counts.
    let mut seen = std::collections::HashSet::new();
    out.retain(|(r, _)| seen.insert(r.name.clone()));
    out
}

/// Bars per panel of the comparison chart, at most (more are split over panels): a layer's
/// three products on three paths; fewer of the longer labels.
const COMPARE_BARS: usize = 9;
const COMPARE_MEMORY_BARS: usize = 8;
const COMPARE_STEP_BARS: usize = 4;

/// A compare row's panel and bar label: a compute kernel goes to its layer's panel as
/// `fwd`, `dX` or `dW` with its path (`dX cpu`, `fwd port`); a memory-bound kernel's label is
/// the bench chart's, `rel` added for relative-t.
pub(super) fn kernel_slot(name: &str, kind: RowKind) -> (String, String) {
    let words: Vec<&str> = name.split(' ').collect();
    let path: Vec<&str> = words
        .iter()
        .filter_map(|w| w.strip_prefix('[').and_then(|w| w.strip_suffix(']')))
        .map(|p| match p {
            "portable" => "port",
            "cpu-nosg" => "nosg",
            other => other,
        })
        .collect();
    let plain: Vec<&str> =
        words.iter().copied().filter(|w| !(w.starts_with('[') && w.ends_with(']'))).collect();
    if kind == RowKind::Compute {
        let (layer, op) = match plain.split_last() {
            Some((op, layer)) if !layer.is_empty() => (layer.join(" "), *op),
            _ => (plain.join(" "), ""),
        };
        let op = if op == "forward" { "fwd" } else { op };
        let label: Vec<&str> = std::iter::once(op).chain(path).filter(|w| !w.is_empty()).collect();
        return (layer, label.join(" "));
    }
    let relative = plain.contains(&"relative-t");
    let bare: Vec<&str> = plain.into_iter().filter(|w| *w != "pair-t" && *w != "relative-t").collect();
    let bare = bare.join(" ");
    let short = match super::chart::memory_label(&bare) {
        "decode.1 + l1_loss fused" => "dec+L1",
        other => other,
    };
    (String::new(), if relative { format!("{short} rel") } else { short.to_string() })
}

/// A step's bar label: representation, B×n, first layer, `unf` for the unfused epilogue.
pub(super) fn step_slot(s: &StepResult) -> (String, String) {
    let repr = if s.repr == "relative-t" { "rel" } else { "pair" };
    let first = if s.factorized { "fact" } else { "naive" };
    let unfused = if s.fused { "" } else { " unf" };
    (String::new(), format!("{repr} {}×{} {first}{unfused}", s.b, s.n))
}

/// The chart of `tgraph bench --compare`: every row's share of its adapter's own peak, one
/// colour per run; the compute kernels one panel per layer, then the memory-bound kernels and
/// the steps (the experiment's steps have no share and are left out).
pub fn compare_chart(cmp: &Comparison) -> crate::plot::Figure {
    use crate::plot::{BarChart, Chart, Figure};
    // (title, y label, bars per panel, rows), in the table's order.
    let mut panels: Vec<(String, &str, usize, Vec<usize>)> = Vec::new();
    for (i, r) in cmp.rows.iter().enumerate() {
        let (title, y, bars) = match r.kind {
            RowKind::Compute => (format!("{}: matmuls", r.panel), "% of FMA peak", COMPARE_BARS),
            RowKind::Memory => ("memory-bound kernels".into(), "% of copy bandwidth", COMPARE_MEMORY_BARS),
            RowKind::Step => ("training steps".into(), "% of FMA peak", COMPARE_STEP_BARS),
            RowKind::ExperimentStep => continue,
        };
        match panels.iter_mut().find(|p| p.0 == title) {
            Some(p) => p.3.push(i),
            None => panels.push((title, y, bars, vec![i])),
        }
    }
    let mut charts = Vec::new();
    for (title, y, bars, rows) in panels {
        let parts = rows.len().div_ceil(bars);
        for (part, chunk) in rows.chunks(bars).enumerate() {
            let title = if parts > 1 { format!("{title} ({}/{parts})", part + 1) } else { title.clone() };
            let groups = chunk.iter().map(|&i| cmp.rows[i].label.clone()).collect();
            let mut c = BarChart::new(title, "", y, groups);
            for (k, col) in cmp.columns.iter().enumerate() {
                let values = chunk
                    .iter()
                    .map(|&i| cmp.rows[i].cells[k].and_then(|c| c.pct).unwrap_or(f64::NAN))
                    .collect();
                c = c.series(col.label(), values, None);
            }
            charts.push(Chart::Bar(c));
        }
    }
    Figure::new(charts)
        .columns(2)
        .panel_size(640, 380)
        .title("tgraph bench --compare: each row as a share of its own adapter's measured peak")
}
