//! A GPU matrix: a pooled (or host-lent) buffer holding `rows × cols` f32s, row-major.
use crate::error::{Error, Result};
use crate::gpu::commands::Binding;
use crate::gpu::pool::GpuBuffer;
use crate::gpu::Engine;
use std::sync::Arc;

#[derive(Clone, Debug)]
pub struct Tensor {
    pub(crate) buf: Arc<GpuBuffer>,
    pub rows: usize,
    pub cols: usize,
}

impl Tensor {
    /// An uninitialised `rows × cols` tensor from the engine's pool.
    pub fn empty(engine: &Engine, rows: usize, cols: usize) -> Result<Tensor> {
        let bytes = (rows * cols * 4) as u64;
        Ok(Tensor { buf: engine.storage(bytes)?, rows, cols })
    }

    /// The buffer holding the values (for ops that view it with their own strides).
    pub fn buf(&self) -> &Arc<GpuBuffer> {
        &self.buf
    }

    /// Wraps a pooled buffer holding `rows × cols` elements.
    pub fn from_pooled(buf: Arc<GpuBuffer>, rows: usize, cols: usize) -> Tensor {
        Tensor { buf, rows, cols }
    }

    /// Uploads a host matrix, checking its length.
    pub fn from_host(engine: &Engine, data: &[f32], rows: usize, cols: usize) -> Result<Tensor> {
        if data.len() != rows * cols {
            return Err(Error::shape("tensor data", format!("{rows}×{cols} = {}", rows * cols), data.len()));
        }
        let t = Tensor::empty(engine, rows, cols)?;
        engine.write(&t.buf, 0, data)?;
        Ok(t)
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

    pub fn len(&self) -> usize {
        self.rows * self.cols
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    pub fn bytes(&self) -> u64 {
        (self.len() * 4) as u64
    }
    /// The whole tensor as a binding, rounded up to 16 bytes (kernels that work in vec4s
    /// read and write the padding of a partial last vec4) where the buffer has room.
    pub fn binding(&self) -> Binding {
        let size = self.bytes().max(4).div_ceil(16) * 16;
        Binding { buf: self.buf.clone(), offset: 0, size: size.min(self.buf.raw().size()) }
    }
    /// Exactly the tensor's bytes, e.g. to read it back.
    pub fn exact_binding(&self) -> Binding {
        Binding { buf: self.buf.clone(), offset: 0, size: self.bytes().max(4) }
    }
    /// The pooled buffer, for building views.
    pub fn buf_arc(&self) -> std::sync::Arc<GpuBuffer> {
        self.buf.clone()
    }
    /// The underlying wgpu buffer (e.g. for a host to consume a gradient without a copy).
    pub fn buffer(&self) -> &wgpu::Buffer {
        self.buf.raw()
    }
    /// Reads the tensor back to the host (blocks).
    pub fn to_host(&self, engine: &Engine) -> Result<Vec<f32>> {
        engine.read_f32(&self.buf, 0, self.len())
    }
}
