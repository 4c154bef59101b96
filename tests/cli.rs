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
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(name)
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn adapters_lists_the_test_adapter() {
    let out = stdout(&tgraph(&["adapters"]));
    assert!(out.contains(&common::engine().adapter().name) && out.contains("max storage binding"), "{out}");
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
