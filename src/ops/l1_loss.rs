//! The masked L1 loss of docs/spec.md §4 with the paper's per-sequence k scaling, its gradient
//! `sign(pred − target)·mask·scale` (sign(0) = 0), and a fixed-order reduction
//! (`shaders/l1_loss.wgsl`).
use super::activation;
use super::pair_gather::{PairIndex, PairMode};
use super::{f32_reach, u32_of};
use crate::batch::BatchLayout;
use crate::error::{Error, Result};
use crate::gpu::kernels::{params_layout, Bind::*, Family, Kernel};
use crate::gpu::pool::GpuBuffer;
use crate::gpu::{grid_1d, invocations, Binding, Commands, Engine};
use crate::grad_out::GradOut;
use crate::tensor::TensorView;
use std::sync::Arc;

pub(crate) const FAMILY: Family = Family {
    name: "l1_loss",
    source: include_str!("../../shaders/l1_loss.wgsl"),
    layout: &[Uniform, Read, Read, Read, Read, Read, ReadWrite, ReadWrite],
    params: params_layout!(L1Params { rows, b, flags, z_offset, grad_weight, row_base, row_start, _p2 }),
    requires: wgpu::Features::empty(),
};

const BACKWARD: Kernel = Kernel::new(&FAMILY, "l1_backward");
const PARTIAL: Kernel = Kernel::new(&FAMILY, "l1_partial");
const TOTAL: Kernel = Kernel::new(&FAMILY, "l1_total");

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct L1Params {
    rows: u32,
    b: u32,
    flags: u32,
    z_offset: f32,
    grad_weight: f32,
    row_base: u32,
    row_start: u32,
    _p2: u32,
}

/// Where a loss finds the sequences of its rows: the batch's row offsets, in a u32 buffer on
/// the GPU (uploaded once per batch layout and kept, or shared with a [`PairIndex`]), and the
/// global rows `row_start..row_start + rows` the loss's tensors hold (a chunk, or all rows).
#[derive(Clone, Debug)]
pub struct LossRows {
    /// The u32 buffer; entries `row_base..=row_base + sequences` are the row offsets.
    pub(crate) offs: Arc<GpuBuffer>,
    pub(crate) row_base: usize,
    pub(crate) sequences: usize,
    pub(crate) rows: usize,
    pub(crate) row_start: usize,
}

impl LossRows {
    /// The rows of `ix` (all of them, or its chunk), reading the row offsets from the
    /// index's own buffer (`[cam_off[0..=B], row_off[0..=B], …]`): no upload.
    pub fn of_pairs(ix: &PairIndex) -> LossRows {
        LossRows {
            offs: ix.offs.clone(),
            row_base: ix.sequences + 1,
            sequences: ix.sequences,
            rows: ix.rows,
            row_start: ix.row_start,
        }
    }

    /// One row per camera of the batch `ix` indexes (a per-camera loss), reading the camera
    /// offsets from the index's own buffer: no upload.
    pub fn per_camera(ix: &PairIndex) -> LossRows {
        LossRows {
            offs: ix.offs.clone(),
            row_base: 0,
            sequences: ix.sequences,
            rows: ix.cameras,
            row_start: 0,
        }
    }

    /// `per_row` loss rows for every row `mode` makes of each sequence of `layout` (3 for
    /// the three rows of a rotation matrix per pair row, say), their offsets uploaded into a
    /// buffer of their own. Build it once per layout and keep it: a new buffer every step
    /// also makes new bind groups every step.
    pub fn new(engine: &Engine, layout: &BatchLayout, mode: PairMode, per_row: usize) -> Result<LossRows> {
        let mut offsets = vec![0u32];
        let mut total = 0usize;
        for s in 0..layout.num_sequences() {
            total += per_row * mode.rows(layout.n(s));
            offsets.push(u32_of("loss row offset", total)?);
        }
        Ok(LossRows {
            offs: engine.upload_kept(&offsets)?,
            row_base: 0,
            sequences: layout.num_sequences(),
            rows: total,
            row_start: 0,
        })
    }

    /// Sequences of the batch (B).
    pub fn sequences(&self) -> usize {
        self.sequences
    }
    /// Rows the loss's tensors hold.
    pub fn rows(&self) -> usize {
        self.rows
    }
    /// The global row of their first row.
    pub fn row_start(&self) -> usize {
        self.row_start
    }
}

/// The tensors of one loss evaluation: `pred`, `target` `[rows, 3]`, `mask` `[rows, 1]`, and
/// the per-sequence scales `[B, 1]`, dense.
pub struct LossInputs {
    /// The predictions, `[rows, 3]`.
    pub pred: TensorView,
    /// The targets, `[rows, 3]`.
    pub target: TensorView,
    /// The mask, `[rows, 1]`.
    pub mask: TensorView,
    /// The per-sequence scales, `[B, 1]`.
    pub scale: TensorView,
    /// Added to the z component of every prediction (1 for pair-t: the + e3 of docs/spec.md §3).
    pub z_offset: f32,
}

/// Checks the inputs' shapes against `rows` (a mask or scales may be a row or a column).
pub(crate) fn check_inputs(rows: &LossRows, x: &LossInputs, pred_cols: usize) -> Result<()> {
    let n = rows.rows;
    x.pred.expect_shape("loss prediction", n, pred_cols)?;
    x.target.expect_shape("loss targets", n, 3)?;
    if x.mask.len() != n {
        return Err(Error::shape("loss mask elements", n, x.mask.len()));
    }
    if x.scale.len() != rows.sequences {
        return Err(Error::shape("loss scales (one per sequence)", rows.sequences, x.scale.len()));
    }
    Ok(())
}

/// The inputs' bindings: offsets, scale, pred, target, mask.
pub(crate) struct InputBindings {
    pub offs: Binding,
    pub scale: Binding,
    pub pred: Binding,
    pub target: Binding,
    pub mask: Binding,
}

pub(crate) fn input_bindings(rows: &LossRows, x: &LossInputs) -> Result<InputBindings> {
    Ok(InputBindings {
        offs: Binding::whole(&rows.offs),
        scale: x.scale.dense_binding("l1_loss")?,
        pred: x.pred.dense_binding("l1_loss")?,
        target: x.target.dense_binding("l1_loss")?,
        mask: x.mask.dense_binding("l1_loss")?,
    })
}

fn params(rows: &LossRows, z_offset: f32, grad_weight: f32) -> Result<L1Params> {
    Ok(L1Params {
        rows: u32_of("loss rows", rows.rows)?,
        b: u32_of("sequences", rows.sequences)?,
        flags: 0,
        z_offset,
        grad_weight,
        row_base: u32_of("offset", rows.row_base)?,
        row_start: u32_of("row offset", rows.row_start)?,
        _p2: 0,
    })
}

/// The family's bindings: offsets, pred, target, mask, scale, then the two outputs.
fn bindings(x: &InputBindings, out: &Binding, aux: &Binding) -> [Binding; 7] {
    [
        x.offs.clone(),
        x.pred.clone(),
        x.target.clone(),
        x.mask.clone(),
        x.scale.clone(),
        out.clone(),
        aux.clone(),
    ]
}

/// `dpred (+)= grad_weight · scale_s · mask · sign(pred + z − target)`.
pub fn backward(
    cmds: &mut Commands,
    rows: &LossRows,
    x: &LossInputs,
    grad_weight: f32,
    dpred: &GradOut,
) -> Result<()> {
    check_inputs(rows, x, 3)?;
    dpred.view.expect_shape("loss prediction gradient", rows.rows, 3)?;
    let p = params(rows, x.z_offset, grad_weight)?;
    let groups = grid_1d(3 * rows.rows, 256);
    let inputs = input_bindings(rows, x)?;
    // The kernel overwrites; the aux slot is unused (reach 0).
    activation::deposit(cmds, dpred, |c, out| {
        let out = out.dense_binding("l1_loss")?;
        c.dispatch(BACKWARD, &p, &bindings(&inputs, &out, &out), &reach_backward(&p, groups), groups)
    })
}

/// `l1_backward` touches, for elements `e < min(3·rows, invocations)`: pred, tgt and out
/// at `e`, mask at `e / 3`, and through the binary search over sequences `offs[row_base + s]`
/// and `scale[s]` for `s < b`.
fn reach_backward(p: &L1Params, groups: [u32; 3]) -> [u64; 7] {
    let e = (3 * p.rows as u64).min(invocations(groups, 256));
    let last = e.checked_sub(1);
    let seqs = (p.b as u64).checked_sub(1);
    [
        f32_reach(seqs.map(|s| p.row_base as u64 + s).filter(|_| e > 0)),
        f32_reach(last),
        f32_reach(last),
        f32_reach(last.map(|l| l / 3)),
        f32_reach(seqs.filter(|_| e > 0)),
        f32_reach(last),
        0,
    ]
}

/// `l1_partial` (one workgroup per sequence, `s < groups.x`) reads `offs[row_base + s + 1]`,
/// the chunk's elements (`< 3·rows`) of pred, tgt and mask, `scale[s]`, and writes `aux[s]`;
/// `l1_total` reads `aux[s]` for `s < b` and writes `out[0]`.
fn reach_forward(p: &L1Params, partial_groups: u32) -> ([u64; 7], [u64; 7]) {
    let s = partial_groups as u64;
    let e = 3 * p.rows as u64;
    let partial = [4 * (p.row_base as u64 + s + 1), 4 * e, 4 * e, 4 * p.rows as u64, 4 * s, 0, 4 * s];
    let total = [0, 0, 0, 0, 0, 4, 4 * p.b as u64];
    (partial, total)
}

/// `loss[0] = Σ_s scale_s Σ |pred + z − target|·mask` (`loss` `[1, 1]`), via per-sequence
/// partial sums in a scratch buffer.
pub fn forward(cmds: &mut Commands, rows: &LossRows, x: &LossInputs, loss: &TensorView) -> Result<()> {
    check_inputs(rows, x, 3)?;
    loss.expect_shape("loss value", 1, 1)?;
    if rows.sequences > 65_535 {
        return Err(Error::TooLarge {
            what: "sequences in one loss".into(),
            bytes: rows.sequences as u64,
            limit: 65_535,
        });
    }
    let p = params(rows, x.z_offset, 1.0)?;
    let partial = cmds.engine().storage((rows.sequences.max(1) * 4) as u64)?;
    let b = bindings(&input_bindings(rows, x)?, &loss.dense_binding("l1_loss")?, &Binding::whole(&partial));
    let seqs = rows.sequences as u32;
    let (partial_reach, total_reach) = reach_forward(&p, seqs);
    cmds.dispatch(PARTIAL, &p, &b, &partial_reach, [seqs, 1, 1])?;
    cmds.dispatch(TOTAL, &p, &b, &total_reach, [1, 1, 1])
}

#[doc(hidden)] // the tests' f64 oracle, not part of the API
pub mod cpu {
    /// Loss and gradient in f64: rows of sequence s are `row_offsets[s]..row_offsets[s+1]`.
    #[allow(clippy::needless_range_loop)]
    pub fn loss_and_grad(
        pred: &[f64],
        target: &[f64],
        mask: &[f64],
        row_offsets: &[usize],
        scale: &[f64],
        z_offset: f64,
    ) -> (f64, Vec<f64>) {
        let mut loss = 0.0;
        let mut grad = vec![0.0; pred.len()];
        for s in 0..scale.len() {
            for r in row_offsets[s]..row_offsets[s + 1] {
                for x in 0..3 {
                    let e = 3 * r + x;
                    let z = if x == 2 { z_offset } else { 0.0 };
                    let d = pred[e] + z - target[e];
                    loss += scale[s] * d.abs() * mask[r];
                    let sign = if d > 0.0 {
                        1.0
                    } else if d < 0.0 {
                        -1.0
                    } else {
                        0.0
                    };
                    grad[e] = scale[s] * mask[r] * sign;
                }
            }
        }
        (loss, grad)
    }
}
