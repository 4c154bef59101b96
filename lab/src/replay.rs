//! The parity runner: replays a training run exported from PyTorch (features, offsets,
//! targets, mask, initial parameters and hyper-parameters in one safetensors file) and
//! writes what tgraph computes, in the same layout PyTorch's expected file uses. The input's
//! `repr` metadata states the representation; it is required.
use tgraph::checkpoint::{infer_sizes, load_params};
use tgraph::gpu::Engine;
use tgraph::io::{TensorFile, TensorWriter};
use tgraph::ops::adamw::AdamWConfig;
use tgraph::NamedTensor;
use tgraph::Reduction;
use tgraph::{check_finite_slice, Features, HeadConfig, StepOptions, TGraphHead};
use tgraph::{BatchLayout, Repr};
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
    pub fn read(path: impl AsRef<std::path::Path>) -> Result<ReplayInput> {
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

    /// Runs the replay: gradients at step 0, then `steps` training steps.
    pub fn run(
        &self,
        engine: &Engine,
        factorized: bool,
        mut progress: impl FnMut(usize),
    ) -> Result<(ReplayOutput, TGraphHead)> {
        let mut cfg = self.config.clone();
        cfg.factorized = factorized;
        let mut head = TGraphHead::new(engine, cfg)?;
        load_params(&mut head, &self.file, "")?;
        let feats = Features::Host(&self.features);
        let (_, grad_features, grads) = head.gradients(&self.layout, feats, &self.targets, &self.mask)?;
        let opts = StepOptions { read_loss: true, check_finite: true, ..Default::default() };
        let mut loss = Vec::with_capacity(self.steps);
        for k in 0..self.steps {
            let out = head.step(&self.layout, feats, &self.targets, &self.mask, &opts)?;
            loss.push(out.loss.ok_or_else(|| Error::Readback("loss not read".into()))?);
            progress(k + 1);
        }
        let final_params = head.params().values()?;
        let feature_shape = [self.layout.num_cameras(), self.config.feature_dim];
        Ok((ReplayOutput { loss, grad_features, grads, final_params, feature_shape }, head))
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

impl ReplayOutput {
    /// Writes `loss`, `grad.features`, `grad.<name>` and `final.<name>` atomically.
    pub fn write(&self, path: impl AsRef<std::path::Path>) -> Result<()> {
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
        w.write(path)
    }
}
