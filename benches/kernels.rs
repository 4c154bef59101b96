//! Regression benchmarks of the kernels at the official head's shapes (docs/spec.md §3, B = 22,
//! n = 8, pair-t), on the default adapter. `tgraph bench` reports the same kernels as a
//! percentage of the adapter's peak; this tracks them over time.
use criterion::{criterion_group, criterion_main, Criterion};
use std::time::Duration;
use tgraph::gpu::Commands;
use tgraph::ops::linear;
use tgraph::ops::pair_gather::{self, PairIndex};
use tgraph::{linear_tensors, ParamSet};
use tgraph::{BatchLayout, Engine, GradOut, HeadConfig, Repr, Tensor};

fn run(engine: &Engine, record: &dyn Fn(&mut Commands)) {
    let mut c = engine.commands("bench");
    record(&mut c);
    c.submit().and_then(|s| s.wait()).expect("GPU work failed");
}

fn kernels(cr: &mut Criterion) {
    let e = Engine::with_options(
        tgraph::gpu::EngineOptions::default()
            .with_vars(|k| std::env::var(k).ok())
            .expect("TGRAPH_KERNELS, TGRAPH_LINEAR, TGRAPH_KERNEL_TIER, TGRAPH_FUSED"),
    )
    .expect("no adapter");
    let layout = BatchLayout::uniform(22, 8).unwrap();
    let rows = layout.num_rows(Repr::PairT);
    let mut g = cr.benchmark_group("kernels");
    g.sample_size(10).measurement_time(Duration::from_secs(10)).warm_up_time(Duration::from_secs(1));
    for (name, inp, out) in HeadConfig::official(Repr::PairT).layers().into_iter().skip(1) {
        let mut p = ParamSet::zeros(&e, &linear_tensors(&[("l", inp, out)])).unwrap();
        p.init_linear_uniform(&mut <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(0)).unwrap();
        let l = p.linear("l").unwrap();
        let x = Tensor::from_host(&e, &vec![0.5; rows * inp], rows, inp).unwrap();
        let dy = Tensor::from_host(&e, &vec![0.5; rows * out], rows, out).unwrap();
        let y = Tensor::empty(&e, rows, out).unwrap();
        let dx = Tensor::empty(&e, rows, inp).unwrap();
        let (xv, dyv) = (x.view(), dy.view());
        g.bench_function(format!("{name} forward {rows}x{inp}->{out}"), |b| {
            b.iter(|| {
                run(&e, &|c| linear::forward(c, &xv, &l.values, &y.view(), &linear::Epilogue::None).unwrap())
            })
        });
        g.bench_function(format!("{name} dX"), |b| {
            b.iter(|| {
                run(&e, &|c| linear::backward_input(c, &dyv, &l.values, &GradOut::write(dx.view())).unwrap())
            })
        });
        g.bench_function(format!("{name} dW"), |b| {
            b.iter(|| run(&e, &|c| linear::backward_weight(c, &dyv, &xv, &l.grads).unwrap()))
        });
    }
    let ix = PairIndex::new(&e, &layout, Repr::PairT.into()).unwrap();
    let ab = Tensor::from_host(&e, &vec![0.5; 176 * 2048], 176, 2048).unwrap();
    let bias = Tensor::from_host(&e, &vec![0.5; 1024], 1, 1024).unwrap();
    let emb = Tensor::empty(&e, rows, 1024).unwrap();
    let dab = Tensor::empty(&e, 176, 2048).unwrap();
    g.bench_function("pair_gather_add", |b| {
        b.iter(|| {
            run(&e, &|c| pair_gather::gather_add(c, &ix, &ab.view(), &bias.view(), &emb.view()).unwrap())
        })
    });
    g.bench_function("pair_scatter_split", |b| {
        b.iter(|| run(&e, &|c| pair_gather::gather_add_backward(c, &ix, &emb.view(), &dab.view()).unwrap()))
    });
    let cfg = HeadConfig::official(Repr::PairT);
    let mut params = ParamSet::zeros(&e, &linear_tensors(&cfg.layers())).unwrap();
    let adam = cfg.adamw;
    g.bench_function("adamw", |b| {
        b.iter(|| {
            let mut c = e.commands("adamw");
            params.adamw_step(&mut c, &adam).unwrap();
            c.submit().and_then(|s| s.wait()).unwrap();
        })
    });
    g.finish();
}

criterion_group!(benches, kernels);
criterion_main!(benches);
