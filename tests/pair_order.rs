//! The GPU's pair rows and the targets' rows are the same pairs in the same order. The GPU
//! index (`PairIndex`) and `geometry::build_targets` each enumerate the pairs of a sequence;
//! the kernel tests compare the GPU against the CPU reference of the same index, so only this
//! test ties the index to the targets, for every n down to 2 (a swapped (i, j) or a
//! reordered pair would train every row on another pair's target).
mod common;
use common::*;
use glam::DVec3;
use rand::Rng;
use tgraph::geometry::pose::Pose;
use tgraph::geometry::targets::{build_targets, pair_t, relative_t, TargetOptions};
use tgraph::ops::pair_gather::{self, PairIndex};
use tgraph::{BatchLayout, Repr, Tensor};

/// Cameras 2–4 from the origin looking near it: every pair's meeting point and relative
/// translation differ from the swapped pair's (looking exactly at one point from one
/// distance would give every camera the same t and hide a swap).
fn centre_facing(rng: &mut impl Rng, n: usize) -> Vec<Pose> {
    let mut v =
        |r: f64| DVec3::new(rng.random_range(-r..r), rng.random_range(-r..r), rng.random_range(-r..r));
    (0..n)
        .map(|_| loop {
            let (eye, target, up) = (v(1.0), v(0.5), v(1.0) + DVec3::Z);
            if eye.length() > 0.2 {
                let dist = 2.0 + 2.0 * (eye.length() / 3f64.sqrt());
                if let Some(p) = Pose::look_at(dist * eye.normalize(), target, up) {
                    break p;
                }
            }
        })
        .collect()
}

#[test]
fn gpu_pair_rows_are_the_pairs_the_targets_were_built_for() {
    let e = engine();
    let layout = BatchLayout::new(&[0, 2, 5, 9, 14], 14).unwrap();
    let mut r = rng(31);
    let poses: Vec<Pose> =
        (0..layout.num_sequences()).flat_map(|s| centre_facing(&mut r, layout.n(s))).collect();
    let cams = layout.num_cameras();
    // Each camera's feature row names the camera: the gathered row [f_a ; f_b] says (a, b).
    let d = 3;
    let f: Vec<f32> = (0..cams).flat_map(|c| [c as f32, -(c as f32), 7.0]).collect();
    let ft = Tensor::from_host(e, &f, cams, d).unwrap();
    for repr in [Repr::RelativeT, Repr::PairT] {
        let t = build_targets(&poses, &layout, repr, &TargetOptions::default()).unwrap();
        let ix = PairIndex::new(e, &layout, repr.into()).unwrap();
        let rows = layout.num_rows(repr);
        assert_eq!((ix.rows, t.raw.len()), (rows, rows), "{repr}: row counts");
        let out = Tensor::empty(e, rows, 2 * d).unwrap();
        let mut c = e.commands("pair order");
        pair_gather::gather(&mut c, &ix, &ft.view(), &out.view()).unwrap();
        c.submit().unwrap();
        let x = out.to_host(e).unwrap();
        for (row, pair) in x.chunks_exact(2 * d).enumerate() {
            let (a, b) = (pair[0] as usize, pair[d] as usize);
            assert_eq!([pair[1], pair[2], pair[d + 1], pair[d + 2]], [-pair[0], 7.0, -pair[d], 7.0]);
            let s = (0..layout.num_sequences()).find(|&s| layout.cameras(s).contains(&a)).unwrap();
            assert!(layout.cameras(s).contains(&b) && a != b, "{repr} row {row}: ({a}, {b})");
            assert!(
                (t.row_offsets[s]..t.row_offsets[s + 1]).contains(&row),
                "{repr} row {row} of sequence {s}"
            );
            // The target of this row is the geometry of exactly this ordered pair.
            let want = match repr {
                Repr::RelativeT => relative_t(&poses[a], &poses[b]),
                Repr::PairT => pair_t(&poses[a], &poses[b], &TargetOptions::default()).t_ki,
            };
            let got = DVec3::from_array(t.raw[row]);
            assert!(
                (got - want).length() <= 1e-12 * want.length().max(1.0),
                "{repr} row {row} = ({a}, {b}): target {got} vs {want}"
            );
        }
    }
}
