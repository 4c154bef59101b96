//! The bench's chart: every kernel as a share of the adapter's measured peak; and the chart
//! of `tgraph bench --compare`, several adapters' shares side by side.
use super::compare::{Comparison, RowKind};
use super::{BenchReport, StepResult};

/// Where a compute kernel's bar goes: its layer's group on the axis, its series.
struct ChartSlot {
    /// Short layer label (`emb.f`, `emb.n`, `b1.1`, `dec`, `attn`…).
    group: String,
    /// `forward`, `dX` or `dW`.
    op: String,
}

/// Short group label of a kernel result name (pair-t and shared kernels only).
fn chart_group(name: &str) -> Option<ChartSlot> {
    if name.contains("relative-t") {
        return None;
    }
    let (layer, op) = name.rsplit_once(' ')?;
    let layer = layer.replace(" pair-t", "");
    let short = match layer.as_str() {
        "embed_feature (factorised)" => "emb.f".to_string(),
        "embed_feature (naive)" => "emb.n".to_string(),
        "decode.1" => "dec".to_string(),
        "attention" => "attn".to_string(),
        l => l.replace("block", "b"),
    };
    Some(ChartSlot { group: short, op: op.to_string() })
}

/// Short label of a memory-bound kernel's name (without its representation).
fn memory_label(name: &str) -> &str {
    match name {
        "pair_gather" => "gath",
        "pair_scatter" => "scat",
        "pair_gather_add" => "g+add",
        "pair_scatter_split" => "s.spl",
        "leaky_relu" => "lrelu",
        "leaky_relu backward" => "lrelu'",
        "l1_loss forward+backward" => "L1",
        "adamw (all parameters)" => "AdamW",
        "layer_norm forward" => "LN",
        "layer_norm backward" => "LN'",
        other => other,
    }
}

/// Two panels per adapter: every matmul's forward, dX and dW as a percentage of the FMA
/// peak, and the memory-bound kernels as a percentage of the copy bandwidth.
pub fn chart(report: &BenchReport) -> crate::plot::Figure {
    use crate::plot::{BarChart, Chart, Figure};
    let mut panels = Vec::new();
    for a in &report.adapters {
        let mut groups: Vec<String> = Vec::new();
        let mut by_op: Vec<(String, Vec<f64>)> =
            ["forward", "dX", "dW"].iter().map(|o| (o.to_string(), Vec::new())).collect();
        let mut mem_groups = Vec::new();
        let mut mem = Vec::new();
        for k in &a.kernels {
            if k.gflops.is_some() {
                let Some(ChartSlot { group: g, op }) = chart_group(&k.name) else { continue };
                if !groups.contains(&g) {
                    groups.push(g.clone());
                    for (_, v) in by_op.iter_mut() {
                        v.push(f64::NAN);
                    }
                }
                let gi = groups.iter().position(|x| *x == g).unwrap_or(0);
                if let Some((_, v)) = by_op.iter_mut().find(|(o, _)| *o == op) {
                    v[gi] = k.pct_of_peak;
                }
            } else if !k.name.contains("relative-t") {
                let n = k.name.replace(" pair-t", "");
                mem_groups.push(memory_label(&n).to_string());
                mem.push(k.pct_of_peak);
            }
        }
        let short = a.name.split(" (").next().unwrap_or(&a.name).to_string();
        let mut c = BarChart::new(
            format!("{short} {}: matmuls (peak {:.0} GFLOP/s)", a.backend, a.peak_gflops),
            "layer, official shapes (pair-t, B = 22, n = 8)",
            "% of FMA peak",
            groups,
        );
        for (op, v) in by_op {
            c = c.series(op, v, None);
        }
        panels.push(Chart::Bar(c));
        let m = BarChart::new(
            format!("{short} {}: memory-bound (copy {:.1} GB/s)", a.backend, a.peak_gbps),
            "kernel",
            "% of copy bandwidth",
            mem_groups,
        )
        .series("kernel", mem, None);
        panels.push(Chart::Bar(m));
    }
    Figure::new(panels)
        .columns(2)
        .panel_size(640, 380)
        .title("tgraph bench: each kernel as a share of the adapter's measured peak")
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
    let short = match memory_label(&bare) {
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
