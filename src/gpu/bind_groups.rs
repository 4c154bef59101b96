//! Bindings and the bind groups made of them, kept across submissions.
//! Its own module so that the engine (which owns the cache) and command recording (which
//! fills it) both depend on it and not on each other.
use crate::gpu::pool::GpuBuffer;
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};

/// A buffer range bound to one storage binding.
#[derive(Clone)]
pub struct Binding {
    /// The buffer.
    pub buf: Arc<GpuBuffer>,
    /// Where the range starts, in bytes.
    pub offset: u64,
    /// Bytes in the range.
    pub size: u64,
}

impl Binding {
    /// The whole of `buf`.
    pub fn whole(buf: &Arc<GpuBuffer>) -> Self {
        Binding { buf: buf.clone(), offset: 0, size: buf.size() }
    }
}

/// What a bind group binds: its family (one layout per family) and, per binding, the buffer,
/// offset and size. Equal keys can share one bind group.
#[derive(PartialEq, Eq, Hash)]
struct BindKey {
    family: &'static str,
    entries: Vec<(u32, wgpu::Buffer, u64, u64)>,
}

/// Bind groups kept across submissions: a step that repeats an earlier step's dispatches
/// over the same pooled buffers binds the groups it made then, and creates none.
///
/// A cached group holds its buffers alive. So the cache holds at most
/// [`BindGroupCache::CAPACITY`] groups (a warm step needs a few hundred), dropping the least
/// recently used beyond that, and never caches a group over a host's buffer
/// ([`GpuBuffer::is_external`]): that group lives only as long as the submission that binds it.
pub(crate) struct BindGroupCache {
    state: Mutex<Cached>,
    created: AtomicU64,
    capacity: usize,
}

/// The cached groups, each with when it was last bound (a count of lookups).
#[derive(Default)]
struct Cached {
    groups: HashMap<BindKey, (wgpu::BindGroup, u64)>,
    clock: u64,
}

/// The cache, locked for one submission's encoding.
pub(crate) struct LockedBindGroups<'a> {
    state: MutexGuard<'a, Cached>,
    created: &'a AtomicU64,
    capacity: usize,
}

impl Default for BindGroupCache {
    fn default() -> Self {
        BindGroupCache::with_capacity(BindGroupCache::CAPACITY)
    }
}

impl BindGroupCache {
    /// Groups kept by default: room for the warm steps of many step configurations.
    pub const CAPACITY: usize = 4096;

    /// A cache that keeps at most `capacity` groups (at least one).
    pub fn with_capacity(capacity: usize) -> Self {
        BindGroupCache { state: Mutex::default(), created: AtomicU64::new(0), capacity: capacity.max(1) }
    }

    /// Bind groups created so far (a warm step creates none).
    pub fn created(&self) -> u64 {
        self.created.load(Ordering::Relaxed)
    }

    /// Bind groups held now.
    pub fn cached(&self) -> usize {
        self.lock().state.groups.len()
    }

    /// Locks the cache. A poisoned lock is taken over: the map only ever holds complete
    /// entries, so a panic elsewhere cannot leave it half-written.
    pub fn lock(&self) -> LockedBindGroups<'_> {
        LockedBindGroups {
            state: self.state.lock().unwrap_or_else(|poisoned| poisoned.into_inner()),
            created: &self.created,
            capacity: self.capacity,
        }
    }
}

impl LockedBindGroups<'_> {
    /// The bind group of `family`'s `layout` over the uniform range `uniform` (binding 0, when
    /// the kernel has parameters) and the storage `bindings` (1, 2, …): the cached one, or a
    /// new one, cached unless it binds a host's buffer.
    pub fn get_or_create(
        &mut self,
        device: &wgpu::Device,
        layout: &wgpu::BindGroupLayout,
        family: &'static str,
        label: &str,
        uniform: Option<(&wgpu::Buffer, u64, u64)>,
        bindings: &[Binding],
    ) -> wgpu::BindGroup {
        let mut key = BindKey { family, entries: Vec::with_capacity(bindings.len() + 1) };
        if let Some((buffer, offset, size)) = uniform {
            key.entries.push((0, buffer.clone(), offset, size));
        }
        for (k, b) in bindings.iter().enumerate() {
            key.entries.push((k as u32 + 1, b.buf.raw().clone(), b.offset, b.size.max(4)));
        }
        let state = &mut *self.state;
        state.clock += 1;
        if let Some((bg, used)) = state.groups.get_mut(&key) {
            *used = state.clock;
            return bg.clone();
        }
        let entries: Vec<wgpu::BindGroupEntry> = key
            .entries
            .iter()
            .map(|(binding, buffer, offset, size)| wgpu::BindGroupEntry {
                binding: *binding,
                resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer,
                    offset: *offset,
                    size: wgpu::BufferSize::new(*size),
                }),
            })
            .collect();
        let bg = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(label),
            layout,
            entries: &entries,
        });
        self.created.fetch_add(1, Ordering::Relaxed);
        if bindings.iter().any(|b| b.buf.is_external()) {
            return bg;
        }
        if state.groups.len() >= self.capacity {
            state.evict_least_recent(self.capacity);
        }
        state.groups.insert(key, (bg.clone(), state.clock));
        bg
    }
}

impl Cached {
    /// Drops the least recently used eighth of a full cache (at least one group), so that
    /// eviction's scan runs once per many insertions.
    fn evict_least_recent(&mut self, capacity: usize) {
        let drop = (capacity / 8).max(1).min(self.groups.len());
        let mut stamps: Vec<u64> = self.groups.values().map(|(_, used)| *used).collect();
        stamps.select_nth_unstable(drop - 1);
        let cutoff = stamps[drop - 1];
        self.groups.retain(|_, (_, used)| *used > cutoff);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gpu::Engine;

    /// One group over each buffer of `bufs`, through `cache`, in order.
    fn bind_all(
        cache: &BindGroupCache,
        engine: &Engine,
        layout: &wgpu::BindGroupLayout,
        bufs: &[Arc<GpuBuffer>],
    ) {
        let mut locked = cache.lock();
        for b in bufs {
            locked.get_or_create(engine.device(), layout, "test", "test", None, &[Binding::whole(b)]);
        }
    }

    #[test]
    fn the_least_recently_used_groups_go_first_and_host_buffers_are_never_kept() {
        let engine = Engine::new().expect("the tests need a GPU adapter");
        let layout = engine.device().create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("test"),
            entries: &[wgpu::BindGroupLayoutEntry {
                binding: 1,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Storage { read_only: true },
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            }],
        });
        let bufs: Vec<Arc<GpuBuffer>> = (0..9).map(|_| engine.storage_kept(16).unwrap()).collect();
        let cache = BindGroupCache::with_capacity(8);
        bind_all(&cache, &engine, &layout, &bufs[..8]);
        assert_eq!((cache.created(), cache.cached()), (8, 8));
        // Buffer 0 used again: buffer 1's group is now the least recently used.
        bind_all(&cache, &engine, &layout, &bufs[..1]);
        bind_all(&cache, &engine, &layout, &bufs[8..]);
        assert_eq!((cache.created(), cache.cached()), (9, 8), "a full cache drops one group, keeps eight");
        bind_all(&cache, &engine, &layout, &bufs[..1]);
        assert_eq!(cache.created(), 9, "the most recently used group was dropped");
        bind_all(&cache, &engine, &layout, &bufs[1..2]);
        assert_eq!(cache.created(), 10, "the least recently used group was kept");

        // A host's buffer: a new group each time, none kept.
        let host = engine.device().create_buffer(&wgpu::BufferDescriptor {
            label: Some("host"),
            size: 16,
            usage: wgpu::BufferUsages::STORAGE,
            mapped_at_creation: false,
        });
        let lent = [Arc::new(GpuBuffer::external(host))];
        let held = cache.cached();
        bind_all(&cache, &engine, &layout, &lent);
        bind_all(&cache, &engine, &layout, &lent);
        assert_eq!((cache.created(), cache.cached()), (12, held), "a group over a host's buffer was cached");
    }
}
