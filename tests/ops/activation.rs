//! The element-wise kernels (`activation`): leaky ReLU, its backward and the add against f64;
//! `accumulate` copying or adding; the leaky ReLU's backward against finite differences; the
//! leaky ReLU's PyTorch fixtures (`F.leaky_relu`, slopes 0.01 and 0, exact zeros in x).
use super::check_op_fixture;
use super::common::*;
use tgraph::ops::activation;
use tgraph::GradOut;
use tgraph::Tensor;

#[test]
fn leaky_relu_and_adds_match_cpu() {
    let e = engine();
    let mut r = rng(2);
    for len in [1usize, 7, 256, 1000, 70_001] {
        let (mut x32, _) = rand_vec(&mut r, len);
        x32[0] = 0.0; // x = 0 takes the slope branch, as in PyTorch
        let x = to_f64(&x32);
        let (dy32, dy) = rand_vec(&mut r, len);
        let xt = Tensor::from_host(e, &x32, len, 1).unwrap();
        let dyt = Tensor::from_host(e, &dy32, len, 1).unwrap();
        let y = Tensor::empty(e, len, 1).unwrap();
        let dx = Tensor::from_host(e, &vec![2.0; len], len, 1).unwrap();
        let sum = Tensor::empty(e, len, 1).unwrap();
        let slope = 0.01f32;
        let mut c = e.commands("test");
        activation::leaky_relu(&mut c, slope, &xt.view(), &y.view()).unwrap();
        activation::leaky_relu_backward(
            &mut c,
            slope,
            &xt.view(),
            &dyt.view(),
            &GradOut::accumulate(dx.view()),
        )
        .unwrap();
        activation::add(&mut c, &xt.view(), &dyt.view(), &sum.view()).unwrap();
        c.submit().unwrap();
        let s = slope as f64;
        assert_close("leaky_relu", &y.to_host(e).unwrap(), &activation::cpu::leaky_relu(&x, s), 1e-7);
        let want: Vec<f64> =
            activation::cpu::leaky_relu_backward(&x, &dy, s).iter().map(|v| v + 2.0).collect();
        assert_close("leaky_relu_backward", &dx.to_host(e).unwrap(), &want, 1e-7);
        let want: Vec<f64> = x.iter().zip(&dy).map(|(a, b)| a + b).collect();
        assert_close("add", &sum.to_host(e).unwrap(), &want, 1e-7);
        if len == 1 {
            assert_eq!(dx.to_host(e).unwrap()[0], 2.0 + slope * dy32[0]);
        }
    }
}

#[test]
fn accumulate_copies_or_adds_into_its_output() {
    let e = engine();
    let mut r = rng(11);
    for len in [1usize, 3, 4, 5, 1000, 70_001] {
        let (src32, src) = rand_vec(&mut r, len);
        let (old32, old) = rand_vec(&mut r, len);
        let srct = Tensor::from_host(e, &src32, len, 1).unwrap();
        let copy = Tensor::from_host(e, &old32, len, 1).unwrap();
        let sum = Tensor::from_host(e, &old32, len, 1).unwrap();
        let mut c = e.commands("test");
        activation::accumulate(&mut c, &srct.view(), &GradOut::write(copy.view())).unwrap();
        activation::accumulate(&mut c, &srct.view(), &GradOut::accumulate(sum.view())).unwrap();
        c.submit().unwrap();
        assert_close(&format!("accumulate copy, {len}"), &copy.to_host(e).unwrap(), &src, 0.0);
        let want: Vec<f64> = src.iter().zip(&old).map(|(a, b)| a + b).collect();
        assert_close(&format!("accumulate add, {len}"), &sum.to_host(e).unwrap(), &want, 1e-7);
        // Added exactly once: f32 addition, not a re-add of an earlier vec4.
        let got = sum.to_host(e).unwrap();
        assert!(
            got.iter().zip(src32.iter().zip(&old32)).all(|(g, (a, b))| *g == a + b),
            "accumulate add, {len}"
        );
    }
}

#[test]
fn leaky_relu_backward_matches_finite_differences() {
    let mut r = rng(11);
    // Keep away from the kink at 0, where the derivative is one-sided.
    let x: Vec<f64> = randv(&mut r, 40).into_iter().map(|v| if v.abs() < 1e-3 { 0.5 } else { v }).collect();
    let u = randv(&mut r, 40);
    let dx = activation::cpu::leaky_relu_backward(&x, &u, 0.01);
    assert_grad("leaky_relu", &dx, &numeric_grad(&|x| dot(&u, &activation::cpu::leaky_relu(x, 0.01)), &x));
}

/// The element-wise ops take dense views of equally many elements, whatever their shapes
/// (`[n, 1]` and `[1, n]` alike); other counts, or a view that is not dense, are refused
/// before anything is recorded.
#[test]
fn element_wise_ops_refuse_operands_of_other_lengths() {
    let e = engine();
    let (x, y) = (Tensor::empty(e, 7, 1).unwrap(), Tensor::empty(e, 1, 8).unwrap());
    let mut c = e.commands("test");
    let err = activation::leaky_relu(&mut c, 0.01, &x.view(), &y.view()).unwrap_err();
    assert!(matches!(err, tgraph::Error::Shape { .. }), "{err}");
    let err = activation::add(&mut c, &x.view(), &y.view(), &x.view()).unwrap_err();
    assert!(matches!(err, tgraph::Error::Shape { .. }), "{err}");
    let err =
        activation::accumulate(&mut c, &y.view().columns(1, 7), &GradOut::accumulate(x.view())).unwrap_err();
    assert!(matches!(err, tgraph::Error::Layout { .. }), "{err}");
    assert_eq!(c.num_dispatches(), 0);
    activation::accumulate(&mut c, &y.view().columns(0, 7).t(), &GradOut::accumulate(x.view())).unwrap();
    assert_eq!(c.num_dispatches(), 1);
}

/// `F.leaky_relu(x, slope)` from `make_op_fixtures.py`, forward and backward of
/// `L = Σ u ⊙ y`, with every fifth x exactly zero (PyTorch's x = 0 takes the slope branch).
#[test]
fn leaky_relu_matches_pytorch_fixtures() {
    for name in ["leaky_relu_s001", "leaky_relu_s0"] {
        check_op_fixture(name);
    }
}
