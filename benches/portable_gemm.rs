//! The dense layers' kernels side by side on the default adapter: the CPU-tuned path (on CPU
//! implementations), the portable path's tiled kernels (256 and 128 invocations) and its
//! strided fallback, at the official head's layer shapes (B = 22, n = 8, pair-t) and the
//! factorised embedding's. Each round times every variant once (interleaved); a time is the
//! fastest round's wall clock of one submission, divided by the products it holds. GFLOP/s
//! are against the FMA probe (shaders/peak.rs) of the same run.
//! `cargo bench --bench portable_gemm [-- ROUNDS]`.
use std::time::Instant;
use tgraph::gpu::{Commands, EngineOptions, KernelOverrides, LinearPath};
use tgraph::ops::linear::{self, PortableGemm};
use tgraph::Linear;
use tgraph::{BatchLayout, Engine, GradOut, HeadConfig, Repr, Tensor, TensorView};

fn wall_ms(e: &Engine, copies: usize, record: &dyn Fn(&mut Commands)) -> f64 {
    let mut c = e.commands("bench");
    for _ in 0..copies {
        record(&mut c);
    }
    let t0 = Instant::now();
    c.submit().and_then(|s| s.wait()).expect("GPU work failed");
    t0.elapsed().as_secs_f64() * 1e3 / copies as f64
}

fn peak_gflops(e: &Engine) -> f64 {
    let len = 256 * 64;
    let src = e.upload(&vec![0.5f32; 4 * len]).unwrap();
    let dst = e.storage((16 * len) as u64).unwrap();
    let (src, dst) = (TensorView::vector(&src, 0, 4 * len), TensorView::vector(&dst, 0, 4 * len));
    let mut iters = 8u32;
    loop {
        let probe = tgraph::ops::peak::FmaProbe { len, iters, x: 0.999, y: 0.001 };
        let rec = |c: &mut Commands| tgraph::ops::peak::fma(c, &probe, &src, &dst).unwrap();
        wall_ms(e, 1, &rec);
        let ms = (0..3).map(|_| wall_ms(e, 1, &rec)).fold(f64::INFINITY, f64::min);
        if ms >= 20.0 || iters >= 1 << 16 {
            let flops = len as f64 * iters as f64 * tgraph::ops::peak::FMA_FLOPS_PER_ITERATION as f64;
            return flops / (ms * 1e-3) / 1e9;
        }
        iters *= 4;
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Variant {
    CpuTuned,
    Portable(PortableGemm),
}

const VARIANTS: [Variant; 4] = [
    Variant::CpuTuned,
    Variant::Portable(PortableGemm::Tiled256),
    Variant::Portable(PortableGemm::Tiled128),
    Variant::Portable(PortableGemm::Strided),
];

fn name(v: Variant) -> &'static str {
    match v {
        Variant::CpuTuned => "cpu-tuned",
        Variant::Portable(PortableGemm::Tiled256) => "tiled-256",
        Variant::Portable(PortableGemm::Tiled128) => "tiled-128",
        Variant::Portable(PortableGemm::Strided) => "strided (old)",
    }
}

/// One product C = A·B of the three layouts: its name, m, n, k and a recorder.
struct Product {
    label: String,
    flops: f64,
    record: Box<dyn Fn(&mut Commands)>,
}

fn layer_products(e: &Engine, rows: usize, name: &str, inp: usize, out: usize) -> Vec<Product> {
    let mut flat = vec![0.01f32; out * inp + out];
    for (k, v) in flat.iter_mut().enumerate() {
        *v = ((k % 97) as f32 - 48.0) * 1e-3;
    }
    let params = e.upload(&flat).unwrap();
    let grads = e.upload(&vec![0.0f32; flat.len()]).unwrap();
    let x = Tensor::from_host(e, &vec![0.5; rows * inp], rows, inp).unwrap();
    let dy = Tensor::from_host(e, &vec![0.25; rows * out], rows, out).unwrap();
    let y = Tensor::empty(e, rows, out).unwrap();
    let dx = Tensor::empty(e, rows, inp).unwrap();
    let (xv, dyv) = (x.view(), dy.view());
    let (yv, dxv) = (y.view(), dx.view());
    let flops = 2.0 * (rows * inp * out) as f64;
    let shape = format!("{rows}x{inp}->{out}");
    let layer = |buf| Linear::row_major(buf, 0, [out, inp], Some(out * inp));
    let (p1, p2, p3, g3) = (layer(&params), layer(&params), params.clone(), layer(&grads));
    let (xv2, dyv2) = (xv.clone(), dyv.clone());
    vec![
        Product {
            label: format!("{name} forward {shape}"),
            flops,
            record: Box::new(move |c| linear::forward(c, &xv, &p1, &yv, &linear::Epilogue::None).unwrap()),
        },
        Product {
            label: format!("{name} dX"),
            flops,
            record: Box::new(move |c| {
                linear::backward_input(c, &dyv, &p2, &GradOut::write(dxv.clone())).unwrap()
            }),
        },
        Product {
            label: format!("{name} dW + db"),
            flops,
            record: Box::new(move |c| {
                let _ = &p3;
                linear::backward_weight(c, &dyv2, &xv2, &g3).unwrap()
            }),
        },
    ]
}

fn main() {
    let rounds: usize = std::env::args().skip(1).find_map(|a| a.parse().ok()).unwrap_or(3);
    // SAFETY: before any GPU is opened, on the only thread.
    unsafe { tgraph::gpu::quiet_device_select_without_display() };
    let cpu = Engine::new().expect("no adapter");
    let portable =
        Engine::with_options(EngineOptions { linear: Some(LinearPath::Portable), ..Default::default() })
            .expect("no adapter");
    println!("adapter: {} ({:?} path by default)", cpu.adapter().label(), cpu.linear_path());
    let layout = BatchLayout::uniform(22, 8).unwrap();
    let rows = layout.num_rows(Repr::PairT);
    let cams = layout.num_cameras();
    let mut products: Vec<(usize, Product)> = Vec::new();
    for (k, e) in [&cpu, &portable].into_iter().enumerate() {
        for (name, inp, out) in HeadConfig::official(Repr::PairT).layers().into_iter().skip(1) {
            products.extend(layer_products(e, rows, name, inp, out).into_iter().map(|p| (k, p)));
        }
        // The factorised embedding's per-camera projection: one half of W, cams x 2096 -> 1024.
        products.extend(layer_products(e, cams, "embed half", 2096, 1024).into_iter().map(|p| (k, p)));
    }
    let peak = peak_gflops(&cpu);
    println!("FMA probe: {peak:.1} GFLOP/s; {rounds} rounds, fastest");
    let half = products.len() / 2;
    for i in 0..half {
        let mut best = [f64::INFINITY; 4];
        for round in 0..=rounds {
            for (v, variant) in VARIANTS.iter().enumerate() {
                let (e, p) = match variant {
                    Variant::CpuTuned => (cpu.clone(), &products[i].1),
                    Variant::Portable(g) => (
                        portable.with_overrides(KernelOverrides {
                            portable_gemm: Some(*g),
                            ..Default::default()
                        }),
                        &products[half + i].1,
                    ),
                };
                let single = wall_ms(&e, 1, &*p.record);
                let copies = ((50.0 / single.max(1e-3)).ceil() as usize).clamp(1, 20);
                let ms = wall_ms(&e, copies, &*p.record);
                // Round 0 warms up (pipelines, the pool, the CPU path's background tier).
                if round > 0 {
                    best[v] = best[v].min(ms);
                } else {
                    cpu.finish_background_compiles();
                }
            }
        }
        let cols: Vec<String> = VARIANTS
            .iter()
            .zip(best)
            .map(|(v, ms)| {
                let gf = products[i].1.flops / (ms * 1e-3) / 1e9;
                format!("{} {ms:.2} ms {gf:.1} GF/s {:.0}%", name(*v), 100.0 * gf / peak)
            })
            .collect();
        println!("{:<40} {}", products[i].1.label, cols.join(" | "));
    }
}
