//! The engine's test helpers, plus paths into the repository root (the lab crate lives in
//! `lab/`; fixtures and test data are shared with the engine's tests at the root).
#![allow(dead_code, unused_imports)]
#[path = "../../../tests/common/mod.rs"]
mod engine_common;
pub use engine_common::*;

/// `rel` under the repository root.
pub fn repo(rel: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(rel)
}

/// The TUM fr1/xyz trajectory (CC BY 4.0, copied with attribution in tests/data).
pub fn tum_path() -> &'static str {
    concat!(env!("CARGO_MANIFEST_DIR"), "/../tests/data/tum_fr1_xyz_groundtruth.txt")
}

/// Runs the `tgraph` binary.
pub fn tgraph(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_tgraph"))
        .args(args)
        .env("RUST_BACKTRACE", "1")
        .output()
        .expect("the tgraph binary runs")
}

/// Text of a stream.
pub fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

/// stdout of a command that must succeed.
pub fn stdout(o: &std::process::Output) -> String {
    assert!(o.status.success(), "tgraph failed ({}): {}", o.status, text(&o.stderr));
    text(&o.stdout)
}

/// A failing command: exit code 1, exactly one `error:` line, no panic or backtrace.
pub fn one_line_error(o: &std::process::Output) -> String {
    let err = text(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "expected exit code 1, stderr:\n{err}");
    assert!(!err.contains("panicked") && !err.contains("stack backtrace"), "{err}");
    let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "expected one line, got:\n{err}");
    assert!(lines[0].starts_with("error: "), "{err}");
    lines[0].to_string()
}
