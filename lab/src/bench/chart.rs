//! The bench's chart: every kernel as a share of the adapter's measured peak (the chart of
//! `tgraph bench --compare` is in compare.rs, built on the labels here).
use super::BenchReport;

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
pub(super) fn memory_label(name: &str) -> &str {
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
