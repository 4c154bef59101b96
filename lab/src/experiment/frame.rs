//! RelPose++'s normalised frame of a sequence, where the transformer host regresses
//! translations: the world rotated so camera 0 has the identity rotation, its origin at the
//! point nearest to all optical axes, scaled so camera 0 is at distance 1 from it (the
//! official `normalize_cameras`). The point is ill-posed when the axes are nearly parallel
//! (the facade rig) or lies behind camera 0; then the origin is the point on camera 0's axis
//! at twice the sequence's largest camera distance (documented fallback).
use super::scene::nearest_to_axes;
use glam::{DMat3, DVec3};
use tgraph::geometry::pose::Pose;
use tgraph::{BatchLayout, Error, Result};

/// Smallest eigenvalue per camera of the axes' least-squares system below which they count
/// as parallel: `(1 − cos 5°) / 2`, two axes 5° apart.
pub const PARALLEL_EIG: f64 = 0.001_903;

/// A sequence's normalised frame: `x' = R_0 (x − origin) / scale`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NormFrame {
    /// Camera 0's rotation.
    pub rotation: DMat3,
    /// The origin (nearest point to the axes, or the fallback), world frame.
    pub origin: DVec3,
    /// Camera 0's distance to the origin.
    pub scale: f64,
    /// Whether the fallback origin was used.
    pub fallback: bool,
}

impl NormFrame {
    /// The frame of a sequence's ground-truth poses.
    pub fn of(poses: &[Pose]) -> Result<NormFrame> {
        let p0 = poses.first().ok_or_else(|| Error::InvalidInput("an empty sequence has no frame".into()))?;
        let c0 = p0.center();
        let meet = nearest_to_axes(poses, PARALLEL_EIG).filter(|x| p0.transform_point(*x).z > 1e-9);
        let (origin, fallback) = match meet {
            Some(x) if (x - c0).length() > 1e-9 => (x, false),
            _ => {
                let extent = poses
                    .iter()
                    .flat_map(|a| poses.iter().map(move |b| (a.center() - b.center()).length()))
                    .fold(0.0, f64::max);
                (c0 + 2.0 * extent.max(1e-6) * p0.axis(), true)
            }
        };
        let scale = (origin - c0).length();
        if !(scale.is_finite() && scale > 1e-12) {
            return Err(Error::Geometry(format!("normalised frame: camera 0 at the origin (scale {scale})")));
        }
        Ok(NormFrame { rotation: p0.r, origin, scale, fallback })
    }

    /// A pose in this frame: `R' = R R_0ᵀ`, `t' = (R origin + t) / scale`.
    pub fn apply(&self, p: &Pose) -> Pose {
        Pose::new(p.r * self.rotation.transpose(), (p.r * self.origin + p.t) / self.scale)
    }
}

/// What the transformer host regresses for a batch.
#[derive(Clone, Debug, PartialEq)]
pub struct HostTargets {
    /// `R_ij = R_j R_iᵀ` row-major for every pair (i < j) of every sequence, in the
    /// official pair order (`tgraph::pairs`): `[pairs, 9]`.
    pub rotation: Vec<f32>,
    /// Every view's translation in its sequence's normalised frame: `[N, 3]`.
    pub translation: Vec<f32>,
    /// Sequences whose frame used the fallback origin.
    pub fallbacks: usize,
}

impl HostTargets {
    /// Targets of a batch of ground-truth poses.
    pub fn new(poses: &[Pose], layout: &BatchLayout) -> Result<HostTargets> {
        if poses.len() != layout.num_cameras() {
            return Err(Error::shape("poses", layout.num_cameras(), poses.len()));
        }
        let mut rotation = Vec::with_capacity(9 * layout.num_pairs());
        let mut translation = Vec::with_capacity(3 * poses.len());
        let mut fallbacks = 0;
        for s in 0..layout.num_sequences() {
            let cams = &poses[layout.cameras(s)];
            for (i, j) in tgraph::pairs(cams.len()) {
                let r = cams[j].r * cams[i].r.transpose();
                for row in 0..3 {
                    rotation.extend(r.row(row).to_array().map(|v| v as f32));
                }
            }
            let frame = NormFrame::of(cams)?;
            fallbacks += frame.fallback as usize;
            for p in cams {
                translation.extend(frame.apply(p).t.to_array().map(|v| v as f32));
            }
        }
        Ok(HostTargets { rotation, translation, fallbacks })
    }
}
