//! Fused epilogues: a dense layer with its leaky ReLU in the forward kernel, and the
//! activation's derivative in the dX kernel of the layer that reads it — against f64
//! references on every dense-layer path, and the fused head step against the unfused one.
mod common;
use common::*;
use tgraph::gpu::{EngineOptions, KernelTier, LinearPath};
use tgraph::ops::{linear, View};
use tgraph::tape::Tape;
use tgraph::{BatchLayout, Features, HeadConfig, Repr, StepOptions, TGraphHead, Tensor};

const PATHS: [LinearPath; 3] = [LinearPath::Portable, LinearPath::CpuSubgroup, LinearPath::CpuNoSubgroup];

fn path_engine(path: LinearPath, tier: KernelTier) -> tgraph::Engine {
    quiet_display_probe();
    tgraph::Engine::with_options(EngineOptions { linear: Some(path), tier: Some(tier), ..Default::default() })
        .unwrap()
}

/// Random values with every third one exactly zero (the activation's x = 0 branch) and a
/// third negative.
fn gate_values(r: &mut rand_chacha::ChaCha8Rng, len: usize) -> (Vec<f32>, Vec<f64>) {
    let (mut v32, _) = rand_vec(r, len);
    for (k, v) in v32.iter_mut().enumerate() {
        if k % 3 == 0 {
            *v = 0.0;
        }
    }
    let v64 = to_f64(&v32);
    (v32, v64)
}

#[test]
fn fused_forward_and_derivative_match_f64_on_every_path() {
    // Aligned shapes take the CPU kernels (k = 132, 256: several reduction blocks, so the
    // epilogue must wait for the last), the others the portable ones; n = 3 the skinny one.
    let shapes: &[(usize, usize, usize)] =
        &[(12, 8, 16), (70, 132, 68), (129, 256, 64), (5, 17, 3), (9, 6, 10)];
    // Both tiers (reduction blocks of 32 and 128) on one CPU path; the quick tier on the others.
    let runs = PATHS
        .map(|p| (p, KernelTier::Quick))
        .into_iter()
        .chain([(LinearPath::CpuSubgroup, KernelTier::Best)]);
    for (path, tier) in runs {
        {
            let e = path_engine(path, tier);
            let mut r = rng(21);
            for &(rows, inp, out) in shapes {
                for slope in [0.01f32, 0.0] {
                    let (x32, x) = rand_vec(&mut r, rows * inp);
                    let (w32, w) = rand_vec(&mut r, out * inp);
                    let (b32, b) = rand_vec(&mut r, out);
                    let (dy32, dy) = rand_vec(&mut r, rows * out);
                    let (g32, g) = gate_values(&mut r, rows * inp);
                    // [pad | W | b], as in the head's flat parameter buffer (vec4-aligned).
                    let pad = 4;
                    let mut flat = vec![0.5f32; pad];
                    flat.extend(&w32);
                    flat.extend(&b32);
                    let params = e.upload(&flat).unwrap();
                    let wv = linear::WeightView { off: pad, out, inp, ld: inp };
                    let xt = Tensor::from_host(&e, &x32, rows, inp).unwrap();
                    let gt = Tensor::from_host(&e, &g32, rows, inp).unwrap();
                    let dyt = Tensor::from_host(&e, &dy32, rows, out).unwrap();
                    let y = Tensor::empty(&e, rows, out).unwrap();
                    let dz = Tensor::empty(&e, rows, inp).unwrap();
                    let mut c = e.commands("test");
                    let yv = View::rows(&y.buf_arc(), 0, out);
                    let xv = View::rows(&xt.buf_arc(), 0, inp);
                    linear::forward_act(&mut c, &xv, rows, &params, wv, pad + out * inp, &yv, Some(slope))
                        .unwrap();
                    let (dyv, gv) = (View::rows(&dyt.buf_arc(), 0, out), View::rows(&gt.buf_arc(), 0, inp));
                    let dzv = View::rows(&dz.buf_arc(), 0, inp);
                    linear::backward_input_act(&mut c, &dyv, rows, &params, wv, &gv, slope, &dzv).unwrap();
                    c.submit().unwrap();
                    let what = format!("{path:?} {tier:?} rows {rows} in {inp} out {out} slope {slope}");
                    let want_y = linear::cpu::forward_act(&x, &w, &b, rows, inp, out, slope as f64);
                    assert_close(&format!("forward {what}"), &y.to_host(&e).unwrap(), &want_y, 1e-5);
                    let dx = linear::cpu::backward_input(&dy, &w, rows, inp, out);
                    let want_dz = tgraph::ops::activation::cpu::leaky_relu_backward(&g, &dx, slope as f64);
                    assert_close(&format!("dz {what}"), &dz.to_host(&e).unwrap(), &want_dz, 1e-5);
                }
            }
        }
    }
}

#[test]
fn a_fused_derivative_refuses_accumulation_and_foreign_layouts() {
    let e = engine();
    let (rows, inp, out) = (4, 8, 4);
    let params = e.upload(&vec![0.0f32; out * inp]).unwrap();
    let wv = linear::WeightView { off: 0, out, inp, ld: inp };
    let dy = Tensor::empty(e, rows, out).unwrap();
    let g = Tensor::empty(e, rows, 2 * inp).unwrap();
    let dz = Tensor::empty(e, rows, inp).unwrap();
    let mut c = e.commands("test");
    // A gate with another row stride than dZ.
    let gv = View::rows(&g.buf_arc(), 0, 2 * inp);
    let (dyv, dzv) = (View::rows(&dy.buf_arc(), 0, out), View::rows(&dz.buf_arc(), 0, inp));
    let err = linear::backward_input_act(&mut c, &dyv, rows, &params, wv, &gv, 0.01, &dzv);
    assert!(matches!(err, Err(tgraph::Error::Validation { .. })), "{err:?}");
    assert_eq!(c.num_dispatches(), 0);
}

fn head_batch() -> (BatchLayout, Vec<f32>, Vec<f32>, Vec<f32>) {
    let layout = BatchLayout::new(&[0, 3, 7, 9], 9).unwrap();
    let mut r = rng(5);
    let (features, _) = rand_vec(&mut r, 9 * 8);
    let rows = layout.num_rows(Repr::PairT);
    let (targets, _) = rand_vec(&mut r, rows * 3);
    let mask = (0..rows).map(|k| (k % 7 != 3) as u8 as f32).collect();
    (layout, features, targets, mask)
}

fn head_config(factorized: bool) -> HeadConfig {
    // Widths that are multiples of 4, so the CPU paths run their own kernels.
    let mut c = HeadConfig::new(8, 16, 12, Repr::PairT);
    c.adamw.lr = 1e-2;
    c.seed = 3;
    c.factorized = factorized;
    c
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// The fused epilogues and the unfused step do the same float operations in the same order,
/// so they agree bitwise — on every dense-layer path, both first layers, over several steps.
/// (The fused decode + loss sums in another order: checked to rounding below.)
#[test]
fn fused_and_unfused_steps_agree_bitwise() {
    let (layout, f, t, m) = head_batch();
    for path in PATHS {
        let e = path_engine(path, KernelTier::Quick);
        for factorized in [true, false] {
            let mut runs = Vec::new();
            for fused in [true, false] {
                let mut head = TGraphHead::new(&e, head_config(factorized)).unwrap();
                head.set_fused(fused);
                head.set_fused_decode(false);
                for _ in 0..3 {
                    head.step(
                        &layout,
                        Features::Host(&f),
                        &t,
                        &m,
                        &StepOptions { read_loss: true, ..Default::default() },
                    )
                    .unwrap();
                }
                runs.push((
                    bits(&head.params().flat_values().unwrap()),
                    head.last_loss().unwrap().unwrap().to_bits(),
                ));
            }
            assert!(runs[0] == runs[1], "{path:?} factorised {factorized}: fused and unfused steps differ");
        }
    }
}

/// The fused step leaves out the element-wise passes of the fused layers: two per layer
/// (forward, backward), two layers with the factorised first layer, three with the naive.
#[test]
fn the_fused_step_records_no_element_wise_pass_for_its_fused_layers() {
    let e = engine();
    let (layout, f, t, m) = head_batch();
    for (factorized, fused_layers) in [(true, 2), (false, 3)] {
        let mut counts = Vec::new();
        for fused in [true, false] {
            let mut head = TGraphHead::new(e, head_config(factorized)).unwrap();
            head.set_fused(fused);
            head.set_fused_decode(false);
            let mut tape = Tape::new(e);
            let mut c = e.commands("test");
            let ft = Tensor::from_host(e, &f, 9, 8).unwrap();
            let fv = tape.input(ft, false);
            head.record_loss(&mut tape, &mut c, fv, &layout, &t, &m).unwrap();
            tape.backward(&mut c).unwrap();
            counts.push(c.num_dispatches());
        }
        assert_eq!(counts[1] - counts[0], 2 * fused_layers, "factorised {factorized}: dispatches {counts:?}");
    }
}

/// Dispatches a head's loss and backward record (with the given fusions).
fn step_dispatches(e: &tgraph::Engine, factorized: bool, fused: bool, fused_decode: bool) -> usize {
    let (layout, f, t, m) = head_batch();
    let mut head = TGraphHead::new(e, head_config(factorized)).unwrap();
    head.set_fused(fused);
    head.set_fused_decode(fused_decode);
    let mut tape = Tape::new(e);
    let mut c = e.commands("test");
    let fv = tape.input(Tensor::from_host(e, &f, 9, 8).unwrap(), false);
    head.record_loss(&mut tape, &mut c, fv, &layout, &t, &m).unwrap();
    tape.backward(&mut c).unwrap();
    c.num_dispatches()
}

/// The fused decode + loss records three dispatches (main pass, loss total, dW / db sum) in
/// place of the separate ops' decode leaky ReLU (forward, backward), decode forward, dX, dW
/// and db, and the loss forward (2) and backward: on the test adapter at least four fewer.
#[test]
fn the_fused_decode_and_loss_take_three_dispatches() {
    let e = engine();
    for factorized in [true, false] {
        let (with, without) =
            (step_dispatches(e, factorized, true, true), step_dispatches(e, factorized, true, false));
        assert!(without >= with + 4, "factorised {factorized}: {with} dispatches fused, {without} without");
    }
}

/// The fused decode + loss step against the separate ops (`set_fused(false)`): loss, dL/dF and
/// every parameter gradient agree to 1e-5 (relative to the largest entry) on every dense-layer
/// path, both first layers, both representations and reductions — and run to run bitwise.
#[test]
fn the_fused_decode_and_loss_agree_with_the_separate_ops() {
    let layout = BatchLayout::new(&[0, 3, 7, 9], 9).unwrap();
    let mut r = rng(6);
    let (features, _) = rand_vec(&mut r, 9 * 8);
    for path in PATHS {
        let e = path_engine(path, KernelTier::Quick);
        for factorized in [true, false] {
            for repr in [Repr::PairT, Repr::RelativeT] {
                for red in [tgraph::Reduction::Mean, tgraph::Reduction::Sum] {
                    let rows = layout.num_rows(repr);
                    let (targets, _) = rand_vec(&mut r, rows * 3);
                    let mask: Vec<f32> = (0..rows).map(|k| (k % 7 != 3) as u8 as f32).collect();
                    let mut cfg = head_config(factorized);
                    cfg.repr = repr;
                    cfg.reduction = red;
                    cfg.loss_weight = 0.7;
                    let mut runs = Vec::new();
                    for fused in [true, false, true] {
                        let mut head = TGraphHead::new(&e, cfg.clone()).unwrap();
                        head.set_fused(fused);
                        let (loss, df, grads) =
                            head.gradients(&layout, Features::Host(&features), &targets, &mask).unwrap();
                        let mut g: Vec<f32> = vec![loss];
                        g.extend(df);
                        for t in grads {
                            g.extend(t.2);
                        }
                        runs.push(g);
                    }
                    let what = format!("{path:?} factorised {factorized} {repr} {red}");
                    assert_close(&what, &runs[0], &to_f64(&runs[1]), 1e-5);
                    assert!(bits(&runs[0]) == bits(&runs[2]), "{what}: two fused runs differ");
                }
            }
        }
    }
}
