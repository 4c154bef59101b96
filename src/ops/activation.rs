//! LeakyReLU forward/backward and the element-wise adds of the residual block and of
//! gradient accumulation (`shaders/activation.wgsl`).
use super::u32_of;
use crate::error::Result;
use crate::gpu::kernels::Kernel;
use crate::gpu::{grid_1d, Binding, Commands};

const LEAKY_RELU: Kernel = Kernel::new("activation", "leaky_relu");
const LEAKY_RELU_BACKWARD: Kernel = Kernel::new("activation", "leaky_relu_backward");
const ADD: Kernel = Kernel::new("activation", "add");
const ACCUMULATE: Kernel = Kernel::new("activation", "accumulate");

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct EltParams {
    len: u32,
    flags: u32,
    slope: f32,
    _p0: u32,
}

#[allow(clippy::too_many_arguments)]
fn run(
    cmds: &mut Commands,
    k: Kernel,
    len: usize,
    slope: f32,
    acc: bool,
    x: &Binding,
    y: &Binding,
    out: &Binding,
) -> Result<()> {
    let params = EltParams { len: u32_of("elements", len)?, flags: acc as u32, slope, _p0: 0 };
    cmds.dispatch(k, &params, &[x.clone(), y.clone(), out.clone()], grid_1d(len, 256))
}

/// `out = x > 0 ? x : slope·x`.
pub fn leaky_relu(cmds: &mut Commands, len: usize, slope: f32, x: &Binding, out: &Binding) -> Result<()> {
    run(cmds, LEAKY_RELU, len, slope, false, x, x, out)
}

/// `dx (+)= dy · (x > 0 ? 1 : slope)`.
pub fn leaky_relu_backward(
    cmds: &mut Commands,
    len: usize,
    slope: f32,
    x: &Binding,
    dy: &Binding,
    dx: &Binding,
    accumulate: bool,
) -> Result<()> {
    run(cmds, LEAKY_RELU_BACKWARD, len, slope, accumulate, x, dy, dx)
}

/// `out = a + b`.
pub fn add(cmds: &mut Commands, len: usize, a: &Binding, b: &Binding, out: &Binding) -> Result<()> {
    run(cmds, ADD, len, 0.0, false, a, b, out)
}

/// `out (+)= src`: copies a gradient, or adds it into one that already exists.
pub fn accumulate(
    cmds: &mut Commands,
    len: usize,
    src: &Binding,
    out: &Binding,
    add_into: bool,
) -> Result<()> {
    run(cmds, ACCUMULATE, len, 0.0, add_into, src, src, out)
}

pub mod cpu {
    pub fn leaky_relu(x: &[f64], slope: f64) -> Vec<f64> {
        x.iter().map(|&v| if v > 0.0 { v } else { slope * v }).collect()
    }
    pub fn leaky_relu_backward(x: &[f64], dy: &[f64], slope: f64) -> Vec<f64> {
        x.iter().zip(dy).map(|(&v, &g)| if v > 0.0 { g } else { slope * g }).collect()
    }
}
