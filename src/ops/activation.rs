//! LeakyReLU forward/backward and the element-wise adds of the residual block and of
//! gradient accumulation (`shaders/activation.wgsl`). The kernels work in vec4s: a length
//! that is not a multiple of 4 computes its last vec4 into the padding of the bindings,
//! which must therefore cover whole vec4s (`Tensor::binding` rounds up to 16 bytes inside
//! pooled buffers; a binding without that room is refused, never overrun).
use super::u32_of;
use crate::error::Result;
use crate::gpu::kernels::{params_layout, Bind::*, Family, Kernel};
use crate::gpu::{grid_1d, invocations, Binding, Commands};

pub const FAMILY: Family = Family {
    name: "activation",
    source: concat!(prelude!(), include_str!("../../shaders/activation.wgsl")),
    layout: &[Uniform, Read, Read, ReadWrite],
    params: params_layout!(EltParams { len, flags, slope, _p0 }),
    requires: wgpu::Features::empty(),
};

const LEAKY_RELU: Kernel = Kernel::new(&FAMILY, "leaky_relu");
const LEAKY_RELU_BACKWARD: Kernel = Kernel::new(&FAMILY, "leaky_relu_backward");
const ADD: Kernel = Kernel::new(&FAMILY, "add");
const ACCUMULATE: Kernel = Kernel::new(&FAMILY, "accumulate");

/// Invocations per workgroup (`@workgroup_size(256)`).
const WG: usize = 256;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct EltParams {
    /// vec4s, not elements.
    len: u32,
    flags: u32,
    slope: f32,
    _p0: u32,
}

/// What the invocations can touch of x, y_in and out: vec4 `i` for every
/// `i < min(p.len, invocations)` of each binding the entry point reads (y_in only where
/// `uses_y`).
fn reach(p: &EltParams, groups: [u32; 3], uses_y: bool) -> [u64; 3] {
    let n = 16 * (p.len as u64).min(invocations(groups, WG as u64));
    [n, if uses_y { n } else { 0 }, n]
}

/// One element-wise pass: `len` elements, the leaky ReLU's slope, whether `out` is added to.
struct Elt {
    len: usize,
    slope: f32,
    acc: bool,
}

fn run(
    cmds: &mut Commands,
    k: Kernel,
    e: Elt,
    x: &Binding,
    y: Option<&Binding>,
    out: &Binding,
) -> Result<()> {
    let Elt { len, slope, acc } = e;
    let vecs = len.div_ceil(4);
    let params = EltParams { len: u32_of("elements", vecs)?, flags: acc as u32, slope, _p0: 0 };
    let groups = grid_1d(vecs, WG);
    // An unused y_in slot binds x again (read-only aliasing is allowed).
    let bindings = [x.clone(), y.unwrap_or(x).clone(), out.clone()];
    cmds.dispatch(k, &params, &bindings, &reach(&params, groups, y.is_some()), groups)
}

/// `out = x > 0 ? x : slope·x` over `len` elements.
pub fn leaky_relu(cmds: &mut Commands, len: usize, slope: f32, x: &Binding, out: &Binding) -> Result<()> {
    run(cmds, LEAKY_RELU, Elt { len, slope, acc: false }, x, None, out)
}

/// `dx (+)= dy · (x > 0 ? 1 : slope)` over `len` elements.
pub fn leaky_relu_backward(
    cmds: &mut Commands,
    len: usize,
    slope: f32,
    x: &Binding,
    dy: &Binding,
    dx: &Binding,
    accumulate: bool,
) -> Result<()> {
    run(cmds, LEAKY_RELU_BACKWARD, Elt { len, slope, acc: accumulate }, x, Some(dy), dx)
}

/// `out = a + b` over `len` elements.
pub fn add(cmds: &mut Commands, len: usize, a: &Binding, b: &Binding, out: &Binding) -> Result<()> {
    run(cmds, ADD, Elt { len, slope: 0.0, acc: false }, a, Some(b), out)
}

/// `out (+)= src` over `len` elements: copies a gradient, or adds it into one that already
/// exists.
pub fn accumulate(
    cmds: &mut Commands,
    len: usize,
    src: &Binding,
    out: &Binding,
    add_into: bool,
) -> Result<()> {
    run(cmds, ACCUMULATE, Elt { len, slope: 0.0, acc: add_into }, src, None, out)
}

pub mod cpu {
    pub fn leaky_relu(x: &[f64], slope: f64) -> Vec<f64> {
        x.iter().map(|&v| if v > 0.0 { v } else { slope * v }).collect()
    }
    pub fn leaky_relu_backward(x: &[f64], dy: &[f64], slope: f64) -> Vec<f64> {
        x.iter().zip(dy).map(|(&v, &g)| if v > 0.0 { g } else { slope * g }).collect()
    }
}
