//! Every kernel at the official head's shapes (and the transformer host's), each timed as a
//! share of the probes: the dense layers on every dense-layer path of the adapter, the
//! memory-bound gathers, scatters, activations and losses, LayerNorm, attention, AdamW.
use super::probes::peak_gflops;
use super::timing::{time_kernel, KernelTime, Timing};
use super::{KernelResult, D, H1};
use rand::{Rng, SeedableRng};
use tgraph::gpu::{Commands, Engine, EngineOptions, LinearPath};
use tgraph::ops::attention::{self, SeqIndex};
use tgraph::ops::layer_norm;
use tgraph::ops::linear;
use tgraph::ops::pair_gather::{self, PairIndex};
use tgraph::ops::{activation, l1_loss};
use tgraph::HeadConfig;
use tgraph::Result;
use tgraph::{linear_tensors, norm_tensors, ParamSet};
use tgraph::{BatchLayout, Repr};
use tgraph::{GradOut, Tensor, TensorView};

fn rand_tensor(engine: &Engine, rows: usize, cols: usize, seed: u64) -> Result<Tensor> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let v: Vec<f32> = (0..rows * cols).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    Tensor::from_host(engine, &v, rows, cols)
}

pub(super) struct Ctx<'a> {
    pub(super) engine: &'a Engine,
    pub(super) reps: usize,
    pub(super) peak_gflops: f64,
    pub(super) peak_gbps: f64,
    pub(super) out: Vec<KernelResult>,
    /// Whether every kernel time came from GPU timestamps.
    pub(super) all_timestamps: bool,
    /// The FMA peak probes so far (the first before any kernel).
    pub(super) peaks: Vec<f64>,
}

impl<'a> Ctx<'a> {
    /// Times `record`, noting whether GPU timestamps timed it.
    fn timed(&mut self, record: &dyn Fn(&mut Commands) -> Result<()>) -> Result<KernelTime> {
        let t = time_kernel(self.engine, self.reps, record)?;
        self.all_timestamps &= t.timing == Timing::GpuTimestamps;
        Ok(t)
    }

    /// One more FMA peak probe, between two groups of kernels.
    pub(super) fn probe(&mut self) -> Result<()> {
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
        let KernelTime { ms, ms_median, .. } = self.timed(record)?;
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
        let KernelTime { ms, ms_median, .. } = self.timed(record)?;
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
    pub(super) fn on_paths(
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
    pub(super) fn layer(&mut self, name: &str, m: usize, inp: usize, out: usize) -> Result<()> {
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
        let (xv, dyv) = (x.view(), dy.view());
        self.compute(&format!("{name} forward"), shape.clone(), flops, &|c| {
            linear::forward(c, &xv, &lp.values, &y.view(), &linear::Epilogue::None)
        })?;
        self.compute(&format!("{name} dX"), shape.clone(), flops, &|c| {
            linear::backward_input(c, &dyv, &lp.values, &GradOut::write(dx.view()))
        })?;
        self.compute(&format!("{name} dW"), shape, flops, &|c| {
            linear::backward_weight(c, &dyv, &xv, &lp.grads)
        })
    }
}

/// How `TGRAPH_LINEAR` names a dense-layer path.
pub fn linear_path_name(path: LinearPath) -> &'static str {
    path.as_str()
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
        adapter: engine.same_adapter(),
        linear: Some(other),
        max_binding_override: Some(engine.max_binding()),
        ..Default::default()
    };
    Ok(vec![Engine::with_options(opts)?])
}

/// The shape of one dense layer's product: `rows` rows through an `[out, inp]` weight.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LayerShape {
    /// Rows of the input (M).
    pub rows: usize,
    /// Input width (K).
    pub inp: usize,
    /// Output width (N).
    pub out: usize,
}

/// Forward, dX and dW rows of one dense layer on `engine`'s own path and on every path of
/// `others` (see [`other_linear_engines`]); `%` of `peak_gflops`.
pub fn dense_layer_rows(
    engine: &Engine,
    others: &[Engine],
    reps: usize,
    peak_gflops: f64,
    name: &str,
    shape: LayerShape,
) -> Result<Vec<KernelResult>> {
    let LayerShape { rows: m, inp, out } = shape;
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
pub(super) fn factorised_embed(ctx: &mut Ctx, cams: usize, tag: &str) -> Result<()> {
    let e = ctx.engine;
    let f = rand_tensor(e, cams, D, 4)?;
    let dab = rand_tensor(e, cams, 2 * H1, 5)?;
    let ab = Tensor::empty(e, cams, 2 * H1)?;
    let df = Tensor::empty(e, cams, D)?;
    let mut params = ParamSet::zeros(e, &linear_tensors(&[("embed_feature", 2 * D, H1)]))?;
    params.init_linear_uniform(&mut rand_chacha::ChaCha8Rng::seed_from_u64(6))?;
    let p = params.linear("embed_feature")?;
    // The halves [W_a | W_b] of the [H1, 2D] weight, on the values and on the gradients.
    let halves = |w: &TensorView| [w.columns(0, D), w.columns(D, D)];
    let (w, dw) = (halves(&p.values.weight), halves(&p.grads.weight));
    let flops = 2.0 * 2.0 * (cams * D * H1) as f64;
    let shape = format!("{cams}x{D}->2x{H1}");
    ctx.compute(&format!("embed_feature (factorised){tag} forward"), shape.clone(), flops, &|c| {
        for (k, w) in w.iter().enumerate() {
            linear::gemm(c, &f.view(), &w.t(), &ab.view().columns(k * H1, H1), None, false)?;
        }
        Ok(())
    })?;
    ctx.compute(&format!("embed_feature (factorised){tag} dX"), shape.clone(), flops, &|c| {
        for (k, w) in w.iter().enumerate() {
            linear::gemm(c, &dab.view().columns(k * H1, H1), w, &df.view(), None, k == 1)?;
        }
        Ok(())
    })?;
    ctx.compute(&format!("embed_feature (factorised){tag} dW"), shape, flops, &|c| {
        for (k, dw) in dw.iter().enumerate() {
            linear::gemm(c, &dab.view().columns(k * H1, H1).t(), &f.view(), dw, None, true)?;
        }
        Ok(())
    })
}

/// Gathers, scatters, the loss and the element-wise ops: memory-bound, in GB/s.
pub(super) fn memory_kernels(ctx: &mut Ctx, layout: &BatchLayout, repr: Repr) -> Result<()> {
    let e = ctx.engine;
    let ix = PairIndex::new(e, layout, repr.into())?;
    let (c, r) = (layout.num_cameras(), ix.rows);
    let tag = repr.as_str();
    let f = rand_tensor(e, c, D, 7)?;
    let rows2d = Tensor::empty(e, r, 2 * D)?;
    let df = Tensor::empty(e, c, D)?;
    ctx.memory(&format!("pair_gather {tag}"), format!("{r}x{}", 2 * D), (2 * r * 2 * D * 4) as f64, &|cm| {
        pair_gather::gather(cm, &ix, &f.view(), &rows2d.view())
    })?;
    ctx.memory(&format!("pair_scatter {tag}"), format!("{c}x{D}"), (2 * r * 2 * D * 4) as f64, &|cm| {
        pair_gather::gather_backward(cm, &ix, &rows2d.view(), &GradOut::write(df.view()))
    })?;
    let ab = rand_tensor(e, c, 2 * H1, 8)?;
    let bias = rand_tensor(e, H1, 1, 9)?;
    let emb = Tensor::empty(e, r, H1)?;
    let dab = Tensor::empty(e, c, 2 * H1)?;
    ctx.memory(&format!("pair_gather_add {tag}"), format!("{r}x{H1}"), (3 * r * H1 * 4) as f64, &|cm| {
        pair_gather::gather_add(cm, &ix, &ab.view(), &TensorView::vector(bias.buffer(), 0, H1), &emb.view())
    })?;
    ctx.memory(
        &format!("pair_scatter_split {tag}"),
        format!("{c}x{}", 2 * H1),
        (2 * r * H1 * 4) as f64,
        &|cm| pair_gather::gather_add_backward(cm, &ix, &emb.view(), &dab.view()),
    )?;
    let len = r * H1;
    let y = Tensor::empty(e, r, H1)?;
    ctx.memory(&format!("leaky_relu {tag}"), format!("{r}x{H1}"), (2 * len * 4) as f64, &|cm| {
        activation::leaky_relu(cm, 0.01, &emb.view(), &y.view())
    })?;
    ctx.memory(&format!("leaky_relu backward {tag}"), format!("{r}x{H1}"), (3 * len * 4) as f64, &|cm| {
        activation::leaky_relu_backward(cm, 0.01, &emb.view(), &emb.view(), &GradOut::write(y.view()))
    })?;
    let pred = rand_tensor(e, r, 3, 10)?;
    let target = rand_tensor(e, r, 3, 11)?;
    let (mask, scale, rows) = loss_rows(e, layout, &ix, repr)?;
    let grad = Tensor::empty(e, r, 3)?;
    let loss = Tensor::empty(e, 1, 1)?;
    let inputs = l1_loss::LossInputs {
        pred: pred.view(),
        target: target.view(),
        mask: mask.view(),
        scale: scale.view(),
        z_offset: 1.0,
    };
    ctx.memory(
        &format!("l1_loss forward+backward {tag}"),
        format!("{r}x3"),
        (r * 4 * (3 + 3 + 1 + 3) * 2) as f64,
        &|cm| {
            l1_loss::forward(cm, &rows, &inputs, &loss.view())?;
            l1_loss::backward(cm, &rows, &inputs, 1.0, &GradOut::write(grad.view()))
        },
    )
}

/// The loss rows of every pair of `layout`, an all-ones mask and the per-sequence scales
/// (mean reduction, the head's k scaling): what the l1_loss and decode + loss rows time.
fn loss_rows(
    e: &Engine,
    layout: &BatchLayout,
    ix: &PairIndex,
    repr: Repr,
) -> Result<(Tensor, Tensor, l1_loss::LossRows)> {
    let r = ix.rows;
    let mask = Tensor::from_host(e, &vec![1.0; r], r, 1)?;
    let scale: Vec<f32> =
        tgraph::tgraph_scales(layout, repr, tgraph::Reduction::Mean).iter().map(|&v| v as f32).collect();
    let scale = Tensor::from_host(e, &scale, scale.len(), 1)?;
    Ok((mask, scale, l1_loss::LossRows::of_pairs(ix)))
}

/// The fused decode + loss (forward, dL/dh, dW and db: three dispatches) at the official
/// width, in GB/s of its compulsory traffic (h read, dL/dh written), against the separate
/// `decode.1` and `l1_loss` rows above.
pub(super) fn decode_loss_kernel(ctx: &mut Ctx, layout: &BatchLayout, repr: Repr) -> Result<()> {
    use tgraph::ops::decode_loss;
    let e = ctx.engine;
    let h2 = HeadConfig::official(repr).hidden2;
    let ix = PairIndex::new(e, layout, repr.into())?;
    let r = ix.rows;
    let h = rand_tensor(e, r, h2, 13)?;
    let target = rand_tensor(e, r, 3, 14)?;
    let (mask, scale, rows) = loss_rows(e, layout, &ix, repr)?;
    let mut params = ParamSet::zeros(e, &linear_tensors(&[("decode.1", h2, 3)]))?;
    params.init_linear_uniform(&mut rand_chacha::ChaCha8Rng::seed_from_u64(15))?;
    let p = params.linear("decode.1")?;
    let wt = decode_loss::DecodeWeight { layer: p.values.clone(), slope: 0.01, input_activated: false };
    let dh = Tensor::empty(e, r, h2)?;
    let part = Tensor::empty(e, decode_loss::partials_len(r, h2), 1)?;
    let inputs = decode_loss::DecodeInputs {
        h: h.view(),
        target: target.view(),
        mask: mask.view(),
        scale: scale.view(),
        z_offset: repr.z_offset(),
    };
    let bytes = (2 * r * h2 * 4) as f64;
    let name = format!("decode.1 + l1_loss fused {}", repr.as_str());
    ctx.memory(&name, format!("{r}x{h2}->3"), bytes, &|cm| {
        decode_loss::forward(cm, &rows, &inputs, &wt, 1.0, &dh.view(), &part.view())?;
        decode_loss::backward(cm, r, &part.view(), &p.grads)
    })
}

/// The cross-view transformer host's LayerNorm (memory-bound) and attention (compute) at its
/// default width (d = 128, 4 heads) over a batch of B = 22 sequences of n = 8 views.
pub(super) fn transformer_kernels(ctx: &mut Ctx, layout: &BatchLayout) -> Result<()> {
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
        layer_norm::forward(c, &p.values, 1e-5, &x.view(), &stats.view(), &y.view())
    })?;
    ctx.memory("layer_norm backward", shape, (3 * rows * d * 4) as f64, &|c| {
        let dxv = GradOut::write(dx.view());
        layer_norm::backward(c, &p, 1e-5, &x.view(), &stats.view(), &dy.view(), Some(&dxv))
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
        attention::forward(c, &ix, heads, &qkv.view(), &probs.view(), &y.view())
    })?;
    ctx.compute("attention dX", shape, 4.0 * flops, &|c| {
        let (dyv, dsv, dqv) = (dy.view(), ds.view(), GradOut::write(dqkv.view()));
        let g = attention::AttentionGrads { dy: &dyv, ds: &dsv, dqkv: &dqv };
        attention::backward(c, &ix, heads, &qkv.view(), &probs.view(), &g)
    })
}

/// AdamW over all the head's parameters.
pub(super) fn adamw_kernel(ctx: &mut Ctx) -> Result<()> {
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
