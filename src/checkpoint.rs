//! Checkpoints of the head in safetensors: parameters under the official PyTorch names (so
//! `load_state_dict` takes them), AdamW state as `optimizer.exp_avg.<name>` /
//! `optimizer.exp_avg_sq.<name>`, and metadata `format`, `step` and `config` (JSON).
//! Writes are atomic; an official state_dict saved with safetensors loads too.
use crate::error::{Error, Result};
use crate::gpu::Engine;
use crate::head::{HeadConfig, TGraphHead, LAYER_NAMES};
use crate::io::{write_atomic, TensorFile, TensorWriter, WriteStage};
use crate::params::ParamSpec;
use std::path::Path;

pub const FORMAT: &str = "tgraph-checkpoint-v1";
const EXP_AVG: &str = "optimizer.exp_avg.";
const EXP_AVG_SQ: &str = "optimizer.exp_avg_sq.";

/// Infers D, H1, H2 from the official tensor shapes, checking every one of them.
pub fn infer_sizes(file: &TensorFile, prefix: &str) -> Result<(usize, usize, usize)> {
    let shape =
        |name: &str| -> Result<Vec<usize>> { Ok(file.get(&format!("{prefix}{name}"))?.shape.clone()) };
    let e = shape("embed_feature.weight")?;
    let b13 = shape("block1.3.weight")?;
    if e.len() != 2 || e[1] % 2 != 0 || b13.len() != 2 {
        return Err(Error::Checkpoint(format!(
            "embed_feature.weight {e:?} / block1.3.weight {b13:?} are not [H1, 2D] / [H2, H1]"
        )));
    }
    let (d, h1, h2) = (e[1] / 2, e[0], b13[0]);
    let cfg = HeadConfig::new(d, h1, h2, crate::Repr::PairT);
    for (name, inp, out) in cfg.layers() {
        let w = shape(&format!("{name}.weight"))?;
        let b = shape(&format!("{name}.bias"))?;
        if w != [out, inp] || b != [out] {
            return Err(Error::Checkpoint(format!(
                "{name}: weight {w:?} / bias {b:?}, expected [{out}, {inp}] / [{out}] for D = {d}, H1 = {h1}, H2 = {h2}"
            )));
        }
    }
    Ok((d, h1, h2))
}

fn getter<'a>(file: &'a TensorFile, prefix: &'a str) -> impl Fn(&ParamSpec) -> Result<Vec<f32>> + 'a {
    move |s: &ParamSpec| file.f32_shaped(&format!("{prefix}{}", s.name), &s.shape)
}

/// Loads parameter values stored under `prefix + <official name>` into the head (the AdamW
/// state is reset). Nothing changes unless every tensor is present and well-formed.
pub fn load_params(head: &mut TGraphHead, file: &TensorFile, prefix: &str) -> Result<()> {
    let get = getter(file, prefix);
    head.params_mut().load(&get, None)
}

impl TGraphHead {
    /// Saves parameters, AdamW state and config atomically to `path`.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        self.save_with_hook(path.as_ref(), &mut |_| Ok(()))
    }

    /// [`TGraphHead::save`] with a hook between the write and the rename (fault injection).
    #[doc(hidden)]
    pub fn save_with_hook(&self, path: &Path, hook: &mut dyn FnMut(WriteStage) -> Result<()>) -> Result<()> {
        let p = self.params();
        let (step, _) = p.optimizer_state()?;
        let (m, v) = p.moments()?;
        let mut w = TensorWriter::new();
        for (name, shape, data) in p.values()? {
            w.f32(&name, &shape, &data);
        }
        for (name, shape, data) in m {
            w.f32(&format!("{EXP_AVG}{name}"), &shape, &data);
        }
        for (name, shape, data) in v {
            w.f32(&format!("{EXP_AVG_SQ}{name}"), &shape, &data);
        }
        let config = serde_json::to_string(self.config())
            .map_err(|e| Error::Checkpoint(format!("serialising the config: {e}")))?;
        w.meta("format", FORMAT).meta("step", step).meta("config", config);
        write_atomic(path, &w.to_bytes()?, hook)
    }

    /// Loads a tgraph checkpoint (config from its metadata) or an official state_dict saved
    /// with safetensors (sizes from the shapes; `config` supplies everything else and its
    /// sizes are overridden). AdamW state is restored when present, so training resumes
    /// exactly where it stopped.
    pub fn load(engine: &Engine, path: impl AsRef<Path>, config: Option<HeadConfig>) -> Result<TGraphHead> {
        let file = TensorFile::read(path)?;
        Self::from_file(engine, &file, config)
    }

    pub fn from_file(engine: &Engine, file: &TensorFile, config: Option<HeadConfig>) -> Result<TGraphHead> {
        let (d, h1, h2) = infer_sizes(file, "")?;
        let mut cfg = match (file.metadata.get("config"), config) {
            (_, Some(c)) => c,
            (Some(json), None) => serde_json::from_str::<HeadConfig>(json).map_err(|e| Error::Metadata {
                key: "config".into(),
                msg: format!("not a tgraph config: {e}"),
            })?,
            (None, None) => HeadConfig::new(d, h1, h2, crate::Repr::PairT),
        };
        if let Some(f) = file.metadata.get("format") {
            if f != FORMAT {
                return Err(Error::Metadata {
                    key: "format".into(),
                    msg: format!("{f:?}, expected {FORMAT:?}"),
                });
            }
        }
        (cfg.feature_dim, cfg.hidden1, cfg.hidden2) = (d, h1, h2);
        let mut head = TGraphHead::new(engine, cfg)?;
        let has_opt = LAYER_NAMES.iter().any(|n| file.has(&format!("{EXP_AVG}{n}.weight")));
        let values = getter(file, "");
        if has_opt {
            let m = getter(file, EXP_AVG);
            let v_raw = getter(file, EXP_AVG_SQ);
            // A negative second moment would make AdamW's square root NaN.
            let v = |s: &ParamSpec| -> Result<Vec<f32>> {
                let v = v_raw(s)?;
                match v.iter().position(|x| *x < 0.0) {
                    Some(k) => {
                        Err(Error::Checkpoint(format!("{EXP_AVG_SQ}{}[{k}] = {} is negative", s.name, v[k])))
                    }
                    None => Ok(v),
                }
            };
            let step: u64 = file.meta_parse("step")?;
            head.params_mut().load(&values, Some((&m, &v, step)))?;
        } else {
            head.params_mut().load(&values, None)?;
        }
        Ok(head)
    }
}
