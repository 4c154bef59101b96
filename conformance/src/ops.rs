//! The op fixtures (`tests/fixtures/make_op_fixtures.py`): each op family recorded as the
//! engine's ops tests record it, run once, and its outputs and gradients compared with
//! PyTorch's to [`OP_TOL`].
use crate::{labels_since, Deviation, Report, OP_TOL};
use std::path::Path;
use std::sync::Arc;
use tgraph::io::TensorFile;
use tgraph::ops::pair_gather::PairIndex;
use tgraph::ops::{activation, adamw, l1_loss, linear};
use tgraph::{BatchLayout, Engine, Error, Linear, Norm, Param, Reduction, Repr, Result, SeqIndex, Tape};
use tgraph::{GradOut, Tensor, TensorView};

/// Checks one op fixture (`bytes`: the contents of `tests/fixtures/NAME.op.safetensors`) on
/// `engine`, by the op its `op` metadata names:
///
/// * `linear`: `nn.Linear` with its `epilogue` (`none`, or `leaky_relu` with `slope` fused
///   into the forward): y, and the backward of `L = Σ u ⊙ y` (grad.x, grad.weight,
///   grad.bias), the weights at an offset in their buffer (nothing written before them);
/// * `leaky_relu`: `F.leaky_relu(x, slope)`, y and grad.x, with exact zeros in x;
/// * `adamw`: `torch.optim.AdamW`, the parameters and both moments after every step, and the
///   optimizer's step count (no step refused);
/// * `l1_loss`: the T-Graph L1 loss (docs/spec.md §4) on the fixture's batch, the loss and
///   grad.pred;
/// * `layer_norm`: `nn.LayerNorm` through the tape, y, grad.x, grad.weight and grad.bias;
/// * `attention`: ragged multi-head self-attention through the tape, y and grad.qkv.
///
/// Returns one [`Deviation`] per compared tensor.
pub async fn op_fixture(engine: &Engine, name: &str, bytes: &[u8]) -> Result<Vec<Deviation>> {
    let path = format!("{name}.op.safetensors");
    let f = TensorFile::parse(bytes, Path::new(&path))?;
    match f.meta("op")? {
        "linear" => dense(engine, name, &f).await,
        "leaky_relu" => leaky_relu(engine, name, &f).await,
        "adamw" => adamw_steps(engine, name, &f).await,
        "l1_loss" => l1(engine, name, &f).await,
        "layer_norm" => layer_norm(engine, name, &f).await,
        "attention" => attention(engine, name, &f).await,
        other => Err(Error::Metadata {
            key: "op".into(),
            msg: format!(
                "{path}: unknown op {other:?} (linear, leaky_relu, adamw, l1_loss, layer_norm, attention)"
            ),
        }),
    }
}

/// The fixture's tensor as f64, the reference every output is compared with.
fn want(f: &TensorFile, name: &str) -> Result<Vec<f64>> {
    Ok(f.f64(name)?.1)
}

/// A 2-D tensor's `[rows, cols]`.
fn matrix(f: &TensorFile, fixture: &str, name: &str) -> Result<([usize; 2], Vec<f32>)> {
    let (shape, data) = f.f32(name)?;
    match shape[..] {
        [r, c] => Ok(([r, c], data)),
        _ => Err(Error::shape(format!("{fixture}: {name}"), "[rows, cols]", format!("{shape:?}"))),
    }
}

/// The dense layer, plain or with the leaky ReLU in its epilogue.
async fn dense(e: &Engine, name: &str, f: &TensorFile) -> Result<Vec<Deviation>> {
    let slope: f32 = f.meta_parse("slope")?;
    let act = match f.meta("epilogue")? {
        "none" => false,
        "leaky_relu" => true,
        other => {
            return Err(Error::Metadata {
                key: "epilogue".into(),
                msg: format!("{name}: unknown epilogue {other:?} (none, leaky_relu)"),
            })
        }
    };
    let ([rows, inp], x) = matrix(f, name, "x")?;
    let ([out, w_in], w) = matrix(f, name, "weight")?;
    if w_in != inp {
        return Err(Error::shape(
            format!("{name}: weight"),
            format!("[{out}, {inp}]"),
            format!("[{out}, {w_in}]"),
        ));
    }
    let b = f.f32_shaped("bias", &[out])?;
    // W and b at an offset in one flat buffer, as in the head: [pad | W | b].
    let pad = 4;
    let mut flat = vec![0.5f32; pad];
    flat.extend(&w);
    flat.extend(&b);
    let len = pad + out * inp + out;
    let layer = Linear::row_major(&e.upload(&flat)?, pad, [out, inp], Some(pad + out * inp));
    let grads = e.upload(&vec![0.0f32; len])?;
    let grad = Linear::row_major(&grads, pad, [out, inp], Some(pad + out * inp));
    let xt = Tensor::from_host(e, &x, rows, inp)?;
    let ut = Tensor::from_host(e, &f.f32_shaped("u", &[rows, out])?, rows, out)?;
    let (y, pre, dpre) =
        (Tensor::empty(e, rows, out)?, Tensor::empty(e, rows, out)?, Tensor::empty(e, rows, out)?);
    let dx = Tensor::empty(e, rows, inp)?;
    let mut c = e.commands("op fixture: linear");
    let epi = if act { linear::Epilogue::LeakyRelu(slope) } else { linear::Epilogue::None };
    linear::forward(&mut c, &xt.view(), &layer, &y.view(), &epi)?;
    let k_y = labels_since(&c, 0);
    // dL/d(pre-activation): u itself, or u through the leaky ReLU's backward at the layer's
    // output without the epilogue.
    let start = c.num_dispatches();
    let dy = if act {
        linear::forward(&mut c, &xt.view(), &layer, &pre.view(), &linear::Epilogue::None)?;
        activation::leaky_relu_backward(
            &mut c,
            slope,
            &pre.view(),
            &ut.view(),
            &GradOut::write(dpre.view()),
        )?;
        dpre.view()
    } else {
        ut.view()
    };
    let k_dy = labels_since(&c, start);
    let start = c.num_dispatches();
    linear::backward_input(&mut c, &dy, &layer, &GradOut::write(dx.view()))?;
    let k_dx = [k_dy.clone(), labels_since(&c, start)].concat();
    let start = c.num_dispatches();
    linear::backward_weight(&mut c, &dy, &xt.view(), &grad)?;
    let k_dw = [k_dy, labels_since(&c, start)].concat();
    c.submit()?;
    let mut r = Report::new(name);
    r.tensor("y", &y.to_host_async(e).await?, &want(f, "y")?, &k_y, OP_TOL)?;
    r.tensor("grad.x", &dx.to_host_async(e).await?, &want(f, "grad.x")?, &k_dx, OP_TOL)?;
    let g = e.read_async::<f32>(&grads, 0, len).await?;
    let touched =
        g[..pad]
            .iter()
            .fold(0.0f64, |m, v| if v.is_finite() { m.max(v.abs() as f64) } else { f64::INFINITY });
    r.push("grads before W (must stay 0)", touched, &k_dw, 0.0);
    r.tensor("grad.weight", &g[pad..pad + out * inp], &want(f, "grad.weight")?, &k_dw, OP_TOL)?;
    r.tensor("grad.bias", &g[pad + out * inp..], &want(f, "grad.bias")?, &k_dw, OP_TOL)?;
    Ok(r.finish())
}

/// The leaky ReLU and its backward.
async fn leaky_relu(e: &Engine, name: &str, f: &TensorFile) -> Result<Vec<Deviation>> {
    let slope: f32 = f.meta_parse("slope")?;
    let ([rows, cols], x) = matrix(f, name, "x")?;
    // PyTorch's x = 0 takes the slope branch: the fixture must exercise it.
    if x.iter().filter(|&&v| v == 0.0).count() < rows * cols / 5 {
        return Err(Error::InvalidInput(format!("{name}: fewer than a fifth of x are exact zeros")));
    }
    let xt = Tensor::from_host(e, &x, rows, cols)?;
    let ut = Tensor::from_host(e, &f.f32_shaped("u", &[rows, cols])?, rows, cols)?;
    let (y, dx) = (Tensor::empty(e, rows, cols)?, Tensor::empty(e, rows, cols)?);
    let mut c = e.commands("op fixture: leaky_relu");
    activation::leaky_relu(&mut c, slope, &xt.view(), &y.view())?;
    let k_y = labels_since(&c, 0);
    let start = c.num_dispatches();
    activation::leaky_relu_backward(&mut c, slope, &xt.view(), &ut.view(), &GradOut::write(dx.view()))?;
    let k_dx = labels_since(&c, start);
    c.submit()?;
    let mut r = Report::new(name);
    r.tensor("y", &y.to_host_async(e).await?, &want(f, "y")?, &k_y, OP_TOL)?;
    r.tensor("grad.x", &dx.to_host_async(e).await?, &want(f, "grad.x")?, &k_dx, OP_TOL)?;
    Ok(r.finish())
}

/// AdamW, one submission per step, every step's state compared.
async fn adamw_steps(e: &Engine, name: &str, f: &TensorFile) -> Result<Vec<Deviation>> {
    let cfg = adamw::AdamWConfig {
        lr: f.meta_parse("lr")?,
        beta1: f.meta_parse("beta1")?,
        beta2: f.meta_parse("beta2")?,
        eps: f.meta_parse("eps")?,
        weight_decay: f.meta_parse("weight_decay")?,
    };
    if cfg == (adamw::AdamWConfig { lr: cfg.lr, ..Default::default() }) {
        return Err(Error::InvalidInput(format!(
            "{name}: AdamW's default settings (the fixture checks others)"
        )));
    }
    let (shape, th0) = f.f32("theta0")?;
    let len = shape.iter().product::<usize>();
    let (gshape, grads) = f.f32("grad")?;
    if gshape.len() != 2 || gshape[1] != len {
        return Err(Error::shape(format!("{name}: grad"), format!("[steps, {len}]"), format!("{gshape:?}")));
    }
    let steps = gshape[0];
    let theta = Tensor::from_host(e, &th0, len, 1)?;
    let m = Tensor::from_host(e, &vec![0.0; len], len, 1)?;
    let v = Tensor::from_host(e, &vec![0.0; len], len, 1)?;
    let state = Tensor::from_pooled(e.upload(&[0u32, 0u32])?, 2, 1);
    let table = adamw::table(&cfg, 16);
    let table = Tensor::from_host(e, &table, table.len(), 1)?;
    let (wt, wm, wv) = (want(f, "theta")?, want(f, "exp_avg")?, want(f, "exp_avg_sq")?);
    for (k, w) in [&wt, &wm, &wv].into_iter().enumerate() {
        if w.len() != steps * len {
            let what = ["theta", "exp_avg", "exp_avg_sq"][k];
            return Err(Error::shape(format!("{name}: {what}"), steps * len, w.len()));
        }
    }
    let mut r = Report::new(name);
    let mut kernels = Vec::new();
    for t in 0..steps {
        let row = t * len..(t + 1) * len;
        let gt = Tensor::from_host(e, &grads[row.clone()], len, 1)?;
        let mut c = e.commands("op fixture: adamw");
        let ab =
            adamw::AdamWBuffers { state: state.buffer(), table: table.buffer(), table_len: table.rows() / 2 };
        let (th, g, mb, vb) = (theta.view(), gt.view(), m.view(), v.view());
        let ts = adamw::AdamWTensors { theta: &th, grad: &g, m: &mb, v: &vb };
        adamw::step(&mut c, &cfg, &ts, &ab)?;
        kernels = labels_since(&c, 0);
        c.submit()?;
        let what = |k: &str| format!("{k} after step {}", t + 1);
        r.tensor(what("theta"), &theta.to_host_async(e).await?, &wt[row.clone()], &kernels, OP_TOL)?;
        r.tensor(what("exp_avg"), &m.to_host_async(e).await?, &wm[row.clone()], &kernels, OP_TOL)?;
        r.tensor(what("exp_avg_sq"), &v.to_host_async(e).await?, &wv[row], &kernels, OP_TOL)?;
    }
    // Every step applied and counted, none refused as non-finite.
    let s = e.read_async::<u32>(state.buffer(), 0, 2).await?;
    r.push("steps applied", (s[0] as f64 - steps as f64).abs(), &kernels, 0.0);
    r.push("steps refused (non-finite flag)", s[1] as f64, &kernels, 0.0);
    Ok(r.finish())
}

/// The T-Graph L1 loss and its gradient on the fixture's batch.
async fn l1(e: &Engine, name: &str, f: &TensorFile) -> Result<Vec<Deviation>> {
    let repr: Repr = f.meta_parse("repr")?;
    let red: Reduction = f.meta_parse("reduction")?;
    let offsets = f.i64("offsets")?.1;
    let cameras = offsets.last().map_or(0, |&n| n.max(0) as usize);
    let layout = BatchLayout::from_i64(&offsets, cameras)?;
    let ix = PairIndex::new(e, &layout, repr.into())?;
    let rows = ix.rows;
    let scale: Vec<f32> = tgraph::tgraph_scales(&layout, repr, red).iter().map(|&v| v as f32).collect();
    let st = Tensor::from_host(e, &scale, scale.len(), 1)?;
    let pt = Tensor::from_host(e, &f.f32_shaped("pred", &[rows, 3])?, rows, 3)?;
    let tt = Tensor::from_host(e, &f.f32_shaped("target", &[rows, 3])?, rows, 3)?;
    let mt = Tensor::from_host(e, &f.f32_shaped("mask", &[rows])?, rows, 1)?;
    let grad = Tensor::empty(e, rows, 3)?;
    let loss = Tensor::empty(e, 1, 1)?;
    let lr = l1_loss::LossRows::of_pairs(&ix);
    let li = l1_loss::LossInputs {
        pred: pt.view(),
        target: tt.view(),
        mask: mt.view(),
        scale: st.view(),
        z_offset: repr.z_offset(),
    };
    let mut c = e.commands("op fixture: l1_loss");
    l1_loss::forward(&mut c, &lr, &li, &loss.view())?;
    let k_loss = labels_since(&c, 0);
    let start = c.num_dispatches();
    l1_loss::backward(&mut c, &lr, &li, 1.0, &GradOut::write(grad.view()))?;
    let k_grad = labels_since(&c, start);
    c.submit()?;
    let mut r = Report::new(name);
    r.tensor("loss", &loss.to_host_async(e).await?, &want(f, "loss")?, &k_loss, OP_TOL)?;
    r.tensor("grad.pred", &grad.to_host_async(e).await?, &want(f, "grad.pred")?, &k_grad, OP_TOL)?;
    Ok(r.finish())
}

/// γ and β at unaligned offsets of one buffer `[pad | γ | β]`, their gradients zeroed.
fn norm_param(e: &Engine, gamma: &[f32], beta: &[f32]) -> Result<Param<Norm>> {
    let (pad, d) = (3, gamma.len());
    let mut flat = vec![0.5f32; pad];
    flat.extend(gamma);
    flat.extend(beta);
    let on =
        |buf| Norm { gain: TensorView::vector(&buf, pad, d), bias: TensorView::vector(&buf, pad + d, d) };
    Ok(Param { values: on(e.upload(&flat)?), grads: on(e.upload(&vec![0.0f32; pad + 2 * d])?) })
}

/// LayerNorm through the tape, forward and backward.
async fn layer_norm(e: &Engine, name: &str, f: &TensorFile) -> Result<Vec<Deviation>> {
    let eps: f32 = f.meta_parse("eps")?;
    let ([rows, d], x) = matrix(f, name, "x")?;
    let p = norm_param(e, &f.f32_shaped("weight", &[d])?, &f.f32_shaped("bias", &[d])?)?;
    let xt = Tensor::from_host(e, &x, rows, d)?;
    let mut c = e.commands("op fixture: layer_norm");
    let mut tape = Tape::new(e);
    let xv = tape.input(xt, true);
    let y = tape.layer_norm(&mut c, xv, &p, eps)?;
    let k_y = labels_since(&c, 0);
    tape.set_grad(y, Tensor::from_host(e, &f.f32_shaped("u", &[rows, d])?, rows, d)?)?;
    tape.backward(&mut c)?;
    let k_grad = labels_since(&c, 0);
    c.submit()?;
    let mut r = Report::new(name);
    r.tensor("y", &tape.value(y).to_host_async(e).await?, &want(f, "y")?, &k_y, OP_TOL)?;
    let gx = tape.grad(xv).ok_or_else(|| Error::InvalidInput(format!("{name}: the tape left no grad.x")))?;
    r.tensor("grad.x", &gx.to_host_async(e).await?, &want(f, "grad.x")?, &k_grad, OP_TOL)?;
    let (g, b) = (&p.grads.gain, &p.grads.bias);
    let g = e.read_async::<f32>(&g.buffer, g.offset, d).await?;
    let b = e.read_async::<f32>(&b.buffer, b.offset, d).await?;
    r.tensor("grad.weight", &g, &want(f, "grad.weight")?, &k_grad, OP_TOL)?;
    r.tensor("grad.bias", &b, &want(f, "grad.bias")?, &k_grad, OP_TOL)?;
    Ok(r.finish())
}

/// Ragged multi-head self-attention through the tape, forward and backward.
async fn attention(e: &Engine, name: &str, f: &TensorFile) -> Result<Vec<Deviation>> {
    let heads: usize = f.meta_parse("heads")?;
    let ([n, width], qkv) = matrix(f, name, "qkv")?;
    if width % 3 != 0 {
        return Err(Error::shape(format!("{name}: qkv"), "[n, 3·d]", format!("[{n}, {width}]")));
    }
    let layout = BatchLayout::from_i64(&f.i64("offsets")?.1, n)?;
    let ix = Arc::new(SeqIndex::new(e, &layout)?);
    let mut c = e.commands("op fixture: attention");
    let mut tape = Tape::new(e);
    let qv = tape.input(Tensor::from_host(e, &qkv, n, width)?, true);
    let y = tape.attention(&mut c, qv, &ix, heads)?;
    let k_y = labels_since(&c, 0);
    let d = width / 3;
    tape.set_grad(y, Tensor::from_host(e, &f.f32_shaped("u", &[n, d])?, n, d)?)?;
    tape.backward(&mut c)?;
    let k_grad = labels_since(&c, 0);
    c.submit()?;
    let mut r = Report::new(name);
    r.tensor("y", &tape.value(y).to_host_async(e).await?, &want(f, "y")?, &k_y, OP_TOL)?;
    let gq =
        tape.grad(qv).ok_or_else(|| Error::InvalidInput(format!("{name}: the tape left no grad.qkv")))?;
    r.tensor("grad.qkv", &gq.to_host_async(e).await?, &want(f, "grad.qkv")?, &k_grad, OP_TOL)?;
    Ok(r.finish())
}
