//! Fused epilogues: a dense layer with its leaky ReLU in the forward kernel, and the
//! activation's derivative in the dX kernel of the layer that reads it — against f64
//! references on every dense-layer path, and the fused head step against the unfused one.
mod common;
use common::*;
use tgraph::gpu::{EngineOptions, KernelTier, LinearPath};
use tgraph::ops::linear;
use tgraph::tape::Tape;
use tgraph::{BatchLayout, Features, HeadConfig, Repr, StepOptions, TGraphHead, Tensor};
use tgraph::{Linear, TensorView};

const PATHS: [LinearPath; 3] = [LinearPath::Portable, LinearPath::CpuSubgroup, LinearPath::CpuNoSubgroup];

fn path_engine(path: LinearPath, tier: KernelTier) -> tgraph::Engine {
    quiet_display_probe();
    tgraph::Engine::with_options(EngineOptions { linear: Some(path), tier: Some(tier), ..Default::default() })
        .unwrap()
}

/// Random values with every third one exactly zero (the activation's x = 0 branch) and a
/// third negative.
/// `[pad | W | b]` on the GPU, as in the head's flat parameter buffer (vec4-aligned): the
/// layer's views.
fn padded_params(e: &tgraph::Engine, w32: &[f32], b32: &[f32], out: usize, inp: usize) -> Linear {
    let pad = 4;
    let mut flat = vec![0.5f32; pad];
    flat.extend(w32);
    flat.extend(b32);
    Linear::row_major(&e.upload(&flat).unwrap(), pad, [out, inp], Some(pad + out * inp))
}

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
                    let (res32, res) = rand_vec(&mut r, rows * inp);
                    let layer = padded_params(&e, &w32, &b32, out, inp);
                    let xt = Tensor::from_host(&e, &x32, rows, inp).unwrap();
                    let gt = Tensor::from_host(&e, &g32, rows, inp).unwrap();
                    let rt = Tensor::from_host(&e, &res32, rows, inp).unwrap();
                    let dyt = Tensor::from_host(&e, &dy32, rows, out).unwrap();
                    let [y, h, a] = [(); 3].map(|_| Tensor::empty(&e, rows, out).unwrap());
                    let [dz, dh] = [(); 2].map(|_| Tensor::empty(&e, rows, inp).unwrap());
                    let mut c = e.commands("test");
                    let xv = xt.view();
                    let act = linear::Epilogue::LeakyRelu(slope);
                    linear::forward(&mut c, &xv, &layer, &y.view(), &act).unwrap();
                    // Both outputs of one kernel: the layer's result and its activation.
                    let dual = linear::Epilogue::DualLeakyRelu { slope, act: &a.view() };
                    linear::forward(&mut c, &xv, &layer, &h.view(), &dual).unwrap();
                    let (dyv, gv) = (dyt.view(), gt.view());
                    let grad = linear::ActGrad { slope, gate: &gv, res: None };
                    linear::backward_input_act(&mut c, &dyv, &layer, &dz.view(), &grad).unwrap();
                    // The same with a gradient already there for the activation's input.
                    let resv = rt.view();
                    let grad = linear::ActGrad { slope, gate: &gv, res: Some(&resv) };
                    linear::backward_input_act(&mut c, &dyv, &layer, &dh.view(), &grad).unwrap();
                    c.submit().unwrap();
                    let what = format!("{path:?} {tier:?} rows {rows} in {inp} out {out} slope {slope}");
                    let want_y = linear::cpu::forward_act(&x, &w, &b, rows, inp, out, slope as f64);
                    let got_y = y.to_host(&e).unwrap();
                    assert_close(&format!("forward {what}"), &got_y, &want_y, 1e-5);
                    let want_h = linear::cpu::forward(&x, &w, &b, rows, inp, out);
                    assert_close(&format!("dual forward {what}"), &h.to_host(&e).unwrap(), &want_h, 1e-5);
                    assert!(
                        bits(&a.to_host(&e).unwrap()) == bits(&got_y),
                        "{what}: dual activation ≠ fused forward"
                    );
                    let dx = linear::cpu::backward_input(&dy, &w, rows, inp, out);
                    let want_dz = tgraph::ops::activation::cpu::leaky_relu_backward(&g, &dx, slope as f64);
                    let got_dz = dz.to_host(&e).unwrap();
                    assert_close(&format!("dz {what}"), &got_dz, &want_dz, 1e-5);
                    let want_dh: Vec<f64> = want_dz.iter().zip(&res).map(|(d, r)| d + r).collect();
                    let got_dh = dh.to_host(&e).unwrap();
                    assert_close(&format!("dz + res {what}"), &got_dh, &want_dh, 1e-5);
                    // The accumulating backward's arithmetic: the derivative's product, then the add.
                    let sum: Vec<f32> = got_dz.iter().zip(&res32).map(|(d, r)| d + r).collect();
                    assert!(bits(&got_dh) == bits(&sum), "{what}: dz + res ≠ the separate add");
                }
            }
        }
    }
}

#[test]
fn a_fused_derivative_refuses_accumulation_and_foreign_layouts() {
    let e = engine();
    let (rows, inp, out) = (4, 8, 4);
    let layer = Linear::row_major(&e.upload(&vec![0.0f32; out * inp]).unwrap(), 0, [out, inp], None);
    let dy = Tensor::empty(e, rows, out).unwrap();
    let g = Tensor::empty(e, rows, 2 * inp).unwrap();
    let dz = Tensor::empty(e, rows, inp).unwrap();
    let mut c = e.commands("test");
    // A gate with another row stride than dZ.
    let gv = g.view().columns(0, inp);
    let (dyv, dzv) = (dy.view(), dz.view());
    let grad = linear::ActGrad { slope: 0.01, gate: &gv, res: None };
    let err = linear::backward_input_act(&mut c, &dyv, &layer, &dzv, &grad);
    assert!(matches!(err, Err(tgraph::Error::Layout { .. })), "{err:?}");
    let g = Tensor::empty(e, rows, inp).unwrap();
    let gv = g.view();
    // An added gradient with another row stride, or in the output's own buffer (which holds
    // the partial sums of the reduction blocks).
    let wide = Tensor::empty(e, rows, 2 * inp).unwrap().view().columns(0, inp);
    for res in [&wide, &dzv] {
        let grad = linear::ActGrad { slope: 0.01, gate: &gv, res: Some(res) };
        let err = linear::backward_input_act(&mut c, &dyv, &layer, &dzv, &grad);
        assert!(matches!(err, Err(tgraph::Error::Layout { .. })), "{err:?}");
    }
    // A second output in the first one's buffer, or laid out unlike it.
    let x = Tensor::empty(e, rows, inp).unwrap();
    let xv = x.view();
    let params = e.upload(&vec![0.0f32; out * inp + out]).unwrap();
    let layer = Linear::row_major(&params, 0, [out, inp], Some(out * inp));
    let y = Tensor::empty(e, rows, out).unwrap().view();
    let wide = Tensor::empty(e, rows, 2 * out).unwrap().view().columns(0, out);
    for act in [&y, &wide] {
        let dual = linear::Epilogue::DualLeakyRelu { slope: 0.01, act };
        let err = linear::forward(&mut c, &xv, &layer, &y, &dual);
        assert!(matches!(err, Err(tgraph::Error::Layout { .. })), "{err:?}");
    }
    // A view whose shape disagrees with the product's is refused, naming the check.
    let short = Tensor::empty(e, rows - 1, out).unwrap().view();
    let err = linear::forward(&mut c, &xv, &layer, &short, &linear::Epilogue::None);
    assert!(matches!(err, Err(tgraph::Error::Shape { ref what, .. }) if what.contains("output")), "{err:?}");
    let err = linear::forward(&mut c, &y, &layer, &y, &linear::Epilogue::None);
    assert!(matches!(err, Err(tgraph::Error::Shape { .. })), "{err:?}");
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
        linear::with_portable_gemm(kernel, splits, || {
            fused_and_unfused_steps_agree(&e, &format!("{kernel:?} splits {splits:?}"))
        });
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

/// The residual block's last layer with its add and activation in the epilogue
/// (`lrelu(X Wᵀ + b + R)`) against f64 on every dense-layer path, and bitwise equal there to
/// the separate passes it replaces (dense layer, add, leaky ReLU).
#[test]
fn fused_residual_matches_f64_and_the_separate_passes_bitwise_on_every_path() {
    // Aligned shapes take the CPU kernels (k = 132, 256: several reduction blocks), the
    // others the portable ones; n = 3 the skinny one.
    let shapes: &[(usize, usize, usize)] =
        &[(12, 8, 16), (70, 132, 68), (129, 256, 64), (5, 17, 3), (9, 6, 10), (7, 13, 5)];
    let runs = PATHS
        .map(|p| (p, KernelTier::Quick))
        .into_iter()
        .chain([(LinearPath::CpuSubgroup, KernelTier::Best)]);
    for (path, tier) in runs {
        let e = path_engine(path, tier);
        let mut r = rng(23);
        for &(rows, inp, out) in shapes {
            for slope in [0.01f32, 0.0] {
                let (x32, x) = rand_vec(&mut r, rows * inp);
                let (w32, w) = rand_vec(&mut r, out * inp);
                let (b32, b) = rand_vec(&mut r, out);
                let (res32, res) = gate_values(&mut r, rows * out);
                let layer = padded_params(&e, &w32, &b32, out, inp);
                let xt = Tensor::from_host(&e, &x32, rows, inp).unwrap();
                let rt = Tensor::from_host(&e, &res32, rows, out).unwrap();
                let t = || Tensor::empty(&e, rows, out).unwrap();
                let (y, z, sum, act) = (t(), t(), t(), t());
                let mut c = e.commands("test");
                let xv = xt.view();
                let epi = linear::Epilogue::ResidualLeakyRelu { slope, res: &rt.view() };
                linear::forward(&mut c, &xv, &layer, &y.view(), &epi).unwrap();
                // The unfused passes: the same products, then the element-wise kernels.
                linear::forward(&mut c, &xv, &layer, &z.view(), &linear::Epilogue::None).unwrap();
                let n = rows * out;
                tgraph::ops::activation::add(&mut c, n, &rt.binding(), &z.binding(), &sum.binding()).unwrap();
                tgraph::ops::activation::leaky_relu(&mut c, n, slope, &sum.binding(), &act.binding())
                    .unwrap();
                c.submit().unwrap();
                let what = format!("{path:?} {tier:?} rows {rows} in {inp} out {out} slope {slope}");
                let got = y.to_host(&e).unwrap();
                let dims = linear::cpu::Dims { rows, inp, out };
                let want = linear::cpu::forward_res_act(&x, (&w, &b), &res, dims, slope as f64);
                assert_close(&format!("residual forward {what}"), &got, &want, 1e-5);
                assert!(bits(&got) == bits(&act.to_host(&e).unwrap()), "{what}: fused ≠ separate passes");
            }
        }
    }
}

/// A fused residual refuses accumulation, a bias outside the weights' buffer and a residual
/// laid out unlike the output; one whose binding is too short is refused by the reach check.
#[test]
fn a_fused_residual_refuses_foreign_layouts_and_short_bindings() {
    let e = engine();
    let (rows, inp, out) = (4, 8, 8);
    let params = e.upload(&vec![0.0f32; out * inp + out]).unwrap();
    let layer = Linear::row_major(&params, 0, [out, inp], Some(out * inp));
    let x = Tensor::empty(e, rows, inp).unwrap();
    let y = Tensor::empty(e, rows, out).unwrap();
    let (xv, yv) = (x.view(), y.view());
    let mut c = e.commands("test");
    // Another row stride than the output.
    let wide = Tensor::empty(e, rows, 2 * out).unwrap().view().columns(0, out);
    let epi = linear::Epilogue::ResidualLeakyRelu { slope: 0.01, res: &wide };
    let err = linear::forward(&mut c, &xv, &layer, &yv, &epi);
    assert!(matches!(err, Err(tgraph::Error::Layout { .. })), "{err:?}");
    // The bias in another buffer than the weights.
    let other = TensorView::vector(&e.upload(&vec![0.0f32; out]).unwrap(), 0, out);
    let rv = y.view();
    let wt = layer.weight.t();
    let epi = linear::Epilogue::ResidualLeakyRelu { slope: 0.01, res: &rv };
    let err = linear::gemm_with(&mut c, &xv, &wt, &yv, Some(&other), false, &epi);
    assert!(matches!(err, Err(tgraph::Error::Layout { .. })), "{err:?}");
    let err = linear::gemm_with(&mut c, &xv, &wt, &yv, layer.bias.as_ref(), true, &epi);
    assert!(matches!(err, Err(tgraph::Error::Layout { .. })), "{err:?}");
    assert_eq!(c.num_dispatches(), 0);
    // A residual of 3 rows for a 4-row output: its binding is a row short.
    for path in PATHS {
        let e = path_engine(path, KernelTier::Quick);
        let params = e.upload(&vec![0.0f32; out * inp + out]).unwrap();
        let layer = Linear::row_major(&params, 0, [out, inp], Some(out * inp));
        let x = Tensor::empty(&e, rows, inp).unwrap();
        let y = Tensor::empty(&e, rows, out).unwrap();
        let short = e.storage((3 * out * 4) as u64).unwrap();
        let mut c = e.commands("test");
        let (xv, yv) = (x.view(), y.view());
        let rv = TensorView::row_major(&short, 0, rows, out);
        let epi = linear::Epilogue::ResidualLeakyRelu { slope: 0.01, res: &rv };
        let err = linear::forward(&mut c, &xv, &layer, &yv, &epi).unwrap_err();
        assert!(err.to_string().contains("binding 3 covers 96 bytes"), "{path:?}: {err}");
        // The bias read through B: a weights' buffer without room for it is refused too.
        let no_bias = e.upload(&vec![0.0f32; out * inp]).unwrap();
        let no_bias = Linear::row_major(&no_bias, 0, [out, inp], Some(out * inp));
        let rv = y.view();
        let epi = linear::Epilogue::ResidualLeakyRelu { slope: 0.01, res: &rv };
        let err = linear::forward(&mut c, &xv, &no_bias, &yv, &epi).unwrap_err();
        assert!(err.to_string().contains("binding 2 covers"), "{path:?}: {err}");
        assert_eq!(c.num_dispatches(), 0, "{path:?}");
    }
}

/// The factorised first layer with its leaky ReLU in the gather-add's epilogue, against f64
/// on ragged batches (n = 2..8) and widths that are not multiples of 4, both representations,
/// and bitwise equal to the gather-add followed by the element-wise pass.
#[test]
fn fused_pair_embed_activation_matches_f64_on_ragged_batches() {
    use tgraph::ops::pair_embed;
    use tgraph::ops::pair_gather::{self, PairIndex, PairMode};
    let e = engine();
    let mut r = rng(31);
    let layouts = [
        BatchLayout::new(&[0, 2, 5, 9, 14, 20, 27, 35], 35).unwrap(),
        BatchLayout::new(&[0, 8, 10], 10).unwrap(),
    ];
    for layout in &layouts {
        for mode in [PairMode::PairT, PairMode::RelativeT] {
            for (d, h) in [(5, 7), (3, 13), (8, 6), (4, 8)] {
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
                    tgraph::ops::activation::leaky_relu(
                        &mut c,
                        e0.len(),
                        slope,
                        &e0.binding(),
                        &e1.binding(),
                    )
                    .unwrap();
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
/// block2.3). On every dense-layer path the fused step records fewer dispatches: at least two fewer on the CPU paths, whose dW packs its blocks first, and at
/// least one on the portable path, whose dW is one dispatch.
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
