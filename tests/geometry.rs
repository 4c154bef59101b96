//! Tests of the CPU geometry (issue 3): conventions, targets, metrics, rig loaders,
//! sampling and rig statistics, on synthetic rigs, the orbit rig the tests write and the TUM
//! trajectory (the fox rig's checks are in tests/fox_rig.rs).
mod common;
use common::{frame_name, orbit_path, orbit_rig, tum_path, ORBIT_FRAMES};
use glam::{DMat3, DQuat, DVec3, DVec4};
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::Path;
use tgraph::geometry::metrics::{
    aggregate_by_n, align_translations, align_translations_lstsq, batch_metrics, sequence_metrics, umeyama,
    Thresholds,
};
use tgraph::geometry::pose::{mat3_from_rows, Pose, ORTHONORMAL_TOLERANCE};
use tgraph::geometry::rig_stats::{rig_stats, RigStatsOptions};
use tgraph::geometry::rigs::{
    detect_format, load_rig, parse_colmap_images, parse_kitti, parse_nerf_transforms, parse_tum, Rig,
    RigFormat, RigKind,
};
use tgraph::geometry::sample::{sample_sequences, sample_sequences_from, split_frames, SampleOptions};
use tgraph::geometry::targets::{build_targets, pair_t, relative_t, TargetOptions};
use tgraph::geometry::tensors::{parse_pose_batch, read_pose_batch, write_pose_batch, PoseBatch};
use tgraph::pairs;
use tgraph::{BatchLayout, Error, Repr};

// ---- helpers ------------------------------------------------------------------------------

fn rand_rot(rng: &mut impl Rng) -> DMat3 {
    loop {
        let q = DVec4::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        );
        let l = q.length();
        if (0.1..1.0).contains(&l) {
            return DMat3::from_quat(DQuat::from_vec4(q / l));
        }
    }
}

fn rand_vec(rng: &mut impl Rng, r: f64) -> DVec3 {
    DVec3::new(rng.random_range(-r..r), rng.random_range(-r..r), rng.random_range(-r..r))
}

fn rand_unit(rng: &mut impl Rng) -> DVec3 {
    loop {
        let v = rand_vec(rng, 1.0);
        let l = v.length();
        if (0.1..1.0).contains(&l) {
            return v / l;
        }
    }
}

fn rand_pose(rng: &mut impl Rng) -> Pose {
    Pose::new(rand_rot(rng), rand_vec(rng, 5.0))
}

/// n cameras on a sphere of radius ~3 looking roughly at the origin (a CO3D-like rig).
fn centre_facing(rng: &mut impl Rng, n: usize) -> Vec<Pose> {
    (0..n)
        .map(|_| {
            let eye = 3.0 * rand_unit(rng) * rng.random_range(0.8..1.2);
            let target = rand_vec(rng, 0.3);
            Pose::look_at(eye, target, rand_unit(rng)).unwrap()
        })
        .collect()
}

/// The pose perturbed by a rotation of up to `deg` and a centre shift of up to `dc`.
fn perturb(rng: &mut impl Rng, p: &Pose, deg: f64, dc: f64) -> Pose {
    let q = DMat3::from_axis_angle(rand_unit(rng), rng.random_range(0.0..deg).to_radians());
    Pose::from_center(q * p.r, p.center() + rand_vec(rng, dc))
}

fn close(a: DVec3, b: DVec3, tol: f64) -> bool {
    (a - b).length() <= tol
}

// ---- conventions ----------------------------------------------------------------------------

#[test]
fn co3d_conversion_known_case() {
    // PyTorch3D look_at_view_transform(dist=2, elev=0, azim=0): camera at (0, 0, 2) looking at
    // the origin, +y up: R = diag(-1, 1, -1), T = (0, 0, 2).
    let r_p3d = mat3_from_rows([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]]);
    let p = Pose::from_pytorch3d(r_p3d, DVec3::new(0.0, 0.0, 2.0));
    assert!(p.r.abs_diff_eq(mat3_from_rows([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]), 0.0));
    assert_eq!(p.t, DVec3::new(0.0, 0.0, 2.0));
    assert!(close(p.center(), DVec3::new(0.0, 0.0, 2.0), 1e-15));
    assert!(close(p.axis(), DVec3::new(0.0, 0.0, -1.0), 1e-15));
    // The origin is 2 in front; world up (+y) is image up (−y in OpenCV).
    assert!(close(p.transform_point(DVec3::ZERO), DVec3::new(0.0, 0.0, 2.0), 1e-15));
    assert!(p.transform_point(DVec3::Y).y < 0.0);
    // Row-major asymmetric case: R_p3d = rotation with a known row layout.
    let r_p3d = mat3_from_rows([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]);
    let p = Pose::from_pytorch3d(r_p3d, DVec3::new(1.0, 2.0, 3.0));
    // R = F R_p3dᵀ: R_p3dᵀ = [[0,-1,0],[1,0,0],[0,0,1]], rows 0 and 1 negated.
    assert!(p.r.abs_diff_eq(mat3_from_rows([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), 0.0));
    assert_eq!(p.t, DVec3::new(-1.0, -2.0, 3.0));
}

#[test]
fn co3d_conversion_maps_points_like_pytorch3d() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for _ in 0..100 {
        let r_p3d = rand_rot(&mut rng);
        let t_p3d = rand_vec(&mut rng, 3.0);
        let p = Pose::from_pytorch3d(r_p3d, t_p3d);
        p.validate(0).unwrap();
        let x = rand_vec(&mut rng, 4.0);
        // Row vector X R + T equals column vector Rᵀ X + T; OpenCV flips x and y.
        let p3d_cam = r_p3d.transpose() * x + t_p3d;
        let expected = DVec3::new(-p3d_cam.x, -p3d_cam.y, p3d_cam.z);
        assert!(close(p.transform_point(x), expected, 1e-12));
        let (r2, t2) = p.to_pytorch3d();
        assert!(r2.abs_diff_eq(r_p3d, 1e-15) && close(t2, t_p3d, 1e-15));
    }
}

#[test]
fn opengl_c2w_conversion() {
    // NeRF camera at (1, 2, 3) with identity c2w: looks along world −z, world +y is up.
    let m = glam::DMat4::from_cols(DVec4::X, DVec4::Y, DVec4::Z, DVec4::new(1.0, 2.0, 3.0, 1.0));
    let p = Pose::from_c2w_opengl(m);
    assert!(close(p.center(), DVec3::new(1.0, 2.0, 3.0), 1e-15));
    assert!(close(p.axis(), DVec3::new(0.0, 0.0, -1.0), 1e-15));
    assert!(p.transform_point(DVec3::new(1.0, 3.0, 3.0)).y < 0.0);
    let q = Pose::from_c2w_opencv(m);
    assert!(close(q.axis(), DVec3::Z, 1e-15));
}

#[test]
fn non_finite_pose_is_a_typed_error_naming_the_camera() {
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let mut poses: Vec<Pose> = (0..5).map(|_| rand_pose(&mut rng)).collect();
    let layout = BatchLayout::new(&[0, 2, 5], 5).unwrap();
    for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
        let mut p = poses.clone();
        p[3].t.y = bad;
        let e = build_targets(&p, &layout, Repr::PairT, &TargetOptions::default()).unwrap_err();
        assert!(matches!(e, Error::NonFinite { index: 3, .. }), "{e:?}");
        assert!(e.to_string().contains("camera 3"), "{e}");
    }
    poses[4].r.y_axis.z = f64::NAN;
    let e = build_targets(&poses, &layout, Repr::RelativeT, &TargetOptions::default()).unwrap_err();
    assert!(matches!(e, Error::NonFinite { index: 4, .. }), "{e:?}");
    assert!(e.to_string().contains("camera 4"), "{e}");
}

#[test]
fn non_orthonormal_rotation_is_rejected_with_the_documented_tolerance() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut p = rand_pose(&mut rng);
    // Within tolerance: a perturbation of 1e-5 (a rig file with 5 digits) passes.
    p.r.x_axis.x += 1e-5;
    p.validate(0).unwrap();
    p.r.x_axis.x += 1e-3;
    let e = p.validate(7).unwrap_err();
    match &e {
        Error::NotOrthonormal { index, deviation, tolerance } => {
            assert_eq!(*index, 7);
            assert_eq!(*tolerance, ORTHONORMAL_TOLERANCE);
            assert_eq!(*tolerance, 1e-4);
            assert!(*deviation > 1e-4);
        }
        other => panic!("expected NotOrthonormal, got {other:?}"),
    }
    assert!(e.to_string().contains("tolerance 1e-4"), "{e}");
    // A reflection is orthonormal but no rotation.
    let refl = Pose::new(DMat3::from_diagonal(DVec3::new(1.0, 1.0, -1.0)), DVec3::ZERO);
    assert!(matches!(refl.validate(0), Err(Error::Geometry(_))));
    // Through build_targets as well, naming the global camera.
    let mut poses: Vec<Pose> = (0..4).map(|_| rand_pose(&mut rng)).collect();
    poses[2].r *= 1.01;
    let layout = BatchLayout::uniform(2, 2).unwrap();
    let e = build_targets(&poses, &layout, Repr::PairT, &TargetOptions::default()).unwrap_err();
    assert!(matches!(e, Error::NotOrthonormal { index: 2, .. }), "{e:?}");
}

// ---- targets --------------------------------------------------------------------------------

#[test]
fn relative_t_satisfies_the_point_identity() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    for _ in 0..200 {
        let (pi, pj) = (rand_pose(&mut rng), rand_pose(&mut rng));
        let r_ij = pj.r * pi.r.transpose();
        let t_ij = relative_t(&pi, &pj);
        for _ in 0..5 {
            let x = rand_vec(&mut rng, 10.0);
            let (x_ci, x_cj) = (pi.transform_point(x), pj.transform_point(x));
            assert!(close(r_ij * x_ci + t_ij, x_cj, 1e-11));
        }
        let rel = pi.relative_to(&pj);
        assert!(rel.r.abs_diff_eq(r_ij, 1e-15) && close(rel.t, t_ij, 0.0));
    }
}

#[test]
fn pair_t_is_depth_along_the_axis_when_axes_intersect() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for _ in 0..200 {
        let w = rand_vec(&mut rng, 2.0);
        let (di, dj) = (rng.random_range(0.5..5.0), rng.random_range(0.5..5.0));
        let (ui, uj) = (rand_unit(&mut rng), rand_unit(&mut rng));
        if ui.dot(uj).abs() > 0.99 {
            continue; // too close to parallel for this test's claim
        }
        let pi = Pose::look_at(w - di * ui, w, rand_unit(&mut rng)).unwrap();
        let pj = Pose::look_at(w - dj * uj, w, rand_unit(&mut rng)).unwrap();
        let pt = pair_t(&pi, &pj, &TargetOptions::default());
        assert!(!pt.degenerate && pt.valid);
        assert!(close(pt.w, w, 1e-9), "{:?} vs {w:?}", pt.w);
        assert!(close(pt.t_ki, DVec3::new(0.0, 0.0, di), 1e-9), "{:?}", pt.t_ki);
        assert!(close(pt.t_kj, DVec3::new(0.0, 0.0, dj), 1e-9), "{:?}", pt.t_kj);
    }
}

#[test]
fn pair_t_falls_back_for_parallel_axes() {
    let r = DMat3::from_axis_angle(DVec3::new(0.3, 1.0, -0.2).normalize(), 0.7);
    let ci = DVec3::new(1.0, 2.0, 3.0);
    let cj = ci + r.transpose() * DVec3::new(0.5, 0.0, 0.0); // side by side
    let (pi, pj) = (Pose::from_center(r, ci), Pose::from_center(r, cj));
    let pt = pair_t(&pi, &pj, &TargetOptions::default());
    assert!(pt.degenerate);
    assert!(close(pt.w, 0.5 * (ci + cj), 1e-12));
    assert!(pt.t_ki.is_finite() && pt.t_kj.is_finite());
    // W sits on the cameras' common plane: half the baseline sideways, z ≈ 0.
    assert!(close(pt.t_ki, DVec3::new(0.25, 0.0, 0.0), 1e-12), "{:?}", pt.t_ki);
    // The same with an axis 0.5° off (still below θ_min = 1°).
    let rj = DMat3::from_axis_angle(DVec3::Y, 0.5_f64.to_radians()) * r;
    let pt = pair_t(&pi, &Pose::from_center(rj, cj), &TargetOptions::default());
    assert!(pt.degenerate && pt.t_ki.is_finite() && pt.t_kj.is_finite());
}

#[test]
fn pair_t_falls_back_for_collinear_facing_cameras() {
    // Two cameras on the z axis looking at each other: β = −1.
    let pi = Pose::look_at(DVec3::new(0.0, 0.0, -2.0), DVec3::ZERO, DVec3::Y).unwrap();
    let pj = Pose::look_at(DVec3::new(0.0, 0.0, 4.0), DVec3::ZERO, DVec3::Y).unwrap();
    let pt = pair_t(&pi, &pj, &TargetOptions::default());
    assert!(pt.degenerate && pt.valid);
    assert!(close(pt.w, DVec3::new(0.0, 0.0, 1.0), 1e-12));
    assert!(close(pt.t_ki, DVec3::new(0.0, 0.0, 3.0), 1e-12));
    assert!(close(pt.t_kj, DVec3::new(0.0, 0.0, 3.0), 1e-12));
    // Collinear, both looking the same way (one behind the other).
    let pj = Pose::look_at(DVec3::new(0.0, 0.0, 4.0), DVec3::new(0.0, 0.0, 9.0), DVec3::Y).unwrap();
    let pt = pair_t(&pi, &pj, &TargetOptions::default());
    assert!(pt.degenerate && pt.t_ki.is_finite() && pt.t_kj.is_finite());
    assert!(!pt.valid, "W between them is behind camera j");
}

#[test]
fn degeneracy_test_is_one_minus_beta_squared_below_sin2_theta_min() {
    let opts = TargetOptions::default();
    let pi = Pose::from_center(DMat3::IDENTITY, DVec3::ZERO);
    for (deg, degenerate) in [(0.0, true), (0.99, true), (1.01, false), (179.01, true), (178.9, false)] {
        let r = DMat3::from_axis_angle(DVec3::Y, f64::to_radians(deg));
        let pj = Pose::from_center(r.transpose(), DVec3::new(1.0, 0.0, 0.0));
        let pt = pair_t(&pi, &pj, &opts);
        let beta = pi.axis().dot(pj.axis());
        assert_eq!(1.0 - beta * beta < opts.sin2_min(), degenerate, "{deg}°");
        assert_eq!(pt.degenerate, degenerate, "{deg}°");
        assert!(pt.t_ki.is_finite() && pt.t_kj.is_finite());
    }
    // θ_min = 0 still never divides by zero.
    let zero = TargetOptions { theta_min_deg: 0.0 };
    let pt = pair_t(&pi, &Pose::from_center(DMat3::IDENTITY, DVec3::X), &zero);
    assert!(pt.degenerate && pt.t_ki.is_finite());
    assert!(TargetOptions { theta_min_deg: f64::NAN }.validate().is_err());
}

#[test]
fn targets_are_frame_independent() {
    // A similarity of the world leaves normalised targets, masks and fallbacks unchanged,
    // including for degenerate pairs.
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    for repr in [Repr::PairT, Repr::RelativeT] {
        for _ in 0..30 {
            let mut poses = centre_facing(&mut rng, 6);
            // Make pair (0, 1) parallel and pair (2, 3) collinear facing.
            poses[1] = Pose::from_center(poses[0].r, poses[0].center() + rand_vec(&mut rng, 1.0));
            let c2 = poses[2].center();
            poses[3] = Pose::look_at(c2 + 2.0 * poses[2].axis(), c2, rand_unit(&mut rng)).unwrap();
            let (s, q, off) = (rng.random_range(0.1..10.0), rand_rot(&mut rng), rand_vec(&mut rng, 100.0));
            let moved: Vec<Pose> = poses.iter().map(|p| p.transformed_world(s, q, off)).collect();
            let layout = BatchLayout::uniform(1, 6).unwrap();
            let a = build_targets(&poses, &layout, repr, &TargetOptions::default()).unwrap();
            let b = build_targets(&moved, &layout, repr, &TargetOptions::default()).unwrap();
            assert_eq!(a.mask, b.mask);
            assert_eq!(a.degenerate, b.degenerate);
            assert!(a.degenerate[0] && a.degenerate[pairs(6).position(|p| p == (2, 3)).unwrap()]);
            for (x, y) in a.targets.iter().zip(&b.targets) {
                assert!((x - y).abs() < 1e-5, "{x} vs {y}");
            }
        }
    }
}

#[test]
fn coincident_cameras_are_a_clear_error() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let c = DVec3::new(1.0, -2.0, 0.5);
    let mut poses = centre_facing(&mut rng, 3);
    poses.extend((0..4).map(|_| Pose::from_center(rand_rot(&mut rng), c)));
    let layout = BatchLayout::new(&[0, 3, 7], 7).unwrap();
    for repr in [Repr::PairT, Repr::RelativeT] {
        let e = build_targets(&poses, &layout, repr, &TargetOptions::default()).unwrap_err();
        assert!(matches!(e, Error::CoincidentCameras { sequence: 1, .. }), "{e:?}");
        assert!(e.to_string().contains("all cameras coincide"), "{e}");
    }
    // Two coincident cameras among others are fine.
    let mut poses = centre_facing(&mut rng, 4);
    poses[1] = Pose::from_center(rand_rot(&mut rng), poses[0].center());
    let layout = BatchLayout::uniform(1, 4).unwrap();
    build_targets(&poses, &layout, Repr::RelativeT, &TargetOptions::default()).unwrap();
}

#[test]
fn target_rows_follow_the_spec_layout() {
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let poses = centre_facing(&mut rng, 7);
    let layout = BatchLayout::new(&[0, 3, 7], 7).unwrap();
    let opts = TargetOptions::default();
    let rel = build_targets(&poses, &layout, Repr::RelativeT, &opts).unwrap();
    let pt = build_targets(&poses, &layout, Repr::PairT, &opts).unwrap();
    assert_eq!(rel.num_rows(), 3 + 6);
    assert_eq!(pt.num_rows(), 2 * (3 + 6));
    assert_eq!(rel.targets.len(), 3 * rel.num_rows());
    assert_eq!(rel.degenerate.len(), 9);
    assert_eq!(pt.row_offsets, vec![0, 6, 18]);
    let mut p = 0;
    for s in 0..2 {
        let cams = layout.cameras(s);
        for (i, j) in pairs(layout.n(s)) {
            let (pi, pj) = (&poses[cams.start + i], &poses[cams.start + j]);
            let want = relative_t(pi, pj) / rel.scale[s];
            let got = DVec3::new(
                rel.targets[3 * p] as f64,
                rel.targets[3 * p + 1] as f64,
                rel.targets[3 * p + 2] as f64,
            );
            assert!(close(got, want, 1e-6));
            let pair = pair_t(pi, pj, &opts);
            for (row, v) in [(2 * p, pair.t_ki), (2 * p + 1, pair.t_kj)] {
                assert_eq!(pt.raw[row], v.to_array());
                if pair.valid {
                    let got = DVec3::new(
                        pt.targets[3 * row] as f64,
                        pt.targets[3 * row + 1] as f64,
                        pt.targets[3 * row + 2] as f64,
                    );
                    assert!(close(got, v / pt.scale[s], 1e-6));
                }
            }
            p += 1;
        }
    }
    // Each sequence's largest valid row has norm 1.
    for t in [&rel, &pt] {
        for s in 0..2 {
            let max = (t.row_offsets[s]..t.row_offsets[s + 1])
                .map(|r| {
                    let v = &t.targets[3 * r..3 * r + 3];
                    ((v[0] * v[0] + v[1] * v[1] + v[2] * v[2]) as f64).sqrt()
                })
                .fold(0.0, f64::max);
            assert!((max - 1.0).abs() < 1e-6, "{max}");
        }
    }
}

#[test]
fn masked_rows_are_zero_and_all_masked_sequences_are_no_error() {
    // Parallel side-by-side cameras looking away from each other's W: every pair masked.
    let r = DMat3::IDENTITY;
    let poses: Vec<Pose> = (0..3)
        .map(|k| {
            let a = DMat3::from_axis_angle(DVec3::Y, (20.0 * k as f64).to_radians());
            // Diverging axes: they meet behind the cameras.
            Pose::from_center(a.transpose() * r, DVec3::new(k as f64, 0.0, 0.0))
        })
        .collect();
    let layout = BatchLayout::uniform(1, 3).unwrap();
    let t = build_targets(&poses, &layout, Repr::PairT, &TargetOptions::default()).unwrap();
    assert!(t.mask.iter().all(|&m| m == 0.0), "{:?}", t.mask);
    assert!(t.targets.iter().all(|&v| v == 0.0));
    assert!(t.scale[0] > 0.0);
}

fn check_targets_invariants(poses: &[Pose], layout: &BatchLayout, repr: Repr) -> Result<(), String> {
    let t = match build_targets(poses, layout, repr, &TargetOptions::default()) {
        Ok(t) => t,
        Err(Error::CoincidentCameras { .. }) => return Ok(()),
        Err(e) => return Err(format!("unexpected error {e}")),
    };
    if t.num_rows() != layout.num_rows(repr) || t.targets.len() != 3 * t.num_rows() {
        return Err("row count".into());
    }
    for r in 0..t.num_rows() {
        let v = &t.targets[3 * r..3 * r + 3];
        if !v.iter().all(|x| x.is_finite()) || !t.raw[r].iter().all(|x| x.is_finite()) {
            return Err(format!("non-finite row {r}"));
        }
        let norm = ((v[0] as f64).powi(2) + (v[1] as f64).powi(2) + (v[2] as f64).powi(2)).sqrt();
        if norm > 1.0 + 1e-6 {
            return Err(format!("row {r} has norm {norm}"));
        }
        let m = t.mask[r];
        if m != 0.0 && m != 1.0 {
            return Err(format!("mask {m}"));
        }
        if m == 0.0 && v.iter().any(|&x| x != 0.0) {
            return Err(format!("masked row {r} is not zero"));
        }
    }
    match repr {
        Repr::RelativeT => {
            if t.mask.iter().any(|&m| m != 1.0) {
                return Err("relative-t rows must all be valid".into());
            }
        }
        Repr::PairT => {
            for p in 0..t.num_rows() / 2 {
                let (a, b) = (t.raw[2 * p], t.raw[2 * p + 1]);
                let valid = a[2] > 0.0 && b[2] > 0.0;
                if t.mask[2 * p] != t.mask[2 * p + 1] || (t.mask[2 * p] == 1.0) != valid {
                    return Err(format!("mask of pair {p} inconsistent"));
                }
            }
        }
    }
    Ok(())
}

fn pose_strategy() -> impl Strategy<Value = Pose> {
    (prop::array::uniform4(-1.0f64..1.0), prop::array::uniform3(-10.0f64..10.0)).prop_map(|(q, c)| {
        let q = DVec4::from_array(q);
        let r = match q.try_normalize() {
            Some(q) => DMat3::from_quat(DQuat::from_vec4(q)),
            None => DMat3::IDENTITY,
        };
        Pose::from_center(r, DVec3::from_array(c))
    })
}

/// Random rigs with a share of deliberately degenerate cameras: copies of camera 0's
/// rotation (parallel), copies of its centre (coincident), tiny offsets.
fn rig_strategy() -> impl Strategy<Value = Vec<Pose>> {
    prop::collection::vec((pose_strategy(), 0u8..6, -1e-6f64..1e-6), 2..=8).prop_map(|cams| {
        let first = cams[0].0;
        cams.into_iter()
            .map(|(p, mode, eps)| match mode {
                0 => Pose::from_center(first.r, p.center()),
                1 => Pose::from_center(p.r, first.center() + DVec3::splat(eps)),
                2 => Pose::from_center(first.r, first.center() + DVec3::new(eps, 0.0, 0.0)),
                _ => p,
            })
            .collect()
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]

    #[test]
    fn random_rigs_give_finite_normalised_consistent_targets(
        seqs in prop::collection::vec(rig_strategy(), 1..4)
    ) {
        let mut offsets = vec![0];
        let mut poses = Vec::new();
        for s in &seqs {
            poses.extend_from_slice(s);
            offsets.push(poses.len());
        }
        let layout = BatchLayout::new(&offsets, poses.len()).unwrap();
        for repr in [Repr::PairT, Repr::RelativeT] {
            if let Err(e) = check_targets_invariants(&poses, &layout, repr) {
                prop_assert!(false, "{repr}: {e}");
            }
        }
    }
}

/// One random camera pair, biased towards the hard cases.
fn hard_pair(rng: &mut ChaCha8Rng) -> (Pose, Pose) {
    let pi = Pose::from_center(rand_rot(rng), rand_vec(rng, 10.0));
    let tiny = 10f64.powf(rng.random_range(-15.0..-3.0));
    let pj = match rng.random_range(0..7) {
        // near-parallel axes, any angle up to 2° and down to ~0
        0 => Pose::from_center(
            DMat3::from_axis_angle(rand_unit(rng), tiny.min(0.035)) * pi.r,
            pi.center() + rand_vec(rng, 1.0),
        ),
        // collinear facing, slightly perturbed
        1 => {
            let c = pi.center() + rng.random_range(0.01..5.0) * pi.axis();
            let p = Pose::look_at(c, pi.center(), rand_unit(rng)).unwrap_or(pi);
            Pose::from_center(DMat3::from_axis_angle(rand_unit(rng), tiny) * p.r, p.center())
        }
        // collinear, same direction
        2 => Pose::from_center(pi.r, pi.center() + rng.random_range(-5.0..5.0) * pi.axis()),
        // tiny baseline, random rotation
        3 => Pose::from_center(rand_rot(rng), pi.center() + tiny * rand_unit(rng)),
        // tiny baseline and nearly parallel
        4 => Pose::from_center(
            DMat3::from_axis_angle(rand_unit(rng), tiny) * pi.r,
            pi.center() + tiny * rand_unit(rng),
        ),
        // the very same camera
        5 => pi,
        _ => Pose::from_center(rand_rot(rng), rand_vec(rng, 10.0)),
    };
    (pi, pj)
}

#[test]
fn a_million_random_pairs_never_give_non_finite_targets() {
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let opts = TargetOptions::default();
    let mut degenerate = 0usize;
    for k in 0..1_000_000 {
        let (pi, pj) = hard_pair(&mut rng);
        let pt = pair_t(&pi, &pj, &opts);
        let rt = relative_t(&pi, &pj);
        assert!(
            pt.t_ki.is_finite() && pt.t_kj.is_finite() && pt.w.is_finite() && rt.is_finite(),
            "pair {k}: {pi:?} {pj:?} → {pt:?} {rt:?}"
        );
        degenerate += pt.degenerate as usize;
    }
    // The generator does exercise the fallback heavily.
    assert!(degenerate > 300_000, "{degenerate}");
}

#[test]
fn a_million_random_rigs_through_build_targets() {
    let mut rng = ChaCha8Rng::seed_from_u64(10);
    let layout = BatchLayout::uniform(1, 3).unwrap();
    for _ in 0..1_000_000 {
        let (a, b) = hard_pair(&mut rng);
        let (_, c) = hard_pair(&mut rng);
        let poses = [a, b, c];
        for repr in [Repr::PairT, Repr::RelativeT] {
            check_targets_invariants(&poses, &layout, repr).unwrap();
        }
    }
}

// ---- metrics --------------------------------------------------------------------------------

#[test]
fn perfect_predictions_score_one() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for n in 2..=8 {
        let gt = centre_facing(&mut rng, n);
        let (s, q, off) = (0.37, rand_rot(&mut rng), rand_vec(&mut rng, 5.0));
        let pred: Vec<Pose> = gt.iter().map(|p| p.transformed_world(s, q, off)).collect();
        let m = sequence_metrics(&pred, &gt, &Thresholds::default(), None).unwrap();
        assert_eq!((m.rotation_acc, m.camera_center_acc, m.translation_acc), (1.0, 1.0, 1.0));
        assert_eq!(m.rotation_errors_deg.len(), n * (n - 1));
        assert!(m.rotation_errors_deg.iter().all(|&e| e < 1e-5));
        assert!(m.center_errors.iter().chain(&m.translation_errors).all(|&e| e < 1e-9));
    }
}

#[test]
fn every_metric_is_invariant_to_a_similarity_of_the_predictions() {
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let th = Thresholds::default();
    for _ in 0..50 {
        let n = rng.random_range(2..=8);
        let gt = centre_facing(&mut rng, n);
        let pred: Vec<Pose> = gt.iter().map(|p| perturb(&mut rng, p, 30.0, 0.8)).collect();
        let (s, q, off) = (rng.random_range(0.05..20.0), rand_rot(&mut rng), rand_vec(&mut rng, 50.0));
        let moved: Vec<Pose> = pred.iter().map(|p| p.transformed_world(s, q, off)).collect();
        let a = sequence_metrics(&pred, &gt, &th, None).unwrap();
        let b = sequence_metrics(&moved, &gt, &th, None).unwrap();
        for (x, y) in [
            (&a.rotation_errors_deg, &b.rotation_errors_deg),
            (&a.center_errors, &b.center_errors),
            (&a.translation_errors, &b.translation_errors),
        ] {
            for (u, v) in x.iter().zip(y) {
                assert!((u - v).abs() < 1e-5, "{u} vs {v}");
            }
        }
        assert_eq!(a.rotation_acc, b.rotation_acc);
        assert_eq!(a.camera_center_acc, b.camera_center_acc);
        assert_eq!(a.translation_acc, b.translation_acc);
        if n == 2 {
            assert_eq!(a.camera_center_acc, 1.0, "n = 2 is trivially aligned");
        }
    }
}

#[test]
fn umeyama_recovers_a_known_similarity() {
    let mut rng = ChaCha8Rng::seed_from_u64(13);
    for k in 3..20 {
        let src: Vec<DVec3> = (0..k).map(|_| rand_vec(&mut rng, 3.0)).collect();
        let (s, r, t) = (rng.random_range(0.1..10.0), rand_rot(&mut rng), rand_vec(&mut rng, 10.0));
        let dst: Vec<DVec3> = src.iter().map(|x| s * (r * *x) + t).collect();
        let sim = umeyama(&src, &dst).unwrap();
        assert!((sim.s - s).abs() < 1e-9 * s, "{} vs {s}", sim.s);
        assert!(sim.r.abs_diff_eq(r, 1e-9));
        assert!(close(sim.t, t, 1e-8));
        assert!((sim.r.determinant() - 1.0).abs() < 1e-12);
    }
    // Mirrored data still yields a proper rotation.
    let src: Vec<DVec3> = (0..10).map(|_| rand_vec(&mut rng, 3.0)).collect();
    let dst: Vec<DVec3> = src.iter().map(|x| DVec3::new(x.x, x.y, -x.z)).collect();
    assert!((umeyama(&src, &dst).unwrap().r.determinant() - 1.0).abs() < 1e-12);
    // Collapsed predictions map to the centroid instead of dividing by zero.
    let sim = umeyama(&[DVec3::ONE; 4], &dst[..4]).unwrap();
    assert_eq!(sim.s, 0.0);
}

#[test]
fn closed_form_translation_alignment_equals_least_squares() {
    let mut rng = ChaCha8Rng::seed_from_u64(14);
    for _ in 0..100 {
        let n = rng.random_range(2..=10);
        let gt = centre_facing(&mut rng, n);
        let pred: Vec<Pose> = gt
            .iter()
            .map(|p| perturb(&mut rng, p, 20.0, 1.0).transformed_world(2.0, rand_rot(&mut rng), DVec3::ONE))
            .collect();
        let (s1, u1) = align_translations(&pred, &gt);
        let (s2, u2) = align_translations_lstsq(&pred, &gt).unwrap();
        assert!((s1 - s2).abs() < 1e-9 * (1.0 + s2.abs()), "{s1} vs {s2}");
        assert!(close(u1, u2, 1e-8 * (1.0 + u2.length())), "{u1:?} vs {u2:?}");
    }
}

#[test]
fn scene_scale_uses_all_frames_when_given() {
    let mut rng = ChaCha8Rng::seed_from_u64(15);
    let all = centre_facing(&mut rng, 20);
    let gt = &all[..5];
    let pred: Vec<Pose> = gt.iter().map(|p| perturb(&mut rng, p, 5.0, 0.3)).collect();
    let th = Thresholds::default();
    let a = sequence_metrics(&pred, gt, &th, None).unwrap();
    let b = sequence_metrics(&pred, gt, &th, Some(&all)).unwrap();
    let ratio = a.scene_scale / b.scene_scale;
    for (x, y) in a.center_errors.iter().zip(&b.center_errors) {
        assert!((x / y * ratio - 1.0).abs() < 1e-9 || *x < 1e-12);
    }
    // Coincident ground truth is an error, not a NaN.
    let same = vec![Pose::IDENTITY; 3];
    assert!(sequence_metrics(&same, &same, &th, None).is_err());
}

#[test]
fn an_error_exactly_at_a_threshold_is_not_accurate() {
    // docs/spec.md §6 and RelPose++'s evaluation count an error as accurate when strictly below the
    // threshold (`np.mean(errors < 15)`): one exactly at it is a miss.
    assert_eq!(Thresholds::default(), Thresholds { rotation_deg: 15.0, center: 0.2, translation: 0.2 });
    let mut rng = ChaCha8Rng::seed_from_u64(18);
    let gt = centre_facing(&mut rng, 6);
    let pred: Vec<Pose> = gt.iter().map(|p| perturb(&mut rng, p, 25.0, 0.8)).collect();
    let base = sequence_metrics(&pred, &gt, &Thresholds::default(), None).unwrap();
    type Pick = fn(&tgraph::geometry::metrics::SequenceMetrics) -> (&[f64], f64);
    type Set = fn(&mut Thresholds, f64);
    let metrics: [(&str, Set, Pick); 3] = [
        ("rotation", |t, v| t.rotation_deg = v, |m| (&m.rotation_errors_deg, m.rotation_acc)),
        ("camera centre", |t, v| t.center = v, |m| (&m.center_errors, m.camera_center_acc)),
        ("translation", |t, v| t.translation = v, |m| (&m.translation_errors, m.translation_acc)),
    ];
    for (what, set, pick) in metrics {
        let (errors, _) = pick(&base);
        let mut sorted = errors.to_vec();
        sorted.sort_by(f64::total_cmp);
        let at = sorted[sorted.len() / 2];
        let below = errors.iter().filter(|&&e| e < at).count();
        let equal = errors.iter().filter(|&&e| e == at).count();
        assert!(equal >= 1 && below >= 1, "{what}: {errors:?}");
        let acc = |threshold: f64| {
            let mut th = Thresholds::default();
            set(&mut th, threshold);
            pick(&sequence_metrics(&pred, &gt, &th, None).unwrap()).1
        };
        let k = errors.len() as f64;
        assert_eq!(acc(at), below as f64 / k, "{what}: an error equal to the threshold counted");
        assert_eq!(acc(at.next_up()), (below + equal) as f64 / k, "{what}: just above the threshold");
        assert_eq!(acc(at.next_down()), below as f64 / k, "{what}: just below the threshold");
    }
}

#[test]
fn aggregation_averages_sequences_then_groups_by_n() {
    let mut rng = ChaCha8Rng::seed_from_u64(16);
    let mut gt = Vec::new();
    let mut pred = Vec::new();
    let mut offsets = vec![0];
    for n in [3, 3, 5, 8, 8, 8] {
        let g = centre_facing(&mut rng, n);
        pred.extend(g.iter().map(|p| perturb(&mut rng, p, 25.0, 0.6)));
        gt.extend(g);
        offsets.push(gt.len());
    }
    let layout = BatchLayout::new(&offsets, gt.len()).unwrap();
    let seqs = batch_metrics(&pred, &gt, &layout, &Thresholds::default()).unwrap();
    let by_n = aggregate_by_n(&seqs);
    assert_eq!(by_n.keys().copied().collect::<Vec<_>>(), vec![3, 5, 8]);
    assert_eq!(by_n[&8].sequences, 3);
    let mean8 = (seqs[3].rotation_acc + seqs[4].rotation_acc + seqs[5].rotation_acc) / 3.0;
    assert!((by_n[&8].rotation_acc - mean8).abs() < 1e-15);
    assert_eq!(by_n[&5].camera_center_acc, seqs[2].camera_center_acc);
}

// ---- rigs -----------------------------------------------------------------------------------

#[test]
fn the_orbit_rig_reads_back_the_same_in_every_format() {
    let rig = orbit_rig();
    let cases = [
        (&rig.colmap, RigFormat::Colmap, RigKind::Unordered),
        (&rig.nerf, RigFormat::Nerf, RigKind::Unordered),
        (&rig.tum, RigFormat::Tum, RigKind::Trajectory),
        (&rig.kitti, RigFormat::Kitti, RigKind::Trajectory),
    ];
    for (path, format, kind) in cases {
        let loaded = load_rig(path).unwrap();
        assert_eq!((loaded.format, loaded.kind, loaded.len()), (format, kind, ORBIT_FRAMES), "{format}");
        for (k, (a, b)) in loaded.poses.iter().zip(&rig.poses).enumerate() {
            // Quaternion formats round-trip through a normalisation: ~1e-15, not bitwise.
            assert!(a.r.abs_diff_eq(b.r, 1e-12), "{format} frame {k}: R {:?} vs {:?}", a.r, b.r);
            assert!(close(a.center(), b.center(), 1e-12), "{format} frame {k}: centre");
            a.validate(k).unwrap();
        }
        if matches!(format, RigFormat::Colmap | RigFormat::Nerf) {
            assert_eq!(loaded.names[0], "images/0001.jpg", "{format}");
            assert_eq!(loaded.names[ORBIT_FRAMES - 1], frame_name(ORBIT_FRAMES - 1), "{format}");
        }
    }
    // Centre-facing: every camera looks at the object (within its 0.3 jitter) from 3.5–4.5.
    for p in &rig.poses {
        let c = p.center();
        assert!((3.5..4.5).contains(&c.length()));
        let miss = (c + p.axis() * p.axis().dot(-c) - DVec3::ZERO).length();
        assert!(miss < 0.3 * 3f64.sqrt(), "the optical axis passes {miss} from the origin");
    }
}

#[test]
fn tum_loader_matches_the_file() {
    let rig = load_rig(tum_path()).unwrap();
    assert_eq!((rig.format, rig.kind, rig.len()), (RigFormat::Tum, RigKind::Trajectory, 3000));
    // First line: 1305031098.6659 1.3563 0.6305 1.6380 0.6132 0.5962 -0.3311 -0.3986
    assert_eq!(rig.names[0], "1305031098.6659");
    let p = rig.poses[0];
    assert!(close(p.center(), DVec3::new(1.3563, 0.6305, 1.6380), 1e-12));
    // Third column of R(q) for the normalised quaternion, computed by hand:
    // (2(xz + wy), 2(yz − wx), 1 − 2(x² + y²)).
    assert!(close(
        p.axis(),
        DVec3::new(-0.8813712023721327, 0.09404148301884885, -0.46296976478028995),
        1e-12
    ));
    // Last line: 1305031128.7555 1.2788 0.5813 1.4568 0.6649 0.6517 -0.2803 -0.2336
    assert_eq!(rig.names[2999], "1305031128.7555");
    let p = rig.poses[2999];
    assert!(close(p.center(), DVec3::new(1.2788, 0.5813, 1.4568), 1e-12));
    assert!(close(
        p.axis(),
        DVec3::new(-0.6772564947395195, -0.054704915620351735, -0.7337104418911515),
        1e-12
    ));
}

const COLMAP_IMAGES: &str = "# Image list with two lines of data per image:
#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME
#   POINTS2D[] as (X, Y, POINT3D_ID)
# Number of images: 3, mean observations per image: 0.67
1 1 0 0 0 0.5 0 0 1 a.jpg
10.0 20.0 5 30.0 40.0 -1
2 0.7071067811865476 0 0.7071067811865476 0 1 2 3 1 b.jpg

3 1 0 0 0 -1 -2 -3 2 c.jpg

";

#[test]
fn colmap_loader_handles_empty_points_lines() {
    let rig = parse_colmap_images(COLMAP_IMAGES, Path::new("images.txt")).unwrap();
    assert_eq!(rig.names, vec!["a.jpg", "b.jpg", "c.jpg"]);
    assert_eq!((rig.format, rig.kind), (RigFormat::Colmap, RigKind::Unordered));
    // World-to-camera as stored: image 2 is 90° about y, t = (1, 2, 3).
    let p = rig.poses[1];
    assert!(p.r.abs_diff_eq(mat3_from_rows([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]), 1e-15));
    assert_eq!(p.t, DVec3::new(1.0, 2.0, 3.0));
    assert_eq!(rig.poses[2].t, DVec3::new(-1.0, -2.0, -3.0));
    // The first image has an empty points line, the last image none at all.
    let text = "1 1 0 0 0 0 0 0 1 a.jpg\n\n2 1 0 0 0 1 0 0 1 b.jpg";
    let rig = parse_colmap_images(text, Path::new("images.txt")).unwrap();
    assert_eq!(rig.len(), 2);
    assert_eq!(rig.poses[1].t, DVec3::X);
    // A missing points line is detected, not silently misaligned.
    let text = "1 1 0 0 0 0 0 0 1 a.jpg\n2 1 0 0 0 1 0 0 1 b.jpg\n";
    let e = parse_colmap_images(text, Path::new("images.txt")).unwrap_err();
    assert!(matches!(e, Error::Parse { line: 2, .. }), "{e:?}");
}

#[test]
fn kitti_and_nerf_known_cases() {
    let rig =
        parse_kitti("1 0 0 1 0 1 0 2 0 0 1 3\n0 -1 0 0 1 0 0 0 0 0 1 5\n", Path::new("00.txt")).unwrap();
    assert_eq!((rig.format, rig.kind, rig.len()), (RigFormat::Kitti, RigKind::Trajectory, 2));
    assert_eq!(rig.names, vec!["000000", "000001"]);
    assert!(close(rig.poses[0].center(), DVec3::new(1.0, 2.0, 3.0), 0.0));
    assert_eq!(rig.poses[0].t, DVec3::new(-1.0, -2.0, -3.0));
    // c2w rotation [[0,-1,0],[1,0,0],[0,0,1]]: the camera x axis is world +y.
    assert!(close(rig.poses[1].r.row(0), DVec3::Y, 0.0));
    let json = r#"{"frames": [{"file_path": "x.png", "transform_matrix":
        [[1,0,0,1],[0,1,0,2],[0,0,1,3],[0,0,0,1]]}]}"#;
    let rig = parse_nerf_transforms(json, Path::new("t.json")).unwrap();
    assert!(close(rig.poses[0].center(), DVec3::new(1.0, 2.0, 3.0), 0.0));
    assert!(close(rig.poses[0].axis(), DVec3::new(0.0, 0.0, -1.0), 0.0));
}

#[test]
fn formats_are_detected() {
    let p = Path::new;
    assert_eq!(detect_format(p("x/images.txt"), "").unwrap(), RigFormat::Colmap);
    assert_eq!(detect_format(p("poses.txt"), COLMAP_IMAGES).unwrap(), RigFormat::Colmap);
    assert_eq!(detect_format(p("t.json"), "{}").unwrap(), RigFormat::Nerf);
    assert_eq!(detect_format(p("t"), " {\"frames\": []}").unwrap(), RigFormat::Nerf);
    assert_eq!(detect_format(p("g.txt"), "# c\n1 2 3 4 5 6 7 8\n").unwrap(), RigFormat::Tum);
    assert_eq!(detect_format(p("00.txt"), "1 0 0 0 0 1 0 0 0 0 1 0\n").unwrap(), RigFormat::Kitti);
    let e = detect_format(p("x.txt"), "\n\nhello world\n").unwrap_err();
    assert!(matches!(e, Error::Parse { line: 3, .. }), "{e:?}");
}

#[test]
fn malformed_rig_lines_report_their_line_number() {
    let path = Path::new("rig.txt");
    let cases: Vec<(Result<Rig, Error>, usize, &str)> = vec![
        (parse_tum("# h\n1 0 0 0 0 0 0 1\n2 0 0 0 0 0 1\n", path), 3, "8 fields"),
        (parse_tum("1 0 0 0 0 0 0 1\n2 0 0 x 0 0 0 1\n", path), 2, "not a number"),
        (parse_tum("1 0 0 0 0 0 0 1\n\n2 0 0 nan 0 0 0 1\n", path), 3, "not finite"),
        (parse_tum("1 0 0 0 0 0 0 0\n", path), 1, "zero norm"),
        (parse_kitti("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n", path), 2, "12 numbers"),
        (parse_kitti("2 0 0 0 0 1 0 0 0 0 1 0\n", path), 1, "not orthonormal"),
        (parse_kitti("1 0 0 0 0 1 0 0 0 0 1 1e999\n", path), 1, "not finite"),
        (parse_colmap_images("# c\n1 1 0 0 0 0 0 0 1\n", path), 2, "10"),
        (parse_colmap_images("1 1 0 0 0 0 0 0 1 a\n\n1 1 0 0 0 0 0 0 1 b\n", path), 3, "duplicate"),
        (parse_colmap_images("1 0 0 0 0 0 0 0 1 a\n", path), 1, "zero norm"),
        (parse_colmap_images("x 1 0 0 0 0 0 0 1 a\n", path), 1, "not a number"),
        (parse_nerf_transforms("{\n\"frames\": [\n{,}]}", path), 3, ""),
        (parse_nerf_transforms("{\"frames\": [{\"transform_matrix\": [[1,0,0,0]]}]}", path), 1, "rows"),
        (
            parse_nerf_transforms(
                "{\"frames\": [\n{\"transform_matrix\": [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]},\n{\"transform_matrix\": [[2,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}]}",
                path,
            ),
            3,
            "not orthonormal",
        ),
    ];
    for (k, (res, line, needle)) in cases.into_iter().enumerate() {
        match res {
            Err(Error::Parse { line: l, msg, path: p }) => {
                assert_eq!(l, line, "case {k}: {msg}");
                assert!(msg.contains(needle), "case {k}: {msg:?} lacks {needle:?}");
                assert_eq!(p, path);
            }
            other => panic!("case {k}: expected a parse error, got {other:?}"),
        }
    }
    // Display is path:line: msg.
    let e = parse_tum("1 2\n", path).unwrap_err();
    assert!(e.to_string().starts_with("rig.txt:1: "), "{e}");
    // An empty rig is an error too.
    assert!(parse_tum("# nothing\n", path).is_err());
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]

    #[test]
    fn rig_parsers_never_panic_on_arbitrary_text(s in "\\PC*") {
        let p = Path::new("fuzz");
        let _ = parse_tum(&s, p);
        let _ = parse_kitti(&s, p);
        let _ = parse_colmap_images(&s, p);
        let _ = parse_nerf_transforms(&s, p);
        let _ = detect_format(p, &s);
    }

    #[test]
    fn rig_parsers_never_panic_on_number_soup(
        lines in prop::collection::vec(
            prop::collection::vec(
                prop_oneof![
                    Just("0".to_string()), Just("1".to_string()), Just("-1".to_string()),
                    Just("nan".to_string()), Just("inf".to_string()), Just("1e308".to_string()),
                    Just("#".to_string()), Just("a.jpg".to_string()), Just("".to_string()),
                    (-2.0f64..2.0).prop_map(|v| v.to_string()),
                ],
                0..14,
            ),
            0..12,
        )
    ) {
        let text = lines.iter().map(|l| l.join(" ")).collect::<Vec<_>>().join("\n");
        let p = Path::new("fuzz");
        let parsed = [
            parse_tum(&text, p),
            parse_kitti(&text, p),
            parse_colmap_images(&text, p),
        ];
        // Whatever a parser accepts must be a usable rig.
        for rig in parsed.into_iter().flatten() {
            for (k, pose) in rig.poses.iter().enumerate() {
                prop_assert!(pose.validate(k).is_ok());
            }
        }
        let rows: Vec<String> = lines.iter().map(|l| l.join(",")).collect();
        let json = format!(
            "{{\"frames\": [{{\"transform_matrix\": [[{}]]}}]}}",
            rows.join("],[")
        );
        let _ = parse_nerf_transforms(&json, p);
    }
}

// ---- sampling -------------------------------------------------------------------------------

#[test]
fn sampling_is_seeded_and_respects_the_frame_gap() {
    let tum = load_rig(tum_path()).unwrap();
    let opts = SampleOptions::default();
    let a = sample_sequences(&tum, 8..=8, 50, 42, &opts).unwrap();
    let b = sample_sequences(&tum, 8..=8, 50, 42, &opts).unwrap();
    let c = sample_sequences(&tum, 8..=8, 50, 43, &opts).unwrap();
    assert_eq!(a, b);
    assert_ne!(a, c);
    for s in &a {
        assert_eq!(s.len(), 8);
        for (x, y) in pairs(8).map(|(i, j)| (s[i], s[j])) {
            assert!(x.abs_diff(y) >= 100, "{s:?}");
        }
    }
    // Ragged n and an unordered rig (no gap).
    let orbit = load_rig(orbit_path()).unwrap();
    let r = sample_sequences(&orbit, 2..=8, 200, 1, &opts).unwrap();
    assert!(r.iter().all(|s| (2..=8).contains(&s.len())));
    assert!(r.iter().any(|s| s.len() == 2) && r.iter().any(|s| s.len() == 8));
    for s in &r {
        let mut u = s.clone();
        u.sort();
        u.dedup();
        assert_eq!(u.len(), s.len(), "distinct frames");
    }
    // Impossible requests are errors, not hangs.
    let tight = SampleOptions { min_gap: Some(1000), ..opts };
    assert!(sample_sequences(&tum, 8..=8, 1, 0, &tight).is_err());
    assert!(sample_sequences(&orbit, 1..=1, 1, 0, &opts).is_err());
    assert!(sample_sequences(&orbit, ORBIT_FRAMES..=ORBIT_FRAMES, 1, 0, &opts).is_ok());
    assert!(sample_sequences(&orbit, ORBIT_FRAMES + 1..=ORBIT_FRAMES + 1, 1, 0, &opts).is_err());
}

#[test]
fn sampling_from_disjoint_frame_sets() {
    let tum = load_rig(tum_path()).unwrap();
    let (train, test) = split_frames(&tum, 0.25, 400, 3).unwrap();
    assert_eq!(train.len() + test.len(), tum.len());
    assert!(train.iter().all(|f| !test.contains(f)));
    let opts = SampleOptions::default();
    let tr = sample_sequences_from(&tum, &train, 4..=4, 100, 0, &opts).unwrap();
    let te = sample_sequences_from(&tum, &test, 4..=4, 100, 0, &opts).unwrap();
    assert!(tr.iter().flatten().all(|f| train.contains(f)));
    assert!(te.iter().flatten().all(|f| test.contains(f)));
    // An unordered rig splits frame by frame: round(0.3 · 60) = 18 test frames.
    let orbit = load_rig(orbit_path()).unwrap();
    let (a, b) = split_frames(&orbit, 0.3, 1, 0).unwrap();
    assert_eq!((a.len(), b.len()), (42, 18));
    assert!(a.iter().all(|f| !b.contains(f)));
}

// ---- rig statistics ---------------------------------------------------------------------------

#[test]
fn rig_stats_recommends_pair_t_for_the_orbit_and_relative_t_for_tum() {
    let opts = RigStatsOptions::default();
    let orbit = rig_stats(&load_rig(orbit_path()).unwrap(), &opts).unwrap();
    assert_eq!(orbit.recommendation, Repr::PairT, "{}", orbit.reason);
    // A 120° arc: pairs of frames are 0–120° apart in azimuth, with the elevations' spread.
    assert!((25.0..70.0).contains(&orbit.axis_angle_deg.median), "{}", orbit.axis_angle_deg.median);
    assert!(orbit.sequence_in_front_share > 0.95);
    assert!(orbit.rig_meeting_point.in_front_share == 1.0);
    let tum = rig_stats(&load_rig(tum_path()).unwrap(), &opts).unwrap();
    assert_eq!(tum.recommendation, Repr::RelativeT, "{}", tum.reason);
    assert!(tum.axis_angle_deg.median < 15.0);
    assert!(tum.rig_meeting_point.in_front_share < 0.1);
    assert!(tum.reason.contains("parallel"));
    // Robust to the seed.
    for seed in 1..4 {
        let o = RigStatsOptions { seed, ..opts };
        assert_eq!(rig_stats(&load_rig(orbit_path()).unwrap(), &o).unwrap().recommendation, Repr::PairT);
        assert_eq!(rig_stats(&load_rig(tum_path()).unwrap(), &o).unwrap().recommendation, Repr::RelativeT);
    }
    // The same cameras read as a trajectory (TUM, KITTI files), sampled without a frame gap.
    let rig = orbit_rig();
    let no_gap = RigStatsOptions { sample: SampleOptions { min_gap: Some(1), ..Default::default() }, ..opts };
    for path in [&rig.tum, &rig.kitti, &rig.colmap] {
        let s = rig_stats(&load_rig(path).unwrap(), &no_gap).unwrap();
        assert_eq!(s.recommendation, Repr::PairT, "{}: {}", path.display(), s.reason);
    }
}

// ---- safetensors ----------------------------------------------------------------------------

#[test]
fn pose_batches_roundtrip_through_safetensors() {
    let mut rng = ChaCha8Rng::seed_from_u64(17);
    let poses = centre_facing(&mut rng, 5);
    let batch = PoseBatch { poses: poses.clone(), layout: BatchLayout::new(&[0, 2, 5], 5).unwrap() };
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("p.safetensors");
    write_pose_batch(&f, &batch).unwrap();
    assert_eq!(read_pose_batch(&f).unwrap(), batch);
    // Garbage bytes are an error naming the file.
    let e = parse_pose_batch(b"not a safetensors file", &f).unwrap_err();
    assert!(e.to_string().contains("p.safetensors"), "{e}");
}
