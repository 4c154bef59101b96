//! The pair kernels (`pair_gather`): gathers, scatters and the factorised gather-add against
//! f64 in every pair mode on ragged batches, whole and in row chunks; the vec4 module bitwise
//! equal to the scalar one; the scatter against finite differences of the gather.
use super::common::*;
use super::layouts;
use tgraph::gpu::KernelOverrides;
use tgraph::ops::pair_gather::{self, cpu as pg, PairIndex, PairMode};
use tgraph::BatchLayout;
use tgraph::{GradOut, Tensor, TensorView};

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
            pair_gather::gather(&mut c, &ix, &ft.view(), &out.view()).unwrap();
            pair_gather::gather_backward(&mut c, &ix, &dxt.view(), &GradOut::write(df.view())).unwrap();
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
                pair_gather::gather(&mut c, &cix, &ft.view(), &part.view()).unwrap();
                pair_gather::gather_backward(&mut c, &cix, &dxc.view(), &GradOut::write(dfc.view())).unwrap();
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
                let bv = TensorView::vector(biast.buffer(), 2, h);
                pair_gather::gather_add(&mut c, &ix, &abt.view(), &bv, &emb.view()).unwrap();
                pair_gather::gather_add_backward(&mut c, &ix, &det.view(), &dab.view()).unwrap();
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
            let run = |e: &tgraph::Engine| {
                let outs = [(n, 2 * d), (cams, d), (n, h), (n, h), (cams, 2 * h), (half, h)]
                    .map(|(rr, cc)| Tensor::empty(e, rr, cc).unwrap());
                let mut c = e.commands("test");
                pair_gather::gather(&mut c, &ix, &ft.view(), &outs[0].view()).unwrap();
                pair_gather::gather_backward(&mut c, &ix, &dxt.view(), &GradOut::write(outs[1].view()))
                    .unwrap();
                let (ab, b) = (abt.view(), TensorView::vector(biast.buffer(), bias_off, h));
                pair_gather::gather_add(&mut c, &ix, &ab, &b, &outs[2].view()).unwrap();
                pair_gather::gather_add_act(&mut c, &ix, &ab, &b, &outs[3].view(), Some(0.01)).unwrap();
                pair_gather::gather_add_backward(&mut c, &ix, &det.view(), &outs[4].view()).unwrap();
                pair_gather::gather_add(&mut c, &ix.chunk(0, half), &ab, &b, &outs[5].view()).unwrap();
                let labels: Vec<String> = c.dispatch_labels().iter().map(|l| l.to_string()).collect();
                c.submit().unwrap();
                (outs.map(|o| o.to_host(e).unwrap()), labels)
            };
            let (vec4, labels) = run(e);
            assert!(labels.iter().all(|l| l.starts_with("pair_gather_vec4::")), "{labels:?}");
            let (scalar, labels) =
                run(&e.with_overrides(KernelOverrides { scalar_loads: true, ..e.overrides() }));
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
fn pair_gather_backward_matches_finite_differences() {
    let mut r = rng(12);
    let layout = BatchLayout::new(&[0, 2, 5, 9], 9).unwrap();
    for mode in [PairMode::RelativeT, PairMode::PairT, PairMode::Anchor] {
        let rows = pg::row_cameras(&layout, mode);
        let d = 3;
        let f = randv(&mut r, 9 * d);
        let u = randv(&mut r, rows.len() * 2 * d);
        let df = pg::gather_backward(&rows, &u, d, 9);
        assert_grad(&format!("{mode:?}"), &df, &numeric_grad(&|f| dot(&u, &pg::gather(&rows, f, d)), &f));
    }
}
