//! The cross-adapter benchmark: the adapter's own peak (FMA throughput and copy bandwidth,
//! measured in the same run), every kernel at the official head's shapes as a fraction of
//! that peak, and the whole training step.
//!
//! The peak probes are in `probes`, the kernel rows in `kernels`, the step rows (the head's,
//! the experiment's, the cold start) in `steps`, the PyTorch baseline's subprocess in
//! `pytorch`, how each is timed in `timing`, the chart in `chart`, the run's metadata in
//! `meta`, reading saved reports and setting them side by side in `compare`; here the
//! options, the report's types and one adapter's run in order ([`bench_adapter`]).
use tgraph::gpu::Engine;
use tgraph::HeadConfig;
use tgraph::Result;
use tgraph::{BatchLayout, Repr};

mod chart;
mod compare;
mod kernels;
mod meta;
mod probes;
mod pytorch;
mod steps;
mod timing;

pub use chart::chart;
pub use compare::{compare_chart, read_report, Cell, Column, Comparison, Row, RowKind};
pub use kernels::{dense_layer_rows, linear_path_name, other_linear_engines, LayerShape};
pub use meta::{build_commit, implementation, iso8601_utc, utc_now, RunMeta};
pub use probes::{
    copy_probe_size, fma_invocations, fma_probe_invocations, peak_gbps, peak_gflops, peak_gflops_form,
    probe_failures, CopyProbeSize, CPU_FMA_INVOCATIONS,
};
pub use pytorch::{check_pytorch_device, find_pytorch, torch_version, PyTorch, Timed, TorchDevice};
pub use steps::experiment_steps;
pub use timing::Timing;

use kernels::{adamw_kernel, decode_loss_kernel, factorised_embed, memory_kernels, transformer_kernels, Ctx};
use steps::{bench_steps, cold_start, StepConfig};
use timing::median;

/// What to run.
#[derive(Clone, Debug, Default)]
pub struct BenchOptions {
    /// Fewer repetitions, pair-t kernels only, and the (22, 8) steps only.
    pub quick: bool,
    /// A Python with torch: its steps (benches/pytorch_step.py) are timed interleaved with
    /// tgraph's, under the same load.
    pub pytorch: Option<std::path::PathBuf>,
    /// Where PyTorch runs: `cpu` (the default), `cuda` or `mps`.
    pub pytorch_device: TorchDevice,
}

#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct KernelResult {
    pub name: String,
    #[serde(default)]
    pub shape: String,
    pub ms: f64,
    pub gflops: Option<f64>,
    pub gbps: Option<f64>,
    /// Of the FMA peak for compute kernels (the best probe of the whole run), of the copy
    /// bandwidth for memory-bound ones.
    pub pct_of_peak: f64,
    /// The median of the same repetitions (`ms` is the fastest), to show the noise.
    #[serde(default)]
    pub ms_median: f64,
    /// The dense-layer kernels that ran it (`portable`, `cpu`, `cpu-nosg`), for the rows
    /// timed on both paths.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub linear_path: Option<String>,
    /// Measured above 100 % of its probe: the probe failed to be an upper bound, and the
    /// row is not a result (see `AdapterResult::probe_failures`).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub probe_failure: bool,
}

/// One training step of the experiment (host and, for the T-Graph variants, the head, one
/// submission) at the experiment's default sizes.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct ExperimentStepResult {
    /// `none`, `pair-t` or `relative-t`.
    pub variant: String,
    /// The host (`transformer`).
    pub host: String,
    #[serde(rename = "B")]
    pub b: usize,
    pub n: usize,
    /// Fastest and median wall clock of the warmed-up steps.
    pub ms: f64,
    pub ms_median: f64,
}

#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct StepResult {
    pub repr: String,
    #[serde(rename = "B")]
    pub b: usize,
    pub n: usize,
    pub factorized: bool,
    /// Leaky ReLUs fused into the dense layers (`TGraphHead::set_fused`).
    #[serde(default = "yes")]
    pub fused: bool,
    /// The same step in PyTorch on the CPU, timed interleaved with tgraph's (fastest, median).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pytorch_ms: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pytorch_ms_median: Option<f64>,
    /// The same fp32 PyTorch step timed by device events (CUDA), fastest of the repetitions.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pytorch_event_ms: Option<f64>,
    /// Wall-clock time of a warmed-up step (submission to completion): the fastest of the
    /// repetitions, since other load on a shared machine only ever adds time.
    pub ms: f64,
    /// The median of the same repetitions, to show how noisy the machine was.
    #[serde(default)]
    pub ms_median: f64,
    /// Useful FLOPs of the step (forward, dX and dW of every matmul).
    pub gflop: f64,
    /// Useful FLOP/s over the measured FMA peak.
    pub efficiency: f64,
    /// GPU buffers created and queue submissions per warmed-up step.
    #[serde(default)]
    pub buffers_per_step: f64,
    #[serde(default)]
    pub submissions_per_step: f64,
    /// Bind groups created per warmed-up step (files from before it was recorded read 0).
    #[serde(default)]
    pub bind_groups_per_step: f64,
}

#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct AdapterResult {
    /// Which build ran, when, on what (files from before it was recorded have none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub meta: Option<RunMeta>,
    pub name: String,
    pub backend: String,
    #[serde(default)]
    pub device_type: String,
    #[serde(default)]
    pub driver: String,
    /// "gpu-timestamps" or "wall": how kernel times were taken.
    #[serde(default)]
    pub timing: String,
    /// The best of the FMA peak probes: one before the kernels, one per round of steps.
    pub peak_gflops: f64,
    /// Their median (how far one probe can be off on a loaded machine).
    #[serde(default)]
    pub peak_gflops_median: f64,
    /// PyTorch's sgemm peak (fp32, TF32 off; 2048³ on the CPU, 4096³ on a GPU; best of its
    /// probes, interleaved with the steps; by device events where the device has them).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pytorch_peak_gflops: Option<f64>,
    /// Where PyTorch ran (`cpu`, `cuda`, `mps`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pytorch_device: Option<String>,
    /// PyTorch's copy bandwidth on its device (GB/s read + written; 1 GiB on a GPU, 256 MiB
    /// on the CPU), best of its probes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pytorch_copy_gbps: Option<f64>,
    /// PyTorch's sgemm of the other precisions (`tf32`, `bf16` on CUDA), GFLOP/s.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub pytorch_peaks: Vec<PyTorchPeak>,
    /// Every PyTorch step row: one per configuration and precision (fp32 first).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub pytorch_steps: Vec<PyTorchStep>,
    pub peak_gbps: f64,
    /// Every FMA peak probe of the run, in order: one before the kernels, one after each
    /// group of kernels, one per round of steps (`peak_gflops` is their best).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub peak_probes: Vec<f64>,
    /// How the probes were sized: FMA invocations per dispatch and copy bytes per pass.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub probe_sizes: Option<ProbeSizes>,
    /// Rows measured above 100 % of their probe (kernels over the FMA peak or the copy
    /// bandwidth, steps over the FMA peak): the probe was not an upper bound there. Empty
    /// when the probes held.
    #[serde(default)]
    pub probe_failures: Vec<String>,
    /// Engine creation, head creation and the first official pair-t step (B = 22, n = 8),
    /// pipeline compilation included.
    #[serde(default)]
    pub cold_start_ms: f64,
    #[serde(default)]
    pub kernels: Vec<KernelResult>,
    #[serde(default)]
    pub steps: Vec<StepResult>,
    /// The experiment's own training step per variant (see [`experiment_steps`]).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub experiment_steps: Vec<ExperimentStepResult>,
}

/// One PyTorch step configuration in one precision.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct PyTorchStep {
    pub repr: String,
    #[serde(rename = "B")]
    pub b: usize,
    pub n: usize,
    pub factorized: bool,
    /// `fp32` (TF32 off), `tf32` or `bf16` (autocast).
    pub precision: String,
    /// Wall clock, step start to its loss on the host: fastest and median.
    pub ms: f64,
    pub ms_median: f64,
    /// Device events around the step (CUDA; the host clock elsewhere): fastest and median.
    pub event_ms: f64,
    pub event_ms_median: f64,
}

/// PyTorch's sgemm peak in one precision.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct PyTorchPeak {
    pub precision: String,
    pub gflops: f64,
}

/// The probes' sizes in this run.
#[derive(Clone, Copy, Debug, serde::Serialize, serde::Deserialize)]
pub struct ProbeSizes {
    pub fma_invocations: u64,
    pub copy_bytes: u64,
    pub copy_buffers: usize,
}

#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct BenchReport {
    pub adapters: Vec<AdapterResult>,
}

fn yes() -> bool {
    true
}

/// What a benchmark can fail with: the engine's errors, and the PyTorch baseline's own.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    #[error(transparent)]
    Engine(#[from] tgraph::Error),
    /// The PyTorch baseline did not start, or its step server failed or answered nonsense.
    #[error("PyTorch: {0}")]
    PyTorch(String),
}

/// Official sizes (docs/spec.md §3).
const D: usize = 2096;
const H1: usize = 1024;

/// Benchmarks one adapter.
pub fn bench_adapter(
    engine: &Engine,
    opts: &BenchOptions,
    progress: &mut dyn FnMut(&str),
) -> Result<AdapterResult, BenchError> {
    let reps = if opts.quick { 3 } else { 7 };
    let torch = opts.pytorch.as_deref().and_then(torch_version);
    let meta = RunMeta::of(engine, torch);
    progress("peak FMA");
    let peak_gflops = peak_gflops(engine, reps)?;
    progress("peak copy");
    let peak_gbps = peak_gbps(engine, reps)?;
    let copy = copy_probe_size(engine.max_binding());
    let probe_sizes = ProbeSizes {
        fma_invocations: tgraph::gpu::invocations(
            tgraph::gpu::grid_1d(fma_probe_invocations(engine), 64),
            64,
        ),
        copy_bytes: copy.chunk * copy.buffers as u64,
        copy_buffers: copy.buffers,
    };
    // Start PyTorch before the kernels, so that a device it cannot use fails the run at once.
    let mut pytorch = match &opts.pytorch {
        Some(py) => {
            progress("starting PyTorch");
            Some(PyTorch::start(py, opts.pytorch_device).map_err(BenchError::PyTorch)?)
        }
        None => None,
    };
    // The dense-layer rows on the adapter's other path too, where it has one (lavapipe).
    let others = other_linear_engines(engine)?;
    let mut ctx = Ctx {
        engine,
        reps,
        peak_gflops,
        peak_gbps,
        out: Vec::new(),
        all_timestamps: true,
        peaks: vec![peak_gflops],
    };
    let reprs: &[Repr] = if opts.quick { &[Repr::PairT] } else { &[Repr::PairT, Repr::RelativeT] };
    let layout = BatchLayout::uniform(22, 8)?;
    progress("embed_feature");
    ctx.on_paths(&others, &|c, tag| factorised_embed(c, layout.num_cameras(), tag))?;
    progress("peak probe");
    ctx.probe()?;
    for &repr in reprs {
        let m = layout.num_rows(repr);
        let tag = repr.as_str();
        for (name, inp, out) in HeadConfig::official(repr).layers() {
            progress(&format!("{name} ({tag})"));
            let label = if name == "embed_feature" {
                format!("{name} (naive) {tag}")
            } else {
                format!("{name} {tag}")
            };
            ctx.on_paths(&others, &|c, tag| c.layer(&format!("{label}{tag}"), m, inp, out))?;
        }
        progress("peak probe");
        ctx.probe()?;
        progress(&format!("memory-bound kernels ({tag})"));
        memory_kernels(&mut ctx, &layout, repr)?;
        decode_loss_kernel(&mut ctx, &layout, repr)?;
        progress("peak probe");
        ctx.probe()?;
    }
    progress("transformer host kernels");
    transformer_kernels(&mut ctx, &layout)?;
    progress("adamw");
    adamw_kernel(&mut ctx)?;
    progress("peak probe");
    ctx.probe()?;
    let timing = if ctx.all_timestamps { "gpu-timestamps" } else { "wall" };
    let mut kernels = ctx.out;

    // The fused step next to the unfused one.
    let official = |repr| StepConfig { repr, b: 22, n: 8, factorized: true, fused: true };
    let configs: Vec<StepConfig> = if opts.quick {
        let pair_t = official(Repr::PairT);
        vec![pair_t, StepConfig { fused: false, ..pair_t }, StepConfig { factorized: false, ..pair_t }]
    } else {
        let mut v = Vec::new();
        for repr in [Repr::PairT, Repr::RelativeT] {
            for (b, n) in [(22, 8), (22, 4), (8, 8), (16, 8)] {
                for fact in [true, false] {
                    v.push(StepConfig { b, n, factorized: fact, ..official(repr) });
                }
            }
            v.push(StepConfig { fused: false, ..official(repr) });
        }
        v
    };

    let mut peaks = ctx.peaks;
    let (steps, torch) = bench_steps(engine, &configs, &mut peaks, reps, pytorch.as_mut(), progress)?;
    let experiment_steps = experiment_steps(engine, reps, &mut peaks, progress)?;
    let peak_gflops_median = median(peaks.clone());
    let peak_gflops = peaks.iter().copied().fold(f64::NAN, f64::max);
    rescale_to_best_peak(&mut kernels, peak_gflops);
    let probe_failures = probe_failures(&mut kernels, &steps, peak_gflops, peak_gbps);
    progress("cold start");
    let cold_start_ms = cold_start(engine)?;
    let a = engine.adapter();
    Ok(AdapterResult {
        meta: Some(meta),
        name: a.name.clone(),
        backend: a.backend.clone(),
        device_type: a.device_type.clone(),
        driver: format!("{} {}", a.driver, a.driver_info).trim().to_string(),
        timing: timing.into(),
        peak_gflops,
        peak_gflops_median,
        pytorch_peak_gflops: torch.peak_gflops,
        pytorch_device: pytorch.as_ref().map(|p| p.device.as_str().to_string()),
        pytorch_copy_gbps: torch.copy_gbps,
        pytorch_peaks: torch.peaks,
        pytorch_steps: torch.steps,
        peak_gbps,
        peak_probes: peaks,
        probe_sizes: Some(probe_sizes),
        probe_failures,
        cold_start_ms,
        kernels,
        steps,
        experiment_steps,
    })
}

/// Every compute kernel's share of the FMA peak over `peak`, the best probe of the whole run
/// (probes taken later, under less load, can only raise it).
fn rescale_to_best_peak(kernels: &mut [KernelResult], peak: f64) {
    for k in kernels {
        if let Some(g) = k.gflops {
            k.pct_of_peak = 100.0 * g / peak;
        }
    }
}
