//! AdamW exactly as `torch.optim.AdamW` (amsgrad off), one fused kernel over the flat
//! parameter buffer (`shaders/adamw.wgsl`).
use super::u32_of;
use crate::error::Result;
use crate::gpu::kernels::Kernel;
use crate::gpu::{grid_1d, Binding, Commands};

const ADAMW: Kernel = Kernel::new("adamw", "adamw");

/// Hyper-parameters (SPEC §5 defaults).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AdamWConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        AdamWConfig {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.01,
        }
    }
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct AdamWParams {
    len: u32,
    _p0: u32,
    _p1: u32,
    _p2: u32,
    decay: f32,
    w1: f32,
    beta2: f32,
    w2: f32,
    step_size: f32,
    bc2_sqrt: f32,
    eps: f32,
    _p3: u32,
}

/// The scalars of step `t` (1-based), computed in f64 and rounded once, as PyTorch does.
fn scalars(c: &AdamWConfig, t: u64) -> (f32, f32, f32, f32, f32, f32, f32) {
    let bc1 = 1.0 - c.beta1.powi(t as i32);
    let bc2 = 1.0 - c.beta2.powi(t as i32);
    (
        (1.0 - c.lr * c.weight_decay) as f32,
        (1.0 - c.beta1) as f32,
        c.beta2 as f32,
        (1.0 - c.beta2) as f32,
        (c.lr / bc1) as f32,
        bc2.sqrt() as f32,
        c.eps as f32,
    )
}

/// One AdamW step `t` (1-based) over `len` parameters.
#[allow(clippy::too_many_arguments)]
pub fn step(
    cmds: &mut Commands,
    cfg: &AdamWConfig,
    t: u64,
    len: usize,
    theta: &Binding,
    grad: &Binding,
    m: &Binding,
    v: &Binding,
) -> Result<()> {
    let (decay, w1, beta2, w2, step_size, bc2_sqrt, eps) = scalars(cfg, t);
    let p = AdamWParams {
        len: u32_of("parameters", len)?,
        _p0: 0,
        _p1: 0,
        _p2: 0,
        decay,
        w1,
        beta2,
        w2,
        step_size,
        bc2_sqrt,
        eps,
        _p3: 0,
    };
    cmds.dispatch(
        ADAMW,
        &p,
        &[theta.clone(), grad.clone(), m.clone(), v.clone()],
        grid_1d(len, 256),
    )
}

pub mod cpu {
    use super::AdamWConfig;
    /// The same step in f32, operation by operation (what the kernel computes).
    pub fn step_f32(
        cfg: &AdamWConfig,
        t: u64,
        theta: &mut [f32],
        g: &[f32],
        m: &mut [f32],
        v: &mut [f32],
    ) {
        let (decay, w1, beta2, w2, step_size, bc2_sqrt, eps) = super::scalars(cfg, t);
        for i in 0..theta.len() {
            let th = theta[i] * decay;
            m[i] += w1 * (g[i] - m[i]);
            v[i] = v[i] * beta2 + w2 * g[i] * g[i];
            let denom = v[i].sqrt() / bc2_sqrt + eps;
            theta[i] = th + (-step_size) * (m[i] / denom);
        }
    }
    /// The textbook formula of SPEC §5 in f64.
    pub fn step_f64(
        cfg: &AdamWConfig,
        t: u64,
        theta: &mut [f64],
        g: &[f64],
        m: &mut [f64],
        v: &mut [f64],
    ) {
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
