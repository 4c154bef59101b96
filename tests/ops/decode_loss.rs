//! The fused decode + loss (`decode_loss`): loss, dL/dh, dW and db against f64 on ragged
//! batches, dense and strided parameter layouts, whole and in row chunks, the vec4 module
//! bitwise equal to the scalar one; run to run bitwise; the reference against finite
//! differences.
use super::common::*;
use tgraph::gpu::KernelOverrides;
use tgraph::ops::pair_gather::PairIndex;
use tgraph::ops::{decode_loss, l1_loss};
use tgraph::BatchLayout;
use tgraph::{Linear, Reduction, Repr, Tensor, TensorView};

/// One evaluation of the fused decode + loss on the GPU: (loss, dh, dW, db).
struct DecodeCase<'a> {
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
pub(crate) struct DecodeAt {
    off: usize,
    ld: usize,
    bias_off: usize,
    slope: f32,
}

impl DecodeAt {
    pub(crate) fn dense(k: usize, slope: f32) -> DecodeAt {
        DecodeAt { off: 0, ld: k, bias_off: 3 * k, slope }
    }
    /// The layer's views in `buf`.
    pub(crate) fn layer(&self, buf: &std::sync::Arc<tgraph::gpu::GpuBuffer>, k: usize) -> Linear {
        Linear {
            weight: TensorView::row_major(buf, self.off, 3, self.ld).columns(0, k),
            bias: Some(TensorView::vector(buf, self.bias_off, 3)),
        }
    }
    pub(crate) fn weight(
        &self,
        buf: &std::sync::Arc<tgraph::gpu::GpuBuffer>,
        k: usize,
    ) -> decode_loss::DecodeWeight {
        decode_loss::DecodeWeight { layer: self.layer(buf, k), slope: self.slope, input_activated: false }
    }
}

/// Runs the case in `chunks` of rows (as large batches run), with the weight stored at
/// `at` inside `values` and its gradients accumulated into a zeroed copy. Also returns the
/// kernel family the forward ran on (the scalar or the vec4 module).
fn run_decode_loss(
    e: &tgraph::Engine,
    c: &DecodeCase,
    chunks: &[(usize, usize)],
    values: &[f32],
    at: DecodeAt,
) -> (f32, Vec<f32>, Vec<f32>, String) {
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
        let lr = l1_loss::LossRows::of_pairs(&c.ix.chunk(a, n));
        let inputs = decode_loss::DecodeInputs {
            h: ht.view(),
            target: tt.view(),
            mask: mt.view(),
            scale: c.scale.view(),
            z_offset: c.z,
        };
        let mut cm = e.commands("test");
        let (dhb, pb) = (dht.view(), part.view());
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
                for red in [tgraph::Reduction::Mean, tgraph::Reduction::Sum] {
                    let ix = PairIndex::new(e, layout, repr.into()).unwrap();
                    let rows = ix.rows;
                    let (mut h32, _) = rand_vec(&mut r, rows * k);
                    h32[1] = 0.0; // the kink takes the slope branch, as PyTorch's LeakyReLU
                    let (t32, _) = rand_vec(&mut r, rows * 3);
                    let (w32, w) = rand_vec(&mut r, 3 * k);
                    let (b32, b) = rand_vec(&mut r, 3);
                    let mask32: Vec<f32> = (0..rows).map(|q| if q % 5 == 2 { 0.0 } else { 1.0 }).collect();
                    let z = if repr == tgraph::Repr::PairT { 1.0f32 } else { 0.0 };
                    let scale = tgraph::tgraph_scales(layout, repr, red);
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
                    let case = DecodeCase { ix: &ix, k, h: &h32, t: &t32, mask: &mask32, scale: &st, z };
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
                        let scalar_loads = KernelOverrides { scalar_loads: true, ..e.overrides() };
                        let (loss, dh, g, scalar) =
                            run_decode_loss(&e.with_overrides(scalar_loads), &case, &chunks, values, wt);
                        assert_eq!(scalar, "decode_loss", "{what}");
                        let bytes = 4 * values.len() as u64;
                        let fits = decode_loss::vec4_fits(&wt.weight(&e.upload(values).unwrap(), k), bytes);
                        assert_eq!(fits, k % 4 == 0, "{what}");
                        if k % 4 == 0 {
                            let (vl, vdh, vg, vec4) = run_decode_loss(e, &case, &chunks, values, wt);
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
    let scale: Vec<f32> = tgraph::tgraph_scales(&layout, tgraph::Repr::PairT, tgraph::Reduction::Mean)
        .iter()
        .map(|&v| v as f32)
        .collect();
    let st = Tensor::from_host(e, &scale, scale.len(), 1).unwrap();
    let case = DecodeCase { ix: &ix, k, h: &h32, t: &t32, mask: &mask32, scale: &st, z: 1.0 };
    let wt = DecodeAt::dense(k, 0.01);
    let bits = |(l, dh, g, _): (f32, Vec<f32>, Vec<f32>, String)| {
        (
            l.to_bits(),
            dh.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            g.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
        )
    };
    let a = bits(run_decode_loss(e, &case, &[(0, rows)], &v32, wt));
    let b = bits(run_decode_loss(e, &case, &[(0, rows)], &v32, wt));
    assert!(a == b, "two runs of decode + loss differ");
}

/// The fused decode + loss reference (the one `decode_loss_matches_cpu` holds the kernel to):
/// dL/dh, dW and db against finite differences of its loss, with λ = 0.5.
#[test]
fn decode_loss_backward_matches_finite_differences() {
    let mut r = rng(15);
    let layout = BatchLayout::new(&[0, 3, 5], 5).unwrap();
    let k = 5;
    for repr in [Repr::PairT, Repr::RelativeT] {
        for red in [Reduction::Mean, Reduction::Sum] {
            let ro = layout.row_offsets(repr);
            let rows = ro[ro.len() - 1];
            // Away from the activation's kink.
            let h: Vec<f64> =
                randv(&mut r, rows * k).into_iter().map(|v| if v.abs() < 1e-3 { 0.5 } else { v }).collect();
            let (w, b) = (randv(&mut r, 3 * k), randv(&mut r, 3));
            let target = randv(&mut r, rows * 3);
            let mask: Vec<f64> = (0..rows).map(|q| (q % 3 != 1) as u8 as f64).collect();
            let scale = tgraph::tgraph_scales(&layout, repr, red);
            let z = if repr == Repr::PairT { 1.0 } else { 0.0 };
            let run = |h: &[f64], w: &[f64], b: &[f64]| {
                decode_loss::cpu::decode_loss(&decode_loss::cpu::Inputs {
                    h,
                    k,
                    w,
                    b,
                    slope: 0.1,
                    target: &target,
                    mask: &mask,
                    row_offsets: &ro,
                    scale: &scale,
                    z_offset: z,
                    grad_weight: 0.5,
                })
            };
            let g = run(&h, &w, &b);
            let what = format!("{repr} {red}");
            assert_grad(&format!("dh {what}"), &g.dh, &numeric_grad(&|h| 0.5 * run(h, &w, &b).loss, &h));
            assert_grad(&format!("dW {what}"), &g.dw, &numeric_grad(&|w| 0.5 * run(&h, w, &b).loss, &w));
            assert_grad(&format!("db {what}"), &g.db, &numeric_grad(&|b| 0.5 * run(&h, &w, b).loss, &b));
        }
    }
}
