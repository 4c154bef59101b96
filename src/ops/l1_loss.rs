//! The masked L1 loss of docs/spec.md §4 with the paper's per-sequence k scaling, its gradient
//! `sign(pred − target)·mask·scale` (sign(0) = 0), and a fixed-order reduction
//! (`shaders/l1_loss.wgsl`).
use super::{f32_reach, u32_of};
use crate::error::{Error, Result};
use crate::gpu::kernels::{params_layout, Bind::*, Family, Kernel};
use crate::gpu::{grid_1d, invocations, Binding, Commands};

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

/// Where the loss finds its rows: a u32 buffer whose entries `row_base..=row_base+B` are
/// the row offsets of the batch, and the per-sequence scales (f32, `[B]`). The tensors hold
/// global rows `row_start..row_start + rows` (a chunk, or all rows with `row_start = 0`).
pub struct LossRows {
    /// The u32 offsets buffer.
    pub offs: Binding,
    /// Where the batch's row offsets start in it.
    pub row_base: usize,
    /// Sequences of the batch (B).
    pub sequences: usize,
    /// Rows the tensors hold.
    pub rows: usize,
    /// The global row of their first row.
    pub row_start: usize,
    /// The per-sequence scales, f32 `[B]`.
    pub scale: Binding,
}

/// The tensors of one loss evaluation: `pred`, `target` `[rows, 3]`, `mask` `[rows]`.
pub struct LossInputs {
    /// The predictions, `[rows, 3]`.
    pub pred: Binding,
    /// The targets, `[rows, 3]`.
    pub target: Binding,
    /// The mask, `[rows]`.
    pub mask: Binding,
    /// Added to the z component of every prediction (1 for pair-t: the + e3 of docs/spec.md §3).
    pub z_offset: f32,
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
fn bindings(rows: &LossRows, x: &LossInputs, out: &Binding, aux: &Binding) -> [Binding; 7] {
    [
        rows.offs.clone(),
        x.pred.clone(),
        x.target.clone(),
        x.mask.clone(),
        rows.scale.clone(),
        out.clone(),
        aux.clone(),
    ]
}

/// `dpred = grad_weight · scale_s · mask · sign(pred + z − target)`.
pub fn backward(
    cmds: &mut Commands,
    rows: &LossRows,
    x: &LossInputs,
    grad_weight: f32,
    dpred: &Binding,
    partial: &Binding,
) -> Result<()> {
    let p = params(rows, x.z_offset, grad_weight)?;
    let groups = grid_1d(3 * rows.rows, 256);
    cmds.dispatch(BACKWARD, &p, &bindings(rows, x, dpred, partial), &reach_backward(&p, groups), groups)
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

/// `loss[0] = Σ_s scale_s Σ |pred + z − target|·mask`, via `partial[s]` (`[B]`).
pub fn forward(
    cmds: &mut Commands,
    rows: &LossRows,
    x: &LossInputs,
    partial: &Binding,
    loss: &Binding,
) -> Result<()> {
    if rows.sequences > 65_535 {
        return Err(Error::TooLarge {
            what: "sequences in one loss".into(),
            bytes: rows.sequences as u64,
            limit: 65_535,
        });
    }
    let p = params(rows, x.z_offset, 1.0)?;
    let b = bindings(rows, x, loss, partial);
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
