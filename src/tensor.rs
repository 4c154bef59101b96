//! A GPU matrix ([`Tensor`]: a pooled or host-lent buffer holding `rows × cols` f32s,
//! row-major), the strided view ops take ([`TensorView`]), and the parameter views built on
//! it ([`Linear`], [`Norm`], each as values and gradients in a [`Param`]).
use crate::error::{Error, Result};
use crate::gpu::commands::Binding;
use crate::gpu::pool::GpuBuffer;
use crate::gpu::{Commands, Engine, ReadbackId};
use std::sync::Arc;

/// Refuses host data that is not `rows × cols` values.
fn check_len(data: &[f32], rows: usize, cols: usize) -> Result<()> {
    if data.len() != rows * cols {
        return Err(Error::shape("tensor data", format!("{rows}×{cols} = {}", rows * cols), data.len()));
    }
    Ok(())
}

/// A `rows × cols` row-major f32 matrix in a GPU buffer (pooled, or a host's).
#[derive(Clone, Debug)]
pub struct Tensor {
    buf: Arc<GpuBuffer>,
    rows: usize,
    cols: usize,
}

impl Tensor {
    /// An uninitialised `rows × cols` tensor from the engine's pool.
    pub fn empty(engine: &Engine, rows: usize, cols: usize) -> Result<Tensor> {
        let bytes = (rows * cols * 4) as u64;
        Ok(Tensor { buf: engine.storage(bytes)?, rows, cols })
    }

    /// Rows, as [`TensorView::rows`].
    pub fn rows(&self) -> usize {
        self.rows
    }
    /// Columns, as [`TensorView::cols`].
    pub fn cols(&self) -> usize {
        self.cols
    }
    /// The buffer holding the values (for ops that view it with their own strides); its wgpu
    /// buffer is [`Tensor::raw_buffer`]. The same two accessors as [`TensorView`]'s.
    pub fn buffer(&self) -> &Arc<GpuBuffer> {
        &self.buf
    }

    /// Wraps a pooled buffer holding `rows × cols` elements.
    pub fn from_pooled(buf: Arc<GpuBuffer>, rows: usize, cols: usize) -> Tensor {
        Tensor { buf, rows, cols }
    }

    /// Uploads a host matrix, checking its length.
    pub fn from_host(engine: &Engine, data: &[f32], rows: usize, cols: usize) -> Result<Tensor> {
        check_len(data, rows, cols)?;
        let t = Tensor::empty(engine, rows, cols)?;
        engine.write(&t.buf, 0, data)?;
        Ok(t)
    }

    /// Uploads a host matrix into a buffer outside the pool ([`Engine::storage_kept`]), for
    /// values that live across steps.
    pub fn from_host_kept(engine: &Engine, data: &[f32], rows: usize, cols: usize) -> Result<Tensor> {
        check_len(data, rows, cols)?;
        Ok(Tensor { buf: engine.upload_kept(data)?, rows, cols })
    }

    /// Views a host-owned buffer (STORAGE usage) as a tensor without copying it.
    pub fn from_buffer(buffer: &wgpu::Buffer, rows: usize, cols: usize) -> Result<Tensor> {
        let need = (rows * cols * 4) as u64;
        if buffer.size() < need {
            return Err(Error::shape("buffer bytes", format!("≥ {need}"), buffer.size()));
        }
        if !buffer.usage().contains(wgpu::BufferUsages::STORAGE) {
            return Err(Error::InvalidInput("the buffer needs wgpu::BufferUsages::STORAGE".into()));
        }
        let mut g = GpuBuffer::external(buffer.clone());
        g.set_size(need);
        Ok(Tensor { buf: Arc::new(g), rows, cols })
    }

    /// Elements (`rows × cols`).
    pub fn len(&self) -> usize {
        self.rows * self.cols
    }
    /// Whether it has no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Bytes of its elements.
    pub fn bytes(&self) -> u64 {
        (self.len() * 4) as u64
    }
    /// Exactly the tensor's bytes, e.g. to read it back.
    pub(crate) fn exact_binding(&self) -> Binding {
        Binding { buf: self.buf.clone(), offset: 0, size: self.bytes().max(4) }
    }
    /// The whole tensor as a row-major `[rows, cols]` view.
    pub fn view(&self) -> TensorView {
        TensorView::row_major(&self.buf, 0, self.rows, self.cols)
    }
    /// The wgpu buffer under [`Tensor::buffer`] (e.g. for a host to consume a gradient without
    /// a copy).
    pub fn raw_buffer(&self) -> &wgpu::Buffer {
        self.buf.raw()
    }
    /// Registers reading the tensor back after `cmds` is submitted ([`crate::gpu::Submitted::read_f32`]).
    pub fn readback(&self, cmds: &mut Commands) -> Result<ReadbackId> {
        cmds.readback(&self.buf, 0, self.len())
    }
    /// Reads the tensor back to the host (blocks; native only).
    #[cfg(not(target_arch = "wasm32"))]
    pub fn to_host(&self, engine: &Engine) -> Result<Vec<f32>> {
        crate::gpu::wait::block_on(self.to_host_async(engine))
    }
    /// Reads the tensor back to the host once the GPU is done with it.
    pub async fn to_host_async(&self, engine: &Engine) -> Result<Vec<f32>> {
        engine.read_async(&self.buf, 0, self.len()).await
    }
}

/// The first `bytes` of `buffer` (at least 4) as a binding, rounded up to 16 bytes where the
/// buffer has room: kernels that work in vec4s read and write the padding of a partial last
/// vec4.
fn vec4_padded(buffer: &Arc<GpuBuffer>, bytes: u64) -> Binding {
    let size = bytes.max(4).div_ceil(16) * 16;
    Binding { buf: buffer.clone(), offset: 0, size: size.min(buffer.raw().size()) }
}

/// A strided `[rows, cols]` matrix of f32s inside a buffer: element (i, j) lives at
/// `offset + i·strides[0] + j·strides[1]` (elements, not bytes). What ops take; the shape
/// travels with the view, so an op derives its sizes from its views and checks they agree.
#[derive(Clone, Debug)]
pub struct TensorView {
    /// The buffer holding the elements.
    pub buffer: Arc<GpuBuffer>,
    /// Element (0, 0), in f32s from the buffer's start.
    pub offset: usize,
    /// `[rows, cols]`.
    pub shape: [usize; 2],
    /// f32s from one row to the next, and from one column to the next.
    pub strides: [usize; 2],
}

impl TensorView {
    /// A dense row-major `[rows, cols]` matrix starting at element `offset`.
    pub fn row_major(buffer: &Arc<GpuBuffer>, offset: usize, rows: usize, cols: usize) -> TensorView {
        TensorView { buffer: buffer.clone(), offset, shape: [rows, cols], strides: [cols, 1] }
    }
    /// A vector of `len` elements at `offset`, as a `[1, len]` row.
    pub fn vector(buffer: &Arc<GpuBuffer>, offset: usize, len: usize) -> TensorView {
        TensorView::row_major(buffer, offset, 1, len)
    }
    /// The transpose: the same elements with rows and columns swapped.
    pub fn t(&self) -> TensorView {
        TensorView {
            buffer: self.buffer.clone(),
            offset: self.offset,
            shape: [self.shape[1], self.shape[0]],
            strides: [self.strides[1], self.strides[0]],
        }
    }
    /// The buffer the view reads (its `buffer` field), as [`Tensor::buffer`].
    pub fn buffer(&self) -> &Arc<GpuBuffer> {
        &self.buffer
    }
    /// The wgpu buffer under [`TensorView::buffer`], as [`Tensor::raw_buffer`].
    pub fn raw_buffer(&self) -> &wgpu::Buffer {
        self.buffer.raw()
    }
    /// Rows (`shape[0]`).
    pub fn rows(&self) -> usize {
        self.shape[0]
    }
    /// Columns (`shape[1]`).
    pub fn cols(&self) -> usize {
        self.shape[1]
    }
    /// Elements the view covers.
    pub fn len(&self) -> usize {
        self.shape[0] * self.shape[1]
    }
    /// Whether the view covers no element.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Columns `start..start + len` of every row.
    pub fn columns(&self, start: usize, len: usize) -> TensorView {
        TensorView {
            offset: self.offset + start * self.strides[1],
            shape: [self.shape[0], len],
            ..self.clone()
        }
    }
    /// The same elements seen with another shape and strides (e.g. per-workgroup blocks of
    /// a partials buffer).
    pub fn strided(&self, offset: usize, shape: [usize; 2], strides: [usize; 2]) -> TensorView {
        TensorView { buffer: self.buffer.clone(), offset, shape, strides }
    }
    /// Whether this is `[rows, cols]` (an error naming `what` otherwise).
    pub fn expect_shape(&self, what: &str, rows: usize, cols: usize) -> Result<()> {
        if self.shape != [rows, cols] {
            return Err(Error::shape(what, format!("[{rows}, {cols}]"), format!("{:?}", self.shape)));
        }
        Ok(())
    }
    /// Rows stored one after another from element 0 (`[rows, cols]` with strides `[cols, 1]`
    /// at offset 0; the stride of a dimension of size 1 does not matter): what the kernels
    /// that index a whole binding read and write.
    pub fn is_dense(&self) -> bool {
        let [rows, cols] = self.shape;
        self.offset == 0 && (rows <= 1 || self.strides[0] == cols) && (cols <= 1 || self.strides[1] == 1)
    }
    /// The whole buffer as a binding (kernels index it with the view's offset and strides).
    pub(crate) fn whole_binding(&self) -> Binding {
        Binding::whole(&self.buffer)
    }
    /// A dense view's elements as a binding, rounded up to 16 bytes where the buffer has room
    /// (as [`Tensor::binding`]); a view that is not dense is an error naming `op`.
    pub(crate) fn dense_binding(&self, op: &str) -> Result<Binding> {
        if !self.is_dense() {
            return Err(Error::Layout {
                op: op.into(),
                msg: format!(
                    "needs a dense row-major view at offset 0, got shape {:?}, strides {:?}, offset {}",
                    self.shape, self.strides, self.offset
                ),
            });
        }
        Ok(vec4_padded(&self.buffer, (self.len() * 4) as u64))
    }
}

/// A linear layer's parameters as views: `weight` `[out, inp]` and `bias` `[1, out]` (a
/// [`Param`] holds one on the values and one on the gradients).
#[derive(Clone, Debug)]
pub struct Linear {
    /// `[out, inp]`.
    pub weight: TensorView,
    /// `[1, out]`, if the layer has one.
    pub bias: Option<TensorView>,
}

impl Linear {
    /// A layer as PyTorch stores it in `buffer`: a row-major weight `[out, inp]` at element
    /// `weight_offset` and, if it has one, the bias `[out]` at `bias_offset`.
    pub fn row_major(
        buffer: &Arc<GpuBuffer>,
        weight_offset: usize,
        [out, inp]: [usize; 2],
        bias_offset: Option<usize>,
    ) -> Linear {
        Linear {
            weight: TensorView::row_major(buffer, weight_offset, out, inp),
            bias: bias_offset.map(|b| TensorView::vector(buffer, b, out)),
        }
    }
    /// Output features (the weight's rows).
    pub fn out_features(&self) -> usize {
        self.weight.rows()
    }
    /// Input features (the weight's columns).
    pub fn in_features(&self) -> usize {
        self.weight.cols()
    }
}

/// A LayerNorm's γ (`gain`) and β (`bias`), both `[1, d]`.
#[derive(Clone, Debug)]
pub struct Norm {
    /// γ, `[1, d]`.
    pub gain: TensorView,
    /// β, `[1, d]`.
    pub bias: TensorView,
}

impl Norm {
    /// The normalised width `d`.
    pub fn width(&self) -> usize {
        self.gain.cols()
    }
}

/// A parameter's views on the values and, laid out the same, on the gradients.
#[derive(Clone, Debug)]
pub struct Param<T> {
    /// The views on the parameter values.
    pub values: T,
    /// The same views on the gradients (what a backward adds into).
    pub grads: T,
}
