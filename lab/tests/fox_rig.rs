//! Extra checks on a real capture, the instant-ngp fox rig (67 frames around a fox figure;
//! NVIDIA Source Code License, so it is not part of the project). Ignored by default, run by
//! `.ci/run` as `TGRAPH_FOX_RIG=<path to transforms.json> cargo test --test fox_rig -- --ignored`.
//! The variable unset, or naming a file that is not there, fails every test here.
mod common;
use common::{fox_path, stdout, tgraph};
use glam::DVec3;
use tgraph::geometry::rig_stats::{rig_stats, RigStatsOptions};
use tgraph::geometry::rigs::{load_rig, RigFormat, RigKind};
use tgraph::geometry::sample::{sample_sequences, split_frames, SampleOptions};
use tgraph::Repr;

fn close(a: DVec3, b: DVec3, tol: f64) -> bool {
    (a - b).length() <= tol
}

#[test]
#[ignore = "needs TGRAPH_FOX_RIG=<path to the fox rig's transforms.json>"]
fn fox_loader_matches_the_file() {
    let rig = load_rig(fox_path()).unwrap();
    assert_eq!((rig.format, rig.kind, rig.len()), (RigFormat::Nerf, RigKind::Unordered, 67));
    assert_eq!(rig.names[0], "images/0001.jpg");
    assert_eq!(rig.names[66], "images/0115.jpg");
    // Frame 0001: transform_matrix typed in from the file (OpenGL camera-to-world). The
    // centre is the last column; the OpenCV optical axis is minus the third column. The
    // file's rotations are orthonormal to ~1e-6 only, and center() = −Rᵀt = RᵀR·C, hence
    // the looser tolerance on centres; rows of R are taken verbatim.
    let p = rig.poses[0];
    assert!(close(p.center(), DVec3::new(3.168359405609479, -5.4794898611466945, -0.9791660699008925), 1e-5));
    assert!(close(p.axis(), DVec3::new(-0.4420900262071262, 0.8940689141475064, 0.07209178487538156), 1e-12));
    // OpenCV x axis = the first column, y = minus the second.
    assert!(close(
        p.r.row(0),
        DVec3::new(0.8926439112348871, 0.4464189982715247, -0.062425682580756266),
        1e-12
    ));
    assert!(close(
        p.r.row(1),
        DVec3::new(-0.08799600283226543, 0.03675452191179031, -0.995442519072023),
        1e-12
    ));
    // Frame 0115 (the last one).
    let p = rig.poses[66];
    assert!(close(p.center(), DVec3::new(3.321342166848285, 0.8029906118159125, -1.8932756193951594), 1e-5));
    assert!(close(p.axis(), DVec3::new(-0.93546759295429, -0.172507838095889, 0.30844995481346466), 1e-12));
    for (k, p) in rig.poses.iter().enumerate() {
        p.validate(k).unwrap();
    }
}

#[test]
#[ignore = "needs TGRAPH_FOX_RIG=<path to the fox rig's transforms.json>"]
fn fox_sampling_and_split() {
    let fox = load_rig(fox_path()).unwrap();
    let opts = SampleOptions::default();
    let r = sample_sequences(&fox, 2..=8, 200, 1, &opts).unwrap();
    assert!(r.iter().all(|s| (2..=8).contains(&s.len())));
    assert!(sample_sequences(&fox, 68..=68, 1, 0, &opts).is_err());
    let (a, b) = split_frames(&fox, 0.3, 1, 0).unwrap();
    assert_eq!((a.len(), b.len()), (47, 20));
}

#[test]
#[ignore = "needs TGRAPH_FOX_RIG=<path to the fox rig's transforms.json>"]
fn rig_stats_recommends_pair_t_for_the_fox() {
    let opts = RigStatsOptions::default();
    let fox = rig_stats(&load_rig(fox_path()).unwrap(), &opts).unwrap();
    assert_eq!(fox.recommendation, Repr::PairT, "{}", fox.reason);
    assert!((30.0..55.0).contains(&fox.axis_angle_deg.median));
    assert!(fox.sequence_in_front_share > 0.95);
    assert!(fox.rig_meeting_point.in_front_share == 1.0);
    for seed in 1..4 {
        let o = RigStatsOptions { seed, ..opts };
        assert_eq!(rig_stats(&load_rig(fox_path()).unwrap(), &o).unwrap().recommendation, Repr::PairT);
    }
}

#[test]
#[ignore = "needs TGRAPH_FOX_RIG=<path to the fox rig's transforms.json>"]
fn cli_rig_stats_recommends_pair_t_for_the_fox() {
    let out = stdout(&tgraph(&["rig-stats", &fox_path()]));
    assert!(out.contains("recommendation: pair-t"), "{out}");
    let out = stdout(&tgraph(&["rig-stats", &fox_path(), "--json", "--n", "5", "--sequences", "50"]));
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!((v["recommendation"].as_str(), v["frames"].as_u64()), (Some("pair-t"), Some(67)), "{out}");
}
