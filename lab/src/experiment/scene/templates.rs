//! The seeded templates: object-like shapes for the orbit family, landmark facades, and the
//! cloud placed where a rig file's optical axes meet.
use super::{gaussian, gaussian3, unit, Template};
use glam::DVec3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Seed of template `index` of a family (`salt` tells the families apart).
fn template_rng(salt: u64, index: usize) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(salt ^ (index as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15))
}

const ORBIT_SALT: u64 = 0x7e3a_11d0;
const FACADE_SALT: u64 = 0xfa_cade;
const CLOUD_SALT: u64 = 0xc1_0d;
const FACADE_FAMILY_SALT: u64 = 0xfa_ca11;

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
