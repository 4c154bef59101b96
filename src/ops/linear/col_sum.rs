//! The bias gradient `db (+)= Σ_rows dY`: one invocation per column walking every row, or on
//! the portable path over many rows, chunks of rows summed in parallel and then in order.
use super::families::{GemmParams, ACCUMULATE, COL_PARTIAL, COL_SUM};
use super::portable::{split_sum, COL_CHUNK, COL_SERIAL};
use super::reach::{reach_col_partial, reach_col_sum};
use super::{cs, layout_error, rs, whole};
use crate::error::Result;
use crate::gpu::{Commands, LinearPath};
use crate::grad_out::GradOut;
use crate::ops::u32_of;
use crate::tensor::TensorView;
use bytemuck::Zeroable;

/// `dst[n] (+)= Σ_m src[m, n]` for a row-major view `src` `[rows, cols]` into a contiguous
/// `dst` `[1, cols]`, written or added as `dst`'s mode says.
pub fn col_sum(cmds: &mut Commands, src: &TensorView, dst: &GradOut) -> Result<()> {
    let (accumulate, dst) = (dst.accumulates(), &dst.view);
    let (rows, cols) = (src.rows(), src.cols());
    if cs(src) != 1 && cols > 1 {
        return Err(layout_error(format!(
            "a column sum reads row-major rows, got strides {:?}",
            src.strides
        )));
    }
    dst.expect_shape("column sum output", 1, cols)?;
    if cs(dst) != 1 && cols > 1 {
        return Err(layout_error("a column sum writes a contiguous row"));
    }
    let params = GemmParams {
        m: u32_of("rows", rows)?,
        n: u32_of("columns", cols)?,
        flags: if accumulate { ACCUMULATE } else { 0 },
        a_off: u32_of("offset", src.offset)?,
        a_rs: u32_of("stride", rs(src))?,
        a_cs: 1,
        c_off: u32_of("offset", dst.offset)?,
        ..GemmParams::zeroed()
    };
    // Over COL_SERIAL rows the portable path sums chunks of COL_CHUNK rows in parallel, then
    // the chunks in order; shorter walks, and the CPU-tuned path, keep one invocation per
    // column walking every row (one dispatch).
    if cmds.engine().linear_path() == LinearPath::Portable && rows > COL_SERIAL && cols > 0 {
        return in_chunks(cmds, src, dst, params);
    }
    let groups = [cols.div_ceil(64) as u32, 1, 1];
    let s = whole(&src.buffer);
    let d = whole(&dst.buffer);
    cmds.dispatch(
        COL_SUM,
        &params,
        &[s.clone(), s.clone(), s, d.clone(), d],
        &reach_col_sum(&params, groups),
        groups,
    )
}

/// The chunked sum: `col_partial` writes one row of sums per chunk, `split_sum` adds them.
fn in_chunks(cmds: &mut Commands, src: &TensorView, dst: &TensorView, params: GemmParams) -> Result<()> {
    let (rows, cols) = (src.rows(), src.cols());
    let chunks = rows.div_ceil(COL_CHUNK).min(65_535);
    let chunk = rows.div_ceil(chunks);
    let scratch = cmds.engine().storage((chunks * cols * 4) as u64)?;
    let first = GemmParams { k: u32_of("rows", chunk)?, c_off: 0, flags: 0, ..params };
    let groups = [cols.div_ceil(64) as u32, chunks as u32, 1];
    let s = whole(&src.buffer);
    let bind = [s.clone(), s.clone(), s, whole(&scratch), whole(&scratch)];
    cmds.dispatch(COL_PARTIAL, &first, &bind, &reach_col_partial(&first, groups), groups)?;
    let sum = GemmParams { m: 1, a_rs: 0, c_rs: params.n, ..params };
    split_sum(cmds, &scratch, chunks, sum, [&scratch, &scratch, &dst.buffer, &dst.buffer])
}
