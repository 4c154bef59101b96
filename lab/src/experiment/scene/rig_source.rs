//! A rig file as a scene source: where its landmark cloud goes, and its frames split into
//! training, validation and test layouts.
use super::{outer, MAX_VIEWS};
use glam::{DMat3, DVec3};
use tgraph::geometry::pose::Pose;
use tgraph::geometry::rigs::{Rig, RigKind};
use tgraph::geometry::sample::{split_frames, SampleOptions, DEFAULT_MIN_GAP};
use tgraph::{Error, Result};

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

/// Share of a rig file's frames held out (half for validation, half for testing).
pub const RIG_TEST_FRACTION: f64 = 0.25;
