//! T-Graph regression targets (docs/spec.md §2): relative-t and pair-t, per-sequence normalisation,
//! masks, in the row layout the GPU side and the parity runner use.
//!
//! Rows follow [`BatchLayout::row_cameras`]: sequences concatenated, pairs in the official
//! order of [`crate::batch::pairs`]; relative-t row p = `t_ij` of pair p; pair-t rows
//! `2p → t_ki` (W in camera i), `2p+1 → t_kj` (W in camera j).
use super::pose::{validate_poses, Pose};
use crate::batch::{pairs, BatchLayout, Repr};
use crate::error::{Error, Result};
use glam::DVec3;

/// Below this maximum target norm a sequence counts as "all cameras coincide" (docs/spec.md §2).
pub const COINCIDENT_NORM: f64 = 1e-12;

/// Options of the target construction.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TargetOptions {
    /// Axes closer than this angle to parallel (or anti-parallel) are degenerate and use the
    /// midpoint of the centres as W. Degrees, default 1.
    pub theta_min_deg: f64,
}

impl Default for TargetOptions {
    fn default() -> Self {
        TargetOptions { theta_min_deg: 1.0 }
    }
}

impl TargetOptions {
    /// Checks the option range (finite, 0 ≤ θ_min < 90°).
    pub fn validate(&self) -> Result<()> {
        if !(self.theta_min_deg.is_finite() && (0.0..90.0).contains(&self.theta_min_deg)) {
            return Err(Error::InvalidInput(format!(
                "theta_min_deg must lie in [0, 90), got {}",
                self.theta_min_deg
            )));
        }
        Ok(())
    }

    /// The degeneracy threshold on `1 − β²`, `sin²(θ_min)`.
    ///
    /// Floored at machine epsilon so that θ_min = 0 still never divides by (almost) zero:
    /// the divisions in [`meeting_point`] then stay below ~1/ε ≈ 4.5e15, i.e. finite.
    pub fn sin2_min(&self) -> f64 {
        let s = self.theta_min_deg.to_radians().sin();
        (s * s).max(f64::EPSILON)
    }
}

/// `t_ij = t_j − R_ij t_i` with `R_ij = R_j R_iᵀ`: `x_cj = R_ij x_ci + t_ij` (docs/spec.md §2).
pub fn relative_t(pi: &Pose, pj: &Pose) -> DVec3 {
    pi.relative_to(pj).t
}

/// The point W closest (summed squared distance) to the lines `c_i + s d_i` and
/// `c_j + u d_j`, and whether the pair was degenerate (then W = ½(c_i + c_j)).
///
/// The directions are normalised here, so the formula of docs/spec.md §2 (which assumes unit vectors)
/// holds even for rotations that are only orthonormal within tolerance.
pub fn meeting_point(ci: DVec3, di: DVec3, cj: DVec3, dj: DVec3, sin2_min: f64) -> (DVec3, bool) {
    let midpoint = 0.5 * (ci + cj);
    let (Some(di), Some(dj)) = (di.try_normalize(), dj.try_normalize()) else {
        return (midpoint, true);
    };
    let w0 = ci - cj;
    let beta = di.dot(dj);
    let denom = 1.0 - beta * beta;
    // A NaN (impossible after the checks above, but cheap to rule out) also falls back.
    if denom.is_nan() || denom < sin2_min {
        return (midpoint, true);
    }
    let delta = di.dot(w0);
    let eps = dj.dot(w0);
    let s = (beta * eps - delta) / denom;
    let u = (eps - beta * delta) / denom;
    (0.5 * ((ci + s * di) + (cj + u * dj)), false)
}

/// pair-t of one camera pair.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PairT {
    /// W in camera i's frame, `R_i W + t_i`.
    pub t_ki: DVec3,
    /// W in camera j's frame, `R_j W + t_j`.
    pub t_kj: DVec3,
    /// The meeting point in the world.
    pub w: DVec3,
    /// The axes were (anti-)parallel within θ_min, W is the midpoint of the centres.
    pub degenerate: bool,
    /// W lies strictly in front of both cameras (both z > 0); the official mask.
    pub valid: bool,
}

/// pair-t of cameras i and j (docs/spec.md §2). Never NaN for finite poses.
pub fn pair_t(pi: &Pose, pj: &Pose, opts: &TargetOptions) -> PairT {
    let (w, degenerate) = meeting_point(pi.center(), pi.axis(), pj.center(), pj.axis(), opts.sin2_min());
    let t_ki = pi.transform_point(w);
    let t_kj = pj.transform_point(w);
    PairT { t_ki, t_kj, w, degenerate, valid: t_ki.z > 0.0 && t_kj.z > 0.0 }
}

/// The targets of a batch, rows in [`BatchLayout::row_cameras`] order.
#[derive(Clone, Debug, PartialEq)]
pub struct Targets {
    /// Which representation the rows hold.
    pub repr: Repr,
    /// Normalised targets, `[R, 3]` row-major; rows with mask 0 are exactly 0.
    pub targets: Vec<f32>,
    /// 1 for a valid row, 0 for a masked one, `[R]`. relative-t rows are always valid.
    pub mask: Vec<f32>,
    /// The unnormalised target of every row, including masked rows (their geometric value,
    /// useful for statistics; the training target of a masked row is 0).
    pub raw: Vec<[f64; 3]>,
    /// Per unordered pair (not per row): the pair-t fallback was used. Computed for both
    /// representations, as a property of the pair.
    pub degenerate: Vec<bool>,
    /// The normaliser of each sequence (`targets = raw / scale` on valid rows).
    pub scale: Vec<f64>,
    /// CSR offsets over rows, `[B+1]`.
    pub row_offsets: Vec<usize>,
}

impl Targets {
    /// Number of rows R.
    pub fn num_rows(&self) -> usize {
        self.mask.len()
    }
}

/// Builds the normalised targets of a batch.
///
/// Validates every pose first (non-finite → [`Error::NonFinite`], rotation off by more than
/// [`super::pose::ORTHONORMAL_TOLERANCE`] → [`Error::NotOrthonormal`], each naming the
/// global camera index). Each sequence is divided by the largest norm among its valid rows;
/// when every row of a sequence is masked its targets are all 0 and the largest raw norm is
/// kept as its scale. A sequence whose normaliser is below [`COINCIDENT_NORM`] (all cameras
/// at one point) is [`Error::CoincidentCameras`].
pub fn build_targets(
    poses: &[Pose],
    layout: &BatchLayout,
    repr: Repr,
    opts: &TargetOptions,
) -> Result<Targets> {
    opts.validate()?;
    if poses.len() != layout.num_cameras() {
        return Err(Error::shape("poses", format!("{} (offsets end)", layout.num_cameras()), poses.len()));
    }
    validate_poses(poses, 0)?;

    let rows = layout.num_rows(repr);
    let mut raw = Vec::with_capacity(rows);
    let mut valid = Vec::with_capacity(rows);
    let mut degenerate = Vec::with_capacity(layout.num_pairs());
    let mut scale = Vec::with_capacity(layout.num_sequences());

    for s in 0..layout.num_sequences() {
        let cams = &poses[layout.cameras(s)];
        let first_row = raw.len();
        for (i, j) in pairs(cams.len()) {
            let pt = pair_t(&cams[i], &cams[j], opts);
            degenerate.push(pt.degenerate);
            match repr {
                Repr::RelativeT => {
                    raw.push(relative_t(&cams[i], &cams[j]));
                    valid.push(true);
                }
                Repr::PairT => {
                    raw.push(pt.t_ki);
                    raw.push(pt.t_kj);
                    valid.push(pt.valid);
                    valid.push(pt.valid);
                }
            }
        }
        let seq_rows = first_row..raw.len();
        let max_valid = seq_rows
            .clone()
            .filter(|&r| valid[r])
            .map(|r| raw[r].length())
            .fold(None, |m: Option<f64>, v| Some(m.map_or(v, |m| m.max(v))));
        let norm = match max_valid {
            Some(m) => m,
            None => seq_rows.clone().map(|r| raw[r].length()).fold(0.0, f64::max),
        };
        if norm.is_nan() || norm < COINCIDENT_NORM {
            return Err(Error::CoincidentCameras { sequence: s, max_norm: norm });
        }
        scale.push(norm);
    }

    let mut targets = Vec::with_capacity(rows * 3);
    let mut mask = Vec::with_capacity(rows);
    let row_offsets = layout.row_offsets(repr);
    for s in 0..layout.num_sequences() {
        for r in row_offsets[s]..row_offsets[s + 1] {
            if valid[r] {
                let v = raw[r] / scale[s];
                targets.extend([v.x as f32, v.y as f32, v.z as f32]);
                mask.push(1.0);
            } else {
                targets.extend([0.0; 3]);
                mask.push(0.0);
            }
        }
    }

    Ok(Targets {
        repr,
        targets,
        mask,
        raw: raw.into_iter().map(|v| v.to_array()).collect(),
        degenerate,
        scale,
        row_offsets,
    })
}
