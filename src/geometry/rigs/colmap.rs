//! COLMAP text model, `images.txt`.
//!
//! ```text
//! # Image list with two lines of data per image:
//! #   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME
//! #   POINTS2D[] as (X, Y, POINT3D_ID)
//! 1 0.85 0.01 0.50 -0.14 -0.73 1.02 3.74 1 a.jpg
//! 2362.39 248.498 58396 1784.7 268.254 -1
//! 2 0.86 0.02 0.49 -0.13 -0.70 1.00 3.70 1 b.jpg
//!
//! ```
//! The quaternion and translation are world-to-camera with OpenCV axes, exactly our
//! convention. The classic pitfall: the 2D-points line of an image without observations is
//! EMPTY but still present, so blank lines cannot simply be skipped. The parser therefore
//! always consumes the line after an image line as its points line, whatever it holds.
use super::{check_pose, no_cameras, parse_error, parse_numbers, Rig, RigFormat, RigKind};
use crate::error::Result;
use crate::geometry::pose::{rotation_from_quaternion, Pose};
use std::collections::HashSet;
use std::path::Path;

const FIELDS: [&str; 9] = ["IMAGE_ID", "QW", "QX", "QY", "QZ", "TX", "TY", "TZ", "CAMERA_ID"];

/// Parses a COLMAP `images.txt`; frames in file order, names = image names.
pub fn parse_colmap_images(text: &str, path: &Path) -> Result<Rig> {
    let mut poses = Vec::new();
    let mut names = Vec::new();
    let mut ids = HashSet::new();
    // Comments may appear anywhere; blank lines are only skipped where an image line is
    // expected (between records), never where the points line is.
    let mut lines =
        text.lines().enumerate().map(|(k, l)| (k + 1, l)).filter(|(_, l)| !l.trim_start().starts_with('#'));
    while let Some((line_no, line)) = lines.next() {
        let toks: Vec<&str> = line.split_whitespace().collect();
        if toks.is_empty() {
            continue;
        }
        if toks.len() < 10 {
            return Err(parse_error(
                path,
                line_no,
                format!(
                    "image line has {} fields, expected 10: IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME",
                    toks.len()
                ),
            ));
        }
        let v = parse_numbers(&toks[..9], path, line_no, &FIELDS)?;
        for (k, name) in [(0usize, "IMAGE_ID"), (8, "CAMERA_ID")] {
            if toks[k].parse::<u64>().is_err() {
                return Err(parse_error(
                    path,
                    line_no,
                    format!("{name} must be a non-negative integer, got {:?}", toks[k]),
                ));
            }
        }
        if !ids.insert(toks[0]) {
            return Err(parse_error(path, line_no, format!("duplicate IMAGE_ID {}", toks[0])));
        }
        let r = rotation_from_quaternion(v[1], v[2], v[3], v[4])
            .map_err(|e| parse_error(path, line_no, e.to_string()))?;
        let pose = Pose::new(r, glam::DVec3::new(v[5], v[6], v[7]));
        check_pose(&pose, poses.len(), path, line_no)?;
        poses.push(pose);
        // Names with spaces are written verbatim by COLMAP; keep everything after CAMERA_ID.
        names.push(toks[9..].join(" "));

        // The points line: present even when empty; absent only at the very end of file.
        if let Some((pl_no, pl)) = lines.next() {
            let n = pl.split_whitespace().count();
            if n % 3 != 0 {
                return Err(parse_error(
                    path,
                    pl_no,
                    format!(
                        "2D points line of image {} has {n} fields, not a multiple of 3 (X Y POINT3D_ID); is the (possibly empty) points line missing?",
                        toks[0]
                    ),
                ));
            }
        }
    }
    if poses.is_empty() {
        return Err(no_cameras(path));
    }
    Ok(Rig { poses, names, kind: RigKind::Unordered, format: RigFormat::Colmap })
}
