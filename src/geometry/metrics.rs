//! RelPose++ evaluation metrics (docs/spec.md §6): rotation accuracy over ordered pairs, camera-centre
//! accuracy after a Umeyama similarity alignment, translation accuracy after the optimal
//! scale-and-offset alignment. All three are invariant to a similarity transform of the
//! predicted world, which is what a pose estimator can only be expected to recover.
use super::pose::{validate_poses, Pose};
use crate::batch::BatchLayout;
use crate::error::{Error, Result};
use glam::{DMat3, DVec3};
use nalgebra::{DMatrix, DVector, Matrix3};
use serde::Serialize;
use std::collections::BTreeMap;

/// Scene scales below this are "all ground-truth centres coincide", an input error.
const MIN_SCENE_SCALE: f64 = 1e-12;

/// Accuracy thresholds; defaults are the paper's (15°, 0.2, 0.2).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Thresholds {
    /// Rotation error threshold in degrees.
    pub rotation_deg: f64,
    /// Camera-centre error threshold, in units of the scene scale.
    pub center: f64,
    /// Translation error threshold, in units of the scene scale.
    pub translation: f64,
}

impl Default for Thresholds {
    fn default() -> Self {
        Thresholds { rotation_deg: 15.0, center: 0.2, translation: 0.2 }
    }
}

/// A similarity `x ↦ s R x + t` (column vectors).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Similarity {
    /// Scale (≥ 0; 0 only for degenerate, collapsed input).
    pub s: f64,
    /// Proper rotation.
    pub r: DMat3,
    /// Translation.
    pub t: DVec3,
}

impl Similarity {
    /// Applies the similarity to a point.
    pub fn apply(&self, x: DVec3) -> DVec3 {
        self.s * (self.r * x) + self.t
    }
}

fn to_na(m: DMat3) -> Matrix3<f64> {
    // nalgebra's from_column_slice and glam's column-major array agree.
    Matrix3::from_column_slice(&m.to_cols_array())
}

fn from_na(m: &Matrix3<f64>) -> DMat3 {
    let mut a = [0.0; 9];
    a.copy_from_slice(m.as_slice());
    DMat3::from_cols_array(&a)
}

fn mean(points: &[DVec3]) -> DVec3 {
    points.iter().copied().sum::<DVec3>() / points.len() as f64
}

/// The least-squares similarity mapping `src` onto `dst` (Umeyama 1991, docs/spec.md §6):
/// minimises `Σ ‖dst_k − (s R src_k + t)‖²` with R a proper rotation.
///
/// docs/spec.md §6 writes it for row vectors (`H = (B−B̄)ᵀ(A−Ā) = U S Vᵀ`, `R_row = U S' Vᵀ`,
/// `t = Ā − s B̄ R_row`, A = dst, B = src); the column-vector rotation returned here is its
/// transpose `V S' Uᵀ`. When all `src` points coincide there is no scale to recover; the
/// optimum is then `s = 0`, mapping everything to the centroid of `dst`.
pub fn umeyama(src: &[DVec3], dst: &[DVec3]) -> Result<Similarity> {
    if src.len() != dst.len() {
        return Err(Error::shape("umeyama dst points", src.len(), dst.len()));
    }
    if src.is_empty() {
        return Err(Error::InvalidInput("umeyama needs at least one point".into()));
    }
    if let Some((k, v)) = src.iter().chain(dst).enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(Error::NonFinite {
            what: "umeyama input point".into(),
            index: k % src.len(),
            value: v.to_array().into_iter().find(|x| !x.is_finite()).unwrap_or(f64::NAN),
        });
    }
    let mb = mean(src);
    let ma = mean(dst);
    let mut h = DMat3::ZERO;
    let mut var_b = 0.0;
    for (b, a) in src.iter().zip(dst) {
        let (b, a) = (*b - mb, *a - ma);
        // (B−B̄)ᵀ(A−Ā) = Σ_k b_k a_kᵀ, the outer product as columns a_x b, a_y b, a_z b.
        h += DMat3::from_cols(b * a.x, b * a.y, b * a.z);
        var_b += b.length_squared();
    }
    if var_b < MIN_SCENE_SCALE * MIN_SCENE_SCALE {
        return Ok(Similarity { s: 0.0, r: DMat3::IDENTITY, t: ma });
    }
    let svd = to_na(h).svd(true, true);
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Err(Error::Geometry("SVD of the Umeyama covariance failed".into()));
    };
    let sign = (u * v_t).determinant().signum();
    let sp = Matrix3::from_diagonal(&nalgebra::Vector3::new(1.0, 1.0, sign));
    let s = (svd.singular_values[0] + svd.singular_values[1] + sign * svd.singular_values[2]) / var_b;
    let r_row = u * sp * v_t;
    let r = from_na(&r_row.transpose());
    Ok(Similarity { s, r, t: ma - s * (r * mb) })
}

/// The offset-and-scale alignment of translations: `(s, u)` minimising
/// `Σ_k ‖t_k − (s t̂_k + R̂_k u)‖²` (docs/spec.md §6), in closed form.
///
/// With `R̂_kᵀ R̂_k = I`, write `x_k = R̂_kᵀ t̂_k` (= −Ĉ_k) and `y_k = R̂_kᵀ t_k`; the residual
/// is `R̂_k (y_k − s x_k − u)`, so this is a 1-D regression of y on x:
/// `s = Σ (x_k − x̄)·(y_k − ȳ) / Σ ‖x_k − x̄‖²`, `u = ȳ − s x̄`. The denominator is the
/// spread of the predicted centres, computed from differences (not as a difference of sums)
/// so it is accurate; when the predicted centres coincide s = 0 is optimal.
pub fn align_translations(pred: &[Pose], gt: &[Pose]) -> (f64, DVec3) {
    let n = pred.len().min(gt.len());
    if n == 0 {
        return (0.0, DVec3::ZERO);
    }
    let xs: Vec<DVec3> = pred.iter().map(|p| p.r.transpose() * p.t).collect();
    let ys: Vec<DVec3> = pred.iter().zip(gt).map(|(p, g)| p.r.transpose() * g.t).collect();
    let (xm, ym) = (mean(&xs), mean(&ys));
    let (mut sxy, mut sxx, mut norm) = (0.0, 0.0, 0.0);
    for (x, y) in xs.iter().zip(&ys) {
        sxy += (*x - xm).dot(*y - ym);
        sxx += (*x - xm).length_squared();
        norm += x.length_squared();
    }
    // Spread below ~1e-12 of the centres' magnitude is rounding noise, not geometry.
    let s = if sxx > 1e-24 * norm && sxx > 0.0 { sxy / sxx } else { 0.0 };
    (s, ym - s * xm)
}

/// The same alignment as a generic 3n × 4 least-squares solve (SVD), for checking the closed
/// form and for rotations that are not exactly orthonormal.
pub fn align_translations_lstsq(pred: &[Pose], gt: &[Pose]) -> Result<(f64, DVec3)> {
    let n = pred.len().min(gt.len());
    let mut a = DMatrix::<f64>::zeros(3 * n, 4);
    let mut b = DVector::<f64>::zeros(3 * n);
    for (k, (ph, g)) in pred.iter().zip(gt).enumerate() {
        for r in 0..3 {
            a[(3 * k + r, 0)] = ph.t[r];
            let row = ph.r.row(r);
            for c in 0..3 {
                a[(3 * k + r, 1 + c)] = row[c];
            }
            b[3 * k + r] = g.t[r];
        }
    }
    let x = a
        .svd(true, true)
        .solve(&b, 1e-12)
        .map_err(|e| Error::Geometry(format!("translation least squares: {e}")))?;
    Ok((x[0], DVec3::new(x[1], x[2], x[3])))
}

/// Geodesic distance between two rotations in degrees,
/// `arccos(clamp((tr(Aᵀ B) − 1)/2, −1, 1))`.
pub fn rotation_angle_deg(a: DMat3, b: DMat3) -> f64 {
    let tr = (a.transpose() * b).to_cols_array();
    let trace = tr[0] + tr[4] + tr[8];
    ((trace - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees()
}

/// Metrics of one sequence: the raw errors and the three accuracies.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SequenceMetrics {
    /// Number of evaluated cameras.
    pub n: usize,
    /// Rotation errors in degrees over ordered pairs (i, j), i ≠ j, i-major order.
    pub rotation_errors_deg: Vec<f64>,
    /// Camera-centre errors after Umeyama alignment, divided by the scene scale.
    pub center_errors: Vec<f64>,
    /// Translation errors after the (s, u) alignment, divided by the scene scale.
    pub translation_errors: Vec<f64>,
    /// Share of rotation errors below the threshold.
    pub rotation_acc: f64,
    /// Share of camera-centre errors below the threshold.
    pub camera_center_acc: f64,
    /// Share of translation errors below the threshold.
    pub translation_acc: f64,
    /// Max distance from the ground-truth centroid to a ground-truth centre.
    pub scene_scale: f64,
}

fn fraction_below(errors: &[f64], th: f64) -> f64 {
    if errors.is_empty() {
        return 1.0;
    }
    errors.iter().filter(|&&e| e < th).count() as f64 / errors.len() as f64
}

/// The scene scale: max distance from the centroid of the centres to a centre.
pub fn scene_scale(gt: &[Pose]) -> f64 {
    let centers: Vec<DVec3> = gt.iter().map(Pose::center).collect();
    let c = mean(&centers);
    centers.iter().map(|x| (*x - c).length()).fold(0.0, f64::max)
}

/// Metrics of one sequence of predicted vs ground-truth poses (docs/spec.md §6).
///
/// `scene_scale_from`: the ground-truth poses of all frames of the sequence when available
/// (the RelPose++ protocol); `None` uses the n evaluated cameras. Poses are validated first
/// (ground truth as cameras 0.., predictions likewise; the error says which side).
pub fn sequence_metrics(
    pred: &[Pose],
    gt: &[Pose],
    th: &Thresholds,
    scene_scale_from: Option<&[Pose]>,
) -> Result<SequenceMetrics> {
    if pred.len() != gt.len() {
        return Err(Error::shape("predicted poses", gt.len(), pred.len()));
    }
    let n = gt.len();
    if n < 2 {
        return Err(Error::InvalidInput(format!("metrics need n ≥ 2 cameras, got {n}")));
    }
    validate_poses(gt, 0).map_err(|e| Error::Geometry(format!("ground truth: {e}")))?;
    validate_poses(pred, 0).map_err(|e| Error::Geometry(format!("prediction: {e}")))?;
    let scale_poses = scene_scale_from.unwrap_or(gt);
    if scene_scale_from.is_some() {
        validate_poses(scale_poses, 0).map_err(|e| Error::Geometry(format!("scene-scale poses: {e}")))?;
    }
    let scale = scene_scale(scale_poses);
    if scale.is_nan() || scale < MIN_SCENE_SCALE {
        return Err(Error::Geometry(format!(
            "ground-truth camera centres coincide (scene scale {scale:.3e}); centre and translation errors are undefined"
        )));
    }

    let mut rotation_errors_deg = Vec::with_capacity(n * (n - 1));
    for i in 0..n {
        for j in 0..n {
            if i != j {
                let r_gt = gt[j].r * gt[i].r.transpose();
                let r_pr = pred[j].r * pred[i].r.transpose();
                rotation_errors_deg.push(rotation_angle_deg(r_pr, r_gt));
            }
        }
    }

    let c_pred: Vec<DVec3> = pred.iter().map(Pose::center).collect();
    let c_gt: Vec<DVec3> = gt.iter().map(Pose::center).collect();
    let sim = umeyama(&c_pred, &c_gt)?;
    let center_errors: Vec<f64> =
        c_pred.iter().zip(&c_gt).map(|(p, g)| (sim.apply(*p) - *g).length() / scale).collect();

    let (s, u) = align_translations(pred, gt);
    let translation_errors: Vec<f64> =
        pred.iter().zip(gt).map(|(p, g)| (g.t - (s * p.t + p.r * u)).length() / scale).collect();

    Ok(SequenceMetrics {
        n,
        rotation_acc: fraction_below(&rotation_errors_deg, th.rotation_deg),
        camera_center_acc: fraction_below(&center_errors, th.center),
        translation_acc: fraction_below(&translation_errors, th.translation),
        rotation_errors_deg,
        center_errors,
        translation_errors,
        scene_scale: scale,
    })
}

/// Metrics of every sequence of a batch (scene scale of the n evaluated cameras).
pub fn batch_metrics(
    pred: &[Pose],
    gt: &[Pose],
    layout: &BatchLayout,
    th: &Thresholds,
) -> Result<Vec<SequenceMetrics>> {
    for (what, p) in [("predicted", pred), ("ground-truth", gt)] {
        if p.len() != layout.num_cameras() {
            return Err(Error::shape(format!("{what} poses"), layout.num_cameras(), p.len()));
        }
    }
    // Validate up front so errors name the global camera index.
    validate_poses(gt, 0).map_err(|e| Error::Geometry(format!("ground truth: {e}")))?;
    validate_poses(pred, 0).map_err(|e| Error::Geometry(format!("prediction: {e}")))?;
    (0..layout.num_sequences())
        .map(|s| {
            let cams = layout.cameras(s);
            sequence_metrics(&pred[cams.clone()], &gt[cams.clone()], th, None).map_err(|e| {
                Error::Geometry(format!("sequence {s} (cameras {}..{}): {e}", cams.start, cams.end))
            })
        })
        .collect()
}

/// Accuracies averaged per sequence, then over the sequences of one n.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct NMetrics {
    /// Mean rotation accuracy.
    pub rotation_acc: f64,
    /// Mean camera-centre accuracy.
    pub camera_center_acc: f64,
    /// Mean translation accuracy.
    pub translation_acc: f64,
    /// Number of sequences averaged.
    pub sequences: usize,
}

/// Groups sequence metrics by n and averages them (the paper's tables).
pub fn aggregate_by_n(seqs: &[SequenceMetrics]) -> BTreeMap<usize, NMetrics> {
    let mut out: BTreeMap<usize, NMetrics> = BTreeMap::new();
    for m in seqs {
        let e = out.entry(m.n).or_insert(NMetrics {
            rotation_acc: 0.0,
            camera_center_acc: 0.0,
            translation_acc: 0.0,
            sequences: 0,
        });
        e.rotation_acc += m.rotation_acc;
        e.camera_center_acc += m.camera_center_acc;
        e.translation_acc += m.translation_acc;
        e.sequences += 1;
    }
    for e in out.values_mut() {
        let k = e.sequences as f64;
        e.rotation_acc /= k;
        e.camera_center_acc /= k;
        e.translation_acc /= k;
    }
    out
}
