//! Checkpoints of the head in safetensors: parameters under the official PyTorch names (so
//! `load_state_dict` takes them), AdamW state as `optimizer.exp_avg.<name>` /
//! `optimizer.exp_avg_sq.<name>`, and metadata `format`, `step` and `config` (JSON).
//! Writes are atomic; an official state_dict saved with safetensors loads too.
//!
//! The two representations share one module structure, so nothing in an official state_dict
//! says whether it is a pair-t or a relative-t head, and reading it as the wrong one gives
//! well-formed but wrong translations. The representation is therefore never assumed: a
//! tgraph checkpoint carries it in its `config`, and for an official state_dict the caller
//! states it; a stated representation that contradicts the checkpoint's config is an error.
use crate::batch::Repr;
use crate::error::{Error, Result};
use crate::gpu::Engine;
use crate::head::{layer_sizes, HeadConfig, TGraphHead, LAYER_NAMES};
#[cfg(not(target_arch = "wasm32"))]
use crate::io::{write_atomic, WriteStage};
use crate::io::{TensorFile, TensorWriter};
use crate::params::ParamSpec;
use std::path::Path;

/// The `format` metadata value of a tgraph checkpoint.
pub const FORMAT: &str = "tgraph-checkpoint-v1";
const EXP_AVG: &str = "optimizer.exp_avg.";
const EXP_AVG_SQ: &str = "optimizer.exp_avg_sq.";

/// The config a tgraph checkpoint stores in its metadata; `None` for an official state_dict,
/// which has none (and so no representation).
pub fn stored_config(file: &TensorFile) -> Result<Option<HeadConfig>> {
    match file.metadata.get("config") {
        None if file.metadata.get("format").is_some_and(|f| f == FORMAT) => Err(Error::Metadata {
            key: "config".into(),
            msg: format!("missing from {}, a {FORMAT} file", file.path.display()),
        }),
        None => Ok(None),
        Some(json) => serde_json::from_str::<HeadConfig>(json)
            .map(Some)
            .map_err(|e| Error::Metadata { key: "config".into(), msg: format!("not a tgraph config: {e}") }),
    }
}

/// Fails unless `stated` is the representation of the checkpoint's stored config.
fn agree(stored: &HeadConfig, stated: Repr) -> Result<()> {
    if stored.repr == stated {
        return Ok(());
    }
    Err(Error::Checkpoint(format!(
        "the checkpoint's config says repr = {}, but {stated} was stated",
        stored.repr
    )))
}

fn repr_not_stated(file: &TensorFile) -> Error {
    Error::Checkpoint(format!(
        "{} is an official state_dict, which does not record its representation: \
         state it (pair-t or relative-t)",
        file.path.display()
    ))
}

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
    for (name, inp, out) in layer_sizes(d, h1, h2) {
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
    /// Saves parameters, AdamW state and config atomically to `path` (native only).
    #[cfg(not(target_arch = "wasm32"))]
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        self.save_with_hook(path.as_ref(), &mut |_| Ok(()))
    }

    /// [`TGraphHead::save`] with a hook between the write and the rename (fault injection).
    #[doc(hidden)]
    #[cfg(not(target_arch = "wasm32"))]
    pub fn save_with_hook(&self, path: &Path, hook: &mut dyn FnMut(WriteStage) -> Result<()>) -> Result<()> {
        let bytes = crate::gpu::wait::block_on(self.checkpoint_bytes_async())?;
        write_atomic(path, &bytes, hook)
    }

    /// The checkpoint [`TGraphHead::save`] writes, as safetensors bytes read from device
    /// memory once the GPU is done (the form a browser page saves or sends; on native
    /// targets `save` writes these bytes atomically). [`TensorFile::parse`] and
    /// [`TGraphHead::from_file`] read them back.
    pub async fn checkpoint_bytes_async(&self) -> Result<Vec<u8>> {
        let p = self.params();
        let (step, _) = p.optimizer_state_async().await?;
        let (m, v) = p.moments_async().await?;
        let mut w = TensorWriter::new();
        for (name, shape, data) in p.values_async().await? {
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
        w.to_bytes()
    }

    /// Loads a tgraph checkpoint (config from its metadata) or an official state_dict saved
    /// with safetensors (sizes from the shapes; `config` supplies everything else and its
    /// sizes are overridden). An official state_dict does not record its representation, so
    /// it needs `config`, whose `repr` states it; for a tgraph checkpoint `config` replaces
    /// the stored one but must name the same representation. AdamW state is restored when
    /// present, so training resumes exactly where it stopped.
    pub fn load(engine: &Engine, path: impl AsRef<Path>, config: Option<HeadConfig>) -> Result<TGraphHead> {
        let file = TensorFile::read(path)?;
        Self::from_file(engine, &file, config)
    }

    /// [`TGraphHead::load`] with only the representation stated: required for an official
    /// state_dict (which then gets the default settings of [`HeadConfig::new`]), checked
    /// against the config of a tgraph checkpoint.
    pub fn load_as(engine: &Engine, path: impl AsRef<Path>, repr: Option<Repr>) -> Result<TGraphHead> {
        let file = TensorFile::read(path)?;
        Self::from_file_as(engine, &file, repr)
    }

    /// Builds a head from an already-read checkpoint file (see [`TGraphHead::load`]).
    pub fn from_file(engine: &Engine, file: &TensorFile, config: Option<HeadConfig>) -> Result<TGraphHead> {
        let (d, h1, h2) = infer_sizes(file, "")?;
        let cfg = match (stored_config(file)?, config) {
            (Some(stored), Some(c)) => agree(&stored, c.repr).map(|_| c)?,
            (Some(stored), None) => stored,
            (None, Some(c)) => c,
            (None, None) => return Err(repr_not_stated(file)),
        };
        Self::from_file_with(engine, file, cfg, (d, h1, h2))
    }

    /// Builds a head from an already-read checkpoint file (see [`TGraphHead::load_as`]).
    pub fn from_file_as(engine: &Engine, file: &TensorFile, repr: Option<Repr>) -> Result<TGraphHead> {
        let (d, h1, h2) = infer_sizes(file, "")?;
        let cfg = match (stored_config(file)?, repr) {
            (Some(stored), Some(r)) => agree(&stored, r).map(|_| stored)?,
            (Some(stored), None) => stored,
            (None, Some(r)) => HeadConfig::new(d, h1, h2, r),
            (None, None) => return Err(repr_not_stated(file)),
        };
        Self::from_file_with(engine, file, cfg, (d, h1, h2))
    }

    fn from_file_with(
        engine: &Engine,
        file: &TensorFile,
        mut cfg: HeadConfig,
        (d, h1, h2): (usize, usize, usize),
    ) -> Result<TGraphHead> {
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

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    fn fixture(name: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(name)
    }

    /// The representation of an official state_dict is what the caller states, and nothing
    /// when the caller states none; a tgraph checkpoint's own config cannot be contradicted.
    #[test]
    fn the_representation_is_stated_never_assumed() {
        let engine = Engine::new().expect("the tests need a GPU adapter");
        let official = fixture("official_relative_t.state_dict.safetensors");
        for err in [
            TGraphHead::load(&engine, &official, None).unwrap_err(),
            TGraphHead::load_as(&engine, &official, None).unwrap_err(),
        ] {
            assert!(err.to_string().contains("does not record its representation"), "{err}");
        }
        let head = TGraphHead::load_as(&engine, &official, Some(Repr::RelativeT)).unwrap();
        assert_eq!(head.config().repr, Repr::RelativeT);
        let head = TGraphHead::load(&engine, &official, Some(HeadConfig::new(0, 0, 0, Repr::PairT))).unwrap();
        assert_eq!((head.config().repr, head.config().feature_dim), (Repr::PairT, 5));

        let dir = tempfile::tempdir().unwrap();
        let ck = dir.path().join("ck.safetensors");
        head.save(&ck).unwrap();
        assert_eq!(TGraphHead::load(&engine, &ck, None).unwrap().config().repr, Repr::PairT);
        assert_eq!(TGraphHead::load_as(&engine, &ck, Some(Repr::PairT)).unwrap().config().repr, Repr::PairT);
        for err in [
            TGraphHead::load_as(&engine, &ck, Some(Repr::RelativeT)).unwrap_err(),
            TGraphHead::load(&engine, &ck, Some(HeadConfig::new(5, 7, 4, Repr::RelativeT))).unwrap_err(),
        ] {
            assert!(err.to_string().contains("config says repr = pair-t"), "{err}");
        }
    }
}
