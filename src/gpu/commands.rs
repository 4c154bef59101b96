//! Recording a batch of GPU work that is submitted once: dispatches, copies, clears and
//! readbacks are collected first, then encoded into one command encoder at `submit`.
//! Collecting first lets every dispatch's parameters live in one uniform buffer that is
//! written with a single `write_buffer` right before the single `submit`.
use crate::error::{Error, Result};
pub(crate) use crate::gpu::bind_groups::Binding;
use crate::gpu::context::Engine;
use crate::gpu::kernels::{Bind, Compiled, Family, Kernel};
use crate::gpu::pool::GpuBuffer;
#[cfg(not(target_arch = "wasm32"))]
use crate::gpu::wait::block_on;
use crate::gpu::wait::oneshot;
use std::sync::Arc;

enum Pending {
    Dispatch {
        pipeline: Arc<Compiled>,
        family: &'static str,
        label: String,
        params: Option<(u64, u64)>,
        bindings: Vec<Binding>,
        groups: [u32; 3],
    },
    Copy {
        src: Binding,
        dst: Binding,
    },
    Clear {
        dst: Binding,
    },
}

/// Handle of a readback registered with [`Commands::readback`].
#[derive(Clone, Copy, Debug)]
pub struct ReadbackId(usize);

/// Work being recorded for one submission.
pub struct Commands {
    engine: Engine,
    label: &'static str,
    ops: Vec<Pending>,
    params: Vec<u8>,
    readbacks: Vec<(Binding, Arc<GpuBuffer>)>,
    profile: bool,
}

/// Per-dispatch GPU time, when the submission was profiled.
#[derive(Clone, Debug)]
pub struct DispatchTime {
    /// The dispatch's label.
    pub label: String,
    /// Its GPU time, from timestamp queries.
    pub ms: f64,
}

/// The result of [`Commands::submit`]: readbacks can be mapped from it.
pub struct Submitted {
    engine: Engine,
    staging: Vec<Arc<GpuBuffer>>,
    sizes: Vec<u64>,
    timings: Option<(Arc<GpuBuffer>, Vec<String>)>,
}

const MAX_GROUPS: u32 = 65535;

impl Engine {
    /// Starts recording work for one submission.
    pub fn commands(&self, label: &'static str) -> Commands {
        Commands {
            engine: self.clone(),
            label,
            ops: Vec::new(),
            params: Vec::new(),
            readbacks: Vec::new(),
            profile: false,
        }
    }

    /// Copies `count` f32s from element `offset` of `buf` back to the host (one submission,
    /// then a blocking map; native only: [`Engine::read_async`] everywhere).
    #[cfg(not(target_arch = "wasm32"))]
    pub fn read_f32(&self, buf: &Arc<GpuBuffer>, offset: usize, count: usize) -> Result<Vec<f32>> {
        self.read::<f32>(buf, offset, count)
    }

    /// Like [`Engine::read_f32`] for any plain element type.
    #[cfg(not(target_arch = "wasm32"))]
    pub fn read<T: bytemuck::Pod>(
        &self,
        buf: &Arc<GpuBuffer>,
        offset: usize,
        count: usize,
    ) -> Result<Vec<T>> {
        block_on(self.read_async(buf, offset, count))
    }

    /// Copies `count` elements from element `offset` of `buf` back to the host: one
    /// submission, then a map that resolves when the GPU is done.
    pub async fn read_async<T: bytemuck::Pod>(
        &self,
        buf: &Arc<GpuBuffer>,
        offset: usize,
        count: usize,
    ) -> Result<Vec<T>> {
        let size = std::mem::size_of::<T>();
        let mut c = self.commands("read back");
        let id = c.readback_range(&Binding {
            buf: buf.clone(),
            offset: (offset * size) as u64,
            size: (count * size) as u64,
        })?;
        let done = c.submit()?;
        Ok(bytemuck::pod_collect_to_vec(&done.read_bytes(id.0).await?))
    }
}

impl Commands {
    /// Time every dispatch with GPU timestamps (one compute pass per dispatch).
    pub fn profile(&mut self, on: bool) {
        self.profile = on && self.engine.has_timestamps();
    }

    /// The engine this recording submits to.
    pub fn engine(&self) -> &Engine {
        &self.engine
    }

    /// Records one dispatch of `kernel` with `params` at binding 0 and `bindings` at 1, 2, ….
    ///
    /// `reach[k]` is how many bytes from the start of `bindings[k]` the dispatch's invocations
    /// can touch, as the kernel's own index formulas give it for these `params` and `groups`
    /// (each op derives it next to its params struct; 0 for a slot the entry point ignores).
    /// A reach beyond its binding is an error: on lavapipe such an access would silently be
    /// dropped, elsewhere it corrupts memory. So are a binding count or a params struct that
    /// do not match the family, and `groups` beyond the per-dimension limit (kernels tile
    /// large work in 2-D).
    pub fn dispatch<P: bytemuck::Pod>(
        &mut self,
        kernel: Kernel,
        params: &P,
        bindings: &[Binding],
        reach: &[u64],
        groups: [u32; 3],
    ) -> Result<()> {
        let fam = kernel.family;
        let invalid = |msg: String| Error::Layout { op: kernel.label(), msg };
        if bindings.len() + 1 != fam.layout.len() || reach.len() != bindings.len() {
            return Err(invalid(format!(
                "{} bindings with {} reaches for a family of {} storage bindings",
                bindings.len(),
                reach.len(),
                fam.layout.len() - 1
            )));
        }
        if std::mem::size_of::<P>() != fam.params.size {
            return Err(invalid(format!(
                "a {}-byte params struct where the family takes {} ({})",
                std::mem::size_of::<P>(),
                fam.params.size,
                fam.params.rust_type
            )));
        }
        if groups.contains(&0) {
            return Ok(());
        }
        for (k, (b, &r)) in bindings.iter().zip(reach).enumerate() {
            if r > b.size {
                return Err(invalid(format!(
                    "binding {} covers {} bytes but {groups:?} workgroups can touch {r}",
                    k + 1,
                    b.size
                )));
            }
        }
        if groups.iter().any(|&g| g > MAX_GROUPS) {
            return Err(Error::TooLarge {
                what: format!("dispatch of {} ({groups:?} workgroups)", kernel.label()),
                bytes: *groups.iter().max().unwrap_or(&0) as u64,
                limit: MAX_GROUPS as u64,
            });
        }
        for b in bindings {
            if b.size > self.engine.max_binding() {
                return Err(Error::TooLarge {
                    what: format!("a binding of {}", kernel.label()),
                    bytes: b.size,
                    limit: self.engine.max_binding(),
                });
            }
        }
        let pipeline = self.engine.pipeline(kernel)?;
        let align = self.engine.limits().min_uniform_buffer_offset_alignment.max(16) as usize;
        let bytes: &[u8] = bytemuck::bytes_of(params);
        let params = if bytes.is_empty() {
            None
        } else {
            let off = self.params.len().div_ceil(align) * align;
            self.params.resize(off, 0);
            self.params.extend_from_slice(bytes);
            // Uniform bindings must be a multiple of 16 bytes.
            let padded = bytes.len().div_ceil(16) * 16;
            self.params.resize(off + padded, 0);
            Some((off as u64, padded as u64))
        };
        let bindings = self.without_aliasing(fam, bindings, reach);
        self.ops.push(Pending::Dispatch {
            pipeline,
            family: fam.name,
            label: kernel.label(),
            params,
            bindings,
            groups,
        });
        Ok(())
    }

    /// `bindings` with every slot the dispatch does not touch (reach 0) that shares its buffer
    /// with another slot, one of them writable, bound to the engine's placeholder instead:
    /// WebGPU refuses a buffer at a writable slot and at another slot of the same dispatch
    /// with overlapping ranges, whether or not the kernel uses both (Dawn: "Writable storage
    /// buffer binding aliasing"). Ops fill unused slots with a buffer they already bind, which
    /// wgpu's native backends accept; this keeps them valid WebGPU.
    fn without_aliasing(&self, fam: &Family, bindings: &[Binding], reach: &[u64]) -> Vec<Binding> {
        let writable = |k: usize| fam.layout.get(k + 1) == Some(&Bind::ReadWrite);
        let aliased = |k: usize| {
            bindings
                .iter()
                .enumerate()
                .any(|(j, o)| j != k && o.buf.raw() == bindings[k].buf.raw() && (writable(j) || writable(k)))
        };
        bindings
            .iter()
            .enumerate()
            .map(|(k, b)| {
                if reach[k] == 0 && aliased(k) {
                    Binding::whole(&self.engine.unused_slot())
                } else {
                    b.clone()
                }
            })
            .collect()
    }

    /// Records a buffer-to-buffer copy (sizes in bytes, multiples of 4).
    pub(crate) fn copy(&mut self, src: Binding, dst: Binding) {
        self.ops.push(Pending::Copy { src, dst });
    }

    /// Records zeroing a range.
    pub(crate) fn clear(&mut self, dst: Binding) {
        self.ops.push(Pending::Clear { dst });
    }

    /// Registers a copy of `count` f32s from element `offset` of `buf` into a host-visible
    /// buffer, read after `submit` ([`Submitted::read_f32`]).
    pub fn readback(&mut self, buf: &Arc<GpuBuffer>, offset: usize, count: usize) -> Result<ReadbackId> {
        self.readback_range(&Binding {
            buf: buf.clone(),
            offset: (offset * 4) as u64,
            size: (count * 4) as u64,
        })
    }

    /// Registers a copy of `src` into a host-visible buffer, read after `submit`.
    pub(crate) fn readback_range(&mut self, src: &Binding) -> Result<ReadbackId> {
        let staging = self
            .engine
            .buffer(src.size.max(4), wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST)?;
        self.readbacks.push((src.clone(), staging));
        Ok(ReadbackId(self.readbacks.len() - 1))
    }

    /// Number of dispatches recorded so far.
    pub fn num_dispatches(&self) -> usize {
        self.ops.iter().filter(|o| matches!(o, Pending::Dispatch { .. })).count()
    }

    /// The labels (`family::entry`) of the dispatches recorded so far, in order.
    pub fn dispatch_labels(&self) -> Vec<&str> {
        self.ops
            .iter()
            .filter_map(|o| match o {
                Pending::Dispatch { label, .. } => Some(label.as_str()),
                _ => None,
            })
            .collect()
    }

    /// Encodes everything into one command encoder and submits it once.
    pub fn submit(self) -> Result<Submitted> {
        let engine = self.engine.clone();
        let arena_lock = engine
            .inner
            .params_arena
            .buf
            .lock()
            .map_err(|_| Error::Poisoned(format!("{}: the parameter arena", self.label)))?;
        let mut arena_slot = arena_lock;
        let arena = if self.params.is_empty() {
            None
        } else {
            let need = self.params.len() as u64;
            let fits = arena_slot.as_ref().map(|a| a.size() >= need).unwrap_or(false);
            if !fits {
                // Sized for any step of a training loop from the start (1024 dispatches), and
                // grown geometrically past that: every cached bind group names this buffer, so
                // a replaced arena would make every step configuration miss once more.
                let size = need.next_power_of_two().max(256 * 1024);
                *arena_slot =
                    Some(engine.buffer(size, wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST)?);
            }
            let a = arena_slot.as_ref().cloned();
            if let Some(a) = &a {
                engine.write(a, 0, &self.params)?;
            }
            a
        };
        let n_dispatch = self.num_dispatches();
        let timing = if self.profile && n_dispatch > 0 {
            let qs = engine.scoped("create query set", || {
                engine.device().create_query_set(&wgpu::QuerySetDescriptor {
                    label: Some("tgraph timestamps"),
                    ty: wgpu::QueryType::Timestamp,
                    count: (2 * n_dispatch) as u32,
                })
            })?;
            let resolve = engine.buffer(
                (16 * n_dispatch) as u64,
                wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
            )?;
            let staging = engine.buffer(
                (16 * n_dispatch) as u64,
                wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            )?;
            Some((qs, resolve, staging))
        } else {
            None
        };

        let label = self.label;
        let ops = self.ops;
        let readbacks = self.readbacks;
        let mut labels = Vec::new();
        let mut bind_groups = engine.inner.bind_groups.lock();
        engine.scoped(label, || {
            let device = engine.device();
            let mut enc =
                device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some(label) });
            let mut i = 0;
            let mut q = 0u32;
            while i < ops.len() {
                match &ops[i] {
                    Pending::Copy { src, dst } => {
                        enc.copy_buffer_to_buffer(
                            src.buf.raw(),
                            src.offset,
                            dst.buf.raw(),
                            dst.offset,
                            src.size,
                        );
                        i += 1;
                    }
                    Pending::Clear { dst } => {
                        enc.clear_buffer(dst.buf.raw(), dst.offset, Some(dst.size));
                        i += 1;
                    }
                    Pending::Dispatch { .. } => {
                        // A run of dispatches shares one pass unless each is timed on its own.
                        let mut j = i;
                        while j < ops.len() && matches!(ops[j], Pending::Dispatch { .. }) {
                            j += 1;
                            if timing.is_some() {
                                break;
                            }
                        }
                        let tw = timing.as_ref().map(|(qs, _, _)| wgpu::ComputePassTimestampWrites {
                            query_set: qs,
                            beginning_of_pass_write_index: Some(q),
                            end_of_pass_write_index: Some(q + 1),
                        });
                        let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                            label: Some(label),
                            timestamp_writes: tw,
                        });
                        for op in &ops[i..j] {
                            if let Pending::Dispatch { pipeline, family, label, params, bindings, groups } =
                                op
                            {
                                let uniform = match (params, &arena) {
                                    (Some((off, size)), Some(a)) => Some((a.raw(), *off, *size)),
                                    _ => None,
                                };
                                let bg = bind_groups.get_or_create(
                                    device,
                                    &pipeline.bind_group_layout,
                                    family,
                                    label,
                                    uniform,
                                    bindings,
                                );
                                pass.set_pipeline(&pipeline.pipeline);
                                pass.set_bind_group(0, &bg, &[]);
                                pass.dispatch_workgroups(groups[0], groups[1], groups[2]);
                                labels.push(label.clone());
                            }
                        }
                        drop(pass);
                        if timing.is_some() {
                            q += 2;
                        }
                        i = j;
                    }
                }
            }
            for (src, staging) in &readbacks {
                enc.copy_buffer_to_buffer(src.buf.raw(), src.offset, staging.raw(), 0, src.size);
            }
            if let Some((qs, resolve, staging)) = &timing {
                enc.resolve_query_set(qs, 0..q, resolve.raw(), 0);
                enc.copy_buffer_to_buffer(resolve.raw(), 0, staging.raw(), 0, (8 * q) as u64);
            }
            engine.queue().submit(Some(enc.finish()));
        })?;
        drop(bind_groups);
        engine.inner.pool.count_submission();
        drop(arena_slot);
        Ok(Submitted {
            engine,
            sizes: readbacks.iter().map(|(b, _)| b.size).collect(),
            staging: readbacks.into_iter().map(|(_, s)| s).collect(),
            timings: timing.map(|(_, _, staging)| (staging, labels)),
        })
    }
}

// The blocking forms: native only, each a wrapper over its future.
#[cfg(not(target_arch = "wasm32"))]
impl Submitted {
    /// Waits for the submission and returns a registered readback as f32s.
    pub fn read_f32(&self, id: ReadbackId) -> Result<Vec<f32>> {
        block_on(self.read_f32_async(id))
    }

    /// GPU time of each dispatch (profiled submissions on adapters with timestamps).
    pub fn timings(&self) -> Result<Option<Vec<DispatchTime>>> {
        block_on(self.timings_async())
    }
}

impl Submitted {
    /// A registered readback as f32s, once the GPU has finished the submission.
    pub async fn read_f32_async(&self, id: ReadbackId) -> Result<Vec<f32>> {
        let bytes = self.read_bytes(id.0).await?;
        Ok(bytemuck::pod_collect_to_vec(&bytes))
    }

    async fn read_bytes(&self, k: usize) -> Result<Vec<u8>> {
        let staging = self
            .staging
            .get(k)
            .ok_or_else(|| Error::Readback(format!("no readback #{k} in this submission")))?;
        map_read(&self.engine, staging, self.sizes[k]).await
    }

    /// Blocks until the GPU has finished this submission (natively; in a browser awaiting a
    /// readback is what waits).
    pub fn wait(&self) -> Result<()> {
        self.engine.wait()
    }

    /// [`Submitted::timings`] as a future.
    pub async fn timings_async(&self) -> Result<Option<Vec<DispatchTime>>> {
        let Some((staging, labels)) = &self.timings else {
            return Ok(None);
        };
        let bytes = map_read(&self.engine, staging, (16 * labels.len()) as u64).await?;
        let ticks: Vec<u64> = bytemuck::pod_collect_to_vec(&bytes);
        let period = self.engine.queue().get_timestamp_period() as f64;
        Ok(Some(
            labels
                .iter()
                .enumerate()
                .map(|(k, l)| DispatchTime {
                    label: l.clone(),
                    ms: ticks[2 * k + 1].saturating_sub(ticks[2 * k]) as f64 * period * 1e-6,
                })
                .collect(),
        ))
    }
}

/// Maps `staging` and copies its first `size` bytes out. The one place the engine waits for
/// the GPU: `Engine::wait` polls the device natively (the callback has run when it returns)
/// and is a no-op in a browser, where the callback runs once the page's code yields.
async fn map_read(engine: &Engine, staging: &GpuBuffer, size: u64) -> Result<Vec<u8>> {
    let size = size.max(4);
    let slice = staging.raw().slice(0..size);
    let (tx, rx) = oneshot();
    engine.scoped("map readback", || {
        slice.map_async(wgpu::MapMode::Read, move |r| tx.send(r));
    })?;
    engine.wait()?;
    rx.await
        .ok_or_else(|| Error::Readback("map callback never ran".into()))?
        .map_err(|e| Error::Readback(e.to_string()))?;
    engine.check_alive()?;
    let out = {
        let view = slice.get_mapped_range().map_err(|e| Error::Readback(e.to_string()))?;
        view.to_vec()
    };
    staging.raw().unmap();
    Ok(out)
}
