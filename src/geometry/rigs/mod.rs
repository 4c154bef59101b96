//! Loaders of real camera rigs: COLMAP `images.txt`, NeRF `transforms.json`, TUM RGB-D
//! trajectories and KITTI odometry poses. Every loader returns poses in the project's
//! convention (world-to-camera, OpenCV axes, [`Pose`]).
//!
//! Each `parse_*` function takes the file text and the path used in error messages, so the
//! parsers can be tested and fuzzed on strings. A malformed line is an
//! [`Error::Parse`] with its 1-based line number; parsers never panic.
use super::pose::Pose;
use crate::error::{Error, Result};
use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

mod colmap;
mod kitti;
mod nerf;
mod tum;

pub use colmap::parse_colmap_images;
pub use kitti::parse_kitti;
pub use nerf::parse_nerf_transforms;
pub use tum::parse_tum;

/// How the frames of a rig relate to each other; decides how sequences are sampled.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum RigKind {
    /// Independent views (a photo collection, an SfM reconstruction): any subset is fine.
    Unordered,
    /// A time-ordered trajectory: neighbouring frames are nearly identical, so sequences
    /// keep a minimum frame gap.
    Trajectory,
}

impl RigKind {
    /// `"unordered"` or `"trajectory"`.
    pub fn as_str(self) -> &'static str {
        match self {
            RigKind::Unordered => "unordered",
            RigKind::Trajectory => "trajectory",
        }
    }
}

impl fmt::Display for RigKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The file format a rig was read from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum RigFormat {
    /// COLMAP text model `images.txt`.
    Colmap,
    /// NeRF / instant-ngp `transforms.json`.
    Nerf,
    /// TUM RGB-D `groundtruth.txt`.
    Tum,
    /// KITTI odometry `poses/XX.txt`.
    Kitti,
}

impl RigFormat {
    /// The name used by `--format`: colmap, nerf, tum or kitti.
    pub fn as_str(self) -> &'static str {
        match self {
            RigFormat::Colmap => "colmap",
            RigFormat::Nerf => "nerf",
            RigFormat::Tum => "tum",
            RigFormat::Kitti => "kitti",
        }
    }

    /// The natural kind of a format's frames.
    pub fn kind(self) -> RigKind {
        match self {
            RigFormat::Colmap | RigFormat::Nerf => RigKind::Unordered,
            RigFormat::Tum | RigFormat::Kitti => RigKind::Trajectory,
        }
    }
}

impl fmt::Display for RigFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for RigFormat {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "colmap" => Ok(RigFormat::Colmap),
            "nerf" => Ok(RigFormat::Nerf),
            "tum" => Ok(RigFormat::Tum),
            "kitti" => Ok(RigFormat::Kitti),
            other => Err(Error::InvalidInput(format!(
                "unknown rig format {other:?} (expected colmap, nerf, tum or kitti)"
            ))),
        }
    }
}

/// A set of calibrated cameras read from a file.
#[derive(Clone, Debug, PartialEq)]
pub struct Rig {
    /// One pose per frame, in file order.
    pub poses: Vec<Pose>,
    /// One name per frame: the image name (COLMAP, NeRF), the timestamp as written (TUM),
    /// the zero-based line index (KITTI).
    pub names: Vec<String>,
    /// Unordered views or a trajectory (decides the sampling).
    pub kind: RigKind,
    /// The format the rig was read from.
    pub format: RigFormat,
}

impl Rig {
    /// Number of frames.
    pub fn len(&self) -> usize {
        self.poses.len()
    }
    /// True for a rig without frames (loaders never return one).
    pub fn is_empty(&self) -> bool {
        self.poses.is_empty()
    }
}

/// Reads a rig, detecting the format with [`detect_format`].
pub fn load_rig(path: impl AsRef<Path>) -> Result<Rig> {
    let path = path.as_ref();
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let format = detect_format(path, &text)?;
    parse_rig(&text, path, format)
}

/// Reads a rig of a known format.
pub fn load_rig_as(path: impl AsRef<Path>, format: RigFormat) -> Result<Rig> {
    let path = path.as_ref();
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    parse_rig(&text, path, format)
}

/// Parses rig text of a known format.
pub fn parse_rig(text: &str, path: &Path, format: RigFormat) -> Result<Rig> {
    match format {
        RigFormat::Colmap => parse_colmap_images(text, path),
        RigFormat::Nerf => parse_nerf_transforms(text, path),
        RigFormat::Tum => parse_tum(text, path),
        RigFormat::Kitti => parse_kitti(text, path),
    }
}

/// Detects the format of a rig file:
/// a file named `images.txt` → COLMAP; a `.json` file or text starting with `{` → NeRF;
/// otherwise the first data line (not blank, not `#`) decides: 8 numbers → TUM, 12 numbers
/// → KITTI, an integer id followed by 7 numbers, a camera id and a name → COLMAP.
pub fn detect_format(path: &Path, text: &str) -> Result<RigFormat> {
    let file_name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
    if file_name.eq_ignore_ascii_case("images.txt") {
        return Ok(RigFormat::Colmap);
    }
    let is_json_ext =
        path.extension().and_then(|e| e.to_str()).is_some_and(|e| e.eq_ignore_ascii_case("json"));
    if is_json_ext || text.trim_start().starts_with('{') {
        return Ok(RigFormat::Nerf);
    }
    let Some((line_no, line)) = data_lines(text).next() else {
        return Err(Error::Parse {
            path: path.to_path_buf(),
            line: 1,
            msg: "no data lines: cannot detect the rig format of an empty file".into(),
        });
    };
    let toks: Vec<&str> = line.split_whitespace().collect();
    let all_numbers = toks.iter().all(|t| t.parse::<f64>().is_ok());
    match toks.len() {
        8 if all_numbers => return Ok(RigFormat::Tum),
        12 if all_numbers => return Ok(RigFormat::Kitti),
        _ => {}
    }
    let colmap_like = toks.len() >= 10
        && toks[0].parse::<u64>().is_ok()
        && toks[1..8].iter().all(|t| t.parse::<f64>().is_ok())
        && toks[8].parse::<u64>().is_ok();
    if colmap_like {
        return Ok(RigFormat::Colmap);
    }
    Err(Error::Parse {
        path: path.to_path_buf(),
        line: line_no,
        msg: format!(
            "cannot detect the rig format from a line of {} fields (expected TUM: 8 numbers, KITTI: 12 numbers, COLMAP images.txt: ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, or a NeRF .json)",
            toks.len()
        ),
    })
}

/// Lines that carry data, with 1-based numbers: not blank, not a `#` comment.
pub(crate) fn data_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines().enumerate().filter_map(|(k, l)| {
        let t = l.trim();
        (!t.is_empty() && !t.starts_with('#')).then_some((k + 1, l))
    })
}

pub(crate) fn parse_error(path: &Path, line: usize, msg: impl Into<String>) -> Error {
    Error::Parse { path: path.to_path_buf(), line, msg: msg.into() }
}

/// Parses the whitespace-separated fields of a line as finite numbers.
pub(crate) fn parse_numbers(fields: &[&str], path: &Path, line: usize, names: &[&str]) -> Result<Vec<f64>> {
    fields
        .iter()
        .enumerate()
        .map(|(k, f)| {
            let name = names.get(k).copied().unwrap_or("value");
            match f.parse::<f64>() {
                Ok(v) if v.is_finite() => Ok(v),
                Ok(v) => Err(parse_error(path, line, format!("field {} ({name}) is not finite: {v}", k + 1))),
                Err(_) => {
                    Err(parse_error(path, line, format!("field {} ({name}) is not a number: {f:?}", k + 1)))
                }
            }
        })
        .collect()
}

/// Checks a parsed pose and turns a failure into a parse error on its line.
pub(crate) fn check_pose(pose: &Pose, index: usize, path: &Path, line: usize) -> Result<()> {
    pose.validate(index).map_err(|e| parse_error(path, line, e.to_string()))
}

pub(crate) fn no_cameras(path: &Path) -> Error {
    Error::InvalidInput(format!("{}: no camera poses found", path.display()))
}

/// A path for errors of string parsers that have no file.
pub fn string_path() -> PathBuf {
    PathBuf::from("<string>")
}
