//! The cross-view transformer's ops (LayerNorm, ragged multi-head self-attention): each GPU
//! kernel against its f64 CPU reference on awkward shapes, each CPU backward against
//! central finite differences, and both recorded on the tape.
mod common;
use common::*;
use std::sync::Arc;
use tgraph::batch::BatchLayout;
use tgraph::ops::attention::{self, SeqIndex};
use tgraph::ops::layer_norm;
use tgraph::params::{norm_tensors, NormParam, ParamSet};
use tgraph::tape::Tape;
use tgraph::Tensor;
use tgraph::{Norm, Param, TensorView};

const EPS: f32 = 1e-5;

/// `assert_close` that also fails on non-finite GPU values (its max-fold skips NaN).
#[track_caller]
fn close(what: &str, a: &[f32], b: &[f64], tol: f64) {
    assert!(a.iter().all(|v| v.is_finite()), "{what}: non-finite values");
    assert_close(what, a, b, tol);
}

/// γ and β in a flat buffer at unaligned offsets `[pad | γ | β]`, with a gradient buffer
/// pre-filled with `grad0` (the backward must add to it).
fn norm_param(gamma: &[f32], beta: &[f32], grad0: &[f32]) -> NormParam {
    let e = engine();
    let (pad, d) = (3, gamma.len());
    let mut flat = vec![0.5f32; pad];
    flat.extend(gamma);
    flat.extend(beta);
    let mut g = vec![0.0f32; pad];
    g.extend(grad0);
    let on =
        |buf| Norm { gain: TensorView::vector(&buf, pad, d), bias: TensorView::vector(&buf, pad + d, d) };
    Param { values: on(e.upload(&flat).unwrap()), grads: on(e.upload(&g).unwrap()) }
}

#[test]
fn layer_norm_forward_and_backward_match_cpu() {
    let e = engine();
    let mut r = rng(31);
    for &(rows, d) in &[(1, 1), (3, 5), (17, 7), (33, 128), (5, 3), (64, 20), (2, 130)] {
        let (x32, _) = rand_vec(&mut r, rows * d);
        // Rows with different means and spreads, so that the normalisation does something.
        let x32: Vec<f32> = x32.iter().enumerate().map(|(k, v)| v * (1.0 + (k / d) as f32) + 0.3).collect();
        let x = to_f64(&x32);
        let (g32, g) = rand_vec(&mut r, d);
        let (b32, b) = rand_vec(&mut r, d);
        let (dy32, dy) = rand_vec(&mut r, rows * d);
        let (gr32, gr) = rand_vec(&mut r, 2 * d);
        let (dx0_32, dx0) = rand_vec(&mut r, rows * d);
        let p = norm_param(&g32, &b32, &gr32);
        let xt = Tensor::from_host(e, &x32, rows, d).unwrap();
        let dyt = Tensor::from_host(e, &dy32, rows, d).unwrap();
        let stats = Tensor::empty(e, rows, 2).unwrap();
        let y = Tensor::empty(e, rows, d).unwrap();
        let dx = Tensor::from_host(e, &dx0_32, rows, d).unwrap();
        let mut c = e.commands("test");
        layer_norm::forward(&mut c, &p.values, EPS, &xt.view(), &stats.view(), &y.view()).unwrap();
        let (xv, sv, dyv, dxv) = (xt.view(), stats.view(), dyt.view(), dx.view());
        layer_norm::backward(&mut c, &p, EPS, &xv, &sv, &dyv, Some((&dxv, true))).unwrap();
        c.submit().unwrap();
        let what = format!("{rows}×{d}");
        let want_y = layer_norm::cpu::forward(&x, &g, &b, d, EPS as f64);
        close(&format!("{what} y"), &y.to_host(e).unwrap(), &want_y, 2e-5);
        let (wdx, wdg, wdb) = layer_norm::cpu::backward(&x, &g, &dy, d, EPS as f64);
        let wdx: Vec<f64> = wdx.iter().zip(&dx0).map(|(a, b)| a + b).collect();
        close(&format!("{what} dx (accumulated)"), &dx.to_host(e).unwrap(), &wdx, 2e-5);
        let grads = e.read_f32(&p.grads.gain.buffer, 3, 2 * d).unwrap();
        let want: Vec<f64> = wdg.iter().chain(&wdb).zip(&gr).map(|(a, b)| a + b).collect();
        close(&format!("{what} dγ, dβ (accumulated)"), &grads, &want, 2e-5);
        // Overwriting instead of accumulating.
        let mut c = e.commands("test");
        layer_norm::backward(&mut c, &p, EPS, &xv, &sv, &dyv, Some((&dxv, false))).unwrap();
        c.submit().unwrap();
        let (wdx, _, _) = layer_norm::cpu::backward(&x, &g, &dy, d, EPS as f64);
        close(&format!("{what} dx"), &dx.to_host(e).unwrap(), &wdx, 2e-5);
    }
}

/// Batches of the attention tests: n = 2..8 mixed, a single pair, n = 33, n = 64 beside 3.
fn attention_layouts() -> Vec<Vec<usize>> {
    let mixed = [2, 5, 3, 8, 4, 7, 6, 2];
    vec![
        std::iter::once(0)
            .chain(mixed.iter().scan(0, |a, n| {
                *a += n;
                Some(*a)
            }))
            .collect(),
        vec![0, 2],
        vec![0, 33],
        vec![0, 3, 67],
    ]
}

#[test]
fn attention_forward_and_backward_match_cpu() {
    let e = engine();
    let mut r = rng(32);
    for offsets in attention_layouts() {
        let n_rows = offsets[offsets.len() - 1];
        let layout = BatchLayout::new(&offsets, n_rows).unwrap();
        let ix = SeqIndex::new(e, &layout).unwrap();
        for &(d, heads) in &[(20, 4), (12, 3), (6, 2), (8, 1), (7, 7)] {
            let what = format!("offsets {offsets:?}, d {d}, heads {heads}");
            // Scores of order 1 so the softmax is neither uniform nor one-hot.
            let (q32, _) = rand_vec(&mut r, n_rows * 3 * d);
            let q32: Vec<f32> = q32.iter().map(|v| 2.0 * v).collect();
            let qkv = to_f64(&q32);
            let (dy32, dy) = rand_vec(&mut r, n_rows * d);
            let (g0_32, g0) = rand_vec(&mut r, n_rows * 3 * d);
            let qt = Tensor::from_host(e, &q32, n_rows, 3 * d).unwrap();
            let dyt = Tensor::from_host(e, &dy32, n_rows, d).unwrap();
            let probs = Tensor::empty(e, ix.probs_len(heads), 1).unwrap();
            let ds = Tensor::empty(e, ix.probs_len(heads), 1).unwrap();
            let y = Tensor::empty(e, n_rows, d).unwrap();
            let dq = Tensor::from_host(e, &g0_32, n_rows, 3 * d).unwrap();
            let mut c = e.commands("test");
            let (qv, pv) = (qt.view(), probs.view());
            attention::forward(&mut c, &ix, heads, &qv, &pv, &y.view()).unwrap();
            let (dyv, dsv, dqv) = (dyt.view(), ds.view(), dq.view());
            let g = attention::AttentionGrads { dy: &dyv, ds: &dsv, dqkv: &dqv, accumulate: true };
            attention::backward(&mut c, &ix, heads, &qv, &pv, &g).unwrap();
            c.submit().unwrap();
            let (wy, wp) = attention::cpu::forward(&qkv, &offsets, d, heads);
            close(&format!("{what}: P"), &probs.to_host(e).unwrap(), &wp, 1e-5);
            close(&format!("{what}: y"), &y.to_host(e).unwrap(), &wy, 1e-5);
            let wd = attention::cpu::backward(&qkv, &dy, &offsets, d, heads);
            let wacc: Vec<f64> = wd.iter().zip(&g0).map(|(a, b)| a + b).collect();
            close(&format!("{what}: dqkv (accumulated)"), &dq.to_host(e).unwrap(), &wacc, 1e-5);
            let mut c = e.commands("test");
            let g = attention::AttentionGrads { accumulate: false, ..g };
            attention::backward(&mut c, &ix, heads, &qv, &pv, &g).unwrap();
            c.submit().unwrap();
            close(&format!("{what}: dqkv"), &dq.to_host(e).unwrap(), &wd, 1e-5);
        }
    }
}

#[test]
fn attention_rejects_bad_shapes() {
    let e = engine();
    let layout = BatchLayout::new(&[0, 3], 3).unwrap();
    let ix = SeqIndex::new(e, &layout).unwrap();
    let (q, p, y) = (
        Tensor::empty(e, 3, 30).unwrap(),
        Tensor::empty(e, 27, 1).unwrap(),
        Tensor::empty(e, 3, 10).unwrap(),
    );
    let mut c = e.commands("test");
    // No heads, or heads that do not divide the width 10.
    for heads in [0, 3] {
        let err = attention::forward(&mut c, &ix, heads, &q.view(), &p.view(), &y.view()).unwrap_err();
        assert!(err.to_string().contains("heads"), "{err}");
    }
    // An output, probabilities or input whose shape disagrees.
    let err = attention::forward(&mut c, &ix, 2, &q.view(), &p.view(), &q.view()).unwrap_err();
    assert!(matches!(err, tgraph::Error::Shape { .. }), "{err}");
    let err = attention::forward(&mut c, &ix, 5, &q.view(), &p.view(), &y.view()).unwrap_err();
    assert!(matches!(err, tgraph::Error::Shape { .. }), "{err}");
    let err = attention::forward(&mut c, &ix, 2, &y.view(), &p.view(), &y.view()).unwrap_err();
    assert!(matches!(err, tgraph::Error::Shape { .. }), "{err}");
    assert_eq!(c.num_dispatches(), 0);
    let long = BatchLayout::new(&[0, attention::MAX_SEQUENCE + 1], attention::MAX_SEQUENCE + 1).unwrap();
    let err = SeqIndex::new(e, &long).unwrap_err().to_string();
    assert!(err.contains("at most"), "{err}");
    assert!(SeqIndex::new(
        e,
        &BatchLayout::new(&[0, attention::MAX_SEQUENCE], attention::MAX_SEQUENCE).unwrap()
    )
    .is_ok());
}

// ---- finite differences of the f64 references ---------------------------------------

#[test]
fn layer_norm_backward_matches_finite_differences() {
    let mut r = rng(33);
    let (rows, d, eps) = (4, 5, 1e-5);
    let (x, g, b, u) = (randv(&mut r, rows * d), randv(&mut r, d), randv(&mut r, d), randv(&mut r, rows * d));
    let (dx, dg, db) = layer_norm::cpu::backward(&x, &g, &u, d, eps);
    let f = layer_norm::cpu::forward;
    assert_grad("dx", &dx, &numeric_grad(&|x| dot(&u, &f(x, &g, &b, d, eps)), &x));
    assert_grad("dγ", &dg, &numeric_grad(&|g| dot(&u, &f(&x, g, &b, d, eps)), &g));
    assert_grad("dβ", &db, &numeric_grad(&|b| dot(&u, &f(&x, &g, b, d, eps)), &b));
}

#[test]
fn attention_backward_matches_finite_differences() {
    let mut r = rng(34);
    for (offsets, d, heads) in [(vec![0, 2, 5, 9], 6, 2), (vec![0, 3], 5, 1), (vec![0, 4, 6], 20, 4)] {
        let n_rows = offsets[offsets.len() - 1];
        let qkv: Vec<f64> = randv(&mut r, n_rows * 3 * d).iter().map(|v| 2.0 * v).collect();
        let u = randv(&mut r, n_rows * d);
        let dq = attention::cpu::backward(&qkv, &u, &offsets, d, heads);
        let f = |q: &[f64]| dot(&u, &attention::cpu::forward(q, &offsets, d, heads).0);
        assert_grad(&format!("attention {offsets:?} d {d} heads {heads}"), &dq, &numeric_grad(&f, &qkv));
    }
}

// ---- on the tape ----------------------------------------------------------------------

/// One pre-norm transformer layer plus the final norm, recorded on the tape:
/// `h = x + W_o·attn(W_qkv·LN1(x))`, `z = h + W_2·lrelu(W_1·LN2(h))`, `y = LN_f(z)`; the
/// GPU's dL/dx and parameter gradients for `L = Σ u ⊙ y` against an f64 model of the same
/// layer, itself checked against finite differences.
#[test]
fn transformer_layer_on_the_tape_matches_f64_model() {
    let e = engine();
    let mut r = rng(35);
    let offsets = vec![0, 2, 7, 10, 18];
    let (n, d, heads, hid) = (18, 20, 4, 9);
    let layout = BatchLayout::new(&offsets, n).unwrap();
    let mut tensors = norm_tensors(&[("ln1", d), ("ln2", d), ("ln_f", d)]);
    tensors.extend(tgraph::params::linear_tensors(&[
        ("qkv", d, 3 * d),
        ("out", d, d),
        ("fc1", d, hid),
        ("fc2", hid, d),
    ]));
    let mut ps = ParamSet::zeros(e, &tensors).unwrap();
    ps.init_linear_uniform(&mut r).unwrap();
    // Non-trivial γ, β (PyTorch's init would give 1 and 0).
    let host: Vec<(String, Vec<usize>, Vec<f32>)> = ps
        .values()
        .unwrap()
        .into_iter()
        .map(|(name, shape, v)| {
            let v = if name.starts_with("ln") && name.ends_with("weight") {
                v.iter().map(|x| 1.0 + 0.5 * x).collect()
            } else {
                v
            };
            (name, shape, v)
        })
        .collect();
    ps.load(&|s| Ok(host.iter().find(|t| t.0 == s.name).unwrap().2.clone()), None).unwrap();
    let (x32, x) = rand_vec(&mut r, n * d);
    let (u32_, u) = rand_vec(&mut r, n * d);
    let ix = Arc::new(SeqIndex::new(e, &layout).unwrap());
    let mut c = e.commands("test");
    ps.zero_grads(&mut c);
    let mut tape = Tape::new(e);
    let xv = tape.input(Tensor::from_host(e, &x32, n, d).unwrap(), true);
    let a = tape.layer_norm(&mut c, xv, &ps.norm("ln1").unwrap(), EPS).unwrap();
    let a = tape.linear(&mut c, a, &ps.linear("qkv").unwrap()).unwrap();
    let a = tape.attention(&mut c, a, &ix, heads).unwrap();
    let a = tape.linear(&mut c, a, &ps.linear("out").unwrap()).unwrap();
    let h = tape.add(&mut c, xv, a).unwrap();
    let m = tape.layer_norm(&mut c, h, &ps.norm("ln2").unwrap(), EPS).unwrap();
    let m = tape.linear(&mut c, m, &ps.linear("fc1").unwrap()).unwrap();
    let m = tape.leaky_relu(&mut c, m, 0.01).unwrap();
    let m = tape.linear(&mut c, m, &ps.linear("fc2").unwrap()).unwrap();
    let z = tape.add(&mut c, h, m).unwrap();
    let y = tape.layer_norm(&mut c, z, &ps.norm("ln_f").unwrap(), EPS).unwrap();
    tape.set_grad(y, Tensor::from_host(e, &u32_, n, d).unwrap()).unwrap();
    tape.backward(&mut c).unwrap();
    c.submit().unwrap();

    let named: Vec<(String, Vec<f64>)> = host.iter().map(|(nm, _, v)| (nm.clone(), to_f64(v))).collect();
    let flat: Vec<f64> = named.iter().flat_map(|t| t.1.clone()).collect();
    let model = |x: &[f64], flat: &[f64]| -> Vec<f64> {
        let mut at = 0;
        let mut take = |len: usize| {
            let s = flat[at..at + len].to_vec();
            at += len;
            s
        };
        // Tensor order: ln1, ln2, ln_f (weight, bias), then qkv, out, fc1, fc2 (weight, bias).
        let ln: Vec<(Vec<f64>, Vec<f64>)> = (0..3).map(|_| (take(d), take(d))).collect();
        let mut lin = |inp: usize, out: usize| (take(out * inp), take(out));
        let (qw, qb) = lin(d, 3 * d);
        let (ow, ob) = lin(d, d);
        let (w1, b1) = lin(d, hid);
        let (w2, b2) = lin(hid, d);
        use tgraph::ops::linear::cpu::forward as lf;
        let add = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x + y).collect::<Vec<_>>();
        let a = layer_norm::cpu::forward(x, &ln[0].0, &ln[0].1, d, EPS as f64);
        let a = lf(&a, &qw, &qb, n, d, 3 * d);
        let a = attention::cpu::forward(&a, &offsets, d, heads).0;
        let a = lf(&a, &ow, &ob, n, d, d);
        let h = add(x, &a);
        let m = layer_norm::cpu::forward(&h, &ln[1].0, &ln[1].1, d, EPS as f64);
        let m = lf(&m, &w1, &b1, n, d, hid);
        let m = tgraph::ops::activation::cpu::leaky_relu(&m, 0.01);
        let m = lf(&m, &w2, &b2, n, hid, d);
        layer_norm::cpu::forward(&add(&h, &m), &ln[2].0, &ln[2].1, d, EPS as f64)
    };
    let want_y = model(&x, &flat);
    close("tape y", &tape.value(y).to_host(e).unwrap(), &want_y, 1e-4);
    let want_dx = numeric_grad(&|x| dot(&u, &model(x, &flat)), &x);
    close("tape dL/dx", &tape.grad(xv).unwrap().to_host(e).unwrap(), &want_dx, 1e-4);
    let want_dp = numeric_grad(&|p| dot(&u, &model(&x, p)), &flat);
    let mut at = 0;
    for (name, _, g) in ps.grads().unwrap() {
        let w = &want_dp[at..at + g.len()];
        at += g.len();
        close(&format!("tape d{name}"), &g, w, 1e-4);
    }
}

// ---- PyTorch parity (tests/fixtures/make_op_fixtures.py) ----------------------------------

fn op_fixture(name: &str) -> tgraph::io::TensorFile {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(format!("{name}.op.safetensors"));
    tgraph::io::TensorFile::read(&p).unwrap_or_else(|e| panic!("{name}: {e}"))
}

/// Float32 on both sides: outputs and gradients to 1e-5 of each tensor's largest magnitude
/// (the script checks its float32 run against float64 to 1e-6).
const PARITY_TOL: f64 = 1e-5;

#[test]
fn layer_norm_matches_pytorch_fixtures() {
    let e = engine();
    for name in ["layer_norm_d20", "layer_norm_d7_eps"] {
        let f = op_fixture(name);
        assert_eq!(f.meta("op").unwrap(), "layer_norm");
        let eps: f32 = f.meta_parse("eps").unwrap();
        let (shape, x) = f.f32("x").unwrap();
        let (rows, d) = (shape[0], shape[1]);
        let p = norm_param(&f.f32("weight").unwrap().1, &f.f32("bias").unwrap().1, &vec![0.0; 2 * d]);
        let xt = Tensor::from_host(e, &x, rows, d).unwrap();
        let mut c = e.commands("test");
        let mut tape = Tape::new(e);
        let xv = tape.input(xt, true);
        let y = tape.layer_norm(&mut c, xv, &p, eps).unwrap();
        tape.set_grad(y, Tensor::from_host(e, &f.f32("u").unwrap().1, rows, d).unwrap()).unwrap();
        tape.backward(&mut c).unwrap();
        c.submit().unwrap();
        let want = |k: &str| f.f64(k).unwrap().1;
        close(&format!("{name}: y"), &tape.value(y).to_host(e).unwrap(), &want("y"), PARITY_TOL);
        close(
            &format!("{name}: grad.x"),
            &tape.grad(xv).unwrap().to_host(e).unwrap(),
            &want("grad.x"),
            PARITY_TOL,
        );
        let (g, b) = (&p.grads.gain, &p.grads.bias);
        let g = e.read_f32(&g.buffer, g.offset, d).unwrap();
        let b = e.read_f32(&b.buffer, b.offset, d).unwrap();
        close(&format!("{name}: grad.weight"), &g, &want("grad.weight"), PARITY_TOL);
        close(&format!("{name}: grad.bias"), &b, &want("grad.bias"), PARITY_TOL);
    }
}

#[test]
fn attention_matches_pytorch_fixtures() {
    let e = engine();
    for name in ["attention_mixed", "attention_long"] {
        let f = op_fixture(name);
        assert_eq!(f.meta("op").unwrap(), "attention");
        let heads: usize = f.meta_parse("heads").unwrap();
        let (shape, qkv) = f.f32("qkv").unwrap();
        let n = shape[0];
        let layout = BatchLayout::from_i64(&f.i64("offsets").unwrap().1, n).unwrap();
        let ix = Arc::new(SeqIndex::new(e, &layout).unwrap());
        let mut c = e.commands("test");
        let mut tape = Tape::new(e);
        let qv = tape.input(Tensor::from_host(e, &qkv, n, shape[1]).unwrap(), true);
        let y = tape.attention(&mut c, qv, &ix, heads).unwrap();
        tape.set_grad(y, Tensor::from_host(e, &f.f32("u").unwrap().1, n, shape[1] / 3).unwrap()).unwrap();
        tape.backward(&mut c).unwrap();
        c.submit().unwrap();
        let want = |k: &str| f.f64(k).unwrap().1;
        close(&format!("{name}: y"), &tape.value(y).to_host(e).unwrap(), &want("y"), PARITY_TOL);
        close(
            &format!("{name}: grad.qkv"),
            &tape.grad(qv).unwrap().to_host(e).unwrap(),
            &want("grad.qkv"),
            PARITY_TOL,
        );
    }
}

/// A binding shorter than what the dispatch can touch is refused, never overrun.
#[test]
fn short_bindings_are_refused() {
    let e = engine();
    let layout = BatchLayout::new(&[0, 3, 8], 8).unwrap();
    let ix = SeqIndex::new(e, &layout).unwrap();
    let (d, heads) = (8, 2);
    let qkv = Tensor::empty(e, 8, 3 * d).unwrap();
    let y = Tensor::empty(e, 8, d).unwrap();
    let probs = Tensor::empty(e, ix.probs_len(heads), 1).unwrap();
    let short = Tensor::empty(e, ix.probs_len(heads) - 4, 1).unwrap();
    let mut c = e.commands("test");
    attention::forward(&mut c, &ix, heads, &qkv.view(), &probs.view(), &y.view()).unwrap();
    assert!(attention::forward(&mut c, &ix, heads, &qkv.view(), &short.view(), &y.view()).is_err());
    let p = norm_param(&[1.0; 8], &[0.0; 8], &[0.0; 16]);
    let stats = Tensor::empty(e, 8, 2).unwrap();
    let short_y = Tensor::empty(e, 7, d).unwrap();
    // An output in a larger buffer is fine; one of fewer rows is not.
    let wide = TensorView::row_major(qkv.buf(), 0, 8, d);
    layer_norm::forward(&mut c, &p.values, EPS, &y.view(), &stats.view(), &wide).unwrap();
    assert!(layer_norm::forward(&mut c, &p.values, EPS, &y.view(), &stats.view(), &short_y.view()).is_err());
}
