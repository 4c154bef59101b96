//! LeakyReLU forward/backward and the element-wise adds of the residual block and of
//! gradient accumulation (`shaders/activation.wgsl`). The kernels work in vec4s: a length
//! that is not a multiple of 4 computes its last vec4 into the padding of the bindings,
//! which must therefore cover whole vec4s (a dense view's binding rounds up to 16 bytes
//! inside pooled buffers; a host buffer without that room is refused, never overrun). The
//! ops take dense views of equally many elements, whatever their shapes.
use super::u32_of;
use crate::error::{Error, Result};
use crate::gpu::kernels::{params_layout, Bind::*, Family, Kernel};
use crate::gpu::{grid_1d, invocations, Commands};
use crate::grad_out::GradOut;
use crate::tensor::{Tensor, TensorView};

pub(crate) const FAMILY: Family = Family {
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

/// One element-wise pass: the leaky ReLU's slope, whether `out` is added to.
struct Elt {
    slope: f32,
    acc: bool,
}

/// Runs `k` over the elements of `x` (and `y`, `out`: dense views of as many elements,
/// whatever their shapes), each bound as its elements rounded up to whole vec4s.
fn run(
    cmds: &mut Commands,
    k: Kernel,
    e: Elt,
    x: &TensorView,
    y: Option<&TensorView>,
    out: &TensorView,
) -> Result<()> {
    let Elt { slope, acc } = e;
    let len = x.len();
    for v in y.into_iter().chain([out]) {
        if v.len() != len {
            return Err(Error::shape("element-wise operand elements", len, v.len()));
        }
    }
    let what = "activation";
    let (xb, yb, ob) =
        (x.dense_binding(what)?, y.map(|y| y.dense_binding(what)).transpose()?, out.dense_binding(what)?);
    let vecs = len.div_ceil(4);
    let params = EltParams { len: u32_of("elements", vecs)?, flags: acc as u32, slope, _p0: 0 };
    let groups = grid_1d(vecs, WG);
    // An unused y_in slot binds x again (read-only aliasing is allowed).
    let uses_y = yb.is_some();
    let bindings = [xb.clone(), yb.unwrap_or(xb), ob];
    cmds.dispatch(k, &params, &bindings, &reach(&params, groups, uses_y), groups)
}

/// `out = x > 0 ? x : slope·x`.
pub fn leaky_relu(cmds: &mut Commands, slope: f32, x: &TensorView, out: &TensorView) -> Result<()> {
    run(cmds, LEAKY_RELU, Elt { slope, acc: false }, x, None, out)
}

/// `dx (+)= dy · (x > 0 ? 1 : slope)`.
pub fn leaky_relu_backward(
    cmds: &mut Commands,
    slope: f32,
    x: &TensorView,
    dy: &TensorView,
    dx: &GradOut,
) -> Result<()> {
    run(cmds, LEAKY_RELU_BACKWARD, Elt { slope, acc: dx.accumulates() }, x, Some(dy), &dx.view)
}

/// `out = a + b`.
pub fn add(cmds: &mut Commands, a: &TensorView, b: &TensorView, out: &TensorView) -> Result<()> {
    run(cmds, ADD, Elt { slope: 0.0, acc: false }, a, Some(b), out)
}

/// `out (+)= src`: copies a gradient, or adds it into one that already exists, as `out`'s
/// mode says.
pub fn accumulate(cmds: &mut Commands, src: &TensorView, out: &GradOut) -> Result<()> {
    run(cmds, ACCUMULATE, Elt { slope: 0.0, acc: out.accumulates() }, src, None, &out.view)
}

/// For a kernel that can only overwrite its output: `write` records it into `out` directly
/// when `out` is to be written, else into a scratch tensor (from the recording engine's pool,
/// alive until the submission) that is then added into `out`.
pub fn deposit(
    cmds: &mut Commands,
    out: &GradOut,
    write: impl FnOnce(&mut Commands, &TensorView) -> Result<()>,
) -> Result<()> {
    if !out.accumulates() {
        return write(cmds, &out.view);
    }
    let tmp = Tensor::empty(cmds.engine(), out.view.rows(), out.view.cols())?;
    write(cmds, &tmp.view())?;
    accumulate(cmds, &tmp.view(), out)
}

#[doc(hidden)] // the tests' f64 oracle, not part of the API
pub mod cpu {
    pub fn leaky_relu(x: &[f64], slope: f64) -> Vec<f64> {
        x.iter().map(|&v| if v > 0.0 { v } else { slope * v }).collect()
    }
    pub fn leaky_relu_backward(x: &[f64], dy: &[f64], slope: f64) -> Vec<f64> {
        x.iter().zip(dy).map(|(&v, &g)| if v > 0.0 { g } else { slope * g }).collect()
    }
}
