//! The T-Graph L1 loss (`l1_loss`): loss and gradient against f64 on ragged batches, both
//! representations and reductions, masks and exact ties, whole and in row chunks; the
//! gradient against finite differences; the PyTorch fixtures (docs/spec.md §4 as a PyTorch
//! expression, pair-t mean and relative-t sum).
use super::check_op_fixture;
use super::common::*;
use super::layouts;
use tgraph::ops::l1_loss;
use tgraph::ops::pair_gather::PairIndex;
use tgraph::BatchLayout;
use tgraph::GradOut;
use tgraph::{Reduction, Repr, Tensor};

/// Rows `row_start..row_start + n` of a batch's predictions, targets (`[n, 3]`) and mask (`[n]`).
struct Rows<'a> {
    pred: &'a [f32],
    target: &'a [f32],
    mask: &'a [f32],
    row_start: usize,
    z_offset: f32,
}

/// One loss evaluation on the GPU over `rows` of `ix`'s batch with per-sequence scales
/// `scale`: the loss and `grad_weight ·` its gradient w.r.t. the predictions.
fn run_l1(
    e: &tgraph::Engine,
    ix: &PairIndex,
    scale: &Tensor,
    rows: &Rows,
    grad_weight: f32,
) -> (f32, Vec<f32>) {
    let n = rows.mask.len();
    let pt = Tensor::from_host(e, rows.pred, n, 3).unwrap();
    let tt = Tensor::from_host(e, rows.target, n, 3).unwrap();
    let mt = Tensor::from_host(e, rows.mask, n, 1).unwrap();
    let grad = Tensor::empty(e, n, 3).unwrap();
    let loss = Tensor::empty(e, 1, 1).unwrap();
    let lr = l1_loss::LossRows::of_pairs(&ix.chunk(rows.row_start, n));
    let li = l1_loss::LossInputs {
        pred: pt.view(),
        target: tt.view(),
        mask: mt.view(),
        scale: scale.view(),
        z_offset: rows.z_offset,
    };
    let mut c = e.commands("test");
    l1_loss::forward(&mut c, &lr, &li, &loss.view()).unwrap();
    l1_loss::backward(&mut c, &lr, &li, grad_weight, &GradOut::write(grad.view())).unwrap();
    c.submit().unwrap();
    (loss.to_host(e).unwrap()[0], grad.to_host(e).unwrap())
}

#[test]
fn l1_loss_matches_cpu() {
    let e = engine();
    let mut r = rng(4);
    for layout in layouts() {
        for repr in [tgraph::Repr::PairT, tgraph::Repr::RelativeT] {
            for red in [tgraph::Reduction::Mean, tgraph::Reduction::Sum] {
                let ix = PairIndex::new(e, &layout, repr.into()).unwrap();
                let rows = ix.rows;
                let (p32, _) = rand_vec(&mut r, rows * 3);
                let (mut t32, _) = rand_vec(&mut r, rows * 3);
                let z = if repr == tgraph::Repr::PairT { 1.0f32 } else { 0.0 };
                // Some exact ties: sign(0) = 0 must give a zero gradient.
                t32[0] = p32[0];
                t32[2] = p32[2] + z;
                let mask32: Vec<f32> = (0..rows).map(|k| if k % 4 == 3 { 0.0 } else { 1.0 }).collect();
                let scale = tgraph::tgraph_scales(&layout, repr, red);
                let scale32: Vec<f32> = scale.iter().map(|&v| v as f32).collect();
                let st = Tensor::from_host(e, &scale32, scale.len(), 1).unwrap();
                // The whole batch at once, and in two chunks of rows (as large batches run).
                let mut results = Vec::new();
                for chunks in [vec![(0, rows)], vec![(0, rows / 2), (rows / 2, rows - rows / 2)]] {
                    let (mut loss_sum, mut g) = (0.0f32, Vec::new());
                    for (a, n) in chunks {
                        if n == 0 {
                            continue;
                        }
                        let rows = Rows {
                            pred: &p32[3 * a..3 * (a + n)],
                            target: &t32[3 * a..3 * (a + n)],
                            mask: &mask32[a..a + n],
                            row_start: a,
                            z_offset: z,
                        };
                        let (loss, grad) = run_l1(e, &ix, &st, &rows, 0.5);
                        loss_sum += loss;
                        g.extend(grad);
                    }
                    results.push((loss_sum, g));
                }
                let scale_f: Vec<f64> = scale32.iter().map(|&v| v as f64).collect();
                let (want_loss, want_grad) = l1_loss::cpu::loss_and_grad(
                    &to_f64(&p32),
                    &to_f64(&t32),
                    &to_f64(&mask32),
                    &ix.row_offsets,
                    &scale_f,
                    z as f64,
                );
                let what = format!("{repr} {red} {:?}", layout.offsets());
                let want_grad: Vec<f64> = want_grad.iter().map(|v| 0.5 * v).collect();
                for (k, (loss, g)) in results.iter().enumerate() {
                    let what = format!("{what} chunking #{k}");
                    assert_close(&format!("loss {what}"), &[*loss], &[want_loss], 1e-6);
                    assert_close(&format!("grad {what}"), g, &want_grad, 1e-6);
                    assert_eq!(g[0], 0.0, "sign(0) must be 0");
                    assert_eq!(g[2], 0.0, "sign(0) must be 0 after the + e3 offset");
                }
            }
        }
    }
}

#[test]
fn l1_loss_backward_matches_finite_differences() {
    let mut r = rng(13);
    let layout = BatchLayout::new(&[0, 3, 7], 7).unwrap();
    for repr in [Repr::PairT, Repr::RelativeT] {
        for red in [Reduction::Mean, Reduction::Sum] {
            let ro = layout.row_offsets(repr);
            let rows = ro[ro.len() - 1];
            let pred = randv(&mut r, rows * 3);
            let target = randv(&mut r, rows * 3);
            let mask: Vec<f64> = (0..rows).map(|k| (k % 3 != 1) as u8 as f64).collect();
            let scale = tgraph::tgraph_scales(&layout, repr, red);
            let (_, g) = l1_loss::cpu::loss_and_grad(&pred, &target, &mask, &ro, &scale, 1.0);
            let f = |p: &[f64]| l1_loss::cpu::loss_and_grad(p, &target, &mask, &ro, &scale, 1.0).0;
            assert_grad(&format!("{repr} {red}"), &g, &numeric_grad(&f, &pred));
        }
    }
}

/// The loss of docs/spec.md §4 written as a PyTorch expression (`make_op_fixtures.py`): the
/// loss and its gradient on ragged batches with masked rows and exact ties, pair-t (with its
/// `+ e3`) mean and relative-t sum, the scales from `tgraph_scales`.
#[test]
fn l1_loss_matches_pytorch_fixtures() {
    for name in ["l1_loss_pair_t_mean", "l1_loss_relative_t_sum"] {
        check_op_fixture(name);
    }
}
