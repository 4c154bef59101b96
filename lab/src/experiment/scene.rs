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
//!   optical axes meet (see `rig_source` in this file).
//!
//! A random similarity of the whole world is applied to every sequence, so neither absolute
//! poses nor landmark positions can be memorised; observations do not depend on it.
use glam::{DMat3, DQuat, DVec3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::fmt;
use std::path::PathBuf;
use std::str::FromStr;
use tgraph::geometry::pose::Pose;
use tgraph::geometry::rigs::{Rig, RigKind};
use tgraph::geometry::sample::{split_frames, SampleOptions, DEFAULT_MIN_GAP};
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

/// Seed of template `index` of a family (`salt` tells the families apart).
fn template_rng(salt: u64, index: usize) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(salt ^ (index as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15))
}

const ORBIT_SALT: u64 = 0x7e3a_11d0;
const FACADE_SALT: u64 = 0xfa_cade;
const CLOUD_SALT: u64 = 0xc1_0d;
const FACADE_FAMILY_SALT: u64 = 0xfa_ca11;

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

/// A family's realisation for data seed `data_seed`: 0 keeps the salt as it is (data
/// version 2's templates), every other seed gives unrelated templates.
pub fn seeded_salt(salt: u64, data_seed: u64) -> u64 {
    salt ^ data_seed.wrapping_mul(0xd1b5_4a32_d192_ed03)
}

/// Orbit template `index`: M points on a lumpy, upright ellipsoid — semi-axes, overall size
/// and three radial bumps (frequency, direction, phase, amplitude) all drawn per template —
/// with outward normals for the back-face test. Slot k's direction is the family's
/// direction k displaced by `slot_jitter` (see [`SceneConfig::orbit_slot_jitter`]), or drawn
/// independently.
pub fn object_template(index: usize, m: usize, slot_jitter: Option<f64>, data_seed: u64) -> Template {
    let mut rng = template_rng(seeded_salt(ORBIT_SALT, data_seed), index);
    let size = rng.random_range(0.7..=1.1);
    let axes = size * DVec3::new(1.0, rng.random_range(0.5..=1.0), rng.random_range(0.4..=0.9));
    let bumps: Vec<(DVec3, f64, f64)> = (0..3)
        .map(|_| {
            let k = unit(&mut rng) * rng.random_range(1.0..=4.0);
            (k, rng.random_range(0.0..std::f64::consts::TAU), rng.random_range(0.0..=0.12))
        })
        .collect();
    let bump = |d: DVec3| 1.0 + bumps.iter().map(|(k, ph, a)| a * (k.dot(d) + ph).sin()).sum::<f64>();
    let mut points = Vec::with_capacity(m);
    let mut normals = Vec::with_capacity(m);
    for k in 0..m {
        let d = match slot_jitter {
            Some(s) => (fibonacci_direction(k, m) + s * gaussian3(&mut rng)).normalize_or(DVec3::Z),
            None => unit(&mut rng),
        };
        let p = d * axes * bump(d);
        // Normal of the unbumped ellipsoid at p; the bumps are gentle enough that it points
        // outwards everywhere.
        normals.push((p / (axes * axes)).normalize_or(d));
        points.push(p);
    }
    Template { points, normals: Some(normals), height: 0.0 }
}

/// Direction k of M spread evenly over the sphere (the golden-angle spiral): the orbit
/// family's canonical slot directions.
fn fibonacci_direction(k: usize, m: usize) -> DVec3 {
    let z = 1.0 - (2.0 * k as f64 + 1.0) / m.max(1) as f64;
    let r = (1.0 - z * z).max(0.0).sqrt();
    let phi = k as f64 * std::f64::consts::PI * (3.0 - 5f64.sqrt());
    DVec3::new(r * phi.cos(), r * phi.sin(), z)
}

/// Facade template `index`: M points on x ∈ [−1, 1], z ∈ [0, h] (h drawn per scene) with a
/// per-scene relief (bays and a cornice: y offsets up to ±0.15). Slot k sits at the family's
/// place k (relative width and height, fixed for the family) displaced by `slot_jitter`
/// half-widths, or is drawn independently.
pub fn facade_template(index: usize, m: usize, slot_jitter: Option<f64>, data_seed: u64) -> Template {
    let mut rng = template_rng(seeded_salt(FACADE_SALT, data_seed), index);
    let height = rng.random_range(0.8..=1.6);
    let bays = rng.random_range(2..=6) as f64;
    let depth = rng.random_range(0.02..=0.15);
    let cornice = rng.random_range(0.6..=0.95) * height;
    let mut family = template_rng(FACADE_FAMILY_SALT, 0);
    let points = (0..m)
        .map(|_| {
            let (x, z) = match slot_jitter {
                Some(s) => {
                    let (x0, t0): (f64, f64) =
                        (family.random_range(-1.0..=1.0), family.random_range(0.0..=1.0));
                    let x = (x0 + s * gaussian(&mut rng)).clamp(-1.0, 1.0);
                    let z = (t0 * height + s * gaussian(&mut rng)).clamp(0.0, height);
                    (x, z)
                }
                None => (rng.random_range(-1.0..=1.0), rng.random_range(0.0..=height)),
            };
            let bay = depth * (std::f64::consts::PI * bays * (x + 1.0) / 2.0).sin().signum();
            let y = if z > cornice { -depth } else { bay } + rng.random_range(-0.02..=0.02);
            DVec3::new(x, y, z)
        })
        .collect();
    Template { points, normals: None, height }
}

/// A real rig's landmarks: a unit Gaussian cloud (σ = 0.5, so about 95 % within the unit
/// radius the rig scales it to).
pub fn cloud_template(m: usize, data_seed: u64) -> Template {
    let mut rng = template_rng(seeded_salt(CLOUD_SALT, data_seed), 0);
    Template { points: (0..m).map(|_| 0.5 * gaussian3(&mut rng)).collect(), normals: None, height: 0.0 }
}

/// One orbit trajectory of `frames` cameras around an instance of `template` (upright,
/// random yaw): an arc of `orbit_arc` of a circle at a base elevation with a slow wobble,
/// the radius varying slowly (by up to `orbit_radius_wobble` of the radius range), aim
/// jitter and roll per frame.
pub fn orbit_track(
    template: &Template,
    cfg: &SceneConfig,
    frames: usize,
    rng: &mut ChaCha8Rng,
) -> Result<Scene> {
    let Instance { points, normals } = template.instance(cfg, rng);
    let normals = if cfg.self_occlusion { normals } else { None };
    // The object's own orientation: upright (CO3D objects stand on the ground), random yaw.
    let yaw = DMat3::from_rotation_z(rng.random_range(0.0..std::f64::consts::TAU));
    let landmarks: Vec<DVec3> = points.into_iter().map(|p| yaw * p).collect();
    let normals = normals.map(|ns| ns.into_iter().map(|v| yaw * v).collect());
    let tau = std::f64::consts::TAU;
    let az0 = rng.random_range(0.0..tau);
    let arc = tau * rng.random_range(cfg.orbit_arc.0..=cfg.orbit_arc.1);
    let (elo, ehi) = cfg.orbit_elevation_deg;
    let el0 = rng.random_range(elo..=ehi);
    let el_amp = 0.25 * (ehi - elo) * rng.random::<f64>();
    let (rlo, rhi) = cfg.orbit_radius;
    let r0 = rng.random_range(rlo..=rhi);
    let r_amp = cfg.orbit_radius_wobble * (rhi - rlo) * rng.random::<f64>();
    let phase = rng.random_range(0.0..tau);
    let mut poses = Vec::with_capacity(frames);
    for f in 0..frames {
        let u = f as f64 / frames.max(1) as f64;
        let az = az0 + arc * u;
        let el = (el0 + el_amp * (tau * u + phase).sin()).clamp(elo, ehi).to_radians();
        let r = (r0 + r_amp * (2.0 * tau * u + phase).cos()).clamp(rlo, rhi);
        let eye = r * DVec3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
        poses.push(aimed(eye, DVec3::ZERO, DVec3::Z, cfg.orbit_jitter_deg, cfg.orbit_roll_deg, rng)?);
    }
    Ok(Scene { poses, landmarks, normals, anchor: DVec3::ZERO })
}

/// A facade scene's fixed camera set: `cameras` cameras in front of the facade (y < 0,
/// looking towards +y), at varied distance, offset and height; a share of them perpendicular
/// to the facade, the rest aimed at a random point of it.
pub fn facade_cameras(
    template: &Template,
    cfg: &SceneConfig,
    cameras: usize,
    rng: &mut ChaCha8Rng,
) -> Result<Scene> {
    let h = template.height;
    let anchor = DVec3::new(0.0, 0.0, 0.5 * h);
    let mut poses = Vec::with_capacity(cameras);
    for _ in 0..cameras {
        let d = rng.random_range(cfg.facade_distance.0..=cfg.facade_distance.1);
        let x = rng.random_range(-cfg.facade_spread..=cfg.facade_spread);
        let z = rng.random_range(0.1..=0.5) * h;
        let eye = DVec3::new(x, -d, z);
        let target = if rng.random_bool(cfg.facade_parallel_share.clamp(0.0, 1.0)) {
            // Axis perpendicular to the facade (parallel to every other such axis).
            eye + DVec3::new(0.0, d, 0.0)
        } else {
            DVec3::new(rng.random_range(-0.6..=0.6), 0.0, rng.random_range(0.25..=0.75) * h)
        };
        poses.push(aimed(eye, target, DVec3::Z, cfg.facade_jitter_deg, cfg.facade_roll_deg, rng)?);
    }
    Ok(Scene { poses, landmarks: template.points.clone(), normals: None, anchor })
}

/// Where a real rig's landmark cloud goes and how large it is: the point where the rig's
/// optical axes meet best (least squares over all frames), radius a third of the median
/// camera distance to it. For nearly parallel axes the least-squares point is ill-posed;
/// then (or when it lies behind most cameras) the cloud goes in front of the mean camera,
/// at a distance of twice the rig's extent.
pub fn rig_cloud(rig: &Rig) -> RigCloud {
    let centers: Vec<DVec3> = rig.poses.iter().map(Pose::center).collect();
    let mean_c = centers.iter().copied().sum::<DVec3>() / centers.len().max(1) as f64;
    let extent = centers.iter().map(|c| (*c - mean_c).length()).fold(0.0, f64::max).max(1e-6);
    let mean_axis = rig.poses.iter().map(Pose::axis).sum::<DVec3>().normalize_or(DVec3::Z);
    let fallback = mean_c + 2.0 * extent * mean_axis;
    let center = match nearest_to_axes(&rig.poses, 1e-6) {
        Some(x) if 2 * rig.poses.iter().filter(|p| p.transform_point(x).z > 0.0).count() > rig.len() => x,
        _ => fallback,
    };
    let mut dist: Vec<f64> = centers.iter().map(|c| (*c - center).length()).collect();
    dist.sort_by(f64::total_cmp);
    let median = dist.get(dist.len() / 2).copied().unwrap_or(1.0).max(1e-6);
    RigCloud { center, radius: median / 3.0 }
}

/// Where a real rig's landmark cloud goes ([`rig_cloud`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RigCloud {
    /// The cloud's centre, in the rig's world frame.
    pub center: DVec3,
    /// Its radius: the unit template cloud is scaled by it.
    pub radius: f64,
}

/// The point nearest to all optical axes, `Σ (I − d dᵀ) x = Σ (I − d dᵀ) C`, or `None`
/// when the system's smallest eigenvalue per camera is below `min_eig` (nearly parallel
/// axes: the point is ill-posed).
pub fn nearest_to_axes(poses: &[Pose], min_eig: f64) -> Option<DVec3> {
    let mut a = DMat3::ZERO;
    let mut b = DVec3::ZERO;
    for p in poses {
        let d = p.axis();
        let proj = DMat3::IDENTITY - outer(d, d);
        a += proj;
        b += proj * p.center();
    }
    let n = poses.len().max(1) as f64;
    let m = nalgebra::Matrix3::from_fn(|r, c| a.col(c)[r] / n);
    let eig = nalgebra::SymmetricEigen::new(m).eigenvalues;
    let lo = eig.iter().copied().fold(f64::INFINITY, f64::min);
    if !(lo.is_finite() && lo >= min_eig) {
        return None;
    }
    let x = a.inverse() * b;
    x.is_finite().then_some(x)
}

/// A rig file's frames split into train, validation and test parts.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RigSplit {
    /// Training frames.
    pub train: Vec<usize>,
    /// Validation frames.
    pub val: Vec<usize>,
    /// Test frames.
    pub test: Vec<usize>,
    /// Minimum index gap between the frames of a sequence (1 for an unordered rig).
    pub gap: usize,
    /// Frames per block: a trajectory is split in whole blocks (1 for an unordered rig).
    pub block: usize,
    /// The largest n every part holds (at most the n asked for).
    pub max_views: usize,
}

/// Fewest frames of a rig file: a two-view sequence in each part.
pub const RIG_MIN_FRAMES: usize = 6;

/// Splits a rig file's frames for sequences of up to `views` views (clamped to
/// 2..=[`MAX_VIEWS`]), the largest n the rig can hold if it cannot hold `views`.
///
/// The frames are cut into blocks (1 frame for an unordered rig; for a trajectory
/// min(100, frames / 8) consecutive frames, so near-duplicate neighbours only straddle the
/// split at block borders) and whole blocks are held out as in `geometry::sample::split_frames`
/// (seeded): [`RIG_TEST_FRACTION`] of them, or more where that leaves a held-out part with
/// fewer than n views. The held-out blocks, in frame order, are halved: the first half is
/// validation, the second test. A sequence's frames are at least `gap` apart, the default
/// 100 unless a held-out part is too small for it.
pub fn rig_frames(rig: &Rig, views: usize) -> Result<RigSplit> {
    let views = views.clamp(2, MAX_VIEWS);
    for k in (2..=views).rev() {
        if let Some(s) = rig_split_for(rig, k)? {
            return Ok(s);
        }
    }
    Err(Error::InvalidInput(format!(
        "the rig has {} frames; the experiment needs at least {RIG_MIN_FRAMES} (a two-view sequence in each of train, validation and test)",
        rig.len()
    )))
}

/// The split whose every part holds `k` views, if the rig allows one.
fn rig_split_for(rig: &Rig, k: usize) -> Result<Option<RigSplit>> {
    let frames = rig.len();
    let block = match rig.kind {
        RigKind::Unordered => 1,
        RigKind::Trajectory => DEFAULT_MIN_GAP.min(frames / 8).max(1),
    };
    let blocks = frames.div_ceil(block);
    let share = (RIG_TEST_FRACTION * blocks as f64).round() as usize;
    // Blocks per part: enough frames for k views, one more block while the gap leaves too few.
    for need in k.div_ceil(block)..=blocks {
        let held = share.max(2 * need);
        if held + need > blocks {
            return Ok(None);
        }
        let (train, mut held_frames) = split_frames(rig, held as f64 / blocks as f64, block, 0x5eed)?;
        held_frames.sort_unstable();
        // The first half of the held-out blocks (in frame order) is validation.
        let mut held_blocks: Vec<usize> = held_frames.iter().map(|f| f / block).collect();
        held_blocks.dedup();
        let cut = held_blocks.get(held_blocks.len() / 2).map_or(frames, |b| b * block);
        let (val, test): (Vec<usize>, Vec<usize>) = held_frames.iter().partition(|&&f| f < cut);
        let gap = DEFAULT_MIN_GAP.min((val.len().min(test.len()) / (2 * k)).max(1));
        let opts = SampleOptions { min_gap: Some(gap), ..Default::default() };
        let spaced = |part: &[usize]| max_spaced(part, opts.effective_gap(rig.kind));
        if [&train, &val, &test].iter().all(|p| spaced(p) >= k) {
            let gap = opts.effective_gap(rig.kind);
            return Ok(Some(RigSplit { train, val, test, gap, block, max_views: k }));
        }
    }
    Ok(None)
}

/// The most frames of a sorted part that are pairwise at least `gap` apart (greedy).
fn max_spaced(part: &[usize], gap: usize) -> usize {
    let mut count = 0;
    let mut last: Option<usize> = None;
    for &f in part {
        if last.is_none_or(|l| f - l >= gap) {
            count += 1;
            last = Some(f);
        }
    }
    count
}

/// Largest n a sequence may have (RelPose++ evaluates n = 2..8).
pub const MAX_VIEWS: usize = 8;

/// Share of a rig file's frames held out (half for validation, half for testing).
pub const RIG_TEST_FRACTION: f64 = 0.25;

fn outer(a: DVec3, b: DVec3) -> DMat3 {
    DMat3::from_cols(a * b.x, a * b.y, a * b.z)
}

/// A camera at `eye` looking at `target` (world up `up`), then turned by a random aim
/// jitter (σ = `jitter_deg` about its x and y axes) and a uniform roll in ±`roll_deg`.
fn aimed(
    eye: DVec3,
    target: DVec3,
    up: DVec3,
    jitter_deg: f64,
    roll_deg: f64,
    rng: &mut ChaCha8Rng,
) -> Result<Pose> {
    let base = Pose::look_at(eye, target, up)
        .ok_or_else(|| Error::Geometry(format!("cannot aim a camera at {eye:?} towards {target:?}")))?;
    let jx = jitter_deg.to_radians() * gaussian(rng);
    let jy = jitter_deg.to_radians() * gaussian(rng);
    let roll = rng.random_range(-roll_deg..=roll_deg).to_radians();
    // Rotations in the camera frame: R' = J R, the centre stays where it is.
    let j = DMat3::from_rotation_z(roll) * DMat3::from_rotation_y(jy) * DMat3::from_rotation_x(jx);
    Ok(Pose::from_center(j * base.r, eye))
}

/// A random similarity `x' = s Q x + q` of a sequence's world, applied to its poses and
/// scene centre: the observations do not change, the coordinates all do.
pub fn randomise_world(poses: &mut [Pose], anchor: &mut DVec3, rng: &mut ChaCha8Rng) {
    let q_rot = random_rotation(rng);
    let s = (rng.random_range(-1.0..=1.0) * std::f64::consts::LN_2).exp();
    let q = 3.0 * gaussian3(rng);
    for p in poses.iter_mut() {
        *p = p.transformed_world(s, q_rot, q);
    }
    *anchor = s * (q_rot * *anchor) + q;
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
