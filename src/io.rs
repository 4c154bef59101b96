//! Safetensors files in and out: reading with dtype conversion and errors that name the
//! file and tensor, and atomic writes (temporary file, fsync, rename) so a crash mid-save
//! leaves the previous file intact.
use crate::error::{Error, Result};
use safetensors::{Dtype, SafeTensors};
use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::{Path, PathBuf};

/// One tensor as stored: dtype, shape and little-endian bytes.
#[derive(Clone, Debug)]
pub struct StoredTensor {
    /// Its element type.
    pub dtype: Dtype,
    /// Its shape.
    pub shape: Vec<usize>,
    bytes: Vec<u8>,
}

/// A safetensors file read into memory.
#[derive(Clone, Debug)]
pub struct TensorFile {
    /// Where it was read from.
    pub path: PathBuf,
    /// Its tensors, by name.
    pub tensors: BTreeMap<String, StoredTensor>,
    /// Its `__metadata__` entries.
    pub metadata: HashMap<String, String>,
}

fn cast<T: bytemuck::Pod>(bytes: &[u8]) -> Vec<T> {
    bytemuck::pod_collect_to_vec(bytes)
}

impl TensorFile {
    /// Reads and validates a whole file. Header sizes are checked against the file length
    /// by the safetensors parser before anything is trusted.
    pub fn read(path: impl AsRef<Path>) -> Result<TensorFile> {
        let path = path.as_ref().to_path_buf();
        let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
        Self::parse(&bytes, &path)
    }

    /// Parses bytes as a safetensors file (`path` names it in errors).
    pub fn parse(bytes: &[u8], path: &Path) -> Result<TensorFile> {
        let bad = |msg: String| Error::Safetensors { path: path.to_path_buf(), msg };
        if bytes.len() < 8 {
            return Err(bad(format!(
                "truncated: {} bytes, a safetensors file starts with an 8-byte header size",
                bytes.len()
            )));
        }
        let st =
            SafeTensors::deserialize(bytes).map_err(|e| bad(format!("not a valid safetensors file: {e}")))?;
        let (_, meta) = SafeTensors::read_metadata(bytes).map_err(|e| bad(format!("bad header: {e}")))?;
        let mut tensors = BTreeMap::new();
        for (name, view) in st.tensors() {
            tensors.insert(
                name,
                StoredTensor {
                    dtype: view.dtype(),
                    shape: view.shape().to_vec(),
                    bytes: view.data().to_vec(),
                },
            );
        }
        Ok(TensorFile {
            path: path.to_path_buf(),
            tensors,
            metadata: meta.metadata().clone().unwrap_or_default(),
        })
    }

    fn err(&self, msg: String) -> Error {
        Error::Safetensors { path: self.path.clone(), msg }
    }

    /// Whether it holds a tensor named `name`.
    pub fn has(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }

    /// The tensor named `name`.
    pub fn get(&self, name: &str) -> Result<&StoredTensor> {
        self.tensors.get(name).ok_or_else(|| {
            let names: Vec<&str> = self.tensors.keys().map(|s| s.as_str()).take(12).collect();
            self.err(format!("missing tensor {name:?} (has: {})", names.join(", ")))
        })
    }

    /// A floating-point tensor as f32 (f16, bf16 and f64 are converted).
    pub fn f32(&self, name: &str) -> Result<(Vec<usize>, Vec<f32>)> {
        let t = self.get(name)?;
        let data = match t.dtype {
            Dtype::F32 => cast::<f32>(&t.bytes),
            Dtype::F64 => cast::<f64>(&t.bytes).into_iter().map(|v| v as f32).collect(),
            Dtype::F16 => cast::<half::f16>(&t.bytes).into_iter().map(f32::from).collect(),
            Dtype::BF16 => cast::<half::bf16>(&t.bytes).into_iter().map(f32::from).collect(),
            d => {
                return Err(
                    self.err(format!("tensor {name:?} has dtype {d:?}; expected F32, F64, F16 or BF16"))
                )
            }
        };
        Ok((t.shape.clone(), data))
    }

    /// A floating-point tensor as f64.
    pub fn f64(&self, name: &str) -> Result<(Vec<usize>, Vec<f64>)> {
        let t = self.get(name)?;
        match t.dtype {
            Dtype::F64 => Ok((t.shape.clone(), cast::<f64>(&t.bytes))),
            _ => self.f32(name).map(|(s, v)| (s, v.into_iter().map(|x| x as f64).collect())),
        }
    }

    /// An integer tensor as i64 (I32, I64, U32 accepted).
    pub fn i64(&self, name: &str) -> Result<(Vec<usize>, Vec<i64>)> {
        let t = self.get(name)?;
        let data = match t.dtype {
            Dtype::I64 => cast::<i64>(&t.bytes),
            Dtype::I32 => cast::<i32>(&t.bytes).into_iter().map(i64::from).collect(),
            Dtype::U32 => cast::<u32>(&t.bytes).into_iter().map(i64::from).collect(),
            d => return Err(self.err(format!("tensor {name:?} has dtype {d:?}; expected I64 or I32"))),
        };
        Ok((t.shape.clone(), data))
    }

    /// A tensor that must have exactly `shape`.
    pub fn f32_shaped(&self, name: &str, shape: &[usize]) -> Result<Vec<f32>> {
        let (s, v) = self.f32(name)?;
        if s != shape {
            return Err(self.err(format!("tensor {name:?} has shape {s:?}; expected {shape:?}")));
        }
        Ok(v)
    }

    /// A metadata string.
    pub fn meta(&self, key: &str) -> Result<&str> {
        self.metadata.get(key).map(|s| s.as_str()).ok_or_else(|| Error::Metadata {
            key: key.to_string(),
            msg: format!("missing from the metadata of {}", self.path.display()),
        })
    }

    /// A metadata value parsed with `FromStr`.
    pub fn meta_parse<T: std::str::FromStr>(&self, key: &str) -> Result<T>
    where
        T::Err: std::fmt::Display,
    {
        let s = self.meta(key)?;
        s.trim()
            .parse::<T>()
            .map_err(|e| Error::Metadata { key: key.to_string(), msg: format!("{s:?}: {e}") })
    }
}

/// Collects tensors and metadata, then writes them atomically.
#[derive(Default)]
pub struct TensorWriter {
    tensors: Vec<(String, Dtype, Vec<usize>, Vec<u8>)>,
    metadata: HashMap<String, String>,
}

impl TensorWriter {
    /// An empty file.
    pub fn new() -> Self {
        Self::default()
    }
    /// Adds an f32 tensor.
    pub fn f32(&mut self, name: &str, shape: &[usize], data: &[f32]) -> &mut Self {
        self.push(name, Dtype::F32, shape, bytemuck::cast_slice(data))
    }
    /// Adds an f64 tensor.
    pub fn f64(&mut self, name: &str, shape: &[usize], data: &[f64]) -> &mut Self {
        self.push(name, Dtype::F64, shape, bytemuck::cast_slice(data))
    }
    /// Stores f32 values rounded to IEEE half precision.
    pub fn f16(&mut self, name: &str, shape: &[usize], data: &[f32]) -> &mut Self {
        let h: Vec<half::f16> = data.iter().map(|&v| half::f16::from_f32(v)).collect();
        self.push(name, Dtype::F16, shape, bytemuck::cast_slice(&h))
    }
    /// Stores f32 values rounded to bfloat16.
    pub fn bf16(&mut self, name: &str, shape: &[usize], data: &[f32]) -> &mut Self {
        let h: Vec<half::bf16> = data.iter().map(|&v| half::bf16::from_f32(v)).collect();
        self.push(name, Dtype::BF16, shape, bytemuck::cast_slice(&h))
    }
    /// Adds an i64 tensor.
    pub fn i64(&mut self, name: &str, shape: &[usize], data: &[i64]) -> &mut Self {
        self.push(name, Dtype::I64, shape, bytemuck::cast_slice(data))
    }
    fn push(&mut self, name: &str, dtype: Dtype, shape: &[usize], bytes: &[u8]) -> &mut Self {
        self.tensors.push((name.to_string(), dtype, shape.to_vec(), bytes.to_vec()));
        self
    }
    /// Sets a metadata entry.
    pub fn meta(&mut self, key: &str, value: impl ToString) -> &mut Self {
        self.metadata.insert(key.to_string(), value.to_string());
        self
    }
    /// Removes a metadata entry.
    pub fn remove_meta(&mut self, key: &str) -> &mut Self {
        self.metadata.remove(key);
        self
    }

    /// The file's bytes.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let mut views = Vec::with_capacity(self.tensors.len());
        for (name, dtype, shape, bytes) in &self.tensors {
            let v = safetensors::tensor::TensorView::new(*dtype, shape.clone(), bytes).map_err(|e| {
                Error::InvalidInput(format!(
                    "tensor {name:?} with shape {shape:?} does not match its data: {e}"
                ))
            })?;
            views.push((name.as_str(), v));
        }
        let meta = if self.metadata.is_empty() { None } else { Some(self.metadata.clone()) };
        safetensors::serialize(views, meta)
            .map_err(|e| Error::InvalidInput(format!("serialising tensors: {e}")))
    }

    /// Writes atomically: a crash or error leaves any previous file at `path` intact.
    pub fn write(&self, path: impl AsRef<Path>) -> Result<()> {
        write_file(path.as_ref(), &self.to_bytes()?)
    }
}

/// [`write_atomic`] without a fault hook: what every output file of tgraph goes through.
pub fn write_file(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic(path, bytes, &mut |_| Ok(()))
}

/// Where [`write_atomic`] stands, for fault-injection tests.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WriteStage {
    /// The temporary file is written and fsync'ed; the rename has not happened.
    BeforeRename,
}

/// Writes `bytes` to a temporary file beside `path`, fsyncs it, renames it over `path`
/// and fsyncs the directory. `hook` runs between the stages (tests make it fail).
pub fn write_atomic(path: &Path, bytes: &[u8], hook: &mut dyn FnMut(WriteStage) -> Result<()>) -> Result<()> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let name = path
        .file_name()
        .ok_or_else(|| Error::InvalidInput(format!("{} is not a file path", path.display())))?;
    let tmp = dir.join(format!(".{}.tmp-{}", name.to_string_lossy(), std::process::id()));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp).map_err(|e| Error::io(&tmp, e))?;
        f.write_all(bytes).map_err(|e| Error::io(&tmp, e))?;
        f.sync_all().map_err(|e| Error::io(&tmp, e))?;
        // Closed before the rename (on wasm32, which has no file system, File has no Drop).
        #[cfg_attr(target_arch = "wasm32", allow(clippy::drop_non_drop))]
        drop(f);
        hook(WriteStage::BeforeRename)?;
        std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))?;
        // Persist the rename itself; not every platform can open a directory, so best effort.
        if let Ok(d) = std::fs::File::open(&dir) {
            let _ = d.sync_all();
        }
        Ok(())
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}
