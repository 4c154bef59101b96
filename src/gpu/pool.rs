//! A buffer pool: buffers go back to a free list when their last user drops them, so a
//! training step that repeats the shapes of an earlier one creates no new GPU buffers.
//!
//! Which free buffer a request gets depends only on which buffers are free (the oldest one,
//! by the pool's own creation count), not on the order they were dropped in: a step that
//! repeats an earlier one gets every buffer in the same role again, so the bind groups cached
//! for it are found again too. That holds across steps of other shapes in between (a training
//! loop cycling n = 2..8): the buffers a later shape adds are younger than all an earlier
//! shape used, so they are only taken where that shape took a new one too. Two things keep
//! the free lists the same at the start of every step: state that lives across steps
//! (parameters, layout indices, the head's loss) takes a [`BufferPool::kept`] buffer that never
//! comes from nor goes back to them, and nothing pooled outlives the step that took it.
use crate::error::{Error, Result};
use std::collections::{BTreeMap, HashMap};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

/// The pool's buffers of one size class and usage that are free, by creation count.
type FreeList = BTreeMap<u64, wgpu::Buffer>;

#[derive(Default)]
struct Shared {
    free: Mutex<HashMap<(u64, u32), FreeList>>,
    /// Buffers created, pooled and kept: also the creation count of the next one.
    created: AtomicU64,
    submissions: AtomicU64,
    uploaded: AtomicU64,
}

#[derive(Default)]
pub(crate) struct BufferPool {
    shared: Arc<Shared>,
}

/// Rounds a request up to a size class: multiples of 256 B up to 4 KiB, then sixteenths of the
/// next power of two, so reuse works across nearby sizes while wasting at most 12.5 %.
fn size_class(bytes: u64) -> u64 {
    let bytes = bytes.max(16);
    if bytes <= 4096 {
        return bytes.div_ceil(256) * 256;
    }
    let step = bytes.next_power_of_two() / 16;
    bytes.div_ceil(step) * step
}

/// Where a buffer came from, and so where it goes when its last user drops it.
enum Origin {
    /// The pool's: back to the free list of its class, under its creation count.
    Pooled { shared: Arc<Shared>, class: (u64, u32), seq: u64 },
    /// The engine's own, outside the pool (state kept across steps): released on drop.
    Kept,
    /// A host's (lent for a call): never the pool's, and never cached in a bind group.
    External,
}

/// A GPU buffer owned by tgraph (pooled, or kept outside the pool) or lent by the host.
pub struct GpuBuffer {
    raw: Option<wgpu::Buffer>,
    /// Bytes the user asked for; bindings cover exactly this much.
    size: u64,
    origin: Origin,
}

impl GpuBuffer {
    /// The wgpu buffer.
    pub fn raw(&self) -> &wgpu::Buffer {
        // `raw` is only taken in `drop`.
        self.raw.as_ref().expect("buffer used after drop")
    }
    /// Its usable size in bytes (a pooled buffer may be larger).
    pub fn size(&self) -> u64 {
        self.size
    }
    /// Bindings of this buffer cover `bytes` (≤ the real size).
    pub(crate) fn set_size(&mut self, bytes: u64) {
        self.size = bytes;
    }
    /// Wraps a host-owned buffer; tgraph never returns it to its pool.
    pub fn external(buffer: wgpu::Buffer) -> Self {
        let size = buffer.size();
        GpuBuffer { raw: Some(buffer), size, origin: Origin::External }
    }
    /// Whether the host lent it ([`GpuBuffer::external`]): bind groups over it are not
    /// cached, so tgraph holds it no longer than the submission that read it.
    pub fn is_external(&self) -> bool {
        matches!(self.origin, Origin::External)
    }
}

impl Drop for GpuBuffer {
    fn drop(&mut self) {
        let origin = std::mem::replace(&mut self.origin, Origin::Kept);
        if let (Some(raw), Origin::Pooled { shared, class, seq }) = (self.raw.take(), origin) {
            if let Ok(mut free) = shared.free.lock() {
                free.entry(class).or_default().insert(seq, raw);
            }
        }
    }
}

impl std::fmt::Debug for GpuBuffer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "GpuBuffer({} B)", self.size)
    }
}

impl BufferPool {
    /// A buffer of at least `bytes` bytes (contents undefined when reused).
    pub fn get(
        &self,
        device: &wgpu::Device,
        bytes: u64,
        usage: wgpu::BufferUsages,
        max_buffer: u64,
    ) -> Result<Arc<GpuBuffer>> {
        let bytes = bytes.max(4).div_ceil(4) * 4;
        let mut class = size_class(bytes);
        if class > max_buffer {
            if bytes > max_buffer {
                return Err(Error::TooLarge { what: "buffer".into(), bytes, limit: max_buffer });
            }
            class = bytes;
        }
        let key = (class, usage.bits());
        let reused =
            self.shared.free.lock().ok().and_then(|mut f| f.get_mut(&key).and_then(|v| v.pop_first()));
        let (seq, raw) = match reused {
            Some(oldest) => oldest,
            None => (self.shared.created.fetch_add(1, Ordering::Relaxed), create(device, class, usage)),
        };
        let origin = Origin::Pooled { shared: self.shared.clone(), class: key, seq };
        Ok(Arc::new(GpuBuffer { raw: Some(raw), size: bytes, origin }))
    }

    /// A buffer of exactly `bytes` bytes (rounded up to 4) outside the pool, for state that
    /// lives across steps: it never comes from a free list, so taking it changes no pooled
    /// buffer a later step gets, and it is released, not pooled, when dropped.
    pub fn kept(
        &self,
        device: &wgpu::Device,
        bytes: u64,
        usage: wgpu::BufferUsages,
        max_buffer: u64,
    ) -> Result<Arc<GpuBuffer>> {
        let bytes = bytes.max(4).div_ceil(4) * 4;
        if bytes > max_buffer {
            return Err(Error::TooLarge { what: "buffer".into(), bytes, limit: max_buffer });
        }
        self.shared.created.fetch_add(1, Ordering::Relaxed);
        Ok(Arc::new(GpuBuffer { raw: Some(create(device, bytes, usage)), size: bytes, origin: Origin::Kept }))
    }

    pub fn created(&self) -> u64 {
        self.shared.created.load(Ordering::Relaxed)
    }
    pub fn submissions(&self) -> u64 {
        self.shared.submissions.load(Ordering::Relaxed)
    }
    pub fn count_submission(&self) {
        self.shared.submissions.fetch_add(1, Ordering::Relaxed);
    }
    pub fn uploaded(&self) -> u64 {
        self.shared.uploaded.load(Ordering::Relaxed)
    }
    pub fn count_upload(&self, bytes: u64) {
        self.shared.uploaded.fetch_add(bytes, Ordering::Relaxed);
    }
}

fn create(device: &wgpu::Device, size: u64, usage: wgpu::BufferUsages) -> wgpu::Buffer {
    device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("tgraph"),
        size,
        usage,
        mapped_at_creation: false,
    })
}

/// The uniform buffer that holds every dispatch's parameters, reused across submissions.
/// queue.write_buffer is ordered after all earlier submissions, so reuse is safe as long
/// as the write and the submit that reads it happen under one lock.
#[derive(Default)]
pub(crate) struct ParamArena {
    pub buf: Mutex<Option<Arc<GpuBuffer>>>,
}

#[cfg(test)]
mod tests {
    use super::size_class;
    #[test]
    fn size_classes_bound_the_waste() {
        assert_eq!(size_class(1), 256);
        assert_eq!(size_class(4096), 4096);
        for b in [4097u64, 5000, 70_000, 1 << 20, (1 << 20) + 1, 123_456_789] {
            let c = size_class(b);
            assert!(c >= b && (c as f64) <= b as f64 * 1.126, "{b} -> {c}");
        }
    }
}
