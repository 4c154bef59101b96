//! Bad input, numerical faults, device faults, limits and determinism: every failure is a
//! typed error naming the problem, and leaves parameters and optimizer state untouched.
mod common;
use common::*;
use proptest::prelude::*;
use tgraph::gpu::EngineOptions;
use tgraph::io::{TensorFile, TensorWriter};
use tgraph::{BatchLayout, Engine, Error, FeatureGrad, Features, HeadConfig, Repr, StepOptions, TGraphHead};

fn config() -> HeadConfig {
    let mut c = HeadConfig::new(6, 10, 7, Repr::PairT);
    c.adamw.lr = 1e-2;
    c
}

struct Batch {
    layout: BatchLayout,
    features: Vec<f32>,
    targets: Vec<f32>,
    mask: Vec<f32>,
}

fn batch(layout: BatchLayout, seed: u64) -> Batch {
    let mut r = rng(seed);
    let (features, _) = rand_vec(&mut r, layout.num_cameras() * 6);
    let rows = layout.num_rows(Repr::PairT);
    let (targets, _) = rand_vec(&mut r, rows * 3);
    Batch { layout, features, targets, mask: vec![1.0; rows] }
}

/// Everything the head's training state consists of, for before/after comparisons.
fn state(h: &TGraphHead) -> (Vec<u32>, Vec<u32>, Vec<u32>, (u64, bool)) {
    let bits = |v: Vec<f32>| v.into_iter().map(f32::to_bits).collect::<Vec<_>>();
    let (m, v) = h.params().moments().unwrap();
    let flat = |x: Vec<(String, Vec<usize>, Vec<f32>)>| x.into_iter().flat_map(|t| t.2).collect::<Vec<_>>();
    (
        bits(h.params().flat_values().unwrap()),
        bits(flat(m)),
        bits(flat(v)),
        h.params().optimizer_state().unwrap(),
    )
}

fn trained_head(e: &Engine) -> (TGraphHead, Batch) {
    let b = batch(BatchLayout::new(&[0, 3, 7], 7).unwrap(), 1);
    let mut h = TGraphHead::new(e, config()).unwrap();
    h.step(&b.layout, Features::Host(&b.features), &b.targets, &b.mask, &StepOptions::default()).unwrap();
    (h, b)
}

#[test]
fn bad_step_input_is_a_typed_error_and_changes_nothing() {
    let e = engine();
    let (mut h, b) = trained_head(e);
    let before = state(&h);
    let opts = StepOptions { read_loss: true, feature_grad: FeatureGrad::Host, check_finite: true };
    let mut nan = b.features.clone();
    nan[5] = f32::NAN;
    let mut inf = b.features.clone();
    inf[0] = f32::NEG_INFINITY;
    let short = &b.features[..b.features.len() - 6]; // one camera too few
    let wrong_d = vec![0.0f32; 7 * 5]; // D = 5 instead of 6
    let mut bad_t = b.targets.clone();
    bad_t[1] = f32::INFINITY;
    let cases: Vec<(&str, Result<tgraph::StepOutput, Error>)> = vec![
        ("NaN feature", h.step(&b.layout, Features::Host(&nan), &b.targets, &b.mask, &opts)),
        ("Inf feature", h.step(&b.layout, Features::Host(&inf), &b.targets, &b.mask, &opts)),
        ("missing camera", h.step(&b.layout, Features::Host(short), &b.targets, &b.mask, &opts)),
        ("feature dim", h.step(&b.layout, Features::Host(&wrong_d), &b.targets, &b.mask, &opts)),
        ("target rows", h.step(&b.layout, Features::Host(&b.features), &b.targets[3..], &b.mask, &opts)),
        ("mask rows", h.step(&b.layout, Features::Host(&b.features), &b.targets, &b.mask[1..], &opts)),
        ("Inf target", h.step(&b.layout, Features::Host(&b.features), &bad_t, &b.mask, &opts)),
    ];
    for (what, r) in cases {
        let err = r.err().unwrap_or_else(|| panic!("{what}: accepted"));
        let msg = err.to_string();
        match what {
            "NaN feature" => assert!(matches!(err, Error::NonFinite { index: 5, .. }), "{msg}"),
            "Inf feature" => assert!(matches!(err, Error::NonFinite { index: 0, .. }), "{msg}"),
            "Inf target" => assert!(msg.contains("targets"), "{msg}"),
            _ => assert!(matches!(err, Error::Shape { .. }), "{what}: {msg}"),
        }
        assert_eq!(state(&h), before, "{what}: the head changed");
    }
}

#[test]
fn bad_offsets_are_rejected_with_the_reason() {
    let cases: [(&[i64], usize, &str); 6] = [
        (&[0], 0, "empty batch"),
        (&[1, 4], 4, "start at 0"),
        (&[0, 3, 2, 5], 5, "increase"),
        (&[0, 3, 4], 4, "n = 1"),
        (&[0, 3, 6], 7, "7 camera rows"),
        (&[0, -1], 0, "negative"),
    ];
    for (offsets, n, want) in cases {
        let err = BatchLayout::from_i64(offsets, n).unwrap_err().to_string();
        assert!(err.contains(want), "{offsets:?}: {err}");
    }
}

#[test]
fn non_finite_values_are_caught_and_the_step_refused() {
    let e = engine();
    let (mut h, b) = trained_head(e);
    let before = state(&h);
    // Finite inputs whose forward overflows f32: the anomaly check names the first op.
    let huge: Vec<f32> = b.features.iter().map(|v| v.signum() * f32::MAX).collect();
    let opts = StepOptions { read_loss: true, check_finite: true, ..Default::default() };
    let err = h.step(&b.layout, Features::Host(&huge), &b.targets, &b.mask, &opts).unwrap_err();
    match &err {
        Error::Anomaly { op, .. } => {
            assert!(["pair_embed", "linear", "leaky_relu", "add"].iter().any(|o| op.starts_with(o)), "{err}");
        }
        e => panic!("expected an anomaly, got {e}"),
    }
    assert_eq!(state(&h).0, before.0, "refused step changed parameters");
    assert_eq!(state(&h), (before.0.clone(), before.1.clone(), before.2.clone(), (before.3 .0, true)));
    // Without the check the GPU still refuses the update; the next good step proceeds
    // with the right step number.
    h.step(&b.layout, Features::Host(&huge), &b.targets, &b.mask, &StepOptions::default()).unwrap();
    assert_eq!(state(&h).0, before.0);
    let ok = h.step(&b.layout, Features::Host(&b.features), &b.targets, &b.mask, &opts).unwrap();
    assert!(ok.loss.unwrap().is_finite());
    assert_eq!(h.params().optimizer_state().unwrap(), (before.3 .0 + 1, false));
}

#[test]
fn batches_beyond_the_binding_limit_run_in_chunks() {
    let normal = engine();
    let small =
        Engine::with_options(EngineOptions { max_binding_override: Some(8192), ..Default::default() })
            .unwrap();
    for factorized in [true, false] {
        let b = batch(BatchLayout::uniform(4, 8).unwrap(), 2); // 224 pair-t rows
        let mut cfg = config();
        cfg.factorized = factorized;
        let mut a = TGraphHead::new(normal, cfg.clone()).unwrap();
        let mut c = TGraphHead::new(&small, cfg).unwrap();
        assert_eq!(a.plan_chunks(&b.layout).unwrap().len(), 1);
        assert!(c.plan_chunks(&b.layout).unwrap().len() >= 2, "the small limit must force chunks");
        let opts = StepOptions { read_loss: true, feature_grad: FeatureGrad::Host, check_finite: true };
        for _ in 0..3 {
            let x = a.step(&b.layout, Features::Host(&b.features), &b.targets, &b.mask, &opts).unwrap();
            let y = c.step(&b.layout, Features::Host(&b.features), &b.targets, &b.mask, &opts).unwrap();
            let lx = x.loss.unwrap() as f64;
            assert!((y.loss.unwrap() as f64 - lx).abs() <= 1e-6 * lx, "loss {lx} vs {:?}", y.loss);
            assert_close(
                "chunked dL/dF",
                &y.grad_features.unwrap(),
                &to_f64(&x.grad_features.unwrap()),
                1e-5,
            );
        }
        assert_close(
            "chunked params",
            &c.params().flat_values().unwrap(),
            &to_f64(&a.params().flat_values().unwrap()),
            1e-5,
        );
        let pa = a.predict(&b.layout, Features::Host(&b.features)).unwrap();
        let pc = c.predict(&b.layout, Features::Host(&b.features)).unwrap();
        assert_close("chunked predict", &pc, &to_f64(&pa), 1e-6);
    }
    // A limit below one row's width cannot be chunked around: a clear error.
    let tiny =
        Engine::with_options(EngineOptions { max_binding_override: Some(16), ..Default::default() }).unwrap();
    let err = TGraphHead::new(&tiny, config()).map(|h| h.plan_chunks(&BatchLayout::uniform(1, 2).unwrap()));
    let msg = match err {
        Err(e) | Ok(Err(e)) => e.to_string(),
        Ok(Ok(c)) => panic!("planned {c:?}"),
    };
    assert!(msg.contains("bytes") && msg.contains("allows"), "{msg}");
}

#[test]
fn corrupt_files_are_errors_not_panics() {
    let dir = tempfile::tempdir().unwrap();
    let e = engine();
    let (h, _) = trained_head(e);
    let path = dir.path().join("ck.safetensors");
    h.save(&path).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    // Truncated at several points, a header claiming more than the file, garbage.
    let mut huge_header = (1u64 << 40).to_le_bytes().to_vec();
    huge_header.extend_from_slice(b"{}");
    let cases: Vec<(&str, Vec<u8>)> = vec![
        ("empty", vec![]),
        ("header only", bytes[..8].to_vec()),
        ("truncated header", bytes[..bytes.len().min(40)].to_vec()),
        ("truncated data", bytes[..bytes.len() - 100].to_vec()),
        ("header beyond the file", huge_header),
        ("garbage", b"definitely not safetensors".to_vec()),
    ];
    for (what, data) in cases {
        let p = dir.path().join("bad.safetensors");
        std::fs::write(&p, &data).unwrap();
        let err = TGraphHead::load(e, &p, None).unwrap_err();
        assert!(matches!(err, Error::Safetensors { .. }), "{what}: {err}");
        assert!(err.to_string().contains("bad.safetensors"), "{what}: the error must name the file: {err}");
    }
    let err = TGraphHead::load(e, dir.path().join("missing.safetensors"), None).unwrap_err();
    assert!(matches!(err, Error::Io { .. }), "{err}");
}

#[test]
fn incomplete_or_mistyped_checkpoints_are_refused_and_change_nothing() {
    let e = engine();
    let (mut h, _) = trained_head(e);
    let before = state(&h);
    let values = h.params().values().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let write = |skip: &str, reshape: &str, as_int: &str| {
        let mut w = TensorWriter::new();
        for (name, shape, data) in &values {
            if name == skip {
                continue;
            }
            if name == reshape {
                w.f32(name, &[data.len()], data);
            } else if name == as_int {
                let ints: Vec<i64> = data.iter().map(|v| *v as i64).collect();
                w.i64(name, shape, &ints);
            } else {
                w.f32(name, shape, data);
            }
        }
        let p = dir.path().join(format!("{skip}{reshape}{as_int}.safetensors"));
        w.write(&p).unwrap();
        TensorFile::read(&p).unwrap()
    };
    let cases = [
        ("missing", write("block2.3.bias", "", ""), "block2.3.bias"),
        ("wrong shape", write("", "block1.1.weight", ""), "block1.1.weight"),
        ("unsupported dtype", write("", "", "decode.1.weight"), "dtype"),
    ];
    for (what, file, want) in cases {
        let err = tgraph::checkpoint::load_params(&mut h, &file, "").unwrap_err();
        assert!(err.to_string().contains(want), "{what}: {err}");
        assert_eq!(state(&h), before, "{what}: a failed load changed the head");
        assert!(TGraphHead::from_file(e, &file, None).is_err(), "{what}: loaded");
    }
}

#[test]
fn an_unknown_adapter_lists_the_available_ones() {
    quiet_display_probe();
    let err = Engine::with_adapter_name("no-such-adapter-anywhere").unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, Error::AdapterNotFound { .. }), "{msg}");
    assert!(msg.contains("no-such-adapter-anywhere") && msg.contains(&engine().adapter().name), "{msg}");
    // With the drivers, which tell two lavapipes of one name apart.
    assert!(msg.contains(&engine().adapter().driver_info), "{msg}");
}

#[test]
fn a_lost_device_is_an_error_from_the_next_call() {
    let e = quiet_engine().unwrap(); // its own device: this one is destroyed
    let b = batch(BatchLayout::uniform(2, 3).unwrap(), 3);
    let mut h = TGraphHead::new(&e, config()).unwrap();
    h.step(&b.layout, Features::Host(&b.features), &b.targets, &b.mask, &StepOptions::default()).unwrap();
    e.device().destroy();
    let opts = StepOptions { read_loss: true, ..Default::default() };
    let err = h.step(&b.layout, Features::Host(&b.features), &b.targets, &b.mask, &opts).unwrap_err();
    assert!(matches!(err, Error::DeviceLost { .. } | Error::Validation { .. } | Error::Readback(_)), "{err}");
}

#[test]
fn a_hundred_steps_are_bitwise_reproducible() {
    let e = engine();
    let b = batch(BatchLayout::new(&[0, 4, 6, 11], 11).unwrap(), 4);
    let run = || {
        let mut h = TGraphHead::new(e, config()).unwrap();
        let opts = StepOptions { read_loss: true, ..Default::default() };
        let losses: Vec<u32> = (0..100)
            .map(|_| {
                h.step(&b.layout, Features::Host(&b.features), &b.targets, &b.mask, &opts)
                    .unwrap()
                    .loss
                    .unwrap()
                    .to_bits()
            })
            .collect();
        (losses, h.params().flat_values().unwrap().into_iter().map(f32::to_bits).collect::<Vec<_>>())
    };
    assert_eq!(run(), run());
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    /// Arbitrary bytes, and valid files with bytes flipped or cut: parsing never panics,
    /// and whatever parses is internally consistent.
    #[test]
    fn safetensors_parsing_never_panics(junk in proptest::collection::vec(any::<u8>(), 0..200),
                                        flips in proptest::collection::vec((any::<usize>(), any::<u8>()), 0..6),
                                        cut in any::<usize>()) {
        let p = std::path::Path::new("fuzz.safetensors");
        let _ = TensorFile::parse(&junk, p);
        let mut w = TensorWriter::new();
        w.f32("a", &[2, 3], &[1.0; 6]).i64("offsets", &[3], &[0, 2, 5]).meta("repr", "pair-t");
        let mut bytes = w.to_bytes().unwrap();
        for (at, v) in flips {
            let k = at % bytes.len();
            bytes[k] ^= v;
        }
        let bytes = &bytes[..cut % (bytes.len() + 1)];
        if let Ok(f) = TensorFile::parse(bytes, p) {
            for name in f.tensors.keys() {
                let _ = f.f32(name);
                let _ = f.i64(name);
            }
        }
    }
}

/// An engine names the adapter it runs on by index, so another engine (other kernels, a cold
/// start) opens that one again even where two adapters share a name (two lavapipes).
#[test]
fn same_adapter_reopens_the_engine_s_own_adapter() {
    quiet_display_probe();
    let list = tgraph::gpu::list_adapters();
    for (k, a) in list.iter().enumerate().filter(|(_, a)| a.backend == "Vulkan") {
        let opts = tgraph::gpu::EngineOptions {
            adapter: tgraph::gpu::AdapterChoice::Index(k),
            ..Default::default()
        };
        let e = Engine::with_options(opts).unwrap();
        assert_eq!(e.same_adapter(), tgraph::gpu::AdapterChoice::Index(k), "{}", a.label());
        let again = Engine::with_options(tgraph::gpu::EngineOptions {
            adapter: e.same_adapter(),
            ..Default::default()
        })
        .unwrap();
        assert_eq!(again.adapter().driver_info, a.driver_info, "#{k}");
    }
}
