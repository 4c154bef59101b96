//! safetensors files of pose batches and targets, the interchange format of the CLI and of
//! the parity runner.
//!
//! A pose batch holds `R` `[N, 3, 3]` (row-major world-to-camera rotations, f32 or f64),
//! `t` `[N, 3]` (f32 or f64) and `offsets` `[B+1]` (i64, i32 accepted) — docs/spec.md §1 layout.
//! A targets file adds `targets` f32 `[R, 3]`, `mask` f32 `[R]` and `frames` i64 `[N]` (the
//! rig frame of every camera), with metadata `repr`.
use super::pose::{mat3_from_rows, mat3_to_rows, Pose};
use super::targets::Targets;
use crate::batch::BatchLayout;
use crate::error::{Error, Result};
use crate::io::{TensorFile, TensorWriter};
use glam::DVec3;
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

/// Reads a pose batch from a safetensors file (see the module doc for the layout).
pub fn read_pose_batch(path: impl AsRef<Path>) -> Result<PoseBatch> {
    pose_batch(&TensorFile::read(path)?)
}

/// Decodes a pose batch from safetensors bytes; `path` is used in errors only.
pub fn parse_pose_batch(bytes: &[u8], path: &Path) -> Result<PoseBatch> {
    pose_batch(&TensorFile::parse(bytes, path)?)
}

fn pose_batch(f: &TensorFile) -> Result<PoseBatch> {
    let (r_shape, r) = f.f64("R")?;
    let (t_shape, t) = f.f64("t")?;
    let (o_shape, offsets) = f.i64("offsets")?;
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

/// `R` f64 `[N, 3, 3]`, `t` f64 `[N, 3]` and `offsets` i64 `[B+1]` of a batch.
fn pose_writer(batch: &PoseBatch) -> TensorWriter {
    let n = batch.poses.len();
    let r: Vec<f64> = batch.poses.iter().flat_map(|p| mat3_to_rows(p.r).into_iter().flatten()).collect();
    let t: Vec<f64> = batch.poses.iter().flat_map(|p| p.t.to_array()).collect();
    let offsets: Vec<i64> = batch.layout.offsets().iter().map(|&o| o as i64).collect();
    let mut w = TensorWriter::new();
    w.f64("R", &[n, 3, 3], &r).f64("t", &[n, 3], &t).i64("offsets", &[offsets.len()], &offsets);
    w
}

/// Writes a pose batch (`R` f64, `t` f64, `offsets` i64), atomically.
pub fn write_pose_batch(path: impl AsRef<Path>, batch: &PoseBatch) -> Result<()> {
    pose_writer(batch).write(path)
}

/// Writes poses, layout, targets and the frames they came from (atomically); `metadata`
/// gets `repr` added.
pub fn write_targets(
    path: impl AsRef<Path>,
    batch: &PoseBatch,
    targets: &Targets,
    frames: &[usize],
    metadata: HashMap<String, String>,
) -> Result<()> {
    let n = batch.poses.len();
    if frames.len() != n {
        return Err(Error::shape("frames", n, frames.len()));
    }
    if targets.num_rows() != batch.layout.num_rows(targets.repr) {
        return Err(Error::shape("targets rows", batch.layout.num_rows(targets.repr), targets.num_rows()));
    }
    let rows = targets.num_rows();
    let frames: Vec<i64> = frames.iter().map(|&f| f as i64).collect();
    let mut w = pose_writer(batch);
    w.i64("frames", &[n], &frames).f32("targets", &[rows, 3], &targets.targets).f32(
        "mask",
        &[rows],
        &targets.mask,
    );
    for (k, v) in metadata {
        w.meta(&k, v);
    }
    w.meta("repr", targets.repr.as_str());
    w.write(path)
}
