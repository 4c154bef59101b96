//! One official pair-t step of the head (D = 2096, H1 = 1024, H2 = 512; B = 22 sequences of
//! n = 8) on one adapter, in one run: the head in plain Burn ops (forward, backward, AdamW)
//! against the same step through tgraph-burn (tgraph's step on Burn's device, dL/dfeatures
//! back in Burn's graph). Interleaved repetitions, fastest of each; every timed step ends
//! when the device has finished it.
//!
//! `cargo bench -p tgraph-burn --bench step [-- REPS]` (default 3 repetitions).
use std::time::Instant;

use burn::tensor::{Device, Distribution, Tensor};
use glam::DVec3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tgraph::geometry::targets::{build_targets, TargetOptions};
use tgraph::geometry::Pose;
use tgraph::{BatchLayout, HeadConfig, Repr, TGraphHead};
use tgraph_burn::reference::{PlainBatch, PlainHead};
use tgraph_burn::{SharedDevice, TGraphLoss};

const B: usize = 22;
const N: usize = 8;

fn targets(layout: &BatchLayout) -> (Vec<f32>, Vec<f32>) {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let poses: Vec<Pose> = (0..layout.num_cameras())
        .map(|_| {
            let eye = DVec3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-0.5..0.5),
                rng.random_range(-1.0..1.0),
            )
            .normalize_or(DVec3::X)
                * rng.random_range(2.0..4.0);
            Pose::look_at(eye, DVec3::ZERO, DVec3::Y).unwrap_or(Pose::IDENTITY)
        })
        .collect();
    let t = build_targets(&poses, layout, Repr::PairT, &TargetOptions::default()).expect("targets");
    (t.targets, t.mask)
}

fn time(device: &Device, f: impl FnOnce()) -> f64 {
    device.sync().expect("sync");
    let t0 = Instant::now();
    f();
    device.sync().expect("sync");
    t0.elapsed().as_secs_f64()
}

fn main() {
    let reps: usize = std::env::args().skip(1).find_map(|a| a.parse().ok()).unwrap_or(3);
    let shared = SharedDevice::open().expect("a shared device");
    println!("adapter: {}", shared.engine().adapter().label());
    let device = shared.burn_device().autodiff();
    let config = HeadConfig::official(Repr::PairT);
    let layout = BatchLayout::uniform(B, N).expect("layout");
    let (t, m) = targets(&layout);
    let features =
        Tensor::<2>::random([B * N, config.feature_dim], Distribution::Uniform(-1.0, 1.0), &device);

    let tgraph = TGraphLoss::new(&shared, config.clone()).expect("head");
    let init = TGraphHead::new(shared.engine(), config.clone()).expect("head");
    let mut plain = PlainHead::from_tgraph(&init, &device).expect("plain head");
    let batch = PlainBatch::new(&layout, &config, &t, &m, &device).expect("batch");

    let tgraph_step = || {
        let f = features.clone().require_grad();
        let l = tgraph.forward(f.clone(), &layout, &t, &m).expect("step");
        let g = l.backward();
        f.grad(&g).expect("dL/dfeatures");
    };
    let mut plain_step = || {
        let f = features.clone().require_grad();
        let l = plain.loss(f.clone(), &batch);
        let g = l.backward();
        f.grad(&g).expect("dL/dfeatures");
        plain.update(&g).expect("update");
    };
    // Warm-up: pipelines, pools, the layout's index.
    let w_t = time(&device, tgraph_step);
    let w_p = time(&device, &mut plain_step);
    println!("warm-up: tgraph-burn {w_t:.3} s, plain Burn {w_p:.3} s");
    let (mut best_t, mut best_p) = (f64::INFINITY, f64::INFINITY);
    for r in 0..reps {
        let p = time(&device, &mut plain_step);
        let tg = time(&device, tgraph_step);
        println!("rep {r}: plain Burn {p:.3} s, tgraph-burn {tg:.3} s");
        best_p = best_p.min(p);
        best_t = best_t.min(tg);
    }
    println!(
        "official pair-t step (B = {B}, n = {N}), fastest of {reps}: plain Burn {best_p:.3} s, tgraph-burn {best_t:.3} s ({:.1}×)",
        best_p / best_t
    );
}
