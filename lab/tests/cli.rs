//! The command line as a user meets it: real runs, and bad input that must end in one
//! clear `error:` line and exit code 1 — never a panic or a backtrace.
mod common;
use common::{one_line_error, stdout, tgraph};
use std::path::{Path, PathBuf};
use tgraph::io::{TensorFile, TensorWriter};

#[track_caller]
fn assert_clean_failure(args: &[&str], want: &str) {
    let line = one_line_error(&tgraph(args));
    assert!(line.contains(want), "{args:?}: {line}");
}

fn fixture(name: &str) -> PathBuf {
    common::repo("tests/fixtures").join(name)
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn adapters_lists_the_test_adapter() {
    let out = stdout(&tgraph(&["adapters"]));
    assert!(
        out.contains(&common::engine().adapter().name)
            && out.contains("max storage binding")
            && out.contains("portable GEMM       tiled 64x64"),
        "{out}"
    );
    let out = stdout(&tgraph(&["adapters", "--json"]));
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert!(v.as_array().is_some_and(|a| !a.is_empty() && a[0]["max_storage_binding"].as_u64().is_some()));
}

/// Runs `tgraph` as on a headless machine: no display, no XDG_RUNTIME_DIR, no choice made
/// for Mesa's Vulkan device-select layer.
fn headless(args: &[&str], dir: &Path) -> std::process::Output {
    let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_tgraph"));
    for v in ["XDG_RUNTIME_DIR", "WAYLAND_DISPLAY", "WAYLAND_SOCKET", "DISPLAY", "NODEVICE_SELECT"] {
        c.env_remove(v);
    }
    c.args(args).current_dir(dir).output().expect("the tgraph binary runs")
}

#[test]
fn a_headless_machine_gets_no_error_lines_when_nothing_is_wrong() {
    let dir = tempfile::tempdir().unwrap();
    let runs: [&[&str]; 3] = [
        &["adapters"],
        &["experiment", "--rig", "orbit", "--steps", "20", "--eval-sequences", "2", "--batch-size", "4"],
        &["rig-stats", common::orbit_path()],
    ];
    for args in runs {
        let o = headless(args, dir.path());
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(o.status.success(), "{args:?} failed: {err}");
        let bad: Vec<&str> =
            err.lines().filter(|l| l.trim_start().to_lowercase().starts_with("error")).collect();
        assert!(bad.is_empty(), "{args:?} printed error lines on a headless machine:\n{}", bad.join("\n"));
    }
}

#[test]
fn replay_checkpoint_predict_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let (out, ck, pred) = (
        dir.path().join("out.safetensors"),
        dir.path().join("ck.safetensors"),
        dir.path().join("pred.safetensors"),
    );
    let input = fixture("pair_t_mean_uniform.in.safetensors");
    let expected = fixture("pair_t_mean_uniform.expected.safetensors");
    let text = stdout(&tgraph(&[
        "replay",
        "--input",
        s(&input),
        "--output",
        s(&out),
        "--expected",
        s(&expected),
        "--checkpoint",
        s(&ck),
    ]));
    assert!(text.contains("within tolerance"), "{text}");
    let f = TensorFile::read(&out).unwrap();
    for name in ["loss", "grad.features", "grad.embed_feature.weight", "final.decode.1.bias"] {
        assert!(f.has(name), "{name} missing from the replay output");
    }
    let text =
        stdout(&tgraph(&["predict", "--checkpoint", s(&ck), "--input", s(&input), "--output", s(&pred)]));
    assert!(text.contains("pair-t rows"), "{text}");
    let p = TensorFile::read(&pred).unwrap();
    let rows = TensorFile::read(&input).unwrap().get("targets").unwrap().shape[0];
    assert_eq!(p.get("pred").unwrap().shape, vec![rows, 3]);
}

/// Rewrites one tensor of a replay input (returns false to keep it as it is).
type Edit = dyn Fn(&mut TensorWriter, &str, &[usize], &[f32]) -> bool;

#[test]
fn bad_input_ends_in_one_clear_line() {
    let dir = tempfile::tempdir().unwrap();
    let good = TensorFile::read(fixture("relative_t_mean_uniform.in.safetensors")).unwrap();
    let out = dir.path().join("out.safetensors");
    // A replay input rewritten with one thing wrong.
    let variant = |name: &str, edit: &Edit, meta: &[(&str, Option<&str>)]| {
        let mut w = TensorWriter::new();
        for tname in good.tensors.keys() {
            if tname == "offsets" {
                let (shape, v) = good.i64(tname).unwrap();
                if !edit(&mut w, tname, &shape, &[]) {
                    w.i64(tname, &shape, &v);
                }
                continue;
            }
            let (shape, v) = good.f32(tname).unwrap();
            if !edit(&mut w, tname, &shape, &v) {
                w.f32(tname, &shape, &v);
            }
        }
        for (k, v) in &good.metadata {
            w.meta(k, v);
        }
        for (k, v) in meta {
            match v {
                Some(v) => w.meta(k, v),
                None => w.remove_meta(k),
            };
        }
        let p = dir.path().join(format!("{name}.safetensors"));
        w.write(&p).unwrap();
        p
    };
    let nan = variant(
        "nan",
        &|w, n, sh, v| {
            if n != "features" {
                return false;
            }
            let mut v = v.to_vec();
            v[4] = f32::NAN;
            w.f32(n, sh, &v);
            true
        },
        &[],
    );
    let n1 = variant(
        "n1",
        &|w, n, _, _| {
            if n != "offsets" {
                return false;
            }
            w.i64(n, &[3], &[0, 1, 6]);
            true
        },
        &[],
    );
    let rows = variant(
        "rows",
        &|w, n, _, v| {
            if n != "mask" {
                return false;
            }
            w.f32(n, &[v.len() - 1], &v[1..]);
            true
        },
        &[],
    );
    let meta = variant("meta", &|_, _, _, _| false, &[("lr", None)]);
    let bad_repr = variant("repr", &|_, _, _, _| false, &[("repr", Some("pair-q"))]);
    let truncated = dir.path().join("truncated.safetensors");
    let bytes = std::fs::read(fixture("relative_t_mean_uniform.in.safetensors")).unwrap();
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();

    let replay = |p: &Path| {
        vec!["replay".to_string(), "--input".into(), s(p).into(), "--output".into(), s(&out).into()]
    };
    for (p, want) in [
        (&nan, "non-finite"),
        (&n1, "n = 1"),
        (&rows, "mask"),
        (&meta, "\"lr\""),
        (&bad_repr, "pair-q"),
        (&truncated, "truncated.safetensors"),
    ] {
        let args = replay(p);
        let args: Vec<&str> = args.iter().map(|a| a.as_str()).collect();
        assert_clean_failure(&args, want);
    }
    assert!(!out.exists(), "a failed replay wrote its output");
    let input = fixture("pair_t_mean_uniform.in.safetensors");
    assert_clean_failure(
        &["replay", "--input", s(&input), "--output", s(&out), "--adapter", "no-such-adapter"],
        "available:",
    );
    assert_clean_failure(
        &["predict", "--checkpoint", s(&truncated), "--input", s(&input), "--output", s(&out)],
        "truncated",
    );
    assert_clean_failure(
        &["replay", "--input", "/nonexistent/in.safetensors", "--output", s(&out)],
        "No such file",
    );
}

/// `pred` of a predict output or an expected file, with its metadata's `repr`.
fn read_pred(p: &Path) -> (Vec<usize>, Vec<f32>, Option<String>) {
    let f = TensorFile::read(p).unwrap();
    let (shape, pred) = f.f32("pred").unwrap();
    (shape, pred, f.metadata.get("repr").cloned())
}

/// An official head (`safetensors.torch.save_file(model.state_dict())`, no metadata) is read
/// as the representation stated with `--repr` and then equals the PyTorch module's forward;
/// without `--repr`, or with the one its input contradicts, it is refused. The pair-t forward
/// includes the + e3, which the comparison would catch if it were dropped.
#[test]
fn predict_reads_an_official_state_dict_as_the_stated_repr() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("pred.safetensors");
    for (stem, repr, other) in
        [("official_pair_t", "pair-t", "relative-t"), ("official_relative_t", "relative-t", "pair-t")]
    {
        let sd = fixture(&format!("{stem}.state_dict.safetensors"));
        let input = fixture(&format!("{stem}.batch.safetensors"));
        let predict = |extra: &[&'static str]| {
            let mut a = vec!["predict", "--checkpoint", s(&sd), "--input", s(&input), "--output", s(&out)];
            a.extend_from_slice(extra);
            a
        };
        assert!(TensorFile::read(&sd).unwrap().metadata.is_empty(), "{stem}: not a bare state_dict");

        let text = stdout(&tgraph(&predict(&["--repr", repr])));
        assert!(text.contains(&format!("{repr} rows")), "{text}");
        let (shape, got, said) = read_pred(&out);
        let (want_shape, want, _) = read_pred(&fixture(&format!("{stem}.pred.safetensors")));
        assert_eq!(shape, want_shape, "{stem}: rows");
        common::assert_close(stem, &got, &common::to_f64(&want), 1e-5);
        assert_eq!(said.as_deref(), Some(repr));
        std::fs::remove_file(&out).unwrap();

        assert_clean_failure(&predict(&[]), "--repr");
        assert_clean_failure(&predict(&["--repr", other]), "repr metadata");
        assert!(!out.exists(), "{stem}: a refused predict wrote its output");
    }
}

/// A tgraph checkpoint records its representation: `--repr` may repeat it but not contradict
/// it, and an input whose `repr` metadata names the other one is refused.
#[test]
fn predict_checks_a_stated_repr_against_the_checkpoint_config() {
    let dir = tempfile::tempdir().unwrap();
    let (ck, out) = (dir.path().join("ck.safetensors"), dir.path().join("pred.safetensors"));
    let sd = fixture("official_pair_t.state_dict.safetensors");
    tgraph::TGraphHead::load_as(common::engine(), &sd, Some(tgraph::Repr::PairT)).unwrap().save(&ck).unwrap();
    let input = fixture("official_pair_t.batch.safetensors");
    let (_, want, _) = read_pred(&fixture("official_pair_t.pred.safetensors"));
    for extra in [&[][..], &["--repr", "pair-t"][..]] {
        let mut a = vec!["predict", "--checkpoint", s(&ck), "--input", s(&input), "--output", s(&out)];
        a.extend_from_slice(extra);
        stdout(&tgraph(&a));
        common::assert_close("pair-t checkpoint", &read_pred(&out).1, &common::to_f64(&want), 1e-5);
    }
    std::fs::remove_file(&out).unwrap();
    assert_clean_failure(
        &[
            "predict",
            "--checkpoint",
            s(&ck),
            "--input",
            s(&input),
            "--output",
            s(&out),
            "--repr",
            "relative-t",
        ],
        "contradicts",
    );
    // Same D, relative-t input: the checkpoint's config decides, and disagrees.
    let rel_input = fixture("official_relative_t.batch.safetensors");
    assert_clean_failure(
        &["predict", "--checkpoint", s(&ck), "--input", s(&rel_input), "--output", s(&out)],
        "the checkpoint's config",
    );
    assert!(!out.exists(), "a refused predict wrote its output");
}

/// A replay input's parameters are an official state_dict: its `repr` metadata is required.
#[test]
fn replay_requires_the_input_to_state_its_repr() {
    let dir = tempfile::tempdir().unwrap();
    let good = TensorFile::read(fixture("pair_t_mean_uniform.in.safetensors")).unwrap();
    let mut w = TensorWriter::new();
    for name in good.tensors.keys() {
        if name == "offsets" {
            let (shape, v) = good.i64(name).unwrap();
            w.i64(name, &shape, &v);
        } else {
            let (shape, v) = good.f32(name).unwrap();
            w.f32(name, &shape, &v);
        }
    }
    for (k, v) in good.metadata.iter().filter(|(k, _)| k.as_str() != "repr") {
        w.meta(k, v);
    }
    let (input, out) = (dir.path().join("in.safetensors"), dir.path().join("out.safetensors"));
    w.write(&input).unwrap();
    assert_clean_failure(&["replay", "--input", s(&input), "--output", s(&out)], "states its representation");
    assert!(!out.exists());
}
