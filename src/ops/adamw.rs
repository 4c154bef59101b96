//! AdamW exactly as `torch.optim.AdamW` (amsgrad off), one fused kernel over the flat
//! parameter buffer (`shaders/adamw.wgsl`).
use super::u32_of;
use crate::error::Result;
use crate::gpu::kernels::{params_layout, Bind::*, Family, Kernel};
use crate::gpu::pool::GpuBuffer;
use crate::gpu::{grid_1d, invocations, Binding, Commands};
use crate::tensor::TensorView;
use std::sync::Arc;

pub(crate) const FAMILY: Family = Family {
    name: "adamw",
    source: include_str!("../../shaders/adamw.wgsl"),
    layout: &[Uniform, ReadWrite, Read, ReadWrite, ReadWrite, ReadWrite, Read],
    params: params_layout!(AdamWParams {
        len,
        table_len,
        _p1,
        _p2,
        decay,
        w1,
        beta2,
        w2,
        eps,
        _p3,
        _p4,
        _p5
    }),
    requires: wgpu::Features::empty(),
};

const ADAMW: Kernel = Kernel::new(&FAMILY, "adamw");

/// Hyper-parameters (docs/spec.md §5 defaults).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AdamWConfig {
    /// Learning rate.
    pub lr: f64,
    /// β₁, the first moment's decay.
    pub beta1: f64,
    /// β₂, the second moment's decay.
    pub beta2: f64,
    /// ε, added to the second moment's square root.
    pub eps: f64,
    /// Decoupled weight decay.
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        AdamWConfig { lr: 1e-3, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.01 }
    }
}

const CHECK_FINITE: Kernel = Kernel::new(&FAMILY, "check_finite");
const COMMIT: Kernel = Kernel::new(&FAMILY, "commit");
const RESET_FLAG: Kernel = Kernel::new(&FAMILY, "reset_flag");

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct AdamWParams {
    len: u32,
    table_len: u32,
    _p1: u32,
    _p2: u32,
    decay: f32,
    w1: f32,
    beta2: f32,
    w2: f32,
    eps: f32,
    _p3: u32,
    _p4: u32,
    _p5: u32,
}

/// The scalars of step `t` (1-based) that PyTorch computes in f64 and rounds once:
/// `(step_size, √(1 − β2^t))`.
pub fn step_scalars(c: &AdamWConfig, t: u64) -> (f32, f32) {
    let bc1 = 1.0 - c.beta1.powi(t as i32);
    let bc2 = 1.0 - c.beta2.powi(t as i32);
    ((c.lr / bc1) as f32, bc2.sqrt() as f32)
}

/// The per-step scalar table for steps `1..=steps`, laid out as the kernel reads it.
pub fn table(c: &AdamWConfig, steps: u64) -> Vec<f32> {
    (1..=steps)
        .flat_map(|t| {
            let (a, b) = step_scalars(c, t);
            [a, b]
        })
        .collect()
}

/// The GPU side of the optimizer: `state = [steps applied, non-finite flag]` (u32) and the
/// scalar table for steps `1..=table_len`.
pub struct AdamWBuffers<'a> {
    /// `[steps applied, non-finite flag]`, u32.
    pub state: &'a Arc<GpuBuffer>,
    /// The per-step scalars ([`table`]), for steps `1..=table_len`.
    pub table: &'a Arc<GpuBuffer>,
    /// Steps the table covers.
    pub table_len: usize,
}

/// What one step reads and updates, dense and of one length: the parameters `theta`, their
/// gradients `grad`, and AdamW's moments `m` (`exp_avg`) and `v` (`exp_avg_sq`).
pub struct AdamWTensors<'a> {
    /// The parameters.
    pub theta: &'a TensorView,
    /// Their gradients.
    pub grad: &'a TensorView,
    /// The first moment (`exp_avg`).
    pub m: &'a TensorView,
    /// The second moment (`exp_avg_sq`).
    pub v: &'a TensorView,
}

/// Records one guarded AdamW step over every parameter of `t.theta` (a multiple of 4): reset
/// the flag, flag non-finite gradients, step (skipped when flagged), count the step if it was
/// applied.
pub fn step(cmds: &mut Commands, cfg: &AdamWConfig, t: &AdamWTensors, opt: &AdamWBuffers) -> Result<()> {
    let len = t.theta.len();
    for (what, x) in [("AdamW gradients", t.grad), ("AdamW exp_avg", t.m), ("AdamW exp_avg_sq", t.v)] {
        if x.len() != len {
            return Err(crate::Error::shape(what, len, x.len()));
        }
    }
    let [theta, grad, m, v] = [t.theta, t.grad, t.m, t.v].map(|x| x.dense_binding("adamw"));
    let (theta, grad, m, v) = (theta?, grad?, m?, v?);
    if !len.is_multiple_of(4) {
        return Err(crate::Error::InvalidInput(format!(
            "AdamW runs on vec4s; {len} parameters is not a multiple of 4"
        )));
    }
    let vecs = len / 4;
    let p = AdamWParams {
        len: u32_of("parameters", vecs)?,
        table_len: u32_of("steps", opt.table_len)?,
        _p1: 0,
        _p2: 0,
        decay: (1.0 - cfg.lr * cfg.weight_decay) as f32,
        w1: (1.0 - cfg.beta1) as f32,
        beta2: cfg.beta2 as f32,
        w2: (1.0 - cfg.beta2) as f32,
        eps: cfg.eps as f32,
        _p3: 0,
        _p4: 0,
        _p5: 0,
    };
    let b = [theta, grad, m, v, Binding::whole(opt.state), Binding::whole(opt.table)];
    let one = [1, 1, 1];
    let groups = grid_1d(vecs, 256);
    cmds.dispatch(RESET_FLAG, &p, &b, &reach(&p, Entry::Flag, one), one)?;
    cmds.dispatch(CHECK_FINITE, &p, &b, &reach(&p, Entry::CheckFinite, groups), groups)?;
    cmds.dispatch(ADAMW, &p, &b, &reach(&p, Entry::Step, groups), groups)?;
    cmds.dispatch(COMMIT, &p, &b, &reach(&p, Entry::Flag, one), one)
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum Entry {
    /// `reset_flag`, `commit`: the state words only.
    Flag,
    CheckFinite,
    Step,
}

/// What the invocations can touch of theta, grad, m, v, state and table: vec4 `i` for
/// `i < min(p.len, invocations)`, the two state words, and `table[2t + 1]` for
/// `t < p.table_len`.
fn reach(p: &AdamWParams, e: Entry, groups: [u32; 3]) -> [u64; 6] {
    let n = 16 * (p.len as u64).min(invocations(groups, 256));
    let state = 8;
    match e {
        Entry::Flag => [0, 0, 0, 0, state, 0],
        Entry::CheckFinite => [0, n, 0, 0, state, 0],
        Entry::Step => [n, n, n, n, state, 8 * p.table_len as u64],
    }
}

#[doc(hidden)] // the tests' f64 oracle, not part of the API
pub mod cpu {
    use super::AdamWConfig;
    /// The same step in f32, operation by operation (what the kernel computes).
    pub fn step_f32(cfg: &AdamWConfig, t: u64, theta: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) {
        let (decay, w1, beta2, w2, eps) = (
            (1.0 - cfg.lr * cfg.weight_decay) as f32,
            (1.0 - cfg.beta1) as f32,
            cfg.beta2 as f32,
            (1.0 - cfg.beta2) as f32,
            cfg.eps as f32,
        );
        let (step_size, bc2_sqrt) = super::step_scalars(cfg, t);
        for i in 0..theta.len() {
            let th = theta[i] * decay;
            m[i] += w1 * (g[i] - m[i]);
            v[i] = v[i] * beta2 + w2 * g[i] * g[i];
            let denom = v[i].sqrt() / bc2_sqrt + eps;
            theta[i] = th + (-step_size) * (m[i] / denom);
        }
    }
    /// The textbook formula of docs/spec.md §5 in f64.
    pub fn step_f64(cfg: &AdamWConfig, t: u64, theta: &mut [f64], g: &[f64], m: &mut [f64], v: &mut [f64]) {
        let bc1 = 1.0 - cfg.beta1.powi(t as i32);
        let bc2 = 1.0 - cfg.beta2.powi(t as i32);
        for i in 0..theta.len() {
            theta[i] *= 1.0 - cfg.lr * cfg.weight_decay;
            m[i] = cfg.beta1 * m[i] + (1.0 - cfg.beta1) * g[i];
            v[i] = cfg.beta2 * v[i] + (1.0 - cfg.beta2) * g[i] * g[i];
            theta[i] -= (cfg.lr / bc1) * m[i] / (v[i].sqrt() / bc2.sqrt() + cfg.eps);
        }
    }
}
