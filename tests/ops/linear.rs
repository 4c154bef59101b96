//! The dense layers (`linear`): the forward, dX and dW + db against f64 on every dense-layer
//! path and kernel tier (the tiers bitwise equal), strided and offset views, products without
//! a bias; the backward against finite differences; the fused epilogues (leaky ReLU, dual
//! output, the derivative in dX, residual add + activation) against f64 and bitwise equal to
//! the separate passes, and their refusals; the portable path's kernels — the workgroup-tiled
//! ones (256 and 128 invocations), split-K, the parallel bias gradient (`col_sum`) and the
//! strided fallback — whole and in row chunks, vec4 loads against scalar ones bit for bit, and
//! the variant each adapter's limits pick; the PyTorch fixtures (`nn.Linear`, plain and with the
//! leaky ReLU epilogue).
use super::check_op_fixture;
use super::common::*;
use tgraph::gpu::{EngineOptions, KernelOverrides, KernelTier, LinearPath};
use tgraph::ops::linear::{self, PortableGemm};
use tgraph::GradOut;
use tgraph::Tensor;
use tgraph::{Linear, TensorView};

// ---- every dense-layer path and tier ---------------------------------------------------

const SHAPES: &[(usize, usize, usize)] =
    &[(1, 1, 1), (3, 5, 17), (17, 129, 5), (129, 3, 33), (5, 17, 3), (64, 64, 64), (33, 4, 8)];

/// The buffers of one dense layer's forward and backward.
struct LayerViews {
    x: TensorView,
    dy: TensorView,
    y: TensorView,
    dx: TensorView,
}

/// Records a layer's forward, dX (accumulating into `dx` if asked) and dW + db, as a
/// training step does (`layer`: the views on the values and on the gradients).
fn record_layer(
    c: &mut tgraph::gpu::Commands,
    v: &LayerViews,
    layer: &tgraph::Param<Linear>,
    accumulate_dx: bool,
) {
    linear::forward(c, &v.x, &layer.values, &v.y, &linear::Epilogue::None).unwrap();
    let dx = if accumulate_dx { GradOut::accumulate(v.dx.clone()) } else { GradOut::write(v.dx.clone()) };
    linear::backward_input(c, &v.dy, &layer.values, &dx).unwrap();
    linear::backward_weight(c, &v.dy, &v.x, &layer.grads).unwrap();
}

#[test]
fn linear_forward_and_backward_match_cpu() {
    let e = engine();
    let mut r = rng(1);
    for &(rows, inp, out) in SHAPES {
        let (x32, x) = rand_vec(&mut r, rows * inp);
        let (w32, w) = rand_vec(&mut r, out * inp);
        let (b32, b) = rand_vec(&mut r, out);
        let (dy32, dy) = rand_vec(&mut r, rows * out);
        // Parameters live in one flat buffer, as in the head: [pad | W | b].
        let pad = 3;
        let mut flat = vec![0.5f32; pad];
        flat.extend(&w32);
        flat.extend(&b32);
        let params = e.upload(&flat).unwrap();
        let b_off = pad + out * inp;
        let xt = Tensor::from_host(e, &x32, rows, inp).unwrap();
        let dyt = Tensor::from_host(e, &dy32, rows, out).unwrap();
        let y = Tensor::empty(e, rows, out).unwrap();
        let dx = Tensor::empty(e, rows, inp).unwrap();
        // Gradient buffer pre-filled with 1s: backward_weight accumulates.
        let grads = e.upload(&vec![1.0f32; flat.len()]).unwrap();
        let mut c = e.commands("test");
        let views = LayerViews { x: xt.view(), dy: dyt.view(), y: y.view(), dx: dx.view() };
        let on = |buf| Linear::row_major(buf, pad, [out, inp], Some(b_off));
        let layer = tgraph::Param { values: on(&params), grads: on(&grads) };
        record_layer(&mut c, &views, &layer, false);
        c.submit().unwrap();
        let shape = format!("rows {rows} in {inp} out {out}");
        assert_close(
            &format!("forward {shape}"),
            &y.to_host(e).unwrap(),
            &linear::cpu::forward(&x, &w, &b, rows, inp, out),
            1e-5,
        );
        assert_close(
            &format!("dx {shape}"),
            &dx.to_host(e).unwrap(),
            &linear::cpu::backward_input(&dy, &w, rows, inp, out),
            1e-5,
        );
        let (dw, db) = linear::cpu::backward_weight(&dy, &x, rows, inp, out);
        let g = e.read_f32(&grads, 0, flat.len()).unwrap();
        assert!(g[..pad].iter().all(|&v| v == 1.0), "padding before W was touched");
        let dw1: Vec<f64> = dw.iter().map(|v| v + 1.0).collect();
        let db1: Vec<f64> = db.iter().map(|v| v + 1.0).collect();
        assert_close(&format!("dw {shape}"), &g[pad..b_off], &dw1, 1e-5);
        assert_close(&format!("db {shape}"), &g[b_off..], &db1, 1e-5);
    }
}

/// Every dense-layer path and tier against the CPU, on aligned shapes (where the CPU kernels
/// run), awkward ones (where they fall back), and the strided halves of the factorised
/// first layer; and the two tiers of each CPU path bitwise equal.
#[test]
fn linear_paths_and_tiers_match_cpu_and_each_other() {
    use tgraph::gpu::{EngineOptions, KernelTier, LinearPath};
    let shapes: &[(usize, usize, usize)] =
        &[(1, 4, 4), (12, 8, 16), (70, 132, 68), (129, 256, 64), (33, 4, 8), (5, 17, 3), (200, 40, 12)];
    let mut r = rng(7);
    let data: Vec<_> = shapes
        .iter()
        .map(|&(rows, inp, out)| {
            (
                rand_vec(&mut r, rows * inp),
                rand_vec(&mut r, out * 2 * inp),
                rand_vec(&mut r, out),
                rand_vec(&mut r, rows * out),
            )
        })
        .collect();
    for path in [LinearPath::Portable, LinearPath::CpuSubgroup, LinearPath::CpuNoSubgroup] {
        let mut tiers = Vec::new();
        for tier in [KernelTier::Quick, KernelTier::Best] {
            quiet_display_probe();
            let e = tgraph::Engine::with_options(EngineOptions {
                linear: Some(path),
                tier: Some(tier),
                ..Default::default()
            })
            .unwrap();
            let mut outputs = Vec::new();
            for (&(rows, inp, out), ((x32, x), (w32, w2), (b32, b), (dy32, dy))) in shapes.iter().zip(&data) {
                // W is the second half of a [out, 2·inp] matrix (the factorised layer's W_b):
                // row stride 2·inp, offset inp. Y and dX are written into the second half
                // of twice-as-wide outputs.
                let w: Vec<f64> =
                    (0..out).flat_map(|o| w2[o * 2 * inp + inp..(o + 1) * 2 * inp].to_vec()).collect();
                let mut flat = w32.clone();
                flat.extend(b32);
                let params = e.upload(&flat).unwrap();
                let b_off = out * 2 * inp;
                let xt = Tensor::from_host(&e, x32, rows, inp).unwrap();
                let dyt = Tensor::from_host(&e, dy32, rows, out).unwrap();
                let y = Tensor::from_host(&e, &vec![7.0; rows * 2 * out], rows, 2 * out).unwrap();
                let dx = Tensor::from_host(&e, &vec![7.0; rows * 2 * inp], rows, 2 * inp).unwrap();
                let grads = e.upload(&vec![1.0f32; flat.len()]).unwrap();
                let mut c = e.commands("test");
                let views = LayerViews {
                    x: xt.view(),
                    dy: dyt.view(),
                    y: y.view().columns(out, out),
                    dx: dx.view().columns(inp, inp),
                };
                // W_b: the second half of each row of the [out, 2·inp] matrix.
                let on = |buf| Linear {
                    weight: TensorView::row_major(buf, 0, out, 2 * inp).columns(inp, inp),
                    bias: Some(TensorView::vector(buf, b_off, out)),
                };
                let layer = tgraph::Param { values: on(&params), grads: on(&grads) };
                record_layer(&mut c, &views, &layer, true);
                c.submit().unwrap();
                let what = format!("{path:?} {tier:?} rows {rows} in {inp} out {out}");
                let yh = y.to_host(&e).unwrap();
                let dxh = dx.to_host(&e).unwrap();
                let g = e.read_f32(&grads, 0, flat.len()).unwrap();
                let half = |v: &[f32], width: usize| -> Vec<f32> {
                    (0..rows).flat_map(|m| v[m * 2 * width + width..(m + 1) * 2 * width].to_vec()).collect()
                };
                assert!(
                    (0..rows).all(|m| yh[m * 2 * out..m * 2 * out + out].iter().all(|&v| v == 7.0)),
                    "{what}: wrote outside Y's view"
                );
                assert_close(
                    &format!("{what}: forward"),
                    &half(&yh, out),
                    &linear::cpu::forward(x, &w, b, rows, inp, out),
                    1e-5,
                );
                let want_dx: Vec<f64> =
                    linear::cpu::backward_input(dy, &w, rows, inp, out).iter().map(|v| v + 7.0).collect();
                assert_close(&format!("{what}: dX (accumulated)"), &half(&dxh, inp), &want_dx, 1e-5);
                let (dw, db) = linear::cpu::backward_weight(dy, x, rows, inp, out);
                let got_dw: Vec<f32> =
                    (0..out).flat_map(|o| g[o * 2 * inp + inp..(o + 1) * 2 * inp].to_vec()).collect();
                assert!(
                    (0..out).all(|o| g[o * 2 * inp..o * 2 * inp + inp].iter().all(|&v| v == 1.0)),
                    "{what}: wrote outside dW's view"
                );
                assert_close(
                    &format!("{what}: dW"),
                    &got_dw,
                    &dw.iter().map(|v| v + 1.0).collect::<Vec<_>>(),
                    1e-5,
                );
                assert_close(
                    &format!("{what}: db"),
                    &g[b_off..],
                    &db.iter().map(|v| v + 1.0).collect::<Vec<_>>(),
                    1e-5,
                );
                outputs.push((yh, dxh, g));
            }
            tiers.push(outputs);
        }
        if path != LinearPath::Portable {
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            for (k, (q, b)) in tiers[0].iter().zip(&tiers[1]).enumerate() {
                assert_eq!(bits(&q.0), bits(&b.0), "{path:?} shape #{k}: quick and best forward differ");
                assert_eq!(bits(&q.1), bits(&b.1), "{path:?} shape #{k}: quick and best dX differ");
                assert_eq!(bits(&q.2), bits(&b.2), "{path:?} shape #{k}: quick and best dW differ");
            }
        }
    }
}

/// A product in the forward's shape with no bias (the fused pair embedding's per-camera
/// projections) adds nothing, on every dense-layer path.
#[test]
fn forward_shaped_products_without_a_bias_add_none() {
    use tgraph::gpu::{EngineOptions, KernelTier, LinearPath};
    let (rows, inp, out) = (6, 8, 12);
    let mut r = rng(12);
    let (x32, x) = rand_vec(&mut r, rows * inp);
    let (w32, w) = rand_vec(&mut r, out * inp);
    for path in [LinearPath::Portable, LinearPath::CpuSubgroup, LinearPath::CpuNoSubgroup] {
        let e = tgraph::Engine::with_options(EngineOptions {
            linear: Some(path),
            tier: Some(KernelTier::Quick),
            ..Default::default()
        })
        .unwrap();
        // W first in the buffer, so that a stray bias read would add its first row.
        let wb = e.upload(&w32).unwrap();
        let xt = Tensor::from_host(&e, &x32, rows, inp).unwrap();
        let y = Tensor::empty(&e, rows, out).unwrap();
        let mut c = e.commands("test");
        let wt = TensorView::row_major(&wb, 0, out, inp).t();
        linear::gemm(&mut c, &xt.view(), &wt, &y.view(), None, false).unwrap();
        c.submit().unwrap();
        let want = linear::cpu::forward(&x, &w, &vec![0.0; out], rows, inp, out);
        assert_close(&format!("{path:?}: X Wᵀ"), &y.to_host(&e).unwrap(), &want, 1e-5);
    }
}

#[test]
fn linear_backward_matches_finite_differences() {
    let mut r = rng(10);
    let (rows, inp, out) = (4, 5, 3);
    let (x, w, b, u) =
        (randv(&mut r, rows * inp), randv(&mut r, out * inp), randv(&mut r, out), randv(&mut r, rows * out));
    // L = Σ u ⊙ (x Wᵀ + b), so dL/dy = u.
    let dx = linear::cpu::backward_input(&u, &w, rows, inp, out);
    let (dw, db) = linear::cpu::backward_weight(&u, &x, rows, inp, out);
    assert_grad("dx", &dx, &numeric_grad(&|x| dot(&u, &linear::cpu::forward(x, &w, &b, rows, inp, out)), &x));
    assert_grad("dw", &dw, &numeric_grad(&|w| dot(&u, &linear::cpu::forward(&x, w, &b, rows, inp, out)), &w));
    assert_grad("db", &db, &numeric_grad(&|b| dot(&u, &linear::cpu::forward(&x, &w, b, rows, inp, out)), &b));
}

// ---- fused epilogues --------------------------------------------------------------------

/// `[pad | W | b]` on the GPU, as in the head's flat parameter buffer (vec4-aligned): the
/// layer's views.
fn padded_params(e: &tgraph::Engine, w32: &[f32], b32: &[f32], out: usize, inp: usize) -> Linear {
    let pad = 4;
    let mut flat = vec![0.5f32; pad];
    flat.extend(w32);
    flat.extend(b32);
    Linear::row_major(&e.upload(&flat).unwrap(), pad, [out, inp], Some(pad + out * inp))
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
                tgraph::ops::activation::add(&mut c, &rt.view(), &z.view(), &sum.view()).unwrap();
                tgraph::ops::activation::leaky_relu(&mut c, slope, &sum.view(), &act.view()).unwrap();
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

// ---- the portable path's kernels ------------------------------------------------------

fn portable_engine() -> tgraph::Engine {
    quiet_display_probe();
    tgraph::Engine::with_options(EngineOptions { linear: Some(LinearPath::Portable), ..Default::default() })
        .unwrap()
}

/// (variant, forced split-K slices): every tiled variant unsplit, split, and by the rule, and
/// the strided fallback.
const VARIANTS: &[(PortableGemm, Option<usize>)] = &[
    (PortableGemm::Tiled256, Some(1)),
    (PortableGemm::Tiled256, Some(3)),
    (PortableGemm::Tiled256, None),
    (PortableGemm::Tiled128, Some(1)),
    (PortableGemm::Tiled128, Some(2)),
    (PortableGemm::Strided, None),
];

/// One layer's forward, dX (accumulated) and dW + db (accumulated), recorded for `rows` rows
/// starting at row `r0` of the views; W is the second half of a `[out, 2·inp]` matrix, Y and dX
/// the second halves of twice-as-wide outputs.
struct Layer {
    rows: usize,
    inp: usize,
    out: usize,
    x: (Vec<f32>, Vec<f64>),
    w2: (Vec<f32>, Vec<f64>),
    b: (Vec<f32>, Vec<f64>),
    dy: (Vec<f32>, Vec<f64>),
}

struct Outputs {
    y: Vec<f32>,
    dx: Vec<f32>,
    grads: Vec<f32>,
    labels: Vec<String>,
}

impl Outputs {
    /// The forward, dX and dW + db of both runs are the same bits.
    fn assert_same_bits(&self, other: &Outputs, what: &str) {
        assert!(bits(&self.y) == bits(&other.y), "{what}: the forward differs");
        assert!(bits(&self.dx) == bits(&other.dx), "{what}: dX differs");
        assert!(bits(&self.grads) == bits(&other.grads), "{what}: dW or db differs");
    }
}

impl Layer {
    fn new(r: &mut rand_chacha::ChaCha8Rng, rows: usize, inp: usize, out: usize) -> Layer {
        Layer {
            rows,
            inp,
            out,
            x: rand_vec(r, rows * inp),
            w2: rand_vec(r, out * 2 * inp),
            b: rand_vec(r, out),
            dy: rand_vec(r, rows * out),
        }
    }

    /// W (the second half of w2) in f64.
    fn w(&self) -> Vec<f64> {
        let (inp, out) = (self.inp, self.out);
        (0..out).flat_map(|o| self.w2.1[o * 2 * inp + inp..(o + 1) * 2 * inp].to_vec()).collect()
    }

    /// Runs the layer over row chunks `[0, split)`, `[split, rows)` (one chunk when `split`
    /// is `rows`); the bias is at an odd offset (after one pad value).
    fn run(&self, e: &tgraph::Engine, split: usize) -> Outputs {
        let (rows, inp, out) = (self.rows, self.inp, self.out);
        // Every input is followed by NaNs: a load past K that reached them (unguarded) would
        // poison its sums even where the other operand's guard reads 0 (0 · NaN = NaN).
        let nan_tail = |v: &[f32]| -> Vec<f32> { v.iter().copied().chain([f32::NAN; 64]).collect() };
        let mut flat = self.w2.0.clone();
        flat.push(0.25);
        flat.extend(&self.b.0);
        let params = e.upload(&nan_tail(&flat)).unwrap();
        let b_off = out * 2 * inp + 1;
        // W: the second half of each row of the [out, 2·inp] matrix.
        let on = |buf| Linear {
            weight: TensorView::row_major(&buf, 0, out, 2 * inp).columns(inp, inp),
            bias: Some(TensorView::vector(&buf, b_off, out)),
        };
        let layer = on(params);
        let (xb, dyb) = (e.upload(&nan_tail(&self.x.0)).unwrap(), e.upload(&nan_tail(&self.dy.0)).unwrap());
        let y = Tensor::from_host(e, &vec![7.0; rows * 2 * out], rows, 2 * out).unwrap();
        let dx = Tensor::from_host(e, &vec![7.0; rows * 2 * inp], rows, 2 * inp).unwrap();
        let grads = e.upload(&vec![1.0f32; flat.len()]).unwrap();
        let grad = on(grads.clone());
        let mut c = e.commands("test");
        for (r0, n) in [(0, split), (split, rows - split)] {
            if n == 0 {
                continue;
            }
            let xv = TensorView::row_major(&xb, r0 * inp, n, inp);
            let dyv = TensorView::row_major(&dyb, r0 * out, n, out);
            let yv = TensorView::row_major(y.buffer(), r0 * 2 * out, n, 2 * out).columns(out, out);
            let dxv = TensorView::row_major(dx.buffer(), r0 * 2 * inp, n, 2 * inp).columns(inp, inp);
            linear::forward(&mut c, &xv, &layer, &yv, &linear::Epilogue::None).unwrap();
            linear::backward_input(&mut c, &dyv, &layer, &GradOut::accumulate(dxv)).unwrap();
            linear::backward_weight(&mut c, &dyv, &xv, &grad).unwrap();
        }
        let labels = c.dispatch_labels().iter().map(|s| s.to_string()).collect();
        c.submit().unwrap();
        Outputs {
            y: y.to_host(e).unwrap(),
            dx: dx.to_host(e).unwrap(),
            grads: e.read_f32(&grads, 0, flat.len()).unwrap(),
            labels,
        }
    }

    fn check(&self, what: &str, o: &Outputs) {
        let (rows, inp, out) = (self.rows, self.inp, self.out);
        let (x, w, b, dy) = (&self.x.1, self.w(), &self.b.1, &self.dy.1);
        let half = |v: &[f32], width: usize| -> Vec<f32> {
            (0..rows).flat_map(|m| v[m * 2 * width + width..(m + 1) * 2 * width].to_vec()).collect()
        };
        let untouched = |v: &[f32], width: usize| {
            (0..rows).all(|m| v[m * 2 * width..m * 2 * width + width].iter().all(|&x| x == 7.0))
        };
        assert!(untouched(&o.y, out) && untouched(&o.dx, inp), "{what}: wrote outside Y's or dX's view");
        assert_close(
            &format!("{what}: forward"),
            &half(&o.y, out),
            &linear::cpu::forward(x, &w, b, rows, inp, out),
            1e-5,
        );
        let want_dx: Vec<f64> =
            linear::cpu::backward_input(dy, &w, rows, inp, out).iter().map(|v| v + 7.0).collect();
        assert_close(&format!("{what}: dX"), &half(&o.dx, inp), &want_dx, 1e-5);
        let (dw, db) = linear::cpu::backward_weight(dy, x, rows, inp, out);
        let g = &o.grads;
        assert!(
            (0..out).all(|k| g[k * 2 * inp..k * 2 * inp + inp].iter().all(|&v| v == 1.0))
                && g[out * 2 * inp] == 1.0,
            "{what}: wrote outside dW's or db's view"
        );
        let got_dw: Vec<f32> =
            (0..out).flat_map(|k| g[k * 2 * inp + inp..(k + 1) * 2 * inp].to_vec()).collect();
        assert_close(&format!("{what}: dW"), &got_dw, &dw.iter().map(|v| v + 1.0).collect::<Vec<_>>(), 1e-5);
        let got_db = &g[out * 2 * inp + 1..];
        assert_close(&format!("{what}: db"), got_db, &db.iter().map(|v| v + 1.0).collect::<Vec<_>>(), 1e-5);
    }
}

#[test]
fn every_portable_variant_matches_f64_whole_and_in_row_chunks() {
    let e = portable_engine();
    // M, N, K of 1, 3, 5, 17, 129…: partial tiles, K not a multiple of the K-step, widths and
    // offsets not multiples of 4; (40, 600, 70) splits K by the rule.
    let shapes: &[(usize, usize, usize)] = &[
        (1, 1, 5),
        (3, 5, 17),
        (17, 129, 5),
        (129, 3, 33),
        (5, 17, 129),
        (64, 64, 64),
        (70, 33, 67),
        (40, 600, 70),
    ];
    let mut r = rng(41);
    for &(rows, inp, out) in shapes {
        let layer = Layer::new(&mut r, rows, inp, out);
        for &(kernel, splits) in VARIANTS {
            {
                let e = e.with_overrides(KernelOverrides {
                    portable_gemm: Some(kernel),
                    splits,
                    ..Default::default()
                });
                let what = format!("{kernel:?} splits {splits:?} rows {rows} in {inp} out {out}");
                let whole = layer.run(&e, rows);
                layer.check(&format!("{what} whole"), &whole);
                let chunked = layer.run(&e, rows / 3 + 1);
                layer.check(&format!("{what} in row chunks"), &chunked);
                // The forward and dX of a row do not depend on its chunk where the slices are
                // fixed.
                if splits.is_some() {
                    assert!(
                        bits(&whole.y) == bits(&chunked.y),
                        "{what}: a row's forward depends on its chunk"
                    );
                    assert!(bits(&whole.dx) == bits(&chunked.dx), "{what}: a row's dX depends on its chunk");
                }
                // The variant asked for is the one that ran, split where asked (the forward's
                // K is inp; a K of at most one K-step is never split); more than 4 columns
                // take the tiles.
                if out > 4 {
                    let l = &whole.labels;
                    let family = match kernel {
                        PortableGemm::Tiled256 => "linear_tiled",
                        PortableGemm::Tiled128 => "linear_tiled128",
                        PortableGemm::Strided => "linear",
                    };
                    // The forward's views are vec4-aligned where inp is a multiple of 4.
                    let family = match (kernel, inp % 4) {
                        (PortableGemm::Strided, _) => "linear::gemm".to_string(),
                        (_, 0) => format!("{family}_vec4::tiled_fwd"),
                        _ => format!("{family}::tiled_fwd"),
                    };
                    assert_eq!(l[0], family, "{what}: ran {l:?}");
                    let split = l[1] == "linear::split_sum";
                    let want = match splits {
                        _ if kernel == PortableGemm::Strided => false,
                        Some(s) => s > 1 && inp > 16,
                        None => inp == 600,
                    };
                    assert_eq!(split, want, "{what}: the forward split {split}: {l:?}");
                }
            }
        }
    }
}

/// The family that ran each tiled entry point (`tiled_fwd`, `tiled_dx`, `tiled_dw`) in
/// `labels`, or "" where none did.
fn tiled_families(labels: &[String]) -> [String; 3] {
    ["tiled_fwd", "tiled_dx", "tiled_dw"].map(|entry| {
        let mut ran = labels.iter().filter_map(|l| l.strip_suffix(&format!("::{entry}")));
        let first = ran.next().unwrap_or("").to_string();
        assert!(ran.all(|f| f == first), "{entry} ran on two families: {labels:?}");
        first
    })
}

/// vec4 global loads change no bit: every tiled variant, split and unsplit, on aligned and
/// ragged shapes (partial tiles, K past the last whole K-step, odd row counts) gives the same
/// forward, dX, dW and db with the vec4 modules as with the scalar ones, for each layout
/// (forward, dX, dW) — and each runs the vec4 module exactly where its views allow it.
#[test]
fn vec4_loads_equal_scalar_loads_bitwise_on_every_layout() {
    let e = portable_engine();
    let mut r = rng(45);
    // (rows, inp, out): every layout aligned (inp and out multiples of 4); the forward alone
    // (out odd: dX's K and dW's M are out).
    let shapes: &[(usize, usize, usize, [bool; 3])] = &[
        (64, 64, 64, [true; 3]),
        (37, 132, 68, [true; 3]),
        (5, 20, 8, [true; 3]),
        (129, 36, 300, [true; 3]),
        (40, 600, 70, [true, false, false]),
        (33, 516, 5, [true, false, false]),
    ];
    for &(rows, inp, out, vec4) in shapes {
        let layer = Layer::new(&mut r, rows, inp, out);
        for &(kernel, splits) in VARIANTS.iter().filter(|v| v.0 != PortableGemm::Strided) {
            {
                let e = e.with_overrides(KernelOverrides {
                    portable_gemm: Some(kernel),
                    splits,
                    ..Default::default()
                });
                let what = format!("{kernel:?} splits {splits:?} rows {rows} in {inp} out {out}");
                let scalar_family =
                    if kernel == PortableGemm::Tiled256 { "linear_tiled" } else { "linear_tiled128" };
                let want =
                    vec4.map(|v| if v { format!("{scalar_family}_vec4") } else { scalar_family.to_string() });
                for split in [rows, rows / 3 + 1] {
                    let fast = layer.run(&e, split);
                    let slow = layer.run(
                        &e.with_overrides(KernelOverrides { scalar_loads: true, ..e.overrides() }),
                        split,
                    );
                    let what = format!("{what} chunk {split}");
                    layer.check(&what, &fast);
                    assert_eq!(tiled_families(&fast.labels), want, "{what}: {:?}", fast.labels);
                    assert_eq!(
                        tiled_families(&slow.labels),
                        [(); 3].map(|_| scalar_family.to_string()),
                        "{what}: with scalar loads forced: {:?}",
                        slow.labels
                    );
                    fast.assert_same_bits(&slow, &format!("{what}: vec4 against scalar loads"));
                }
            }
        }
    }
}

/// Split-K adds its slices in a fixed order: the same bits run after run, and the rule splits
/// the long-K shapes it is for.
#[test]
fn split_k_is_bitwise_deterministic_run_to_run() {
    let e = portable_engine();
    let mut r = rng(42);
    for &(rows, inp, out) in &[(40, 1100, 70), (9, 2096, 130), (33, 517, 5)] {
        let layer = Layer::new(&mut r, rows, inp, out);
        for kernel in [PortableGemm::Tiled256, PortableGemm::Tiled128] {
            {
                let e = e.with_overrides(KernelOverrides {
                    portable_gemm: Some(kernel),
                    splits: None,
                    ..Default::default()
                });
                let what = format!("{kernel:?} rows {rows} in {inp} out {out}");
                let a = layer.run(&e, rows);
                layer.check(&what, &a);
                assert!(
                    a.labels.iter().any(|l| l == "linear::split_sum"),
                    "{what}: no split: {:?}",
                    a.labels
                );
                for _ in 0..2 {
                    let b = layer.run(&e, rows);
                    a.assert_same_bits(&b, &format!("{what}: between runs"));
                }
            }
        }
    }
}

/// The parallel bias gradient (row chunks summed, then the chunks in order) against f64, fresh
/// and accumulated, and the same bits run to run.
#[test]
fn the_parallel_bias_gradient_matches_f64() {
    let e = portable_engine();
    let mut r = rng(43);
    // Up to 256 rows the serial walk, beyond it chunks of 32 (the last one partial).
    for &(rows, cols) in &[(1usize, 1usize), (33, 3), (257, 67), (1232, 176), (300, 300)] {
        // 40 rows more than summed: a chunk that reads past the last row reads numbers.
        let (src32, src) = rand_vec(&mut r, (rows + 40) * (cols + 2));
        let t = e.upload(&src32).unwrap();
        // Rows of `cols` values at stride cols + 2, from element 1.
        let v = TensorView::row_major(&t, 1, rows, cols + 2).columns(0, cols);
        let want: Vec<f64> =
            (0..cols).map(|j| (0..rows).map(|m| src[1 + m * (cols + 2) + j]).sum()).collect();
        let mut got = Vec::new();
        for accumulate in [false, true, false] {
            let dst = e.upload(&vec![2.0f32; cols + 3]).unwrap();
            let mut c = e.commands("test");
            let out = TensorView::vector(&dst, 3, cols);
            let out = if accumulate { GradOut::accumulate(out) } else { GradOut::write(out) };
            linear::col_sum(&mut c, &v, &out).unwrap();
            c.submit().unwrap();
            let out = e.read_f32(&dst, 0, cols + 3).unwrap();
            assert!(out[..3] == [2.0; 3], "rows {rows} cols {cols}: wrote before the output");
            let add = if accumulate { 2.0 } else { 0.0 };
            let w: Vec<f64> = want.iter().map(|v| v + add).collect();
            assert_close(&format!("rows {rows} cols {cols} accumulate {accumulate}"), &out[3..], &w, 1e-5);
            got.push(bits(&out));
        }
        assert!(got[0] == got[2], "rows {rows} cols {cols}: the bias gradient differs between runs");
    }
}

/// Fused epilogues on every tiled variant, split and unsplit: the fused forward + activation
/// equals the forward followed by the element-wise pass bitwise, and so does the fused
/// derivative (plus a residual's gradient) the separate passes.
#[test]
fn fused_epilogues_equal_the_separate_passes_on_every_variant() {
    use tgraph::ops::activation;
    let e = portable_engine();
    let mut r = rng(44);
    let (rows, inp, out) = (37, 530, 70);
    let (x32, _) = rand_vec(&mut r, rows * inp);
    let (w32, _) = rand_vec(&mut r, out * inp);
    let (b32, _) = rand_vec(&mut r, out);
    let (dy32, _) = rand_vec(&mut r, rows * out);
    let (g32, _) = rand_vec(&mut r, rows * inp);
    let (res32, _) = rand_vec(&mut r, rows * inp);
    let mut flat = w32.clone();
    flat.extend(&b32);
    let layer = Linear::row_major(&e.upload(&flat).unwrap(), 0, [out, inp], Some(out * inp));
    let slope = 0.01;
    for &(kernel, splits) in VARIANTS {
        {
            let e = e.with_overrides(KernelOverrides {
                portable_gemm: Some(kernel),
                splits,
                ..Default::default()
            });
            let xt = Tensor::from_host(&e, &x32, rows, inp).unwrap();
            let dyt = Tensor::from_host(&e, &dy32, rows, out).unwrap();
            let gt = Tensor::from_host(&e, &g32, rows, inp).unwrap();
            let rt = Tensor::from_host(&e, &res32, rows, inp).unwrap();
            let [y, z, za, h, a] = [(); 5].map(|_| Tensor::empty(&e, rows, out).unwrap());
            let [dz, dx, dxa, dh] = [(); 4].map(|_| Tensor::empty(&e, rows, inp).unwrap());
            let mut c = e.commands("test");
            let xv = xt.view();
            linear::forward(&mut c, &xv, &layer, &y.view(), &linear::Epilogue::LeakyRelu(slope)).unwrap();
            let dual = linear::Epilogue::DualLeakyRelu { slope, act: &a.view() };
            linear::forward(&mut c, &xv, &layer, &h.view(), &dual).unwrap();
            linear::forward(&mut c, &xv, &layer, &z.view(), &linear::Epilogue::None).unwrap();
            activation::leaky_relu(&mut c, slope, &z.view(), &za.view()).unwrap();
            let (dyv, gv, resv) = (dyt.view(), gt.view(), rt.view());
            let grad = linear::ActGrad { slope, gate: &gv, res: None };
            linear::backward_input_act(&mut c, &dyv, &layer, &dz.view(), &grad).unwrap();
            let grad = linear::ActGrad { slope, gate: &gv, res: Some(&resv) };
            linear::backward_input_act(&mut c, &dyv, &layer, &dh.view(), &grad).unwrap();
            linear::backward_input(&mut c, &dyv, &layer, &GradOut::write(dx.view())).unwrap();
            activation::leaky_relu_backward(
                &mut c,
                slope,
                &gt.view(),
                &dx.view(),
                &GradOut::write(dxa.view()),
            )
            .unwrap();
            c.submit().unwrap();
            let what = format!("{kernel:?} splits {splits:?}");
            let host = |t: &Tensor| t.to_host(&e).unwrap();
            assert!(bits(&host(&y)) == bits(&host(&za)), "{what}: fused forward ≠ forward + activation");
            assert!(bits(&host(&h)) == bits(&host(&z)), "{what}: dual output ≠ forward");
            assert!(bits(&host(&a)) == bits(&host(&za)), "{what}: dual activation ≠ forward + activation");
            assert!(bits(&host(&dz)) == bits(&host(&dxa)), "{what}: fused derivative ≠ dX + derivative");
            let sum: Vec<f32> = host(&dxa).iter().zip(&res32).map(|(d, r)| d + r).collect();
            assert!(bits(&host(&dh)) == bits(&sum), "{what}: fused derivative + residual ≠ the separate add");
        }
    }
}

/// The variant follows the adapter's limits: WebGPU's defaults take the 256-invocation tiles,
/// GLES 3.1's minimum (128) the 128-invocation ones, less the strided kernel; the tiles'
/// workgroup memory and sizes are what the shaders declare and fit the defaults.
#[test]
fn the_variant_follows_the_limits_and_fits_them() {
    let pick = |l: &wgpu::Limits| {
        PortableGemm::for_limits(
            l.max_compute_invocations_per_workgroup,
            l.max_compute_workgroup_storage_size,
        )
    };
    assert_eq!(pick(&wgpu::Limits::default()), PortableGemm::Tiled256);
    let gles =
        wgpu::Limits { max_compute_invocations_per_workgroup: 128, ..wgpu::Limits::downlevel_defaults() };
    assert_eq!(pick(&gles), PortableGemm::Tiled128);
    assert_eq!(PortableGemm::for_limits(64, 16384), PortableGemm::Strided);
    assert_eq!(PortableGemm::for_limits(1024, 4096), PortableGemm::Strided);
    let defaults = wgpu::Limits::default();
    for (fam, invocations) in [
        ("linear_tiled", 256u32),
        ("linear_tiled128", 128),
        ("linear_tiled_vec4", 256),
        ("linear_tiled128_vec4", 128),
    ] {
        let fam = tgraph::internals::family(fam).unwrap();
        let module = naga::front::wgsl::parse_str(fam.source).unwrap();
        let layouter = {
            let mut l = naga::proc::Layouter::default();
            l.update(module.to_ctx()).unwrap();
            l
        };
        let bytes: u32 = module
            .global_variables
            .iter()
            .filter(|(_, v)| v.space == naga::AddressSpace::WorkGroup)
            .map(|(_, v)| layouter[v.ty].size)
            .sum();
        assert_eq!(bytes, linear::TILED_WORKGROUP_BYTES, "{}: workgroup memory", fam.name);
        assert!(bytes <= defaults.max_compute_workgroup_storage_size, "{}: {bytes} bytes", fam.name);
        let storage = fam.layout.iter().filter(|b| **b != tgraph::internals::Bind::Uniform).count() as u32;
        assert!(
            storage <= defaults.max_storage_buffers_per_shader_stage,
            "{}: {storage} storage bindings",
            fam.name
        );
        for ep in &module.entry_points {
            let size = ep.workgroup_size;
            assert_eq!(size.iter().product::<u32>(), invocations, "{}::{}: {size:?}", fam.name, ep.name);
        }
    }
}

// ---- PyTorch fixtures -------------------------------------------------------------------

/// `nn.Linear` (and `F.leaky_relu` after it) from `make_op_fixtures.py`: the forward with its
/// epilogue, dX and dW + db of `L = Σ u ⊙ y` on the engine's default path. With the epilogue,
/// the gradient at the pre-activation is the leaky ReLU's backward on the plain forward's
/// output, then dX and dW + db of the plain layer.
#[test]
fn linear_matches_pytorch_fixtures() {
    for name in ["linear_r17_i13_o7", "linear_r33_i40_o24_lrelu"] {
        check_op_fixture(name);
    }
}
