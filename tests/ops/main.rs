//! The engine's ops, one module per op family of `src/ops/`: each GPU kernel against its f64
//! CPU reference, each CPU backward against central finite differences, the fused epilogues
//! against f64 and the separate passes, and the PyTorch fixtures; `shaders` holds the checks
//! over every kernel family. One test binary (`cargo test --test ops [FILTER]`).
#[path = "../common/mod.rs"]
mod common;

mod activation;
mod adamw;
mod attention;
mod decode_loss;
mod l1_loss;
mod layer_norm;
mod linear;
mod pair_embed;
mod pair_gather;
mod shaders;
mod transformer_layer;

use common::*;
use tgraph::BatchLayout;
use tgraph::NormParam;
use tgraph::{Norm, Param, TensorView};

// Shared by more than one op's module.
fn layouts() -> Vec<BatchLayout> {
    vec![
        BatchLayout::new(&[0, 2], 2).unwrap(),
        BatchLayout::new(&[0, 3, 5, 9, 17], 17).unwrap(),
        BatchLayout::uniform(5, 8).unwrap(),
    ]
}

const EPS: f32 = 1e-5;

/// `assert_close` that names a non-finite GPU value as such (`rel_err` already reads one as an
/// infinite error, so this changes the message, not the outcome).
#[track_caller]
fn close(what: &str, a: &[f32], b: &[f64], tol: f64) {
    assert!(a.iter().all(|v| v.is_finite()), "{what}: non-finite values");
    assert_close(what, a, b, tol);
}

/// γ and β in a flat buffer at unaligned offsets `[pad | γ | β]`, with a gradient buffer
/// pre-filled with `grad0` (the backward must add to it).
fn norm_param(gamma: &[f32], beta: &[f32], grad0: &[f32]) -> NormParam {
    let e = engine();
    let (pad, d) = (3, gamma.len());
    let mut flat = vec![0.5f32; pad];
    flat.extend(gamma);
    flat.extend(beta);
    let mut g = vec![0.0f32; pad];
    g.extend(grad0);
    let on =
        |buf| Norm { gain: TensorView::vector(&buf, pad, d), bias: TensorView::vector(&buf, pad + d, d) };
    Param { values: on(e.upload(&flat).unwrap()), grads: on(e.upload(&g).unwrap()) }
}

/// Runs the PyTorch op fixture `tests/fixtures/NAME.op.safetensors` through
/// `tgraph-conformance` (the checks the browser page runs too: the same ops, to its `OP_TOL`)
/// on the test engine, and fails naming every tensor beyond tolerance and its kernels.
#[track_caller]
fn check_op_fixture(name: &str) {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(format!("{name}.op.safetensors"));
    let bytes = std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    let devs = pollster::block_on(tgraph_conformance::op_fixture(engine(), name, &bytes))
        .unwrap_or_else(|e| panic!("{name}: {e}"));
    assert!(!devs.is_empty(), "{name}: nothing compared");
    let failed: Vec<String> = devs.iter().filter(|d| !d.ok()).map(|d| d.to_string()).collect();
    assert!(
        failed.is_empty(),
        "{} of {} tensors beyond tolerance:\n{}",
        failed.len(),
        devs.len(),
        failed.join("\n")
    );
}

/// The comparison every kernel test relies on cannot be passed by a NaN output (a NaN never
/// wins a max-fold, so without the check it would read as a zero error).
#[test]
fn a_non_finite_output_is_never_close() {
    assert!(rel_err(&[1.0, f32::NAN], &[1.0, 2.0]).is_infinite());
    assert!(rel_err(&[f32::INFINITY], &[1.0]).is_infinite());
    assert_eq!(rel_err(&[1.0, 2.0], &[1.0, 2.0]), 0.0);
}
