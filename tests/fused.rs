//! The fused head schedule against the plain tape ops: whole steps bitwise equal on every
//! dense-layer path, kernel tier and portable variant, the head as one op on a shared tape,
//! the element-wise passes the fusions remove, and the fused decode + loss against the
//! separate ops. (Each fused kernel against f64 and its separate passes: tests/ops/.)
mod common;
use common::*;
use tgraph::gpu::{KernelOverrides, KernelTier, LinearPath};
use tgraph::ops::linear;
use tgraph::Tape;
use tgraph::{BatchLayout, Features, HeadConfig, Repr, StepOptions, TGraphHead, Tensor};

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

/// The fused schedule and the plain tape ops do the same float operations in the same order,
/// so they agree bitwise — on every dense-layer path and kernel tier, both first layers, over
/// several steps. (The fused decode + loss sums in another order: checked to rounding below.)
#[test]
fn fused_and_unfused_steps_agree_bitwise() {
    for path in PATHS {
        for tier in [KernelTier::Quick, KernelTier::Best] {
            fused_and_unfused_steps_agree(&path_engine(path, tier), &format!("{path:?} {tier:?}"));
        }
    }
}

/// The same on the portable path's other kernels: the 128-invocation tiles, split-K forced
/// (the head's shapes are too small for the rule to split) and the strided fallback.
#[test]
fn fused_and_unfused_steps_agree_bitwise_on_every_portable_variant() {
    use linear::PortableGemm;
    let e = path_engine(LinearPath::Portable, KernelTier::Quick);
    for (kernel, splits) in [
        (PortableGemm::Tiled256, Some(2)),
        (PortableGemm::Tiled128, None),
        (PortableGemm::Tiled128, Some(3)),
        (PortableGemm::Strided, None),
    ] {
        let overrides = KernelOverrides { portable_gemm: Some(kernel), splits, ..Default::default() };
        fused_and_unfused_steps_agree(&e.with_overrides(overrides), &format!("{kernel:?} splits {splits:?}"));
    }
}

fn fused_and_unfused_steps_agree(e: &tgraph::Engine, what: &str) {
    let (layout, f, t, m) = head_batch();
    for factorized in [true, false] {
        let mut runs = Vec::new();
        for fused in [true, false] {
            let mut head = TGraphHead::new(e, head_config(factorized)).unwrap();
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
        assert!(runs[0] == runs[1], "{what} factorised {factorized}: fused and unfused steps differ");
    }
}

/// The fused step leaves out every element-wise pass outside the decode layer and the loss:
/// two per fused leaky ReLU (forward, backward; block1.1, block1.3, block2.1 and the first
/// layer's), and five for the residual (the add and the activation after it, the
/// activation's backward and the add's two gradient copies; the copy that remains is a
/// buffer copy).
#[test]
fn the_fused_step_records_no_element_wise_pass_for_its_fused_layers() {
    let e = engine();
    let (layout, f, t, m) = head_batch();
    for (factorized, passes) in [(true, 13), (false, 13)] {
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
        assert_eq!(counts[1] - counts[0], passes, "factorised {factorized}: dispatches {counts:?}");
    }
}

/// The default step (every fusion on, the decode and loss in one kernel) dispatches no
/// element-wise kernel at all: every activation, its backward, the residual add and its
/// gradient copies live in the dense layers' epilogues. With the fused decode the features'
/// gradient flows to the host (requires_grad), so its accumulation is recorded too — none.
#[test]
fn the_default_fused_step_dispatches_no_element_wise_kernel() {
    let e = engine();
    let (layout, f, t, m) = head_batch();
    for factorized in [true, false] {
        for fused in [true, false] {
            let mut head = TGraphHead::new(e, head_config(factorized)).unwrap();
            head.set_fused(fused);
            let mut tape = Tape::new(e);
            let mut c = e.commands("test");
            let ft = Tensor::from_host(e, &f, 9, 8).unwrap();
            let fv = tape.input(ft, true);
            head.record_loss(&mut tape, &mut c, fv, &layout, &t, &m).unwrap();
            tape.backward(&mut c).unwrap();
            let passes: Vec<&str> =
                c.dispatch_labels().into_iter().filter(|l| l.starts_with("activation::")).collect();
            // The guard can fail: the unfused step has its element-wise passes.
            assert_eq!(passes.is_empty(), fused, "factorised {factorized}, fused {fused}: {passes:?}");
        }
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

/// The fused decode + loss records its main pass, the loss total and the column sums of dW and
/// db in place of the separate ops' decode forward, loss (partials, total, backward), decode
/// dW, db and dX (the separate path's leaky ReLU before the decode is already fused into
/// block2.3). On every dense-layer path the fused step records fewer dispatches: at least two
/// fewer on the CPU paths, whose dW packs its blocks first, and at least one on the portable
/// path, whose dW is one dispatch.
#[test]
fn the_fused_decode_and_loss_replace_the_separate_decode_and_loss_dispatches() {
    for (path, fewer) in
        [(LinearPath::Portable, 1), (LinearPath::CpuSubgroup, 2), (LinearPath::CpuNoSubgroup, 2)]
    {
        let e = path_engine(path, KernelTier::Quick);
        for factorized in [true, false] {
            let (with, without) =
                (step_dispatches(&e, factorized, true, true), step_dispatches(&e, factorized, true, false));
            assert!(
                without >= with + fewer,
                "{path:?}, factorised {factorized}: {with} dispatches fused, {without} without"
            );
        }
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

/// The head on a tape it shares with a host model, as one op whose backward is the fused
/// schedule, against the plain ops (`set_fused(false)`): loss, dL/dF and every parameter
/// gradient bitwise, with dL/dF both written fresh and added to (the head recorded twice on
/// the same features), on every dense-layer path and both first layers.
#[test]
fn the_fused_head_on_a_shared_tape_matches_the_plain_ops_bitwise() {
    let (layout, f, t, m) = head_batch();
    for path in PATHS {
        let e = path_engine(path, KernelTier::Quick);
        for factorized in [true, false] {
            for times in [1, 2] {
                let mut runs = Vec::new();
                for fused in [true, false] {
                    let mut head = TGraphHead::new(&e, head_config(factorized)).unwrap();
                    head.set_fused(fused);
                    head.set_fused_decode(false);
                    let mut tape = Tape::new(&e);
                    let mut c = e.commands("test");
                    let fv = tape.input(Tensor::from_host(&e, &f, 9, 8).unwrap(), true);
                    let losses: Vec<_> = (0..times)
                        .map(|_| head.record_loss(&mut tape, &mut c, fv, &layout, &t, &m).unwrap())
                        .collect();
                    // Fused, the head is one op of the tape; unfused, its plain ops: the
                    // embedding (naive: gather and dense layer), 5 dense layers, 5 leaky ReLUs,
                    // the add and the loss.
                    let ops = if fused { 1 } else { 13 + !factorized as usize };
                    assert_eq!(tape.num_ops(), times * ops, "{path:?} factorised {factorized} fused {fused}");
                    tape.backward(&mut c).unwrap();
                    c.submit().unwrap();
                    let mut got: Vec<u32> =
                        losses.iter().flat_map(|&l| bits(&tape.value(l).to_host(&e).unwrap())).collect();
                    got.extend(bits(&tape.grad(fv).unwrap().to_host(&e).unwrap()));
                    for g in head.params().grads().unwrap() {
                        got.extend(bits(&g.2));
                    }
                    runs.push(got);
                }
                let what = format!("{path:?} factorised {factorized}, recorded {times}×");
                assert!(runs[0] == runs[1], "{what}: the fused schedule and the plain ops differ");
            }
        }
    }
}
