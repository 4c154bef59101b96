//! The cross-view transformer's ops composed: one pre-norm layer (LayerNorm, dense layers,
//! attention, leaky ReLU, residual adds) recorded on the tape, against an f64 model of the
//! same layer checked by finite differences.
use super::common::*;
use super::{close, EPS};
use std::sync::Arc;
use tgraph::ops::attention::{self, SeqIndex};
use tgraph::ops::layer_norm;
use tgraph::BatchLayout;
use tgraph::Tape;
use tgraph::Tensor;
use tgraph::{norm_tensors, ParamSet};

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
    tensors.extend(tgraph::linear_tensors(&[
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
