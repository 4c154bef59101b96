//! The factorised first layer (`pair_embed`): its leaky ReLU in the gather-add's epilogue
//! against f64 on ragged batches, bitwise equal to the gather-add and the element-wise pass.
use super::common::*;
use tgraph::ops::linear;
use tgraph::GradOut;
use tgraph::{BatchLayout, Linear, Tensor};

/// Ragged batches (n = 2..8, and 8 then 2) the pair embedding is checked on.
fn ragged_layouts() -> [BatchLayout; 2] {
    [BatchLayout::new(&[0, 2, 5, 9, 14, 20, 27, 35], 35).unwrap(), BatchLayout::new(&[0, 8, 10], 10).unwrap()]
}

/// Feature and hidden widths `(D, H)`, most of them not multiples of 4.
const WIDTHS: [(usize, usize); 4] = [(5, 7), (3, 13), (8, 6), (4, 8)];

/// The factorised first layer with its leaky ReLU in the gather-add's epilogue, against f64
/// on ragged batches (n = 2..8) and widths that are not multiples of 4, both representations,
/// and bitwise equal to the gather-add followed by the element-wise pass.
#[test]
fn fused_pair_embed_activation_matches_f64_on_ragged_batches() {
    use tgraph::ops::pair_embed;
    use tgraph::ops::pair_gather::{self, PairIndex, PairMode};
    let e = engine();
    let mut r = rng(31);
    for layout in &ragged_layouts() {
        for mode in [PairMode::PairT, PairMode::RelativeT] {
            for (d, h) in WIDTHS {
                for slope in [0.01f32, 0.0] {
                    let cams = layout.num_cameras();
                    let ix = PairIndex::new(e, layout, mode).unwrap();
                    let rows = pair_gather::cpu::row_cameras(layout, mode);
                    let (f32s, f) = rand_vec(&mut r, cams * d);
                    let (w32, w) = rand_vec(&mut r, h * 2 * d);
                    let (b32, b) = rand_vec(&mut r, h);
                    let mut flat = w32.clone();
                    flat.extend(&b32);
                    let p = Linear::row_major(&e.upload(&flat).unwrap(), 0, [h, 2 * d], Some(h * 2 * d));
                    let ft = Tensor::from_host(e, &f32s, cams, d).unwrap();
                    let (y, e0, e1) = (
                        Tensor::empty(e, rows.len(), h).unwrap(),
                        Tensor::empty(e, rows.len(), h).unwrap(),
                        Tensor::empty(e, rows.len(), h).unwrap(),
                    );
                    let mut c = e.commands("test");
                    pair_embed::forward_act(&mut c, &ix, &ft.view(), &p, &y.view(), Some(slope)).unwrap();
                    pair_embed::forward(&mut c, &ix, &ft.view(), &p, &e0.view()).unwrap();
                    tgraph::ops::activation::leaky_relu(&mut c, slope, &e0.view(), &e1.view()).unwrap();
                    c.submit().unwrap();
                    // [A | B] per camera in f64, then the gather-add with its activation.
                    let mut ab = vec![0.0; cams * 2 * h];
                    for cam in 0..cams {
                        for k in 0..h {
                            for half in 0..2 {
                                ab[cam * 2 * h + half * h + k] =
                                    (0..d).map(|j| f[cam * d + j] * w[k * 2 * d + half * d + j]).sum();
                            }
                        }
                    }
                    let want = pair_gather::cpu::gather_add(&rows, &ab, h, &b, Some(slope as f64));
                    let what = format!("{mode:?} n {:?} D {d} H {h} slope {slope}", layout.offsets());
                    let got = y.to_host(e).unwrap();
                    assert_close(&format!("embed act {what}"), &got, &want, 1e-5);
                    assert!(bits(&got) == bits(&e1.to_host(e).unwrap()), "{what}: fused ≠ separate passes");
                }
            }
        }
    }
}

/// The layer's backward (the scatter of dy per camera, then dW, db and dF from the per-camera
/// sums) against the naive layer's f64 references — `linear(pair_gather(f))`: dW and db
/// added to what the gradient buffer holds, dF written fresh and added to — on ragged batches
/// and widths that are not multiples of 4; the naive layer's gradients against finite
/// differences.
#[test]
fn pair_embed_backward_matches_the_naive_layer_in_f64() {
    use tgraph::ops::pair_embed;
    use tgraph::ops::pair_gather::{cpu as pg, PairIndex, PairMode};
    let e = engine();
    let mut r = rng(36);
    for layout in &ragged_layouts() {
        for mode in [PairMode::PairT, PairMode::RelativeT] {
            for (d, h) in WIDTHS {
                let cams = layout.num_cameras();
                let ix = PairIndex::new(e, layout, mode).unwrap();
                let rows = pg::row_cameras(layout, mode);
                let m = rows.len();
                let (f32s, f) = rand_vec(&mut r, cams * d);
                let (w32, w) = rand_vec(&mut r, h * 2 * d);
                let (b32, _) = rand_vec(&mut r, h);
                let (dy32, dy) = rand_vec(&mut r, m * h);
                let (df0_32, df0) = rand_vec(&mut r, cams * d);
                // [pad | W | b], the gradient buffer pre-filled with 1s (dW and db add to it).
                let pad = 3;
                let mut flat = vec![0.5f32; pad];
                flat.extend(&w32);
                flat.extend(&b32);
                let params = e.upload(&flat).unwrap();
                let grads = e.upload(&vec![1.0f32; flat.len()]).unwrap();
                let bias_off = pad + h * 2 * d;
                let on = |buf| Linear::row_major(buf, pad, [h, 2 * d], Some(bias_off));
                let p = tgraph::Param { values: on(&params), grads: on(&grads) };
                let ft = Tensor::from_host(e, &f32s, cams, d).unwrap();
                let dyb = e.upload(&dy32).unwrap();
                let df_fresh = Tensor::from_host(e, &vec![7.0; cams * d], cams, d).unwrap();
                let df_added = Tensor::from_host(e, &df0_32, cams, d).unwrap();
                let mut c = e.commands("test");
                let (fv, dyv) = (ft.view(), tgraph::TensorView::row_major(&dyb, 0, m, h));
                let (dff, dfa) = (GradOut::write(df_fresh.view()), GradOut::accumulate(df_added.view()));
                pair_embed::backward(&mut c, &ix, &fv, &dyv, &p, Some(&dff)).unwrap();
                pair_embed::backward(&mut c, &ix, &fv, &dyv, &p, Some(&dfa)).unwrap();
                c.submit().unwrap();
                let x0 = pg::gather(&rows, &f, d);
                let (dw, db) = linear::cpu::backward_weight(&dy, &x0, m, 2 * d, h);
                let dx0 = linear::cpu::backward_input(&dy, &w, m, 2 * d, h);
                let want_df = pg::gather_backward(&rows, &dx0, d, cams);
                let what = format!("{mode:?} n {:?} D {d} H {h}", layout.offsets());
                let g = e.read_f32(&grads, 0, flat.len()).unwrap();
                assert!(g[..pad].iter().all(|&v| v == 1.0), "{what}: wrote before dW");
                // Two backward passes, each adding once to the 1s.
                let twice = |v: &[f64]| v.iter().map(|x| 1.0 + 2.0 * x).collect::<Vec<_>>();
                assert_close(&format!("dW {what}"), &g[pad..bias_off], &twice(&dw), 1e-5);
                assert_close(&format!("db {what}"), &g[bias_off..], &twice(&db), 1e-5);
                assert_close(&format!("dF {what}"), &df_fresh.to_host(e).unwrap(), &want_df, 1e-5);
                let want: Vec<f64> = want_df.iter().zip(&df0).map(|(a, b)| a + b).collect();
                assert_close(&format!("dF added {what}"), &df_added.to_host(e).unwrap(), &want, 1e-5);
                if layout.num_cameras() == 10 && d == 3 {
                    // The naive layer's own gradients against finite differences.
                    let b = to_f64(&b32);
                    let u = &dy;
                    let y = |f: &[f64], w: &[f64]| {
                        dot(u, &linear::cpu::forward(&pg::gather(&rows, f, d), w, &b, m, 2 * d, h))
                    };
                    assert_grad(&format!("dF {what}"), &want_df, &numeric_grad(&|f| y(f, &w), &f));
                    assert_grad(&format!("dW {what}"), &dw, &numeric_grad(&|w| y(&f, w), &w));
                }
            }
        }
    }
}
