//! Pair rows of a ragged batch (docs/spec.md §1 order) computed on the GPU from the CSR offsets,
//! the factorised first layer's gather-add (docs/spec.md §3), and their deterministic backward
//! scatters (`shaders/pair_gather*.wgsl`): with one vec4 load per quad of columns where the
//! widths and offsets are multiples of 4 (the head's layers), else scalar ones; both modules
//! share the kernels' logic and agree bitwise.
use super::activation;
use super::{f32_reach, u32_of};
use crate::batch::BatchLayout;
use crate::error::{Error, Result};
use crate::gpu::kernels::{params_layout, Bind::*, Family, Kernel};
use crate::gpu::pool::GpuBuffer;
use crate::gpu::{Binding, Commands, Engine};
use crate::grad_out::GradOut;
use crate::tensor::TensorView;
use std::sync::Arc;

pub(crate) const FAMILY: Family = Family {
    name: "pair_gather",
    source: concat!(
        prelude!(),
        include_str!("../../shaders/pair_gather_common.wgsl"),
        include_str!("../../shaders/pair_gather.wgsl")
    ),
    layout: LAYOUT,
    params: PARAMS,
    requires: wgpu::Features::empty(),
};

/// The same kernels with vec4 elements (widths, row strides and offsets multiples of 4).
pub(crate) const VEC4_FAMILY: Family = Family {
    name: "pair_gather_vec4",
    source: concat!(
        prelude!(),
        include_str!("../../shaders/pair_gather_common.wgsl"),
        include_str!("../../shaders/pair_gather_vec4.wgsl")
    ),
    layout: LAYOUT,
    params: PARAMS,
    requires: wgpu::Features::empty(),
};

const LAYOUT: &[crate::gpu::kernels::Bind] = &[Uniform, Read, Read, Read, ReadWrite];

const PARAMS: crate::gpu::ParamsLayout = params_layout!(PairParams {
    b,
    mode,
    rows,
    cams,
    width,
    out_cols,
    src_rs,
    bias_off,
    row_start,
    ab_base,
    ent_off_base,
    ent_base,
    flags,
    slope,
    _p0,
    _p1
});

/// Entry point `entry` of the vec4 module where every width and element offset in `quads`
/// is a multiple of 4 and every binding in `bindings` a whole number of vec4s, else of the
/// scalar one (same results, bit for bit; `KernelOverrides::scalar_loads` on the recording
/// engine forces it).
fn kernel(cmds: &Commands, entry: &'static str, quads: &[usize], bindings: &[&Binding]) -> Kernel {
    let fits = quads.iter().all(|q| q.is_multiple_of(4))
        && bindings.iter().all(|b| b.size.is_multiple_of(16) && b.offset.is_multiple_of(16));
    Kernel::new(if super::vec4_loads(cmds, fits) { &VEC4_FAMILY } else { &FAMILY }, entry)
}

/// Which rows a batch expands to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum PairMode {
    /// One row (i, j) per unordered pair.
    RelativeT,
    /// Rows (i, j) and (j, i) per unordered pair.
    PairT,
    /// Rows (0, k) for k = 1..n: the first camera against each other camera.
    Anchor,
}

impl PairMode {
    fn code(self) -> u32 {
        match self {
            PairMode::RelativeT => 0,
            PairMode::PairT => 1,
            PairMode::Anchor => 2,
        }
    }
    /// Row count of sequence with `n` cameras.
    pub fn rows(self, n: usize) -> usize {
        match self {
            PairMode::RelativeT => crate::batch::num_pairs(n),
            PairMode::PairT => 2 * crate::batch::num_pairs(n),
            PairMode::Anchor => n - 1,
        }
    }
}

/// The batch's offsets on the GPU: `[cam_off[0..=B], row_off[0..=B]]` as u32, and the
/// range of rows this index covers (all of them, or one chunk).
#[derive(Clone, Debug)]
pub struct PairIndex {
    /// Which rows the pairs make (relative-t, pair-t, or anchor).
    pub mode: PairMode,
    /// Sequences of the batch (B).
    pub sequences: usize,
    /// Cameras of the batch (N).
    pub cameras: usize,
    /// Rows covered: global rows `row_start..row_start + rows`.
    pub rows: usize,
    /// The global row of the first row covered.
    pub row_start: usize,
    /// Row offsets of the whole batch, `[B+1]`.
    pub row_offsets: Vec<usize>,
    /// Where the (a, b) table, the per-camera entry offsets and the entries start in `offs`.
    bases: [usize; 3],
    pub(crate) offs: Arc<GpuBuffer>,
}

impl PairIndex {
    /// Builds the index tables on the host (once per layout) and uploads them.
    pub fn new(engine: &Engine, layout: &BatchLayout, mode: PairMode) -> Result<PairIndex> {
        let mut row_offsets = vec![0usize];
        for s in 0..layout.num_sequences() {
            let last = row_offsets[s];
            row_offsets.push(last + mode.rows(layout.n(s)));
        }
        let rows = cpu::row_cameras(layout, mode);
        // Each camera's rows in a fixed order (row order, role a before b), for the
        // deterministic backward gathers.
        let cams = layout.num_cameras();
        let mut per_cam: Vec<Vec<u32>> = vec![Vec::new(); cams];
        for (r, &(a, b)) in rows.iter().enumerate() {
            let r = u32_of("row", r)?;
            per_cam[a].push(2 * r);
            per_cam[b].push(2 * r + 1);
        }
        let mut offs: Vec<u32> = Vec::with_capacity(2 * row_offsets.len() + 4 * rows.len() + cams + 1);
        for &o in layout.offsets() {
            offs.push(u32_of("camera offset", o)?);
        }
        for &o in &row_offsets {
            offs.push(u32_of("row offset", o)?);
        }
        let ab_base = offs.len();
        for &(a, b) in &rows {
            offs.push(u32_of("camera", a)?);
            offs.push(u32_of("camera", b)?);
        }
        let ent_off_base = offs.len();
        let mut acc = 0u32;
        offs.push(0);
        for list in &per_cam {
            acc += list.len() as u32;
            offs.push(acc);
        }
        let ent_base = offs.len();
        offs.extend(per_cam.into_iter().flatten());
        Ok(PairIndex {
            mode,
            sequences: layout.num_sequences(),
            cameras: cams,
            rows: row_offsets[row_offsets.len() - 1],
            row_start: 0,
            row_offsets,
            bases: [ab_base, ent_off_base, ent_base],
            offs: engine.upload_kept(&offs)?,
        })
    }

    /// Rows of the whole batch.
    pub fn total_rows(&self) -> usize {
        self.row_offsets[self.row_offsets.len() - 1]
    }

    /// The same batch restricted to global rows `start..start + len` (shares the buffer).
    pub fn chunk(&self, start: usize, len: usize) -> PairIndex {
        let start = start.min(self.total_rows());
        PairIndex { row_start: start, rows: len.min(self.total_rows() - start), ..self.clone() }
    }

    /// The offsets buffer, for other kernels that need the row offsets.
    pub(crate) fn offsets_binding(&self) -> Binding {
        Binding::whole(&self.offs)
    }
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct PairParams {
    b: u32,
    mode: u32,
    rows: u32,
    cams: u32,
    width: u32,
    out_cols: u32,
    src_rs: u32,
    bias_off: u32,
    row_start: u32,
    ab_base: u32,
    ent_off_base: u32,
    ent_base: u32,
    flags: u32,
    slope: f32,
    _p0: u32,
    _p1: u32,
}

fn params(
    ix: &PairIndex,
    width: usize,
    out_cols: usize,
    src_rs: usize,
    bias_off: usize,
) -> Result<PairParams> {
    Ok(PairParams {
        b: u32_of("sequences", ix.sequences)?,
        mode: ix.mode.code(),
        rows: u32_of("rows", ix.rows)?,
        cams: u32_of("cameras", ix.cameras)?,
        width: u32_of("width", width)?,
        out_cols: u32_of("columns", out_cols)?,
        src_rs: u32_of("stride", src_rs)?,
        bias_off: u32_of("offset", bias_off)?,
        row_start: u32_of("row offset", ix.row_start)?,
        ab_base: u32_of("offset", ix.bases[0])?,
        ent_off_base: u32_of("offset", ix.bases[1])?,
        ent_base: u32_of("offset", ix.bases[2])?,
        flags: 0,
        slope: 0.0,
        _p0: 0,
        _p1: 0,
    })
}

/// 64 × 4 invocations per workgroup, each covering 4 columns of one row.
fn grid(cols: usize, rows: usize) -> [u32; 3] {
    [cols.div_ceil(4).div_ceil(64) as u32, rows.div_ceil(4) as u32, 1]
}

/// The (row or camera, column) pairs a `grid` covers: `gid.y < 4·groups.y`, and columns
/// `4·gid.x .. 4·gid.x + 3` for `gid.x < 64·groups.x`.
fn covered(groups: [u32; 3]) -> (u64, u64) {
    (4 * groups[1] as u64, 4 * 64 * groups[0] as u64)
}

/// Which entry point a reach is for.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Entry {
    Gather,
    GatherAdd,
    Scatter,
    ScatterSplit,
}

/// What the invocations can touch of offs, src, bias and out, from the kernels' index
/// formulas. Camera indices and entry lists are read from `offs` itself; `PairIndex::new`
/// builds them in range (cameras `< cams`, `entries` entries in all), which this relies on.
fn reach(p: &PairParams, e: Entry, groups: [u32; 3], entries: u64) -> [u64; 4] {
    let (ys, xs) = covered(groups);
    let (rows, cams, width, cols) = (p.rows as u64, p.cams as u64, p.width as u64, p.out_cols as u64);
    let src_rs = p.src_rs as u64;
    match e {
        Entry::Gather | Entry::GatherAdd => {
            let r = rows.min(ys);
            let n = cols.min(xs);
            if r == 0 || n == 0 || cams == 0 {
                return [0; 4];
            }
            // offs[ab_base + 2g + 1] for global rows g < row_start + r.
            let offs = 4 * (p.ab_base as u64 + 2 * (p.row_start as u64 + r));
            let out = f32_reach(Some((r - 1) * cols + n - 1));
            let last_cam = (cams - 1) * src_rs;
            if e == Entry::Gather {
                // Columns below `width` come from camera a, the rest from camera b.
                let col = if n > width { (width - 1).max(n - 1 - width) } else { n - 1 };
                [offs, f32_reach(Some(last_cam + col)), 0, out]
            } else {
                let src = f32_reach(Some(last_cam + width + n - 1));
                [offs, src, f32_reach(Some(p.bias_off as u64 + n - 1)), out]
            }
        }
        Entry::Scatter | Entry::ScatterSplit => {
            let c = cams.min(ys);
            if c == 0 || width == 0 {
                return [0; 4];
            }
            // offs[ent_off_base + c + 1] and every entry of those cameras.
            let offs = (4 * (p.ent_off_base as u64 + c + 1)).max(4 * (p.ent_base as u64 + entries));
            // Role b reads columns up to 2·width − 1 (scatter) or width − 1 (scatter_split).
            let src_cols = if e == Entry::Scatter { 2 * width } else { width };
            let src = if rows == 0 { 0 } else { f32_reach(Some((rows - 1) * src_rs + src_cols - 1)) };
            let out_cols = if e == Entry::Scatter { width } else { 2 * width };
            [offs, src, 0, f32_reach(Some((c - 1) * cols + out_cols - 1))]
        }
    }
}

impl PairIndex {
    /// Entries of the per-camera lists: two per row of the whole batch.
    fn entries(&self) -> u64 {
        2 * self.total_rows() as u64
    }
}

/// A dense view's binding, after checking it is `[rows, cols]`.
fn dense(what: &str, v: &TensorView, rows: usize, cols: usize) -> Result<Binding> {
    v.expect_shape(what, rows, cols)?;
    v.dense_binding("pair_gather")
}

/// Naive pair rows: `out[r] = [f[a] ; f[b]]` for `f: [cams, d]`, `out: [ix.rows, 2d]`, dense.
pub fn gather(cmds: &mut Commands, ix: &PairIndex, f: &TensorView, out: &TensorView) -> Result<()> {
    let d = f.cols();
    let f = &dense("pair gather features", f, ix.cameras, d)?;
    let out = &dense("pair gather rows", out, ix.rows, 2 * d)?;
    let p = params(ix, d, 2 * d, d, 0)?;
    let groups = grid(2 * d, ix.rows);
    cmds.dispatch(
        kernel(cmds, "gather", &[d], &[f, out]),
        &p,
        &[ix.offsets_binding(), f.clone(), f.clone(), out.clone()],
        &reach(&p, Entry::Gather, groups, ix.entries()),
        groups,
    )
}

/// Backward of [`gather`] for `dx: [ix.rows, 2d]`: `df[c] (+)= Σ_{a=c} dx[r, :d] + Σ_{b=c}
/// dx[r, d:]` into `df` `[cams, d]` (the kernel writes; an accumulating `df` gets the sum
/// through a scratch tensor).
pub fn gather_backward(cmds: &mut Commands, ix: &PairIndex, dx: &TensorView, df: &GradOut) -> Result<()> {
    let d = df.view.cols();
    let dx = &dense("pair gather row gradient", dx, ix.rows, 2 * d)?;
    df.view.expect_shape("pair gather feature gradient", ix.cameras, d)?;
    let p = params(ix, d, d, 2 * d, 0)?;
    let groups = grid(d, ix.cameras);
    activation::deposit(cmds, df, |c, out| {
        let df = &out.dense_binding("pair_gather")?;
        c.dispatch(
            kernel(c, "scatter", &[d], &[dx, df]),
            &p,
            &[ix.offsets_binding(), dx.clone(), dx.clone(), df.clone()],
            &reach(&p, Entry::Scatter, groups, ix.entries()),
            groups,
        )
    })
}

/// Factorised first layer: `out[r] = ab[a, :h] + ab[b, h:] + bias` for `ab: [cams, 2h]`,
/// `out: [ix.rows, h]` (dense) and a contiguous `bias` `[1, h]` (its buffer bound whole, read
/// from its offset).
pub fn gather_add(
    cmds: &mut Commands,
    ix: &PairIndex,
    ab: &TensorView,
    bias: &TensorView,
    out: &TensorView,
) -> Result<()> {
    gather_add_act(cmds, ix, ab, bias, out, None)
}

/// [`gather_add`], with `slope` given followed by the leaky ReLU in the same kernel:
/// `out[r] = lrelu(ab[a, :h] + ab[b, h:] + bias)`.
pub fn gather_add_act(
    cmds: &mut Commands,
    ix: &PairIndex,
    ab: &TensorView,
    bias: &TensorView,
    out: &TensorView,
    slope: Option<f32>,
) -> Result<()> {
    let (h, bias_off) = (bias.cols(), bias.offset);
    if bias.rows() != 1 || (h > 1 && bias.strides[1] != 1) {
        return Err(Error::Layout {
            op: "pair_gather".into(),
            msg: format!("the bias must be one contiguous row, got shape {:?}", bias.shape),
        });
    }
    let ab = &dense("pair gather-add projections", ab, ix.cameras, 2 * h)?;
    let out = &dense("pair gather-add rows", out, ix.rows, h)?;
    let bias = &bias.whole_binding();
    let mut p = params(ix, h, h, 2 * h, bias_off)?;
    if let Some(s) = slope {
        p.flags = 1;
        p.slope = s;
    }
    let groups = grid(h, ix.rows);
    cmds.dispatch(
        kernel(cmds, "gather_add", &[h, bias_off], &[ab, bias, out]),
        &p,
        &[ix.offsets_binding(), ab.clone(), bias.clone(), out.clone()],
        &reach(&p, Entry::GatherAdd, groups, ix.entries()),
        groups,
    )
}

/// Backward of [`gather_add`] (without the bias) for `de: [ix.rows, h]`: `dab[c, :h] =
/// Σ_{a=c} de[r]`, `dab[c, h:] = Σ_{b=c} de[r]` into `dab` `[cams, 2h]`, written (not added).
pub fn gather_add_backward(
    cmds: &mut Commands,
    ix: &PairIndex,
    de: &TensorView,
    dab: &TensorView,
) -> Result<()> {
    let h = de.cols();
    let de = &dense("pair gather-add row gradient", de, ix.rows, h)?;
    let dab = &dense("pair gather-add projection gradient", dab, ix.cameras, 2 * h)?;
    let p = params(ix, h, 2 * h, h, 0)?;
    // The quads of each half separately, so that none straddles them.
    let groups = grid(4 * 2 * h.div_ceil(4), ix.cameras);
    cmds.dispatch(
        kernel(cmds, "scatter_split", &[h], &[de, dab]),
        &p,
        &[ix.offsets_binding(), de.clone(), de.clone(), dab.clone()],
        &reach(&p, Entry::ScatterSplit, groups, ix.entries()),
        groups,
    )
}

#[doc(hidden)] // the tests' f64 oracle, not part of the API
pub mod cpu {
    use super::PairMode;
    use crate::batch::{pairs, BatchLayout};

    /// Global (a, b) cameras of every row, in the order of docs/spec.md §2.
    pub fn row_cameras(layout: &BatchLayout, mode: PairMode) -> Vec<(usize, usize)> {
        let mut rows = Vec::new();
        for s in 0..layout.num_sequences() {
            let o = layout.offsets()[s];
            let n = layout.n(s);
            if mode == PairMode::Anchor {
                rows.extend((1..n).map(|k| (o, o + k)));
                continue;
            }
            for (i, j) in pairs(n) {
                rows.push((o + i, o + j));
                if mode == PairMode::PairT {
                    rows.push((o + j, o + i));
                }
            }
        }
        rows
    }

    pub fn gather(rows: &[(usize, usize)], f: &[f64], d: usize) -> Vec<f64> {
        let mut out = Vec::with_capacity(rows.len() * 2 * d);
        for &(a, b) in rows {
            out.extend_from_slice(&f[a * d..(a + 1) * d]);
            out.extend_from_slice(&f[b * d..(b + 1) * d]);
        }
        out
    }

    /// `out[r] = ab[a, :h] + ab[b, h:] + bias`, then the leaky ReLU where `slope` is given.
    pub fn gather_add(
        rows: &[(usize, usize)],
        ab: &[f64],
        h: usize,
        bias: &[f64],
        slope: Option<f64>,
    ) -> Vec<f64> {
        let mut out = Vec::with_capacity(rows.len() * h);
        for &(a, b) in rows {
            for k in 0..h {
                let v = ab[a * 2 * h + k] + ab[b * 2 * h + h + k] + bias[k];
                out.push(match slope {
                    Some(s) if v <= 0.0 => s * v,
                    _ => v,
                });
            }
        }
        out
    }

    pub fn gather_backward(rows: &[(usize, usize)], dx: &[f64], d: usize, cams: usize) -> Vec<f64> {
        let mut df = vec![0.0; cams * d];
        for (r, &(a, b)) in rows.iter().enumerate() {
            for k in 0..d {
                df[a * d + k] += dx[r * 2 * d + k];
                df[b * d + k] += dx[r * 2 * d + d + k];
            }
        }
        df
    }
}
