//! `tgraph bench [--adapter NAME|all] [--json OUT] [--quick] [--pytorch [--pytorch-device
//! cpu|cuda|mps]]`: peak, kernels and steps on every adapter, as absolute figures and as a
//! percentage of the adapter's measured peak; with `--pytorch` the same steps in PyTorch
//! (on the CPU, or on a GPU with `--pytorch-device`), interleaved, and the ratio.
//! `tgraph bench --compare A.json B.json …`: saved runs side by side, a table and a chart.
use super::gpu::KernelOpts;
use anyhow::Context;
use std::path::PathBuf;
use tgraph::gpu::{list_adapters, AdapterChoice};
use tgraph::Engine;
use tgraph_lab::bench::{bench_adapter, AdapterResult, BenchOptions, BenchReport, TorchDevice};

#[derive(clap::Args)]
pub struct Args {
    /// An adapter name (substring of "name (backend)"), or "all".
    #[arg(long, default_value = "all")]
    pub adapter: String,
    /// Write the results as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// A short run: pair-t kernels and the (22, 8) steps only, fewer repetitions.
    #[arg(long)]
    pub quick: bool,
    /// Time PyTorch-CPU's step (benches/pytorch_step.py) interleaved with tgraph's and print
    /// the ratio; the Python is `TGRAPH_PYTHON`, else `python3`.
    #[arg(long)]
    pub pytorch: bool,
    /// Where PyTorch runs with --pytorch: cpu (2 threads, fp32), cuda (fp32 with TF32 off,
    /// plus TF32 and bf16-autocast rows, fused AdamW, CUDA-event timings) or mps. A device
    /// PyTorch cannot use is an error.
    #[arg(long, default_value = "cpu", value_parser = ["cpu", "cuda", "mps"], requires = "pytorch")]
    pub pytorch_device: String,
    /// Write a chart of every kernel's share of the adapter's peak (SVG or PNG, by extension).
    #[arg(long)]
    pub chart: Option<PathBuf>,
    /// Redraw the chart (and print the tables) from an earlier --json file instead of running.
    #[arg(long)]
    pub from_json: Option<PathBuf>,
    /// Set two or more --json files side by side instead of running: one table of every
    /// kernel and step (ms and % of each adapter's own peak) and one chart (--chart, default
    /// bench-compare.png).
    #[arg(long, num_args = 0.., value_name = "JSON", conflicts_with_all = ["from_json", "json", "quick", "pytorch"])]
    pub compare: Option<Vec<PathBuf>>,
    #[command(flatten)]
    pub kernels: KernelOpts,
}

fn print(a: &AdapterResult) {
    println!("\n{} ({}, {}), timing: {}", a.name, a.backend, a.device_type, a.timing);
    if let Some(m) = &a.meta {
        let torch = m.torch.as_deref().map(|t| format!(", torch {t}")).unwrap_or_default();
        println!(
            "  run: {} on {}, commit {}, dense layers {}, driver {}{torch}",
            m.implementation, m.date, m.commit, m.kernel_path, m.driver
        );
    }
    println!(
        "  peak: {:.1} GFLOP/s FMA (best of the probes; median {:.1}), {:.1} GB/s copy; cold start {:.2} s",
        a.peak_gflops,
        a.peak_gflops_median,
        a.peak_gbps,
        a.cold_start_ms / 1e3
    );
    if let Some(sizes) = &a.probe_sizes {
        println!(
            "  probes: FMA {} invocations per dispatch; copy {} MiB in {} buffer(s)",
            sizes.fma_invocations,
            sizes.copy_bytes >> 20,
            sizes.copy_buffers
        );
    }
    if let Some(p) = a.pytorch_peak_gflops {
        let dev = a.pytorch_device.as_deref().unwrap_or("cpu");
        let size = if dev == "cpu" { 2048 } else { 4096 };
        let mut line = format!(
            "  PyTorch ({dev}) sgemm peak (same run, interleaved): {p:.1} GFLOP/s ({size}³ fp32, TF32 off)"
        );
        for q in &a.pytorch_peaks {
            line.push_str(&format!(", {} {:.1}", q.precision, q.gflops));
        }
        if let Some(c) = a.pytorch_copy_gbps {
            line.push_str(&format!("; copy {c:.1} GB/s"));
        }
        println!("{line}");
    }
    if !a.peak_probes.is_empty() {
        let probes: Vec<String> = a.peak_probes.iter().map(|p| format!("{p:.1}")).collect();
        println!("  FMA peak probes (GFLOP/s, in order): {}", probes.join(", "));
    }
    println!(
        "  {:<44} {:>18} {:>9} {:>10} {:>10} {:>8}",
        "kernel", "shape", "ms", "median ms", "rate", "% peak"
    );
    for k in &a.kernels {
        let rate = match (k.gflops, k.gbps) {
            (Some(g), _) => format!("{g:.1} GF/s"),
            (_, Some(b)) => format!("{b:.1} GB/s"),
            _ => String::new(),
        };
        // Files from before the median was recorded read 0 there.
        let med = if k.ms_median > 0.0 { format!("{:.3}", k.ms_median) } else { "-".into() };
        let pct = if k.probe_failure { "probe!".to_string() } else { format!("{:.1}%", k.pct_of_peak) };
        println!("  {:<44} {:>18} {:>9.3} {:>10} {:>10} {:>8}", k.name, k.shape, k.ms, med, rate, pct);
    }
    println!("  (% peak: of the best FMA probe of the run, or of the copy bandwidth; probe!: above it)");
    println!("  (times: the fastest repetition; kernels {}, steps wall clock)", a.timing);
    println!(
        "  {:<12} {:>3} {:>2} {:<11} {:<8} {:>10} {:>10} {:>8} {:>11} {:>11} {:>11} {:>8}",
        "step",
        "B",
        "n",
        "first layer",
        "epilogue",
        "ms",
        "median ms",
        "GFLOP",
        "efficiency",
        "PyTorch ms",
        "(median)",
        "÷ PyTorch"
    );
    for s in &a.steps {
        let fl = if s.factorized { "factorised" } else { "naive" };
        let ep = if s.fused { "fused" } else { "unfused" };
        let (torch, torch_median, ratio) = match (s.pytorch_ms, s.pytorch_ms_median) {
            (Some(t), m) => (
                format!("{t:.1}"),
                m.map(|m| format!("{m:.1}")).unwrap_or_default(),
                format!("{:.2}×", s.ms / t),
            ),
            _ => ("-".into(), "-".into(), "-".into()),
        };
        // Files from before the median was recorded read 0 there.
        let median = if s.ms_median > 0.0 { format!("{:.1}", s.ms_median) } else { "-".into() };
        println!(
            "  {:<12} {:>3} {:>2} {:<11} {:<8} {:>10.1} {:>10} {:>8.2} {:>10.1}% {:>11} {:>11} {:>8}",
            s.repr,
            s.b,
            s.n,
            fl,
            ep,
            s.ms,
            median,
            s.gflop,
            100.0 * s.efficiency,
            torch,
            torch_median,
            ratio
        );
    }
    print_pytorch_steps(a);
    print_experiment_steps(a);
}

/// PyTorch's rows: one per configuration and precision, wall clock and device events.
fn print_pytorch_steps(a: &AdapterResult) {
    if a.pytorch_steps.is_empty() {
        return;
    }
    let dev = a.pytorch_device.as_deref().unwrap_or("cpu");
    println!(
        "  {:<20} {:>3} {:>2} {:<11} {:<9} {:>10} {:>10} {:>10} {:>10} {:>10}",
        format!("PyTorch ({dev}) step"),
        "B",
        "n",
        "first layer",
        "precision",
        "ms",
        "median ms",
        "event ms",
        "(median)",
        "tgraph ÷"
    );
    for p in &a.pytorch_steps {
        // The fused tgraph step of the same configuration.
        let ours = a.steps.iter().find(|s| {
            s.fused && s.repr == p.repr && s.b == p.b && s.n == p.n && s.factorized == p.factorized
        });
        let ratio = ours.map(|s| format!("{:.2}×", s.ms / p.ms)).unwrap_or_else(|| "-".into());
        println!(
            "  {:<20} {:>3} {:>2} {:<11} {:<9} {:>10.2} {:>10.2} {:>10.2} {:>10.2} {:>10}",
            p.repr,
            p.b,
            p.n,
            if p.factorized { "factorised" } else { "naive" },
            p.precision,
            p.ms,
            p.ms_median,
            p.event_ms,
            p.event_ms_median,
            ratio
        );
    }
    println!(
        "  (PyTorch ms: wall clock to the loss on the host, as tgraph's; event ms: device events on CUDA)"
    );
}

/// One stderr line per row above its probe, and none when the probes held.
fn report_probe_failures(a: &AdapterResult) {
    for f in &a.probe_failures {
        eprintln!("probe failure on {}: {f}", a.name);
    }
}

/// The experiment's own training step per variant.
fn print_experiment_steps(a: &AdapterResult) {
    if a.experiment_steps.is_empty() {
        return;
    }
    println!(
        "  {:<26} {:<12} {:>3} {:>2} {:>10} {:>10}",
        "experiment step", "host", "B", "n", "ms", "median ms"
    );
    for s in &a.experiment_steps {
        println!(
            "  {:<26} {:<12} {:>3} {:>2} {:>10.1} {:>10.1}",
            s.variant, s.host, s.b, s.n, s.ms, s.ms_median
        );
    }
}

pub fn run(args: Args) -> anyhow::Result<()> {
    if let Some(path) = &args.chart {
        tgraph_lab::plot::PlotFormat::of(path)?; // before a run of minutes, not after
    }
    if let Some(files) = &args.compare {
        return compare(files, args.chart.as_deref());
    }
    if let Some(path) = &args.from_json {
        let report = tgraph_lab::bench::read_report(path)?;
        for a in &report.adapters {
            print(a);
            report_probe_failures(a);
        }
        return write_chart(&args, &report);
    }
    let adapters = list_adapters();
    anyhow::ensure!(!adapters.is_empty(), "no GPU adapter found. {}", tgraph::gpu::LAVAPIPE_HINT);
    let chosen: Vec<usize> = if args.adapter == "all" {
        (0..adapters.len()).collect()
    } else {
        let needle = args.adapter.to_lowercase();
        let v: Vec<usize> = (0..adapters.len())
            .filter(|&k| {
                adapters[k].label().to_lowercase().contains(&needle)
                    || adapters[k].driver_info.to_lowercase().contains(&needle)
            })
            .collect();
        anyhow::ensure!(
            !v.is_empty(),
            "no adapter matches {:?}; available: {}",
            args.adapter,
            adapters.iter().map(|a| a.label()).collect::<Vec<_>>().join(", ")
        );
        v
    };
    let device = TorchDevice::parse(&args.pytorch_device)
        .with_context(|| format!("--pytorch-device {:?}: one of cpu, cuda, mps", args.pytorch_device))?;
    let pytorch = if !args.pytorch {
        None
    } else {
        match (tgraph_lab::bench::find_pytorch(), device) {
            (Ok(py), _) => {
                // Before any benchmarking: a GPU that PyTorch cannot use is an error at once.
                if device != TorchDevice::Cpu {
                    tgraph_lab::bench::check_pytorch_device(&py, device)
                        .map_err(|msg| anyhow::anyhow!("--pytorch-device {}: {msg}", device.as_str()))?;
                }
                Some(py)
            }
            (Err(msg), TorchDevice::Cpu) => {
                eprintln!("--pytorch: {msg}; timing tgraph alone");
                None
            }
            (Err(msg), _) => anyhow::bail!("--pytorch-device {}: {msg}", device.as_str()),
        }
    };
    let opts = BenchOptions { quick: args.quick, pytorch, pytorch_device: device };
    let mut report = BenchReport::default();
    // A name can match several adapters (`llvmpipe` is both lavapipe's Vulkan and llvmpipe's
    // OpenGL): say which ones run, so a slow second adapter does not look like a hang.
    let total = chosen.len();
    for (i, k) in chosen.into_iter().enumerate() {
        let label = adapters[k].label();
        eprintln!("benchmarking {label} (adapter {} of {total})", i + 1);
        let engine = Engine::with_options(args.kernels.options(AdapterChoice::Index(k))?)
            .with_context(|| format!("opening {label}"))?;
        let bar = indicatif::ProgressBar::new_spinner();
        bar.enable_steady_tick(std::time::Duration::from_millis(200));
        let result = bench_adapter(&engine, &opts, &mut |what| bar.set_message(format!("{label}: {what}")))
            .with_context(|| format!("benchmarking {label}"))?;
        bar.finish_and_clear();
        print(&result);
        report_probe_failures(&result);
        report.adapters.push(result);
    }
    if let Some(path) = &args.json {
        let text = serde_json::to_string_pretty(&report)?;
        tgraph::io::write_file(path, text.as_bytes())
            .with_context(|| format!("writing {}", path.display()))?;
        println!("\nwrote {}", path.display());
    }
    write_chart(&args, &report)
}

/// `--compare`: the files' runs side by side, printed, and charted.
fn compare(files: &[PathBuf], chart: Option<&std::path::Path>) -> anyhow::Result<()> {
    anyhow::ensure!(files.len() >= 2, "--compare needs at least 2 bench JSON files, got {}", files.len());
    let mut reports = Vec::new();
    for path in files {
        reports.push((path.display().to_string(), tgraph_lab::bench::read_report(path)?));
    }
    let cmp = tgraph_lab::bench::Comparison::new(&reports);
    print!("{}", cmp.table());
    let path = chart.unwrap_or(std::path::Path::new("bench-compare.png"));
    tgraph_lab::bench::compare_chart(&cmp)
        .save(path)
        .with_context(|| format!("writing {}", path.display()))?;
    println!("wrote {}", path.display());
    Ok(())
}

fn write_chart(args: &Args, report: &BenchReport) -> anyhow::Result<()> {
    if let Some(path) = &args.chart {
        tgraph_lab::bench::chart(report).save(path).with_context(|| format!("writing {}", path.display()))?;
        println!("wrote {}", path.display());
    }
    Ok(())
}
