//! Multi-head self-attention within each sequence of a ragged batch, and its backward
//! (`shaders/attention.wgsl`). PyTorch's layout: the input is one `[N, 3d]` tensor with
//! column blocks q | k | v (e.g. one linear layer `d → 3d`), head h owns columns
//! `h·dh..(h+1)·dh` of each block, the output `[N, d]` concatenates the heads; the scores
//! are scaled by `1/sqrt(dh)` and the softmax runs over the keys of the query's own
//! sequence (a block-diagonal mask).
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
    name: "attention",
    source: include_str!("../../shaders/attention.wgsl"),
    layout: &[Uniform, Read, Read, Read, Read, Read, ReadWrite],
    params: params_layout!(AttnParams { rows, heads, dh, d, p_base, s_base, scale, flags }),
    requires: wgpu::Features::empty(),
};

const PROBS_FORWARD: Kernel = Kernel::new(&FAMILY, "probs_forward");
const OUTPUT_FORWARD: Kernel = Kernel::new(&FAMILY, "output_forward");
const SCORES_BACKWARD: Kernel = Kernel::new(&FAMILY, "scores_backward");
const QKV_BACKWARD: Kernel = Kernel::new(&FAMILY, "qkv_backward");

/// Invocations per workgroup (`@workgroup_size(64)`).
const WG: usize = 64;

/// The longest sequence attention accepts: every (row, head) invocation loops over its
/// sequence, so the work per invocation grows with n (and the stored probabilities with n²).
pub const MAX_SEQUENCE: usize = 1024;

/// A batch's sequences on the GPU, for attention: `[cam_off[0..=B], p_off[0..=B],
/// sequence of each row [N]]` as u32, with `p_off[s] = Σ_{t<s} n_t²`.
#[derive(Clone, Debug)]
pub struct SeqIndex {
    /// Sequences of the batch (B).
    pub sequences: usize,
    /// Rows (cameras) of the batch.
    pub rows: usize,
    /// `Σ n_s²`: entries per head of the stored probabilities.
    pub pairs: usize,
    p_base: usize,
    s_base: usize,
    offs: Arc<GpuBuffer>,
}

impl SeqIndex {
    /// Builds the index on the host (once per layout) and uploads it.
    pub fn new(engine: &Engine, layout: &BatchLayout) -> Result<SeqIndex> {
        let b = layout.num_sequences();
        let mut offs: Vec<u32> = Vec::with_capacity(2 * (b + 1) + layout.num_cameras());
        for &o in layout.offsets() {
            offs.push(u32_of("camera offset", o)?);
        }
        let p_base = offs.len();
        let mut acc = 0usize;
        offs.push(0);
        for s in 0..b {
            let n = layout.n(s);
            if n > MAX_SEQUENCE {
                return Err(Error::InvalidInput(format!(
                    "attention: sequence {s} has n = {n} rows; at most {MAX_SEQUENCE} are supported"
                )));
            }
            acc += n * n;
            offs.push(u32_of("attention pairs", acc)?);
        }
        let s_base = offs.len();
        for s in 0..b {
            let seq = u32_of("sequence", s)?;
            offs.extend(layout.cameras(s).map(|_| seq));
        }
        Ok(SeqIndex {
            sequences: b,
            rows: layout.num_cameras(),
            pairs: acc,
            p_base,
            s_base,
            offs: engine.upload_kept(&offs)?,
        })
    }

    /// Elements of the stored probabilities (and of dS) for `heads` heads.
    pub fn probs_len(&self, heads: usize) -> usize {
        self.pairs * heads
    }
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct AttnParams {
    rows: u32,
    heads: u32,
    dh: u32,
    d: u32,
    p_base: u32,
    s_base: u32,
    scale: f32,
    flags: u32,
}

/// Checks `d = heads·dh` and returns the kernels' parameters.
fn params(ix: &SeqIndex, d: usize, heads: usize, accumulate: bool) -> Result<AttnParams> {
    if heads == 0 || d == 0 || !d.is_multiple_of(heads) {
        return Err(Error::InvalidInput(format!(
            "attention: width {d} is not a positive multiple of the {heads} heads"
        )));
    }
    u32_of("attention probabilities", ix.probs_len(heads))?;
    u32_of("attention input", ix.rows * 3 * d)?;
    let dh = d / heads;
    Ok(AttnParams {
        rows: u32_of("rows", ix.rows)?,
        heads: u32_of("heads", heads)?,
        dh: u32_of("head dim", dh)?,
        d: u32_of("width", d)?,
        p_base: u32_of("offset", ix.p_base)?,
        s_base: u32_of("offset", ix.s_base)?,
        scale: 1.0 / (dh as f32).sqrt(),
        flags: accumulate as u32,
    })
}

fn grid(ix: &SeqIndex, heads: usize) -> [u32; 3] {
    grid_1d(ix.rows * heads, WG)
}

/// What the invocations of `k` can touch of offs, qkv, probs, dy, ds and out (bytes).
/// Invocation t works on row t / heads < rows, which reads offs up to its own entry of the
/// row-to-sequence table (the sequence tables before it end there too), all 3d columns of
/// the rows of its sequence, and the probabilities (and dS) of its sequence. Every row of
/// the batch is covered, so the reach is the whole of each tensor the entry point uses.
fn reach(k: Kernel, ix: &SeqIndex, p: &AttnParams, groups: [u32; 3]) -> [u64; 6] {
    let rows = (p.rows as u64).min(invocations(groups, WG as u64).div_ceil(p.heads.max(1) as u64));
    let n = |len: u64| f32_reach(if rows == 0 || len == 0 { None } else { Some(len - 1) });
    // Rows reached are 0..rows, but a row's sequence spans rows up to the sequence's end,
    // so the data reach is the whole batch whenever any row is reached.
    let all = if rows == 0 { 0 } else { p.rows as u64 };
    let offs = n(ix.s_base as u64 + rows);
    let qkv = n(all * 3 * p.d as u64);
    let pr = n(ix.probs_len(p.heads as usize) as u64);
    let y = n(all * p.d as u64);
    if k == PROBS_FORWARD {
        [offs, qkv, 0, 0, 0, pr]
    } else if k == OUTPUT_FORWARD {
        [offs, qkv, pr, 0, 0, y]
    } else if k == SCORES_BACKWARD {
        [offs, qkv, pr, y, 0, pr]
    } else {
        [offs, qkv, pr, y, pr, qkv]
    }
}

fn run(
    cmds: &mut Commands,
    k: Kernel,
    ix: &SeqIndex,
    p: &AttnParams,
    b: [&Binding; 6],
    groups: [u32; 3],
) -> Result<()> {
    let bindings: Vec<Binding> = b.into_iter().cloned().collect();
    cmds.dispatch(k, p, &bindings, &reach(k, ix, p, groups), groups)
}

/// Checks `qkv` `[N, 3d]` (N the batch's rows), `probs` of at least `heads·Σn²` elements and `y` (the
/// output, or its gradient) `[N, d]`, all dense, and returns d and their bindings.
fn bind(
    ix: &SeqIndex,
    heads: usize,
    qkv: &TensorView,
    probs: &TensorView,
    y: &TensorView,
) -> Result<(usize, [Binding; 3])> {
    if qkv.rows() != ix.rows {
        return Err(Error::shape("attention input rows (cameras)", ix.rows, qkv.rows()));
    }
    if !qkv.cols().is_multiple_of(3) {
        return Err(Error::shape("attention input columns (q | k | v)", "a multiple of 3", qkv.cols()));
    }
    let d = qkv.cols() / 3;
    if heads > 0 && probs.len() < ix.probs_len(heads) {
        return Err(Error::shape(
            "attention probabilities",
            format!("≥ {}", ix.probs_len(heads)),
            probs.len(),
        ));
    }
    y.expect_shape("attention output", ix.rows, d)?;
    let b =
        [qkv.dense_binding("attention")?, probs.dense_binding("attention")?, y.dense_binding("attention")?];
    Ok((d, b))
}

/// Shapes: qkv `[N, 3d]`, probs `heads·Σn²` elements (kept for the backward), y `[N, d]`.
/// `P = softmax(q kᵀ/sqrt(dh))` per sequence and head, `y = P v`.
pub fn forward(
    cmds: &mut Commands,
    ix: &SeqIndex,
    heads: usize,
    qkv: &TensorView,
    probs: &TensorView,
    y: &TensorView,
) -> Result<()> {
    let (d, [qkv, probs, y]) = bind(ix, heads, qkv, probs, y)?;
    let p = params(ix, d, heads, false)?;
    let offs = Binding::whole(&ix.offs);
    let g = grid(ix, heads);
    // Unused read slots bind qkv again (read-only aliasing is allowed).
    run(cmds, PROBS_FORWARD, ix, &p, [&offs, &qkv, &qkv, &qkv, &qkv, &probs], g)?;
    run(cmds, OUTPUT_FORWARD, ix, &p, [&offs, &qkv, &probs, &qkv, &qkv, &y], g)
}

/// The gradients of one backward: `dy` `[N, d]` w.r.t. the output, the scratch `ds`
/// (`heads·Σn²` elements), and `dqkv` `[N, 3d]`, written or added to as its mode says.
pub struct AttentionGrads<'a> {
    /// The gradient w.r.t. the output, `[N, d]`.
    pub dy: &'a TensorView,
    /// Scratch for the scores' gradient, `heads·Σn²` elements.
    pub ds: &'a TensorView,
    /// The gradient w.r.t. the packed q, k, v, `[N, 3d]`.
    pub dqkv: &'a GradOut,
}

/// Backward of [`forward`]: `dS = P ⊙ (dy vᵀ − rowsum(P ⊙ dy vᵀ))` into `g.ds`, then
/// `dq = dS k/sqrt(dh)`, `dk = dSᵀ q/sqrt(dh)`, `dv = Pᵀ dy` into `g.dqkv`.
pub fn backward(
    cmds: &mut Commands,
    ix: &SeqIndex,
    heads: usize,
    qkv: &TensorView,
    probs: &TensorView,
    g: &AttentionGrads,
) -> Result<()> {
    let (d, [qkv, probs, dy]) = bind(ix, heads, qkv, probs, g.dy)?;
    let (_, [dqkv, ds, _]) = bind(ix, heads, &g.dqkv.view, g.ds, g.dy)?;
    let p = params(ix, d, heads, false)?;
    let offs = Binding::whole(&ix.offs);
    let grid = grid(ix, heads);
    run(cmds, SCORES_BACKWARD, ix, &p, [&offs, &qkv, &probs, &dy, &qkv, &ds], grid)?;
    let p = params(ix, d, heads, g.dqkv.accumulates())?;
    run(cmds, QKV_BACKWARD, ix, &p, [&offs, &qkv, &probs, &dy, &ds, &dqkv], grid)
}

/// f64 references; `offsets` are the batch's CSR offsets, qkv is `[N, 3d]`.
#[doc(hidden)] // the tests' f64 oracle, not part of the API
pub mod cpu {
    /// `(y [N, d], P)` with P in the kernels' layout.
    pub fn forward(qkv: &[f64], offsets: &[usize], d: usize, heads: usize) -> (Vec<f64>, Vec<f64>) {
        let n_rows = offsets[offsets.len() - 1];
        let dh = d / heads;
        let scale = 1.0 / (dh as f64).sqrt();
        let ld = 3 * d;
        let mut y = vec![0.0; n_rows * d];
        let mut probs = Vec::new();
        for w in offsets.windows(2) {
            let (c0, n) = (w[0], w[1] - w[0]);
            for h in 0..heads {
                for i in 0..n {
                    let q = &qkv[(c0 + i) * ld + h * dh..][..dh];
                    let s: Vec<f64> = (0..n)
                        .map(|j| {
                            let k = &qkv[(c0 + j) * ld + d + h * dh..][..dh];
                            scale * q.iter().zip(k).map(|(a, b)| a * b).sum::<f64>()
                        })
                        .collect();
                    let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                    let e: Vec<f64> = s.iter().map(|v| (v - m).exp()).collect();
                    let z: f64 = e.iter().sum();
                    for (j, ej) in e.iter().enumerate() {
                        let pij = ej / z;
                        probs.push(pij);
                        for c in 0..dh {
                            y[(c0 + i) * d + h * dh + c] += pij * qkv[(c0 + j) * ld + 2 * d + h * dh + c];
                        }
                    }
                }
            }
        }
        (y, probs)
    }

    /// dqkv `[N, 3d]` for upstream gradient dy `[N, d]`.
    #[allow(clippy::needless_range_loop)]
    pub fn backward(qkv: &[f64], dy: &[f64], offsets: &[usize], d: usize, heads: usize) -> Vec<f64> {
        let (_, probs) = forward(qkv, offsets, d, heads);
        let dh = d / heads;
        let scale = 1.0 / (dh as f64).sqrt();
        let ld = 3 * d;
        let mut dqkv = vec![0.0; qkv.len()];
        let mut base = 0;
        for w in offsets.windows(2) {
            let (c0, n) = (w[0], w[1] - w[0]);
            for h in 0..heads {
                let pr = |i: usize, j: usize| probs[base + (h * n + i) * n + j];
                for i in 0..n {
                    let g = &dy[(c0 + i) * d + h * dh..][..dh];
                    let dp: Vec<f64> = (0..n)
                        .map(|j| {
                            let v = &qkv[(c0 + j) * ld + 2 * d + h * dh..][..dh];
                            g.iter().zip(v).map(|(a, b)| a * b).sum::<f64>()
                        })
                        .collect();
                    let rowdot: f64 = (0..n).map(|j| pr(i, j) * dp[j]).sum();
                    for j in 0..n {
                        let ds = pr(i, j) * (dp[j] - rowdot);
                        for c in 0..dh {
                            let (qi, kj, vj) = (
                                (c0 + i) * ld + h * dh + c,
                                (c0 + j) * ld + d + h * dh + c,
                                (c0 + j) * ld + 2 * d + h * dh + c,
                            );
                            dqkv[qi] += scale * ds * qkv[kj];
                            dqkv[kj] += scale * ds * qkv[qi];
                            dqkv[vj] += pr(i, j) * g[c];
                        }
                    }
                }
            }
            base += heads * n * n;
        }
        dqkv
    }
}
