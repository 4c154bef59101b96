//! Observations standing in for images: for each camera, every landmark's normalised image
//! coordinates and a visibility flag, `[u_1, v_1, vis_1, …, u_M, v_M, vis_M]`.
//!
//! `u = x / (z tan(fov_x/2))`, `v = y / (z tan(fov_y/2))` (camera coordinates, OpenCV axes),
//! so a visible landmark lies in [−1, 1]². A landmark is invisible (all three numbers 0)
//! when it is behind the camera, outside the field of view, on the far side of an opaque
//! object (when the scene has normals), or randomly dropped (a missed detection). Visible
//! coordinates get Gaussian pixel noise.
use super::scene::{Scene, SceneConfig};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use tgraph::{Error, Result};

/// Noise of the observations.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct ObserveConfig {
    /// σ of the image-coordinate noise, in normalised units (0.01 ≈ 3 px on a 640-px-wide
    /// image with the default field of view).
    pub pixel_noise: f64,
    /// Probability that a visible landmark is dropped anyway.
    pub dropout: f64,
}

impl Default for ObserveConfig {
    fn default() -> Self {
        ObserveConfig { pixel_noise: 0.01, dropout: 0.1 }
    }
}

impl ObserveConfig {
    /// Checks that noise is finite and ≥ 0 and the dropout a probability.
    pub fn validate(&self) -> Result<()> {
        if !(self.pixel_noise.is_finite() && self.pixel_noise >= 0.0) {
            return Err(Error::InvalidInput(format!("pixel noise must be ≥ 0, got {}", self.pixel_noise)));
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return Err(Error::InvalidInput(format!("dropout must lie in [0, 1), got {}", self.dropout)));
        }
        Ok(())
    }
}

/// Numbers per landmark in the input vector.
pub const PER_LANDMARK: usize = 3;

/// Input width D_in of scenes with `m` landmarks.
pub fn input_dim(m: usize) -> usize {
    PER_LANDMARK * m
}

/// Closest depth at which a landmark still counts as in front of the camera.
const NEAR: f64 = 1e-3;

/// Appends the observation rows of every camera of `scene` (`[n, 3M]` row-major) to `out`.
/// Returns the share of visible landmark slots (for diagnostics).
pub fn observe(
    scene: &Scene,
    scene_cfg: &SceneConfig,
    cfg: &ObserveConfig,
    rng: &mut ChaCha8Rng,
    out: &mut Vec<f32>,
) -> f64 {
    let (tx, ty) = scene_cfg.tan_half_fov();
    let mut visible = 0usize;
    for pose in &scene.poses {
        let center = pose.center();
        for (k, x) in scene.landmarks.iter().enumerate() {
            let xc = pose.transform_point(*x);
            let mut vis = xc.z > NEAR;
            let (mut u, mut v) = (0.0, 0.0);
            if vis {
                u = xc.x / (xc.z * tx);
                v = xc.y / (xc.z * ty);
                vis = u.abs() <= 1.0 && v.abs() <= 1.0;
            }
            if vis {
                if let Some(ns) = &scene.normals {
                    vis = ns[k].dot(center - *x) > 0.0;
                }
            }
            // Always draw the random numbers, so one landmark's visibility never shifts the
            // random stream of the others (observations stay comparable across settings).
            let drop = rng.random_bool(cfg.dropout);
            let (nu, nv) = (super::scene::gaussian(rng), super::scene::gaussian(rng));
            if vis && !drop {
                visible += 1;
                out.extend([(u + cfg.pixel_noise * nu) as f32, (v + cfg.pixel_noise * nv) as f32, 1.0]);
            } else {
                out.extend([0.0, 0.0, 0.0]);
            }
        }
    }
    visible as f64 / (scene.poses.len() * scene.landmarks.len()).max(1) as f64
}
