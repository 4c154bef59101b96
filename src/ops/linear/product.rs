//! One product `C (+)= A·B (+ bias)` and its epilogue, validated: the shapes agree, C is
//! row-major, the bias contiguous, the epilogue's operands fit (epilogue.rs). What every
//! kernel path reads of it: its flag bits, the portable kernels' parameters, the buffers of
//! the side and aux slots.
use super::epilogue::Epilogue;
use super::families::{GemmParams, ACCUMULATE, BIAS};
use super::{cs, layout_error, rs};
use crate::error::{Error, Result};
use crate::gpu::pool::GpuBuffer;
use crate::ops::u32_of;
use crate::tensor::TensorView;
use std::sync::Arc;

/// A product with `m`, `n`, `k` from the views' shapes (A `[m, k]`, B `[k, n]`, C `[m, n]`,
/// the bias `[1, n]`), checked to agree, and its epilogue checked against them.
pub(super) struct Product<'a> {
    pub m: usize,
    pub n: usize,
    pub k: usize,
    pub a: &'a TensorView,
    pub b: &'a TensorView,
    pub c: &'a TensorView,
    pub bias: Option<&'a TensorView>,
    pub accumulate: bool,
    pub epi: &'a Epilogue<'a>,
}

impl<'a> Product<'a> {
    pub(super) fn new(
        (a, b, c): (&'a TensorView, &'a TensorView, &'a TensorView),
        bias: Option<&'a TensorView>,
        accumulate: bool,
        epi: &'a Epilogue<'a>,
    ) -> Result<Product<'a>> {
        let (m, k, n) = (a.rows(), a.cols(), b.cols());
        if b.rows() != k {
            return Err(Error::shape("gemm B rows (A's columns)", k, b.rows()));
        }
        c.expect_shape("gemm output C", m, n)?;
        if cs(c) != 1 {
            return Err(layout_error(format!("the output must be row-major, got strides {:?}", c.strides)));
        }
        if let Some(bias) = bias {
            bias.expect_shape("gemm bias", 1, n)?;
            if n > 1 && cs(bias) != 1 {
                return Err(layout_error("the bias must be contiguous"));
            }
        }
        epi.check(b, c, bias, accumulate)?;
        Ok(Product { m, n, k, a, b, c, bias, accumulate, epi })
    }

    /// The flag bits its kernels read: accumulation, bias and the epilogue's.
    pub(super) fn flags(&self) -> u32 {
        let accumulate = if self.accumulate { ACCUMULATE } else { 0 };
        accumulate | if self.bias.is_some() { BIAS } else { 0 } | self.epi.flag()
    }

    /// The portable kernels' parameters.
    pub(super) fn gemm_params(&self) -> Result<GemmParams> {
        let (a, b, c) = (self.a, self.b, self.c);
        Ok(GemmParams {
            m: u32_of("gemm rows", self.m)?,
            n: u32_of("gemm columns", self.n)?,
            k: u32_of("gemm depth", self.k)?,
            flags: self.flags(),
            a_off: u32_of("offset", a.offset)?,
            a_rs: u32_of("stride", rs(a))?,
            a_cs: u32_of("stride", cs(a))?,
            bias_off: u32_of("offset", self.bias.map(|b| b.offset).unwrap_or(0))?,
            b_off: u32_of("offset", b.offset)?,
            b_rs: u32_of("stride", rs(b))?,
            b_cs: u32_of("stride", cs(b))?,
            slope: self.epi.slope(),
            c_off: u32_of("offset", c.offset)?,
            c_rs: u32_of("stride", rs(c))?,
            k_split: 0,
            splits: 0,
        })
    }

    /// The buffer bound at the kernels' side slot (binding 3): the residual or the gate where
    /// an epilogue step reads one there (a residual's bias then comes through B), else the
    /// bias, else `unused`, bound only to fill the slot (read-only aliasing is allowed).
    pub(super) fn side_slot(&self, unused: &'a TensorView) -> &'a Arc<GpuBuffer> {
        match (self.epi.side(), self.bias) {
            (Some(operand), _) => &operand.buffer,
            (None, Some(bias)) => &bias.buffer,
            (None, None) => &unused.buffer,
        }
    }

    /// The buffer bound at the aux slot: the second output or the added gradient, else C
    /// again (unused).
    pub(super) fn aux_slot(&self) -> &'a Arc<GpuBuffer> {
        self.epi.aux().map_or(&self.c.buffer, |v| &v.buffer)
    }
}
