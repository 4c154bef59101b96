//! The T-Graph head (docs/spec.md §3): a shared 6-layer MLP on pairs of camera features regressing
//! pairwise translations, trained with the L1 loss of docs/spec.md §4 and AdamW (docs/spec.md §5).
//!
//! ```text
//! e = embed(x)                     # Linear(2D, H1), x = [f_a ; f_b]  (factorised by default)
//! h = L2(lrelu(L1(lrelu(e))))      # block1
//! h = h + L4(lrelu(L3(lrelu(h))))  # block2 (residual)
//! y = L5(lrelu(h))                 # decode: Linear(H2, 3)
//! ```
use crate::batch::{BatchLayout, Repr};
use crate::error::{Error, Phase, Result};
#[cfg(not(target_arch = "wasm32"))]
use crate::gpu::wait::block_on;
use crate::gpu::{Commands, Engine};
use crate::grad_out::GradOut;
use crate::layout_cache::LayoutCache;
use crate::ops::activation;
use crate::ops::adamw::AdamWConfig;
use crate::ops::l1_loss::LossRows;
use crate::ops::pair_gather::{PairIndex, PairMode};
use crate::params::{linear_tensors, NamedTensor, ParamSet};
use crate::tape::{LossSpec, Tape, Var};
use crate::tensor::Tensor;
use rand::SeedableRng;
use schedule::FusedHead;
use std::sync::Arc;

mod loss_scales;
pub(crate) mod schedule;

pub use loss_scales::{tgraph_scales, Reduction};

/// The official module names, in order (a checkpoint must load into the PyTorch module).
pub const LAYER_NAMES: [&str; 6] =
    ["embed_feature", "block1.1", "block1.3", "block2.1", "block2.3", "decode.1"];

/// Everything that defines a head and its training.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct HeadConfig {
    /// Per-camera feature dim D (official 2096 = 2048 ResNet-50 + 48 crop encoding).
    pub feature_dim: usize,
    /// H1 (official 1024).
    pub hidden1: usize,
    /// H2 (official 512).
    pub hidden2: usize,
    /// Relative-t or pair-t.
    pub repr: Repr,
    /// How the loss reduces over sequences (`mean`, the official code's; `sum`, the paper's).
    pub reduction: Reduction,
    /// λ in `L_full = L_ori + λ·L_T-Graph`: scales the gradients the head produces.
    pub loss_weight: f64,
    /// The leaky ReLU's negative slope (0.01).
    pub negative_slope: f64,
    /// The head's AdamW (PyTorch's defaults).
    pub adamw: AdamWConfig,
    /// Seed of the PyTorch-style uniform initialisation.
    pub seed: u64,
    /// Compute the first layer per camera and gather (docs/spec.md §3); `false` builds the 2P pair
    /// rows explicitly (the naive path, for checks and benchmarks). Results agree.
    pub factorized: bool,
}

impl HeadConfig {
    /// The official sizes (D = 2096, H1 = 1024, H2 = 512) and defaults.
    pub fn official(repr: Repr) -> Self {
        Self::new(2096, 1024, 512, repr)
    }

    /// A head of feature dim `feature_dim` and widths `hidden1` / `hidden2`, the rest at the official values.
    pub fn new(feature_dim: usize, hidden1: usize, hidden2: usize, repr: Repr) -> Self {
        HeadConfig {
            feature_dim,
            hidden1,
            hidden2,
            repr,
            reduction: Reduction::Mean,
            loss_weight: 1.0,
            negative_slope: 0.01,
            adamw: AdamWConfig::default(),
            seed: 0,
            factorized: true,
        }
    }

    /// Checks the sizes and settings: non-zero sizes, finite hyper-parameters, AdamW betas in [0, 1).
    pub fn validate(&self) -> Result<()> {
        if self.feature_dim == 0 || self.hidden1 == 0 || self.hidden2 == 0 {
            return Err(Error::InvalidInput(format!(
                "head sizes must be positive (D = {}, H1 = {}, H2 = {})",
                self.feature_dim, self.hidden1, self.hidden2
            )));
        }
        let finite = [
            self.loss_weight,
            self.negative_slope,
            self.adamw.lr,
            self.adamw.beta1,
            self.adamw.beta2,
            self.adamw.eps,
            self.adamw.weight_decay,
        ];
        if finite.iter().any(|v| !v.is_finite()) {
            return Err(Error::InvalidInput(format!("non-finite hyper-parameter in {self:?}")));
        }
        if !(0.0..1.0).contains(&self.adamw.beta1) || !(0.0..1.0).contains(&self.adamw.beta2) {
            return Err(Error::InvalidInput("AdamW betas must lie in [0, 1)".into()));
        }
        Ok(())
    }

    /// `(name, inp, out)` of the six linear layers.
    pub fn layers(&self) -> [(&'static str, usize, usize); 6] {
        layer_sizes(self.feature_dim, self.hidden1, self.hidden2)
    }

    /// Parameter count (6 394 883 at the official sizes).
    pub fn num_params(&self) -> usize {
        self.layers().iter().map(|(_, i, o)| i * o + o).sum()
    }

    /// Useful FLOPs of one training step over `cameras` cameras and `rows` pair rows:
    /// 2·M·N·K for each matmul of forward, dX and dW (the bench's and the page's step rows).
    pub fn step_flops(&self, cameras: usize, rows: usize) -> f64 {
        let (d, h1, h2) = (self.feature_dim as f64, self.hidden1 as f64, self.hidden2 as f64);
        let (c, r) = (cameras as f64, rows as f64);
        let rest = 6.0 * r * (h1 * h1 + h1 * h2 + 2.0 * h2 * h2 + 3.0 * h2);
        let first = if self.factorized { 12.0 * c * d * h1 } else { 6.0 * r * 2.0 * d * h1 };
        first + rest
    }
}

/// `(name, inp, out)` of the six linear layers of a head with sizes D, H1, H2: the same for
/// both representations, so the shapes of a state_dict say nothing about which one it is.
pub fn layer_sizes(d: usize, h1: usize, h2: usize) -> [(&'static str, usize, usize); 6] {
    [
        (LAYER_NAMES[0], 2 * d, h1),
        (LAYER_NAMES[1], h1, h1),
        (LAYER_NAMES[2], h1, h2),
        (LAYER_NAMES[3], h2, h2),
        (LAYER_NAMES[4], h2, h2),
        (LAYER_NAMES[5], h2, 3),
    ]
}

/// Features of a batch: a host matrix or a buffer on the engine's device (`[N, D]` f32).
#[derive(Clone, Copy)]
pub enum Features<'a> {
    /// `[N, D]` row-major f32 on the host.
    Host(&'a [f32]),
    /// `[N, D]` f32 at byte `offset` of a buffer on the engine's device (a host model's
    /// tensor, possibly a sub-allocation of a larger buffer). The offset must be a multiple
    /// of 4 and the buffer needs `BufferUsages::COPY_SRC`: the call first copies the `N × D`
    /// features into a pooled buffer of its own, in the same submission, on the GPU
    /// (per-camera data only; the pair rows, which dominate a step, are never copied). So
    /// tgraph binds, and keeps, none of the host's buffers: its cached bind groups still hit
    /// when the host hands a new buffer every step, and hold nothing of the host's.
    Device {
        /// The buffer.
        buffer: &'a wgpu::Buffer,
        /// Where the features start, in bytes.
        offset: u64,
    },
}

impl<'a> Features<'a> {
    /// The features at the start of a host buffer.
    pub fn device(buffer: &'a wgpu::Buffer) -> Self {
        Features::Device { buffer, offset: 0 }
    }
}

/// The features of a call as the step records them: a tensor, and for a sub-range of a
/// host buffer the copy that fills it.
struct FeatureInput {
    tensor: Tensor,
    copy_from: Option<crate::gpu::commands::Binding>,
}

impl FeatureInput {
    /// The tensor, after recording the copy of a sub-range into it on the first call (later
    /// calls record into later submissions, which see the copy done).
    fn record(&mut self, cmds: &mut Commands) -> Tensor {
        if let Some(src) = self.copy_from.take() {
            cmds.copy(src, self.tensor.exact_binding());
        }
        self.tensor.clone()
    }
}

/// How a head records its steps: not part of the model (a checkpoint does not carry it, and
/// every choice trains the same head: bitwise, but for the fused decode + loss's summation
/// order). The head's own option, set when it is made or later.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct HeadOptions {
    /// The element-wise passes fused into the kernels around them (see
    /// [`TGraphHead::set_fused`]); default on.
    pub fused: bool,
    /// With `fused`, the decode layer and the loss in one op (see
    /// [`TGraphHead::set_fused_decode`]); default on.
    pub fused_decode: bool,
}

impl Default for HeadOptions {
    fn default() -> Self {
        HeadOptions { fused: true, fused_decode: true }
    }
}

/// The environment variables [`HeadOptions::with_vars`] maps.
pub const HEAD_VARS: [&str; 1] = ["TGRAPH_FUSED"];

impl HeadOptions {
    /// These options with the settings named by variables (the CLI, the Python package and the
    /// tests pass `|k| std::env::var(k).ok()`; the library itself reads no environment):
    /// `TGRAPH_FUSED=0|1`. Unset or empty leaves the option as it is; any other value is an
    /// error naming the variable.
    pub fn with_vars(mut self, var: impl Fn(&str) -> Option<String>) -> Result<Self> {
        if let Some(v) = var("TGRAPH_FUSED").filter(|v| !v.trim().is_empty()) {
            self.fused = match v.trim() {
                "0" => false,
                "1" => true,
                other => {
                    return Err(Error::InvalidInput(format!("TGRAPH_FUSED: {other:?}: expected 0 or 1")))
                }
            };
        }
        Ok(self)
    }
}

/// Where dL/dfeatures should go.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum FeatureGrad {
    /// Not needed (the features are not trained).
    #[default]
    None,
    /// Read back into `StepOutput::grad_features`.
    Host,
    /// Left on the GPU in `StepOutput::grad_tensor`, for the host to consume without a copy.
    Device,
}

/// Per-call options of [`TGraphHead::step`].
#[derive(Clone, Copy, Debug, Default)]
pub struct StepOptions {
    /// Read the loss back (a readback waits for the GPU; do it every N steps).
    pub read_loss: bool,
    /// Where dL/dfeatures goes (host, device, or not computed).
    pub feature_grad: FeatureGrad,
    /// Wait for the step and fail if its gradients were not finite, naming the first op
    /// that produced a non-finite value. Parameters are protected either way: the GPU skips
    /// an AdamW step whose gradients are not finite.
    pub check_finite: bool,
}

/// What a step returns.
#[derive(Debug, Default)]
pub struct StepOutput {
    /// `L_T-Graph` before this step's update (unweighted by λ), if asked for.
    pub loss: Option<f32>,
    /// dL/dfeatures `[N, D]` (λ included), with `FeatureGrad::Host`.
    pub grad_features: Option<Vec<f32>>,
    /// dL/dfeatures on the GPU, with `FeatureGrad::Device`.
    pub grad_tensor: Option<Tensor>,
}

/// The GPU-side index of a batch layout, built once per distinct layout and reused.
pub(crate) struct LayoutEntry {
    pub ix: Arc<PairIndex>,
    pub scale: Tensor,
}

/// The T-Graph head: parameters, AdamW state and the per-layout caches.
pub struct TGraphHead {
    engine: Engine,
    config: HeadConfig,
    params: ParamSet,
    layouts: LayoutCache<LayoutEntry>,
    /// The most recent step's loss `[1]`, copied there by the step: a buffer of the head's
    /// own, outside the pool, so no pooled buffer is held from one step to the next (which
    /// would change the buffers, and so the bind groups, the next step gets).
    loss_out: Tensor,
    /// Whether a step has written `loss_out`.
    stepped: bool,
    /// How steps are recorded (fusion).
    options: HeadOptions,
}

impl std::fmt::Debug for TGraphHead {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TGraphHead").field("config", &self.config).finish()
    }
}

impl TGraphHead {
    /// A freshly initialised head (PyTorch `nn.Linear` init, seeded by `config.seed`),
    /// recording fused steps ([`HeadOptions::default`]).
    pub fn new(engine: &Engine, config: HeadConfig) -> Result<TGraphHead> {
        Self::with_options(engine, config, HeadOptions::default())
    }

    /// [`TGraphHead::new`] recording its steps as `options` says.
    pub fn with_options(engine: &Engine, config: HeadConfig, options: HeadOptions) -> Result<TGraphHead> {
        config.validate()?;
        let mut params = ParamSet::zeros(engine, &linear_tensors(&config.layers()))?;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(config.seed);
        params.init_linear_uniform(&mut rng)?;
        Ok(TGraphHead {
            engine: engine.clone(),
            config,
            params,
            layouts: LayoutCache::default(),
            loss_out: Tensor::from_host_kept(engine, &[0.0], 1, 1)?,
            stepped: false,
            options,
        })
    }

    /// The head's configuration.
    pub fn config(&self) -> &HeadConfig {
        &self.config
    }
    /// The engine it runs on.
    pub fn engine(&self) -> &Engine {
        &self.engine
    }
    /// Its parameters (official names), gradients and AdamW state.
    pub fn params(&self) -> &ParamSet {
        &self.params
    }
    /// Its parameters, to set or load values.
    pub fn params_mut(&mut self) -> &mut ParamSet {
        &mut self.params
    }
    /// Switches between the factorised and the naive first layer (same parameters).
    pub fn set_factorized(&mut self, on: bool) {
        self.config.factorized = on;
    }
    /// Fuses the element-wise passes into the kernels around them — each leaky ReLU that
    /// follows a dense layer or the factorised embedding (forward epilogue, derivative in the
    /// next layer's dX), the residual add with the activation after it (block2.3's
    /// epilogue) — and the decode layer, the + e3 and the loss into one op (see
    /// [`crate::ops::decode_loss`]), or records them all as separate passes. The element-wise
    /// fusions do the same float operations in the same order (bitwise equal results); the
    /// fused decode + loss sums in another order (equal to rounding; [`TGraphHead::set_fused_decode`]
    /// turns it alone off). Fused, the step runs the explicit schedule of src/head/schedule.rs
    /// (one tape op); unfused, the plain tape ops (a negative slope, whose derivative cannot be
    /// read from the activation's sign, records those too). On by default
    /// ([`HeadOptions`]; `TGRAPH_FUSED=0` turns it off where the CLI, the Python package or
    /// the tests make heads, through [`HeadOptions::with_vars`]).
    pub fn set_fused(&mut self, on: bool) {
        self.options.fused = on;
    }
    /// Whether steps record the fused schedule (else the plain tape ops).
    pub fn fused(&self) -> bool {
        self.options.fused
    }
    /// With [`TGraphHead::set_fused`] on, whether the decode layer and the loss run as one op
    /// (the default) or as the separate passes. The other fusions repeat the unfused step's
    /// float operations exactly; this one sums in another order, so it agrees to rounding.
    pub fn set_fused_decode(&mut self, on: bool) {
        self.options.fused_decode = on;
    }
    /// How the head records its steps.
    pub fn options(&self) -> HeadOptions {
        self.options
    }
    /// Records later steps as `options` says.
    pub fn set_options(&mut self, options: HeadOptions) {
        self.options = options;
    }
    /// Changes the AdamW hyper-parameters (e.g. a learning-rate schedule).
    pub fn set_adamw(&mut self, cfg: AdamWConfig) {
        self.config.adamw = cfg;
    }

    /// Loss rows of a layout for this head's representation.
    pub fn num_rows(&self, layout: &BatchLayout) -> usize {
        layout.num_rows(self.config.repr)
    }

    pub(crate) fn layout_entry(&mut self, layout: &BatchLayout) -> Result<Arc<LayoutEntry>> {
        let (engine, cfg) = (&self.engine, &self.config);
        self.layouts.get_or_build(layout, |layout| {
            let ix = Arc::new(PairIndex::new(engine, layout, cfg.repr.into())?);
            let scale: Vec<f32> =
                tgraph_scales(layout, cfg.repr, cfg.reduction).iter().map(|&v| v as f32).collect();
            let scale = Tensor::from_host_kept(engine, &scale, scale.len(), 1)?;
            Ok(LayoutEntry { ix, scale })
        })
    }

    fn check_features(&self, layout: &BatchLayout, features: Features) -> Result<FeatureInput> {
        let (n, d) = (layout.num_cameras(), self.config.feature_dim);
        match features {
            Features::Host(x) => {
                if x.len() != n * d {
                    if d > 0 && x.len() % d == 0 {
                        return Err(Error::shape(
                            "features",
                            format!("[{n}, {d}]"),
                            format!("[{}, {d}]", x.len() / d),
                        ));
                    }
                    return Err(Error::shape(
                        "features",
                        format!("[{n}, {d}] = {} values", n * d),
                        format!("{} values (feature dim ≠ {d}?)", x.len()),
                    ));
                }
                check_finite_slice("features", x)?;
                Ok(FeatureInput { tensor: Tensor::from_host(&self.engine, x, n, d)?, copy_from: None })
            }
            Features::Device { buffer, offset } => {
                let bytes = (n * d * 4) as u64;
                if offset % wgpu::COPY_BUFFER_ALIGNMENT != 0 {
                    return Err(Error::InvalidInput(format!(
                        "features offset {offset} is not a multiple of {} bytes",
                        wgpu::COPY_BUFFER_ALIGNMENT
                    )));
                }
                if offset.checked_add(bytes).is_none_or(|end| end > buffer.size()) {
                    return Err(Error::shape(
                        format!("features at byte offset {offset} ([{n}, {d}] f32 = {bytes} bytes)"),
                        format!("a buffer of ≥ {} bytes", offset.saturating_add(bytes)),
                        format!("{} bytes", buffer.size()),
                    ));
                }
                if !buffer.usage().contains(wgpu::BufferUsages::COPY_SRC) {
                    return Err(Error::InvalidInput(
                        "features at a non-zero offset need a buffer with wgpu::BufferUsages::COPY_SRC"
                            .into(),
                    ));
                }
                let src = crate::gpu::pool::GpuBuffer::external(buffer.clone());
                let copy_from = crate::gpu::commands::Binding { buf: Arc::new(src), offset, size: bytes };
                Ok(FeatureInput { tensor: Tensor::empty(&self.engine, n, d)?, copy_from: Some(copy_from) })
            }
        }
    }

    fn check_targets(&self, layout: &BatchLayout, targets: &[f32], mask: &[f32]) -> Result<()> {
        let r = self.num_rows(layout);
        if targets.len() != 3 * r {
            return Err(Error::shape(
                format!("targets ({} rows for {})", r, self.config.repr),
                format!("[{r}, 3]"),
                format!("{} values", targets.len()),
            ));
        }
        if mask.len() != r {
            return Err(Error::shape("mask", format!("[{r}]"), mask.len()));
        }
        check_finite_slice("targets", targets)?;
        check_finite_slice("mask", mask)
    }

    /// Splits the batch's rows into chunks whose buffers each fit in one binding (and whose
    /// dispatches stay within the per-dimension workgroup limit). Per-camera buffers are not
    /// split: they must fit whole.
    pub fn plan_chunks(&self, layout: &BatchLayout) -> Result<Vec<(usize, usize)>> {
        let c = &self.config;
        let limit = self.engine.max_binding();
        let cam_cols = if c.factorized { c.feature_dim.max(2 * c.hidden1) } else { c.feature_dim };
        let cam_bytes = (layout.num_cameras() * cam_cols * 4) as u64;
        if cam_bytes > limit {
            return Err(Error::TooLarge {
                what: format!(
                    "the per-camera buffers of {} cameras ({} columns; split the batch into smaller ones)",
                    layout.num_cameras(),
                    cam_cols
                ),
                bytes: cam_bytes,
                limit,
            });
        }
        let row_cols = c.hidden1.max(c.hidden2).max(3).max(if c.factorized { 0 } else { 2 * c.feature_dim });
        let row_bytes = (row_cols * 4) as u64;
        let fit = (limit / row_bytes) as usize;
        if fit == 0 {
            return Err(Error::TooLarge {
                what: format!("one pair row ({row_cols} columns)"),
                bytes: row_bytes,
                limit,
            });
        }
        // The pair-gather kernels cover 4 rows per workgroup in y.
        let per_chunk = fit.min(4 * 65_535);
        let total = self.num_rows(layout);
        Ok((0..total).step_by(per_chunk).map(|s| (s, per_chunk.min(total - s))).collect())
    }

    /// The fused schedule over the rows of `ix` where the fusions are on (their derivatives
    /// are read from the activations' signs, so they need slope ≥ 0); None: the plain ops.
    fn schedule(&self, ix: &Arc<PairIndex>) -> Result<Option<FusedHead>> {
        let slope = self.config.negative_slope as f32;
        if !self.options.fused || slope.is_nan() || slope < 0.0 {
            return Ok(None);
        }
        Ok(Some(FusedHead {
            engine: self.engine.clone(),
            layers: FusedHead::layers(&self.params)?,
            ix: ix.clone(),
            slope,
            factorized: self.config.factorized,
        }))
    }

    /// Records the head's forward on `tape` as plain ops (the reference the fused schedule is
    /// checked against, `set_fused(false)`) for camera features `f` (`[N, D]`) and the rows
    /// of `ix`, returning the raw MLP output `[rows, 3]` (without the + e3 of pair-t).
    fn record_plain(&self, tape: &mut Tape, cmds: &mut Commands, f: Var, ix: &Arc<PairIndex>) -> Result<Var> {
        let slope = self.config.negative_slope as f32;
        let p = |k: usize| self.params.linear(LAYER_NAMES[k]);
        let e = if self.config.factorized {
            tape.pair_embed(cmds, f, &p(0)?, ix)?
        } else {
            let x = tape.pair_gather(cmds, f, ix)?;
            tape.linear(cmds, x, &p(0)?)?
        };
        let x = tape.leaky_relu(cmds, e, slope)?;
        let x = tape.linear(cmds, x, &p(1)?)?;
        let x = tape.leaky_relu(cmds, x, slope)?;
        let h = tape.linear(cmds, x, &p(2)?)?;
        let x = tape.leaky_relu(cmds, h, slope)?;
        let x = tape.linear(cmds, x, &p(3)?)?;
        let x = tape.leaky_relu(cmds, x, slope)?;
        let x = tape.linear(cmds, x, &p(4)?)?;
        let h = tape.add(cmds, h, x)?;
        let x = tape.leaky_relu(cmds, h, slope)?;
        tape.linear(cmds, x, &p(5)?)
    }

    /// The rows' predictions `[rows, 3]` and whether they include the + e3 of pair-t: the
    /// fused decode's forward (bitwise what the fused training step takes its loss of, + e3
    /// included), else the decode layer's output (without it).
    fn record_prediction(
        &self,
        tape: &mut Tape,
        cmds: &mut Commands,
        f: Var,
        ix: &Arc<PairIndex>,
    ) -> Result<(Tensor, bool)> {
        if let Some(head) = self.schedule(ix)? {
            let acts = head.head_forward(cmds, tape.value(f))?;
            return head.predict(cmds, &acts, self.z_offset(), self.options.fused_decode);
        }
        let y = self.record_plain(tape, cmds, f, ix)?;
        Ok((tape.value(y).clone(), false))
    }

    fn z_offset(&self) -> f32 {
        self.config.repr.z_offset()
    }

    /// The loss's view of the rows of `ix`: their targets and mask, uploaded, and where the
    /// loss kernels find their sequences.
    fn loss_spec(&self, ix: &PairIndex, scale: &Tensor, targets: &[f32], mask: &[f32]) -> Result<LossSpec> {
        let (a, n) = (ix.row_start, ix.rows);
        let spec = LossSpec::new(
            &LossRows::of_pairs(ix),
            Tensor::from_host(&self.engine, &targets[3 * a..3 * (a + n)], n, 3)?,
            Tensor::from_host(&self.engine, &mask[a..a + n], n, 1)?,
            scale.clone(),
        )?;
        Ok(spec.with_z_offset(self.z_offset()).with_weight(self.config.loss_weight as f32))
    }

    /// Records forward and loss for the rows of `ix` (`spec` holds those rows' targets): the
    /// fused schedule as one tape op, else the plain ops.
    fn record_rows(
        &self,
        tape: &mut Tape,
        cmds: &mut Commands,
        f: Var,
        ix: &Arc<PairIndex>,
        spec: LossSpec,
    ) -> Result<Var> {
        match self.schedule(ix)? {
            Some(head) => schedule::record_loss(tape, cmds, head, f, spec, self.options.fused_decode),
            None => {
                let pred = self.record_plain(tape, cmds, f, ix)?;
                tape.l1_loss(cmds, pred, spec)
            }
        }
    }

    /// Records forward and loss on a tape the caller owns (to train the head inside a bigger
    /// model on the same engine); the caller runs `tape.backward`, then [`TGraphHead::update`].
    /// Zeroes the head's gradients first. Returns the loss value (`1 × 1`). The batch must fit
    /// in one chunk (see [`TGraphHead::plan_chunks`]). With the fusions on, the head is one op
    /// of the tape whose backward is the fused schedule; off, its plain ops.
    pub fn record_loss(
        &mut self,
        tape: &mut Tape,
        cmds: &mut Commands,
        f: Var,
        layout: &BatchLayout,
        targets: &[f32],
        mask: &[f32],
    ) -> Result<Var> {
        let entry = self.layout_entry(layout)?;
        let (rows, cols) = (tape.value(f).rows(), tape.value(f).cols());
        if rows != layout.num_cameras() || cols != self.config.feature_dim {
            return Err(Error::shape(
                "features",
                format!("[{}, {}]", layout.num_cameras(), self.config.feature_dim),
                format!("[{rows}, {cols}]"),
            ));
        }
        self.check_targets(layout, targets, mask)?;
        if self.plan_chunks(layout)?.len() > 1 {
            return Err(Error::TooLarge {
                what: "a batch recorded on an external tape (use TGraphHead::step, which chunks)".into(),
                bytes: (self.num_rows(layout) * self.config.hidden1 * 4) as u64,
                limit: self.engine.max_binding(),
            });
        }
        self.params.zero_grads(cmds);
        let spec = self.loss_spec(&entry.ix, &entry.scale, targets, mask)?;
        self.record_rows(tape, cmds, f, &entry.ix, spec)
    }

    /// Records the head's AdamW step (after the tape's backward).
    pub fn update(&mut self, cmds: &mut Commands) -> Result<()> {
        let cfg = self.config.adamw;
        self.params.adamw_step(cmds, &cfg)
    }

    /// Records forward, loss and backward of a whole batch, chunk by chunk when it is too
    /// large for one binding. Returns the loss (`1 × 1`), dL/dF if asked for, and the tapes,
    /// which must live until the submission.
    #[allow(clippy::type_complexity)]
    fn record_batch(
        &mut self,
        cmds: &mut Commands,
        f: Tensor,
        want_df: bool,
        layout: &BatchLayout,
        targets: &[f32],
        mask: &[f32],
    ) -> Result<(Tensor, Option<Tensor>, Vec<Tape>)> {
        let entry = self.layout_entry(layout)?;
        let chunks = self.plan_chunks(layout)?;
        self.params.zero_grads(cmds);
        let mut tapes = Vec::with_capacity(chunks.len());
        let (mut loss, mut df): (Option<Tensor>, Option<Tensor>) = (None, None);
        for &(start, len) in &chunks {
            let ix = if chunks.len() == 1 { entry.ix.clone() } else { Arc::new(entry.ix.chunk(start, len)) };
            let mut tape = Tape::new(&self.engine);
            let fv = tape.input(f.clone(), want_df);
            let spec = self.loss_spec(&ix, &entry.scale, targets, mask)?;
            let l = self.record_rows(&mut tape, cmds, fv, &ix, spec)?;
            tape.backward(cmds)?;
            // Chunks add up in order, so the result is deterministic.
            let lt = tape.value(l).clone();
            match &loss {
                None => loss = Some(lt),
                Some(total) => activation::accumulate(cmds, &lt.view(), &GradOut::accumulate(total.view()))?,
            }
            if let Some(g) = tape.grad(fv).cloned() {
                match &df {
                    None => df = Some(g),
                    Some(total) => {
                        activation::accumulate(cmds, &g.view(), &GradOut::accumulate(total.view()))?
                    }
                }
            }
            tapes.push(tape);
        }
        let loss = loss.ok_or_else(|| Error::InvalidInput("empty batch".into()))?;
        Ok((loss, df, tapes))
    }

    /// One training step: forward, loss, backward (with dL/dfeatures if asked), AdamW —
    /// recorded into one command encoder and submitted once. Batches too large for one
    /// binding are processed in chunks of rows, transparently.
    ///
    /// `targets` is `[R, 3]` and `mask` `[R]` in the row order of docs/spec.md §2 (see
    /// [`crate::geometry::targets`] to build them from poses). Bad input is an error and
    /// changes nothing.
    #[cfg(not(target_arch = "wasm32"))]
    pub fn step(
        &mut self,
        layout: &BatchLayout,
        features: Features,
        targets: &[f32],
        mask: &[f32],
        opts: &StepOptions,
    ) -> Result<StepOutput> {
        block_on(self.step_async(layout, features, targets, mask, opts))
    }

    /// [`TGraphHead::step`] as a future: the same step, resolving once its readbacks (the
    /// loss, dL/dfeatures on the host, the finite check) are back. Without readbacks it
    /// resolves as soon as the step is submitted.
    pub async fn step_async(
        &mut self,
        layout: &BatchLayout,
        features: Features<'_>,
        targets: &[f32],
        mask: &[f32],
        opts: &StepOptions,
    ) -> Result<StepOutput> {
        let mut f = self.check_features(layout, features)?;
        self.check_targets(layout, targets, mask)?;
        let steps_before = self.params.steps_submitted();
        let mut cmds = self.engine.commands("tgraph step");
        let f = f.record(&mut cmds);
        let result = async {
            let want_df = opts.feature_grad != FeatureGrad::None;
            let (loss_t, grad, tapes) = self.record_batch(&mut cmds, f, want_df, layout, targets, mask)?;
            self.update(&mut cmds)?;
            cmds.copy(loss_t.exact_binding(), self.loss_out.exact_binding());
            let loss_rb =
                if opts.read_loss || opts.check_finite { Some(loss_t.readback(&mut cmds)?) } else { None };
            let grad_rb = match (&grad, opts.feature_grad) {
                (Some(g), FeatureGrad::Host) => Some(g.readback(&mut cmds)?),
                _ => None,
            };
            let done = cmds.submit()?;
            self.stepped = true;
            let mut out = StepOutput::default();
            if let Some(id) = loss_rb {
                out.loss = done.read_f32_async(id).await?.first().copied();
            }
            if let Some(id) = grad_rb {
                out.grad_features = Some(done.read_f32_async(id).await?);
            }
            if opts.feature_grad == FeatureGrad::Device {
                out.grad_tensor = grad;
            }
            if opts.check_finite {
                let (_, refused) = self.params.optimizer_state_async().await?;
                if refused {
                    for tape in &tapes {
                        if let Some(e) = tape.find_non_finite_async().await? {
                            return Err(e);
                        }
                    }
                    return Err(Error::Anomaly {
                        op: "AdamW".into(),
                        tensor: "parameter gradients".into(),
                        phase: Phase::Backward,
                    });
                }
            }
            Ok(out)
        }
        .await;
        if result.is_err() && self.params.steps_submitted() != steps_before {
            // The submission failed or the step was refused on the GPU: either way nothing
            // was applied, so the next step is still step `steps_before + 1`.
            self.params.set_steps_submitted(steps_before);
        }
        result
    }

    /// The loss tensor `[1]` of the most recent step, on the GPU (the same buffer every step,
    /// overwritten by the next one): for a host that copies it into its own buffer instead of
    /// reading it back.
    pub fn last_loss_tensor(&self) -> Option<&Tensor> {
        self.stepped.then_some(&self.loss_out)
    }

    /// The loss of the most recent step, read back now (waits for the GPU).
    #[cfg(not(target_arch = "wasm32"))]
    pub fn last_loss(&self) -> Result<Option<f32>> {
        block_on(self.last_loss_async())
    }

    /// [`TGraphHead::last_loss`] as a future.
    pub async fn last_loss_async(&self) -> Result<Option<f32>> {
        match self.last_loss_tensor() {
            Some(t) => Ok(t.to_host_async(&self.engine).await?.first().copied()),
            None => Ok(None),
        }
    }

    /// Pairwise translations `[R, 3]` for a batch (pair-t rows include the + e3 of docs/spec.md §3).
    #[cfg(not(target_arch = "wasm32"))]
    pub fn predict(&mut self, layout: &BatchLayout, features: Features) -> Result<Vec<f32>> {
        block_on(self.predict_async(layout, features))
    }

    /// [`TGraphHead::predict`] as a future.
    pub async fn predict_async(&mut self, layout: &BatchLayout, features: Features<'_>) -> Result<Vec<f32>> {
        let mut f = self.check_features(layout, features)?;
        let entry = self.layout_entry(layout)?;
        let mut out = Vec::with_capacity(3 * self.num_rows(layout));
        for (start, len) in self.plan_chunks(layout)? {
            let ix = Arc::new(entry.ix.chunk(start, len));
            let mut cmds = self.engine.commands("tgraph predict");
            let mut tape = Tape::new(&self.engine);
            let fv = tape.input(f.record(&mut cmds), false);
            let (y, with_e3) = self.record_prediction(&mut tape, &mut cmds, fv, &ix)?;
            let id = y.readback(&mut cmds)?;
            let mut rows = cmds.submit()?.read_f32_async(id).await?;
            if !with_e3 {
                let z = self.z_offset();
                for row in rows.chunks_mut(3) {
                    row[2] += z;
                }
            }
            out.extend(rows);
        }
        Ok(out)
    }

    /// Forward, loss and backward only (no update), for gradient checks: returns the loss,
    /// dL/dfeatures and the parameter gradients.
    #[cfg(not(target_arch = "wasm32"))]
    pub fn gradients(
        &mut self,
        layout: &BatchLayout,
        features: Features,
        targets: &[f32],
        mask: &[f32],
    ) -> Result<(f32, Vec<f32>, Vec<NamedTensor>)> {
        block_on(self.gradients_async(layout, features, targets, mask))
    }

    /// [`TGraphHead::gradients`] as a future.
    pub async fn gradients_async(
        &mut self,
        layout: &BatchLayout,
        features: Features<'_>,
        targets: &[f32],
        mask: &[f32],
    ) -> Result<(f32, Vec<f32>, Vec<NamedTensor>)> {
        let mut f = self.check_features(layout, features)?;
        self.check_targets(layout, targets, mask)?;
        let mut cmds = self.engine.commands("tgraph gradients");
        let f = f.record(&mut cmds);
        let (loss, df, _tapes) = self.record_batch(&mut cmds, f, true, layout, targets, mask)?;
        let df = df.ok_or_else(|| Error::Readback("no feature gradient".into()))?;
        let loss_rb = loss.readback(&mut cmds)?;
        let grad_rb = df.readback(&mut cmds)?;
        let done = cmds.submit()?;
        let loss = done.read_f32_async(loss_rb).await?[0];
        let df = done.read_f32_async(grad_rb).await?;
        Ok((loss, df, self.params.grads_async().await?))
    }
}

/// Fails with the first non-finite entry of `x`.
pub fn check_finite_slice(what: &str, x: &[f32]) -> Result<()> {
    match x.iter().position(|v| !v.is_finite()) {
        Some(k) => Err(Error::NonFinite { what: what.to_string(), index: k, value: x[k] as f64 }),
        None => Ok(()),
    }
}

/// The pair rows a representation makes: one per pair (relative-t) or two (pair-t).
impl From<Repr> for PairMode {
    fn from(r: Repr) -> Self {
        match r {
            Repr::PairT => PairMode::PairT,
            Repr::RelativeT => PairMode::RelativeT,
        }
    }
}
