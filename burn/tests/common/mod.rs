#![allow(dead_code)]
//! Batches of cameras looking at the origin, their observations, and a small Burn backbone.
use burn::module::Param;
use burn::nn::Linear;
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor, TensorData};
use glam::DVec3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tgraph::geometry::targets::{build_targets, TargetOptions};
use tgraph::geometry::Pose;
use tgraph::{AdamWConfig, BatchLayout, Repr};
use tgraph_burn::reference::AdamWState;

pub const OBS: usize = 12;
pub const HID: usize = 16;

/// One batch: layout, observations `[N, OBS]`, targets and mask.
pub struct Batch {
    pub layout: BatchLayout,
    pub obs: Vec<f32>,
    pub targets: Vec<f32>,
    pub mask: Vec<f32>,
}

/// Sequences of `ns[s]` cameras around the origin (ragged when the `ns` differ).
pub fn batch(rng: &mut ChaCha8Rng, ns: &[usize], repr: Repr) -> Batch {
    let mut offsets = vec![0];
    for n in ns {
        offsets.push(offsets.last().unwrap() + n);
    }
    let total = *offsets.last().unwrap();
    let layout = BatchLayout::new(&offsets, total).unwrap();
    let mut poses = Vec::new();
    let mut obs = Vec::new();
    for _ in 0..total {
        let eye =
            DVec3::new(rng.random_range(-1.0..1.0), rng.random_range(-0.5..0.5), rng.random_range(-1.0..1.0))
                .normalize_or(DVec3::X)
                * rng.random_range(2.0..4.0);
        let pose = Pose::look_at(eye, DVec3::ZERO, DVec3::Y).unwrap();
        let (c, a) = (pose.center(), pose.axis());
        for k in 0..OBS {
            let w = (k as f64 * 0.7).sin();
            obs.push((w * c.x + (k as f64).cos() * c.y + a.z * w + a.x) as f32 * 0.3);
        }
        poses.push(pose);
    }
    let t = build_targets(&poses, &layout, repr, &TargetOptions::default()).unwrap();
    Batch { layout, obs, targets: t.targets, mask: t.mask }
}

/// Two `Linear` layers with a ReLU between them, trained by PyTorch's AdamW.
pub struct Backbone {
    pub l1: Linear,
    pub l2: Linear,
    states: [AdamWState<2>; 2],
    bias_states: [AdamWState<1>; 2],
    steps: u64,
}

fn uniform(rng: &mut ChaCha8Rng, len: usize, fan_in: usize) -> Vec<f32> {
    let k = 1.0 / (fan_in as f32).sqrt();
    (0..len).map(|_| rng.random_range(-k..k)).collect()
}

fn linear(rng: &mut ChaCha8Rng, i: usize, o: usize, device: &Device) -> Linear {
    let w = Tensor::<2>::from_data(TensorData::new(uniform(rng, i * o, i), [i, o]), device);
    let b = Tensor::<1>::from_data(TensorData::new(uniform(rng, o, i), [o]), device);
    Linear { weight: Param::from_tensor(w), bias: Some(Param::from_tensor(b)) }
}

impl Backbone {
    /// The same weights for the same seed.
    pub fn new(seed: u64, d: usize, device: &Device) -> Backbone {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        Backbone {
            l1: linear(&mut rng, OBS, HID, device),
            l2: linear(&mut rng, HID, d, device),
            states: Default::default(),
            bias_states: Default::default(),
            steps: 0,
        }
    }

    pub fn forward(&self, obs: &[f32], device: &Device) -> Tensor<2> {
        let x = Tensor::<2>::from_data(TensorData::new(obs.to_vec(), [obs.len() / OBS, OBS]), device);
        self.l2.forward(relu(self.l1.forward(x)))
    }

    pub fn update(&mut self, grads: &burn::tensor::Gradients, cfg: &AdamWConfig) {
        self.steps += 1;
        let t = self.steps;
        for (k, l) in [&mut self.l1, &mut self.l2].into_iter().enumerate() {
            let g = l.weight.val().grad(grads).expect("a weight gradient");
            let state = &mut self.states[k];
            l.weight = l.weight.clone().map(|w| state.step(w, g, cfg, t));
            let bias = l.bias.take().expect("a bias");
            let g = bias.val().grad(grads).expect("a bias gradient");
            let state = &mut self.bias_states[k];
            l.bias = Some(bias.map(|b| state.step(b, g, cfg, t)));
        }
    }

    /// Weights and biases on the host, in order.
    pub fn values(&self) -> Vec<Vec<f32>> {
        let mut out = Vec::new();
        for l in [&self.l1, &self.l2] {
            out.push(l.weight.val().into_data().try_to_vec::<f32>().unwrap());
            out.push(l.bias.as_ref().unwrap().val().into_data().try_to_vec::<f32>().unwrap());
        }
        out
    }
}

pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

pub fn host(t: Tensor<1>) -> f32 {
    t.into_data().try_to_vec::<f32>().unwrap()[0]
}
