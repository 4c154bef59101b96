//! Whole training steps: the head's step per configuration, interleaved with PyTorch's, the
//! experiment's own step per variant, and the cold start.
use super::probes::peak_gflops;
use super::pytorch::{PyTorch, Timed, TorchDevice};
use super::timing::{fastest, median};
use super::{BenchError, ExperimentStepResult, PyTorchPeak, PyTorchStep, StepResult, D};
use rand::{Rng, SeedableRng};
use std::time::Instant;
use tgraph::gpu::{Engine, EngineOptions};
use tgraph::Result;
use tgraph::{BatchLayout, Repr};
use tgraph::{Features, HeadConfig, StepOptions, TGraphHead};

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

/// One head step's host inputs at the official feature width.
struct StepInputs {
    /// `[cameras, D]` features.
    features: Vec<f32>,
    /// `[rows, 3]` T-Graph targets.
    targets: Vec<f32>,
    /// One per row: every target counts.
    mask: Vec<f32>,
}

fn step_inputs(layout: &BatchLayout, repr: Repr) -> StepInputs {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(12);
    let f = (0..layout.num_cameras() * D).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    let r = layout.num_rows(repr);
    let t = (0..3 * r).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    StepInputs { features: f, targets: t, mask: vec![1.0; r] }
}

/// One head step configuration of [`bench_steps`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) struct StepConfig {
    pub(super) repr: Repr,
    /// Sequences per batch.
    pub(super) b: usize,
    /// Views per sequence.
    pub(super) n: usize,
    /// The factorised first layer (else the naive one).
    pub(super) factorized: bool,
    /// Leaky ReLUs fused into the dense layers (`TGraphHead::set_fused`).
    pub(super) fused: bool,
}

/// What the PyTorch side of [`bench_steps`] measured.
#[derive(Default)]
pub(super) struct TorchSummary {
    pub(super) peak_gflops: Option<f64>,
    pub(super) copy_gbps: Option<f64>,
    pub(super) peaks: Vec<PyTorchPeak>,
    pub(super) steps: Vec<PyTorchStep>,
}

/// One step configuration being timed.
struct StepRun {
    /// As given.
    config: StepConfig,
    layout: BatchLayout,
    head: TGraphHead,
    inputs: StepInputs,
    /// The features, resident on the device (as PyTorch's are): uploaded once, read in
    /// place by every step.
    features: std::sync::Arc<tgraph::gpu::GpuBuffer>,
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
pub(super) fn bench_steps(
    engine: &Engine,
    configs: &[StepConfig],
    peaks: &mut Vec<f64>,
    reps: usize,
    mut pytorch: Option<&mut PyTorch>,
    progress: &mut dyn FnMut(&str),
) -> Result<(Vec<StepResult>, TorchSummary), BenchError> {
    use tgraph::FeatureGrad;
    // The loss readback makes each step wait for the GPU, so the wall clock is the step.
    let opts = StepOptions { read_loss: true, feature_grad: FeatureGrad::Device, ..Default::default() };
    let mut runs = Vec::with_capacity(configs.len());
    let precisions: Vec<String> = pytorch.as_deref().map(|p| p.precisions.clone()).unwrap_or_default();
    // Per precision: (wall, event) sgemm samples; copy samples.
    let mut torch_peaks: Vec<Vec<Timed>> = vec![Vec::new(); precisions.len()];
    let mut torch_copies = Vec::new();
    for &config in configs {
        let StepConfig { repr, b, n, factorized, fused } = config;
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
        let features = engine.upload_kept(&inputs.features)?;
        for _ in 0..2 {
            head.step(&layout, Features::device(features.raw()), &inputs.targets, &inputs.mask, &opts)?;
            engine.finish_background_compiles();
        }
        runs.push(StepRun {
            config,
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
            let StepInputs { targets, mask, .. } = &r.inputs;
            r.head.step(&r.layout, Features::device(r.features.raw()), targets, mask, &opts)?;
            r.samples.push(t0.elapsed().as_secs_f64() * 1e3);
            r.buffers += engine.buffers_created() - buf0;
            r.bind_groups += engine.bind_groups_created() - bg0;
            r.submissions += engine.submissions() - sub0;
            if let Some(py) = pytorch.as_deref_mut() {
                let StepConfig { repr, b, n, factorized, .. } = r.config;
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
        let StepConfig { repr, b, n, factorized, fused } = r.config;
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
        let flops = r.head.config().step_flops(r.layout.num_cameras(), r.layout.num_rows(repr));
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
pub(super) fn cold_start(engine: &Engine) -> Result<f64> {
    let layout = BatchLayout::uniform(22, 8)?;
    let StepInputs { features: f, targets: t, mask: m } = step_inputs(&layout, Repr::PairT);
    let t0 = Instant::now();
    // The same kernels as the engine being benchmarked.
    let fresh = Engine::with_options(EngineOptions {
        adapter: engine.same_adapter(),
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
