//! tgraph on a device the host owns, opened the way an embedding library opens its own:
//! default features and limits (so no subgroups, no timestamps, 128 MiB bindings), the
//! host's own device-lost callback, features in a sub-allocation of a host buffer. The head
//! must train there exactly as PyTorch does (the committed replay fixtures).
mod common;
use common::*;
use std::sync::{Arc, Mutex};
use tgraph::gpu::LinearPath;
use tgraph::io::TensorFile;
use tgraph::{Engine, FeatureGrad, Features, StepOptions, TGraphHead};
use tgraph_lab::replay::ReplayInput;

/// A host's device: its own instance (primary backends, as a renderer or a training
/// library would ask for), the default adapter, `DeviceDescriptor::default()`.
fn host_device() -> (wgpu::Device, wgpu::Queue) {
    quiet_display_probe();
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
    desc.backends = wgpu::Backends::from_env().unwrap_or(wgpu::Backends::PRIMARY);
    let instance = wgpu::Instance::new(desc);
    let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions::default()))
        .expect("a primary-backend adapter for the host (lavapipe on a machine without a GPU)");
    pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor::default())).expect("a default device")
}

/// The host's record of its device-lost callback.
type LostLog = Arc<Mutex<Vec<wgpu::DeviceLostReason>>>;

fn host_engine() -> (Engine, LostLog) {
    let (device, queue) = host_device();
    let log: LostLog = Arc::default();
    let sink = log.clone();
    device.set_device_lost_callback(move |reason, _| sink.lock().unwrap().push(reason));
    let engine = Engine::from_device(device, queue).unwrap();
    (engine, log)
}

/// `data` at byte `offset` of a host buffer, with NaNs around it.
fn sub_allocation(e: &Engine, data: &[f32], offset: u64) -> wgpu::Buffer {
    let mut words = vec![f32::NAN; offset as usize / 4 + data.len() + 16];
    words[offset as usize / 4..][..data.len()].copy_from_slice(data);
    let buf = e.device().create_buffer(&wgpu::BufferDescriptor {
        label: Some("host arena"),
        size: (words.len() * 4) as u64,
        usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    });
    e.queue().write_buffer(&buf, 0, bytemuck::cast_slice(&words));
    buf
}

#[test]
fn the_engine_uses_what_the_host_enabled_and_nothing_more() {
    let (e, _) = host_engine();
    assert!(!e.features().contains(wgpu::Features::SUBGROUP));
    assert!(!e.has_timestamps());
    assert_ne!(e.linear_path(), LinearPath::CpuSubgroup, "subgroup kernels on a device without subgroups");
    assert_eq!(
        e.limits().max_storage_buffer_binding_size,
        wgpu::Limits::default().max_storage_buffer_binding_size
    );
}

#[test]
fn the_head_matches_pytorch_on_a_host_device() {
    let (e, _) = host_engine();
    let dir = common::repo("tests/fixtures");
    let names = ["pair_t_mean_adamw", "pair_t_sum_ragged", "relative_t_mean_betas", "relative_t_sum_ragged"];
    for name in names {
        let path = dir.join(format!("{name}.in.safetensors"));
        let input = ReplayInput::read(&path).unwrap();
        let file = TensorFile::read(&path).unwrap();
        let want = TensorFile::read(dir.join(format!("{name}.expected.safetensors"))).unwrap();
        let mut head = TGraphHead::new(&e, input.config.clone()).unwrap();
        tgraph::checkpoint::load_params(&mut head, &file, "").unwrap();
        // The host model's features: a sub-allocation of a larger buffer of its own.
        let arena = sub_allocation(&e, &input.features, 512);
        let f = Features::Device { buffer: &arena, offset: 512 };
        let (_, grad_features, grads) =
            head.gradients(&input.layout, f, &input.targets, &input.mask).unwrap();
        let (_, gf) = want.f64("grad.features").unwrap();
        assert_close(&format!("{name}: grad.features"), &grad_features, &gf, 1e-4);
        for (pname, _, g) in &grads {
            let (_, w) = want.f64(&format!("grad.{pname}")).unwrap();
            assert_close(&format!("{name}: grad.{pname}"), g, &w, 1e-4);
        }
        let (_, loss) = want.f64("loss").unwrap();
        assert_eq!(loss.len(), input.steps, "{name}: steps");
        let opts = StepOptions { read_loss: true, feature_grad: FeatureGrad::Device, check_finite: true };
        for (k, want_loss) in loss.iter().enumerate() {
            let out = head.step(&input.layout, f, &input.targets, &input.mask, &opts).unwrap();
            let got = out.loss.unwrap() as f64;
            let rel = (got - want_loss).abs() / want_loss.abs().max(1e-30);
            assert!(rel <= 1e-5, "{name}: loss at step {k}: {got} vs {want_loss} (rel {rel:.2e})");
            if k == 0 {
                // dL/dF left on the device, for the host model to bind: the same gradient.
                let g = out.grad_tensor.expect("a device gradient").to_host(&e).unwrap();
                assert_close(&format!("{name}: step 0 grad_tensor"), &g, &gf, 1e-4);
            }
        }
        for (pname, _, p) in &head.params().values().unwrap() {
            let (_, w) = want.f64(&format!("final.{pname}")).unwrap();
            assert_close(&format!("{name}: final.{pname}"), p, &w, 1e-5);
        }
    }
}

#[test]
fn the_hosts_device_lost_callback_stays_the_hosts() {
    let (e, log) = host_engine();
    let b = tgraph::BatchLayout::uniform(1, 3).unwrap();
    let cfg = tgraph::HeadConfig::new(4, 8, 8, tgraph::Repr::PairT);
    let mut head = TGraphHead::new(&e, cfg).unwrap();
    let features = vec![0.5f32; 12];
    let rows = b.num_rows(tgraph::Repr::PairT);
    let (targets, mask) = (vec![0.1f32; 3 * rows], vec![1.0f32; rows]);
    head.step(&b, Features::Host(&features), &targets, &mask, &StepOptions::default()).unwrap();
    assert!(log.lock().unwrap().is_empty(), "the host's callback ran while the device was fine");
    // The host ends its device: its own callback hears of it (tgraph did not replace it),
    // and tgraph's next call fails instead of panicking or hanging.
    e.device().destroy();
    let _ = e.device().poll(wgpu::PollType::wait_indefinitely());
    assert_eq!(*log.lock().unwrap(), vec![wgpu::DeviceLostReason::Destroyed]);
    let opts = StepOptions { read_loss: true, ..Default::default() };
    assert!(head.step(&b, Features::Host(&features), &targets, &mask, &opts).is_err());
}
