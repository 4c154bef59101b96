//! NeRF / instant-ngp `transforms.json`: `frames[k].transform_matrix` is the 4×4
//! camera-to-world matrix with OpenGL camera axes (x right, y up, looking along −z); OpenCV
//! axes are `c2w · diag(1, −1, −1, 1)` ([`Pose::from_c2w_opengl`]).
use super::{check_pose, no_cameras, parse_error, Rig, RigFormat, RigKind};
use crate::error::Result;
use crate::geometry::pose::Pose;
use glam::{DMat4, DVec4};
use serde::Deserialize;
use std::path::Path;

#[derive(Deserialize)]
struct Transforms {
    frames: Vec<Frame>,
}

#[derive(Deserialize)]
struct Frame {
    #[serde(default)]
    file_path: Option<String>,
    transform_matrix: Vec<[f64; 4]>,
}

/// serde_json puts " at line L column C" into its messages; the line goes into the error's
/// own field, so keep the column only.
fn json_error(e: &serde_json::Error, path: &Path) -> crate::error::Error {
    let full = e.to_string();
    let suffix = format!(" at line {} column {}", e.line(), e.column());
    let msg = full.strip_suffix(&suffix).unwrap_or(&full);
    parse_error(path, e.line().max(1), format!("{msg} (column {}, invalid transforms.json)", e.column()))
}

/// 1-based line of the k-th `"transform_matrix"` key, for errors found after deserialising.
fn matrix_line(text: &str, k: usize) -> usize {
    text.match_indices("\"transform_matrix\"")
        .nth(k)
        .map(|(pos, _)| text[..pos].matches('\n').count() + 1)
        .unwrap_or(1)
}

/// Parses a NeRF `transforms.json`; frames in file order, names = `file_path` (or
/// `frame K` when absent).
pub fn parse_nerf_transforms(text: &str, path: &Path) -> Result<Rig> {
    let parsed: Transforms = serde_json::from_str(text).map_err(|e| json_error(&e, path))?;
    let mut poses = Vec::with_capacity(parsed.frames.len());
    let mut names = Vec::with_capacity(parsed.frames.len());
    for (k, frame) in parsed.frames.iter().enumerate() {
        let m = &frame.transform_matrix;
        let line = || matrix_line(text, k);
        if !(m.len() == 3 || m.len() == 4) {
            return Err(parse_error(
                path,
                line(),
                format!("frame {k}: transform_matrix has {} rows, expected 4 (or 3)", m.len()),
            ));
        }
        if m.len() == 4 {
            let dev = (DVec4::from_array(m[3]) - DVec4::W).abs().max_element();
            if dev.is_nan() || dev > 1e-6 {
                return Err(parse_error(
                    path,
                    line(),
                    format!(
                        "frame {k}: the last row of transform_matrix is {:?}, expected [0, 0, 0, 1]",
                        m[3]
                    ),
                ));
            }
        }
        // The rows as written → glam columns: build the transpose from rows, then transpose.
        let c2w = DMat4::from_cols(
            DVec4::from_array(m[0]),
            DVec4::from_array(m[1]),
            DVec4::from_array(m[2]),
            DVec4::W,
        )
        .transpose();
        let pose = Pose::from_c2w_opengl(c2w);
        check_pose(&pose, k, path, line())?;
        poses.push(pose);
        names.push(frame.file_path.clone().unwrap_or_else(|| format!("frame {k}")));
    }
    if poses.is_empty() {
        return Err(no_cameras(path));
    }
    Ok(Rig { poses, names, kind: RigKind::Unordered, format: RigFormat::Nerf })
}
