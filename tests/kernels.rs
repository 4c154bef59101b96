//! Every kernel against an f64 CPU reference, on random inputs and awkward shapes.
mod common;
use common::*;
use tgraph::batch::BatchLayout;
use tgraph::ops::pair_gather::{self, PairIndex, PairMode};
use tgraph::ops::FAMILIES;
use tgraph::ops::{activation, adamw, decode_loss, l1_loss, linear};
use tgraph::Tensor;
use tgraph::{Linear, TensorView};

#[test]
fn every_shader_validates_with_naga() {
    for fam in FAMILIES {
        let module = naga::front::wgsl::parse_str(fam.source)
            .unwrap_or_else(|e| panic!("{}.wgsl: {}", fam.name, e.emit_to_string(fam.source)));
        naga::valid::Validator::new(naga::valid::ValidationFlags::all(), naga::valid::Capabilities::all())
            .validate(&module)
            .unwrap_or_else(|e| panic!("{}.wgsl: {e:?}", fam.name));
        assert!(!module.entry_points.is_empty(), "{} has no entry point", fam.name);
        // Families whose features the adapter lacks are validated, not compiled (the engine
        // never dispatches them there).
        if !engine().features().contains(fam.requires) {
            continue;
        }
        for ep in &module.entry_points {
            // Every entry point must compile into a pipeline on the test adapter.
            let name: &'static str = Box::leak(ep.name.clone().into_boxed_str());
            engine()
                .compile(tgraph::gpu::Kernel::new(fam, name))
                .unwrap_or_else(|e| panic!("{}::{}: {e}", fam.name, ep.name));
        }
    }
}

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
    linear::backward_input(c, &v.dy, &layer.values, &v.dx, accumulate_dx).unwrap();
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

#[test]
fn leaky_relu_and_adds_match_cpu() {
    let e = engine();
    let mut r = rng(2);
    for len in [1usize, 7, 256, 1000, 70_001] {
        let (mut x32, _) = rand_vec(&mut r, len);
        x32[0] = 0.0; // x = 0 takes the slope branch, as in PyTorch
        let x = to_f64(&x32);
        let (dy32, dy) = rand_vec(&mut r, len);
        let xt = Tensor::from_host(e, &x32, len, 1).unwrap();
        let dyt = Tensor::from_host(e, &dy32, len, 1).unwrap();
        let y = Tensor::empty(e, len, 1).unwrap();
        let dx = Tensor::from_host(e, &vec![2.0; len], len, 1).unwrap();
        let sum = Tensor::empty(e, len, 1).unwrap();
        let slope = 0.01f32;
        let mut c = e.commands("test");
        activation::leaky_relu(&mut c, len, slope, &xt.binding(), &y.binding()).unwrap();
        activation::leaky_relu_backward(
            &mut c,
            len,
            slope,
            &xt.binding(),
            &dyt.binding(),
            &dx.binding(),
            true,
        )
        .unwrap();
        activation::add(&mut c, len, &xt.binding(), &dyt.binding(), &sum.binding()).unwrap();
        c.submit().unwrap();
        let s = slope as f64;
        assert_close("leaky_relu", &y.to_host(e).unwrap(), &activation::cpu::leaky_relu(&x, s), 1e-7);
        let want: Vec<f64> =
            activation::cpu::leaky_relu_backward(&x, &dy, s).iter().map(|v| v + 2.0).collect();
        assert_close("leaky_relu_backward", &dx.to_host(e).unwrap(), &want, 1e-7);
        let want: Vec<f64> = x.iter().zip(&dy).map(|(a, b)| a + b).collect();
        assert_close("add", &sum.to_host(e).unwrap(), &want, 1e-7);
        if len == 1 {
            assert_eq!(dx.to_host(e).unwrap()[0], 2.0 + slope * dy32[0]);
        }
    }
}

fn layouts() -> Vec<BatchLayout> {
    vec![
        BatchLayout::new(&[0, 2], 2).unwrap(),
        BatchLayout::new(&[0, 3, 5, 9, 17], 17).unwrap(),
        BatchLayout::uniform(5, 8).unwrap(),
    ]
}

#[test]
fn pair_gather_and_scatter_match_cpu() {
    let e = engine();
    let mut r = rng(3);
    for layout in layouts() {
        for mode in [PairMode::RelativeT, PairMode::PairT, PairMode::Anchor] {
            let d = 5;
            let cams = layout.num_cameras();
            let ix = PairIndex::new(e, &layout, mode).unwrap();
            let rows = pair_gather::cpu::row_cameras(&layout, mode);
            assert_eq!(ix.rows, rows.len());
            let (f32s, f) = rand_vec(&mut r, cams * d);
            let (dx32, dx) = rand_vec(&mut r, rows.len() * 2 * d);
            let ft = Tensor::from_host(e, &f32s, cams, d).unwrap();
            let dxt = Tensor::from_host(e, &dx32, rows.len(), 2 * d).unwrap();
            let out = Tensor::empty(e, rows.len(), 2 * d).unwrap();
            let df = Tensor::empty(e, cams, d).unwrap();
            let mut c = e.commands("test");
            pair_gather::gather(&mut c, &ix, &ft.binding(), d, &out.binding()).unwrap();
            pair_gather::gather_backward(&mut c, &ix, &dxt.binding(), d, &df.binding()).unwrap();
            c.submit().unwrap();
            let what = format!("{mode:?} {:?}", layout.offsets());
            // A gather is exact.
            assert_close(
                &format!("gather {what}"),
                &out.to_host(e).unwrap(),
                &pair_gather::cpu::gather(&rows, &f, d),
                0.0,
            );
            assert_close(
                &format!("scatter {what}"),
                &df.to_host(e).unwrap(),
                &pair_gather::cpu::gather_backward(&rows, &dx, d, cams),
                1e-6,
            );

            // The same in two chunks of rows: gathers concatenate, scatters add up.
            let half = rows.len() / 2;
            let mut got = Vec::new();
            let mut dsum = vec![0.0f64; cams * d];
            for (a, n) in [(0, half), (half, rows.len() - half)] {
                if n == 0 {
                    continue;
                }
                let cix = ix.chunk(a, n);
                let part = Tensor::empty(e, n, 2 * d).unwrap();
                let dxc = Tensor::from_host(e, &dx32[a * 2 * d..(a + n) * 2 * d], n, 2 * d).unwrap();
                let dfc = Tensor::empty(e, cams, d).unwrap();
                let mut c = e.commands("test");
                pair_gather::gather(&mut c, &cix, &ft.binding(), d, &part.binding()).unwrap();
                pair_gather::gather_backward(&mut c, &cix, &dxc.binding(), d, &dfc.binding()).unwrap();
                c.submit().unwrap();
                got.extend(part.to_host(e).unwrap());
                for (s, v) in dsum.iter_mut().zip(dfc.to_host(e).unwrap()) {
                    *s += v as f64;
                }
            }
            assert_close(
                &format!("chunked gather {what}"),
                &got,
                &pair_gather::cpu::gather(&rows, &f, d),
                0.0,
            );
            let want = pair_gather::cpu::gather_backward(&rows, &dx, d, cams);
            let dsum32: Vec<f32> = dsum.iter().map(|&v| v as f32).collect();
            assert_close(&format!("chunked scatter {what}"), &dsum32, &want, 1e-6);

            // Factorised: ab = [A | B] per camera, out = A[a] + B[b] + bias.
            for h in [3usize, 5, 8] {
                let (ab32, ab) = rand_vec(&mut r, cams * 2 * h);
                let (bias32, bias) = rand_vec(&mut r, h + 2);
                let (de32, de) = rand_vec(&mut r, rows.len() * h);
                let abt = Tensor::from_host(e, &ab32, cams, 2 * h).unwrap();
                let biast = Tensor::from_host(e, &bias32, h + 2, 1).unwrap();
                let det = Tensor::from_host(e, &de32, rows.len(), h).unwrap();
                let emb = Tensor::empty(e, rows.len(), h).unwrap();
                let dab = Tensor::empty(e, cams, 2 * h).unwrap();
                let mut c = e.commands("test");
                let bv = TensorView::vector(biast.buf(), 2, h);
                pair_gather::gather_add(&mut c, &ix, &abt.binding(), &bv, &emb.binding()).unwrap();
                pair_gather::gather_add_backward(&mut c, &ix, &det.binding(), h, &dab.binding()).unwrap();
                c.submit().unwrap();
                let mut want = vec![0.0; rows.len() * h];
                let mut want_dab = vec![0.0; cams * 2 * h];
                for (k, &(a, b)) in rows.iter().enumerate() {
                    for j in 0..h {
                        want[k * h + j] = ab[a * 2 * h + j] + ab[b * 2 * h + h + j] + bias[2 + j];
                        want_dab[a * 2 * h + j] += de[k * h + j];
                        want_dab[b * 2 * h + h + j] += de[k * h + j];
                    }
                }
                assert_close(&format!("gather_add {what}"), &emb.to_host(e).unwrap(), &want, 1e-6);
                assert_close(
                    &format!("gather_add_backward {what} h {h}"),
                    &dab.to_host(e).unwrap(),
                    &want_dab,
                    1e-6,
                );
            }
        }
    }
}

/// Where widths and offsets are multiples of 4 the pair kernels run on the vec4 module: the
/// same results as the scalar module bit for bit (gathers, the factorised gather-add with
/// and without its activation, both scatters, whole and chunked), and as f64.
#[test]
fn pair_kernels_on_vec4_and_scalar_loads_agree_bitwise() {
    let e = engine();
    let mut r = rng(33);
    let (d, h, bias_off) = (8usize, 12usize, 4usize);
    for layout in layouts() {
        for mode in [PairMode::RelativeT, PairMode::PairT, PairMode::Anchor] {
            let cams = layout.num_cameras();
            let ix = PairIndex::new(e, &layout, mode).unwrap();
            let rows = pair_gather::cpu::row_cameras(&layout, mode);
            let n = rows.len();
            let (f32s, f) = rand_vec(&mut r, cams * d);
            let (dx32, dx) = rand_vec(&mut r, n * 2 * d);
            let (ab32, _) = rand_vec(&mut r, cams * 2 * h);
            let (bias32, _) = rand_vec(&mut r, bias_off + h);
            let (de32, _) = rand_vec(&mut r, n * h);
            let t = |v: &[f32], rows, cols| Tensor::from_host(e, v, rows, cols).unwrap();
            let (ft, dxt, abt) = (t(&f32s, cams, d), t(&dx32, n, 2 * d), t(&ab32, cams, 2 * h));
            let (biast, det) = (t(&bias32, bias_off + h, 1), t(&de32, n, h));
            let half = n / 2 + 1;
            let run = || {
                let outs = [(n, 2 * d), (cams, d), (n, h), (n, h), (cams, 2 * h), (half, h)]
                    .map(|(rr, cc)| Tensor::empty(e, rr, cc).unwrap());
                let mut c = e.commands("test");
                pair_gather::gather(&mut c, &ix, &ft.binding(), d, &outs[0].binding()).unwrap();
                pair_gather::gather_backward(&mut c, &ix, &dxt.binding(), d, &outs[1].binding()).unwrap();
                let (ab, b) = (abt.binding(), TensorView::vector(biast.buf(), bias_off, h));
                pair_gather::gather_add(&mut c, &ix, &ab, &b, &outs[2].binding()).unwrap();
                pair_gather::gather_add_act(&mut c, &ix, &ab, &b, &outs[3].binding(), Some(0.01)).unwrap();
                pair_gather::gather_add_backward(&mut c, &ix, &det.binding(), h, &outs[4].binding()).unwrap();
                pair_gather::gather_add(&mut c, &ix.chunk(0, half), &ab, &b, &outs[5].binding()).unwrap();
                let labels: Vec<String> = c.dispatch_labels().iter().map(|l| l.to_string()).collect();
                c.submit().unwrap();
                (outs.map(|o| o.to_host(e).unwrap()), labels)
            };
            let (vec4, labels) = run();
            assert!(labels.iter().all(|l| l.starts_with("pair_gather_vec4::")), "{labels:?}");
            let (scalar, labels) = tgraph::ops::with_scalar_loads(run);
            assert!(labels.iter().all(|l| l.starts_with("pair_gather::")), "{labels:?}");
            let what = format!("{mode:?} {:?}", layout.offsets());
            for (k, (a, b)) in vec4.iter().zip(&scalar).enumerate() {
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert!(bits(a) == bits(b), "{what}: output {k} of the vec4 module ≠ the scalar one");
            }
            assert_close(&format!("gather {what}"), &vec4[0], &pair_gather::cpu::gather(&rows, &f, d), 0.0);
            let want = pair_gather::cpu::gather_backward(&rows, &dx, d, cams);
            assert_close(&format!("scatter {what}"), &vec4[1], &want, 1e-6);
            let mut want = vec![0.0; n * h];
            for (k, &(a, b)) in rows.iter().enumerate() {
                for j in 0..h {
                    want[k * h + j] = ab32[a * 2 * h + j] as f64
                        + ab32[b * 2 * h + h + j] as f64
                        + bias32[bias_off + j] as f64;
                }
            }
            assert_close(&format!("gather_add {what}"), &vec4[2], &want, 1e-6);
            assert_close(&format!("gather_add chunk {what}"), &vec4[5], &want[..half * h], 1e-6);
        }
    }
}

#[test]
fn l1_loss_matches_cpu() {
    let e = engine();
    let mut r = rng(4);
    for layout in layouts() {
        for repr in [tgraph::Repr::PairT, tgraph::Repr::RelativeT] {
            for red in [l1_loss::Reduction::Mean, l1_loss::Reduction::Sum] {
                let ix = PairIndex::new(e, &layout, repr.into()).unwrap();
                let rows = ix.rows;
                let (p32, _) = rand_vec(&mut r, rows * 3);
                let (mut t32, _) = rand_vec(&mut r, rows * 3);
                let z = if repr == tgraph::Repr::PairT { 1.0f32 } else { 0.0 };
                // Some exact ties: sign(0) = 0 must give a zero gradient.
                t32[0] = p32[0];
                t32[2] = p32[2] + z;
                let mask32: Vec<f32> = (0..rows).map(|k| if k % 4 == 3 { 0.0 } else { 1.0 }).collect();
                let scale = l1_loss::tgraph_scales(&layout, repr, red);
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
                        let pt = Tensor::from_host(e, &p32[3 * a..3 * (a + n)], n, 3).unwrap();
                        let tt = Tensor::from_host(e, &t32[3 * a..3 * (a + n)], n, 3).unwrap();
                        let mt = Tensor::from_host(e, &mask32[a..a + n], n, 1).unwrap();
                        let grad = Tensor::empty(e, n, 3).unwrap();
                        let partial = Tensor::empty(e, scale.len(), 1).unwrap();
                        let loss = Tensor::empty(e, 1, 1).unwrap();
                        let lr = l1_loss::LossRows {
                            offs: ix.offsets_binding(),
                            row_base: layout.num_sequences() + 1,
                            sequences: layout.num_sequences(),
                            rows: n,
                            row_start: a,
                            scale: st.binding(),
                        };
                        let li = l1_loss::LossInputs {
                            pred: pt.binding(),
                            target: tt.binding(),
                            mask: mt.binding(),
                            z_offset: z,
                        };
                        let mut c = e.commands("test");
                        l1_loss::forward(&mut c, &lr, &li, &partial.binding(), &loss.binding()).unwrap();
                        l1_loss::backward(&mut c, &lr, &li, 0.5, &grad.binding(), &partial.binding())
                            .unwrap();
                        c.submit().unwrap();
                        loss_sum += loss.to_host(e).unwrap()[0];
                        g.extend(grad.to_host(e).unwrap());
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

/// One evaluation of the fused decode + loss on the GPU: (loss, dh, dW, db).
struct DecodeCase<'a> {
    layout: &'a BatchLayout,
    ix: &'a PairIndex,
    k: usize,
    h: &'a [f32],
    t: &'a [f32],
    mask: &'a [f32],
    scale: &'a Tensor,
    z: f32,
}

/// Where the decode layer sits in its buffer: W's rows `ld` apart from element `off`, b at
/// `bias_off`; and the leaky ReLU's slope.
#[derive(Clone, Copy)]
struct DecodeAt {
    off: usize,
    ld: usize,
    bias_off: usize,
    slope: f32,
}

impl DecodeAt {
    fn dense(k: usize, slope: f32) -> DecodeAt {
        DecodeAt { off: 0, ld: k, bias_off: 3 * k, slope }
    }
    /// The layer's views in `buf`.
    fn layer(&self, buf: &std::sync::Arc<tgraph::gpu::pool::GpuBuffer>, k: usize) -> Linear {
        Linear {
            weight: TensorView::row_major(buf, self.off, 3, self.ld).columns(0, k),
            bias: Some(TensorView::vector(buf, self.bias_off, 3)),
        }
    }
    fn weight(
        &self,
        buf: &std::sync::Arc<tgraph::gpu::pool::GpuBuffer>,
        k: usize,
    ) -> decode_loss::DecodeWeight {
        decode_loss::DecodeWeight { layer: self.layer(buf, k), slope: self.slope, input_activated: false }
    }
}

/// Runs the case in `chunks` of rows (as large batches run), with the weight stored at
/// `at` inside `values` and its gradients accumulated into a zeroed copy. Also returns the
/// kernel family the forward ran on (the scalar or the vec4 module).
fn run_decode_loss(
    c: &DecodeCase,
    chunks: &[(usize, usize)],
    values: &[f32],
    at: DecodeAt,
) -> (f32, Vec<f32>, Vec<f32>, String) {
    let e = engine();
    let k = c.k;
    let vals = e.upload(values).unwrap();
    let grads = e.upload(&vec![0.0f32; values.len()]).unwrap();
    let (wt, grad) = (at.weight(&vals, k), at.layer(&grads, k));
    let (mut loss, mut dh, mut family) = (0.0f32, Vec::new(), String::new());
    for &(a, n) in chunks {
        let ht = Tensor::from_host(e, &c.h[a * k..(a + n) * k], n, k).unwrap();
        let tt = Tensor::from_host(e, &c.t[3 * a..3 * (a + n)], n, 3).unwrap();
        let mt = Tensor::from_host(e, &c.mask[a..a + n], n, 1).unwrap();
        let dht = Tensor::empty(e, n, k).unwrap();
        let part = Tensor::empty(e, decode_loss::partials_len(n, k), 1).unwrap();
        let lr = l1_loss::LossRows {
            offs: c.ix.offsets_binding(),
            row_base: c.layout.num_sequences() + 1,
            sequences: c.layout.num_sequences(),
            rows: n,
            row_start: a,
            scale: c.scale.binding(),
        };
        let inputs = decode_loss::DecodeInputs {
            h: ht.binding(),
            target: tt.binding(),
            mask: mt.binding(),
            z_offset: c.z,
        };
        let mut cm = e.commands("test");
        let (dhb, pb) = (dht.binding(), part.binding());
        decode_loss::forward(&mut cm, &lr, &inputs, &wt, 0.5, &dhb, &pb).unwrap();
        family = cm.dispatch_labels()[0].split("::").next().unwrap().to_string();
        decode_loss::backward(&mut cm, n, &part.view(), &grad).unwrap();
        cm.submit().unwrap();
        loss += part.to_host(e).unwrap()[0];
        dh.extend(dht.to_host(e).unwrap());
    }
    let g = e.read_f32(&grads, 0, values.len()).unwrap();
    (loss, dh, g, family)
}

/// The fused decode + loss against its f64 reference: ragged batches (n = 2..8 mixed), input
/// widths that are not multiples of 4 (and wider than a workgroup), row counts that are not
/// multiples of the rows per workgroup, masked rows, both representations and reductions, the
/// whole batch and two chunks, a dense parameter layout and a strided one. Where k and the
/// weight's layout are multiples of 4 the vec4 module runs too, and gives the scalar one's
/// bits (k = 68: a workgroup's lanes cover 64 columns, so some lanes take one more).
#[test]
fn decode_loss_matches_cpu() {
    let e = engine();
    let mut r = rng(15);
    let layouts =
        [BatchLayout::new(&[0, 3, 5, 9, 17], 17).unwrap(), BatchLayout::new(&[0, 2, 9, 12, 18], 18).unwrap()];
    for layout in &layouts {
        for (k, slope) in [(13, 0.01f32), (70, 0.2), (12, 0.2), (68, 0.01)] {
            for repr in [tgraph::Repr::PairT, tgraph::Repr::RelativeT] {
                for red in [l1_loss::Reduction::Mean, l1_loss::Reduction::Sum] {
                    let ix = PairIndex::new(e, layout, repr.into()).unwrap();
                    let rows = ix.rows;
                    let (mut h32, _) = rand_vec(&mut r, rows * k);
                    h32[1] = 0.0; // the kink takes the slope branch, as PyTorch's LeakyReLU
                    let (t32, _) = rand_vec(&mut r, rows * 3);
                    let (w32, w) = rand_vec(&mut r, 3 * k);
                    let (b32, b) = rand_vec(&mut r, 3);
                    let mask32: Vec<f32> = (0..rows).map(|q| if q % 5 == 2 { 0.0 } else { 1.0 }).collect();
                    let z = if repr == tgraph::Repr::PairT { 1.0f32 } else { 0.0 };
                    let scale = l1_loss::tgraph_scales(layout, repr, red);
                    let scale32: Vec<f32> = scale.iter().map(|&v| v as f32).collect();
                    let st = Tensor::from_host(e, &scale32, scale.len(), 1).unwrap();
                    let want = decode_loss::cpu::decode_loss(&decode_loss::cpu::Inputs {
                        h: &to_f64(&h32),
                        k,
                        w: &w,
                        b: &b,
                        slope: slope as f64,
                        target: &to_f64(&t32),
                        mask: &to_f64(&mask32),
                        row_offsets: &ix.row_offsets,
                        scale: &to_f64(&scale32),
                        z_offset: z as f64,
                        grad_weight: 0.5,
                    });
                    let case =
                        DecodeCase { layout, ix: &ix, k, h: &h32, t: &t32, mask: &mask32, scale: &st, z };
                    // Dense: W then b, as a parameter set stores them. Strided: W rows `ld`
                    // apart at element `off`, b before it at `bo` (multiples of 4 where k is).
                    // (padded to a whole vec4, as the head's parameter buffer is.)
                    let dense: Vec<f32> = w32.iter().chain(&b32).chain(&[7.0]).copied().collect();
                    let dense_wt = DecodeAt::dense(k, slope);
                    let (off, ld, bo) = if k % 4 == 0 { (4, k + 4, 1) } else { (5, k + 3, 2) };
                    let mut strided = vec![7.0f32; off + 3 * ld + 4];
                    for c in 0..3 {
                        strided[off + c * ld..off + c * ld + k].copy_from_slice(&w32[c * k..(c + 1) * k]);
                        strided[bo + c] = b32[c];
                    }
                    let strided_wt = DecodeAt { off, ld, bias_off: bo, slope };
                    let half = rows / 2 + 3;
                    for (chunks, (values, wt)) in [
                        (vec![(0, rows)], (&dense, dense_wt)),
                        (vec![(0, half), (half, rows - half)], (&strided, strided_wt)),
                    ] {
                        let what =
                            format!("{repr} {red} k = {k} {:?} {} chunk(s)", layout.offsets(), chunks.len());
                        let (loss, dh, g, scalar) =
                            tgraph::ops::with_scalar_loads(|| run_decode_loss(&case, &chunks, values, wt));
                        assert_eq!(scalar, "decode_loss", "{what}");
                        let bytes = 4 * values.len() as u64;
                        let fits = decode_loss::vec4_fits(&wt.weight(&e.upload(values).unwrap(), k), bytes);
                        assert_eq!(fits, k % 4 == 0, "{what}");
                        if k % 4 == 0 {
                            let (vl, vdh, vg, vec4) = run_decode_loss(&case, &chunks, values, wt);
                            assert_eq!(vec4, "decode_loss_vec4", "{what}");
                            let b = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                            let same = vl.to_bits() == loss.to_bits() && b(&vdh) == b(&dh) && b(&vg) == b(&g);
                            assert!(same, "{what}: vec4 ≠ scalar module");
                        }
                        assert_close(&format!("loss {what}"), &[loss], &[want.loss], 1e-5);
                        assert_close(&format!("dh {what}"), &dh, &want.dh, 1e-5);
                        let (dw, db): (Vec<f32>, Vec<f32>) = if wt.ld == k {
                            assert_eq!(g[3 * k + 3], 0.0, "the padding, {what}");
                            (g[..3 * k].to_vec(), g[3 * k..3 * k + 3].to_vec())
                        } else {
                            let dw =
                                (0..3).flat_map(|c| g[off + c * ld..off + c * ld + k].to_vec()).collect();
                            // Nothing outside W and b is written.
                            let outside = g[..bo].iter().chain(&g[bo + 3..off]).chain(&g[off + 3 * ld..]);
                            assert!(outside.clone().all(|&v| v == 0.0), "{what}");
                            (dw, g[bo..bo + 3].to_vec())
                        };
                        assert_close(&format!("dW {what}"), &dw, &want.dw, 1e-5);
                        assert_close(&format!("db {what}"), &db, &want.db, 1e-5);
                        // Masked rows get no gradient.
                        assert!(dh[2 * k..3 * k].iter().all(|&v| v == 0.0), "masked row, {what}");
                    }
                }
            }
        }
    }
}

/// Two runs of the same inputs give the same bits (no atomics, fixed reduction order).
#[test]
fn decode_loss_is_bitwise_reproducible() {
    let e = engine();
    let mut r = rng(16);
    let layout = BatchLayout::uniform(22, 8).unwrap();
    let ix = PairIndex::new(e, &layout, tgraph::Repr::PairT.into()).unwrap();
    let (rows, k) = (ix.rows, 37);
    let (h32, _) = rand_vec(&mut r, rows * k);
    let (t32, _) = rand_vec(&mut r, rows * 3);
    let (v32, _) = rand_vec(&mut r, 3 * k + 3);
    let mask32 = vec![1.0f32; rows];
    let scale: Vec<f32> = l1_loss::tgraph_scales(&layout, tgraph::Repr::PairT, l1_loss::Reduction::Mean)
        .iter()
        .map(|&v| v as f32)
        .collect();
    let st = Tensor::from_host(e, &scale, scale.len(), 1).unwrap();
    let case =
        DecodeCase { layout: &layout, ix: &ix, k, h: &h32, t: &t32, mask: &mask32, scale: &st, z: 1.0 };
    let wt = DecodeAt::dense(k, 0.01);
    let bits = |(l, dh, g, _): (f32, Vec<f32>, Vec<f32>, String)| {
        (
            l.to_bits(),
            dh.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            g.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
        )
    };
    let a = bits(run_decode_loss(&case, &[(0, rows)], &v32, wt));
    let b = bits(run_decode_loss(&case, &[(0, rows)], &v32, wt));
    assert!(a == b, "two runs of decode + loss differ");
}

fn adamw_buffers(e: &tgraph::Engine, cfg: &adamw::AdamWConfig) -> (Tensor, Tensor) {
    let state = e.upload(&[0u32, 0u32]).unwrap();
    let table = adamw::table(cfg, 16);
    (Tensor::from_pooled(state, 2, 1), Tensor::from_host(e, &table, table.len(), 1).unwrap())
}

fn run_adamw(
    e: &tgraph::Engine,
    cfg: &adamw::AdamWConfig,
    ts: [&Tensor; 4],
    g: &Tensor,
    opt: &(Tensor, Tensor),
) {
    let mut c = e.commands("test");
    let ab =
        adamw::AdamWBuffers { state: &opt.0.binding(), table: &opt.1.binding(), table_len: opt.1.rows / 2 };
    let (theta, grad, m, v) = (ts[0].binding(), g.binding(), ts[1].binding(), ts[2].binding());
    let t = adamw::AdamWTensors { theta: &theta, grad: &grad, m: &m, v: &v };
    adamw::step(&mut c, cfg, ts[0].rows, &t, &ab).unwrap();
    c.submit().unwrap();
    let _ = ts[3];
}

#[test]
fn adamw_matches_the_f32_mirror_and_the_formula() {
    let e = engine();
    let mut r = rng(5);
    let len = 1000;
    let cfg = adamw::AdamWConfig { lr: 1e-2, weight_decay: 0.1, ..Default::default() };
    let (th32, th) = rand_vec(&mut r, len);
    let theta = Tensor::from_host(e, &th32, len, 1).unwrap();
    let m = Tensor::from_host(e, &vec![0.0; len], len, 1).unwrap();
    let v = Tensor::from_host(e, &vec![0.0; len], len, 1).unwrap();
    let opt = adamw_buffers(e, &cfg);
    let (mut cth, mut cm, mut cv) = (th32.clone(), vec![0.0f32; len], vec![0.0f32; len]);
    let (mut dth, mut dm, mut dv) = (th.clone(), vec![0.0f64; len], vec![0.0f64; len]);
    for t in 1..=5u64 {
        let (g32, g) = rand_vec(&mut r, len);
        let gt = Tensor::from_host(e, &g32, len, 1).unwrap();
        run_adamw(e, &cfg, [&theta, &m, &v, &gt], &gt, &opt);
        adamw::cpu::step_f32(&cfg, t, &mut cth, &g32, &mut cm, &mut cv);
        adamw::cpu::step_f64(&cfg, t, &mut dth, &g, &mut dm, &mut dv);
    }
    let got = theta.to_host(e).unwrap();
    assert_close("adamw vs f32 mirror", &got, &to_f64(&cth), 1e-6);
    assert_close("adamw vs f64 formula", &got, &dth, 1e-5);
    assert_close("exp_avg_sq", &v.to_host(e).unwrap(), &dv, 1e-5);
    let state: Vec<u32> = e.read(opt.0.buf(), 0, 2).unwrap();
    assert_eq!(state, vec![5, 0]);
}

#[test]
fn adamw_refuses_a_step_with_non_finite_gradients() {
    let e = engine();
    let mut r = rng(6);
    let len = 300;
    let cfg = adamw::AdamWConfig::default();
    let (th32, _) = rand_vec(&mut r, len);
    let theta = Tensor::from_host(e, &th32, len, 1).unwrap();
    let m = Tensor::from_host(e, &vec![0.0; len], len, 1).unwrap();
    let v = Tensor::from_host(e, &vec![0.0; len], len, 1).unwrap();
    let opt = adamw_buffers(e, &cfg);
    let (g32, _) = rand_vec(&mut r, len);
    let g = Tensor::from_host(e, &g32, len, 1).unwrap();
    run_adamw(e, &cfg, [&theta, &m, &v, &g], &g, &opt);
    let before = (theta.to_host(e).unwrap(), m.to_host(e).unwrap(), v.to_host(e).unwrap());
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        let mut gb = g32.clone();
        gb[len - 1] = bad;
        let gbt = Tensor::from_host(e, &gb, len, 1).unwrap();
        run_adamw(e, &cfg, [&theta, &m, &v, &gbt], &gbt, &opt);
        let after = (theta.to_host(e).unwrap(), m.to_host(e).unwrap(), v.to_host(e).unwrap());
        assert_eq!(before, after, "a step with a {bad} gradient changed the state");
        let state: Vec<u32> = e.read(opt.0.buf(), 0, 2).unwrap();
        assert_eq!(state, vec![1, 1], "refused step must not count, and must be flagged");
    }
    // The next good step is step 2, with step-2 bias corrections.
    run_adamw(e, &cfg, [&theta, &m, &v, &g], &g, &opt);
    let (mut cth, mut cm, mut cv) = (th32.clone(), vec![0.0f32; len], vec![0.0f32; len]);
    adamw::cpu::step_f32(&cfg, 1, &mut cth, &g32, &mut cm, &mut cv);
    adamw::cpu::step_f32(&cfg, 2, &mut cth, &g32, &mut cm, &mut cv);
    assert_close("theta after refused steps", &theta.to_host(e).unwrap(), &to_f64(&cth), 1e-6);
    let state: Vec<u32> = e.read(opt.0.buf(), 0, 2).unwrap();
    assert_eq!(state, vec![2, 0]);
}

#[test]
fn accumulate_copies_or_adds_into_its_output() {
    let e = engine();
    let mut r = rng(11);
    for len in [1usize, 3, 4, 5, 1000, 70_001] {
        let (src32, src) = rand_vec(&mut r, len);
        let (old32, old) = rand_vec(&mut r, len);
        let srct = Tensor::from_host(e, &src32, len, 1).unwrap();
        let copy = Tensor::from_host(e, &old32, len, 1).unwrap();
        let sum = Tensor::from_host(e, &old32, len, 1).unwrap();
        let mut c = e.commands("test");
        activation::accumulate(&mut c, len, &srct.binding(), &copy.binding(), false).unwrap();
        activation::accumulate(&mut c, len, &srct.binding(), &sum.binding(), true).unwrap();
        c.submit().unwrap();
        assert_close(&format!("accumulate copy, {len}"), &copy.to_host(e).unwrap(), &src, 0.0);
        let want: Vec<f64> = src.iter().zip(&old).map(|(a, b)| a + b).collect();
        assert_close(&format!("accumulate add, {len}"), &sum.to_host(e).unwrap(), &want, 1e-7);
        // Added exactly once: f32 addition, not a re-add of an earlier vec4.
        let got = sum.to_host(e).unwrap();
        assert!(
            got.iter().zip(src32.iter().zip(&old32)).all(|(g, (a, b))| *g == a + b),
            "accumulate add, {len}"
        );
    }
}

/// The recording-time reach check: a dispatch whose invocations could touch bytes past one
/// of its bindings is refused (on lavapipe such an access would be silently dropped).
#[test]
fn dispatches_that_would_overrun_a_binding_are_refused() {
    let e = engine();
    // 7 elements are 2 vec4s: a binding of exactly 28 bytes leaves the second vec4 short.
    let x = Tensor::from_host(e, &[1.0; 7], 7, 1).unwrap();
    let y = Tensor::empty(e, 7, 1).unwrap();
    let mut c = e.commands("test");
    let err = activation::leaky_relu(&mut c, 7, 0.01, &x.exact_binding(), &y.binding()).unwrap_err();
    assert!(matches!(err, tgraph::Error::Layout { .. }), "{err:?}");
    assert!(err.to_string().contains("activation::leaky_relu"), "{err}");
    assert!(err.to_string().contains("binding 1 covers 28 bytes"), "{err}");
    // Rounded up to whole vec4s it runs.
    activation::leaky_relu(&mut c, 7, 0.01, &x.binding(), &y.binding()).unwrap();
    // A dense layer whose input view runs past its buffer: 4 rows of 8 in a 16-element buffer.
    let a = e.upload(&[1.0f32; 16]).unwrap();
    let b = e.upload(&[1.0f32; 64]).unwrap();
    let out = e.storage(4 * 64).unwrap();
    let (av, bv) = (TensorView::row_major(&a, 0, 4, 8), TensorView::row_major(&b, 0, 8, 8));
    let err = linear::gemm(&mut c, &av, &bv, &TensorView::row_major(&out, 0, 4, 8), None, false).unwrap_err();
    assert!(err.to_string().contains("binding 1 covers 64 bytes"), "{err}");
    assert_eq!(c.num_dispatches(), 1, "a refused dispatch is not recorded");
    // The fused decode + loss with a dL/dh binding one row short (rows of width 6).
    let layout = BatchLayout::new(&[0, 2, 5], 5).unwrap();
    let ix = PairIndex::new(e, &layout, PairMode::RelativeT).unwrap();
    let (rows, k) = (ix.rows, 6);
    let h = Tensor::from_host(e, &vec![1.0; rows * k], rows, k).unwrap();
    let t = Tensor::from_host(e, &vec![0.0; rows * 3], rows, 3).unwrap();
    let m = Tensor::from_host(e, &vec![1.0; rows], rows, 1).unwrap();
    let s = Tensor::from_host(e, &[1.0, 1.0], 2, 1).unwrap();
    let w = e.upload(&vec![0.5f32; 3 * k + 3]).unwrap();
    let short = Tensor::empty(e, rows - 1, k).unwrap();
    let part = Tensor::empty(e, decode_loss::partials_len(rows, k), 1).unwrap();
    let lr = l1_loss::LossRows {
        offs: ix.offsets_binding(),
        row_base: 3,
        sequences: 2,
        rows,
        row_start: 0,
        scale: s.binding(),
    };
    let inputs =
        decode_loss::DecodeInputs { h: h.binding(), target: t.binding(), mask: m.binding(), z_offset: 0.0 };
    let wt = DecodeAt::dense(k, 0.01).weight(&w, k);
    let err = decode_loss::forward(&mut c, &lr, &inputs, &wt, 1.0, &short.exact_binding(), &part.binding())
        .unwrap_err();
    assert!(err.to_string().contains("decode_loss"), "{err}");
    assert!(err.to_string().contains("binding 7 covers"), "{err}");
    decode_loss::forward(&mut c, &lr, &inputs, &wt, 1.0, &h.binding(), &part.binding()).unwrap();
    assert_eq!(c.num_dispatches(), 3, "a refused dispatch is not recorded");
}

/// The Rust/WGSL seam of every kernel family: the params struct's size and field offsets
/// equal the WGSL uniform struct's at binding 0, and the bind-group layout the engine builds
/// declares each binding as the shader does (uniform, read-only storage, read-write storage).
#[test]
fn params_structs_and_binding_layouts_match_the_wgsl() {
    use naga::{AddressSpace, StorageAccess, TypeInner};
    use tgraph::gpu::Bind;
    // Every mismatch of every family, reported together.
    let mut wrong = Vec::new();
    let mut names = std::collections::HashSet::new();
    for fam in FAMILIES {
        if !names.insert(fam.name) {
            wrong.push(format!("two families named {}", fam.name));
        }
        let module = naga::front::wgsl::parse_str(fam.source).unwrap();
        let mut declared = std::collections::BTreeMap::new();
        for (_, var) in module.global_variables.iter() {
            let Some(rb) = &var.binding else { continue };
            let bind = match var.space {
                AddressSpace::Uniform => Some(Bind::Uniform),
                AddressSpace::Storage { access } if access.contains(StorageAccess::STORE) => {
                    Some(Bind::ReadWrite)
                }
                AddressSpace::Storage { .. } => Some(Bind::Read),
                _ => None,
            };
            if rb.group != 0 || bind.is_none() || declared.insert(rb.binding, (bind, var.ty)).is_some() {
                wrong.push(format!("{}: binding {:?} of {:?} in {:?}", fam.name, rb, var.name, var.space));
            }
        }
        let want: Vec<(u32, Option<Bind>)> = declared.iter().map(|(&k, &(b, _))| (k, b)).collect();
        let have: Vec<(u32, Option<Bind>)> =
            fam.layout.iter().enumerate().map(|(k, &b)| (k as u32, Some(b))).collect();
        if have != want {
            wrong.push(format!("{}: the engine's layout {have:?}, the shader's bindings {want:?}", fam.name));
        }
        let Some(&(_, ty)) = declared.get(&0) else {
            wrong.push(format!("{}: no uniform at binding 0", fam.name));
            continue;
        };
        let TypeInner::Struct { members, span } = &module.types[ty].inner else {
            wrong.push(format!("{}: the uniform at binding 0 is not a struct", fam.name));
            continue;
        };
        let wgsl: Vec<(String, usize)> =
            members.iter().map(|m| (m.name.clone().unwrap_or_default(), m.offset as usize)).collect();
        let rust: Vec<(String, usize)> = fam.params.fields.iter().map(|&(n, o)| (n.to_string(), o)).collect();
        if rust != wgsl || fam.params.size != *span as usize {
            wrong.push(format!(
                "{}: {} is {} bytes {rust:?}, the WGSL struct {span} bytes {wgsl:?}",
                fam.name, fam.params.rust_type, fam.params.size
            ));
        }
    }
    assert!(wrong.is_empty(), "the Rust/WGSL seam:\n{}", wrong.join("\n"));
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

/// The comparison every kernel test relies on cannot be passed by a NaN output (a NaN never
/// wins a max-fold, so without the check it would read as a zero error).
#[test]
fn a_non_finite_output_is_never_close() {
    assert!(rel_err(&[1.0, f32::NAN], &[1.0, 2.0]).is_infinite());
    assert!(rel_err(&[f32::INFINITY], &[1.0]).is_infinite());
    assert_eq!(rel_err(&[1.0, 2.0], &[1.0, 2.0]), 0.0);
}
