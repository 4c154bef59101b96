//! Camera rules: orbit trajectories around an object, facade cameras in front of a landmark,
//! aiming, and the random similarity applied to every sequence's world.
use super::{gaussian, gaussian3, random_rotation, Instance, Scene, SceneConfig, Template};
use glam::{DMat3, DVec3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use tgraph::geometry::pose::Pose;
use tgraph::{Error, Result};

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
