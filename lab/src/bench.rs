//! The cross-adapter benchmark: the adapter's own peak (FMA throughput and copy bandwidth,
//! measured in the same run), every kernel at the official head's shapes as a fraction of
//! that peak, and the whole training step.
use rand::{Rng, SeedableRng};
use std::time::Instant;
use tgraph::batch::{BatchLayout, Repr};
use tgraph::error::Result;
use tgraph::gpu::{AdapterChoice, Binding, Commands, Engine, EngineOptions, LinearPath};
use tgraph::head::{Features, HeadConfig, StepOptions, TGraphHead};
use tgraph::ops::attention::{self, SeqIndex};
use tgraph::ops::layer_norm;
use tgraph::ops::linear::{self, WeightView};
use tgraph::ops::pair_gather::{self, PairIndex};
use tgraph::ops::{activation, l1_loss, View};
use tgraph::params::{linear_tensors, norm_tensors, ParamSet};
use tgraph::tensor::Tensor;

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

/// Where the PyTorch baseline runs (`benches/pytorch_step.py --device`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum TorchDevice {
    /// 2 threads, fp32, a 2048³ sgemm peak: the baseline as it always was.
    #[default]
    Cpu,
    /// fp32 with TF32 off, plus TF32 and bf16-autocast rows; fused AdamW; CUDA events.
    Cuda,
    /// Apple's Metal backend: fp32, fused AdamW.
    Mps,
}

impl TorchDevice {
    pub const ALL: [TorchDevice; 3] = [TorchDevice::Cpu, TorchDevice::Cuda, TorchDevice::Mps];

    pub fn as_str(self) -> &'static str {
        match self {
            TorchDevice::Cpu => "cpu",
            TorchDevice::Cuda => "cuda",
            TorchDevice::Mps => "mps",
        }
    }

    pub fn parse(s: &str) -> Option<TorchDevice> {
        Self::ALL.into_iter().find(|d| d.as_str() == s)
    }
}

#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct KernelResult {
    pub name: String,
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
    pub buffers_per_step: f64,
    pub submissions_per_step: f64,
    /// Bind groups created per warmed-up step (files from before it was recorded read 0).
    #[serde(default)]
    pub bind_groups_per_step: f64,
}

#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct AdapterResult {
    pub name: String,
    pub backend: String,
    pub device_type: String,
    pub driver: String,
    /// "gpu-timestamps" or "wall": how kernel times were taken.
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
    pub cold_start_ms: f64,
    pub kernels: Vec<KernelResult>,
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

/// A PyTorch step server (`benches/pytorch_step.py --serve`): one request, one answer.
pub struct PyTorch {
    child: std::process::Child,
    out: std::io::BufReader<std::process::ChildStdout>,
    /// The precisions the server times on its device (`fp32` first).
    pub precisions: Vec<String>,
    pub device: TorchDevice,
}

/// One answer of the server: the wall-clock figure and the device-event one.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Timed {
    pub wall: f64,
    pub event: f64,
}

/// Where the step script is: `TGRAPH_PYTORCH_SCRIPT`, else the source tree's.
fn pytorch_script() -> std::path::PathBuf {
    std::env::var_os("TGRAPH_PYTORCH_SCRIPT").map(Into::into).unwrap_or_else(|| {
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../benches/pytorch_step.py")
    })
}

/// Whether `python`'s PyTorch can run on `device` (`pytorch_step.py --check-device`): `Err`
/// is the script's one-line reason, e.g. no CUDA in that build or no GPU visible.
pub fn check_pytorch_device(
    python: &std::path::Path,
    device: TorchDevice,
) -> std::result::Result<(), String> {
    let script = pytorch_script();
    let out = std::process::Command::new(python)
        .arg(&script)
        .args(["--check-device", "--device", device.as_str()])
        .stderr(std::process::Stdio::inherit())
        .output()
        .map_err(|e| format!("starting {} {}: {e}", python.display(), script.display()))?;
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text.lines().last().unwrap_or("").trim();
    if out.status.success() && line == format!("ok {}", device.as_str()) {
        return Ok(());
    }
    let reason = strip_error(line, device);
    Err(if reason.is_empty() {
        format!("{} {} --check-device failed", python.display(), script.display())
    } else {
        reason.to_string()
    })
}

/// The reason in the script's `error: [--device DEV: ]REASON` line.
fn strip_error(line: &str, device: TorchDevice) -> &str {
    let line = line.strip_prefix("error: ").unwrap_or(line);
    line.strip_prefix(&format!("--device {}: ", device.as_str())).unwrap_or(line)
}

/// Parses `WALL EVENT` (or a lone `WALL`, whose event figure is then the same).
fn parse_timed(line: &str) -> Option<Timed> {
    let mut words = line.split_whitespace().map(|w| w.parse::<f64>().ok());
    let wall = words.next()??;
    let event = match words.next() {
        Some(e) => e?,
        None => wall,
    };
    (words.next().is_none() && wall.is_finite() && event.is_finite()).then_some(Timed { wall, event })
}

impl PyTorch {
    /// Starts the server on `device` and waits for it to be ready.
    pub fn start(python: &std::path::Path, device: TorchDevice) -> std::result::Result<PyTorch, String> {
        use std::io::BufRead;
        use std::process::{Command, Stdio};
        let script = pytorch_script();
        let mut child = Command::new(python)
            .arg(&script)
            .args(["--serve", "--threads", "2", "--device", device.as_str()])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .map_err(|e| format!("starting {} {}: {e}", python.display(), script.display()))?;
        let out =
            std::io::BufReader::new(child.stdout.take().ok_or("no stdout from the PyTorch step server")?);
        let mut py = PyTorch { child, out, precisions: Vec::new(), device };
        let mut line = String::new();
        py.out.read_line(&mut line).map_err(|e| e.to_string())?;
        let mut words = line.split_whitespace();
        if words.next() != Some("ready") {
            let line = line.trim();
            return Err(if line.starts_with("error: ") {
                strip_error(line, device).to_string()
            } else {
                format!("the PyTorch step server did not start ({line:?})")
            });
        }
        py.precisions = words.map(String::from).collect();
        if py.precisions.is_empty() {
            // A server from before the precisions were announced: fp32 only.
            py.precisions.push("fp32".into());
        }
        Ok(py)
    }

    fn ask(&mut self, request: &str) -> Result<Timed, BenchError> {
        use std::io::{BufRead, Write};
        let fail = |msg: String| BenchError::PyTorch(format!("step server: {msg}"));
        let stdin = self.child.stdin.as_mut().ok_or_else(|| fail("closed".into()))?;
        writeln!(stdin, "{request}").and_then(|_| stdin.flush()).map_err(|e| fail(e.to_string()))?;
        let mut line = String::new();
        self.out.read_line(&mut line).map_err(|e| fail(e.to_string()))?;
        parse_timed(&line).ok_or_else(|| fail(format!("{request:?} answered {:?}", line.trim())))
    }

    /// Milliseconds of one step of the configuration in `precision` (built and warmed up on
    /// first use): wall clock and device events.
    pub fn step(
        &mut self,
        repr: Repr,
        b: usize,
        n: usize,
        factorized: bool,
        precision: &str,
    ) -> Result<Timed, BenchError> {
        let path = if factorized { "factorised" } else { "naive" };
        self.ask(&format!("step {} {b} {n} {path} {precision}", repr.as_str()))
    }

    /// GFLOP/s of one sgemm in `precision` (2048³ on the CPU, 4096³ on a GPU).
    pub fn peak(&mut self, precision: &str) -> Result<Timed, BenchError> {
        self.ask(&format!("peak {precision}"))
    }

    /// GB/s (read + written) of one large copy on PyTorch's device.
    pub fn copy(&mut self) -> Result<Timed, BenchError> {
        self.ask("copy")
    }
}

impl Drop for PyTorch {
    fn drop(&mut self) {
        // End of input ends the server.
        drop(self.child.stdin.take());
        let _ = self.child.wait();
    }
}

/// A Python with torch: `TGRAPH_PYTHON`, else `python3`; `Err` says what was tried.
pub fn find_pytorch() -> std::result::Result<std::path::PathBuf, String> {
    let candidates: Vec<std::path::PathBuf> =
        std::env::var_os("TGRAPH_PYTHON").map(Into::into).into_iter().chain(["python3".into()]).collect();
    for py in &candidates {
        let ok = std::process::Command::new(py)
            .args(["-c", "import torch"])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
        if ok {
            return Ok(py.clone());
        }
    }
    let tried: Vec<String> = candidates.iter().map(|p| p.display().to_string()).collect();
    Err(format!("no Python with torch found (tried {}; set TGRAPH_PYTHON)", tried.join(", ")))
}

/// Official sizes (docs/spec.md §3).
const D: usize = 2096;
const H1: usize = 1024;

/// Useful FLOPs of one training step: 2·M·N·K for each matmul of forward, dX and dW.
pub fn step_flops(cfg: &HeadConfig, cameras: usize, rows: usize) -> f64 {
    let (d, h1, h2) = (cfg.feature_dim as f64, cfg.hidden1 as f64, cfg.hidden2 as f64);
    let (c, r) = (cameras as f64, rows as f64);
    let rest = 6.0 * r * (h1 * h1 + h1 * h2 + 2.0 * h2 * h2 + 3.0 * h2);
    let first = if cfg.factorized { 12.0 * c * d * h1 } else { 6.0 * r * 2.0 * d * h1 };
    first + rest
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    if v.is_empty() {
        return f64::NAN;
    }
    v[v.len() / 2]
}

/// The fastest sample: the estimator of a cost that noise can only lengthen.
fn fastest(v: &[f64]) -> f64 {
    v.iter().copied().fold(f64::NAN, f64::min)
}

/// How a time was taken.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Timing {
    GpuTimestamps,
    Wall,
}

fn wall_ms(engine: &Engine, copies: usize, record: &dyn Fn(&mut Commands) -> Result<()>) -> Result<f64> {
    let mut c = engine.commands("bench");
    for _ in 0..copies {
        record(&mut c)?;
    }
    let t0 = Instant::now();
    c.submit()?.wait()?;
    Ok(t0.elapsed().as_secs_f64() * 1e3 / copies as f64)
}

/// Times what `record` dispatches, as the fastest of `reps` samples: GPU timestamps around
/// each dispatch (summed per repetition) where the adapter has them and they agree with the
/// wall clock, else the wall clock of a submission — with short kernels repeated inside one
/// submission so that its overhead does not count. CPU implementations' timestamps can read
/// near zero for long kernels, hence the cross-check.
fn time_kernel(
    engine: &Engine,
    reps: usize,
    record: &dyn Fn(&mut Commands) -> Result<()>,
) -> Result<(f64, Timing)> {
    let (ms, _, how) = time_kernel_spread(engine, reps, record)?;
    Ok((ms, how))
}

/// [`time_kernel`] with the median of the same samples: `(fastest, median, timing)`.
fn time_kernel_spread(
    engine: &Engine,
    reps: usize,
    record: &dyn Fn(&mut Commands) -> Result<()>,
) -> Result<(f64, f64, Timing)> {
    // Warm-up: compiles the pipelines (and lets slow-compiling tiers finish), settles the pool.
    for _ in 0..2 {
        let mut c = engine.commands("bench warm-up");
        record(&mut c)?;
        c.submit()?.wait()?;
        engine.finish_background_compiles();
    }
    let single = wall_ms(engine, 1, record)?;
    let copies = ((5.0 / single.max(1e-3)).ceil() as usize).clamp(1, 50);
    let mut walls = Vec::with_capacity(reps);
    for _ in 0..reps {
        walls.push(wall_ms(engine, copies, record)?);
    }
    let wall = fastest(&walls);
    if engine.has_timestamps() {
        let mut c = engine.commands("bench");
        c.profile(true);
        let mut per_rep = 0;
        for k in 0..reps {
            record(&mut c)?;
            if k == 0 {
                per_rep = c.num_dispatches();
            }
        }
        let t = c.submit()?.timings()?.unwrap_or_default();
        let sums: Vec<f64> = t.chunks(per_rep.max(1)).map(|ch| ch.iter().map(|d| d.ms).sum()).collect();
        let gpu = fastest(&sums);
        if gpu.is_finite() && gpu > 0.5 * wall && gpu < 1.5 * wall {
            return Ok((gpu, median(sums), Timing::GpuTimestamps));
        }
    }
    Ok((wall, median(walls), Timing::Wall))
}

/// FMA probe invocations per dispatch: 2 Mi (32 768 workgroups of 64, one grid row, so
/// every invocation counted is one that runs), fewer only where the adapter's grid limit is
/// lower. The largest GPUs keep about 0.3 Mi (H100: 132 SMs × 2048) to 0.8 Mi (MI300X: 304
/// CUs × 2560) invocations resident, so 2 Mi is several full waves and a partial last wave
/// costs little; CPU implementations only need a few per thread and SIMD lane.
/// `max_workgroups_per_dimension` is the adapter's `max_compute_workgroups_per_dimension`.
pub fn fma_invocations(max_workgroups_per_dimension: u32) -> usize {
    const GROUPS: usize = 1 << 15;
    GROUPS.min(max_workgroups_per_dimension as usize) * 64
}

/// FMA probe invocations on a CPU implementation (256 workgroups of 64): enough for every
/// thread and SIMD lane, few enough that each runs many iterations, so the count measures
/// the chains rather than the start of 2 Mi invocations (on Mesa 25.0's llvmpipe one
/// iteration per invocation read half the rate of 64).
pub const CPU_FMA_INVOCATIONS: usize = 1 << 14;

/// The FMA probe's invocations per dispatch on this engine's adapter: [`CPU_FMA_INVOCATIONS`]
/// on a CPU implementation, else [`fma_invocations`].
pub fn fma_probe_invocations(engine: &Engine) -> usize {
    if engine.adapter().device_type == "Cpu" {
        CPU_FMA_INVOCATIONS
    } else {
        fma_invocations(engine.limits().max_compute_workgroups_per_dimension)
    }
}

/// Register-only multiply-add throughput in GFLOP/s (shaders/peak.rs): the fastest of the
/// `fma()` chains, the same chains written `a * x + y`, and those with a short loop body,
/// since compilers treat them differently (Mesa 25.0's lavapipe runs the long bodies 3–6×
/// slower than 22.3's) and the kernels use all of them.
pub fn peak_gflops(engine: &Engine, reps: usize) -> Result<f64> {
    let mut best = 0.0f64;
    for form in tgraph::ops::peak::FmaForm::ALL {
        best = best.max(peak_gflops_form(engine, reps, form)?);
    }
    Ok(best)
}

/// [`peak_gflops`] for one way of writing the multiply-adds.
pub fn peak_gflops_form(engine: &Engine, reps: usize, form: tgraph::ops::peak::FmaForm) -> Result<f64> {
    let len = fma_probe_invocations(engine);
    let src = engine.upload(&[0.5f32; 4])?;
    let dst = engine.storage((16 * len) as u64)?;
    // The invocations the grid really runs (grid_1d folds a long grid into rows).
    let ran = tgraph::gpu::invocations(tgraph::gpu::grid_1d(len, 64), 64) as f64;
    let mut iters = 1u32;
    loop {
        // x < 1 and y small keep the chains finite and away from denormals.
        let (ms, _) = time_kernel(engine, reps, &|c| {
            tgraph::ops::peak::fma_form(
                c,
                form,
                len,
                iters,
                0.999,
                0.001,
                &Binding::whole(&src),
                &Binding::whole(&dst),
            )
        })?;
        // Long enough to swamp launch overheads, bounded so slow adapters finish.
        if ms >= 20.0 || iters >= 1 << 16 {
            let per_iter = form.flops_per_iteration() as f64;
            let flops = ran * iters as f64 * per_iter;
            return Ok(flops / (ms * 1e-3) / 1e9);
        }
        iters *= 4;
    }
}

/// Bytes the copy probe moves per pass, and in how many buffers: at least 256 MiB (beyond
/// any GPU's last-level cache: 50 MB on H100, 256 MB of Infinity Cache on MI300X), in
/// buffers no larger than the engine's storage binding limit, at most 128 MiB each.
pub fn copy_probe_size(max_binding: u64) -> (u64, usize) {
    const TOTAL: u64 = 256 << 20;
    // Whole multiples of 4 vec4s (one invocation's work).
    let chunk = max_binding.min(128 << 20) / 64 * 64;
    let buffers = TOTAL.div_ceil(chunk.max(64)) as usize;
    (chunk, buffers)
}

/// Copy bandwidth in GB/s (bytes read + written), vec4 loads and stores, over
/// [`copy_probe_size`]'s buffers, one dispatch each, in one submission.
pub fn peak_gbps(engine: &Engine, reps: usize) -> Result<f64> {
    let (chunk, buffers) = copy_probe_size(engine.max_binding());
    let n4 = (chunk / 16) as usize;
    let ones = vec![1.0f32; (chunk / 4) as usize];
    let mut pairs = Vec::with_capacity(buffers);
    for _ in 0..buffers {
        pairs.push((engine.upload(&ones)?, engine.storage(chunk)?));
    }
    drop(ones);
    let (ms, _) = time_kernel(engine, reps, &|c| {
        for (src, dst) in &pairs {
            tgraph::ops::peak::copy(c, n4, &Binding::whole(src), &Binding::whole(dst))?;
        }
        Ok(())
    })?;
    Ok(2.0 * (chunk as f64) * buffers as f64 / (ms * 1e-3) / 1e9)
}

/// The rows measured above 100 % of their probe, as one line each; marks those kernels.
pub fn probe_failures(
    kernels: &mut [KernelResult],
    steps: &[StepResult],
    peak_gflops: f64,
    peak_gbps: f64,
) -> Vec<String> {
    let mut out = Vec::new();
    for k in kernels.iter_mut() {
        if k.pct_of_peak > 100.0 {
            k.probe_failure = true;
            let (rate, probe) = match (k.gflops, k.gbps) {
                (Some(g), _) => (format!("{g:.1} GFLOP/s"), format!("the FMA peak {peak_gflops:.1} GFLOP/s")),
                (_, Some(b)) => (format!("{b:.1} GB/s"), format!("the copy bandwidth {peak_gbps:.1} GB/s")),
                _ => (String::new(), String::new()),
            };
            out.push(format!("{} ({}): {rate} is {:.0} % of {probe}", k.name, k.shape, k.pct_of_peak));
        }
    }
    for s in steps {
        if s.efficiency > 1.0 {
            out.push(format!(
                "step {} B={} n={} {}: {:.0} % of the FMA peak {peak_gflops:.1} GFLOP/s",
                s.repr,
                s.b,
                s.n,
                if s.factorized { "factorised" } else { "naive" },
                100.0 * s.efficiency
            ));
        }
    }
    out
}

fn rand_tensor(engine: &Engine, rows: usize, cols: usize, seed: u64) -> Result<Tensor> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let v: Vec<f32> = (0..rows * cols).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    Tensor::from_host(engine, &v, rows, cols)
}

struct Ctx<'a> {
    engine: &'a Engine,
    reps: usize,
    peak_gflops: f64,
    peak_gbps: f64,
    out: Vec<KernelResult>,
    /// Whether every kernel time came from GPU timestamps.
    all_timestamps: bool,
    /// The FMA peak probes so far (the first before any kernel).
    peaks: Vec<f64>,
}

impl<'a> Ctx<'a> {
    /// Times `record`, noting whether GPU timestamps timed it.
    fn timed(&mut self, record: &dyn Fn(&mut Commands) -> Result<()>) -> Result<(f64, f64)> {
        let (ms, med, how) = time_kernel_spread(self.engine, self.reps, record)?;
        self.all_timestamps &= how == Timing::GpuTimestamps;
        Ok((ms, med))
    }

    /// One more FMA peak probe, between two groups of kernels.
    fn probe(&mut self) -> Result<()> {
        self.peaks.push(peak_gflops(self.engine, 1)?);
        Ok(())
    }
    fn compute(
        &mut self,
        name: &str,
        shape: String,
        flops: f64,
        record: &dyn Fn(&mut Commands) -> Result<()>,
    ) -> Result<()> {
        let (ms, ms_median) = self.timed(record)?;
        let gflops = flops / (ms * 1e-3) / 1e9;
        // Provisional: `rescale_to_best_peak` redoes it over every probe of the run.
        self.out.push(KernelResult {
            name: name.into(),
            shape,
            ms,
            gflops: Some(gflops),
            gbps: None,
            pct_of_peak: 100.0 * gflops / self.peak_gflops,
            ms_median,
            linear_path: None,
            probe_failure: false,
        });
        Ok(())
    }
    fn memory(
        &mut self,
        name: &str,
        shape: String,
        bytes: f64,
        record: &dyn Fn(&mut Commands) -> Result<()>,
    ) -> Result<()> {
        let (ms, ms_median) = self.timed(record)?;
        let gbps = bytes / (ms * 1e-3) / 1e9;
        self.out.push(KernelResult {
            name: name.into(),
            shape,
            ms,
            gflops: None,
            gbps: Some(gbps),
            pct_of_peak: 100.0 * gbps / self.peak_gbps,
            ms_median,
            linear_path: None,
            probe_failure: false,
        });
        Ok(())
    }

    /// Runs `rows` on this engine and on each of `others` (the same adapter, other
    /// dense-layer paths), tagging names and rows with the path when there are several.
    fn on_paths(
        &mut self,
        others: &'a [Engine],
        rows: &dyn Fn(&mut Ctx<'a>, &str) -> Result<()>,
    ) -> Result<()> {
        let main = self.engine;
        for e in std::iter::once(main).chain(others) {
            self.engine = e;
            let start = self.out.len();
            let path = linear_path_name(e.linear_path());
            let tag = if others.is_empty() { String::new() } else { format!(" [{path}]") };
            let done = rows(self, &tag);
            self.engine = main;
            done?;
            if !others.is_empty() {
                for k in &mut self.out[start..] {
                    k.linear_path = Some(path.into());
                }
            }
        }
        Ok(())
    }

    /// Forward, dX and dW of one `[out, inp]` layer over `m` rows.
    fn layer(&mut self, name: &str, m: usize, inp: usize, out: usize) -> Result<()> {
        let e = self.engine;
        let x = rand_tensor(e, m, inp, 1)?;
        let dy = rand_tensor(e, m, out, 2)?;
        let y = Tensor::empty(e, m, out)?;
        let dx = Tensor::empty(e, m, inp)?;
        let mut params = ParamSet::zeros(e, &linear_tensors(&[("l", inp, out)]))?;
        params.init_linear_uniform(&mut rand_chacha::ChaCha8Rng::seed_from_u64(3))?;
        let lp = params.linear("l")?;
        let flops = 2.0 * (m * inp * out) as f64;
        let shape = format!("{m}x{inp}->{out}");
        let xv = View::rows(x.buf(), 0, inp);
        let dyv = View::rows(dy.buf(), 0, out);
        self.compute(&format!("{name} forward"), shape.clone(), flops, &|c| {
            let yv = View::rows(y.buf(), 0, out);
            linear::forward(c, &xv, m, &lp.values, lp.w, lp.b, &yv, &linear::Epilogue::None)
        })?;
        self.compute(&format!("{name} dX"), shape.clone(), flops, &|c| {
            linear::backward_input(c, &dyv, m, &lp.values, lp.w, &View::rows(dx.buf(), 0, inp), false)
        })?;
        self.compute(&format!("{name} dW"), shape, flops, &|c| {
            linear::backward_weight(c, &dyv, &xv, m, &lp.grads, lp.w, Some(lp.b))
        })
    }
}

/// How `TGRAPH_LINEAR` names a dense-layer path.
pub fn linear_path_name(path: LinearPath) -> &'static str {
    match path {
        LinearPath::Portable => "portable",
        LinearPath::CpuSubgroup => "cpu",
        LinearPath::CpuNoSubgroup => "cpu-nosg",
    }
}

/// Engines on `engine`'s adapter for the dense-layer paths it does not run itself but the
/// adapter can: the portable kernel beside the CPU kernels on a CPU implementation (and the
/// CPU kernels beside a forced portable path there); nothing on a GPU, which has one path.
pub fn other_linear_engines(engine: &Engine) -> Result<Vec<Engine>> {
    let a = engine.adapter();
    let other = match engine.linear_path() {
        LinearPath::Portable if a.device_type == "Cpu" => {
            // The engine itself falls back to the no-subgroup form without the feature.
            if a.subgroup_min_size == 8 && a.subgroup_max_size == 8 {
                LinearPath::CpuSubgroup
            } else {
                LinearPath::CpuNoSubgroup
            }
        }
        LinearPath::Portable => return Ok(Vec::new()),
        LinearPath::CpuSubgroup | LinearPath::CpuNoSubgroup => LinearPath::Portable,
    };
    let opts = EngineOptions {
        adapter: AdapterChoice::Named(a.label()),
        linear: Some(other),
        max_binding_override: Some(engine.max_binding()),
        ..Default::default()
    };
    Ok(vec![Engine::with_options(opts)?])
}

/// Forward, dX and dW rows of one `[out, inp]` dense layer over `m` rows on `engine`'s own
/// path and on every path of `others` (see [`other_linear_engines`]); `%` of `peak_gflops`.
pub fn dense_layer_rows(
    engine: &Engine,
    others: &[Engine],
    reps: usize,
    peak_gflops: f64,
    name: &str,
    (m, inp, out): (usize, usize, usize),
) -> Result<Vec<KernelResult>> {
    let mut ctx = Ctx {
        engine,
        reps,
        peak_gflops,
        peak_gbps: f64::NAN,
        out: Vec::new(),
        all_timestamps: true,
        peaks: Vec::new(),
    };
    ctx.on_paths(others, &|c, tag| c.layer(&format!("{name}{tag}"), m, inp, out))?;
    Ok(ctx.out)
}

/// The factorised first layer at the official shape: per-camera projections `[A | B]`.
/// `tag` goes into the row names (the dense-layer path, when several run).
fn factorised_embed(ctx: &mut Ctx, cams: usize, tag: &str) -> Result<()> {
    let e = ctx.engine;
    let f = rand_tensor(e, cams, D, 4)?;
    let dab = rand_tensor(e, cams, 2 * H1, 5)?;
    let ab = Tensor::empty(e, cams, 2 * H1)?;
    let df = Tensor::empty(e, cams, D)?;
    let mut params = ParamSet::zeros(e, &linear_tensors(&[("embed_feature", 2 * D, H1)]))?;
    params.init_linear_uniform(&mut rand_chacha::ChaCha8Rng::seed_from_u64(6))?;
    let p = params.linear("embed_feature")?;
    let halves = [
        WeightView { off: p.w.off, out: H1, inp: D, ld: 2 * D },
        WeightView { off: p.w.off + D, out: H1, inp: D, ld: 2 * D },
    ];
    let flops = 2.0 * 2.0 * (cams * D * H1) as f64;
    let shape = format!("{cams}x{D}->2x{H1}");
    ctx.compute(&format!("embed_feature (factorised){tag} forward"), shape.clone(), flops, &|c| {
        for (k, w) in halves.iter().enumerate() {
            let wt = View { buf: p.values.clone(), off: w.off, rs: 1, cs: w.ld };
            let out = View { buf: ab.buf().clone(), off: k * H1, rs: 2 * H1, cs: 1 };
            linear::gemm(c, cams, H1, D, &View::rows(f.buf(), 0, D), &wt, &out, None, false)?;
        }
        Ok(())
    })?;
    ctx.compute(&format!("embed_feature (factorised){tag} dX"), shape.clone(), flops, &|c| {
        for (k, w) in halves.iter().enumerate() {
            let da = View { buf: dab.buf().clone(), off: k * H1, rs: 2 * H1, cs: 1 };
            let wv = View { buf: p.values.clone(), off: w.off, rs: w.ld, cs: 1 };
            linear::gemm(c, cams, D, H1, &da, &wv, &View::rows(df.buf(), 0, D), None, k == 1)?;
        }
        Ok(())
    })?;
    ctx.compute(&format!("embed_feature (factorised){tag} dW"), shape, flops, &|c| {
        for (k, w) in halves.iter().enumerate() {
            let dt = View { buf: dab.buf().clone(), off: k * H1, rs: 1, cs: 2 * H1 };
            let dw = View { buf: p.grads.clone(), off: w.off, rs: w.ld, cs: 1 };
            linear::gemm(c, H1, D, cams, &dt, &View::rows(f.buf(), 0, D), &dw, None, true)?;
        }
        Ok(())
    })
}

/// Gathers, scatters, the loss and the element-wise ops: memory-bound, in GB/s.
fn memory_kernels(ctx: &mut Ctx, layout: &BatchLayout, repr: Repr) -> Result<()> {
    let e = ctx.engine;
    let ix = PairIndex::new(e, layout, repr.into())?;
    let (c, r) = (layout.num_cameras(), ix.rows);
    let tag = repr.as_str();
    let f = rand_tensor(e, c, D, 7)?;
    let rows2d = Tensor::empty(e, r, 2 * D)?;
    let df = Tensor::empty(e, c, D)?;
    ctx.memory(&format!("pair_gather {tag}"), format!("{r}x{}", 2 * D), (2 * r * 2 * D * 4) as f64, &|cm| {
        pair_gather::gather(cm, &ix, &f.binding(), D, &rows2d.binding())
    })?;
    ctx.memory(&format!("pair_scatter {tag}"), format!("{c}x{D}"), (2 * r * 2 * D * 4) as f64, &|cm| {
        pair_gather::gather_backward(cm, &ix, &rows2d.binding(), D, &df.binding())
    })?;
    let ab = rand_tensor(e, c, 2 * H1, 8)?;
    let bias = rand_tensor(e, H1, 1, 9)?;
    let emb = Tensor::empty(e, r, H1)?;
    let dab = Tensor::empty(e, c, 2 * H1)?;
    ctx.memory(&format!("pair_gather_add {tag}"), format!("{r}x{H1}"), (3 * r * H1 * 4) as f64, &|cm| {
        pair_gather::gather_add(cm, &ix, &ab.binding(), H1, &bias.binding(), 0, &emb.binding())
    })?;
    ctx.memory(
        &format!("pair_scatter_split {tag}"),
        format!("{c}x{}", 2 * H1),
        (2 * r * H1 * 4) as f64,
        &|cm| pair_gather::gather_add_backward(cm, &ix, &emb.binding(), H1, &dab.binding()),
    )?;
    let len = r * H1;
    let y = Tensor::empty(e, r, H1)?;
    ctx.memory(&format!("leaky_relu {tag}"), format!("{r}x{H1}"), (2 * len * 4) as f64, &|cm| {
        activation::leaky_relu(cm, len, 0.01, &emb.binding(), &y.binding())
    })?;
    ctx.memory(&format!("leaky_relu backward {tag}"), format!("{r}x{H1}"), (3 * len * 4) as f64, &|cm| {
        activation::leaky_relu_backward(cm, len, 0.01, &emb.binding(), &emb.binding(), &y.binding(), false)
    })?;
    let pred = rand_tensor(e, r, 3, 10)?;
    let target = rand_tensor(e, r, 3, 11)?;
    let (mask, rows) = loss_rows(e, layout, &ix, repr)?;
    let grad = Tensor::empty(e, r, 3)?;
    let partial = Tensor::empty(e, layout.num_sequences(), 1)?;
    let loss = Tensor::empty(e, 1, 1)?;
    let inputs = l1_loss::LossInputs {
        pred: pred.binding(),
        target: target.binding(),
        mask: mask.binding(),
        z_offset: 1.0,
    };
    ctx.memory(
        &format!("l1_loss forward+backward {tag}"),
        format!("{r}x3"),
        (r * 4 * (3 + 3 + 1 + 3) * 2) as f64,
        &|cm| {
            l1_loss::forward(cm, &rows, &inputs, &partial.binding(), &loss.binding())?;
            l1_loss::backward(cm, &rows, &inputs, 1.0, &grad.binding(), &partial.binding())
        },
    )
}

/// The loss rows of every pair of `layout` (mean reduction, the head's k scaling) and an
/// all-ones mask: what the l1_loss and decode + loss rows time.
fn loss_rows(
    e: &Engine,
    layout: &BatchLayout,
    ix: &PairIndex,
    repr: Repr,
) -> Result<(Tensor, l1_loss::LossRows)> {
    let r = ix.rows;
    let mask = Tensor::from_host(e, &vec![1.0; r], r, 1)?;
    let scale: Vec<f32> =
        l1_loss::tgraph_scales(layout, repr, l1_loss::Reduction::Mean).iter().map(|&v| v as f32).collect();
    let scale = Tensor::from_host(e, &scale, scale.len(), 1)?;
    let rows = l1_loss::LossRows {
        offs: ix.offsets_binding(),
        row_base: layout.num_sequences() + 1,
        sequences: layout.num_sequences(),
        rows: r,
        row_start: 0,
        scale: scale.binding(),
    };
    Ok((mask, rows))
}

/// The fused decode + loss (forward, dL/dh, dW and db: three dispatches) at the official
/// width, in GB/s of its compulsory traffic (h read, dL/dh written), against the separate
/// `decode.1` and `l1_loss` rows above.
fn decode_loss_kernel(ctx: &mut Ctx, layout: &BatchLayout, repr: Repr) -> Result<()> {
    use tgraph::ops::decode_loss;
    let e = ctx.engine;
    let h2 = HeadConfig::official(repr).hidden2;
    let ix = PairIndex::new(e, layout, repr.into())?;
    let r = ix.rows;
    let h = rand_tensor(e, r, h2, 13)?;
    let target = rand_tensor(e, r, 3, 14)?;
    let (mask, rows) = loss_rows(e, layout, &ix, repr)?;
    let mut params = ParamSet::zeros(e, &linear_tensors(&[("decode.1", h2, 3)]))?;
    params.init_linear_uniform(&mut rand_chacha::ChaCha8Rng::seed_from_u64(15))?;
    let p = params.linear("decode.1")?;
    let wt = decode_loss::DecodeWeight { w: p.w, bias_off: p.b, slope: 0.01, input_activated: false };
    let dh = Tensor::empty(e, r, h2)?;
    let part = Tensor::empty(e, decode_loss::partials_len(r, h2), 1)?;
    let inputs = decode_loss::DecodeInputs {
        h: h.binding(),
        target: target.binding(),
        mask: mask.binding(),
        z_offset: repr.z_offset(),
    };
    let bytes = (2 * r * h2 * 4) as f64;
    let name = format!("decode.1 + l1_loss fused {}", repr.as_str());
    ctx.memory(&name, format!("{r}x{h2}->3"), bytes, &|cm| {
        decode_loss::forward(cm, &rows, h2, &inputs, &p.values, &wt, 1.0, &dh.binding(), &part.binding())?;
        decode_loss::backward(cm, r, h2, part.buf(), &p.grads, &wt)
    })
}

/// The cross-view transformer host's LayerNorm (memory-bound) and attention (compute) at its
/// default width (d = 128, 4 heads) over a batch of B = 22 sequences of n = 8 views.
fn transformer_kernels(ctx: &mut Ctx, layout: &BatchLayout) -> Result<()> {
    let (e, d, heads) = (ctx.engine, 128, 4);
    let rows = layout.num_cameras();
    let shape = format!("{rows}x{d}");
    let params = ParamSet::zeros(e, &norm_tensors(&[("norm", d)]))?;
    params.init_norm("norm")?;
    let p = params.norm("norm")?;
    let (x, dy) = (rand_tensor(e, rows, d, 12)?, rand_tensor(e, rows, d, 13)?);
    let (y, dx, stats) = (Tensor::empty(e, rows, d)?, Tensor::empty(e, rows, d)?, Tensor::empty(e, rows, 2)?);
    // Useful traffic: x in, y out; x and dy in, dx out (the per-column parameter pass
    // re-reads x and dy).
    ctx.memory("layer_norm forward", shape.clone(), (2 * rows * d * 4) as f64, &|c| {
        layer_norm::forward(c, rows, &p, 1e-5, &x.binding(), &stats.binding(), &y.binding())
    })?;
    ctx.memory("layer_norm backward", shape, (3 * rows * d * 4) as f64, &|c| {
        let dxb = dx.binding();
        layer_norm::backward(
            c,
            rows,
            &p,
            1e-5,
            &x.binding(),
            &stats.binding(),
            &dy.binding(),
            Some((&dxb, false)),
        )
    })?;
    let ix = SeqIndex::new(e, layout)?;
    let qkv = rand_tensor(e, rows, 3 * d, 14)?;
    let probs = Tensor::empty(e, ix.probs_len(heads), 1)?;
    let ds = Tensor::empty(e, ix.probs_len(heads), 1)?;
    let dqkv = Tensor::empty(e, rows, 3 * d)?;
    // Per sequence and head: q kᵀ and P v forward (2 n² dh FLOPs each); dP, dq, dk, dv backward.
    let flops = 2.0 * (ix.pairs * d) as f64;
    let shape = format!("{rows}x{}->{d} h{heads}", 3 * d);
    ctx.compute("attention forward", shape.clone(), 2.0 * flops, &|c| {
        attention::forward(c, &ix, d, heads, &qkv.binding(), &probs.binding(), &y.binding())
    })?;
    ctx.compute("attention dX", shape, 4.0 * flops, &|c| {
        let (q, pr, g, s, o) = (qkv.binding(), probs.binding(), dy.binding(), ds.binding(), dqkv.binding());
        attention::backward(c, &ix, d, heads, &q, &pr, &g, &s, &o, false)
    })
}

/// AdamW over all the head's parameters.
fn adamw_kernel(ctx: &mut Ctx) -> Result<()> {
    let e = ctx.engine;
    let cfg = HeadConfig::official(Repr::PairT);
    let mut params = ParamSet::zeros(e, &linear_tensors(&cfg.layers()))?;
    let n = params.flat_len();
    let adam = cfg.adamw;
    let cell = std::cell::RefCell::new(&mut params);
    // Reads θ, g, m, v (and g again for the finite check); writes θ, m, v.
    ctx.memory("adamw (all parameters)", format!("{}", cfg.num_params()), (8 * n * 4) as f64, &|c| {
        cell.borrow_mut().adamw_step(c, &adam)
    })
}

/// Benchmarks one adapter.
pub fn bench_adapter(
    engine: &Engine,
    opts: &BenchOptions,
    progress: &mut dyn FnMut(&str),
) -> Result<AdapterResult, BenchError> {
    let reps = if opts.quick { 3 } else { 7 };
    progress("peak FMA");
    let peak_gflops = peak_gflops(engine, reps)?;
    progress("peak copy");
    let peak_gbps = peak_gbps(engine, reps)?;
    let (copy_chunk, copy_buffers) = copy_probe_size(engine.max_binding());
    let probe_sizes = ProbeSizes {
        fma_invocations: tgraph::gpu::invocations(
            tgraph::gpu::grid_1d(fma_probe_invocations(engine), 64),
            64,
        ),
        copy_bytes: copy_chunk * copy_buffers as u64,
        copy_buffers,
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

    // (repr, B, n, factorised, fused): the fused step next to the unfused one.
    let configs: Vec<(Repr, usize, usize, bool, bool)> = if opts.quick {
        vec![
            (Repr::PairT, 22, 8, true, true),
            (Repr::PairT, 22, 8, true, false),
            (Repr::PairT, 22, 8, false, true),
        ]
    } else {
        let mut v = Vec::new();
        for repr in [Repr::PairT, Repr::RelativeT] {
            for (b, n) in [(22, 8), (22, 4), (8, 8), (16, 8)] {
                for fact in [true, false] {
                    v.push((repr, b, n, fact, true));
                }
            }
            v.push((repr, 22, 8, true, false));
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

/// The experiment's training step (`Trainer::step`: the transformer host at its default sizes
/// and, for `pair-t` and `relative-t`, the T-Graph head, forward, backward and AdamW in one
/// submission) per variant at B = 16, n = 8, timed round-robin like the head's steps, each
/// round followed by a peak probe (into `peaks`).
pub fn experiment_steps(
    engine: &Engine,
    reps: usize,
    peaks: &mut Vec<f64>,
    progress: &mut dyn FnMut(&str),
) -> Result<Vec<ExperimentStepResult>> {
    use crate::experiment::config::Variant;
    use crate::experiment::data::Dataset;
    use crate::experiment::scene::RigChoice;
    use crate::experiment::trainer::Trainer;
    let (b, n) = (16, 8);
    progress("experiment data (orbit rig)");
    let cfg = crate::experiment::config::ExperimentConfig::quick();
    let data = Dataset::new(&RigChoice::Orbit, &cfg.scene, &cfg.observe, &cfg.data)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let batch = data.train.batch(n, b, cfg.scene.random_world, &mut rng)?;
    let lambda = cfg.train.lambdas.first().copied().unwrap_or(1.0);
    let mut runs = Vec::new();
    for variant in Variant::ALL {
        progress(&format!("experiment step {variant} (warm-up)"));
        let mut trainer = Trainer::new(engine, &cfg, variant, lambda, 0)?;
        for step in 0..2 {
            trainer.step(&batch, step, true)?;
            engine.finish_background_compiles();
        }
        runs.push((variant, trainer, Vec::with_capacity(reps)));
    }
    for k in 0..reps {
        progress(&format!("experiment steps, round {} of {reps}", k + 1));
        for (_, trainer, samples) in &mut runs {
            // Reading the losses back waits for the GPU, so the wall clock is the step.
            let t0 = Instant::now();
            trainer.step(&batch, 2 + k, true)?;
            samples.push(t0.elapsed().as_secs_f64() * 1e3);
        }
        peaks.push(peak_gflops(engine, 1)?);
    }
    Ok(runs
        .into_iter()
        .map(|(variant, _, samples)| ExperimentStepResult {
            variant: variant.as_str().into(),
            host: cfg.host.as_str().into(),
            b,
            n,
            ms: fastest(&samples),
            ms_median: median(samples),
        })
        .collect())
}

fn step_inputs(layout: &BatchLayout, repr: Repr) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(12);
    let f = (0..layout.num_cameras() * D).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    let r = layout.num_rows(repr);
    let t = (0..3 * r).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    (f, t, vec![1.0; r])
}

/// What the PyTorch side of [`bench_steps`] measured.
#[derive(Default)]
struct TorchSummary {
    peak_gflops: Option<f64>,
    copy_gbps: Option<f64>,
    peaks: Vec<PyTorchPeak>,
    steps: Vec<PyTorchStep>,
}

/// One step configuration being timed.
struct StepRun {
    /// (repr, B, n, factorised, fused), as given.
    config: (Repr, usize, usize, bool, bool),
    layout: BatchLayout,
    head: TGraphHead,
    inputs: (Vec<f32>, Vec<f32>, Vec<f32>),
    /// The features, resident on the device (as PyTorch's are): uploaded once, read in
    /// place by every step.
    features: std::sync::Arc<tgraph::gpu::pool::GpuBuffer>,
    samples: Vec<f64>,
    /// Per PyTorch precision: (wall, event) samples.
    torch_samples: Vec<Vec<Timed>>,
    buffers: u64,
    bind_groups: u64,
    submissions: u64,
}

/// Times every configuration's warmed-up step `reps` times, round-robin: a burst of other
/// load on a shared machine then lengthens one sample of several configurations instead of
/// every sample of one, and the fastest sample of each stays clean. Each tgraph step is
/// followed by the same step in PyTorch where given (in each of its precisions), and each
/// round by a peak probe (into `peaks`; PyTorch's sgemm and copy too), so ratios and shares
/// of peak are taken under the same load. Both sides keep the features on the device and
/// compute their gradient there (PyTorch's features require grad).
fn bench_steps(
    engine: &Engine,
    configs: &[(Repr, usize, usize, bool, bool)],
    peaks: &mut Vec<f64>,
    reps: usize,
    mut pytorch: Option<&mut PyTorch>,
    progress: &mut dyn FnMut(&str),
) -> Result<(Vec<StepResult>, TorchSummary), BenchError> {
    use tgraph::head::FeatureGrad;
    // The loss readback makes each step wait for the GPU, so the wall clock is the step.
    let opts = StepOptions { read_loss: true, feature_grad: FeatureGrad::Device, ..Default::default() };
    let mut runs = Vec::with_capacity(configs.len());
    let precisions: Vec<String> = pytorch.as_deref().map(|p| p.precisions.clone()).unwrap_or_default();
    // Per precision: (wall, event) sgemm samples; copy samples.
    let mut torch_peaks: Vec<Vec<Timed>> = vec![Vec::new(); precisions.len()];
    let mut torch_copies = Vec::new();
    for &(repr, b, n, factorized, fused) in configs {
        progress(&format!(
            "step {repr} B={b} n={n} {} {} (warm-up)",
            if factorized { "factorised" } else { "naive" },
            if fused { "fused" } else { "unfused" }
        ));
        let mut cfg = HeadConfig::official(repr);
        cfg.factorized = factorized;
        let layout = BatchLayout::uniform(b, n)?;
        let inputs = step_inputs(&layout, repr);
        let mut head = TGraphHead::new(engine, cfg)?;
        head.set_fused(fused);
        let features = engine.upload(&inputs.0)?;
        for _ in 0..2 {
            head.step(&layout, Features::device(features.raw()), &inputs.1, &inputs.2, &opts)?;
            engine.finish_background_compiles();
        }
        runs.push(StepRun {
            config: (repr, b, n, factorized, fused),
            layout,
            head,
            inputs,
            features,
            samples: Vec::with_capacity(reps),
            torch_samples: vec![Vec::with_capacity(reps); precisions.len()],
            buffers: 0,
            bind_groups: 0,
            submissions: 0,
        });
    }
    for k in 0..reps {
        progress(&format!("steps, round {} of {reps}", k + 1));
        for r in &mut runs {
            let (buf0, sub0) = (engine.buffers_created(), engine.submissions());
            let bg0 = engine.bind_groups_created();
            let t0 = Instant::now();
            let (_, t, m) = &r.inputs;
            r.head.step(&r.layout, Features::device(r.features.raw()), t, m, &opts)?;
            r.samples.push(t0.elapsed().as_secs_f64() * 1e3);
            r.buffers += engine.buffers_created() - buf0;
            r.bind_groups += engine.bind_groups_created() - bg0;
            r.submissions += engine.submissions() - sub0;
            if let Some(py) = pytorch.as_deref_mut() {
                let (repr, b, n, factorized, _) = r.config;
                for (p, samples) in precisions.iter().zip(&mut r.torch_samples) {
                    samples.push(py.step(repr, b, n, factorized, p)?);
                }
            }
        }
        progress(&format!("peak probe, round {} of {reps}", k + 1));
        peaks.push(peak_gflops(engine, 1)?);
        if let Some(py) = pytorch.as_deref_mut() {
            for (p, samples) in precisions.iter().zip(&mut torch_peaks) {
                samples.push(py.peak(p)?);
            }
            torch_copies.push(py.copy()?);
        }
    }
    let peak = peaks.iter().copied().fold(f64::NAN, f64::max);
    // Rates: the best event-timed sample (on the CPU the "events" are clock reads).
    let best_rate = |v: &[Timed]| v.iter().map(|t| t.event).fold(f64::NAN, f64::max);
    let mut torch = TorchSummary::default();
    for (k, (p, samples)) in precisions.iter().zip(&torch_peaks).enumerate() {
        if k == 0 {
            torch.peak_gflops = Some(best_rate(samples));
        } else {
            torch.peaks.push(PyTorchPeak { precision: p.clone(), gflops: best_rate(samples) });
        }
    }
    if !torch_copies.is_empty() {
        torch.copy_gbps = Some(best_rate(&torch_copies));
    }
    let mut steps = Vec::with_capacity(runs.len());
    for r in runs {
        let (repr, b, n, factorized, fused) = r.config;
        for (p, samples) in precisions.iter().zip(&r.torch_samples) {
            // fused/unfused is tgraph's switch: PyTorch's step is the same for both.
            if !fused {
                continue;
            }
            let walls: Vec<f64> = samples.iter().map(|t| t.wall).collect();
            let events: Vec<f64> = samples.iter().map(|t| t.event).collect();
            torch.steps.push(PyTorchStep {
                repr: repr.as_str().into(),
                b,
                n,
                factorized,
                precision: p.clone(),
                ms: fastest(&walls),
                ms_median: median(walls),
                event_ms: fastest(&events),
                event_ms_median: median(events),
            });
        }
        let fp32 = r.torch_samples.first().filter(|s| !s.is_empty());
        let walls: Option<Vec<f64>> = fp32.map(|s| s.iter().map(|t| t.wall).collect());
        let ms = fastest(&r.samples);
        let flops = step_flops(r.head.config(), r.layout.num_cameras(), r.layout.num_rows(repr));
        steps.push(StepResult {
            repr: repr.as_str().into(),
            b,
            n,
            factorized,
            fused,
            pytorch_ms: walls.as_deref().map(fastest),
            pytorch_ms_median: walls.map(median),
            pytorch_event_ms: (pytorch.as_deref().is_some_and(|p| p.device == TorchDevice::Cuda))
                .then(|| fp32.map(|s| s.iter().map(|t| t.event).fold(f64::NAN, f64::min)))
                .flatten(),
            ms,
            ms_median: median(r.samples),
            gflop: flops / 1e9,
            efficiency: flops / (ms * 1e-3) / 1e9 / peak,
            buffers_per_step: r.buffers as f64 / reps as f64,
            submissions_per_step: r.submissions as f64 / reps as f64,
            bind_groups_per_step: r.bind_groups as f64 / reps as f64,
        });
    }
    Ok((steps, torch))
}

/// A fresh engine on the same adapter, a new head and its first official pair-t step.
fn cold_start(engine: &Engine) -> Result<f64> {
    let name = engine.adapter().label();
    let layout = BatchLayout::uniform(22, 8)?;
    let (f, t, m) = step_inputs(&layout, Repr::PairT);
    let t0 = Instant::now();
    // The same kernels as the engine being benchmarked.
    let fresh = Engine::with_options(EngineOptions {
        adapter: AdapterChoice::Named(name),
        linear: Some(engine.linear_path()),
        tier: Some(engine.kernel_tier()),
        ..Default::default()
    })?;
    let mut head = TGraphHead::new(&fresh, HeadConfig::official(Repr::PairT))?;
    head.step(&layout, Features::Host(&f), &t, &m, &StepOptions { read_loss: true, ..Default::default() })?;
    let ms = t0.elapsed().as_secs_f64() * 1e3;
    // Not part of the cold start, but it must not run into the next measurement.
    fresh.finish_background_compiles();
    Ok(ms)
}

/// Short group label of a kernel result name (pair-t and shared kernels only).
fn chart_group(name: &str) -> Option<(String, String)> {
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
    Some((short, op.to_string()))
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
                let Some((g, op)) = chart_group(&k.name) else { continue };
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
                let label = match n.as_str() {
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
                };
                mem_groups.push(label.to_string());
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
