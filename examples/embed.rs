//! Adding T-Graph to a pose estimator of your own: the pattern to copy.
//!
//! A host model turns each camera's observation into a feature vector. Every training step
//! hands the features to the T-Graph head together with the batch layout and the targets
//! (built from the ground-truth poses), gets back the T-Graph loss and dL/dfeatures, and
//! back-propagates that gradient into the host model. Two variants:
//!
//! * `cargo run --release --example embed` — the host model lives on the CPU (any framework):
//!   features go in as a host slice, dL/dfeatures comes back as a `Vec<f32>`.
//! * `cargo run --release --example embed -- --device` — the host model runs on the same
//!   wgpu device (here: an encoder built on tgraph's own tape): features stay on the GPU,
//!   and the encoder, the head, both backward passes and both AdamW updates are one submission.
use glam::DVec3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tgraph::geometry::targets::{build_targets, TargetOptions};
use tgraph::geometry::Pose;
use tgraph::{
    linear_tensors, AdamWConfig, BatchLayout, Engine, FeatureGrad, Features, HeadConfig, ParamSet, Repr,
    StepOptions, TGraphHead, Tape, Tensor,
};

const OBS: usize = 24; // observation size per camera (stands in for an image)
const D: usize = 32; // feature size the host model produces

/// A batch of `b` sequences of `n` cameras looking at the origin, and their observations.
fn batch(rng: &mut ChaCha8Rng, b: usize, n: usize) -> (BatchLayout, Vec<Pose>, Vec<f32>) {
    let mut poses = Vec::new();
    let mut obs = Vec::new();
    for _ in 0..b * n {
        let eye =
            DVec3::new(rng.random_range(-1.0..1.0), rng.random_range(-0.5..0.5), rng.random_range(-1.0..1.0))
                .normalize_or(DVec3::X)
                * rng.random_range(2.0..4.0);
        let pose = Pose::look_at(eye, DVec3::ZERO, DVec3::Y).unwrap_or(Pose::IDENTITY);
        // The observation: the camera's centre and axis, lifted by fixed random features.
        let c = pose.center();
        let a = pose.axis();
        for k in 0..OBS {
            let w = (k as f64 * 0.7).sin();
            obs.push((w * c.x + (k as f64).cos() * c.y + a.z * w + a.x) as f32 * 0.3);
        }
        poses.push(pose);
    }
    (BatchLayout::uniform(b, n).expect("n ≥ 2"), poses, obs)
}

/// Host model on the CPU: features = obs · Wᵀ, trained by plain SGD from dL/dfeatures.
fn cpu_host(engine: &Engine) -> tgraph::Result<()> {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut w: Vec<f32> = (0..D * OBS).map(|_| rng.random_range(-0.2..0.2)).collect();
    let mut head = TGraphHead::new(engine, HeadConfig::new(D, 64, 32, Repr::PairT))?;
    for step in 0..60 {
        let (layout, poses, obs) = batch(&mut rng, 8, 2 + step % 7);
        let targets = build_targets(&poses, &layout, Repr::PairT, &TargetOptions::default())?;
        let n = layout.num_cameras();
        let mut f = vec![0.0f32; n * D];
        for c in 0..n {
            for j in 0..D {
                f[c * D + j] = (0..OBS).map(|k| obs[c * OBS + k] * w[j * OBS + k]).sum();
            }
        }
        let opts =
            StepOptions { read_loss: step % 10 == 0, feature_grad: FeatureGrad::Host, ..Default::default() };
        let out = head.step(&layout, Features::Host(&f), &targets.targets, &targets.mask, &opts)?;
        // Back-propagate dL/dF into the host model (dW = dFᵀ · obs), then its own update.
        let df = out.grad_features.unwrap_or_default();
        for j in 0..D {
            for k in 0..OBS {
                let g: f32 = (0..n).map(|c| df[c * D + j] * obs[c * OBS + k]).sum();
                w[j * OBS + k] -= 0.05 * g;
            }
        }
        if let Some(loss) = out.loss {
            println!("cpu host    step {step:3}  n = {}  T-Graph loss {loss:.4}", layout.n(0));
        }
    }
    Ok(())
}

/// Host model on the same device: a two-layer encoder recorded on the tape the head uses.
fn device_host(engine: &Engine) -> tgraph::Result<()> {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut encoder = ParamSet::zeros(engine, &linear_tensors(&[("enc.0", OBS, 64), ("enc.1", 64, D)]))?;
    encoder.init_linear_uniform(&mut rng)?;
    let enc_opt = AdamWConfig { lr: 1e-3, ..Default::default() };
    let mut head = TGraphHead::new(engine, HeadConfig::new(D, 64, 32, Repr::PairT))?;
    for step in 0..60 {
        let (layout, poses, obs) = batch(&mut rng, 8, 2 + step % 7);
        let targets = build_targets(&poses, &layout, Repr::PairT, &TargetOptions::default())?;
        let mut cmds = engine.commands("host step");
        let mut tape = Tape::new(engine);
        encoder.zero_grads(&mut cmds);
        let x = tape.input(Tensor::from_host(engine, &obs, layout.num_cameras(), OBS)?, false);
        let h = tape.linear(&mut cmds, x, &encoder.linear("enc.0")?)?;
        let h = tape.leaky_relu(&mut cmds, h, 0.01)?;
        let f = tape.linear(&mut cmds, h, &encoder.linear("enc.1")?)?;
        // The host's own loss would be recorded here too; T-Graph's adds to it.
        let loss = head.record_loss(&mut tape, &mut cmds, f, &layout, &targets.targets, &targets.mask)?;
        tape.backward(&mut cmds)?;
        head.update(&mut cmds)?;
        encoder.adamw_step(&mut cmds, &enc_opt)?;
        let id = if step % 10 == 0 { Some(tape.value(loss).readback(&mut cmds)?) } else { None };
        let done = cmds.submit()?; // forward, backward and both updates: one submission
        if let Some(id) = id {
            println!(
                "device host step {step:3}  n = {}  T-Graph loss {:.4}",
                layout.n(0),
                done.read_f32(id)?[0]
            );
        }
    }
    Ok(())
}

fn main() -> tgraph::Result<()> {
    let engine = Engine::new()?;
    println!("adapter: {}", engine.adapter().label());
    let trained =
        if std::env::args().any(|a| a == "--device") { device_host(&engine) } else { cpu_host(&engine) };
    // Kernels still compiling in the background must finish before the process exits.
    tgraph::gpu::finish_background_compiles();
    trained
}
