//! Helpers shared by the integration tests.
#![allow(dead_code)]
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::sync::OnceLock;
use tgraph::Engine;

mod orbit;
#[allow(unused_imports)]
pub use orbit::*;

/// The engine every test uses. No adapter is a failure, never a skip: a suite that passes
/// without running its GPU tests proves nothing.
pub fn engine() -> &'static Engine {
    static ENGINE: OnceLock<Engine> = OnceLock::new();
    ENGINE.get_or_init(|| match quiet_engine() {
        Ok(e) => e,
        Err(e) => panic!("no usable GPU adapter for the tests: {e}"),
    })
}

/// Turns off the Vulkan device-select layer's display probe on a machine without a
/// display, as the `tgraph` binary does (the layer's libwayland prints an `error:` line there
/// otherwise). Once per test process, before the first GPU is opened.
pub fn quiet_display_probe() {
    static QUIET: std::sync::Once = std::sync::Once::new();
    // SAFETY: every GPU the tests open is opened after this; the other test threads read the
    // environment through std, which locks it against this write.
    QUIET.call_once(|| unsafe { tgraph::gpu::quiet_device_select_without_display() });
}

/// The engine options of the tests: the defaults with the variables the CLI and the Python
/// package map too (`TGRAPH_KERNELS`, `TGRAPH_LINEAR`, `TGRAPH_KERNEL_TIER`, `TGRAPH_FUSED`),
/// so that `TGRAPH_KERNELS=portable cargo test` runs the suite on the portable kernels. A bad
/// value fails the test that opens the engine.
pub fn engine_options() -> tgraph::gpu::EngineOptions {
    let env = |k: &str| std::env::var(k).ok();
    let adapter = tgraph::gpu::AdapterChoice::from_vars(env);
    match (tgraph::gpu::EngineOptions { adapter, ..Default::default() }).with_vars(env) {
        Ok(o) => o,
        Err(e) => panic!("{e}"),
    }
}

/// An engine with [`engine_options`] after [`quiet_display_probe`], for tests that need an
/// engine of their own.
pub fn quiet_engine() -> tgraph::Result<Engine> {
    quiet_display_probe();
    Engine::with_options(engine_options())
}

pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

/// Values in [-1, 1) rounded to f32, returned as (f32, f64) copies of the same numbers.
pub fn rand_vec(rng: &mut ChaCha8Rng, len: usize) -> (Vec<f32>, Vec<f64>) {
    let v: Vec<f32> = (0..len).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    let w = v.iter().map(|&x| x as f64).collect();
    (v, w)
}

pub fn to_f64(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}

/// Max |a − b| relative to max |b| (or absolute when b is all zeros).
pub fn rel_err(a: &[f32], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len(), "length mismatch");
    // A NaN never wins a max-fold, so a non-finite output must count as an infinite error.
    if a.iter().any(|x| !x.is_finite()) {
        return f64::INFINITY;
    }
    let scale = b.iter().fold(0.0f64, |m, x| m.max(x.abs())).max(1e-30);
    a.iter().zip(b).fold(0.0f64, |m, (x, y)| m.max((*x as f64 - y).abs())) / scale
}

#[track_caller]
pub fn assert_close(what: &str, a: &[f32], b: &[f64], tol: f64) {
    let e = rel_err(a, b);
    assert!(e <= tol, "{what}: relative error {e:.3e} > {tol:.1e}");
}

/// The variable naming the instant-ngp fox rig's `transforms.json`.
pub const FOX_RIG_VAR: &str = "TGRAPH_FOX_RIG";

/// The fox rig, an extra check on a real capture (its licence forbids copying it into the
/// project). Only the ignored tests of `tests/fox_rig.rs` read it, run with
/// `TGRAPH_FOX_RIG=<path> cargo test --test fox_rig -- --ignored`; the variable unset or
/// naming a missing file is a failure, never a skip.
pub fn fox_path() -> String {
    let p = std::env::var(FOX_RIG_VAR).unwrap_or_else(|_| {
        panic!("{FOX_RIG_VAR} is not set: name the fox rig's transforms.json to run the fox-rig checks")
    });
    assert!(std::path::Path::new(&p).is_file(), "{FOX_RIG_VAR} names {p:?}, which is not a file");
    p
}

/// The TUM fr1/xyz trajectory (CC BY 4.0, copied with attribution in tests/data).
pub fn tum_path() -> &'static str {
    concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/tum_fr1_xyz_groundtruth.txt")
}

/// d/dx_k of f by central differences, for every k.
pub fn numeric_grad(f: &dyn Fn(&[f64]) -> f64, x: &[f64]) -> Vec<f64> {
    let h = 1e-6;
    let mut x = x.to_vec();
    (0..x.len())
        .map(|k| {
            let x0 = x[k];
            x[k] = x0 + h;
            let fp = f(&x);
            x[k] = x0 - h;
            let fm = f(&x);
            x[k] = x0;
            (fp - fm) / (2.0 * h)
        })
        .collect()
}

#[track_caller]
pub fn assert_grad(what: &str, analytic: &[f64], numeric: &[f64]) {
    let scale = numeric.iter().fold(0.0f64, |m, v| m.max(v.abs())).max(1e-12);
    let err = analytic.iter().zip(numeric).fold(0.0f64, |m, (a, b)| m.max((a - b).abs())) / scale;
    assert!(err < 1e-6, "{what}: analytic vs finite differences differ by {err:.2e} (relative)");
}

pub fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Uniform values in [-1, 1).
pub fn randv(r: &mut impl Rng, n: usize) -> Vec<f64> {
    (0..n).map(|_| r.random_range(-1.0..1.0)).collect()
}

/// The three dense-layer paths.
pub const PATHS: [tgraph::gpu::LinearPath; 3] = [
    tgraph::gpu::LinearPath::Portable,
    tgraph::gpu::LinearPath::CpuSubgroup,
    tgraph::gpu::LinearPath::CpuNoSubgroup,
];

/// An engine on one dense-layer path and kernel tier.
pub fn path_engine(path: tgraph::gpu::LinearPath, tier: tgraph::gpu::KernelTier) -> tgraph::Engine {
    quiet_display_probe();
    tgraph::Engine::with_options(tgraph::gpu::EngineOptions {
        linear: Some(path),
        tier: Some(tier),
        ..Default::default()
    })
    .unwrap()
}

/// The bits of each value, for bitwise comparisons.
pub fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}
