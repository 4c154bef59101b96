//! safetensors files of pose batches and targets, the interchange format of the CLI and of
//! the parity runner.
//!
//! A pose batch holds `R` `[N, 3, 3]` (row-major world-to-camera rotations, f32 or f64),
//! `t` `[N, 3]` (f32 or f64) and `offsets` `[B+1]` (i64, i32 accepted) — SPEC §1 layout.
//! A targets file adds `targets` f32 `[R, 3]`, `mask` f32 `[R]` and `frames` i64 `[N]` (the
//! rig frame of every camera), with metadata `repr`.
use super::pose::{mat3_from_rows, mat3_to_rows, Pose};
use super::targets::Targets;
use crate::batch::BatchLayout;
use crate::error::{Error, Result};
use glam::DVec3;
use safetensors::{tensor::TensorView, Dtype, SafeTensors};
use std::collections::HashMap;
use std::path::Path;

/// Poses with their sequence layout.
#[derive(Clone, Debug, PartialEq)]
pub struct PoseBatch {
    /// All cameras, sequences concatenated.
    pub poses: Vec<Pose>,
    /// CSR offsets of the sequences.
    pub layout: BatchLayout,
}

fn st_err(path: &Path, msg: impl Into<String>) -> Error {
    Error::Safetensors { path: path.to_path_buf(), msg: msg.into() }
}

fn floats(st: &SafeTensors, name: &str, path: &Path) -> Result<(Vec<usize>, Vec<f64>)> {
    let t = st.tensor(name).map_err(|e| st_err(path, format!("tensor {name:?}: {e}")))?;
    let data = t.data();
    // Byte-wise decoding: the buffer need not be aligned for f64.
    let v: Vec<f64> = match t.dtype() {
        Dtype::F64 => data
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
            .collect(),
        Dtype::F32 => {
            data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f64).collect()
        }
        other => {
            return Err(st_err(path, format!("tensor {name:?} has dtype {other:?}, expected F32 or F64")))
        }
    };
    Ok((t.shape().to_vec(), v))
}

fn ints(st: &SafeTensors, name: &str, path: &Path) -> Result<(Vec<usize>, Vec<i64>)> {
    let t = st.tensor(name).map_err(|e| st_err(path, format!("tensor {name:?}: {e}")))?;
    let data = t.data();
    let v: Vec<i64> = match t.dtype() {
        Dtype::I64 => data
            .chunks_exact(8)
            .map(|c| i64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
            .collect(),
        Dtype::I32 => {
            data.chunks_exact(4).map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as i64).collect()
        }
        other => {
            return Err(st_err(path, format!("tensor {name:?} has dtype {other:?}, expected I64 (or I32)")))
        }
    };
    Ok((t.shape().to_vec(), v))
}

/// Reads a pose batch from a safetensors file (see the module doc for the layout).
pub fn read_pose_batch(path: impl AsRef<Path>) -> Result<PoseBatch> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    parse_pose_batch(&bytes, path)
}

/// Decodes a pose batch from safetensors bytes; `path` is used in errors only.
pub fn parse_pose_batch(bytes: &[u8], path: &Path) -> Result<PoseBatch> {
    let st = SafeTensors::deserialize(bytes).map_err(|e| st_err(path, e.to_string()))?;
    let (r_shape, r) = floats(&st, "R", path)?;
    let (t_shape, t) = floats(&st, "t", path)?;
    let (o_shape, offsets) = ints(&st, "offsets", path)?;
    if r_shape.len() != 3 || r_shape[1..] != [3, 3] {
        return Err(Error::shape("tensor R", "[N, 3, 3]", format!("{r_shape:?}")));
    }
    let n = r_shape[0];
    if t_shape != [n, 3] {
        return Err(Error::shape("tensor t", format!("[{n}, 3]"), format!("{t_shape:?}")));
    }
    if o_shape.len() != 1 {
        return Err(Error::shape("tensor offsets", "[B+1]", format!("{o_shape:?}")));
    }
    let layout = BatchLayout::from_i64(&offsets, n)?;
    let poses = (0..n)
        .map(|k| {
            let m = &r[9 * k..9 * k + 9];
            let rot = mat3_from_rows([[m[0], m[1], m[2]], [m[3], m[4], m[5]], [m[6], m[7], m[8]]]);
            Pose::new(rot, DVec3::new(t[3 * k], t[3 * k + 1], t[3 * k + 2]))
        })
        .collect();
    Ok(PoseBatch { poses, layout })
}

fn f64_bytes(v: impl IntoIterator<Item = f64>) -> Vec<u8> {
    v.into_iter().flat_map(f64::to_le_bytes).collect()
}

fn pose_tensors(poses: &[Pose]) -> (Vec<u8>, Vec<u8>) {
    let r = f64_bytes(poses.iter().flat_map(|p| mat3_to_rows(p.r).into_iter().flatten()));
    let t = f64_bytes(poses.iter().flat_map(|p| p.t.to_array()));
    (r, t)
}

fn serialize(
    tensors: Vec<(&str, Dtype, Vec<usize>, Vec<u8>)>,
    metadata: HashMap<String, String>,
    path: &Path,
) -> Result<Vec<u8>> {
    let views = tensors
        .iter()
        .map(|(name, dt, shape, data)| {
            TensorView::new(*dt, shape.clone(), data)
                .map(|v| (name.to_string(), v))
                .map_err(|e| st_err(path, format!("tensor {name:?}: {e}")))
        })
        .collect::<Result<Vec<_>>>()?;
    safetensors::serialize(views, Some(metadata)).map_err(|e| st_err(path, e.to_string()))
}

fn write(path: &Path, bytes: &[u8]) -> Result<()> {
    std::fs::write(path, bytes).map_err(|e| Error::io(path, e))
}

/// Writes a pose batch (`R` f64, `t` f64, `offsets` i64).
pub fn write_pose_batch(path: impl AsRef<Path>, batch: &PoseBatch) -> Result<()> {
    let path = path.as_ref();
    let (r, t) = pose_tensors(&batch.poses);
    let n = batch.poses.len();
    let offsets: Vec<u8> = batch.layout.offsets().iter().flat_map(|&o| (o as i64).to_le_bytes()).collect();
    let b1 = batch.layout.offsets().len();
    let bytes = serialize(
        vec![
            ("R", Dtype::F64, vec![n, 3, 3], r),
            ("t", Dtype::F64, vec![n, 3], t),
            ("offsets", Dtype::I64, vec![b1], offsets),
        ],
        HashMap::new(),
        path,
    )?;
    write(path, &bytes)
}

/// Writes poses, layout, targets and the frames they came from; `metadata` gets `repr`
/// added.
pub fn write_targets(
    path: impl AsRef<Path>,
    batch: &PoseBatch,
    targets: &Targets,
    frames: &[usize],
    mut metadata: HashMap<String, String>,
) -> Result<()> {
    let path = path.as_ref();
    let n = batch.poses.len();
    if frames.len() != n {
        return Err(Error::shape("frames", n, frames.len()));
    }
    if targets.num_rows() != batch.layout.num_rows(targets.repr) {
        return Err(Error::shape("targets rows", batch.layout.num_rows(targets.repr), targets.num_rows()));
    }
    let (r, t) = pose_tensors(&batch.poses);
    let i64s = |v: &[usize]| -> Vec<u8> { v.iter().flat_map(|&o| (o as i64).to_le_bytes()).collect() };
    let rows = targets.num_rows();
    metadata.insert("repr".into(), targets.repr.as_str().into());
    let bytes = serialize(
        vec![
            ("R", Dtype::F64, vec![n, 3, 3], r),
            ("t", Dtype::F64, vec![n, 3], t),
            ("offsets", Dtype::I64, vec![batch.layout.offsets().len()], i64s(batch.layout.offsets())),
            ("frames", Dtype::I64, vec![n], i64s(frames)),
            (
                "targets",
                Dtype::F32,
                vec![rows, 3],
                targets.targets.iter().flat_map(|v| v.to_le_bytes()).collect(),
            ),
            ("mask", Dtype::F32, vec![rows], targets.mask.iter().flat_map(|v| v.to_le_bytes()).collect()),
        ],
        metadata,
        path,
    )?;
    write(path, &bytes)
}
