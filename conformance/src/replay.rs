//! The replay: a training run exported from PyTorch (features, offsets, targets, mask,
//! initial parameters and hyper-parameters in one safetensors file) run on tgraph, what it
//! computes in the layout of PyTorch's expected file, and the comparison of the two. The
//! input's `repr` metadata states the representation; it is required. The lab's
//! `tgraph replay` and the parity tests run this one replay.
use crate::{labels_since, Deviation, Report, FINAL_TOL, GRAD_TOL, LOSS_TOL};
use std::path::Path;
use tgraph::checkpoint::{infer_sizes, load_params};
use tgraph::gpu::Engine;
use tgraph::io::{TensorFile, TensorWriter};
use tgraph::ops::adamw::AdamWConfig;
use tgraph::NamedTensor;
use tgraph::Reduction;
use tgraph::{check_finite_slice, Features, HeadConfig, HeadOptions, StepOptions, TGraphHead};
use tgraph::{BatchLayout, Repr, Tape, Tensor};
use tgraph::{Error, Result};

/// A replay input, checked.
pub struct ReplayInput {
    pub config: HeadConfig,
    pub layout: BatchLayout,
    pub steps: usize,
    pub features: Vec<f32>,
    pub targets: Vec<f32>,
    pub mask: Vec<f32>,
    file: TensorFile,
}

/// What a replay produces.
pub struct ReplayOutput {
    /// Loss before each step's update.
    pub loss: Vec<f32>,
    /// dL/dfeatures at step 0.
    pub grad_features: Vec<f32>,
    /// Parameter gradients at step 0, `(name, shape, data)`.
    pub grads: Vec<NamedTensor>,
    /// Parameters after all steps.
    pub final_params: Vec<NamedTensor>,
    pub feature_shape: [usize; 2],
}

impl ReplayInput {
    /// Reads and checks a replay input file (native only; [`ReplayInput::from_file`] over
    /// [`TensorFile::parse`] takes bytes).
    #[cfg(not(target_arch = "wasm32"))]
    pub fn read(path: impl AsRef<Path>) -> Result<ReplayInput> {
        Self::from_file(TensorFile::read(path)?)
    }

    pub fn from_file(file: TensorFile) -> Result<ReplayInput> {
        // The parameters are an official state_dict, which does not record its
        // representation: the file states it, and nothing is assumed when it does not.
        if !file.metadata.contains_key("repr") {
            return Err(Error::Metadata {
                key: "repr".into(),
                msg: format!(
                    "missing from {}: a replay input states its representation (pair-t or relative-t), \
                     which its parameters alone do not record",
                    file.path.display()
                ),
            });
        }
        let repr: Repr = file.meta_parse("repr")?;
        let reduction: Reduction = file.meta_parse("reduction")?;
        let steps: usize = file.meta_parse("steps")?;
        let adamw = AdamWConfig {
            lr: file.meta_parse("lr")?,
            beta1: file.meta_parse("beta1")?,
            beta2: file.meta_parse("beta2")?,
            eps: file.meta_parse("eps")?,
            weight_decay: file.meta_parse("weight_decay")?,
        };
        let negative_slope: f64 = file.meta_parse("negative_slope")?;
        if steps == 0 {
            return Err(Error::Metadata { key: "steps".into(), msg: "must be at least 1".into() });
        }
        let (fshape, features) = file.f32("features")?;
        if fshape.len() != 2 {
            return Err(Error::shape("features", "[N, D]", format!("{fshape:?}")));
        }
        let (d, h1, h2) = infer_sizes(&file, "")?;
        if fshape[1] != d {
            return Err(Error::shape("features columns (D)", d, fshape[1]));
        }
        let (_, offsets) = file.i64("offsets")?;
        let layout = BatchLayout::from_i64(&offsets, fshape[0])?;
        let r = layout.num_rows(repr);
        let targets = file.f32_shaped("targets", &[r, 3]).map_err(|e| rows_hint(e, r, repr))?;
        let mask = file.f32_shaped("mask", &[r]).map_err(|e| rows_hint(e, r, repr))?;
        check_finite_slice("features", &features)?;
        check_finite_slice("targets", &targets)?;
        check_finite_slice("mask", &mask)?;
        let mut config = HeadConfig::new(d, h1, h2, repr);
        config.reduction = reduction;
        config.adamw = adamw;
        config.negative_slope = negative_slope;
        config.validate()?;
        Ok(ReplayInput { config, layout, steps, features, targets, mask, file })
    }

    /// Runs the replay on a head with the first layer `factorized` or not, recording its
    /// steps as `options` says: gradients at step 0, then `steps` training steps (`progress`
    /// is called with the number of steps done after each). Returns what it computed and the
    /// trained head.
    pub async fn run_async(
        &self,
        engine: &Engine,
        factorized: bool,
        options: HeadOptions,
        mut progress: impl FnMut(usize),
    ) -> Result<(ReplayOutput, TGraphHead)> {
        let mut head = self.head(engine, factorized, options)?;
        load_params(&mut head, &self.file, "")?;
        let feats = Features::Host(&self.features);
        let (_, grad_features, grads) =
            head.gradients_async(&self.layout, feats, &self.targets, &self.mask).await?;
        let opts = StepOptions { read_loss: true, check_finite: true, ..Default::default() };
        let mut loss = Vec::with_capacity(self.steps);
        for k in 0..self.steps {
            let out = head.step_async(&self.layout, feats, &self.targets, &self.mask, &opts).await?;
            loss.push(out.loss.ok_or_else(|| Error::Readback("loss not read".into()))?);
            progress(k + 1);
        }
        let final_params = head.params().values_async().await?;
        let feature_shape = [self.layout.num_cameras(), self.config.feature_dim];
        Ok((ReplayOutput { loss, grad_features, grads, final_params, feature_shape }, head))
    }

    /// [`ReplayInput::run_async`], waited for (native only).
    #[cfg(not(target_arch = "wasm32"))]
    pub fn run(
        &self,
        engine: &Engine,
        factorized: bool,
        options: HeadOptions,
        progress: impl FnMut(usize),
    ) -> Result<(ReplayOutput, TGraphHead)> {
        pollster::block_on(self.run_async(engine, factorized, options, progress))
    }

    fn head(&self, engine: &Engine, factorized: bool, options: HeadOptions) -> Result<TGraphHead> {
        let mut cfg = self.config.clone();
        cfg.factorized = factorized;
        TGraphHead::with_options(engine, cfg, options)
    }

    /// The kernels one training step of this input dispatches, as the head records it
    /// (recorded on a fresh head and never submitted).
    fn step_kernels(&self, engine: &Engine, factorized: bool, options: HeadOptions) -> Result<StepKernels> {
        let mut head = self.head(engine, factorized, options)?;
        let (n, d) = (self.layout.num_cameras(), self.config.feature_dim);
        let mut c = engine.commands("replay: kernel names");
        let mut tape = Tape::new(engine);
        let f = tape.input(Tensor::from_host(engine, &self.features, n, d)?, true);
        head.record_loss(&mut tape, &mut c, f, &self.layout, &self.targets, &self.mask)?;
        let forward = labels_since(&c, 0);
        tape.backward(&mut c)?;
        let backward = labels_since(&c, forward.len());
        head.update(&mut c)?;
        let update = labels_since(&c, forward.len() + backward.len());
        Ok(StepKernels { forward, backward, update })
    }
}

fn rows_hint(e: Error, r: usize, repr: Repr) -> Error {
    match e {
        Error::Safetensors { path, msg } => Error::Safetensors {
            path,
            msg: format!("{msg} ({repr} has {r} rows for these offsets: {} per pair)", repr.rows_per_pair()),
        },
        e => e,
    }
}

/// The dispatch labels of one training step: forward and loss, backward, AdamW.
struct StepKernels {
    forward: Vec<String>,
    backward: Vec<String>,
    update: Vec<String>,
}

impl ReplayOutput {
    fn writer(&self) -> TensorWriter {
        let mut w = TensorWriter::new();
        w.f32("loss", &[self.loss.len()], &self.loss);
        w.f32("grad.features", &self.feature_shape, &self.grad_features);
        for (name, shape, data) in &self.grads {
            w.f32(&format!("grad.{name}"), shape, data);
        }
        for (name, shape, data) in &self.final_params {
            w.f32(&format!("final.{name}"), shape, data);
        }
        w.meta("producer", "tgraph replay");
        w
    }

    /// `loss`, `grad.features`, `grad.<name>` and `final.<name>` as a safetensors file.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        self.writer().to_bytes()
    }

    /// Writes `loss`, `grad.features`, `grad.<name>` and `final.<name>` atomically (native
    /// only; [`ReplayOutput::to_bytes`] everywhere).
    #[cfg(not(target_arch = "wasm32"))]
    pub fn write(&self, path: impl AsRef<Path>) -> Result<()> {
        self.writer().write(path)
    }

    /// This output against PyTorch's expected file `want`: the loss of every step to
    /// [`LOSS_TOL`] (relative to each step's loss; the deviation is the largest), dL/dfeatures
    /// and every parameter gradient to [`GRAD_TOL`], every final parameter to [`FINAL_TOL`]
    /// (relative to each tensor's largest magnitude). One [`Deviation`] per tensor, named
    /// `fixture`, without kernels; a tensor the file lacks, or of another length, is an error.
    pub fn deviations(&self, fixture: &str, want: &TensorFile) -> Result<Vec<Deviation>> {
        self.compare(fixture, want, None)
    }

    fn compare(&self, fixture: &str, want: &TensorFile, k: Option<&StepKernels>) -> Result<Vec<Deviation>> {
        let none = StepKernels { forward: Vec::new(), backward: Vec::new(), update: Vec::new() };
        let k = k.unwrap_or(&none);
        // A loss after step 0 and the final parameters depend on every kernel of the step;
        // the step-0 gradients on the forward and the backward.
        let all = [&k.forward[..], &k.backward, &k.update].concat();
        let grad = [&k.forward[..], &k.backward].concat();
        let mut r = Report::new(fixture);
        let (_, loss) = want.f64("loss")?;
        if loss.len() != self.loss.len() {
            return Err(Error::shape(format!("{fixture}: loss (one per step)"), loss.len(), self.loss.len()));
        }
        let lrel = self.loss.iter().zip(&loss).fold(0.0f64, |m, (a, b)| {
            if a.is_finite() {
                m.max((*a as f64 - b).abs() / b.abs().max(1e-30))
            } else {
                f64::INFINITY
            }
        });
        r.push("loss", lrel, &all, LOSS_TOL);
        r.tensor("grad.features", &self.grad_features, &want.f64("grad.features")?.1, &grad, GRAD_TOL)?;
        for (n, _, g) in &self.grads {
            let name = format!("grad.{n}");
            r.tensor(&name, g, &want.f64(&name)?.1, &grad, GRAD_TOL)?;
        }
        for (n, _, p) in &self.final_params {
            let name = format!("final.{n}");
            r.tensor(&name, p, &want.f64(&name)?.1, &all, FINAL_TOL)?;
        }
        Ok(r.finish())
    }
}

/// Checks one parity fixture on `engine`: replays `input` (the contents of
/// `tests/fixtures/NAME.in.safetensors`) with the factorised first layer or the naive one and
/// compares the result with `expected` (`NAME.expected.safetensors`) as
/// [`ReplayOutput::deviations`] does, each deviation naming the kernels of the head's step
/// that produced its tensor.
pub async fn parity_fixture(
    engine: &Engine,
    name: &str,
    input: &[u8],
    expected: &[u8],
    factorized: bool,
) -> Result<Vec<Deviation>> {
    let path = format!("{name}.in.safetensors");
    let input = ReplayInput::from_file(TensorFile::parse(input, Path::new(&path))?)?;
    let want = TensorFile::parse(expected, Path::new(&format!("{name}.expected.safetensors")))?;
    let options = HeadOptions::default();
    let (out, _) = input.run_async(engine, factorized, options, |_| {}).await?;
    let kernels = input.step_kernels(engine, factorized, options)?;
    let fixture = format!("{name} ({})", if factorized { "factorised" } else { "naive" });
    out.compare(&fixture, &want, Some(&kernels))
}
