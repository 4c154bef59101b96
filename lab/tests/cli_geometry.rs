//! End-to-end tests of `tgraph rig-stats`, `tgraph targets` and `tgraph metrics`.
mod common;
use common::{one_line_error, orbit_path, stdout, tgraph, tum_path};
use std::path::Path;

use tgraph::geometry::pose::Pose;
use tgraph::geometry::tensors::{read_pose_batch, write_pose_batch, PoseBatch};
use tgraph::BatchLayout;

#[test]
fn rig_stats_recommends_per_rig() {
    let out = stdout(&tgraph(&["rig-stats", orbit_path()]));
    assert!(out.contains("recommendation: pair-t"), "{out}");
    assert!(out.contains("reason: "), "{out}");
    assert!(out.contains('#'), "histogram: {out}");
    let out = stdout(&tgraph(&["rig-stats", tum_path(), "--json"]));
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["recommendation"], "relative-t");
    assert!(v["reason"].as_str().unwrap().contains("parallel"));
    assert!(v["axis_angle_deg"]["median"].as_f64().unwrap() < 15.0);
    let out = stdout(&tgraph(&[
        "rig-stats",
        orbit_path(),
        "--json",
        "--n",
        "5",
        "--sequences",
        "50",
        "--seed",
        "3",
    ]));
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["recommendation"], "pair-t");
    assert_eq!(v["n"], 5);
    assert_eq!(v["sequences"], 50);
}

#[test]
fn targets_writes_the_documented_tensors() {
    let dir = tempfile::tempdir().unwrap();
    for (repr, rows_per_pair) in [("pair-t", 2), ("relative-t", 1)] {
        let f = dir.path().join(format!("{repr}.safetensors"));
        let f_s = f.to_str().unwrap();
        let out = stdout(&tgraph(&[
            "targets",
            orbit_path(),
            "--repr",
            repr,
            "--n",
            "6",
            "--sequences",
            "7",
            "--seed",
            "1",
            "--out",
            f_s,
        ]));
        assert!(out.contains("wrote"), "{out}");
        let bytes = std::fs::read(&f).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let (n, rows) = (7 * 6, 7 * 15 * rows_per_pair);
        let shape = |name: &str| st.tensor(name).unwrap().shape().to_vec();
        let dtype = |name: &str| st.tensor(name).unwrap().dtype();
        assert_eq!(shape("R"), vec![n, 3, 3]);
        assert_eq!(shape("t"), vec![n, 3]);
        assert_eq!(shape("offsets"), vec![8]);
        assert_eq!(shape("targets"), vec![rows, 3]);
        assert_eq!(shape("mask"), vec![rows]);
        use safetensors::Dtype;
        assert_eq!(
            [dtype("R"), dtype("t"), dtype("offsets"), dtype("targets"), dtype("mask")],
            [Dtype::F64, Dtype::F64, Dtype::I64, Dtype::F32, Dtype::F32]
        );
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        assert_eq!(meta.metadata().as_ref().unwrap()["repr"], repr);
        // The poses read back and the targets are reproducible with the library.
        let batch = read_pose_batch(&f).unwrap();
        assert_eq!(batch.layout, BatchLayout::uniform(7, 6).unwrap());
        let t = tgraph::geometry::build_targets(
            &batch.poses,
            &batch.layout,
            repr.parse().unwrap(),
            &Default::default(),
        )
        .unwrap();
        let stored: Vec<f32> = st
            .tensor("targets")
            .unwrap()
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        assert_eq!(stored, t.targets);
    }
}

fn write_f32_batch(path: &Path, batch: &PoseBatch) {
    use safetensors::{tensor::TensorView, Dtype};
    let r: Vec<u8> = batch
        .poses
        .iter()
        .flat_map(|p| tgraph::geometry::pose::mat3_to_rows(p.r).into_iter().flatten())
        .flat_map(|v| (v as f32).to_le_bytes())
        .collect();
    let t: Vec<u8> =
        batch.poses.iter().flat_map(|p| p.t.to_array()).flat_map(|v| (v as f32).to_le_bytes()).collect();
    let o: Vec<u8> = batch.layout.offsets().iter().flat_map(|&v| (v as i64).to_le_bytes()).collect();
    let n = batch.poses.len();
    let views = vec![
        ("R", TensorView::new(Dtype::F32, vec![n, 3, 3], &r).unwrap()),
        ("t", TensorView::new(Dtype::F32, vec![n, 3], &t).unwrap()),
        ("offsets", TensorView::new(Dtype::I64, vec![batch.layout.offsets().len()], &o).unwrap()),
    ];
    std::fs::write(path, safetensors::serialize(views, None).unwrap()).unwrap();
}

#[test]
fn metrics_of_perfect_predictions_print_the_documented_json() {
    let dir = tempfile::tempdir().unwrap();
    let gt_f = dir.path().join("gt.safetensors");
    let out = stdout(&tgraph(&[
        "targets",
        orbit_path(),
        "--repr",
        "pair-t",
        "--n",
        "8",
        "--n-min",
        "3",
        "--sequences",
        "30",
        "--seed",
        "2",
        "--out",
        gt_f.to_str().unwrap(),
    ]));
    assert!(out.contains("30 sequences"), "{out}");
    let gt = read_pose_batch(&gt_f).unwrap();
    // Predictions = ground truth in another world frame, stored as f32.
    let q = glam::DMat3::from_axis_angle(glam::DVec3::new(1.0, 2.0, 3.0).normalize(), 1.1);
    let pred = PoseBatch {
        poses: gt
            .poses
            .iter()
            .map(|p| p.transformed_world(3.0, q, glam::DVec3::new(1.0, -2.0, 0.5)))
            .collect::<Vec<Pose>>(),
        layout: gt.layout.clone(),
    };
    let pred_f = dir.path().join("pred.safetensors");
    write_f32_batch(&pred_f, &pred);
    let args = ["metrics", "--pred", pred_f.to_str().unwrap(), "--gt", gt_f.to_str().unwrap(), "--json"];
    let out = stdout(&tgraph(&args));
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let obj = v.as_object().unwrap();
    let mut total = 0;
    for (n, m) in obj {
        let n: usize = n.parse().expect("keys are n as strings");
        assert!((3..=8).contains(&n));
        let m = m.as_object().unwrap();
        let mut keys: Vec<&str> = m.keys().map(String::as_str).collect();
        keys.sort();
        assert_eq!(keys, ["camera_center_acc", "rotation_acc", "sequences", "translation_acc"]);
        for k in ["rotation_acc", "camera_center_acc", "translation_acc"] {
            assert_eq!(m[k].as_f64().unwrap(), 1.0, "n = {n} {k}");
        }
        total += m["sequences"].as_u64().unwrap();
    }
    assert_eq!(total, 30);
    // The table form.
    let out = stdout(&tgraph(&args[..5]));
    assert!(out.contains("rotation@15°") && out.contains("1.000"), "{out}");
}

#[test]
fn cli_errors_are_one_clear_line() {
    let dir = tempfile::tempdir().unwrap();
    // Missing rig file.
    let err = one_line_error(&tgraph(&["rig-stats", "/nonexistent/rig.txt"]));
    assert!(err.contains("/nonexistent/rig.txt"), "{err}");
    // Malformed rig line: path and line number.
    let bad = dir.path().join("groundtruth.txt");
    std::fs::write(&bad, "# x\n1 0 0 0 0 0 0 1\n2 0 0 0 0 0 0 1\n3 0 0 zero 0 0 0 1\n").unwrap();
    let err = one_line_error(&tgraph(&["rig-stats", bad.to_str().unwrap()]));
    assert!(err.contains("groundtruth.txt:4:"), "{err}");
    // Unknown representation.
    let out = dir.path().join("o.safetensors");
    let o = tgraph(&["targets", orbit_path(), "--repr", "pairt", "--out", out.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(!String::from_utf8_lossy(&o.stderr).contains("panicked"));
    // More cameras than the rig has.
    let err = one_line_error(&tgraph(&[
        "targets",
        orbit_path(),
        "--repr",
        "pair-t",
        "--n",
        "100",
        "--out",
        out.to_str().unwrap(),
    ]));
    assert!(err.contains("100"), "{err}");
    // Metrics on files that do not match.
    let a = dir.path().join("a.safetensors");
    let b = dir.path().join("b.safetensors");
    let poses = |k: usize| -> Vec<Pose> {
        (0..k).map(|i| Pose::from_center(glam::DMat3::IDENTITY, glam::DVec3::X * i as f64)).collect()
    };
    let pa = PoseBatch { poses: poses(4), layout: BatchLayout::uniform(2, 2).unwrap() };
    let pb = PoseBatch { poses: poses(4), layout: BatchLayout::uniform(1, 4).unwrap() };
    write_pose_batch(&a, &pa).unwrap();
    write_pose_batch(&b, &pb).unwrap();
    let err =
        one_line_error(&tgraph(&["metrics", "--pred", a.to_str().unwrap(), "--gt", b.to_str().unwrap()]));
    assert!(err.contains("layout"), "{err}");
    // A file that is not safetensors.
    let err =
        one_line_error(&tgraph(&["metrics", "--pred", bad.to_str().unwrap(), "--gt", b.to_str().unwrap()]));
    assert!(err.contains("groundtruth.txt"), "{err}");
    // NaN in predictions names the camera.
    let mut nan = pa.clone();
    nan.poses[3].t.x = f64::NAN;
    write_pose_batch(&b, &nan).unwrap();
    let err =
        one_line_error(&tgraph(&["metrics", "--pred", b.to_str().unwrap(), "--gt", a.to_str().unwrap()]));
    assert!(err.contains("camera 3") && err.contains("prediction"), "{err}");
}
