//! The T-Graph head as an autodiff op of a Burn model, on Burn's own wgpu device.
//!
//! A Burn model produces the per-camera features `[N, D]`; [`TGraphLoss::forward`] hands them to
//! tgraph's step on the same wgpu device and queue (no copy through the host) and returns
//! `λ · L_T-Graph` as a Burn tensor `[1]`. Its backward is a Burn autodiff op: it hands
//! `dL/dfeatures`, computed by that same step, back to Burn's graph. The head's own AdamW update
//! happens in the step, as in [`tgraph::TGraphHead::step`].
//!
//! ```no_run
//! use burn::tensor::{Distribution, Tensor};
//! use tgraph::{BatchLayout, HeadConfig, Repr};
//! use tgraph_burn::{SharedDevice, TGraphLoss};
//!
//! # fn main() -> Result<(), tgraph_burn::Error> {
//! let shared = SharedDevice::open()?; // one wgpu device: registered with Burn, wrapped by tgraph
//! let device = shared.burn_device().autodiff();
//! let tgraph = TGraphLoss::new(&shared, HeadConfig::new(32, 64, 32, Repr::PairT))?;
//! let layout = BatchLayout::uniform(2, 4)?;
//! let features = Tensor::<2>::random([8, 32], Distribution::Default, &device).require_grad();
//! let rows = 2 * 2 * 6; // pair-t: two rows per pair, 6 pairs per sequence of 4
//! let (targets, mask) = (vec![0.1f32; 3 * rows], vec![1.0f32; rows]);
//! let loss = tgraph.forward(features.clone(), &layout, &targets, &mask)?;
//! let grads = loss.backward();
//! let d_features = features.grad(&grads); // λ · dL/dfeatures, a Burn tensor on the device
//! # let _ = d_features;
//! # Ok(())
//! # }
//! ```
//!
//! The ordering rule: Burn records its work lazily and submits it when it flushes; tgraph
//! submits on the same queue. Before tgraph's step, every piece of Burn work recorded so far
//! is flushed (so the features are written before the step reads them); the buffers tgraph
//! reads or writes stay claimed in Burn's allocator until tgraph's submission is queued; the
//! loss and the gradient are copied on the GPU into tensors Burn allocated, in a submission
//! queued before any later Burn work. See docs/burn.md.
use std::sync::{Arc, Mutex, MutexGuard};

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::tensor::FloatTensor;
use burn::backend::TensorMetadata;
use burn::backend::{backend_extension, Autodiff, Cube, Dispatch};
use burn::tensor::{DType, Device, FloatDType, Shape, Tensor};
use burn_cubecl::kernel::into_contiguous;
use burn_cubecl::tensor::CubeTensor;
use cubecl::wgpu::{AutoCompiler, AutoGraphicsApi, RuntimeOptions, WgpuDevice, WgpuServer, WgpuSetup};

pub mod reference;

pub use tgraph;
use tgraph::{BatchLayout, Engine, FeatureGrad, Features, HeadConfig, StepOptions, TGraphHead};

/// What can go wrong.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Tgraph(#[from] tgraph::Error),
    /// Burn's runtime (cubecl) refused something: registering the device, reaching a buffer.
    #[error("burn: {0}")]
    Burn(String),
    #[error("{0}")]
    InvalidInput(String),
}

pub type Result<T> = std::result::Result<T, Error>;

/// The server type of Burn's wgpu runtime, through which a tensor's buffer is reached.
type Server = WgpuServer<AutoCompiler>;

/// One wgpu device and queue, known to Burn (a registered `WgpuDevice`) and to tgraph (an
/// [`Engine`] on the same handles).
#[derive(Clone, Debug)]
pub struct SharedDevice {
    engine: Engine,
    wgpu_device: WgpuDevice,
}

impl SharedDevice {
    /// tgraph's side opens the device: the adapter tgraph's engine would open
    /// ([`tgraph::gpu::AdapterChoice::from_env`]: `WGPU_ADAPTER_NAME`, a substring of its name or
    /// `name (backend)` label, else the best one), with the adapter's features and limits — what Burn's wgpu runtime
    /// asks for when it opens a device itself. Burn then registers the device
    /// (`init_device`), and tgraph wraps it (`Engine::from_device`).
    pub fn open() -> Result<SharedDevice> {
        let (instance, adapter) = tgraph::gpu::select_adapter(&tgraph::gpu::AdapterChoice::from_env())?;
        let info = adapter.get_info();
        let desc = wgpu::DeviceDescriptor {
            label: Some("tgraph-burn"),
            // Not MAPPABLE_PRIMARY_BUFFERS, nor the experimental features, which wgpu refuses
            // unless a device opts into them (Mesa 25's lavapipe offers mesh shaders and ray
            // queries).
            required_features: adapter.features().difference(
                wgpu::Features::MAPPABLE_PRIMARY_BUFFERS | wgpu::Features::all_experimental_mask(),
            ),
            required_limits: adapter.limits(),
            memory_hints: wgpu::MemoryHints::MemoryUsage,
            ..Default::default()
        };
        let (device, queue) = pollster::block_on(adapter.request_device(&desc))
            .map_err(|e| Error::Burn(format!("requesting a device on {}: {e}", info.name)))?;
        let setup = WgpuSetup {
            instance,
            adapter,
            device: device.clone(),
            queue: queue.clone(),
            backend: info.backend,
        };
        let wgpu_device = cubecl::wgpu::try_init_device(setup, RuntimeOptions::default())
            .map_err(|e| Error::Burn(format!("registering the device with Burn: {e}")))?;
        Ok(SharedDevice { engine: Engine::from_device(device, queue)?, wgpu_device })
    }

    /// Burn's side opens the device (its own adapter choice for `device`, e.g.
    /// `WgpuDevice::default()`), and tgraph wraps Burn's device and queue. `device` must not
    /// have been used by Burn yet (its runtime is initialised here).
    pub fn from_burn(device: &WgpuDevice) -> Result<SharedDevice> {
        let setup = cubecl::wgpu::try_init_setup::<AutoGraphicsApi>(device, RuntimeOptions::default())
            .map_err(|e| Error::Burn(format!("opening Burn's wgpu device: {e}")))?;
        Ok(SharedDevice {
            engine: Engine::from_device(setup.device, setup.queue)?,
            wgpu_device: device.clone(),
        })
    }

    /// tgraph's engine on the shared device.
    pub fn engine(&self) -> &Engine {
        &self.engine
    }

    /// Burn's handle of the shared device (without autodiff: call `.autodiff()` to train).
    pub fn burn_device(&self) -> Device {
        Device::from(self.wgpu_device.clone())
    }

    /// The cubecl device id Burn knows the shared device by.
    pub fn wgpu_device(&self) -> &WgpuDevice {
        &self.wgpu_device
    }
}

/// The T-Graph head as a loss term of a Burn model.
///
/// Each [`forward`](Self::forward) is one training step of the head (forward, backward, its
/// AdamW update: one tgraph submission). The returned tensor is `λ · L_T-Graph`
/// (λ = `HeadConfig::loss_weight`), so `L_full = L_ori + forward(..)`; its backward hands
/// `λ · dL/dfeatures` (times the incoming gradient) to Burn's graph.
#[derive(Clone)]
pub struct TGraphLoss {
    state: Arc<Mutex<HeadState>>,
}

struct HeadState {
    head: TGraphHead,
}

impl std::fmt::Debug for TGraphLoss {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TGraphLoss").finish_non_exhaustive()
    }
}

impl TGraphLoss {
    /// A fresh head (initialised from `config.seed`) on the shared device.
    pub fn new(shared: &SharedDevice, config: HeadConfig) -> Result<TGraphLoss> {
        Ok(Self::from_head(TGraphHead::new(shared.engine(), config)?))
    }

    /// Wraps an existing head (e.g. one loaded from a checkpoint). Its engine must be on the
    /// device Burn's features live on.
    pub fn from_head(head: TGraphHead) -> TGraphLoss {
        TGraphLoss { state: Arc::new(Mutex::new(HeadState { head })) }
    }

    /// Runs `f` on the head (parameters, checkpoints, AdamW settings).
    pub fn with_head<R>(&self, f: impl FnOnce(&mut TGraphHead) -> R) -> Result<R> {
        Ok(f(&mut self.lock()?.head))
    }

    fn lock(&self) -> Result<MutexGuard<'_, HeadState>> {
        self.state.lock().map_err(|_| Error::InvalidInput("the head's lock was poisoned by a panic".into()))
    }

    /// `λ · L_T-Graph` of `features` (`[N, D]`, f32, on the shared device) for the batch
    /// `layout`, with `targets` `[R, 3]` and `mask` `[R]` in the row order of docs/spec.md §2
    /// (`tgraph::geometry::targets::build_targets` builds them from poses). One training step
    /// of the head. With an autodiff device and features that require a gradient, the step
    /// also computes dL/dfeatures for the backward pass; otherwise it skips it.
    pub fn forward(
        &self,
        features: Tensor<2>,
        layout: &BatchLayout,
        targets: &[f32],
        mask: &[f32],
    ) -> Result<Tensor<1>> {
        let d = self.lock()?.head.config().feature_dim;
        let [n, fd] = features.dims();
        if n != layout.num_cameras() || fd != d {
            return Err(Error::InvalidInput(format!(
                "features are [{n}, {fd}], the layout and the head want [{}, {d}]",
                layout.num_cameras()
            )));
        }
        if features.dtype() != DType::F32 {
            return Err(Error::InvalidInput(format!("features must be f32, not {:?}", features.dtype())));
        }
        let call = StepCall(Arc::new(CallInner {
            state: self.state.clone(),
            layout: layout.clone(),
            targets: targets.to_vec(),
            mask: mask.to_vec(),
            error: Mutex::new(None),
        }));
        let out = Dispatch::tgraph_step(features.into_dispatch(), call.clone());
        if let Some(e) = call.0.error.lock().ok().and_then(|mut e| e.take()) {
            return Err(e);
        }
        Ok(Tensor::from_dispatch(out))
    }
}

/// The inputs of one step besides the features, handed through Burn's dispatch to the op.
#[derive(Clone)]
pub struct StepCall(Arc<CallInner>);

struct CallInner {
    state: Arc<Mutex<HeadState>>,
    layout: BatchLayout,
    targets: Vec<f32>,
    mask: Vec<f32>,
    /// Set when the step failed (the op then returns zeros; `forward` returns the error).
    error: Mutex<Option<Error>>,
}

impl std::fmt::Debug for StepCall {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StepCall").field("cameras", &self.0.layout.num_cameras()).finish_non_exhaustive()
    }
}

/// The Burn backend operation behind [`TGraphLoss::forward`].
#[backend_extension(Autodiff, Cube)]
pub trait TGraphOps: burn::backend::Backend {
    /// `λ · L_T-Graph` `[1]` of `features` `[N, D]`: one training step of the head.
    fn tgraph_step(features: FloatTensor<Self>, call: StepCall) -> FloatTensor<Self>;
}

impl TGraphOps for Cube {
    fn tgraph_step(features: FloatTensor<Self>, call: StepCall) -> FloatTensor<Self> {
        run_step(features, &call, false).0
    }
}

/// The backward of the step: the incoming gradient `[1]` times the `λ · dL/dfeatures` the step
/// left in the state.
#[derive(Debug)]
struct TGraphBackward;

impl Backward<Cube, 1> for TGraphBackward {
    type State = CubeTensor;

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let grad_out = grads.consume::<Cube>(&ops.node);
        let [parent] = ops.parents;
        if let Some(node) = parent {
            let scale = <Cube as burn::backend::ops::FloatTensorOps<Cube>>::float_reshape(
                grad_out,
                Shape::new([1, 1]),
            );
            let df = <Cube as burn::backend::ops::FloatTensorOps<Cube>>::float_mul(ops.state, scale);
            grads.register::<Cube>(node.id, df);
        }
    }
}

impl<C: CheckpointStrategy> TGraphOps for Autodiff<Cube, C> {
    fn tgraph_step(features: FloatTensor<Self>, call: StepCall) -> FloatTensor<Self> {
        // Compute-bound: the state (the gradient) is kept, never recomputed — running the step
        // again would apply the head's update twice.
        match TGraphBackward.prepare::<C>([features.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let x = features.into_primitive();
                let shape = x.shape();
                let (loss, grad) = run_step(x, &call, true);
                let grad = grad.unwrap_or_else(|| zeros(&loss, shape));
                prep.finish(grad, loss)
            }
            OpsKind::UnTracked(prep) => prep.finish(run_step(features.into_primitive(), &call, false).0),
        }
    }
}

fn zeros(like: &CubeTensor, shape: Shape) -> CubeTensor {
    <Cube as burn::backend::ops::FloatTensorOps<Cube>>::float_zeros(shape, &like.device, FloatDType::F32)
}

/// Runs the step; on failure records the error in `call` and returns zeros of the right shapes.
fn run_step(features: CubeTensor, call: &StepCall, want_grad: bool) -> (CubeTensor, Option<CubeTensor>) {
    let shape = features.shape();
    let like = features.clone();
    match try_run_step(features, call, want_grad) {
        Ok(out) => out,
        Err(e) => {
            if let Ok(mut slot) = call.0.error.lock() {
                slot.get_or_insert(e);
            }
            (zeros(&like, Shape::new([1])), want_grad.then(|| zeros(&like, shape)))
        }
    }
}

fn burn_err(what: &str) -> impl Fn(cubecl::server::ServerError) -> Error + '_ {
    move |e| Error::Burn(format!("{what}: {e}"))
}

fn try_run_step(
    features: CubeTensor,
    call: &StepCall,
    want_grad: bool,
) -> Result<(CubeTensor, Option<CubeTensor>)> {
    let inner = &call.0;
    let mut state = inner
        .state
        .lock()
        .map_err(|_| Error::InvalidInput("the head's lock was poisoned by a panic".into()))?;
    let head = &mut state.head;
    let (n, d) = (inner.layout.num_cameras(), head.config().feature_dim);
    let lambda = head.config().loss_weight;
    let features = into_contiguous(features);
    let client = features.client.clone();
    // The features' buffer and offset inside Burn's allocator; holding `resource` keeps the
    // allocation claimed (never freed, reused or moved) until tgraph's submission is queued.
    let resource =
        client.get_resource::<Server>(features.handle.clone()).map_err(burn_err("reaching the features"))?;
    // The ordering rule: every Burn command recorded so far (the features' producers among
    // them) is submitted before tgraph's step.
    client.flush().map_err(burn_err("flushing Burn's work"))?;
    let opts = StepOptions {
        read_loss: false,
        feature_grad: if want_grad { FeatureGrad::Device } else { FeatureGrad::None },
        check_finite: false,
    };
    let r = resource.resource();
    let out = head.step(
        &inner.layout,
        Features::Device { buffer: &r.buffer, offset: r.offset },
        &inner.targets,
        &inner.mask,
        &opts,
    )?;
    drop(resource);
    let loss_src =
        head.last_loss_tensor().ok_or_else(|| Error::InvalidInput("the step left no loss".into()))?;

    // The results go into tensors Burn allocates (zero-filled by Burn, so its allocator
    // counts them as written), copied on the GPU in one submission after tgraph's step.
    let loss = zeros(&features, Shape::new([1]));
    let grad = want_grad.then(|| zeros(&features, Shape::new([n, d])));
    let loss_dst =
        client.get_resource::<Server>(loss.handle.clone()).map_err(burn_err("reaching the loss"))?;
    let grad_dst = match &grad {
        Some(g) => {
            Some(client.get_resource::<Server>(g.handle.clone()).map_err(burn_err("reaching the gradient"))?)
        }
        None => None,
    };
    client.flush().map_err(burn_err("flushing Burn's work"))?;
    let engine = head.engine();
    let device = engine.device();
    let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
    let mut enc =
        device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("tgraph-burn results") });
    let dst = loss_dst.resource();
    enc.copy_buffer_to_buffer(loss_src.raw_buffer(), 0, &dst.buffer, dst.offset, 4);
    if let (Some(dst), Some(src)) = (&grad_dst, &out.grad_tensor) {
        let dst = dst.resource();
        enc.copy_buffer_to_buffer(src.raw_buffer(), 0, &dst.buffer, dst.offset, (n * d * 4) as u64);
    }
    engine.queue().submit([enc.finish()]);
    if let Some(e) = pollster::block_on(scope.pop()) {
        return Err(Error::Burn(format!("copying the step's results into Burn's tensors: {e}")));
    }
    drop((loss_dst, grad_dst));
    let loss = if lambda == 1.0 {
        loss
    } else {
        <Cube as burn::backend::ops::FloatTensorOps<Cube>>::float_mul_scalar(loss, (lambda as f32).into())
    };
    Ok((loss, grad))
}
