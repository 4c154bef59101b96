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
/// A cached group holds its buffers alive; past [`BindGroupCache::CAPACITY`] groups the cache
/// is emptied (a warm step needs a few hundred), which bounds what it holds — a host's
/// buffers that tgraph read once included.
#[derive(Default)]
pub(crate) struct BindGroupCache {
    groups: Mutex<HashMap<BindKey, wgpu::BindGroup>>,
    created: AtomicU64,
}

/// The cache, locked for one submission's encoding.
pub(crate) struct LockedBindGroups<'a> {
    groups: MutexGuard<'a, HashMap<BindKey, wgpu::BindGroup>>,
    created: &'a AtomicU64,
}

impl BindGroupCache {
    const CAPACITY: usize = 4096;

    /// Bind groups created so far (a warm step creates none).
    pub fn created(&self) -> u64 {
        self.created.load(Ordering::Relaxed)
    }

    /// Locks the cache. A poisoned lock is taken over: the map only ever holds complete
    /// entries, so a panic elsewhere cannot leave it half-written.
    pub fn lock(&self) -> LockedBindGroups<'_> {
        LockedBindGroups {
            groups: self.groups.lock().unwrap_or_else(|poisoned| poisoned.into_inner()),
            created: &self.created,
        }
    }
}

impl LockedBindGroups<'_> {
    /// The bind group of `family`'s `layout` over the uniform range `uniform` (binding 0, when
    /// the kernel has parameters) and the storage `bindings` (1, 2, …): the cached one, or a
    /// new one that is cached.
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
        if let Some(bg) = self.groups.get(&key) {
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
        if self.groups.len() >= BindGroupCache::CAPACITY {
            self.groups.clear();
        }
        self.groups.insert(key, bg.clone());
        bg
    }
}
