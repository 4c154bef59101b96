//! LayerNorm (`layer_norm`): forward and backward against f64 on awkward shapes, accumulating
//! and overwriting; the backward against finite differences; the PyTorch fixtures
//! (`nn.LayerNorm`, tests/fixtures/make_op_fixtures.py).
use super::common::*;
use super::{check_op_fixture, close, norm_param, EPS};
use tgraph::ops::layer_norm;
use tgraph::GradOut;
use tgraph::Tensor;

#[test]
fn layer_norm_forward_and_backward_match_cpu() {
    let e = engine();
    let mut r = rng(31);
    for &(rows, d) in &[(1, 1), (3, 5), (17, 7), (33, 128), (5, 3), (64, 20), (2, 130)] {
        let (x32, _) = rand_vec(&mut r, rows * d);
        // Rows with different means and spreads, so that the normalisation does something.
        let x32: Vec<f32> = x32.iter().enumerate().map(|(k, v)| v * (1.0 + (k / d) as f32) + 0.3).collect();
        let x = to_f64(&x32);
        let (g32, g) = rand_vec(&mut r, d);
        let (b32, b) = rand_vec(&mut r, d);
        let (dy32, dy) = rand_vec(&mut r, rows * d);
        let (gr32, gr) = rand_vec(&mut r, 2 * d);
        let (dx0_32, dx0) = rand_vec(&mut r, rows * d);
        let p = norm_param(&g32, &b32, &gr32);
        let xt = Tensor::from_host(e, &x32, rows, d).unwrap();
        let dyt = Tensor::from_host(e, &dy32, rows, d).unwrap();
        let stats = Tensor::empty(e, rows, 2).unwrap();
        let y = Tensor::empty(e, rows, d).unwrap();
        let dx = Tensor::from_host(e, &dx0_32, rows, d).unwrap();
        let mut c = e.commands("test");
        layer_norm::forward(&mut c, &p.values, EPS, &xt.view(), &stats.view(), &y.view()).unwrap();
        let (xv, sv, dyv, dxv) = (xt.view(), stats.view(), dyt.view(), dx.view());
        let (dx_add, dx_write) = (GradOut::accumulate(dxv.clone()), GradOut::write(dxv));
        layer_norm::backward(&mut c, &p, EPS, &xv, &sv, &dyv, Some(&dx_add)).unwrap();
        c.submit().unwrap();
        let what = format!("{rows}×{d}");
        let want_y = layer_norm::cpu::forward(&x, &g, &b, d, EPS as f64);
        close(&format!("{what} y"), &y.to_host(e).unwrap(), &want_y, 2e-5);
        let (wdx, wdg, wdb) = layer_norm::cpu::backward(&x, &g, &dy, d, EPS as f64);
        let wdx: Vec<f64> = wdx.iter().zip(&dx0).map(|(a, b)| a + b).collect();
        close(&format!("{what} dx (accumulated)"), &dx.to_host(e).unwrap(), &wdx, 2e-5);
        let grads = e.read_f32(&p.grads.gain.buffer, 3, 2 * d).unwrap();
        let want: Vec<f64> = wdg.iter().chain(&wdb).zip(&gr).map(|(a, b)| a + b).collect();
        close(&format!("{what} dγ, dβ (accumulated)"), &grads, &want, 2e-5);
        // Overwriting instead of accumulating.
        let mut c = e.commands("test");
        layer_norm::backward(&mut c, &p, EPS, &xv, &sv, &dyv, Some(&dx_write)).unwrap();
        c.submit().unwrap();
        let (wdx, _, _) = layer_norm::cpu::backward(&x, &g, &dy, d, EPS as f64);
        close(&format!("{what} dx"), &dx.to_host(e).unwrap(), &wdx, 2e-5);
    }
}

#[test]
fn layer_norm_backward_matches_finite_differences() {
    let mut r = rng(33);
    let (rows, d, eps) = (4, 5, 1e-5);
    let (x, g, b, u) = (randv(&mut r, rows * d), randv(&mut r, d), randv(&mut r, d), randv(&mut r, rows * d));
    let (dx, dg, db) = layer_norm::cpu::backward(&x, &g, &u, d, eps);
    let f = layer_norm::cpu::forward;
    assert_grad("dx", &dx, &numeric_grad(&|x| dot(&u, &f(x, &g, &b, d, eps)), &x));
    assert_grad("dγ", &dg, &numeric_grad(&|g| dot(&u, &f(&x, g, &b, d, eps)), &g));
    assert_grad("dβ", &db, &numeric_grad(&|b| dot(&u, &f(&x, &g, b, d, eps)), &b));
}

#[test]
fn layer_norm_matches_pytorch_fixtures() {
    for name in ["layer_norm_d20", "layer_norm_d7_eps"] {
        check_op_fixture(name);
    }
}

/// A view the kernels cannot index from element 0 of its binding (rows not one after another,
/// or an offset) is an `Error::Layout`, before anything is recorded; a dense one in a larger
/// buffer runs.
#[test]
fn layer_norm_refuses_views_that_are_not_dense() {
    let e = engine();
    let p = norm_param(&[1.0; 4], &[0.0; 4], &[0.0; 8]);
    let x = Tensor::empty(e, 3, 8).unwrap();
    let (stats, y) = (Tensor::empty(e, 3, 2).unwrap(), Tensor::empty(e, 3, 4).unwrap());
    let mut c = e.commands("test");
    for xv in [x.view().columns(0, 4), x.view().columns(4, 4)] {
        let err = layer_norm::forward(&mut c, &p.values, EPS, &xv, &stats.view(), &y.view()).unwrap_err();
        assert!(matches!(err, tgraph::Error::Layout { .. }), "{err}");
    }
    assert_eq!(c.num_dispatches(), 0);
    let xv = tgraph::TensorView::row_major(x.buffer(), 0, 3, 4);
    layer_norm::forward(&mut c, &p.values, EPS, &xv, &stats.view(), &y.view()).unwrap();
    assert_eq!(c.num_dispatches(), 2);
}
