//! Build-time facts for the bench's run metadata (`tgraph bench --json`'s `meta`): the commit
//! the binary was built from and the wgpu release it links.
//!
//! - `TGRAPH_COMMIT`: `git rev-parse --short HEAD` when the crate sits in this repository's
//!   checkout, else `unknown` (a tarball, or a copy inside some other repository).
//! - `TGRAPH_WGPU_VERSION`: the wgpu version the engine resolves to in the workspace's
//!   Cargo.lock, else empty (no lock file beside the sources).
use std::path::{Path, PathBuf};
use std::process::Command;

fn main() {
    let manifest =
        PathBuf::from(std::env::var_os("CARGO_MANIFEST_DIR").expect("cargo sets CARGO_MANIFEST_DIR"));
    println!("cargo:rerun-if-changed=build.rs");
    let lock = manifest.ancestors().map(|d| d.join("Cargo.lock")).find(|p| p.is_file());
    let wgpu = lock.and_then(|p| {
        println!("cargo:rerun-if-changed={}", p.display());
        locked_wgpu(&std::fs::read_to_string(&p).ok()?)
    });
    println!("cargo:rustc-env=TGRAPH_WGPU_VERSION={}", wgpu.unwrap_or_default());
    let commit = commit(&manifest).unwrap_or_else(|| "unknown".into());
    println!("cargo:rustc-env=TGRAPH_COMMIT={commit}");
}

/// `git ARGS` in `dir`, its trimmed stdout when it succeeds.
fn git(dir: &Path, args: &[&str]) -> Option<String> {
    let out = Command::new("git").args(args).current_dir(dir).output().ok()?;
    let text = String::from_utf8(out.stdout).ok()?.trim().to_string();
    (out.status.success() && !text.is_empty()).then_some(text)
}

/// The short commit of the checkout the lab crate is part of (its parent folder is the
/// repository's top level), and a rerun whenever HEAD or the branch it names moves.
fn commit(manifest: &Path) -> Option<String> {
    let top = PathBuf::from(git(manifest, &["rev-parse", "--show-toplevel"])?).canonicalize().ok()?;
    if Some(top.as_path()) != manifest.parent().and_then(|p| p.canonicalize().ok()).as_deref() {
        return None;
    }
    // Only paths that exist: a missing one would rerun this script on every build.
    let mut watch = vec!["HEAD".to_string(), "packed-refs".to_string()];
    if let Some(branch) = git(manifest, &["rev-parse", "--symbolic-full-name", "HEAD"]) {
        if branch != "HEAD" {
            watch.push(branch);
        }
    }
    for name in &watch {
        if let Some(p) = git(manifest, &["rev-parse", "--git-path", name]) {
            let p = manifest.join(p);
            if p.exists() {
                println!("cargo:rerun-if-changed={}", p.display());
            }
        }
    }
    git(manifest, &["rev-parse", "--short", "HEAD"])
}

/// The wgpu version the `tgraph` package depends on in a Cargo.lock: the version its
/// dependency line names (`"wgpu 30.0.2"`, written where several wgpu versions are locked),
/// else the one `wgpu` package.
fn locked_wgpu(lock: &str) -> Option<String> {
    let mut wgpu_versions = Vec::new();
    let mut pinned = None;
    for package in lock.split("[[package]]").skip(1) {
        let field = |key: &str| {
            package.lines().find_map(|l| {
                let v = l.strip_prefix(key)?.trim_start().strip_prefix('=')?.trim();
                Some(v.trim_matches('"').to_string())
            })
        };
        match field("name").as_deref() {
            Some("wgpu") => wgpu_versions.extend(field("version")),
            Some("tgraph") => {
                pinned = package.lines().find_map(|l| {
                    let dep = l.trim().trim_end_matches(',').trim_matches('"');
                    dep.strip_prefix("wgpu ").map(|rest| rest.split(' ').next().unwrap_or(rest).to_string())
                });
            }
            _ => {}
        }
    }
    pinned.or_else(|| (wgpu_versions.len() == 1).then(|| wgpu_versions.remove(0)))
}
