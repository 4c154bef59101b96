//! Ragged multi-head self-attention (`attention`): forward and backward against f64 (n = 2..8
//! mixed, n = 33 and 64, head dims 1, 3, 5), bad shapes refused; the backward against finite
//! differences; the PyTorch fixtures (`scaled_dot_product_attention` with a block mask).
use super::common::*;
use super::{check_op_fixture, close};
use tgraph::ops::attention::{self, SeqIndex};
use tgraph::BatchLayout;
use tgraph::GradOut;
use tgraph::Tensor;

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
            let (dyv, dsv, dqv) = (dyt.view(), ds.view(), GradOut::accumulate(dq.view()));
            let g = attention::AttentionGrads { dy: &dyv, ds: &dsv, dqkv: &dqv };
            attention::backward(&mut c, &ix, heads, &qv, &pv, &g).unwrap();
            c.submit().unwrap();
            let (wy, wp) = attention::cpu::forward(&qkv, &offsets, d, heads);
            close(&format!("{what}: P"), &probs.to_host(e).unwrap(), &wp, 1e-5);
            close(&format!("{what}: y"), &y.to_host(e).unwrap(), &wy, 1e-5);
            let wd = attention::cpu::backward(&qkv, &dy, &offsets, d, heads);
            let wacc: Vec<f64> = wd.iter().zip(&g0).map(|(a, b)| a + b).collect();
            close(&format!("{what}: dqkv (accumulated)"), &dq.to_host(e).unwrap(), &wacc, 1e-5);
            let mut c = e.commands("test");
            let dqw = GradOut::write(dq.view());
            let g = attention::AttentionGrads { dqkv: &dqw, ..g };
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

#[test]
fn attention_matches_pytorch_fixtures() {
    for name in ["attention_mixed", "attention_long"] {
        check_op_fixture(name);
    }
}
