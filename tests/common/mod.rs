//! Helpers shared by the integration tests.
#![allow(dead_code)]
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::sync::OnceLock;
use tgraph::Engine;

/// The engine every test uses. No adapter is a failure, never a skip: a suite that passes
/// without running its GPU tests proves nothing.
pub fn engine() -> &'static Engine {
    static ENGINE: OnceLock<Engine> = OnceLock::new();
    ENGINE.get_or_init(|| match Engine::new() {
        Ok(e) => e,
        Err(e) => panic!("no usable GPU adapter for the tests: {e}"),
    })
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
    let scale = b.iter().fold(0.0f64, |m, x| m.max(x.abs())).max(1e-30);
    a.iter().zip(b).fold(0.0f64, |m, (x, y)| m.max((*x as f64 - y).abs())) / scale
}

#[track_caller]
pub fn assert_close(what: &str, a: &[f32], b: &[f64], tol: f64) {
    let e = rel_err(a, b);
    assert!(e <= tol, "{what}: relative error {e:.3e} > {tol:.1e}");
}

/// The fox rig, read from the shared data folder (its licence forbids copying it here).
pub fn fox_path() -> &'static str {
    let p = concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data/rigs/fox/transforms.json");
    assert!(
        std::path::Path::new(p).exists(),
        "the fox rig is missing at {p}; these tests read it from the shared data folder \
         (shared/data/rigs/README.md) and it must not be copied into the project"
    );
    p
}

/// The TUM fr1/xyz trajectory (CC BY 4.0, copied with attribution in tests/data).
pub fn tum_path() -> &'static str {
    concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/tum_fr1_xyz_groundtruth.txt")
}
