//! The bench's experiment rows: the experiment's own training step per variant, timed with
//! the experiment's functions, and a peak probe after each round.
mod common;
use common::*;

#[test]
fn experiment_steps_time_every_variant_and_probe_the_peak_each_round() {
    let e = engine();
    let mut peaks = vec![1.0];
    let reps = 2;
    let rows = tgraph_lab::bench::experiment_steps(e, reps, &mut peaks, &mut |_| {}).unwrap();
    let variants: Vec<&str> = rows.iter().map(|r| r.variant.as_str()).collect();
    assert_eq!(variants, ["none", "pair-t", "relative-t"]);
    for r in &rows {
        assert_eq!((r.host.as_str(), r.b, r.n), ("transformer", 16, 8), "{r:?}");
        assert!(r.ms > 0.0 && r.ms.is_finite() && r.ms_median >= r.ms, "{r:?}");
    }
    assert_eq!(peaks.len(), 1 + reps, "one probe per round: {peaks:?}");
    assert!(peaks[1..].iter().all(|p| p.is_finite() && *p > 0.0), "{peaks:?}");
    let json = serde_json::to_value(&rows).unwrap();
    for key in ["variant", "ms", "ms_median"] {
        assert!(json[0].get(key).is_some(), "JSON row without {key}: {json}");
    }
}

/// A small dense layer for the row tests.
const LAYER: tgraph_lab::bench::LayerShape = tgraph_lab::bench::LayerShape { rows: 64, inp: 128, out: 96 };

/// The kernel section's dense-layer rows on both paths of a CPU adapter: the engine's own
/// (the CPU kernels on lavapipe) and the portable one, tagged by name and field.
#[test]
fn dense_layer_rows_cover_both_linear_paths_on_a_cpu_adapter() {
    use tgraph::gpu::LinearPath;
    let e = engine();
    let others = tgraph_lab::bench::other_linear_engines(e).unwrap();
    if e.adapter().device_type != "Cpu" {
        // A GPU has one path: the portable kernel, alone.
        assert_eq!((e.linear_path(), others.len()), (LinearPath::Portable, 0));
        return;
    }
    assert_ne!(e.linear_path(), LinearPath::Portable, "a CPU adapter's own path is the CPU kernels");
    assert_eq!(others.len(), 1);
    assert_eq!(others[0].linear_path(), LinearPath::Portable);
    assert_eq!(others[0].adapter().label(), e.adapter().label());
    let rows = tgraph_lab::bench::dense_layer_rows(e, &others, 1, 1.0, "l", LAYER).unwrap();
    let own = tgraph_lab::bench::linear_path_name(e.linear_path());
    let names: Vec<&str> = rows.iter().map(|r| r.name.as_str()).collect();
    let want: Vec<String> = [own, "portable"]
        .iter()
        .flat_map(|p| ["forward", "dX", "dW"].map(|op| format!("l [{p}] {op}")))
        .collect();
    assert_eq!(names, want);
    for r in &rows {
        let path = r.name.split(['[', ']']).nth(1).unwrap();
        assert_eq!(r.linear_path.as_deref(), Some(path), "{r:?}");
        assert!(r.ms > 0.0 && r.gflops.is_some_and(|g| g > 0.0), "{r:?}");
    }
    // One path alone: names as before, no path field.
    let rows = tgraph_lab::bench::dense_layer_rows(e, &[], 1, 1.0, "l", LAYER).unwrap();
    let names: Vec<&str> = rows.iter().map(|r| r.name.as_str()).collect();
    assert_eq!(names, ["l forward", "l dX", "l dW"]);
    assert!(rows.iter().all(|r| r.linear_path.is_none()));
}

/// The probes' sizes: the FMA grid fills a large GPU without folding, the copy goes beyond
/// any last-level cache in bindings the engine allows.
#[test]
fn probes_are_sized_beyond_a_large_gpu() {
    use tgraph_lab::bench::{copy_probe_size, fma_invocations, CopyProbeSize};
    let n = fma_invocations(wgpu::Limits::default().max_compute_workgroups_per_dimension);
    assert_eq!(n, 2 << 20);
    assert_eq!(tgraph::gpu::grid_1d(n, 64)[1], 1, "one grid row: every counted invocation runs");
    assert_eq!(fma_invocations(1000), 64_000);
    let mib = 1u64 << 20;
    let two_halves = CopyProbeSize { chunk: 128 * mib, buffers: 2 };
    assert_eq!(copy_probe_size(128 * mib), two_halves);
    assert_eq!(copy_probe_size(4096 * mib), two_halves);
    let CopyProbeSize { chunk, buffers: k } = copy_probe_size(100 * mib);
    assert!(chunk <= 100 * mib && chunk % 64 == 0 && chunk * k as u64 >= 256 * mib, "{chunk} × {k}");
    let e = engine();
    let chunk = copy_probe_size(e.max_binding()).chunk;
    assert!(chunk <= e.max_binding());
}

/// A row above 100 % of its probe is a probe failure, flagged and listed; rows at or below
/// it are results.
#[test]
fn rows_above_the_probe_are_probe_failures() {
    use tgraph_lab::bench::{probe_failures, KernelResult};
    let row = |name: &str, pct: f64, compute: bool| KernelResult {
        name: name.into(),
        shape: "1x1->1".into(),
        ms: 1.0,
        gflops: compute.then_some(pct),
        gbps: (!compute).then_some(pct),
        pct_of_peak: pct,
        ms_median: 1.0,
        linear_path: None,
        probe_failure: false,
    };
    let mut rows = vec![
        row("fine", 99.0, true),
        row("over", 120.0, true),
        row("copy", 100.0, false),
        row("mem", 130.0, false),
    ];
    let failures = probe_failures(&mut rows, &[], 100.0, 100.0);
    let flagged: Vec<&str> = rows.iter().filter(|r| r.probe_failure).map(|r| r.name.as_str()).collect();
    assert_eq!(flagged, ["over", "mem"]);
    assert_eq!(failures.len(), 2, "{failures:?}");
    assert!(failures[0].starts_with("over (1x1->1): 120.0 GFLOP/s is 120 % of the FMA peak"), "{failures:?}");
    assert!(failures[1].contains("of the copy bandwidth"), "{failures:?}");
    let json = serde_json::to_value(&rows).unwrap();
    assert_eq!(json[1]["probe_failure"], true);
    assert!(json[0].get("probe_failure").is_none(), "a result row has no flag: {json}");
}

/// `--pytorch-device cuda` with no Python that has torch: one error line, before any
/// benchmarking (CPU PyTorch missing only warns and times tgraph alone).
#[test]
fn pytorch_device_cuda_without_torch_is_one_error_line() {
    let empty = tempfile::tempdir().unwrap();
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_tgraph"))
        .args(["bench", "--quick", "--pytorch", "--pytorch-device", "cuda"])
        .env("TGRAPH_PYTHON", empty.path().join("no-python"))
        .env("PATH", empty.path())
        .output()
        .unwrap();
    let line = one_line_error(&o);
    assert!(line.starts_with("error: --pytorch-device cuda: no Python with torch found"), "{line}");
}

/// `--pytorch-device cuda` with a torch that sees no GPU: the script's one-line reason, exit
/// code 1. Needs `TGRAPH_PYTHON` with torch (.ci/run runs it after installing PyTorch).
#[test]
#[ignore = "needs TGRAPH_PYTHON with torch; run by .ci/run"]
fn pytorch_device_cuda_without_a_gpu_is_one_error_line() {
    let py = std::env::var_os("TGRAPH_PYTHON").expect("TGRAPH_PYTHON: a Python with torch");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_tgraph"))
        .args(["bench", "--quick", "--pytorch", "--pytorch-device", "cuda"])
        .env("TGRAPH_PYTHON", py)
        .env("CUDA_VISIBLE_DEVICES", "")
        .output()
        .unwrap();
    let line = one_line_error(&o);
    assert!(line.starts_with("error: --pytorch-device cuda: torch.cuda.is_available() is False"), "{line}");
}

/// Every form of the FMA probe computes the chains it counts, against an f64 reference: the
/// `a * x + y` form is the faster one on some drivers and must not be folded away or wrong.
#[test]
fn fma_probe_forms_match_the_f64_chains() {
    use tgraph::ops::peak::{fma_form, FmaForm};
    let e = engine();
    let (len, iters, x, y) = (256usize, 3u32, 0.999f32, 0.001f32);
    let src = tgraph::Tensor::from_host(e, &[0.5f32; 4], 4, 1).unwrap();
    for form in FmaForm::ALL {
        let dst = tgraph::Tensor::empty(e, len, 4).unwrap();
        let mut c = e.commands("probe check");
        let probe = tgraph::ops::peak::FmaProbe { len, iters, x, y };
        fma_form(&mut c, form, &probe, &src.view(), &dst.view()).unwrap();
        c.submit().unwrap().wait().unwrap();
        let got = dst.to_host(e).unwrap();
        for i in [0usize, 1, 77, len - 1] {
            let mut a = [i as f32 * 1e-3, 0.0, 0.0];
            a[1] = a[0] + 1.0;
            a[2] = a[0] + 2.0;
            let mut a: Vec<f64> = a.iter().map(|&v| v as f64).collect();
            for _ in 0..iters as usize * form.steps() {
                for v in &mut a {
                    *v = *v * x as f64 + y as f64;
                }
            }
            let want = a.iter().sum::<f64>();
            for lane in 0..4 {
                let g = got[4 * i + lane] as f64;
                assert!(
                    (g - want).abs() < 1e-4 * want.abs().max(1.0),
                    "{form:?} invocation {i}: {g} vs {want}"
                );
            }
        }
    }
}

/// Every run's metadata: the build (commit, wgpu from Cargo.lock), the date, the adapter and
/// the dense-layer path the engine runs; in the JSON as `meta`, `torch` null without PyTorch.
#[test]
fn run_metadata_names_the_build_the_date_the_adapter_and_the_kernel_path() {
    use tgraph_lab::bench::{iso8601_utc, AdapterResult, BenchReport, RunMeta};
    assert_eq!(iso8601_utc(0), "1970-01-01T00:00:00Z");
    assert_eq!(iso8601_utc(951_782_400), "2000-02-29T00:00:00Z");
    assert_eq!(iso8601_utc(1_735_689_599), "2024-12-31T23:59:59Z");
    assert_eq!(iso8601_utc(4_107_542_400), "2100-03-01T00:00:00Z");

    let e = engine();
    let meta = RunMeta::of(e, None);
    let lock = std::fs::read_to_string(repo("Cargo.lock")).unwrap();
    let wgpu = lock.split("[[package]]").find(|p| p.contains("\nname = \"wgpu\"\n")).unwrap();
    let version = wgpu.lines().find_map(|l| l.strip_prefix("version = ")).unwrap().trim_matches('"');
    assert_eq!(meta.implementation, format!("wgpu {version}"));
    let head = std::process::Command::new("git").args(["rev-parse", "--short", "HEAD"]).output();
    let head = head.ok().filter(|o| o.status.success()).map(|o| text(&o.stdout).trim().to_string());
    // Built from this checkout: a commit of it (HEAD, or an earlier one where commits landed
    // since the build), else `unknown`.
    match head {
        Some(_) => {
            assert!(meta.commit.len() >= 7 && meta.commit.chars().all(|c| c.is_ascii_hexdigit()), "{meta:?}")
        }
        None => assert_eq!(meta.commit, "unknown"),
    }
    let d = meta.date.as_bytes();
    assert!(
        d.len() == 20 && d[4] == b'-' && d[10] == b'T' && d[19] == b'Z' && meta.date > "2025".into(),
        "{meta:?}"
    );
    let a = e.adapter();
    assert_eq!((meta.adapter.as_str(), meta.backend.as_str()), (a.name.as_str(), a.backend.as_str()));
    assert_eq!(meta.driver, format!("{} {}", a.driver, a.driver_info).trim());
    assert_eq!(meta.kernel_path, tgraph_lab::bench::linear_path_name(e.linear_path()));

    // As `tgraph bench --json` writes its report: `meta` first in each adapter's entry.
    let saved: BenchReport =
        serde_json::from_str(&std::fs::read_to_string(repo("results/bench-quick-mesa25.json")).unwrap())
            .unwrap();
    let result = AdapterResult { meta: Some(meta.clone()), ..saved.adapters[0].clone() };
    let json = serde_json::to_string_pretty(&BenchReport { adapters: vec![result] }).unwrap();
    let value: serde_json::Value = serde_json::from_str(&json).unwrap();
    let at = |key: &str| json.find(&format!("\"{key}\": ")).unwrap_or_else(|| panic!("no {key} in {json}"));
    let keys =
        ["meta", "commit", "date", "implementation", "driver", "adapter", "backend", "kernel_path", "torch"];
    let order: Vec<usize> = keys.iter().map(|k| at(k)).collect();
    assert!(order.windows(2).all(|w| w[0] < w[1]) && order[8] < at("name"), "{json}");
    assert!(value["adapters"][0]["meta"]["torch"].is_null());
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("run.json");
    std::fs::write(&path, &json).unwrap();
    let back = tgraph_lab::bench::read_report(&path).unwrap();
    assert_eq!(back.adapters[0].meta.as_ref(), Some(&meta));
}
