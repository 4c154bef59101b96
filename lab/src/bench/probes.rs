//! The adapter's own peak, measured in the same run as the kernels: register-only FMA
//! throughput and copy bandwidth, how the probes are sized, and the rows above them.
use super::timing::time_kernel;
use super::{KernelResult, StepResult};
use tgraph::gpu::Engine;
use tgraph::Result;
use tgraph::TensorView;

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
    // Kept, not pooled: the probes run between the step rounds, and buffers taken from the
    // pool there would hand the steps other buffers, so other bind groups, each round.
    let src = engine.upload_kept(&[0.5f32; 4])?;
    let dst = engine.storage_kept((16 * len) as u64)?;
    // The invocations the grid really runs (grid_1d folds a long grid into rows).
    let ran = tgraph::gpu::invocations(tgraph::gpu::grid_1d(len, 64), 64) as f64;
    let mut iters = 1u32;
    loop {
        // x < 1 and y small keep the chains finite and away from denormals.
        let ms = time_kernel(engine, reps, &|c| {
            let probe = tgraph::ops::peak::FmaProbe { len, iters, x: 0.999, y: 0.001 };
            tgraph::ops::peak::fma_form(
                c,
                form,
                &probe,
                &TensorView::vector(&src, 0, 4),
                &TensorView::vector(&dst, 0, 4 * len),
            )
        })?
        .ms;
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
pub fn copy_probe_size(max_binding: u64) -> CopyProbeSize {
    const TOTAL: u64 = 256 << 20;
    // Whole multiples of 4 vec4s (one invocation's work).
    let chunk = max_binding.min(128 << 20) / 64 * 64;
    let buffers = TOTAL.div_ceil(chunk.max(64)) as usize;
    CopyProbeSize { chunk, buffers }
}

/// The copy probe's buffers (see [`copy_probe_size`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CopyProbeSize {
    /// Bytes of each buffer, a whole multiple of 64.
    pub chunk: u64,
    /// How many buffers are copied, one dispatch each.
    pub buffers: usize,
}

/// Copy bandwidth in GB/s (bytes read + written), vec4 loads and stores, over
/// [`copy_probe_size`]'s buffers, one dispatch each, in one submission.
pub fn peak_gbps(engine: &Engine, reps: usize) -> Result<f64> {
    let CopyProbeSize { chunk, buffers } = copy_probe_size(engine.max_binding());
    let elements = (chunk / 4) as usize;
    let ones = vec![1.0f32; (chunk / 4) as usize];
    let mut pairs = Vec::with_capacity(buffers);
    for _ in 0..buffers {
        // Kept, not pooled, as the FMA probe's.
        pairs.push((engine.upload_kept(&ones)?, engine.storage_kept(chunk)?));
    }
    drop(ones);
    let ms = time_kernel(engine, reps, &|c| {
        for (src, dst) in &pairs {
            tgraph::ops::peak::copy(
                c,
                &TensorView::vector(src, 0, elements),
                &TensorView::vector(dst, 0, elements),
            )?;
        }
        Ok(())
    })?
    .ms;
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
