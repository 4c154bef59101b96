//! `--kernels` and `TGRAPH_KERNELS` on the command line: each path replays the PyTorch fixture
//! within tolerance, the flag wins over the variable, and a bad value is one line.
mod common;
use common::*;
use std::process::{Command, Output};

fn tgraph_env(args: &[&str], vars: &[(&str, &str)]) -> Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_tgraph"));
    c.args(args).env("RUST_BACKTRACE", "1").env("TGRAPH_KERNEL_TIER", "quick");
    for var in ["TGRAPH_KERNELS", "TGRAPH_LINEAR", "TGRAPH_FUSED"] {
        c.env_remove(var);
    }
    for (k, v) in vars {
        c.env(k, v);
    }
    c.output().expect("the tgraph binary runs")
}

fn replay(extra: &[&str], vars: &[(&str, &str)]) -> String {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.safetensors");
    let input = repo("tests/fixtures/pair_t_mean_uniform.in.safetensors");
    let expected = repo("tests/fixtures/pair_t_mean_uniform.expected.safetensors");
    let mut args = vec![
        "replay",
        "--input",
        input.to_str().unwrap(),
        "--output",
        out.to_str().unwrap(),
        "--expected",
        expected.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let o = tgraph_env(&args, vars);
    let text = stdout(&o);
    assert!(text.contains("within tolerance"), "{text}");
    let err = self::text(&o.stderr);
    let line = err.lines().find(|l| l.starts_with("replaying")).unwrap_or_else(|| panic!("{err}"));
    line.to_string()
}

#[test]
fn each_kernel_path_replays_within_tolerance_and_the_flag_wins() {
    assert!(replay(&["--kernels", "portable"], &[]).ends_with(", portable dense layers"));
    let cpu = replay(&["--kernels", "cpu"], &[]);
    assert!(cpu.ends_with(", cpu dense layers") || cpu.ends_with(", cpu-nosg dense layers"), "{cpu}");
    let by_var = replay(&[], &[("TGRAPH_KERNELS", "portable")]);
    assert!(by_var.ends_with(", portable dense layers"), "{by_var}");
    let flag_wins = replay(&["--kernels", "portable"], &[("TGRAPH_LINEAR", "cpu")]);
    assert!(flag_wins.ends_with(", portable dense layers"), "{flag_wins}");
}

#[test]
fn a_bad_kernels_variable_is_one_line_naming_it() {
    let input = repo("tests/fixtures/pair_t_mean_uniform.in.safetensors");
    let o = tgraph_env(
        &["replay", "--input", input.to_str().unwrap(), "--output", "/dev/null"],
        &[("TGRAPH_KERNELS", "gpu")],
    );
    let line = one_line_error(&o);
    assert!(line.contains("TGRAPH_KERNELS") && line.contains("\"gpu\""), "{line}");
}
