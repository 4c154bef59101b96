//! Which pairwise representation suits a rig: optical-axis statistics of sampled sequences
//! and a recommendation between pair-t and relative-t.
//!
//! # The criterion
//!
//! pair-t regresses the point W where two optical axes (nearly) meet, seen from each camera.
//! It is a good target when W is well defined and in front of the cameras:
//!
//! 1. **The axes converge.** W moves by about `baseline / sin(angle)` per unit of axis
//!    error, so near-parallel axes make it ill-conditioned (and below θ_min it is replaced
//!    by the midpoint of the centres, which carries no depth). Required: median pairwise
//!    axis angle ≥ [`MIN_MEDIAN_AXIS_ANGLE_DEG`] (15°, sensitivity ≤ ~4× the baseline).
//! 2. **They converge in front.** The least-squares meeting point of a sequence's axes must
//!    lie in front of its cameras: share of cameras with the meeting point in front
//!    ≥ [`MIN_IN_FRONT_SHARE`] (0.9), averaged over sequences. This separates a
//!    centre-facing rig from one whose axes only cross behind the cameras.
//! 3. **Few rows are lost.** Pairs whose W is behind a camera are masked and give no
//!    supervision: masked pair-t rows ≤ [`MAX_MASKED_SHARE`] (25%).
//!
//! All three → pair-t; otherwise relative-t, which is defined for every pair and conditioned
//! by the baseline alone. The reason names the failed condition(s) and their numbers.
use super::pose::Pose;
use super::rigs::{Rig, RigFormat, RigKind};
use super::sample::{sample_sequences, SampleOptions};
use super::targets::{build_targets, TargetOptions};
use crate::batch::{pairs, BatchLayout, Repr};
use crate::error::{Error, Result};
use glam::DVec3;
use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use serde::{Serialize, Serializer};

/// Criterion 1: the median pairwise optical-axis angle must reach this (degrees).
pub const MIN_MEDIAN_AXIS_ANGLE_DEG: f64 = 15.0;
/// Criterion 2: mean share of cameras with the meeting point of their sequence in front.
pub const MIN_IN_FRONT_SHARE: f64 = 0.9;
/// Criterion 3: the largest tolerated share of masked pair-t rows.
pub const MAX_MASKED_SHARE: f64 = 0.25;

/// Options of [`rig_stats`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RigStatsOptions {
    /// Cameras per sampled sequence (default 8, as in the paper).
    pub n: usize,
    /// Number of sampled sequences (default 200).
    pub sequences: usize,
    /// Seed of the sequence sampling.
    pub seed: u64,
    /// How sequences are drawn (frame gap of trajectories).
    pub sample: SampleOptions,
    /// θ_min of the pair-t fallback.
    pub targets: TargetOptions,
}

impl Default for RigStatsOptions {
    fn default() -> Self {
        RigStatsOptions {
            n: 8,
            sequences: 200,
            seed: 0,
            sample: SampleOptions::default(),
            targets: TargetOptions::default(),
        }
    }
}

/// Five-number summary.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Quantiles {
    /// Smallest value.
    pub min: f64,
    /// First quartile.
    pub q1: f64,
    /// Median.
    pub median: f64,
    /// Third quartile.
    pub q3: f64,
    /// Largest value.
    pub max: f64,
}

impl Quantiles {
    /// Quantiles with linear interpolation (numpy's default); `None` for no values.
    pub fn of(values: &[f64]) -> Option<Quantiles> {
        let mut v: Vec<f64> = values.iter().copied().filter(|x| !x.is_nan()).collect();
        if v.is_empty() {
            return None;
        }
        v.sort_by(f64::total_cmp);
        let q = |p: f64| {
            let pos = p * (v.len() - 1) as f64;
            let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
            v[lo] + (v[hi] - v[lo]) * (pos - lo as f64)
        };
        Some(Quantiles { min: v[0], q1: q(0.25), median: q(0.5), q3: q(0.75), max: v[v.len() - 1] })
    }
}

/// One histogram bin `[lo, hi)` of axis angles (degrees).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Bin {
    /// Lower edge (inclusive).
    pub lo: f64,
    /// Upper edge (exclusive; the last bin includes 180°).
    pub hi: f64,
    /// Number of pairs in the bin.
    pub count: usize,
}

/// Where the least-squares meeting point of a set of axes lies relative to the cameras.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct MeetingPoint {
    /// The point minimising the summed squared distance to all optical axes; `None` when
    /// the axes are (nearly) all parallel and no such point is defined.
    pub point: Option<[f64; 3]>,
    /// Share of cameras with the point in front (0 when there is no point).
    pub in_front_share: f64,
    /// Median angle between an optical axis and the direction to the point (degrees).
    pub median_miss_deg: Option<f64>,
}

/// Least-squares meeting point of the optical axes of `poses`.
pub fn meeting_point_of(poses: &[Pose]) -> MeetingPoint {
    let mut a = Matrix3::<f64>::zeros();
    let mut b = Vector3::<f64>::zeros();
    let mut axes = Vec::with_capacity(poses.len());
    for p in poses {
        let Some(d) = p.axis().try_normalize() else {
            continue;
        };
        let c = p.center();
        let dn = Vector3::new(d.x, d.y, d.z);
        let proj = Matrix3::identity() - dn * dn.transpose();
        a += proj;
        b += proj * Vector3::new(c.x, c.y, c.z);
        axes.push((c, d));
    }
    let none = MeetingPoint { point: None, in_front_share: 0.0, median_miss_deg: None };
    if axes.len() < 2 {
        return none;
    }
    // A = Σ (I − d dᵀ); its smallest eigenvalue is ≈ (1 − cos θ) for axes spread by θ.
    // Below 1 − cos(0.5°) per camera the point is numerically meaningless.
    let eig = SymmetricEigen::new(a);
    let lmin = eig.eigenvalues.min();
    if lmin.is_nan() || lmin <= axes.len() as f64 * (1.0 - 0.5_f64.to_radians().cos()) {
        return none;
    }
    let Some(w) = a.lu().solve(&b) else {
        return none;
    };
    let w = DVec3::new(w.x, w.y, w.z);
    let mut front = 0;
    let mut miss = Vec::with_capacity(axes.len());
    for (c, d) in &axes {
        let to_w = w - *c;
        if d.dot(to_w) > 0.0 {
            front += 1;
        }
        if let Some(u) = to_w.try_normalize() {
            miss.push(d.dot(u).clamp(-1.0, 1.0).acos().to_degrees());
        }
    }
    MeetingPoint {
        point: Some(w.to_array()),
        in_front_share: front as f64 / axes.len() as f64,
        median_miss_deg: Quantiles::of(&miss).map(|q| q.median),
    }
}

fn ser_repr<S: Serializer>(r: &Repr, s: S) -> std::result::Result<S::Ok, S::Error> {
    s.serialize_str(r.as_str())
}

/// The statistics of a rig and the recommended representation.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RigStats {
    /// Frames in the rig.
    pub frames: usize,
    /// File format of the rig.
    pub format: RigFormat,
    /// Unordered or trajectory.
    pub kind: RigKind,
    /// Cameras per sampled sequence.
    pub n: usize,
    /// Number of sampled sequences.
    pub sequences: usize,
    /// Minimum frame gap used for trajectories (1 for unordered rigs).
    pub min_gap: usize,
    /// Unordered camera pairs analysed (sequences × C(n, 2)).
    pub pairs: usize,
    /// Pairwise optical-axis angles (degrees).
    pub axis_angle_deg: Quantiles,
    /// 10° bins over 0..180.
    pub axis_angle_histogram: Vec<Bin>,
    /// Share of pairs whose axes are parallel within θ_min (midpoint fallback).
    pub degenerate_share: f64,
    /// Share of pair-t rows masked (meeting point behind a camera).
    pub masked_share: f64,
    /// `|t_k|` of valid pair-t rows divided by the pair's baseline `|C_i − C_j|`: the
    /// distance to the meeting point in baselines.
    pub pair_t_norm_over_baseline: Option<Quantiles>,
    /// Median over sequences of the coefficient of variation (std/mean) of the valid pair-t
    /// norms before normalisation: how much the targets of one sequence differ in length.
    pub pair_t_norm_cv: Option<f64>,
    /// Mean over sequences of the share of cameras in front of which the sequence's
    /// least-squares meeting point lies (0 for a sequence without one).
    pub sequence_in_front_share: f64,
    /// Share of sequences whose axes are so parallel that no meeting point exists.
    pub sequences_without_meeting_point: f64,
    /// Median over sequences of the median axis-to-meeting-point angle (degrees).
    pub sequence_median_miss_deg: Option<f64>,
    /// The meeting point of all frames of the rig.
    pub rig_meeting_point: MeetingPoint,
    /// The representation the criterion picks.
    #[serde(serialize_with = "ser_repr")]
    pub recommendation: Repr,
    /// Human-readable justification with the numbers of the criterion.
    pub reason: String,
}

/// Samples sequences from the rig and computes [`RigStats`] (see the module doc for the
/// recommendation criterion).
pub fn rig_stats(rig: &Rig, opts: &RigStatsOptions) -> Result<RigStats> {
    if opts.sequences == 0 {
        return Err(Error::InvalidInput("rig-stats needs at least one sequence".into()));
    }
    let seqs = sample_sequences(rig, opts.n..=opts.n, opts.sequences, opts.seed, &opts.sample)?;
    let poses: Vec<Pose> = seqs.iter().flatten().map(|&f| rig.poses[f]).collect();
    let mut offsets = vec![0usize];
    for s in &seqs {
        offsets.push(offsets[offsets.len() - 1] + s.len());
    }
    let layout = BatchLayout::new(&offsets, poses.len())?;
    let pt = build_targets(&poses, &layout, Repr::PairT, &opts.targets)?;

    let mut angles = Vec::with_capacity(layout.num_pairs());
    let mut ratios = Vec::new();
    let mut cvs = Vec::new();
    let mut in_front = 0.0;
    let mut without = 0usize;
    let mut misses = Vec::new();
    let mut pair_index = 0;
    for s in 0..layout.num_sequences() {
        let cams = &poses[layout.cameras(s)];
        let mut norms = Vec::new();
        for (i, j) in pairs(cams.len()) {
            let (di, dj) = (cams[i].axis(), cams[j].axis());
            let cos = di.normalize_or_zero().dot(dj.normalize_or_zero());
            angles.push(cos.clamp(-1.0, 1.0).acos().to_degrees());
            let baseline = (cams[i].center() - cams[j].center()).length();
            for row in [2 * pair_index, 2 * pair_index + 1] {
                if pt.mask[row] > 0.0 {
                    let norm = DVec3::from_array(pt.raw[row]).length();
                    norms.push(norm);
                    if baseline > 0.0 {
                        ratios.push(norm / baseline);
                    }
                }
            }
            pair_index += 1;
        }
        if norms.len() >= 2 {
            let m = norms.iter().sum::<f64>() / norms.len() as f64;
            let var = norms.iter().map(|x| (x - m).powi(2)).sum::<f64>() / norms.len() as f64;
            if m > 0.0 {
                cvs.push(var.sqrt() / m);
            }
        }
        let mp = meeting_point_of(cams);
        if mp.point.is_none() {
            without += 1;
        }
        in_front += mp.in_front_share;
        if let Some(m) = mp.median_miss_deg {
            misses.push(m);
        }
    }

    let nseq = layout.num_sequences() as f64;
    let axis_angle_deg =
        Quantiles::of(&angles).ok_or_else(|| Error::Geometry("no camera pairs to analyse".into()))?;
    let mut histogram: Vec<Bin> =
        (0..18).map(|k| Bin { lo: 10.0 * k as f64, hi: 10.0 * (k + 1) as f64, count: 0 }).collect();
    for a in &angles {
        let k = ((a / 10.0).floor() as usize).min(17);
        histogram[k].count += 1;
    }
    let degenerate_share = pt.degenerate.iter().filter(|&&d| d).count() as f64 / pt.degenerate.len() as f64;
    let masked_share = pt.mask.iter().filter(|&&m| m == 0.0).count() as f64 / pt.mask.len() as f64;
    let sequence_in_front_share = in_front / nseq;

    let (recommendation, reason) = recommend(axis_angle_deg.median, sequence_in_front_share, masked_share);
    Ok(RigStats {
        frames: rig.len(),
        format: rig.format,
        kind: rig.kind,
        n: opts.n,
        sequences: seqs.len(),
        min_gap: opts.sample.effective_gap(rig.kind),
        pairs: angles.len(),
        axis_angle_deg,
        axis_angle_histogram: histogram,
        degenerate_share,
        masked_share,
        pair_t_norm_over_baseline: Quantiles::of(&ratios),
        pair_t_norm_cv: Quantiles::of(&cvs).map(|q| q.median),
        sequence_in_front_share,
        sequences_without_meeting_point: without as f64 / nseq,
        sequence_median_miss_deg: Quantiles::of(&misses).map(|q| q.median),
        rig_meeting_point: meeting_point_of(&rig.poses),
        recommendation,
        reason,
    })
}

/// The decision rule of the module doc, on its three numbers.
pub fn recommend(median_angle_deg: f64, in_front_share: f64, masked_share: f64) -> (Repr, String) {
    let mut failed = Vec::new();
    if median_angle_deg.is_nan() || median_angle_deg < MIN_MEDIAN_AXIS_ANGLE_DEG {
        failed.push(format!(
            "the optical axes are nearly parallel (median pairwise angle {median_angle_deg:.1}° < {MIN_MEDIAN_AXIS_ANGLE_DEG}°), so their meeting point is ill-conditioned"
        ));
    }
    if in_front_share.is_nan() || in_front_share < MIN_IN_FRONT_SHARE {
        failed.push(format!(
            "the axes do not meet in front of the cameras (meeting point in front of {:.0}% of cameras < {:.0}%)",
            100.0 * in_front_share,
            100.0 * MIN_IN_FRONT_SHARE
        ));
    }
    if masked_share.is_nan() || masked_share > MAX_MASKED_SHARE {
        failed.push(format!(
            "{:.0}% of pair-t rows would be masked (> {:.0}%)",
            100.0 * masked_share,
            100.0 * MAX_MASKED_SHARE
        ));
    }
    if failed.is_empty() {
        (
            Repr::PairT,
            format!(
                "centre-facing rig: the optical axes converge (median pairwise angle {median_angle_deg:.1}° ≥ {MIN_MEDIAN_AXIS_ANGLE_DEG}°) and meet in front of the cameras ({:.0}% of cameras ≥ {:.0}%), with {:.0}% masked pair-t rows (≤ {:.0}%)",
                100.0 * in_front_share,
                100.0 * MIN_IN_FRONT_SHARE,
                100.0 * masked_share,
                100.0 * MAX_MASKED_SHARE
            ),
        )
    } else {
        (Repr::RelativeT, failed.join("; "))
    }
}
