//! The page's bench: the adapter's own FMA and copy peaks, the official head's dense layers
//! (pair-t rows at B = 22, n = 8: forward, dX, dW) and the official pair-t step, timed by the
//! page's clock (a submission, then an awaited readback: wall time, fastest of the reps).
//! Rows are named as `tgraph bench --quick` names them, so `tgraph bench --compare` lines
//! the page's JSON up with the CLI's.
use crate::clock::now_ms;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use tgraph::gpu::{Commands, Engine};
use tgraph::ops::{activation, linear, pair_gather, peak};
use tgraph::GradOut;
use tgraph::{
    linear_tensors, BatchLayout, Features, HeadConfig, PairIndex, ParamSet, Repr, Result, StepOptions,
    TGraphHead, Tensor, TensorView,
};

/// One kernel row, in `tgraph bench --json`'s schema.
#[derive(Serialize)]
pub struct KernelRow {
    pub name: String,
    pub shape: String,
    pub ms: f64,
    pub gflops: Option<f64>,
    pub gbps: Option<f64>,
    pub pct_of_peak: f64,
    pub ms_median: f64,
    pub linear_path: Option<String>,
    pub probe_failure: bool,
}

/// One head-step row, in `tgraph bench --json`'s schema.
#[derive(Serialize)]
pub struct StepRow {
    pub repr: String,
    #[serde(rename = "B")]
    pub b: usize,
    pub n: usize,
    pub factorized: bool,
    pub fused: bool,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub pytorch_ms: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub pytorch_ms_median: Option<f64>,
    pub ms: f64,
    pub ms_median: f64,
    pub gflop: f64,
    pub efficiency: f64,
    pub buffers_per_step: f64,
    pub submissions_per_step: f64,
    pub bind_groups_per_step: f64,
}

/// What the page measured.
pub struct Measured {
    pub peak_gflops: f64,
    pub peak_gbps: f64,
    pub kernels: Vec<KernelRow>,
    pub steps: Vec<StepRow>,
}

/// A row's name, its shape and the bytes one run moves.
type RowName = (String, String, f64);
/// A buffer a timed row writes (read back to end each run).
type Buffer = std::sync::Arc<tgraph::gpu::GpuBuffer>;

/// What a timed row records into its submission.
type Record<'a> = &'a dyn Fn(&mut Commands) -> Result<()>;

/// Fastest and median wall time (ms) of `reps` runs of `record`, after one untimed run
/// (which compiles the pipelines). Each run is one submission followed by an awaited
/// readback of `done`, so it ends when the GPU has finished.
async fn time(
    engine: &Engine,
    reps: usize,
    done: &std::sync::Arc<tgraph::gpu::GpuBuffer>,
    record: Record<'_>,
) -> Result<(f64, f64)> {
    let mut samples = Vec::with_capacity(reps);
    for rep in 0..=reps {
        let t0 = now_ms();
        let mut c = engine.commands("bench");
        record(&mut c)?;
        c.submit()?;
        engine.read_async::<f32>(done, 0, 1).await?;
        if rep > 0 {
            samples.push(now_ms() - t0);
        }
    }
    Ok(fastest_and_median(samples))
}

fn fastest_and_median(mut v: Vec<f64>) -> (f64, f64) {
    v.sort_by(f64::total_cmp);
    (v.first().copied().unwrap_or(f64::NAN), v.get(v.len() / 2).copied().unwrap_or(f64::NAN))
}

/// Register-only FMA throughput (GFLOP/s), the best of the probe's forms; iterations grow
/// until a dispatch takes 20 ms.
async fn peak_gflops(engine: &Engine, reps: usize) -> Result<f64> {
    let len = if engine.adapter().device_type == "Cpu" { 1 << 14 } else { 1 << 21 };
    let src = engine.upload(&[0.5f32; 4])?;
    let dst = engine.storage((16 * len) as u64)?;
    let ran = tgraph::gpu::invocations(tgraph::gpu::grid_1d(len, 64), 64) as f64;
    let mut best = 0.0f64;
    for form in peak::FmaForm::ALL {
        let mut iters = 1u32;
        loop {
            let probe = peak::FmaProbe { len, iters, x: 0.999, y: 0.001 };
            let (ms, _) = time(engine, reps, &dst, &|c| {
                peak::fma_form(
                    c,
                    form,
                    &probe,
                    &TensorView::vector(&src, 0, 4),
                    &TensorView::vector(&dst, 0, 4 * len),
                )
            })
            .await?;
            if ms >= 20.0 || iters >= 1 << 16 {
                let flops = ran * iters as f64 * form.flops_per_iteration() as f64;
                best = best.max(flops / (ms * 1e-3) / 1e9);
                break;
            }
            iters *= 4;
        }
    }
    Ok(best)
}

/// Copy bandwidth (GB/s, bytes read + written) over 64 MiB in one dispatch.
async fn peak_gbps(engine: &Engine, reps: usize) -> Result<f64> {
    let bytes = (64u64 << 20).min(engine.max_binding()) / 64 * 64;
    let src = engine.upload(&vec![1.0f32; (bytes / 4) as usize])?;
    let dst = engine.storage(bytes)?;
    let (ms, _) = time(engine, reps, &dst, &|c| {
        let elements = (bytes / 4) as usize;
        peak::copy(c, &TensorView::vector(&src, 0, elements), &TensorView::vector(&dst, 0, elements))
    })
    .await?;
    Ok(2.0 * bytes as f64 / (ms * 1e-3) / 1e9)
}

fn random_tensor(engine: &Engine, rows: usize, cols: usize, seed: u64) -> Result<Tensor> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let v: Vec<f32> = (0..rows * cols).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    Tensor::from_host(engine, &v, rows, cols)
}

/// The forward, dX and dW rows of one dense layer: `m` rows through an `[out, inp]` weight.
async fn layer_rows(
    engine: &Engine,
    reps: usize,
    label: &str,
    (m, inp, out): (usize, usize, usize),
    rows: &mut Vec<KernelRow>,
) -> Result<()> {
    let x = random_tensor(engine, m, inp, 1)?;
    let dy = random_tensor(engine, m, out, 2)?;
    let y = Tensor::empty(engine, m, out)?;
    let dx = Tensor::empty(engine, m, inp)?;
    let mut params = ParamSet::zeros(engine, &linear_tensors(&[("l", inp, out)]))?;
    params.init_linear_uniform(&mut ChaCha8Rng::seed_from_u64(3))?;
    let lp = params.linear("l")?;
    let flops = 2.0 * (m * inp * out) as f64;
    let (xv, dyv) = (x.view(), dy.view());
    let done = y.buffer().clone();
    let passes: [(&str, Record); 3] = [
        ("forward", &|c| linear::forward(c, &xv, &lp.values, &y.view(), &linear::Epilogue::None)),
        ("dX", &|c| linear::backward_input(c, &dyv, &lp.values, &GradOut::write(dx.view()))),
        ("dW", &|c| linear::backward_weight(c, &dyv, &xv, &lp.grads)),
    ];
    for (pass, record) in passes {
        let (ms, ms_median) = time(engine, reps, &done, record).await?;
        rows.push(KernelRow {
            name: format!("{label} {pass}"),
            shape: format!("{m}x{inp}->{out}"),
            ms,
            gflops: Some(flops / (ms * 1e-3) / 1e9),
            gbps: None,
            pct_of_peak: 0.0,
            ms_median,
            linear_path: Some(engine.linear_path().as_str().into()),
            probe_failure: false,
        });
    }
    Ok(())
}

/// One memory-bound row: `bytes` moved per run, against the copy peak.
async fn memory_row(
    engine: &Engine,
    reps: usize,
    (name, shape, bytes): RowName,
    done: &Buffer,
    record: Record<'_>,
    peak_gbps: f64,
) -> Result<KernelRow> {
    let (ms, ms_median) = time(engine, reps, done, record).await?;
    let gbps = bytes / (ms * 1e-3) / 1e9;
    Ok(KernelRow {
        name,
        shape,
        ms,
        gflops: None,
        gbps: Some(gbps),
        pct_of_peak: 100.0 * gbps / peak_gbps,
        ms_median,
        linear_path: None,
        probe_failure: 100.0 * gbps / peak_gbps > 100.0,
    })
}

/// The quick bench's memory-bound rows of the pair-t step: the pair gathers and scatters of
/// both first layers, the leaky ReLU and its backward, and AdamW over the official head.
async fn memory_rows(engine: &Engine, reps: usize, peak_gbps: f64, rows: &mut Vec<KernelRow>) -> Result<()> {
    let cfg = HeadConfig::official(Repr::PairT);
    let (d, h1) = (cfg.feature_dim, cfg.hidden1);
    let layout = BatchLayout::uniform(22, 8)?;
    let ix = PairIndex::new(engine, &layout, Repr::PairT.into())?;
    let (c, r) = (layout.num_cameras(), ix.rows);
    let f = random_tensor(engine, c, d, 7)?;
    let rows2d = Tensor::empty(engine, r, 2 * d)?;
    let df = Tensor::empty(engine, c, d)?;
    let ab = random_tensor(engine, c, 2 * h1, 8)?;
    let bias = random_tensor(engine, h1, 1, 9)?;
    let emb = Tensor::empty(engine, r, h1)?;
    let dab = Tensor::empty(engine, c, 2 * h1)?;
    let y = Tensor::empty(engine, r, h1)?;
    let mut params = ParamSet::zeros(engine, &linear_tensors(&cfg.layers()))?;
    let n = params.flat_len();
    let cell = std::cell::RefCell::new(&mut params);
    let len = r * h1;
    let row = |name: &str, shape: String, bytes: usize| (name.to_string(), shape, bytes as f64);
    let specs: [(RowName, &Buffer, Record); 7] = [
        (row("pair_gather pair-t", format!("{r}x{}", 2 * d), 2 * r * 2 * d * 4), rows2d.buffer(), &|cm| {
            pair_gather::gather(cm, &ix, &f.view(), &rows2d.view())
        }),
        (row("pair_scatter pair-t", format!("{c}x{d}"), 2 * r * 2 * d * 4), df.buffer(), &|cm| {
            pair_gather::gather_backward(cm, &ix, &rows2d.view(), &GradOut::write(df.view()))
        }),
        (row("pair_gather_add pair-t", format!("{r}x{h1}"), 3 * r * h1 * 4), emb.buffer(), &|cm| {
            pair_gather::gather_add(
                cm,
                &ix,
                &ab.view(),
                &TensorView::vector(bias.buffer(), 0, h1),
                &emb.view(),
            )
        }),
        (row("pair_scatter_split pair-t", format!("{c}x{}", 2 * h1), 2 * r * h1 * 4), dab.buffer(), &|cm| {
            pair_gather::gather_add_backward(cm, &ix, &emb.view(), &dab.view())
        }),
        (row("leaky_relu pair-t", format!("{r}x{h1}"), 2 * len * 4), y.buffer(), &|cm| {
            activation::leaky_relu(cm, 0.01, &emb.view(), &y.view())
        }),
        (row("leaky_relu backward pair-t", format!("{r}x{h1}"), 3 * len * 4), y.buffer(), &|cm| {
            activation::leaky_relu_backward(cm, 0.01, &emb.view(), &emb.view(), &GradOut::write(y.view()))
        }),
        // Reads θ, g, m, v (and g again for the finite check); writes θ, m, v.
        (row("adamw (all parameters)", format!("{}", cfg.num_params()), 8 * n * 4), y.buffer(), &|cm| {
            cell.borrow_mut().adamw_step(cm, &cfg.adamw)
        }),
    ];
    for (spec, done, record) in specs {
        rows.push(memory_row(engine, reps, spec, done, record, peak_gbps).await?);
    }
    Ok(())
}

/// The official pair-t step (factorised, fused) at `b` sequences of `n` views.
async fn official_step(engine: &Engine, reps: usize, b: usize, n: usize, peak: f64) -> Result<StepRow> {
    let layout = BatchLayout::uniform(b, n)?;
    let cfg = HeadConfig::official(Repr::PairT);
    let mut head = TGraphHead::new(engine, cfg.clone())?;
    head.set_factorized(true);
    head.set_fused(true);
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let f: Vec<f32> =
        (0..layout.num_cameras() * cfg.feature_dim).map(|_| rng.random_range(-1.0..1.0)).collect();
    let r = layout.num_rows(Repr::PairT);
    let t: Vec<f32> = (0..3 * r).map(|_| rng.random_range(-1.0..1.0)).collect();
    let m = vec![1.0f32; r];
    let opts = StepOptions { read_loss: true, ..Default::default() };
    let mut samples = Vec::with_capacity(reps);
    let (mut buffers, mut submissions, mut groups) = (0, 0, 0);
    for rep in 0..=reps {
        let before = (engine.buffers_created(), engine.submissions(), engine.bind_groups_created());
        let t0 = now_ms();
        head.step_async(&layout, Features::Host(&f), &t, &m, &opts).await?;
        if rep > 0 {
            samples.push(now_ms() - t0);
            buffers += engine.buffers_created() - before.0;
            submissions += engine.submissions() - before.1;
            groups += engine.bind_groups_created() - before.2;
        }
    }
    let (ms, ms_median) = fastest_and_median(samples);
    let flops = head.config().step_flops(layout.num_cameras(), r);
    let per = |k: u64| k as f64 / reps as f64;
    Ok(StepRow {
        repr: "pair-t".into(),
        b,
        n,
        factorized: true,
        fused: true,
        pytorch_ms: None,
        pytorch_ms_median: None,
        ms,
        ms_median,
        gflop: flops / 1e9,
        efficiency: flops / (ms * 1e-3) / 1e9 / peak,
        buffers_per_step: per(buffers),
        submissions_per_step: per(submissions),
        bind_groups_per_step: per(groups),
    })
}

/// Runs every row, telling `progress` what comes next.
pub async fn run(engine: &Engine, reps: usize, progress: &dyn Fn(&str)) -> Result<Measured> {
    progress("peak FMA");
    let peak_gflops = peak_gflops(engine, reps).await?;
    progress("peak copy");
    let peak_gbps = peak_gbps(engine, reps).await?;
    let layout = BatchLayout::uniform(22, 8)?;
    let m = layout.num_rows(Repr::PairT);
    let mut kernels = Vec::new();
    for (name, inp, out) in HeadConfig::official(Repr::PairT).layers() {
        progress(name);
        let label =
            if name == "embed_feature" { format!("{name} (naive) pair-t") } else { format!("{name} pair-t") };
        layer_rows(engine, reps, &label, (m, inp, out), &mut kernels).await?;
    }
    for k in &mut kernels {
        if let Some(g) = k.gflops {
            k.pct_of_peak = 100.0 * g / peak_gflops;
            k.probe_failure = k.pct_of_peak > 100.0;
        }
    }
    progress("memory-bound kernels");
    memory_rows(engine, reps, peak_gbps, &mut kernels).await?;
    progress("official pair-t step");
    let steps = vec![official_step(engine, reps, 22, 8, peak_gflops).await?];
    Ok(Measured { peak_gflops, peak_gbps, kernels, steps })
}
