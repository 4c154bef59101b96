//! The whole head against PyTorch: every committed fixture replayed on the test adapter.
mod common;
use common::*;
use tgraph::io::TensorFile;
use tgraph::HeadOptions;
use tgraph_lab::replay::ReplayInput;

fn fixtures() -> Vec<std::path::PathBuf> {
    let dir = common::repo("tests/fixtures");
    let mut v: Vec<_> = std::fs::read_dir(&dir)
        .expect("tests/fixtures")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.to_string_lossy().ends_with(".in.safetensors"))
        .collect();
    v.sort();
    assert!(v.len() >= 6, "expected the committed fixtures, found {v:?}");
    v
}

fn expected_path(input: &std::path::Path) -> std::path::PathBuf {
    std::path::PathBuf::from(input.to_string_lossy().replace(".in.safetensors", ".expected.safetensors"))
}

#[test]
fn replay_matches_pytorch_on_every_fixture() {
    let e = engine();
    // The fixtures run on a device with WebGPU's default limits (what the engine requests
    // unless asked for more), so every kernel they use fits them.
    let (l, d) = (e.limits(), wgpu::Limits::default());
    assert!(
        l.max_storage_buffers_per_shader_stage == d.max_storage_buffers_per_shader_stage
            && l.max_compute_invocations_per_workgroup == d.max_compute_invocations_per_workgroup
            && l.max_compute_workgroup_storage_size == d.max_compute_workgroup_storage_size
            && l.max_storage_buffer_binding_size <= d.max_storage_buffer_binding_size,
        "the parity engine's limits are not WebGPU's defaults: {l:?}"
    );
    // The replay and its comparison are tgraph-conformance's (the browser page runs the same).
    let names: Vec<String> = fixtures()
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().replace(".in.safetensors", ""))
        .collect();
    assert_eq!(names, tgraph_conformance::PARITY_FIXTURES, "the committed fixtures are the checked ones");
    for path in fixtures() {
        let name = path.file_name().unwrap().to_string_lossy().replace(".in.safetensors", "");
        let input = std::fs::read(&path).unwrap();
        let want = std::fs::read(expected_path(&path)).unwrap();
        for factorized in [true, false] {
            let devs =
                pollster::block_on(tgraph_conformance::parity_fixture(e, &name, &input, &want, factorized))
                    .unwrap_or_else(|err| panic!("{name} (factorized {factorized}): {err}"));
            let failed: Vec<String> = devs.iter().filter(|d| !d.ok()).map(|d| d.to_string()).collect();
            assert!(failed.is_empty(), "{} tensors beyond tolerance:\n{}", failed.len(), failed.join("\n"));
        }
    }
}

#[test]
fn factorised_and_naive_agree_and_runs_are_bitwise_reproducible() {
    let e = engine();
    let path = fixtures().into_iter().find(|p| p.to_string_lossy().contains("pair_t_sum_ragged")).unwrap();
    let input = ReplayInput::read(&path).unwrap();
    let (a, _) = input.run(e, true, HeadOptions::default(), |_| {}).unwrap();
    let (b, _) = input.run(e, true, HeadOptions::default(), |_| {}).unwrap();
    let (c, _) = input.run(e, false, HeadOptions::default(), |_| {}).unwrap();
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&a.loss), bits(&b.loss), "two identical runs differ");
    assert_eq!(bits(&a.grad_features), bits(&b.grad_features));
    for ((_, _, x), (_, _, y)) in a.final_params.iter().zip(&b.final_params) {
        assert_eq!(bits(x), bits(y), "final parameters differ between identical runs");
    }
    assert_close("factorised vs naive grad.features", &a.grad_features, &to_f64(&c.grad_features), 1e-5);
    for ((n, _, x), (_, _, y)) in a.final_params.iter().zip(&c.final_params) {
        assert_close(&format!("factorised vs naive final {n}"), x, &to_f64(y), 1e-5);
    }
}

#[test]
fn replay_files_with_bad_metadata_name_the_key() {
    let path = common::repo("tests/fixtures/relative_t_mean_uniform.in.safetensors");
    let good = TensorFile::read(&path).unwrap();
    for (key, value) in [
        ("repr", Some("pair-q")),
        ("steps", Some("-3")),
        ("lr", None),
        ("reduction", Some("avg")),
        ("steps", Some("0")),
    ] {
        let mut f = good.clone();
        match value {
            Some(v) => f.metadata.insert(key.to_string(), v.to_string()),
            None => f.metadata.remove(key),
        };
        let err =
            tgraph_lab::replay::ReplayInput::from_file(f).err().expect("accepted bad metadata").to_string();
        assert!(err.contains(key) || err.contains(value.unwrap_or("")), "{key}: {err}");
    }
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig { cases: 256, ..Default::default() })]

    /// Whatever safetensors file parses, reading it as a replay input never panics.
    #[test]
    fn replay_inputs_never_panic(flips in proptest::collection::vec((proptest::prelude::any::<usize>(), proptest::prelude::any::<u8>()), 0..6),
                                 cut in proptest::prelude::any::<usize>()) {
        let path = common::repo("tests/fixtures/pair_t_mean_masked.in.safetensors");
        let mut bytes = std::fs::read(&path).unwrap();
        for (at, v) in flips {
            let k = at % bytes.len();
            bytes[k] ^= v;
        }
        let bytes = &bytes[..cut % (bytes.len() + 1)];
        if let Ok(f) = TensorFile::parse(bytes, &path) {
            let _ = tgraph_lab::replay::ReplayInput::from_file(f);
        }
    }
}
