//! The whole head's GPU gradients against an f64 CPU model of the head built from the ops' CPU
//! references, itself checked against central finite differences (each op's own backward is
//! checked the same way in tests/ops/).
mod common;
use common::*;
use tgraph::ops::pair_gather::cpu as pg;
use tgraph::ops::{activation, l1_loss, linear};
use tgraph::BatchLayout;
use tgraph::{Features, HeadConfig, Reduction, Repr, TGraphHead};

/// The head in f64 on the CPU: forward and backward built from the ops' CPU references.
struct CpuHead {
    d: usize,
    layers: Vec<(usize, usize, Vec<f64>, Vec<f64>)>, // (inp, out, w, b)
    slope: f64,
}

struct CpuGrads {
    loss: f64,
    df: Vec<f64>,
    dparams: Vec<(Vec<f64>, Vec<f64>)>,
}

impl CpuHead {
    #[allow(clippy::too_many_arguments)]
    fn forward_backward(
        &self,
        f: &[f64],
        rows: &[(usize, usize)],
        target: &[f64],
        mask: &[f64],
        ro: &[usize],
        scale: &[f64],
        z: f64,
    ) -> CpuGrads {
        let s = self.slope;
        let lr = |v: &[f64]| activation::cpu::leaky_relu(v, s);
        let lin = |k: usize, x: &[f64], m: usize| {
            let (i, o, w, b) = &self.layers[k];
            linear::cpu::forward(x, w, b, m, *i, *o)
        };
        let m = rows.len();
        let x0 = pg::gather(rows, f, self.d);
        let e = lin(0, &x0, m);
        let a1 = lr(&e);
        let z1 = lin(1, &a1, m);
        let a2 = lr(&z1);
        let h = lin(2, &a2, m);
        let a3 = lr(&h);
        let z3 = lin(3, &a3, m);
        let a4 = lr(&z3);
        let z4 = lin(4, &a4, m);
        let h2: Vec<f64> = h.iter().zip(&z4).map(|(a, b)| a + b).collect();
        let a5 = lr(&h2);
        let y = lin(5, &a5, m);
        let (loss, dy) = l1_loss::cpu::loss_and_grad(&y, target, mask, ro, scale, z);
        let mut dparams = vec![(vec![], vec![]); 6];
        let mut back = |k: usize, dout: &[f64], x: &[f64]| -> Vec<f64> {
            let (i, o, w, _) = &self.layers[k];
            dparams[k] = linear::cpu::backward_weight(dout, x, m, *i, *o);
            linear::cpu::backward_input(dout, w, m, *i, *o)
        };
        let da5 = back(5, &dy, &a5);
        let dh2 = activation::cpu::leaky_relu_backward(&h2, &da5, s);
        let da4 = back(4, &dh2, &a4);
        let dz3 = activation::cpu::leaky_relu_backward(&z3, &da4, s);
        let da3 = back(3, &dz3, &a3);
        let mut dh = activation::cpu::leaky_relu_backward(&h, &da3, s);
        for (a, b) in dh.iter_mut().zip(&dh2) {
            *a += b;
        }
        let da2 = back(2, &dh, &a2);
        let dz1 = activation::cpu::leaky_relu_backward(&z1, &da2, s);
        let da1 = back(1, &dz1, &a1);
        let de = activation::cpu::leaky_relu_backward(&e, &da1, s);
        let dx0 = back(0, &de, &x0);
        let df = pg::gather_backward(rows, &dx0, self.d, f.len() / self.d);
        CpuGrads { loss, df, dparams }
    }
}

#[test]
fn head_gradients_match_an_f64_model_checked_by_finite_differences() {
    let e = engine();
    let layout = BatchLayout::new(&[0, 3, 5, 9], 9).unwrap();
    // Widths that are multiples of 4 take the CPU-tuned dense-layer kernels on CPU adapters.
    for (d, h1, h2) in [(4, 6, 5), (8, 8, 4)] {
        for repr in [Repr::PairT, Repr::RelativeT] {
            for factorized in [true, false] {
                let mut cfg = HeadConfig::new(d, h1, h2, repr);
                cfg.reduction = Reduction::Sum;
                cfg.negative_slope = 0.1;
                cfg.factorized = factorized;
                cfg.seed = 3;
                let mut head = TGraphHead::new(e, cfg.clone()).unwrap();
                let mut r = rng(14);
                let n = layout.num_cameras();
                let (f32s, f) = rand_vec(&mut r, n * d);
                let rows_n = layout.num_rows(repr);
                let (t32, t) = rand_vec(&mut r, rows_n * 3);
                let mask32: Vec<f32> = (0..rows_n).map(|k| (k % 5 != 2) as u8 as f32).collect();
                let (loss, df, grads) =
                    head.gradients(&layout, Features::Host(&f32s), &t32, &mask32).unwrap();

                let values = head.params().values().unwrap();
                let cpu = CpuHead {
                    d,
                    layers: cfg
                        .layers()
                        .iter()
                        .enumerate()
                        .map(|(k, (_, i, o))| {
                            (*i, *o, to_f64(&values[2 * k].2), to_f64(&values[2 * k + 1].2))
                        })
                        .collect(),
                    slope: cfg.negative_slope as f32 as f64,
                };
                let rows = pg::row_cameras(&layout, repr.into());
                let ro = layout.row_offsets(repr);
                let scale: Vec<f64> = tgraph::tgraph_scales(&layout, repr, Reduction::Sum)
                    .iter()
                    .map(|&v| v as f32 as f64)
                    .collect();
                let z = if repr == Repr::PairT { 1.0 } else { 0.0 };
                let mask = to_f64(&mask32);
                let g = cpu.forward_backward(&f, &rows, &t, &mask, &ro, &scale, z);

                // The CPU model's own gradient against finite differences of its loss.
                let fd =
                    numeric_grad(&|f| cpu.forward_backward(f, &rows, &t, &mask, &ro, &scale, z).loss, &f);
                assert_grad(&format!("{repr}: CPU head dF"), &g.df, &fd);
                let fd_w5 = {
                    let w = cpu.layers[5].2.clone();
                    numeric_grad(
                        &|w| {
                            let mut c = CpuHead { d, layers: cpu.layers.clone(), slope: cpu.slope };
                            c.layers[5].2 = w.to_vec();
                            c.forward_backward(&f, &rows, &t, &mask, &ro, &scale, z).loss
                        },
                        &w,
                    )
                };
                assert_grad(&format!("{repr}: CPU head dW(decode)"), &g.dparams[5].0, &fd_w5);

                // The GPU head against the CPU model: the fused step, then the unfused one.
                let first = head.fused();
                let mut gpu = vec![(first, (loss, df, grads))];
                head.set_fused(!first);
                gpu.push((!first, head.gradients(&layout, Features::Host(&f32s), &t32, &mask32).unwrap()));
                for (fused, (loss, df, grads)) in &gpu {
                    let what = format!("{repr} factorized {factorized} fused {fused} D {d} H {h1}");
                    assert!(
                        ((*loss as f64) - g.loss).abs() <= 1e-5 * g.loss.abs(),
                        "{what}: loss {loss} vs {}",
                        g.loss
                    );
                    assert_close(&format!("{what}: dF"), df, &g.df, 1e-5);
                    for k in 0..6 {
                        assert_close(&format!("{what}: dW{k}"), &grads[2 * k].2, &g.dparams[k].0, 1e-5);
                        assert_close(&format!("{what}: db{k}"), &grads[2 * k + 1].2, &g.dparams[k].1, 1e-5);
                    }
                }
            }
        }
    }
}
