//! TUM RGB-D trajectories, `timestamp tx ty tz qx qy qz qw` per line: the camera-to-world
//! pose of the OpenCV optical frame (translation = camera centre, quaternion x y z w).
use super::{check_pose, data_lines, no_cameras, parse_error, parse_numbers, Rig, RigFormat, RigKind};
use crate::error::Result;
use crate::geometry::pose::{rotation_from_quaternion, Pose};
use glam::DVec3;
use std::path::Path;

const FIELDS: [&str; 8] = ["timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw"];

/// Parses a TUM trajectory; names = timestamps as written in the file.
pub fn parse_tum(text: &str, path: &Path) -> Result<Rig> {
    let mut poses = Vec::new();
    let mut names = Vec::new();
    for (line_no, line) in data_lines(text) {
        let toks: Vec<&str> = line.split_whitespace().collect();
        if toks.len() != 8 {
            return Err(parse_error(
                path,
                line_no,
                format!("expected 8 fields (timestamp tx ty tz qx qy qz qw), got {}", toks.len()),
            ));
        }
        let v = parse_numbers(&toks, path, line_no, &FIELDS)?;
        let r_c2w = rotation_from_quaternion(v[7], v[4], v[5], v[6])
            .map_err(|e| parse_error(path, line_no, e.to_string()))?;
        let pose = Pose::from_center(r_c2w.transpose(), DVec3::new(v[1], v[2], v[3]));
        check_pose(&pose, poses.len(), path, line_no)?;
        poses.push(pose);
        names.push(toks[0].to_string());
    }
    if poses.is_empty() {
        return Err(no_cameras(path));
    }
    Ok(Rig { poses, names, kind: RigKind::Trajectory, format: RigFormat::Tum })
}
