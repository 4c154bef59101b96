//! The head as a host training loop uses it: the step API, device-buffer features,
//! optional readbacks, checkpoints and resuming.
mod common;
use common::*;
use tgraph::io::{TensorFile, TensorWriter, WriteStage};
use tgraph::{BatchLayout, FeatureGrad, Features, HeadConfig, Repr, StepOptions, TGraphHead};

struct Batch {
    layout: BatchLayout,
    features: Vec<f32>,
    targets: Vec<f32>,
    mask: Vec<f32>,
}

fn batch(repr: Repr, seed: u64) -> Batch {
    let layout = BatchLayout::new(&[0, 3, 7, 9], 9).unwrap();
    let mut r = rng(seed);
    let (features, _) = rand_vec(&mut r, 9 * 6);
    let rows = layout.num_rows(repr);
    let (targets, _) = rand_vec(&mut r, rows * 3);
    let mask = (0..rows).map(|k| (k % 7 != 3) as u8 as f32).collect();
    Batch { layout, features, targets, mask }
}

fn config(repr: Repr) -> HeadConfig {
    let mut c = HeadConfig::new(6, 10, 7, repr);
    c.adamw.lr = 1e-2;
    c.seed = 7;
    c
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

#[test]
fn device_buffer_features_match_host_features_bitwise() {
    let e = engine();
    for repr in [Repr::PairT, Repr::RelativeT] {
        let b = batch(repr, 1);
        let mut host = TGraphHead::new(e, config(repr)).unwrap();
        let mut dev = TGraphHead::new(e, config(repr)).unwrap();
        // A buffer the host model owns on the shared device.
        let buf = e.device().create_buffer(&wgpu::BufferDescriptor {
            label: Some("host features"),
            size: (b.features.len() * 4) as u64,
            usage: wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        e.queue().write_buffer(&buf, 0, bytemuck::cast_slice(&b.features));
        for _ in 0..3 {
            let oh = StepOptions { read_loss: true, feature_grad: FeatureGrad::Host, ..Default::default() };
            let od = StepOptions { read_loss: true, feature_grad: FeatureGrad::Device, ..Default::default() };
            let a = host.step(&b.layout, Features::Host(&b.features), &b.targets, &b.mask, &oh).unwrap();
            let d = dev.step(&b.layout, Features::device(&buf), &b.targets, &b.mask, &od).unwrap();
            assert_eq!(a.loss.unwrap().to_bits(), d.loss.unwrap().to_bits(), "{repr}: loss");
            let g_dev = d.grad_tensor.expect("device gradient").to_host(e).unwrap();
            assert_eq!(bits(a.grad_features.as_ref().unwrap()), bits(&g_dev), "{repr}: dL/dfeatures");
        }
        assert_eq!(bits(&host.params().flat_values().unwrap()), bits(&dev.params().flat_values().unwrap()));
    }
}

/// A host buffer holding `features` at byte `offset`, with other data around them (as a
/// sub-allocation of a host library's larger buffer has).
fn host_buffer(e: &tgraph::Engine, features: &[f32], offset: u64, usage: wgpu::BufferUsages) -> wgpu::Buffer {
    let size = offset + (features.len() * 4) as u64 + 64;
    let mut words = vec![f32::NAN; (size / 4) as usize];
    let at = (offset / 4) as usize;
    words[at..at + features.len()].copy_from_slice(features);
    let buf = e.device().create_buffer(&wgpu::BufferDescriptor {
        label: Some("host arena"),
        size,
        usage: usage | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    });
    e.queue().write_buffer(&buf, 0, bytemuck::cast_slice(&words));
    buf
}

#[test]
fn device_features_at_an_offset_match_host_features_bitwise() {
    let e = engine();
    let usage = wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC;
    let b = batch(Repr::PairT, 5);
    let step = StepOptions { read_loss: true, feature_grad: FeatureGrad::Host, ..Default::default() };
    // 256: the usual sub-allocation alignment; 4: the smallest the copy allows. NaNs around
    // the features catch a read from the wrong place.
    for offset in [256u64, 4] {
        let buf = host_buffer(e, &b.features, offset, usage);
        let mut host = TGraphHead::new(e, config(Repr::PairT)).unwrap();
        let mut dev = TGraphHead::new(e, config(Repr::PairT)).unwrap();
        let f = Features::Device { buffer: &buf, offset };
        for _ in 0..2 {
            let a = host.step(&b.layout, Features::Host(&b.features), &b.targets, &b.mask, &step).unwrap();
            let d = dev.step(&b.layout, f, &b.targets, &b.mask, &step).unwrap();
            assert_eq!(a.loss.unwrap().to_bits(), d.loss.unwrap().to_bits(), "offset {offset}: loss");
            assert_eq!(bits(&a.grad_features.unwrap()), bits(&d.grad_features.unwrap()), "offset {offset}");
        }
        assert_eq!(bits(&host.params().flat_values().unwrap()), bits(&dev.params().flat_values().unwrap()));
        let p_host = host.predict(&b.layout, Features::Host(&b.features)).unwrap();
        assert_eq!(bits(&p_host), bits(&dev.predict(&b.layout, f).unwrap()), "offset {offset}: predict");
        let g_host = host.gradients(&b.layout, Features::Host(&b.features), &b.targets, &b.mask).unwrap();
        let g_dev = dev.gradients(&b.layout, f, &b.targets, &b.mask).unwrap();
        assert_eq!((g_host.0.to_bits(), bits(&g_host.1)), (g_dev.0.to_bits(), bits(&g_dev.1)));
    }
}

#[test]
fn bad_device_feature_offsets_are_clear_errors_that_change_nothing() {
    let e = engine();
    let b = batch(Repr::PairT, 6);
    let bytes = (b.features.len() * 4) as u64;
    let usage = wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC;
    let buf = host_buffer(e, &b.features, 256, usage); // 256 + bytes + 64 bytes long
    let mut head = TGraphHead::new(e, config(Repr::PairT)).unwrap();
    let before = bits(&head.params().flat_values().unwrap());
    let opts = StepOptions::default();
    let mut err = |f: Features| head.step(&b.layout, f, &b.targets, &b.mask, &opts).unwrap_err().to_string();
    let e1 = err(Features::Device { buffer: &buf, offset: 258 });
    assert!(e1.contains("258") && e1.contains("multiple of 4"), "{e1}");
    // Past the end by one word: 256 + 64 + 4 leaves 60 bytes after the features, not 64.
    let end = 256 + 64 + 4;
    let e2 = err(Features::Device { buffer: &buf, offset: end });
    let need = format!("≥ {}", end + bytes);
    assert!(e2.contains(&end.to_string()) && e2.contains(&need), "{e2}");
    assert!(err(Features::Device { buffer: &buf, offset: u64::MAX - 3 }).contains("offset"));
    let storage_only = host_buffer(e, &b.features, 256, wgpu::BufferUsages::STORAGE);
    let e3 = err(Features::Device { buffer: &storage_only, offset: 256 });
    assert!(e3.contains("COPY_SRC"), "{e3}");
    // The last valid offset works.
    let ok = Features::Device { buffer: &buf, offset: 256 + 64 };
    head.predict(&b.layout, ok).unwrap();
    assert_eq!(bits(&head.params().flat_values().unwrap()), before, "a rejected step changed the head");
}

/// A batch of `b` sequences of `n` cameras each (the head of [`config`]).
fn uniform_batch(repr: Repr, b: usize, n: usize, seed: u64) -> Batch {
    let layout = BatchLayout::uniform(b, n).unwrap();
    let mut r = rng(seed);
    let (features, _) = rand_vec(&mut r, b * n * 6);
    let rows = layout.num_rows(repr);
    let (targets, _) = rand_vec(&mut r, rows * 3);
    Batch { layout, features, targets, mask: vec![1.0; rows] }
}

#[test]
fn a_loop_whose_n_changes_every_step_creates_nothing_once_each_n_has_run() {
    // A T-Graph training loop draws n per batch: once each shape has run one step, later steps
    // of any shape, in any order, find their buffers and bind groups again (src/gpu/pool.rs).
    // Host and device features, fused and unfused, dL/dF on the device (dropped by the caller
    // before the next step) and read back.
    for (fused, device, grad) in [
        (true, false, FeatureGrad::Device),
        (false, true, FeatureGrad::Host),
        (true, true, FeatureGrad::None),
    ] {
        let e = quiet_engine().unwrap(); // own engine: other tests must not disturb the counters
        let mut head = TGraphHead::new(&e, config(Repr::PairT)).unwrap();
        head.set_fused(fused);
        let batches: Vec<Batch> = (2..=8).map(|n| uniform_batch(Repr::PairT, 3, n, n as u64)).collect();
        let buffers: Vec<wgpu::Buffer> = batches
            .iter()
            .map(|b| {
                host_buffer(&e, &b.features, 0, wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC)
            })
            .collect();
        let opts = StepOptions { read_loss: true, feature_grad: grad, ..Default::default() };
        let mut run = |order: &mut dyn Iterator<Item = usize>| {
            for k in order {
                let b = &batches[k];
                let f = if device { Features::device(&buffers[k]) } else { Features::Host(&b.features) };
                head.step(&b.layout, f, &b.targets, &b.mask, &opts).unwrap();
            }
        };
        run(&mut (0..batches.len()));
        let (buffers_before, groups_before) = (e.buffers_created(), e.bind_groups_created());
        // In order, in reverse, and in a scrambled order.
        run(&mut (0..batches.len()));
        run(&mut (0..batches.len()).rev());
        run(&mut [3, 0, 6, 2, 5, 1, 4, 4, 0].into_iter());
        let what = format!("fused {fused}, device features {device}, dL/dF {grad:?}");
        assert_eq!(e.buffers_created(), buffers_before, "{what}: later steps created GPU buffers");
        assert_eq!(e.bind_groups_created(), groups_before, "{what}: later steps created bind groups");
    }
}

#[test]
fn skipping_readbacks_changes_no_number() {
    let e = engine();
    let b = batch(Repr::PairT, 2);
    let mut a = TGraphHead::new(e, config(Repr::PairT)).unwrap();
    let mut q = TGraphHead::new(e, config(Repr::PairT)).unwrap();
    for k in 0..6 {
        let loud = StepOptions { read_loss: true, feature_grad: FeatureGrad::Host, check_finite: true };
        a.step(&b.layout, Features::Host(&b.features), &b.targets, &b.mask, &loud).unwrap();
        let quiet = StepOptions { read_loss: k % 3 == 2, ..Default::default() };
        q.step(&b.layout, Features::Host(&b.features), &b.targets, &b.mask, &quiet).unwrap();
    }
    assert_eq!(bits(&a.params().flat_values().unwrap()), bits(&q.params().flat_values().unwrap()));
    assert_eq!(a.last_loss().unwrap().unwrap().to_bits(), q.last_loss().unwrap().unwrap().to_bits());
}

#[test]
fn a_warm_step_allocates_nothing_and_submits_once() {
    // Fused (the default) and unfused: the separate element-wise passes' buffers come back
    // to the pool too, and every dispatch binds a bind group cached by an earlier step.
    for fused in [true, false] {
        let e = quiet_engine().unwrap(); // own engine: other tests must not disturb the counters
        let b = batch(Repr::PairT, 3);
        let mut head = TGraphHead::new(&e, config(Repr::PairT)).unwrap();
        head.set_fused(fused);
        let opts = StepOptions { feature_grad: FeatureGrad::Device, ..Default::default() };
        for _ in 0..3 {
            head.step(&b.layout, Features::Host(&b.features), &b.targets, &b.mask, &opts).unwrap();
        }
        let (buffers, submits) = (e.buffers_created(), e.submissions());
        let groups = e.bind_groups_created();
        assert!(groups > 0, "the warm-up steps created no bind group: the counter counts nothing");
        for _ in 0..5 {
            head.step(&b.layout, Features::Host(&b.features), &b.targets, &b.mask, &opts).unwrap();
        }
        assert_eq!(e.buffers_created(), buffers, "a warmed-up step created GPU buffers (fused: {fused})");
        assert_eq!(e.bind_groups_created(), groups, "a warmed-up step created bind groups (fused: {fused})");
        assert_eq!(
            e.submissions(),
            submits + 5,
            "a step must be exactly one queue submission (fused: {fused})"
        );
    }
}

#[test]
fn device_features_are_not_written_from_the_host() {
    let e = quiet_engine().unwrap(); // own engine: other tests must not disturb the counter
    let b = batch(Repr::PairT, 3);
    let buf = host_buffer(&e, &b.features, 256, wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC);
    let mut head = TGraphHead::new(&e, config(Repr::PairT)).unwrap();
    let opts = StepOptions { feature_grad: FeatureGrad::Device, ..Default::default() };
    let mut written = |f: Features| {
        let before = e.bytes_uploaded();
        head.step(&b.layout, f, &b.targets, &b.mask, &opts).unwrap();
        e.bytes_uploaded() - before
    };
    written(Features::Host(&b.features)); // warm: the layout's index
    let host = written(Features::Host(&b.features));
    let device = written(Features::Device { buffer: &buf, offset: 256 });
    assert_eq!(host - device, (b.features.len() * 4) as u64);
    // What is left: the targets, the mask and the dispatch parameters.
    assert!(device >= (b.targets.len() + b.mask.len()) as u64 * 4);
}

#[test]
fn checkpoint_round_trip_and_resume_are_exact() {
    let e = engine();
    let dir = tempfile::tempdir().unwrap();
    for repr in [Repr::PairT, Repr::RelativeT] {
        let b = batch(repr, 4);
        let opts = StepOptions { read_loss: true, ..Default::default() };
        let step = |h: &mut TGraphHead| {
            h.step(&b.layout, Features::Host(&b.features), &b.targets, &b.mask, &opts).unwrap().loss.unwrap()
        };

        let mut straight = TGraphHead::new(e, config(repr)).unwrap();
        let losses: Vec<f32> = (0..25).map(|_| step(&mut straight)).collect();

        let mut first = TGraphHead::new(e, config(repr)).unwrap();
        let mut resumed_losses: Vec<f32> = (0..10).map(|_| step(&mut first)).collect();
        let path = dir.path().join(format!("{repr}.safetensors"));
        first.save(&path).unwrap();
        let mut resumed = TGraphHead::load(e, &path, None).unwrap();
        assert_eq!(resumed.config(), first.config(), "config survives the round trip");
        assert_eq!(
            bits(&resumed.params().flat_values().unwrap()),
            bits(&first.params().flat_values().unwrap())
        );
        assert_eq!(resumed.params().optimizer_state().unwrap(), (10, false));
        resumed_losses.extend((0..15).map(|_| step(&mut resumed)));
        assert_eq!(bits(&losses), bits(&resumed_losses), "{repr}: resumed run diverges");
        assert_eq!(
            bits(&straight.params().flat_values().unwrap()),
            bits(&resumed.params().flat_values().unwrap())
        );

        // The file holds what the PyTorch side expects.
        let f = TensorFile::read(&path).unwrap();
        assert_eq!(f.meta("format").unwrap(), "tgraph-checkpoint-v1");
        assert_eq!(f.meta("step").unwrap(), "10");
        assert_eq!(f.get("embed_feature.weight").unwrap().shape, vec![10, 12]);
        assert_eq!(f.get("optimizer.exp_avg_sq.decode.1.bias").unwrap().shape, vec![3]);
    }
}

#[test]
fn half_precision_state_dicts_load() {
    let e = engine();
    let head = TGraphHead::new(e, config(Repr::PairT)).unwrap();
    let values = head.params().values().unwrap();
    for half in [true, false] {
        let mut w = TensorWriter::new();
        for (name, shape, data) in &values {
            if half {
                w.f16(name, shape, data);
            } else {
                w.bf16(name, shape, data);
            }
        }
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("official.safetensors");
        w.write(&path).unwrap();
        let loaded = TGraphHead::load(e, &path, Some(config(Repr::PairT))).unwrap();
        for ((name, _, want), (_, _, got)) in values.iter().zip(loaded.params().values().unwrap()) {
            for (a, b) in want.iter().zip(&got) {
                let rounded =
                    if half { half::f16::from_f32(*a).to_f32() } else { half::bf16::from_f32(*a).to_f32() };
                assert_eq!(rounded.to_bits(), b.to_bits(), "{name}");
            }
        }
        assert_eq!(loaded.params().optimizer_state().unwrap(), (0, false), "no optimizer state: fresh AdamW");
    }
}

#[test]
fn an_interrupted_save_keeps_the_previous_checkpoint() {
    let e = engine();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ckpt.safetensors");
    let b = batch(Repr::RelativeT, 5);
    let mut head = TGraphHead::new(e, config(Repr::RelativeT)).unwrap();
    head.save(&path).unwrap();
    let before = std::fs::read(&path).unwrap();
    head.step(&b.layout, Features::Host(&b.features), &b.targets, &b.mask, &StepOptions::default()).unwrap();
    let err = head
        .save_with_hook(&path, &mut |stage| match stage {
            WriteStage::BeforeRename => {
                Err(tgraph::Error::Checkpoint("simulated crash before rename".into()))
            }
        })
        .unwrap_err();
    assert!(err.to_string().contains("simulated crash"));
    assert_eq!(std::fs::read(&path).unwrap(), before, "the old checkpoint was damaged");
    let leftovers: Vec<_> = std::fs::read_dir(dir.path()).unwrap().filter_map(|e| e.ok()).collect();
    assert_eq!(leftovers.len(), 1, "temporary file left behind: {leftovers:?}");
    // And a completed save replaces it.
    head.save(&path).unwrap();
    assert_ne!(std::fs::read(&path).unwrap(), before);
}

#[test]
fn predict_adds_e3_for_pair_t_and_matches_the_training_forward() {
    let e = engine();
    let b = batch(Repr::PairT, 6);
    let mut head = TGraphHead::new(e, config(Repr::PairT)).unwrap();
    let pred = head.predict(&b.layout, Features::Host(&b.features)).unwrap();
    assert_eq!(pred.len(), b.targets.len());
    // With targets = pred the loss is exactly zero: same forward, + e3 handled consistently.
    let mask = vec![1.0; b.mask.len()];
    let (loss, _, _) = head.gradients(&b.layout, Features::Host(&b.features), &pred, &mask).unwrap();
    assert_eq!(loss, 0.0);
}
