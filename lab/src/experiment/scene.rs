//! Seeded camera rigs and scene instances for the experiment.
//!
//! Every sequence is its own scene: a landmark set (a fixed *template*, the stand-in for an
//! object category or a kind of landmark, deformed per scene), n cameras placed by the rig's
//! rule, and finally a random similarity of the whole world, so neither absolute poses nor
//! landmark positions can be memorised; only the geometry relating views is learnable.
//!
//! - `orbit` (CO3D-like): an object at the origin, cameras around it at varied radius and
//!   elevation, looking at it with a few degrees of jitter and roll. Optical axes meet near
//!   the object: the setting where the paper finds pair-t helps most.
//! - `facade` (IMC-like): a large, roughly planar landmark, cameras in front of it at varied
//!   distances, optical axes nearly parallel or converging at small angles: where pair-t's
//!   meeting point is unstable and the paper prefers relative-t.
//! - a rig file: the file's camera layouts (sequences drawn from disjoint train / test frame
//!   sets), with a landmark cloud placed where the rig's optical axes meet (see
//!   `rig_source` in this file).
use glam::{DMat3, DQuat, DVec3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::fmt;
use std::path::PathBuf;
use std::str::FromStr;
use tgraph::error::{Error, Result};
use tgraph::geometry::pose::Pose;
use tgraph::geometry::rigs::{load_rig, Rig};
use tgraph::geometry::sample::{sample_sequences_from, split_frames, SampleOptions, DEFAULT_MIN_GAP};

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

/// Parameters of the scenes (all rigs). Defaults are documented in
/// `docs/README-experiment.md`; they were chosen on the baseline alone.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct SceneConfig {
    /// Landmarks per scene, M (the input vector has 3M numbers).
    pub landmarks: usize,
    /// Per-scene jitter of each landmark around its template position, in units of the
    /// object / facade size (σ of a Gaussian).
    pub landmark_jitter: f64,
    /// Per-scene, per-axis scale of the template, drawn uniformly from this range.
    pub shape_scale: (f64, f64),
    /// Horizontal field of view in degrees (the vertical one follows a 4:3 image).
    pub fov_deg: f64,
    /// Orbit: only landmarks on the side facing the camera are visible (back-face test).
    pub self_occlusion: bool,
    /// Orbit: camera distance to the object centre, in object radii.
    pub orbit_radius: (f64, f64),
    /// Orbit: camera elevation above the object's equator, degrees.
    pub orbit_elevation_deg: (f64, f64),
    /// Orbit: aim jitter (yaw / pitch away from the object centre) and roll, degrees.
    pub orbit_jitter_deg: f64,
    /// Orbit: roll about the optical axis, uniform in ± this many degrees.
    pub orbit_roll_deg: f64,
    /// Facade: camera distance from the facade, in facade half-widths.
    pub facade_distance: (f64, f64),
    /// Facade: lateral camera spread (|x| ≤ this), in facade half-widths.
    pub facade_spread: f64,
    /// Facade: share of cameras whose axis is (nearly) perpendicular to the facade; the rest
    /// aim at a random point on it (axes converging at small angles).
    pub facade_parallel_share: f64,
    /// Facade: aim jitter and roll, degrees.
    pub facade_jitter_deg: f64,
    /// Facade: roll, uniform in ± this many degrees.
    pub facade_roll_deg: f64,
    /// Apply a random similarity (rotation, translation, scale) to every scene's world.
    pub random_world: bool,
}

impl Default for SceneConfig {
    fn default() -> Self {
        SceneConfig {
            landmarks: 48,
            landmark_jitter: 0.03,
            shape_scale: (0.8, 1.25),
            fov_deg: 55.0,
            self_occlusion: true,
            orbit_radius: (2.5, 4.0),
            orbit_elevation_deg: (-10.0, 50.0),
            orbit_jitter_deg: 3.0,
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
            ("facade_distance", self.facade_distance),
        ];
        for (what, (lo, hi)) in ranges {
            if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
                return Err(Error::InvalidInput(format!(
                    "{what} must be a finite range lo ≤ hi, got ({lo}, {hi})"
                )));
            }
        }
        if self.shape_scale.0 <= 0.0 || self.orbit_radius.0 <= 1.0 || self.facade_distance.0 <= 0.0 {
            return Err(Error::InvalidInput(
                "shape scale and facade distance must be > 0, orbit radius > 1 (outside the object)".into(),
            ));
        }
        if !(self.fov_deg > 1.0 && self.fov_deg < 170.0) {
            return Err(Error::InvalidInput(format!(
                "field of view must lie in (1°, 170°), got {}",
                self.fov_deg
            )));
        }
        let finite = [
            self.landmark_jitter,
            self.orbit_jitter_deg,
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

/// One scene instance: a sequence of cameras and the landmarks they observe.
#[derive(Clone, Debug)]
pub struct Scene {
    /// Ground-truth poses in the scene's (random) world frame.
    pub poses: Vec<Pose>,
    /// Landmark positions in the same frame.
    pub landmarks: Vec<DVec3>,
    /// Outward surface normals, when landmarks sit on an opaque surface (back-face test).
    pub normals: Option<Vec<DVec3>>,
    /// The scene centre: translations are normalised by camera 0's distance to it.
    pub anchor: DVec3,
}

impl Scene {
    /// Camera 0's distance to the scene centre (the translation normaliser).
    pub fn scale(&self) -> f64 {
        (self.poses[0].center() - self.anchor).length()
    }
}

/// Which frames of a real rig a scene may use.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Split {
    /// Training scenes (for a rig file: the train frames).
    Train,
    /// Held-out scenes (for a rig file: the disjoint test frames).
    Test,
}

#[derive(Clone, Debug)]
enum Source {
    Orbit,
    Facade,
    Rig { rig: Box<Rig>, train: Vec<usize>, test: Vec<usize>, center: DVec3, size: f64, gap: usize },
}

/// Draws scene instances of one rig.
#[derive(Clone, Debug)]
pub struct SceneSource {
    choice: RigChoice,
    source: Source,
    cfg: SceneConfig,
    /// Template landmark positions (unit-sized), fixed for the whole experiment.
    template: Vec<DVec3>,
    /// Template normals (orbit only).
    normals: Option<Vec<DVec3>>,
}

/// Seed of the landmark templates: the same "object category" for every model seed.
const TEMPLATE_SEED: u64 = 0x7e3a_11d0;

/// Largest n a scene may have (RelPose++ evaluates n = 2..8).
pub const MAX_VIEWS: usize = 8;

/// Share of a rig file's frames held out for testing.
pub const RIG_TEST_FRACTION: f64 = 0.25;

impl SceneSource {
    /// A source for `choice` (loads and splits a rig file).
    pub fn new(choice: &RigChoice, cfg: &SceneConfig) -> Result<SceneSource> {
        cfg.validate()?;
        let mut rng = ChaCha8Rng::seed_from_u64(TEMPLATE_SEED);
        let m = cfg.landmarks;
        let (source, template, normals) = match choice {
            RigChoice::Orbit => {
                let (p, n) = object_template(m, &mut rng);
                (Source::Orbit, p, Some(n))
            }
            RigChoice::Facade => (Source::Facade, facade_template(m, &mut rng), None),
            RigChoice::File(path) => {
                let rig = load_rig(path)?;
                let source = rig_source(rig)?;
                (source, cloud_template(m, &mut rng), None)
            }
        };
        Ok(SceneSource { choice: choice.clone(), source, cfg: cfg.clone(), template, normals })
    }

    /// The rig this source draws from.
    pub fn choice(&self) -> &RigChoice {
        &self.choice
    }

    /// The scene parameters.
    pub fn config(&self) -> &SceneConfig {
        &self.cfg
    }

    /// A new scene with `n` cameras (2 ≤ n ≤ [`MAX_VIEWS`]).
    pub fn scene(&self, n: usize, split: Split, rng: &mut ChaCha8Rng) -> Result<Scene> {
        if !(2..=MAX_VIEWS).contains(&n) {
            return Err(Error::InvalidInput(format!("scenes have 2..={MAX_VIEWS} cameras, asked for {n}")));
        }
        let mut scene = match &self.source {
            Source::Orbit => self.orbit(n, rng),
            Source::Facade => self.facade(n, rng),
            Source::Rig { rig, train, test, center, size, gap } => {
                let frames = if split == Split::Train { train } else { test };
                let opts = SampleOptions { min_gap: Some(*gap), ..Default::default() };
                let seqs = sample_sequences_from(rig, frames, n..=n, 1, rng.random(), &opts)?;
                let poses = seqs[0].iter().map(|&f| rig.poses[f]).collect();
                let landmarks = self.deformed(rng).0.into_iter().map(|p| *center + *size * p).collect();
                Ok(Scene { poses, landmarks, normals: None, anchor: *center })
            }
        }?;
        if self.cfg.random_world {
            randomise_world(&mut scene, rng);
        }
        Ok(scene)
    }

    /// The template with this scene's per-axis scale and per-landmark jitter (and the
    /// normals transformed to match).
    fn deformed(&self, rng: &mut ChaCha8Rng) -> (Vec<DVec3>, Option<Vec<DVec3>>) {
        let (lo, hi) = self.cfg.shape_scale;
        let s = DVec3::new(rng.random_range(lo..=hi), rng.random_range(lo..=hi), rng.random_range(lo..=hi));
        let j = self.cfg.landmark_jitter;
        let pts = self.template.iter().map(|p| *p * s + j * gaussian3(rng)).collect();
        // Scaling points by S maps surface normals by S⁻¹ (then renormalised).
        let normals = self.normals.as_ref().map(|ns| ns.iter().map(|v| (*v / s).normalize_or(*v)).collect());
        (pts, normals)
    }

    fn orbit(&self, n: usize, rng: &mut ChaCha8Rng) -> Result<Scene> {
        let c = &self.cfg;
        let (landmarks, normals) = self.deformed(rng);
        let normals = if c.self_occlusion { normals } else { None };
        // The object's own orientation: upright (CO3D objects stand on the ground), random yaw.
        let yaw = DMat3::from_rotation_z(rng.random_range(0.0..std::f64::consts::TAU));
        let landmarks: Vec<DVec3> = landmarks.into_iter().map(|p| yaw * p).collect();
        let normals = normals.map(|ns| ns.into_iter().map(|v| yaw * v).collect());
        let mut poses = Vec::with_capacity(n);
        for _ in 0..n {
            let az = rng.random_range(0.0..std::f64::consts::TAU);
            let el = rng.random_range(c.orbit_elevation_deg.0..=c.orbit_elevation_deg.1).to_radians();
            let r = rng.random_range(c.orbit_radius.0..=c.orbit_radius.1);
            let eye = r * DVec3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
            poses.push(aimed(eye, DVec3::ZERO, DVec3::Z, c.orbit_jitter_deg, c.orbit_roll_deg, rng)?);
        }
        Ok(Scene { poses, landmarks, normals, anchor: DVec3::ZERO })
    }

    fn facade(&self, n: usize, rng: &mut ChaCha8Rng) -> Result<Scene> {
        let c = &self.cfg;
        // The facade spans x ∈ [−1, 1] (half-width 1), z ∈ [0, 1.2], in the plane y ≈ 0;
        // cameras stand at y < 0 looking towards +y.
        let (landmarks, _) = self.deformed(rng);
        let anchor = DVec3::new(0.0, 0.0, 0.6);
        let mut poses = Vec::with_capacity(n);
        for _ in 0..n {
            let d = rng.random_range(c.facade_distance.0..=c.facade_distance.1);
            let x = rng.random_range(-c.facade_spread..=c.facade_spread);
            let z = rng.random_range(0.1..=0.6);
            let eye = DVec3::new(x, -d, z);
            let target = if rng.random_bool(c.facade_parallel_share.clamp(0.0, 1.0)) {
                // Axis perpendicular to the facade (parallel to every other such axis).
                eye + DVec3::new(0.0, d, 0.0)
            } else {
                DVec3::new(rng.random_range(-0.6..=0.6), 0.0, rng.random_range(0.3..=0.9))
            };
            poses.push(aimed(eye, target, DVec3::Z, c.facade_jitter_deg, c.facade_roll_deg, rng)?);
        }
        Ok(Scene { poses, landmarks, normals: None, anchor })
    }
}

/// Builds the source of a real rig: a seeded train / test split of its frames, and the
/// point where its optical axes meet best (least squares over all frames), which is where
/// the landmark cloud goes. For nearly parallel axes the least-squares point is ill-posed;
/// then the cloud goes in front of the mean camera, at a distance of twice the rig's extent.
fn rig_source(rig: Rig) -> Result<Source> {
    if rig.len() < 2 * MAX_VIEWS {
        return Err(Error::InvalidInput(format!(
            "the rig has {} frames; the experiment needs at least {} (n up to {MAX_VIEWS} in train and test)",
            rig.len(),
            2 * MAX_VIEWS
        )));
    }
    let (train, test) = split_frames(&rig, RIG_TEST_FRACTION, DEFAULT_MIN_GAP, 0x5eed)?;
    let centers: Vec<DVec3> = rig.poses.iter().map(Pose::center).collect();
    let mean_c = centers.iter().copied().sum::<DVec3>() / centers.len() as f64;
    let extent = centers.iter().map(|c| (*c - mean_c).length()).fold(0.0, f64::max).max(1e-6);
    // Σ (I − d dᵀ) x = Σ (I − d dᵀ) C: the point nearest to all axes.
    let mut a = DMat3::ZERO;
    let mut b = DVec3::ZERO;
    for p in &rig.poses {
        let d = p.axis();
        let proj = DMat3::IDENTITY - outer(d, d);
        a += proj;
        b += proj * p.center();
    }
    let mean_axis = rig.poses.iter().map(Pose::axis).sum::<DVec3>().normalize_or(DVec3::Z);
    let fallback = mean_c + 2.0 * extent * mean_axis;
    let center = if a.determinant() / (rig.len() as f64).powi(3) > 1e-6 {
        let x = a.inverse() * b;
        // Behind the cameras on average (diverging axes): the fallback is the better guess.
        let in_front = rig.poses.iter().filter(|p| p.transform_point(x).z > 0.0).count();
        if x.is_finite() && 2 * in_front > rig.len() {
            x
        } else {
            fallback
        }
    } else {
        fallback
    };
    let dist: Vec<f64> = {
        let mut d: Vec<f64> = centers.iter().map(|c| (*c - center).length()).collect();
        d.sort_by(f64::total_cmp);
        d
    };
    let median = dist[dist.len() / 2].max(1e-6);
    // The cloud's radius: a third of the median viewing distance keeps it inside a
    // typical field of view from most frames.
    let size = median / 3.0;
    // Frames far apart in a trajectory; the default gap unless the test part is too small.
    let gap = DEFAULT_MIN_GAP.min((test.len() / (2 * MAX_VIEWS)).max(1));
    Ok(Source::Rig { rig: Box::new(rig), train, test, center, size, gap })
}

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

/// Applies a random similarity `x' = s Q x + q` to the whole scene (poses, landmarks,
/// normals, anchor); the observations do not change, the coordinates all do.
fn randomise_world(scene: &mut Scene, rng: &mut ChaCha8Rng) {
    let q_rot = random_rotation(rng);
    let s = (rng.random_range(-1.0..=1.0) * std::f64::consts::LN_2).exp();
    let q = 3.0 * gaussian3(rng);
    for p in &mut scene.poses {
        *p = p.transformed_world(s, q_rot, q);
    }
    for x in &mut scene.landmarks {
        *x = s * (q_rot * *x) + q;
    }
    if let Some(ns) = &mut scene.normals {
        for v in ns.iter_mut() {
            *v = q_rot * *v;
        }
    }
    scene.anchor = s * (q_rot * scene.anchor) + q;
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

/// The orbit object: M points on a lumpy, upright ellipsoid (semi-axes 1, 0.75, 0.6 with a
/// low-frequency radial bump, so no symmetry makes two views look alike), with outward
/// normals for the back-face test.
fn object_template(m: usize, rng: &mut ChaCha8Rng) -> (Vec<DVec3>, Vec<DVec3>) {
    let axes = DVec3::new(1.0, 0.75, 0.6);
    let bump = |d: DVec3| 1.0 + 0.15 * (2.0 * d.x + d.z).sin() + 0.1 * (3.0 * d.y - d.x).cos();
    let mut pts = Vec::with_capacity(m);
    let mut normals = Vec::with_capacity(m);
    for _ in 0..m {
        let d = loop {
            let v = gaussian3(rng);
            if let Some(u) = v.try_normalize() {
                break u;
            }
        };
        let p = d * axes * bump(d);
        // Normal of the (unbumped) ellipsoid at p; the bump is gentle enough that it
        // points outwards everywhere.
        let nrm = (p / (axes * axes)).normalize_or(d);
        pts.push(p);
        normals.push(nrm);
    }
    (pts, normals)
}

/// The facade: M points on x ∈ [−1, 1], z ∈ [0, 1.2] with up to ±0.05 of relief (y).
fn facade_template(m: usize, rng: &mut ChaCha8Rng) -> Vec<DVec3> {
    (0..m)
        .map(|_| {
            DVec3::new(
                rng.random_range(-1.0..=1.0),
                rng.random_range(-0.05..=0.05),
                rng.random_range(0.0..=1.2),
            )
        })
        .collect()
}

/// A real rig's landmarks: a unit Gaussian cloud (σ = 0.5, so about 95 % within the unit
/// radius the rig scales it to).
fn cloud_template(m: usize, rng: &mut ChaCha8Rng) -> Vec<DVec3> {
    (0..m).map(|_| 0.5 * gaussian3(rng)).collect()
}
