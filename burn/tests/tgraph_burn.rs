//! tgraph-burn on lavapipe (or whatever adapter is there; fails, never skips, without one):
//! parity with the head in plain Burn ops, no host copy of the features, both ways of
//! sharing the device, errors instead of panics.
mod common;
use burn::tensor::{Tensor, TensorData};
use common::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tgraph::{AdamWConfig, FeatureGrad, Features, HeadConfig, Repr, StepOptions, TGraphHead};
use tgraph_burn::reference::{PlainBatch, PlainHead};
use tgraph_burn::{SharedDevice, TGraphLoss};

const D: usize = 8;

fn config() -> HeadConfig {
    let mut c = HeadConfig::new(D, 16, 12, Repr::PairT);
    c.loss_weight = 0.5;
    c.seed = 3;
    c
}

/// What one training run leaves: the T-Graph loss per step, the backbone and the head.
struct Run {
    losses: Vec<f32>,
    backbone: Vec<Vec<f32>>,
    head: Vec<(String, Vec<f32>)>,
}

const STEPS: usize = 8;

fn batches() -> Vec<Batch> {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    // Ragged sequences (n = 3, 4, 5 and 2, 6): the k_s scaling differs per sequence.
    (0..STEPS).map(|s| batch(&mut rng, if s % 2 == 0 { &[3, 4, 5] } else { &[2, 6] }, Repr::PairT)).collect()
}

/// The backbone trained with `L_ori + λ·L_T-Graph`, the head through tgraph-burn.
fn run_tgraph(shared: &SharedDevice) -> Run {
    let device = shared.burn_device().autodiff();
    let opt = AdamWConfig::default();
    let mut backbone = Backbone::new(5, D, &device);
    let tgraph = TGraphLoss::new(shared, config()).unwrap();
    let mut losses = Vec::new();
    for b in batches() {
        let f = backbone.forward(&b.obs, &device);
        let l_ori = f.clone().powi_scalar(2).mean().mul_scalar(0.01);
        let lt = tgraph.forward(f, &b.layout, &b.targets, &b.mask).unwrap();
        losses.push(host(lt.clone()));
        let grads = (l_ori + lt).backward();
        backbone.update(&grads, &opt);
    }
    let head = tgraph
        .with_head(|h| h.params().values().unwrap())
        .unwrap()
        .into_iter()
        .map(|(n, _, v)| (n, v))
        .collect();
    Run { losses, backbone: backbone.values(), head }
}

/// The same, with the head in plain Burn ops (same initial weights) and its own AdamW.
fn run_plain(shared: &SharedDevice) -> Run {
    let device = shared.burn_device().autodiff();
    let opt = AdamWConfig::default();
    let mut backbone = Backbone::new(5, D, &device);
    let init = TGraphHead::new(shared.engine(), config()).unwrap();
    let mut head = PlainHead::from_tgraph(&init, &device).unwrap();
    let mut losses = Vec::new();
    for b in batches() {
        let f = backbone.forward(&b.obs, &device);
        let l_ori = f.clone().powi_scalar(2).mean().mul_scalar(0.01);
        let pb = PlainBatch::new(&b.layout, &head.config, &b.targets, &b.mask, &device).unwrap();
        let lt = head.loss(f, &pb);
        losses.push(host(lt.clone()));
        let grads = (l_ori + lt).backward();
        backbone.update(&grads, &opt);
        head.update(&grads).unwrap();
    }
    let mut out = Vec::new();
    for (k, name) in tgraph::LAYER_NAMES.iter().enumerate() {
        out.push((
            format!("{name}.weight"),
            head.weights[k].value.clone().into_data().try_to_vec::<f32>().unwrap(),
        ));
        out.push((
            format!("{name}.bias"),
            head.biases[k].value.clone().into_data().try_to_vec::<f32>().unwrap(),
        ));
    }
    Run { losses, backbone: backbone.values(), head: out }
}

/// Parity: loss curve, backbone and head parameters after 8 steps, within 2e-5 (f32 rounding
/// of two different sets of kernels; the losses are O(0.1), the parameters O(0.3)).
#[test]
fn training_through_tgraph_burn_equals_the_head_in_plain_burn_ops() {
    let shared = SharedDevice::open().unwrap();
    let a = run_tgraph(&shared);
    let b = run_plain(&shared);
    println!("tgraph-burn losses {:?}", a.losses);
    println!("plain Burn losses  {:?}", b.losses);
    let dl = max_abs_diff(&a.losses, &b.losses);
    // The loss must move (the step trains) for the comparison to mean anything.
    assert!((a.losses[0] - a.losses[STEPS - 2]).abs() > 1e-3, "losses {:?}", a.losses);
    let db = a.backbone.iter().zip(&b.backbone).map(|(x, y)| max_abs_diff(x, y)).fold(0.0, f32::max);
    let mut dh = 0.0f32;
    for (name, v) in &b.head {
        let (_, w) = a.head.iter().find(|(n, _)| n == name).unwrap();
        dh = dh.max(max_abs_diff(v, w));
    }
    let moved = a
        .backbone
        .iter()
        .zip(Backbone::new(5, D, &shared.burn_device()).values())
        .map(|(x, y)| max_abs_diff(x, &y))
        .fold(0.0, f32::max);
    println!("max |Δ| loss {dl:.2e}  backbone {db:.2e} (moved {moved:.2e})  head {dh:.2e}");
    assert!(moved > 1e-3, "the backbone did not train");
    assert!(dl < 2e-5, "loss curves differ by {dl}");
    assert!(db < 2e-5, "backbone parameters differ by {db}");
    assert!(dh < 2e-5, "head parameters differ by {dh}");
}

/// The step reads Burn's buffer in place: it writes exactly `N·D·4` bytes fewer from the
/// host than the same step with host features, and creates no buffer once warm.
#[test]
fn the_features_never_cross_the_host() {
    let shared = SharedDevice::open().unwrap();
    let engine = shared.engine().clone();
    let device = shared.burn_device().autodiff();
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let b = batch(&mut rng, &[3, 4, 5], Repr::PairT);
    let n = b.layout.num_cameras();
    let tgraph = TGraphLoss::new(&shared, config()).unwrap();
    let features = Tensor::<2>::from_data(TensorData::new(b.obs[..n * D].to_vec(), [n, D]), &device);
    let step = |t: &TGraphLoss| {
        let f = features.clone().require_grad();
        let l = t.forward(f.clone(), &b.layout, &b.targets, &b.mask).unwrap();
        let g = l.backward();
        f.grad(&g).unwrap()
    };
    for _ in 0..2 {
        step(&tgraph); // warm: layouts, pools
    }
    shared.burn_device().sync().unwrap();
    let (up0, created0) = (engine.bytes_uploaded(), engine.buffers_created());
    let grad = step(&tgraph);
    let via_burn = engine.bytes_uploaded() - up0;
    assert_eq!(engine.buffers_created(), created0, "a warm step through Burn created buffers");
    assert_eq!(grad.dims(), [n, D]);

    let host_f = features.clone().into_data().try_to_vec::<f32>().unwrap();
    let opts = StepOptions { feature_grad: FeatureGrad::Device, ..Default::default() };
    let up1 = engine.bytes_uploaded();
    tgraph
        .with_head(|h| h.step(&b.layout, Features::Host(&host_f), &b.targets, &b.mask, &opts).unwrap())
        .unwrap();
    let via_host = engine.bytes_uploaded() - up1;
    println!("bytes written from the host per step: {via_burn} through Burn, {via_host} with host features");
    assert_eq!(via_host - via_burn, (n * D * 4) as u64);
}

/// Both ways of sharing: the loss and λ·dL/dfeatures through Burn equal tgraph's own
/// `gradients` on host features (a second head with the same seed), with the features sliced
/// out of a larger Burn tensor (NaNs around them).
fn check_against_tgraph(shared: &SharedDevice) {
    let device = shared.burn_device().autodiff();
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let b = batch(&mut rng, &[4, 2, 3], Repr::PairT);
    let n = b.layout.num_cameras();
    let host_f: Vec<f32> = b.obs[..n * D].to_vec();
    // Rows 3.. of a larger tensor, NaNs in the rows before: a read from the wrong place fails.
    let mut padded = vec![f32::NAN; 3 * D];
    padded.extend(&host_f);
    let big = Tensor::<2>::from_data(TensorData::new(padded, [n + 3, D]), &device);
    let f = big.slice([3..n + 3, 0..D]).require_grad();
    let tgraph = TGraphLoss::new(shared, config()).unwrap();
    let l = tgraph.forward(f.clone(), &b.layout, &b.targets, &b.mask).unwrap();
    let grads = l.clone().backward();
    let df = f.grad(&grads).unwrap().into_data().try_to_vec::<f32>().unwrap();
    let mut twin = TGraphHead::new(shared.engine(), config()).unwrap();
    let (loss, want_df, _) = twin.gradients(&b.layout, Features::Host(&host_f), &b.targets, &b.mask).unwrap();
    let got = host(l);
    assert!((got - 0.5 * loss).abs() < 1e-6, "loss {got} vs λ·{loss}");
    let d = max_abs_diff(&df, &want_df);
    assert!(d < 1e-7, "dL/dfeatures differ by {d}");
    assert!(want_df.iter().any(|v| v.abs() > 1e-4));
}

#[test]
fn tgraph_opens_the_device_and_burn_registers_it() {
    check_against_tgraph(&SharedDevice::open().unwrap());
}

#[test]
fn burn_opens_the_device_and_tgraph_wraps_it() {
    let shared = SharedDevice::from_burn(&burn::backend::wgpu::WgpuDevice::default()).unwrap();
    check_against_tgraph(&shared);
}

#[test]
fn bad_input_is_an_error_not_a_panic() {
    let shared = SharedDevice::open().unwrap();
    let device = shared.burn_device().autodiff();
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let b = batch(&mut rng, &[3, 3], Repr::PairT);
    let tgraph = TGraphLoss::new(&shared, config()).unwrap();
    let wrong = Tensor::<2>::zeros([5, D], &device).require_grad();
    let e = tgraph.forward(wrong, &b.layout, &b.targets, &b.mask).unwrap_err();
    assert!(e.to_string().contains("[5, 8]"), "{e}");
    let f = Tensor::<2>::zeros([6, D], &device).require_grad();
    let e = tgraph.forward(f, &b.layout, &b.targets[..9], &b.mask).unwrap_err();
    println!("{e}");
    assert!(e.to_string().contains("targets"), "{e}");
}
