//! `tgraph bench --compare` over saved runs (no GPU: the committed docs/bench-quick-*.json
//! files and small handmade ones), and the saved runs' loading as it was (`--from-json`).
mod common;
use common::*;
use std::path::{Path, PathBuf};
use tgraph_lab::bench::{read_report, BenchReport, Comparison, RowKind};

const RUN1: &str = "results/bench-quick-run1.json";
const MESA25: &str = "results/bench-quick-mesa25.json";

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn write(dir: &Path, name: &str, json: &serde_json::Value) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, serde_json::to_string_pretty(json).unwrap()).unwrap();
    p
}

/// The rows each run has, by the names the compare table gives them, and their shares.
fn expected(report: &BenchReport) -> Vec<(String, f64, f64)> {
    let a = &report.adapters[0];
    let mut rows: Vec<(String, f64, f64)> =
        a.kernels.iter().map(|k| (k.name.clone(), k.ms, k.pct_of_peak)).collect();
    for st in &a.steps {
        let first = if st.factorized { "factorised" } else { "naive" };
        let ep = if st.fused { "fused" } else { "unfused" };
        let name = format!("step {} B={} n={} {first} {ep}", st.repr, st.b, st.n);
        rows.push((name, st.ms, 100.0 * st.efficiency));
    }
    rows
}

#[test]
fn the_table_has_every_row_of_both_runs_with_each_ones_share_of_its_own_peak() {
    let reports: Vec<(String, BenchReport)> =
        [RUN1, MESA25].iter().map(|f| (f.to_string(), read_report(&repo(f)).unwrap())).collect();
    let cmp = Comparison::new(&reports);
    assert_eq!(cmp.columns.len(), 2);
    for (c, (file, report)) in reports.iter().enumerate() {
        let want = expected(report);
        let exp = &report.adapters[0].experiment_steps;
        assert!(want.len() > 30 && !exp.is_empty(), "{file}");
        for (name, ms, pct) in &want {
            let row =
                cmp.rows.iter().find(|r| &r.name == name).unwrap_or_else(|| panic!("{file}: no row {name}"));
            let cell = row.cells[c].unwrap_or_else(|| panic!("{file}: {name} blank"));
            assert_eq!((cell.ms, cell.pct), (*ms, Some(*pct)), "{file}: {name}");
        }
        // The experiment's steps: a time, no share.
        let with_exp = cmp.rows.iter().filter(|r| r.kind == RowKind::ExperimentStep && r.cells[c].is_some());
        assert_eq!(with_exp.count(), exp.len(), "{file}");
        // Blank where the run lacks the row, and no row that no run has.
        let count = cmp.rows.iter().filter(|r| r.cells[c].is_some()).count();
        assert_eq!(count, want.len() + exp.len(), "{file}");
    }
    assert!(cmp.rows.iter().all(|r| r.cells.iter().any(Option::is_some)));
    // Mesa 22.3's run has one dense-layer path, 25.0's both: the rows of a product sit together.
    let names: Vec<&str> = cmp.rows.iter().map(|r| r.name.as_str()).collect();
    let at = names.iter().position(|n| *n == "block1.1 pair-t dX").unwrap();
    assert_eq!(names[at + 1..at + 3], ["block1.1 pair-t [cpu] dX", "block1.1 pair-t [portable] dX"]);

    // The printed table: the same rows, the figures as the runs recorded them.
    let dir = tempfile::tempdir().unwrap();
    let png = dir.path().join("cmp.png");
    let o = tgraph(&["bench", "--compare", s(&repo(RUN1)), s(&repo(MESA25)), "--chart", s(&png)]);
    let out = stdout(&o);
    assert!(
        out.contains(&format!(
            "[1] {} (no meta): llvmpipe (LLVM 15.0.6, 256 bits), Vulkan, driver llvmpipe Mesa 22.3.6",
            s(&repo(RUN1))
        )),
        "{out}"
    );
    assert!(out.contains("driver llvmpipe Mesa 25.0.7-2~bpo12+1 (LLVM 15.0.6)"), "{out}");
    for (name, ms, pct) in expected(&reports[1].1) {
        let line = out
            .lines()
            .find(|l| l.starts_with(&format!("{name} ")))
            .unwrap_or_else(|| panic!("{name}:\n{out}"));
        let digits = if name.starts_with("step ") { 1 } else { 3 };
        let want = format!("{:.digits$} {:>7}", ms, format!("{pct:.1}%"));
        assert!(line.ends_with(&want), "{line:?} does not end with {want:?}");
    }
    // A row of the first run only: its figures, then nothing.
    let line = out.lines().find(|l| l.starts_with("block1.1 pair-t forward ")).unwrap();
    assert!(line.ends_with("250.079   18.5%"), "{line:?}");
    let line = out.lines().find(|l| l.starts_with("block1.1 pair-t [cpu] forward ")).unwrap();
    let fields: Vec<&str> = line.split_whitespace().collect();
    assert_eq!(fields[fields.len() - 3..], ["FMA", "100.739", "27.9%"], "{line:?}");
    let line = out.lines().find(|l| l.starts_with("pair_gather pair-t ")).unwrap();
    assert!(line.contains(" copy ") && line.ends_with("37.034   43.4%     16.003   55.7%"), "{line:?}");

    // The chart: a PNG, one colour per run.
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    assert!(out.contains(&format!("wrote {}", s(&png))), "{out}");
}

#[test]
fn a_page_written_file_loads_with_its_shared_meta_and_without_optional_sections() {
    let dir = tempfile::tempdir().unwrap();
    // What a browser page may write: a top-level meta, no steps, no timing or probe
    // sections, keys this build does not know.
    let page = serde_json::json!({
        "meta": {"commit": "abc1234", "date": "2030-01-02T03:04:05Z",
                 "implementation": "Dawn (Chrome 156)", "adapter": "Apple M9", "backend": "Metal",
                 "kernel_path": "portable", "torch": null, "user_agent": "Mozilla/5.0"},
        "page_version": 3,
        "adapters": [{"name": "Apple M9", "backend": "Metal", "peak_gflops": 1000.0,
                      "peak_gbps": 100.0, "future_field": [1, 2],
                      "kernels": [{"name": "block1.1 pair-t forward", "ms": 2.5, "gflops": 400.0,
                                   "pct_of_peak": 40.0},
                                  {"name": "pair_gather pair-t", "ms": 1.25, "gbps": 90.0,
                                   "pct_of_peak": 90.0, "extra": true}]}]
    });
    let page = write(dir.path(), "page.json", &page);
    let report = read_report(&page).unwrap();
    let meta = report.adapters[0].meta.as_ref().expect("the shared meta");
    assert_eq!(
        (meta.implementation.as_str(), meta.date.as_str()),
        ("Dawn (Chrome 156)", "2030-01-02T03:04:05Z")
    );
    let png = dir.path().join("c.png");
    let o = tgraph(&["bench", "--compare", s(&repo(RUN1)), s(&page), "--chart", s(&png)]);
    let out = stdout(&o);
    let header = out.lines().find(|l| l.starts_with("[2] ")).unwrap();
    assert!(
        header.starts_with(&format!(
            "[2] {}: Apple M9, Metal, Dawn (Chrome 156), 2030-01-02T03:04:05Z,",
            s(&page)
        )),
        "{header}"
    );
    let line = out.lines().find(|l| l.starts_with("block1.1 pair-t forward ")).unwrap();
    assert!(line.ends_with("250.079   18.5%      2.500   40.0%"), "{line:?}");
    let line = out.lines().find(|l| l.starts_with("step pair-t B=22 n=8 factorised fused ")).unwrap();
    assert!(line.ends_with("22.2%"), "the page has no steps: {line:?}");
    assert!(std::fs::read(&png).unwrap().starts_with(b"\x89PNG"));
}

#[test]
fn a_file_that_is_not_bench_json_is_one_line_naming_it_and_what_is_missing() {
    let dir = tempfile::tempdir().unwrap();
    let run1 = repo(RUN1);
    let cases: Vec<(PathBuf, String)> = vec![
        (repo("results/pytorch-step.json"), "not bench JSON: no \"adapters\" list".into()),
        (
            write(dir.path(), "empty.json", &serde_json::json!({"adapters": []})),
            "the \"adapters\" list is empty".into(),
        ),
        (
            write(
                dir.path(),
                "row.json",
                &serde_json::json!({"adapters": [{"name": "x", "backend": "Vulkan", "peak_gflops": 1.0,
                    "peak_gbps": 1.0, "kernels": [{"name": "k1", "ms": 1.0, "pct_of_peak": 1.0},
                                                  {"name": "k2", "pct_of_peak": 1.0}]}]}),
            ),
            "not bench JSON: adapters[0].kernels[1] (\"k2\"): missing field `ms`".into(),
        ),
        (
            write(
                dir.path(),
                "peak.json",
                &serde_json::json!({"adapters": [{"name": "x", "backend": "Vulkan",
                "peak_gflops": 1.0, "kernels": [{"name": "k1", "ms": 1.0, "pct_of_peak": 1.0}]}]}),
            ),
            "not bench JSON: adapters[0]: missing field `peak_gbps`".into(),
        ),
        (
            write(
                dir.path(),
                "rows.json",
                &serde_json::json!({"adapters": [{"name": "x", "backend": "Vulkan",
                "peak_gflops": 1.0, "peak_gbps": 1.0}]}),
            ),
            "not bench JSON: adapters[0] has no \"kernels\" or \"steps\" rows".into(),
        ),
        (dir.path().join("absent.json"), "reading".into()),
    ];
    for (bad, want) in &cases {
        let err = one_line_error(&tgraph(&["bench", "--compare", s(&run1), s(bad)]));
        assert!(err.contains(s(bad)) && err.contains(want.as_str()), "{err:?} lacks {want:?}");
    }
    let err = one_line_error(&tgraph(&["bench", "--compare", s(&run1)]));
    assert!(err.contains("--compare needs at least 2 bench JSON files, got 1"), "{err}");
    let err = one_line_error(&tgraph(&["bench", "--compare"]));
    assert!(err.contains("got 0"), "{err}");
}

/// Saved runs from before the metadata load as before: `--from-json` redraws the committed
/// chart byte for byte.
#[test]
fn from_json_redraws_the_committed_chart_of_a_file_without_meta() {
    let dir = tempfile::tempdir().unwrap();
    let png = dir.path().join("bench.png");
    let o = tgraph(&["bench", "--from-json", s(&repo("results/bench.json")), "--chart", s(&png)]);
    stdout(&o);
    assert!(
        std::fs::read(&png).unwrap() == std::fs::read(repo("docs/bench.png")).unwrap(),
        "bench.png differs"
    );
    assert!(read_report(&repo("results/bench.json")).unwrap().adapters.iter().all(|a| a.meta.is_none()));
}
