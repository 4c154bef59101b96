//! A tiny Burn pose model trained with `L_ori + λ · L_T-Graph`, the head through tgraph-burn.
//!
//! `cargo run -p tgraph-burn --example train`
//!
//! The model: a two-layer backbone turns each camera's observation into a feature vector, a
//! linear pose head regresses the camera centre from it (`L_ori`, mean squared error). The
//! T-Graph head trains on the same features, on Burn's wgpu device: its gradient flows back
//! into the backbone through Burn's autodiff graph.
use burn::nn::{Linear, LinearConfig};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor, TensorData};
use glam::DVec3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tgraph::geometry::targets::{build_targets, TargetOptions};
use tgraph::geometry::Pose;
use tgraph::{AdamWConfig, BatchLayout, HeadConfig, Repr};
use tgraph_burn::reference::AdamWState;
use tgraph_burn::{SharedDevice, TGraphLoss};

const OBS: usize = 24; // observation size per camera (stands in for an image)
const D: usize = 32; // feature size the backbone produces

/// `b` sequences of `n` cameras looking at the origin: layout, observations, centres, poses.
fn batch(rng: &mut ChaCha8Rng, b: usize, n: usize) -> (BatchLayout, Vec<f32>, Vec<f32>, Vec<Pose>) {
    let (mut obs, mut centres, mut poses) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..b * n {
        let eye =
            DVec3::new(rng.random_range(-1.0..1.0), rng.random_range(-0.5..0.5), rng.random_range(-1.0..1.0))
                .normalize_or(DVec3::X)
                * rng.random_range(2.0..4.0);
        let pose = Pose::look_at(eye, DVec3::ZERO, DVec3::Y).unwrap_or(Pose::IDENTITY);
        let (c, a) = (pose.center(), pose.axis());
        for k in 0..OBS {
            let w = (k as f64 * 0.7).sin();
            obs.push((w * c.x + (k as f64).cos() * c.y + a.z * w + a.x) as f32 * 0.3);
        }
        centres.extend([c.x as f32, c.y as f32, c.z as f32].map(|v| v * 0.3));
        poses.push(pose);
    }
    (BatchLayout::uniform(b, n).expect("n ≥ 2"), obs, centres, poses)
}

struct Model {
    layers: [Linear; 3], // backbone (2) and pose head (1)
    weights: [AdamWState<2>; 3],
    biases: [AdamWState<1>; 3],
    steps: u64,
}

impl Model {
    fn new(device: &Device) -> Model {
        Model {
            layers: [
                LinearConfig::new(OBS, 64).init(device),
                LinearConfig::new(64, D).init(device),
                LinearConfig::new(D, 3).init(device),
            ],
            weights: Default::default(),
            biases: Default::default(),
            steps: 0,
        }
    }

    /// Features `[N, D]` and predicted centres `[N, 3]`.
    fn forward(&self, obs: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let f = self.layers[1].forward(relu(self.layers[0].forward(obs)));
        let c = self.layers[2].forward(f.clone());
        (f, c)
    }

    fn update(&mut self, grads: &burn::tensor::Gradients, cfg: &AdamWConfig) {
        self.steps += 1;
        for (k, l) in self.layers.iter_mut().enumerate() {
            let (t, ws, bs) = (self.steps, &mut self.weights[k], &mut self.biases[k]);
            if let Some(g) = l.weight.val().grad(grads) {
                l.weight = l.weight.clone().map(|w| ws.step(w, g, cfg, t));
            }
            if let Some(bias) = l.bias.take() {
                l.bias = Some(match bias.val().grad(grads) {
                    Some(g) => bias.map(|b| bs.step(b, g, cfg, t)),
                    None => bias,
                });
            }
        }
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    // One wgpu device for both: tgraph opens it, Burn registers it.
    let shared = SharedDevice::open()?;
    println!("adapter: {}", shared.engine().adapter().label());
    let device = shared.burn_device().autodiff();
    let mut config = HeadConfig::new(D, 64, 32, Repr::PairT);
    config.loss_weight = 0.1; // λ
    let tgraph = TGraphLoss::new(&shared, config)?;
    let mut model = Model::new(&device);
    let opt = AdamWConfig { lr: 3e-3, ..Default::default() };
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    for step in 0..100 {
        let (layout, obs, centres, poses) = batch(&mut rng, 8, 2 + step % 7);
        let t = build_targets(&poses, &layout, Repr::PairT, &TargetOptions::default())?;
        let n = layout.num_cameras();
        let obs = Tensor::<2>::from_data(TensorData::new(obs, [n, OBS]), &device);
        let centres = Tensor::<2>::from_data(TensorData::new(centres, [n, 3]), &device);
        let (features, pred) = model.forward(obs);
        let l_ori = (pred - centres).powi_scalar(2).mean();
        let l_tgraph = tgraph.forward(features, &layout, &t.targets, &t.mask)?; // λ · L_T-Graph
        let total = l_ori.clone() + l_tgraph.clone();
        let grads = total.backward();
        model.update(&grads, &opt);
        if step % 10 == 0 || step == 99 {
            let read = |x: Tensor<1>| x.into_data().try_to_vec::<f32>().map(|v| v[0]).unwrap_or(f32::NAN);
            println!(
                "step {step:3}  n = {}  L_ori {:.4}  λ·L_T-Graph {:.4}",
                layout.n(0),
                read(l_ori),
                read(l_tgraph)
            );
        }
    }
    Ok(())
}
