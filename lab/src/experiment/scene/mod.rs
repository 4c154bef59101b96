//! Seeded scene families, camera rules and scene instances for the experiment.
//!
//! A *template* is the stand-in for an object category (orbit) or a landmark scene (facade):
//! a seeded shape with M landmarks. Templates come in a family, split once into training
//! templates and unseen test templates (`super::data`). Cameras are placed by the rig's rule:
//!
//! - `orbit` (CO3D-like): an object at the origin, cameras along a trajectory around it
//!   (a video's arc at varied radius and elevation), looking at it with a few degrees of
//!   jitter and roll. Optical axes meet near the object: where the paper finds pair-t
//!   helps most.
//! - `facade` (IMC-like): a large, roughly planar landmark, cameras in front of it at varied
//!   distances, optical axes nearly parallel or converging at small angles: where pair-t's
//!   meeting point is unstable and the paper prefers relative-t.
//! - a rig file: the file's camera layouts, with a landmark cloud placed where the rig's
//!   optical axes meet (rig_source.rs).
//!
//! A random similarity of the whole world is applied to every sequence, so neither absolute
//! poses nor landmark positions can be memorised; observations do not depend on it.
//!
//! This file holds the configuration, the scene types and the random draws they share;
//! templates.rs the templates, cameras.rs the camera rules, rig_source.rs the rig files.
mod cameras;
mod rig_source;
mod templates;

pub use cameras::{facade_cameras, orbit_track, randomise_world};
pub use rig_source::{
    nearest_to_axes, rig_cloud, rig_frames, RigCloud, RigSplit, RIG_MIN_FRAMES, RIG_TEST_FRACTION,
};
pub use templates::{cloud_template, facade_template, object_template, seeded_salt};

use glam::{DMat3, DQuat, DVec3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use std::fmt;
use std::path::PathBuf;
use std::str::FromStr;
use tgraph::geometry::pose::Pose;
use tgraph::{Error, Result};

/// Which rig the experiment runs on (`--rig orbit|facade|FILE`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum RigChoice {
    /// CO3D-like: cameras around an object.
    Orbit,
    /// IMC-like: cameras in front of a large planar landmark.
    Facade,
    /// A real rig file in any format of [`tgraph::geometry::rigs`].
    File(PathBuf),
}

impl RigChoice {
    /// `orbit`, `facade`, or the file name (used in tables, JSON and file names).
    pub fn name(&self) -> String {
        match self {
            RigChoice::Orbit => "orbit".into(),
            RigChoice::Facade => "facade".into(),
            RigChoice::File(p) => p.display().to_string(),
        }
    }

    /// A short name without path separators (for output file names).
    pub fn slug(&self) -> String {
        match self {
            RigChoice::File(p) => {
                let stem = p.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_default();
                let clean: String = stem
                    .chars()
                    .map(|c| if c.is_ascii_alphanumeric() || c == '-' { c } else { '_' })
                    .collect();
                if clean.is_empty() {
                    "rig".into()
                } else {
                    clean
                }
            }
            other => other.name(),
        }
    }
}

impl fmt::Display for RigChoice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.name())
    }
}

impl FromStr for RigChoice {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "orbit" => Ok(RigChoice::Orbit),
            "facade" => Ok(RigChoice::Facade),
            "" => Err(Error::InvalidInput("empty rig name (expected orbit, facade or a file)".into())),
            path => Ok(RigChoice::File(PathBuf::from(path))),
        }
    }
}

/// Parameters of the scenes (all rigs). Defaults are documented in `docs/experiment.md`;
/// they were chosen on the baseline alone.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct SceneConfig {
    /// Landmarks per template, M (the observation vector has 3M numbers).
    pub landmarks: usize,
    /// Per-instance jitter of each landmark around its template position, in units of the
    /// object / facade size (σ of a Gaussian).
    pub landmark_jitter: f64,
    /// How the landmark slots of a family's templates relate. `Some(σ)`: slot k of every
    /// template sits at the family's canonical place k (orbit: a direction on the object,
    /// facade: a point of the facade in relative width and height), displaced per template
    /// by a Gaussian of σ (in template-size units: the unit sphere of the orbit objects, the
    /// facade's half-width) — like category-level keypoints, a single view suggests its pose
    /// and an unseen template makes that suggestion inexact. `None`: every template draws
    /// its slots independently (slot k of two templates are unrelated points).
    /// This value is the orbit family's.
    pub orbit_slot_jitter: Option<f64>,
    /// The facade family's slot jitter (as [`SceneConfig::orbit_slot_jitter`]).
    pub facade_slot_jitter: Option<f64>,
    /// Per-instance, per-axis scale of the template, drawn uniformly from this range.
    pub shape_scale: (f64, f64),
    /// Horizontal field of view in degrees (the vertical one follows a 4:3 image).
    pub fov_deg: f64,
    /// Orbit: only landmarks on the side facing the camera are visible (back-face test).
    pub self_occlusion: bool,
    /// Orbit: camera distance to the object centre, in object radii.
    pub orbit_radius: (f64, f64),
    /// Orbit: camera elevation above the object's equator, degrees.
    pub orbit_elevation_deg: (f64, f64),
    /// Orbit: share of a full circle one trajectory covers, drawn from this range.
    pub orbit_arc: (f64, f64),
    /// Orbit: aim jitter (yaw / pitch away from the object centre, σ per axis), degrees.
    pub orbit_jitter_deg: f64,
    /// Orbit: amplitude of the slow radius variation along a trajectory, as a share of the
    /// radius range `orbit_radius` (each trajectory draws its amplitude uniformly in
    /// [0, this]; the radius stays within the range).
    pub orbit_radius_wobble: f64,
    /// Orbit: roll about the optical axis, uniform in ± this many degrees.
    pub orbit_roll_deg: f64,
    /// Facade: camera distance from the facade, in facade half-widths.
    pub facade_distance: (f64, f64),
    /// Facade: lateral camera spread (|x| ≤ this), in facade half-widths.
    pub facade_spread: f64,
    /// Facade: share of cameras whose axis is (nearly) perpendicular to the facade; the rest
    /// aim at a random point on it (axes converging at small angles).
    pub facade_parallel_share: f64,
    /// Facade: aim jitter, degrees.
    pub facade_jitter_deg: f64,
    /// Facade: roll, uniform in ± this many degrees.
    pub facade_roll_deg: f64,
    /// Apply a random similarity (rotation, translation, scale) to every sequence's world.
    pub random_world: bool,
}

impl Default for SceneConfig {
    fn default() -> Self {
        SceneConfig {
            landmarks: 48,
            landmark_jitter: 0.03,
            orbit_slot_jitter: DEFAULT_ORBIT_SLOT_JITTER,
            facade_slot_jitter: DEFAULT_FACADE_SLOT_JITTER,
            shape_scale: (0.8, 1.25),
            fov_deg: 55.0,
            self_occlusion: true,
            orbit_radius: (2.5, 4.0),
            orbit_elevation_deg: (-10.0, 50.0),
            orbit_arc: (0.6, 1.0),
            orbit_jitter_deg: DEFAULT_ORBIT_JITTER_DEG,
            orbit_radius_wobble: DEFAULT_ORBIT_RADIUS_WOBBLE,
            orbit_roll_deg: 5.0,
            facade_distance: (2.0, 5.0),
            facade_spread: 1.0,
            facade_parallel_share: 0.5,
            facade_jitter_deg: 4.0,
            facade_roll_deg: 3.0,
            random_world: true,
        }
    }
}

impl SceneConfig {
    /// Checks ranges (positive sizes, ordered intervals, finite numbers).
    pub fn validate(&self) -> Result<()> {
        if self.landmarks == 0 {
            return Err(Error::InvalidInput("a scene needs at least one landmark".into()));
        }
        let ranges = [
            ("shape_scale", self.shape_scale),
            ("orbit_radius", self.orbit_radius),
            ("orbit_elevation_deg", self.orbit_elevation_deg),
            ("orbit_arc", self.orbit_arc),
            ("facade_distance", self.facade_distance),
        ];
        for (what, (lo, hi)) in ranges {
            if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
                return Err(Error::InvalidInput(format!(
                    "{what} must be a finite range lo ≤ hi, got ({lo}, {hi})"
                )));
            }
        }
        if self.shape_scale.0 <= 0.0 || self.orbit_radius.0 <= 2.0 || self.facade_distance.0 <= 0.0 {
            return Err(Error::InvalidInput(
                "shape scale and facade distance must be > 0, orbit radius > 2 (outside every object: at most 1.9 object radii)".into(),
            ));
        }
        if !(self.orbit_arc.0 > 0.0 && self.orbit_arc.1 <= 1.0) {
            return Err(Error::InvalidInput("orbit arc must lie in (0, 1]".into()));
        }
        if !(self.fov_deg > 1.0 && self.fov_deg < 170.0) {
            return Err(Error::InvalidInput(format!(
                "field of view must lie in (1°, 170°), got {}",
                self.fov_deg
            )));
        }
        for s in [self.orbit_slot_jitter, self.facade_slot_jitter].into_iter().flatten() {
            if !(s.is_finite() && s >= 0.0) {
                return Err(Error::InvalidInput(format!("the slot jitter must be finite and ≥ 0, got {s}")));
            }
        }
        let finite = [
            self.landmark_jitter,
            self.orbit_jitter_deg,
            self.orbit_radius_wobble,
            self.orbit_roll_deg,
            self.facade_spread,
            self.facade_parallel_share,
            self.facade_jitter_deg,
            self.facade_roll_deg,
        ];
        if finite.iter().any(|v| !v.is_finite() || *v < 0.0) {
            return Err(Error::InvalidInput(
                "scene jitters, spreads and shares must be finite and ≥ 0".into(),
            ));
        }
        Ok(())
    }

    /// `(tan(fov_x / 2), tan(fov_y / 2))` of a 4:3 image.
    pub fn tan_half_fov(&self) -> (f64, f64) {
        let tx = (self.fov_deg.to_radians() / 2.0).tan();
        (tx, tx * 0.75)
    }
}

/// Cameras and the landmarks they observe (one trajectory, one facade's camera set, or one
/// sequence).
#[derive(Clone, Debug)]
pub struct Scene {
    /// Ground-truth poses.
    pub poses: Vec<Pose>,
    /// Landmark positions in the same frame.
    pub landmarks: Vec<DVec3>,
    /// Outward surface normals, when landmarks sit on an opaque surface (back-face test).
    pub normals: Option<Vec<DVec3>>,
    /// The scene centre (the `--host mlp` baseline normalises translations by camera 0's
    /// distance to it).
    pub anchor: DVec3,
}

/// One template: a shape with M landmarks (and normals for the orbit objects).
#[derive(Clone, Debug)]
pub struct Template {
    /// Landmark positions, object / facade frame.
    pub points: Vec<DVec3>,
    /// Outward normals (orbit only).
    pub normals: Option<Vec<DVec3>>,
    /// Facade height (the facade spans x ∈ [−1, 1], z ∈ [0, height]); 0 for objects.
    pub height: f64,
}

impl Template {
    /// The template with one instance's per-axis scale and per-landmark jitter (normals
    /// transformed to match): a CO3D object of the category.
    pub fn instance(&self, cfg: &SceneConfig, rng: &mut ChaCha8Rng) -> Instance {
        let (lo, hi) = cfg.shape_scale;
        let s = DVec3::new(rng.random_range(lo..=hi), rng.random_range(lo..=hi), rng.random_range(lo..=hi));
        let j = cfg.landmark_jitter;
        let pts = self.points.iter().map(|p| *p * s + j * gaussian3(rng)).collect();
        // Scaling points by S maps surface normals by S⁻¹ (then renormalised).
        let normals = self.normals.as_ref().map(|ns| ns.iter().map(|v| (*v / s).normalize_or(*v)).collect());
        Instance { points: pts, normals }
    }
}

/// One instance of a template ([`Template::instance`]).
#[derive(Clone, Debug, PartialEq)]
pub struct Instance {
    /// The landmarks, in the template's frame.
    pub points: Vec<DVec3>,
    /// Their surface normals, where the template has them.
    pub normals: Option<Vec<DVec3>>,
}

/// The defaults of [`SceneConfig::orbit_slot_jitter`] per family (chosen on the baseline alone;
/// see docs/experiment.md, calibration).
pub const DEFAULT_ORBIT_SLOT_JITTER: Option<f64> = Some(0.5);
/// See [`DEFAULT_ORBIT_SLOT_JITTER`].
pub const DEFAULT_FACADE_SLOT_JITTER: Option<f64> = Some(0.05);
/// The orbit family's aim jitter (data version 3: chosen on the pair-t spread statistic of
/// real handheld captures, docs/experiment.md, protocol amendment 1).
pub const DEFAULT_ORBIT_JITTER_DEG: f64 = 5.0;
/// The orbit family's radius wobble (see [`DEFAULT_ORBIT_JITTER_DEG`]).
pub const DEFAULT_ORBIT_RADIUS_WOBBLE: f64 = 1.0;

/// Largest n a sequence may have (RelPose++ evaluates n = 2..8).
pub const MAX_VIEWS: usize = 8;

fn outer(a: DVec3, b: DVec3) -> DMat3 {
    DMat3::from_cols(a * b.x, a * b.y, a * b.z)
}

/// A uniformly distributed rotation (Shoemake's method).
pub fn random_rotation(rng: &mut ChaCha8Rng) -> DMat3 {
    let (u1, u2, u3): (f64, f64, f64) = (rng.random(), rng.random(), rng.random());
    let tau = std::f64::consts::TAU;
    let (a, b) = ((1.0 - u1).sqrt(), u1.sqrt());
    let q = DQuat::from_xyzw(
        a * (tau * u2).sin(),
        a * (tau * u2).cos(),
        b * (tau * u3).sin(),
        b * (tau * u3).cos(),
    );
    DMat3::from_quat(q.normalize())
}

/// A standard normal sample (Box–Muller; rand 0.9 alone has no normal distribution).
pub fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>(); // (0, 1]: ln never sees 0
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

fn gaussian3(rng: &mut ChaCha8Rng) -> DVec3 {
    DVec3::new(gaussian(rng), gaussian(rng), gaussian(rng))
}

fn unit(rng: &mut ChaCha8Rng) -> DVec3 {
    loop {
        if let Some(u) = gaussian3(rng).try_normalize() {
            return u;
        }
    }
}
