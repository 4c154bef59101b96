//! How a kernel or a step is timed: the fastest of the repetitions (the estimator of a cost
//! that noise can only lengthen), by GPU timestamps where they agree with the wall clock.
use std::time::Instant;
use tgraph::gpu::{Commands, Engine};
use tgraph::Result;

pub(super) fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    if v.is_empty() {
        return f64::NAN;
    }
    v[v.len() / 2]
}

/// The fastest sample: the estimator of a cost that noise can only lengthen.
pub(super) fn fastest(v: &[f64]) -> f64 {
    v.iter().copied().fold(f64::NAN, f64::min)
}

/// How a time was taken.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Timing {
    GpuTimestamps,
    Wall,
}

/// What [`time_kernel`] measured.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) struct KernelTime {
    /// The fastest repetition, milliseconds.
    pub(super) ms: f64,
    /// The median repetition, milliseconds (how noisy the machine was).
    pub(super) ms_median: f64,
    /// How the repetitions were timed.
    pub(super) timing: Timing,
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
/// near zero for long kernels, hence the cross-check. The median of the same samples comes
/// with it.
pub(super) fn time_kernel(
    engine: &Engine,
    reps: usize,
    record: &dyn Fn(&mut Commands) -> Result<()>,
) -> Result<KernelTime> {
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
            return Ok(KernelTime { ms: gpu, ms_median: median(sums), timing: Timing::GpuTimestamps });
        }
    }
    Ok(KernelTime { ms: wall, ms_median: median(walls), timing: Timing::Wall })
}
