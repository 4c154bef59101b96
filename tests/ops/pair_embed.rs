//! The factorised first layer (`pair_embed`): its leaky ReLU in the gather-add's epilogue
//! against f64 on ragged batches, bitwise equal to the gather-add and the element-wise pass.
use super::common::*;
use tgraph::ops::linear;
use tgraph::{BatchLayout, Tensor};

/// The factorised first layer with its leaky ReLU in the gather-add's epilogue, against f64
/// on ragged batches (n = 2..8) and widths that are not multiples of 4, both representations,
/// and bitwise equal to the gather-add followed by the element-wise pass.
#[test]
fn fused_pair_embed_activation_matches_f64_on_ragged_batches() {
    use tgraph::ops::pair_embed::{self, EmbedWeight};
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
                    let params = e.upload(&flat).unwrap();
                    let p = EmbedWeight {
                        w: linear::WeightView { off: 0, out: h, inp: 2 * d, ld: 2 * d },
                        bias_off: h * 2 * d,
                    };
                    let ft = Tensor::from_host(e, &f32s, cams, d).unwrap();
                    let (y, e0, e1) = (
                        Tensor::empty(e, rows.len(), h).unwrap(),
                        Tensor::empty(e, rows.len(), h).unwrap(),
                        Tensor::empty(e, rows.len(), h).unwrap(),
                    );
                    let mut c = e.commands("test");
                    pair_embed::forward_act(
                        &mut c,
                        &ix,
                        &ft.buf_arc(),
                        d,
                        &params,
                        p,
                        &y.binding(),
                        Some(slope),
                    )
                    .unwrap();
                    pair_embed::forward(&mut c, &ix, &ft.buf_arc(), d, &params, p, &e0.binding()).unwrap();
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
