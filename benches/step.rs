//! Regression benchmark of the whole official training step (forward, backward with
//! dL/dfeatures, AdamW), both representations, factorised and naive first layer.
use criterion::{criterion_group, criterion_main, Criterion};
use rand::{Rng, SeedableRng};
use std::time::Duration;
use tgraph::{BatchLayout, Engine, FeatureGrad, Features, HeadConfig, Repr, StepOptions, TGraphHead};

fn step(cr: &mut Criterion) {
    let e = Engine::with_options(
        tgraph::gpu::EngineOptions::default()
            .with_vars(|k| std::env::var(k).ok())
            .expect("TGRAPH_KERNELS, TGRAPH_LINEAR, TGRAPH_KERNEL_TIER, TGRAPH_FUSED"),
    )
    .expect("no adapter");
    let mut g = cr.benchmark_group("step");
    g.sample_size(10).measurement_time(Duration::from_secs(30)).warm_up_time(Duration::from_secs(1));
    for repr in [Repr::PairT, Repr::RelativeT] {
        for factorized in [true, false] {
            let mut cfg = HeadConfig::official(repr);
            cfg.factorized = factorized;
            let layout = BatchLayout::uniform(22, 8).unwrap();
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
            let f: Vec<f32> =
                (0..layout.num_cameras() * cfg.feature_dim).map(|_| rng.random_range(-1.0..1.0)).collect();
            let rows = layout.num_rows(repr);
            let t: Vec<f32> = (0..3 * rows).map(|_| rng.random_range(-1.0..1.0)).collect();
            let m = vec![1.0; rows];
            let mut head = TGraphHead::new(&e, cfg).unwrap();
            let opts =
                StepOptions { read_loss: true, feature_grad: FeatureGrad::Device, ..Default::default() };
            let name = format!("{repr} B=22 n=8 {}", if factorized { "factorised" } else { "naive" });
            g.bench_function(name, |b| {
                b.iter(|| head.step(&layout, Features::Host(&f), &t, &m, &opts).unwrap())
            });
        }
    }
    g.finish();
}

criterion_group!(benches, step);
criterion_main!(benches);
