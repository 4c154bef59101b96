//! The head's decode layer `y = lrelu(h) Wᵀ + b` (Linear(H2, 3)), the + e3 of pair-t and the
//! masked, k-scaled L1 loss of docs/spec.md §4 fused into one pass over the rows
//! (`shaders/decode_loss.wgsl`): the forward also produces dL/dh and per-workgroup partials
//! of dW and db, which the backward sums in a fixed order into the parameter gradients.
//! Forward and backward agree with the separate decode linear + [`super::l1_loss`] to rounding.
//! Two modules share the kernel's logic (`shaders/decode_loss_common.wgsl`): one with vec4
//! loads and stores of h, W, dH and the partials where the widths and offsets allow (what the
//! head's layers give), one with scalar ones for any shape; they agree bitwise.
use super::l1_loss::LossRows;
use super::linear;
use super::{f32_reach, u32_of};
use crate::error::{Error, Result};
use crate::gpu::kernels::{params_layout, Bind::*, Family, Kernel};
use crate::gpu::{Binding, Commands};
use crate::grad_out::GradOut;
use crate::tensor::{Linear, TensorView};
use std::sync::Arc;

pub(crate) const FAMILY: Family = Family {
    name: "decode_loss",
    source: concat!(
        prelude!(),
        include_str!("../../shaders/decode_loss_common.wgsl"),
        include_str!("../../shaders/decode_loss.wgsl")
    ),
    layout: LAYOUT,
    params: PARAMS,
    requires: wgpu::Features::empty(),
};

/// The same kernels with vec4 elements (k, W's offset and row stride multiples of 4).
pub(crate) const VEC4_FAMILY: Family = Family {
    name: "decode_loss_vec4",
    source: concat!(
        prelude!(),
        include_str!("../../shaders/decode_loss_common.wgsl"),
        include_str!("../../shaders/decode_loss_vec4.wgsl")
    ),
    layout: LAYOUT,
    params: PARAMS,
    requires: wgpu::Features::empty(),
};

const LAYOUT: &[crate::gpu::kernels::Bind] =
    &[Uniform, Read, Read, Read, Read, Read, Read, ReadWrite, ReadWrite];

const PARAMS: crate::gpu::ParamsLayout = params_layout!(DecodeLossParams {
    rows,
    k,
    b,
    row_base,
    row_start,
    w_off,
    w_ld,
    b_off,
    slope,
    z_offset,
    grad_weight,
    stride,
    groups,
    activated,
    _p1,
    _p2
});

const PREDICT: Kernel = Kernel::new(&FAMILY, "decode_predict");

/// Whether the vec4 module can run this layer with its parameters in a buffer of
/// `values_bytes`: k and W's offset and row stride multiples of 4, and the buffer holding the
/// whole vec4 around the bias (binding offsets are aligned far beyond 16 bytes by the device).
pub fn vec4_fits(wt: &DecodeWeight, values_bytes: u64) -> bool {
    let w = &wt.layer.weight;
    let bias_off = wt.layer.bias.as_ref().map_or(0, |b| b.offset);
    let bias_vec4_end = (((bias_off + 2) | 3) + 1) as u64 * 4;
    w.cols().is_multiple_of(4)
        && w.offset.is_multiple_of(4)
        && w.strides[0].is_multiple_of(4)
        && bias_vec4_end <= values_bytes
}

/// Rows per workgroup of the main pass (`R` in the shader).
const ROWS_PER_GROUP: usize = 16;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct DecodeLossParams {
    rows: u32,
    k: u32,
    b: u32,
    row_base: u32,
    row_start: u32,
    w_off: u32,
    w_ld: u32,
    b_off: u32,
    slope: f32,
    z_offset: f32,
    grad_weight: f32,
    stride: u32,
    groups: u32,
    activated: u32,
    _p1: u32,
    _p2: u32,
}

/// The decode layer's views on its values (`W` `[3, k]` with row-major rows, `b` `[1, 3]`,
/// in one buffer), and the slope of the leaky ReLU applied to its input — by this op, or
/// already by the kernel that wrote the input (`input_activated`: block2.3's fused epilogue);
/// dH is then the gradient w.r.t. that kernel's pre-activation either way (lrelu' read from
/// the input's sign, which the activation keeps).
#[derive(Clone, Debug)]
pub struct DecodeWeight {
    /// The decode layer `[3, k]` and its bias.
    pub layer: Linear,
    /// The leaky ReLU's slope on the layer's input.
    pub slope: f32,
    /// Whether the input is already activated (by the kernel that wrote it).
    pub input_activated: bool,
}

/// The inputs of one evaluation, dense: `h` `[rows, k]` (before the activation), `target`
/// `[rows, 3]`, `mask` `[rows, 1]`, and the per-sequence scales `[B, 1]`.
pub struct DecodeInputs {
    /// The decode layer's input, `[rows, k]`.
    pub h: TensorView,
    /// The targets, `[rows, 3]`.
    pub target: TensorView,
    /// The mask, `[rows, 1]`.
    pub mask: TensorView,
    /// The per-sequence scales, `[B, 1]`.
    pub scale: TensorView,
    /// Added to the z component of every prediction (1 for pair-t: the + e3 of docs/spec.md §3).
    pub z_offset: f32,
}

fn groups_of(rows: usize) -> usize {
    rows.div_ceil(ROWS_PER_GROUP)
}

/// f32s of the partials buffer for `rows` rows of width `k`: the loss (padded to a vec4), then
/// one block of `3k + 4` per workgroup. The loss lands at element 0.
pub fn partials_len(rows: usize, k: usize) -> usize {
    4 + groups_of(rows) * (3 * k + 4)
}

fn params(rows: &LossRows, wt: &DecodeWeight, z_offset: f32, grad_weight: f32) -> Result<DecodeLossParams> {
    let (w, bias) = check_weight(&wt.layer)?;
    let k = w.cols();
    Ok(DecodeLossParams {
        rows: u32_of("decode rows", rows.rows)?,
        k: u32_of("decode input width", k)?,
        b: u32_of("sequences", rows.sequences)?,
        row_base: u32_of("offset", rows.row_base)?,
        row_start: u32_of("row offset", rows.row_start)?,
        w_off: u32_of("offset", w.offset)?,
        w_ld: u32_of("stride", w.strides[0])?,
        b_off: u32_of("offset", bias.offset)?,
        slope: wt.slope,
        z_offset,
        grad_weight,
        stride: u32_of("partials stride", 3 * k + 4)?,
        groups: u32_of("decode workgroups", groups_of(rows.rows))?,
        activated: wt.input_activated as u32,
        _p1: 0,
        _p2: 0,
    })
}

/// `decode_loss` (workgroup g < groups, rows `16g..` below `rows`) reads `offs[row_base + s]`
/// for `s < b` (the binary search), `scale[s]`, `h` and writes `dh` at `< rows·k`, reads W's
/// three rows and b, `tgt` `< 3·rows`, `mask` `< rows`, and writes the blocks of `part`.
fn reach_main(p: &DecodeLossParams, vec4: bool) -> [u64; 8] {
    let (rows, k) = (p.rows as u64, p.k as u64);
    let any = rows > 0;
    let seqs = (p.b as u64).checked_sub(1).filter(|_| any);
    let w_last = (k > 0).then(|| p.w_off as u64 + 2 * p.w_ld as u64 + k - 1);
    // The bias's three elements; the vec4 module loads the vec4s that hold them.
    let b_last = if vec4 { (p.b_off as u64 + 2) | 3 } else { p.b_off as u64 + 2 };
    let w_last = w_last.max(Some(b_last)).filter(|_| any);
    let hk = (rows * k).checked_sub(1);
    [
        f32_reach(seqs.map(|s| p.row_base as u64 + s)),
        f32_reach(seqs),
        f32_reach(hk),
        f32_reach(w_last),
        f32_reach((3 * rows).checked_sub(1)),
        f32_reach(rows.checked_sub(1)),
        f32_reach(hk),
        4 * (4 + p.groups as u64 * p.stride as u64),
    ]
}

/// `decode_loss_total` reads the loss of every block and writes `part[0]`.
fn reach_total(p: &DecodeLossParams) -> [u64; 8] {
    [0, 0, 0, 0, 0, 0, 0, 4 * (4 + p.groups as u64 * p.stride as u64)]
}

/// Forward of decode + loss, with everything the backward needs: `part[0]` = the loss
/// `Σ_s scale_s Σ_rows mask · Σ |lrelu(h) Wᵀ + b + z·e3 − target|` (unweighted), `dh` `[rows, k]`
/// = dL/dh times `grad_weight` (written, never accumulated), and the dW / db partials in
/// `part` (`[partials_len]`) for [`backward`].
/// `k` is the weight's columns.
pub fn forward(
    cmds: &mut Commands,
    rows: &LossRows,
    x: &DecodeInputs,
    wt: &DecodeWeight,
    grad_weight: f32,
    dh: &TensorView,
    part: &TensorView,
) -> Result<()> {
    let k = wt.layer.in_features();
    x.h.expect_shape("decode input", rows.rows, k)?;
    dh.expect_shape("decode input gradient", rows.rows, k)?;
    if part.len() < partials_len(rows.rows, k) {
        return Err(Error::shape("decode partials", partials_len(rows.rows, k), part.len()));
    }
    let loss = super::l1_loss::LossInputs {
        pred: x.h.clone(),
        target: x.target.clone(),
        mask: x.mask.clone(),
        scale: x.scale.clone(),
        z_offset: x.z_offset,
    };
    super::l1_loss::check_inputs(rows, &loss, k)?;
    let inputs = super::l1_loss::input_bindings(rows, &loss)?;
    let p = params(rows, wt, x.z_offset, grad_weight)?;
    let values = &wt.layer.weight.buffer;
    // The vec4 module where the shapes allow (`KernelOverrides::scalar_loads` forces the other).
    let vec4 = super::vec4_loads(cmds, vec4_fits(wt, values.size()));
    let family = if vec4 { &VEC4_FAMILY } else { &FAMILY };
    let b = [
        inputs.offs,
        inputs.scale,
        inputs.pred,
        Binding::whole(values),
        inputs.target,
        inputs.mask,
        dh.dense_binding("decode_loss")?,
        part.dense_binding("decode_loss")?,
    ];
    cmds.dispatch(Kernel::new(family, "decode_loss"), &p, &b, &reach_main(&p, vec4), grid(rows.rows))?;
    cmds.dispatch(Kernel::new(family, "decode_loss_total"), &p, &b, &reach_total(&p), [1, 1, 1])
}

/// `decode_predict` reads `h`, W and b like the main pass and writes `y` (`dh`'s slot) at
/// `< 3·rows`; no other binding is touched.
fn reach_predict(p: &DecodeLossParams) -> [u64; 8] {
    let mut r = reach_main(p, false);
    r[6] = f32_reach((3 * p.rows as u64).checked_sub(1));
    for k in [0, 1, 4, 5, 7] {
        r[k] = 0;
    }
    r
}

fn grid(rows: usize) -> [u32; 3] {
    let groups = groups_of(rows);
    let x = groups.clamp(1, 65_535);
    [x as u32, groups.div_ceil(x) as u32, 1]
}

/// The layer's weight `[3, k]` (rows row-major, not overlapping) and bias `[1, 3]`
/// (contiguous, in the weight's buffer: the kernels bind it once).
fn check_weight(layer: &Linear) -> Result<(&TensorView, &TensorView)> {
    let w = &layer.weight;
    let k = w.cols();
    if w.rows() != 3 {
        return Err(Error::shape("decode weight", format!("[3, {k}]"), format!("{:?}", w.shape)));
    }
    let layout = |msg: &str| Error::Layout { op: "decode_loss".into(), msg: msg.into() };
    if w.strides[1] != 1 || w.strides[0] < k {
        return Err(layout("the weight's rows must be row-major and not overlap"));
    }
    let bias = layer.bias.as_ref().ok_or_else(|| layout("the decode layer needs a bias"))?;
    bias.expect_shape("decode bias", 1, 3)?;
    if bias.strides[1] != 1 || !Arc::ptr_eq(&bias.buffer, &w.buffer) {
        return Err(layout("the bias must be contiguous, in the weight's buffer"));
    }
    Ok((w, bias))
}

/// The forward alone: `y = lrelu(h) Wᵀ + b + z·e3` `[rows, 3]`, bitwise the prediction the
/// fused forward takes its loss of. `h` is a dense `[rows, k]`.
pub fn predict(
    cmds: &mut Commands,
    h: &TensorView,
    wt: &DecodeWeight,
    z_offset: f32,
    y: &TensorView,
) -> Result<()> {
    let (rows, k) = (h.rows(), h.cols());
    if wt.layer.in_features() != k {
        return Err(Error::shape("decode input columns", wt.layer.in_features(), k));
    }
    y.expect_shape("decode prediction", rows, 3)?;
    let y = &y.dense_binding("decode_loss")?;
    let values = &wt.layer.weight.buffer;
    let none = LossRows { offs: h.buffer.clone(), row_base: 0, sequences: 0, rows, row_start: 0 };
    let h = &h.dense_binding("decode_loss")?;
    let p = params(&none, wt, z_offset, 0.0)?;
    // The unused slots bind read-only inputs again and a scratch vec4 for the partials.
    let scratch = cmds.engine().storage(16)?;
    let b = [
        h.clone(),
        h.clone(),
        h.clone(),
        Binding::whole(values),
        h.clone(),
        h.clone(),
        y.clone(),
        Binding::whole(&scratch),
    ];
    cmds.dispatch(PREDICT, &p, &b, &reach_predict(&p), grid(rows))
}

/// Backward of the parameters for the `rows` rows of the forward: `dW += Σ_g dW_g`,
/// `db += Σ_g db_g` over the workgroup blocks of `part` (the forward's partials) in order
/// (the dense layers' deterministic column sum), into `grad` (the layer's views on the
/// gradients).
pub fn backward(cmds: &mut Commands, rows: usize, part: &TensorView, grad: &Linear) -> Result<()> {
    let (w, bias) = check_weight(grad)?;
    let k = w.cols();
    let (g, stride) = (groups_of(rows), 3 * k + 4);
    let blocks = |off: usize, cols: usize| part.strided(part.offset + 4 + off, [g, cols], [stride, 1]);
    if w.strides[0] == k && bias.offset == w.offset + 3 * k {
        // Weight and bias contiguous (as a parameter set lays them out): one sum.
        let both = w.strided(w.offset, [1, 3 * k + 3], [3 * k + 3, 1]);
        return linear::col_sum(cmds, &blocks(0, 3 * k + 3), &GradOut::accumulate(both));
    }
    for c in 0..3 {
        let row = w.strided(w.offset + c * w.strides[0], [1, k], [k, 1]);
        linear::col_sum(cmds, &blocks(c * k, k), &GradOut::accumulate(row))?;
    }
    linear::col_sum(cmds, &blocks(3 * k, 3), &GradOut::accumulate(bias.clone()))
}

#[doc(hidden)] // the tests' f64 oracle, not part of the API
pub mod cpu {
    /// Everything the fused op produces, in f64.
    pub struct DecodeLoss {
        pub loss: f64,
        /// dL/dh `[rows, k]` (times the gradient weight).
        pub dh: Vec<f64>,
        /// dL/dW `[3, k]` and dL/db `[3]` (times the gradient weight).
        pub dw: Vec<f64>,
        pub db: Vec<f64>,
        /// The prediction `[rows, 3]` including the z offset.
        pub y: Vec<f64>,
    }

    /// One evaluation's inputs: `h` `[rows, k]`, `w` `[3, k]` dense, `b` `[3]`, the leaky
    /// ReLU's `slope`, `target` `[rows, 3]`, `mask` `[rows]`; rows of sequence s are
    /// `row_offsets[s]..row_offsets[s+1]`, scaled by `scale[s]`.
    #[derive(Clone, Copy)]
    pub struct Inputs<'a> {
        pub h: &'a [f64],
        pub k: usize,
        pub w: &'a [f64],
        pub b: &'a [f64],
        pub slope: f64,
        pub target: &'a [f64],
        pub mask: &'a [f64],
        pub row_offsets: &'a [usize],
        pub scale: &'a [f64],
        pub z_offset: f64,
        pub grad_weight: f64,
    }

    #[allow(clippy::needless_range_loop)]
    pub fn decode_loss(x: &Inputs) -> DecodeLoss {
        let Inputs { h, k, w, b, slope, target, mask, row_offsets, scale, z_offset, grad_weight } = *x;
        let rows = mask.len();
        let a = super::super::activation::cpu::leaky_relu(h, slope);
        let mut y = super::linear::cpu::forward(&a, w, b, rows, k, 3);
        for row in y.chunks_mut(3) {
            row[2] += z_offset;
        }
        let (loss, dy) = super::super::l1_loss::cpu::loss_and_grad(&y, target, mask, row_offsets, scale, 0.0);
        let dy: Vec<f64> = dy.iter().map(|g| grad_weight * g).collect();
        let da = super::linear::cpu::backward_input(&dy, w, rows, k, 3);
        let dh = super::super::activation::cpu::leaky_relu_backward(h, &da, slope);
        let mut dw = vec![0.0; 3 * k];
        let mut db = vec![0.0; 3];
        for r in 0..rows {
            for c in 0..3 {
                db[c] += dy[3 * r + c];
                for j in 0..k {
                    dw[c * k + j] += dy[3 * r + c] * a[r * k + j];
                }
            }
        }
        DecodeLoss { loss, dh, dw, db, y }
    }
}
