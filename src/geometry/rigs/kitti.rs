//! KITTI odometry poses: 12 numbers per line, the camera-to-world matrix `[R | C]` (3×4,
//! row-major) of each frame, OpenCV camera axes, world = the first camera's frame.
use super::{check_pose, data_lines, no_cameras, parse_error, parse_numbers, Rig, RigFormat, RigKind};
use crate::error::Result;
use crate::geometry::pose::{mat3_from_rows, Pose};
use glam::DVec3;
use std::path::Path;

const FIELDS: [&str; 12] = ["r00", "r01", "r02", "tx", "r10", "r11", "r12", "ty", "r20", "r21", "r22", "tz"];

/// Parses a KITTI pose file; names = zero-based frame indices ("000000", …).
pub fn parse_kitti(text: &str, path: &Path) -> Result<Rig> {
    let mut poses = Vec::new();
    let mut names = Vec::new();
    for (line_no, line) in data_lines(text) {
        let toks: Vec<&str> = line.split_whitespace().collect();
        if toks.len() != 12 {
            return Err(parse_error(
                path,
                line_no,
                format!(
                    "expected 12 numbers (a 3x4 camera-to-world matrix, row-major), got {} fields",
                    toks.len()
                ),
            ));
        }
        let v = parse_numbers(&toks, path, line_no, &FIELDS)?;
        let r_c2w = mat3_from_rows([[v[0], v[1], v[2]], [v[4], v[5], v[6]], [v[8], v[9], v[10]]]);
        let pose = Pose::from_center(r_c2w.transpose(), DVec3::new(v[3], v[7], v[11]));
        check_pose(&pose, poses.len(), path, line_no)?;
        names.push(format!("{:06}", poses.len()));
        poses.push(pose);
    }
    if poses.is_empty() {
        return Err(no_cameras(path));
    }
    Ok(Rig { poses, names, kind: RigKind::Trajectory, format: RigFormat::Kitti })
}
