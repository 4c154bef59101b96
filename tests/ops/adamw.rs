//! The optimiser (`adamw`): the step against its f32 mirror and the f64 formula, and a step
//! with non-finite gradients refused (no change, not counted, flagged); the PyTorch fixture
//! (`torch.optim.AdamW`, 5 steps, non-default betas, ε and weight decay).
use super::check_op_fixture;
use super::common::*;
use tgraph::ops::adamw;
use tgraph::Tensor;

fn adamw_buffers(e: &tgraph::Engine, cfg: &adamw::AdamWConfig) -> (Tensor, Tensor) {
    let state = e.upload(&[0u32, 0u32]).unwrap();
    let table = adamw::table(cfg, 16);
    (Tensor::from_pooled(state, 2, 1), Tensor::from_host(e, &table, table.len(), 1).unwrap())
}

fn run_adamw(
    e: &tgraph::Engine,
    cfg: &adamw::AdamWConfig,
    ts: [&Tensor; 4],
    g: &Tensor,
    opt: &(Tensor, Tensor),
) {
    let mut c = e.commands("test");
    let ab =
        adamw::AdamWBuffers { state: opt.0.buffer(), table: opt.1.buffer(), table_len: opt.1.rows() / 2 };
    let (theta, grad, m, v) = (ts[0].view(), g.view(), ts[1].view(), ts[2].view());
    let t = adamw::AdamWTensors { theta: &theta, grad: &grad, m: &m, v: &v };
    adamw::step(&mut c, cfg, &t, &ab).unwrap();
    c.submit().unwrap();
    let _ = ts[3];
}

#[test]
fn adamw_matches_the_f32_mirror_and_the_formula() {
    let e = engine();
    let mut r = rng(5);
    let len = 1000;
    let cfg = adamw::AdamWConfig { lr: 1e-2, weight_decay: 0.1, ..Default::default() };
    let (th32, th) = rand_vec(&mut r, len);
    let theta = Tensor::from_host(e, &th32, len, 1).unwrap();
    let m = Tensor::from_host(e, &vec![0.0; len], len, 1).unwrap();
    let v = Tensor::from_host(e, &vec![0.0; len], len, 1).unwrap();
    let opt = adamw_buffers(e, &cfg);
    let (mut cth, mut cm, mut cv) = (th32.clone(), vec![0.0f32; len], vec![0.0f32; len]);
    let (mut dth, mut dm, mut dv) = (th.clone(), vec![0.0f64; len], vec![0.0f64; len]);
    for t in 1..=5u64 {
        let (g32, g) = rand_vec(&mut r, len);
        let gt = Tensor::from_host(e, &g32, len, 1).unwrap();
        run_adamw(e, &cfg, [&theta, &m, &v, &gt], &gt, &opt);
        adamw::cpu::step_f32(&cfg, t, &mut cth, &g32, &mut cm, &mut cv);
        adamw::cpu::step_f64(&cfg, t, &mut dth, &g, &mut dm, &mut dv);
    }
    let got = theta.to_host(e).unwrap();
    assert_close("adamw vs f32 mirror", &got, &to_f64(&cth), 1e-6);
    assert_close("adamw vs f64 formula", &got, &dth, 1e-5);
    assert_close("exp_avg_sq", &v.to_host(e).unwrap(), &dv, 1e-5);
    let state: Vec<u32> = e.read(opt.0.buffer(), 0, 2).unwrap();
    assert_eq!(state, vec![5, 0]);
}

#[test]
fn adamw_refuses_a_step_with_non_finite_gradients() {
    let e = engine();
    let mut r = rng(6);
    let len = 300;
    let cfg = adamw::AdamWConfig::default();
    let (th32, _) = rand_vec(&mut r, len);
    let theta = Tensor::from_host(e, &th32, len, 1).unwrap();
    let m = Tensor::from_host(e, &vec![0.0; len], len, 1).unwrap();
    let v = Tensor::from_host(e, &vec![0.0; len], len, 1).unwrap();
    let opt = adamw_buffers(e, &cfg);
    let (g32, _) = rand_vec(&mut r, len);
    let g = Tensor::from_host(e, &g32, len, 1).unwrap();
    run_adamw(e, &cfg, [&theta, &m, &v, &g], &g, &opt);
    let before = (theta.to_host(e).unwrap(), m.to_host(e).unwrap(), v.to_host(e).unwrap());
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        let mut gb = g32.clone();
        gb[len - 1] = bad;
        let gbt = Tensor::from_host(e, &gb, len, 1).unwrap();
        run_adamw(e, &cfg, [&theta, &m, &v, &gbt], &gbt, &opt);
        let after = (theta.to_host(e).unwrap(), m.to_host(e).unwrap(), v.to_host(e).unwrap());
        assert_eq!(before, after, "a step with a {bad} gradient changed the state");
        let state: Vec<u32> = e.read(opt.0.buffer(), 0, 2).unwrap();
        assert_eq!(state, vec![1, 1], "refused step must not count, and must be flagged");
    }
    // The next good step is step 2, with step-2 bias corrections.
    run_adamw(e, &cfg, [&theta, &m, &v, &g], &g, &opt);
    let (mut cth, mut cm, mut cv) = (th32.clone(), vec![0.0f32; len], vec![0.0f32; len]);
    adamw::cpu::step_f32(&cfg, 1, &mut cth, &g32, &mut cm, &mut cv);
    adamw::cpu::step_f32(&cfg, 2, &mut cth, &g32, &mut cm, &mut cv);
    assert_close("theta after refused steps", &theta.to_host(e).unwrap(), &to_f64(&cth), 1e-6);
    let state: Vec<u32> = e.read(opt.0.buffer(), 0, 2).unwrap();
    assert_eq!(state, vec![2, 0]);
}

/// `torch.optim.AdamW` (amsgrad off) from `make_op_fixtures.py`: 5 steps on one tensor with a
/// given gradient per step (one element's always zero); the parameters and both moments after
/// every step.
#[test]
fn adamw_matches_the_pytorch_fixture() {
    check_op_fixture("adamw_5steps");
}
