//! `tgraph experiment`: scenes and observations (CPU), a tiny end-to-end experiment on the
//! GPU (its loss decreases, it beats the untrained model, it is bitwise reproducible), the
//! JSON contract and the command line.
mod common;

use common::engine;
use std::collections::BTreeSet;
use std::process::Command;
use std::sync::OnceLock;
use tgraph::geometry::pose::Pose;
use tgraph::BatchLayout;
use tgraph_lab::experiment::model::project_to_so3;
use tgraph_lab::experiment::observe::{input_dim, observe};
use tgraph_lab::experiment::report;
use tgraph_lab::experiment::{
    run_rig, ExperimentConfig, ObserveConfig, PoseTargets, RigChoice, RigRun, SceneConfig, SceneSource,
    Split, Variant,
};

fn rng(seed: u64) -> rand_chacha::ChaCha8Rng {
    common::rng(seed)
}

fn tum_path() -> &'static str {
    common::tum_path()
}

/// Small enough for seconds on lavapipe in the dev profile, big enough to learn something.
fn tiny() -> ExperimentConfig {
    let mut c = ExperimentConfig::quick();
    c.scene.landmarks = 16;
    c.encoder_hidden = 64;
    c.feature_dim = 32;
    c.pose_hidden = 32;
    let t = &mut c.train;
    t.steps = 300;
    t.batch_size = 8;
    t.n_max = 4;
    t.tgraph_hidden = (32, 16);
    t.log_every = 5;
    t.eval_sequences = 12;
    t.lr = 3e-3;
    c
}

fn tiny_run() -> RigRun {
    run_with(&tiny())
}

fn run_with(cfg: &ExperimentConfig) -> RigRun {
    let cfg = cfg.clone();
    let source = SceneSource::new(&RigChoice::Facade, &cfg.scene).unwrap();
    run_rig(engine(), &source, &cfg, &Variant::ALL, 1, &mut |_, _| {}, &mut |_| {}).unwrap()
}

/// The tiny run, shared by the tests that only read it.
fn shared_run() -> &'static RigRun {
    static RUN: OnceLock<RigRun> = OnceLock::new();
    RUN.get_or_init(tiny_run)
}

fn mean(v: &[f32]) -> f32 {
    v.iter().sum::<f32>() / v.len() as f32
}

/// Late / early loss: per n (the losses depend on n), the mean over the last third of the
/// logged points over the mean over the first third; the geometric mean over the n seen in
/// both.
fn late_over_early(points: &[(usize, f32)]) -> f64 {
    let third = points.len() / 3;
    let (early, late) = (&points[..third], &points[points.len() - third..]);
    let mut logs = Vec::new();
    for n in 2..=8 {
        let e: Vec<f32> = early.iter().filter(|p| p.0 == n).map(|p| p.1).collect();
        let l: Vec<f32> = late.iter().filter(|p| p.0 == n).map(|p| p.1).collect();
        if !e.is_empty() && !l.is_empty() {
            logs.push((mean(&l) as f64 / mean(&e) as f64).ln());
        }
    }
    assert!(!logs.is_empty());
    (logs.iter().sum::<f64>() / logs.len() as f64).exp()
}

#[test]
fn tiny_experiment_runs_and_its_losses_decrease() {
    let run = shared_run();
    assert_eq!(run.runs.len(), 3);
    for (v, seeds) in &run.runs {
        let s = &seeds[0];
        let ori: Vec<f32> = s.losses.iter().map(|p| p.l_ori).collect();
        assert!(ori.len() >= 20, "{v}: {} logged points", ori.len());
        let (first, last) = (mean(&ori[..5]), mean(&ori[ori.len() - 5..]));
        assert!(last < 0.8 * first, "{v}: L_ori {first} → {last} did not decrease");
        let r = late_over_early(&s.losses.iter().map(|p| (p.n, p.l_ori)).collect::<Vec<_>>());
        assert!(r < 0.8, "{v}: L_ori late / early = {r:.3}");
        if v.repr().is_some() {
            let tg: Vec<(usize, f32)> = s.losses.iter().map(|p| (p.n, p.l_tgraph.unwrap())).collect();
            let r = late_over_early(&tg);
            assert!(r < 0.9, "{v}: L_T-Graph late / early = {r:.3}: {tg:?}");
        } else {
            assert!(s.losses.iter().all(|p| p.l_tgraph.is_none()));
        }
        assert_eq!(s.metrics.keys().copied().collect::<Vec<_>>(), vec![2, 3, 4]);
    }
}

#[test]
fn trained_baseline_beats_the_untrained_model() {
    let run = shared_run();
    let score = |m: &std::collections::BTreeMap<usize, tgraph::geometry::NMetrics>| {
        // n = 2 is excluded: its camera-centre accuracy is 1 for any prediction.
        m.iter()
            .filter(|(n, _)| **n > 2)
            .map(|(_, x)| x.rotation_acc + x.camera_center_acc + x.translation_acc)
            .sum::<f64>()
    };
    let untrained = score(&run.untrained);
    let trained = score(&run.runs[&Variant::None][0].metrics);
    assert!(
        trained > untrained + 0.3,
        "trained {trained:.3} vs untrained {untrained:.3} (sum over metrics and n)"
    );
    let rot = |m: &std::collections::BTreeMap<usize, tgraph::geometry::NMetrics>| {
        m.values().map(|x| x.rotation_acc).sum::<f64>()
    };
    assert!(rot(&run.runs[&Variant::None][0].metrics) > rot(&run.untrained));
}

#[test]
fn same_seed_gives_a_bitwise_identical_table() {
    // Shorter than the shared run: two independent runs of the whole pipeline.
    let mut cfg = tiny();
    cfg.train.steps = 40;
    let (a, b) = (run_with(&cfg), run_with(&cfg));
    let a = &a;
    assert_eq!(report::table(a), report::table(&b));
    for (v, seeds) in &a.runs {
        for (x, y) in seeds.iter().zip(&b.runs[v]) {
            for (n, m) in &x.metrics {
                let o = &y.metrics[n];
                for (p, q) in [
                    (m.rotation_acc, o.rotation_acc),
                    (m.camera_center_acc, o.camera_center_acc),
                    (m.translation_acc, o.translation_acc),
                ] {
                    assert_eq!(p.to_bits(), q.to_bits(), "{v} n = {n}");
                }
            }
            let la: Vec<u32> = x.losses.iter().map(|p| p.l_ori.to_bits()).collect();
            let lb: Vec<u32> = y.losses.iter().map(|p| p.l_ori.to_bits()).collect();
            assert_eq!(la, lb, "{v}: loss curves differ");
        }
    }
}

#[test]
fn json_follows_the_contract() {
    let run = shared_run();
    let j = report::json(run).unwrap();
    assert_eq!(j["rig"], "facade");
    assert_eq!(j["steps"], 300);
    assert_eq!(j["seeds"], 1);
    let results = j["results"].as_object().unwrap();
    let variants: BTreeSet<&str> = results.keys().map(|k| k.as_str()).collect();
    assert_eq!(variants, BTreeSet::from(["none", "pair-t", "relative-t"]));
    for per_n in results.values() {
        let ns: Vec<&str> = per_n.as_object().unwrap().keys().map(|k| k.as_str()).collect();
        assert_eq!(ns, vec!["2", "3", "4"]);
        for entry in per_n.as_object().unwrap().values() {
            for k in ["rotation_acc", "camera_center_acc", "translation_acc"] {
                let v = entry[k].as_f64().unwrap();
                assert!((0.0..=1.0).contains(&v), "{k} = {v}");
                assert_eq!(entry["std"][k].as_f64(), Some(0.0), "one seed has std 0");
            }
        }
    }
    let table = report::table(run);
    assert!(table.contains("rotation accuracy @15°") && table.contains('*'), "{table}");
}

#[test]
fn scenes_are_valid_and_rigs_differ_as_intended() {
    let cfg = SceneConfig::default();
    let angle = |rig: RigChoice| {
        let src = SceneSource::new(&rig, &cfg).unwrap();
        let mut r = rng(1);
        let mut angles = Vec::new();
        for _ in 0..200 {
            let s = src.scene(8, Split::Train, &mut r).unwrap();
            assert_eq!(s.poses.len(), 8);
            assert_eq!(s.landmarks.len(), cfg.landmarks);
            for (k, p) in s.poses.iter().enumerate() {
                p.validate(k).unwrap();
                // The scene centre is in front of every camera.
                assert!(p.transform_point(s.anchor).z > 0.0);
            }
            assert!(s.scale() > 0.0);
            for i in 0..8 {
                for j in i + 1..8 {
                    let c = s.poses[i].axis().dot(s.poses[j].axis()).clamp(-1.0, 1.0);
                    angles.push(c.acos().to_degrees());
                }
            }
        }
        angles.sort_by(f64::total_cmp);
        angles[angles.len() / 2]
    };
    let (orbit, facade) = (angle(RigChoice::Orbit), angle(RigChoice::Facade));
    // Orbit cameras surround the object; facade axes are nearly parallel.
    assert!(orbit > 60.0, "orbit median axis angle {orbit:.1}°");
    assert!(facade < 20.0, "facade median axis angle {facade:.1}°");
}

#[test]
fn observations_do_not_depend_on_the_world_frame() {
    // The same scene with and without the random similarity: identical observations, and
    // identical baseline targets (relative poses, normalised translations).
    let with = SceneConfig { random_world: true, ..Default::default() };
    let without = SceneConfig { random_world: false, ..Default::default() };
    let ocfg = ObserveConfig::default();
    for rig in [RigChoice::Orbit, RigChoice::Facade] {
        let a = SceneSource::new(&rig, &with).unwrap().scene(5, Split::Train, &mut rng(7)).unwrap();
        let b = SceneSource::new(&rig, &without).unwrap().scene(5, Split::Train, &mut rng(7)).unwrap();
        let (mut oa, mut ob) = (Vec::new(), Vec::new());
        observe(&a, &with, &ocfg, &mut rng(3), &mut oa);
        observe(&b, &without, &ocfg, &mut rng(3), &mut ob);
        assert_eq!(oa.len(), 5 * input_dim(with.landmarks));
        let diff = oa.iter().zip(&ob).fold(0.0f32, |m, (x, y)| m.max((x - y).abs()));
        assert!(diff < 1e-4, "{rig}: observations differ by {diff}");
        let layout = BatchLayout::uniform(1, 5).unwrap();
        let ta = PoseTargets::new(&a.poses, &layout, &[a.scale()]).unwrap();
        let tb = PoseTargets::new(&b.poses, &layout, &[b.scale()]).unwrap();
        let d = ta.translation.iter().zip(&tb.translation).fold(0.0f32, |m, (x, y)| m.max((x - y).abs()));
        assert!(d < 1e-4, "{rig}: translation targets differ by {d}");
        let visible = oa.iter().skip(2).step_by(3).filter(|v| **v > 0.5).count();
        assert!(visible > 0, "{rig}: nothing visible");
    }
}

#[test]
fn observations_mark_invisible_landmarks_with_zeros() {
    let cfg = SceneConfig { random_world: false, ..Default::default() };
    let src = SceneSource::new(&RigChoice::Orbit, &cfg).unwrap();
    let mut scene = src.scene(2, Split::Train, &mut rng(2)).unwrap();
    // Camera 1 turned around: every landmark is behind it.
    let p = scene.poses[1];
    let flip = glam::DMat3::from_rotation_y(std::f64::consts::PI);
    scene.poses[1] = Pose::from_center(flip * p.r, p.center());
    let mut out = Vec::new();
    let ocfg = ObserveConfig { pixel_noise: 0.0, dropout: 0.0 };
    observe(&scene, &cfg, &ocfg, &mut rng(0), &mut out);
    let d = input_dim(cfg.landmarks);
    assert!(out[d..].iter().all(|v| *v == 0.0), "a camera facing away sees nothing");
    let first = &out[..d];
    assert!(first.chunks(3).any(|c| c[2] == 1.0));
    assert!(first.chunks(3).all(|c| c[2] == 0.0 || (c[0].abs() <= 1.0 && c[1].abs() <= 1.0)));
}

#[test]
fn a_real_rig_gives_scenes_from_disjoint_frames() {
    let cfg = SceneConfig::default();
    let src = SceneSource::new(&RigChoice::File(tum_path().into()), &cfg).unwrap();
    let rig = tgraph::geometry::load_rig(tum_path()).unwrap();
    let frame_of = |p: &Pose| rig.poses.iter().position(|q| q == p).unwrap();
    let mut r = rng(5);
    let (mut train, mut test) = (BTreeSet::new(), BTreeSet::new());
    let mut no_world = cfg.clone();
    no_world.random_world = false;
    let src_plain = SceneSource::new(&RigChoice::File(tum_path().into()), &no_world).unwrap();
    for _ in 0..20 {
        train.extend(src_plain.scene(8, Split::Train, &mut r).unwrap().poses.iter().map(frame_of));
        test.extend(src_plain.scene(8, Split::Test, &mut r).unwrap().poses.iter().map(frame_of));
    }
    assert!(train.is_disjoint(&test), "train and test frames overlap");
    let s = src.scene(4, Split::Test, &mut r).unwrap();
    for p in &s.poses {
        assert!(p.transform_point(s.anchor).z > 0.0, "the landmark cloud is in front of the cameras");
    }
}

#[test]
fn projection_to_so3() {
    let r = tgraph_lab::experiment::scene::random_rotation(&mut rng(4));
    let rows = tgraph::geometry::pose::mat3_to_rows(r);
    assert!(project_to_so3(rows).abs_diff_eq(r, 1e-12));
    // A scaled reflection projects to a proper rotation.
    let m = [[-2.0, 0.1, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 2.0]];
    let p = project_to_so3(m);
    assert!((p.determinant() - 1.0).abs() < 1e-9);
    assert!(Pose::new(p, glam::DVec3::ZERO).orthonormality_error() < 1e-12);
    assert_eq!(project_to_so3([[f64::NAN; 3]; 3]), glam::DMat3::IDENTITY);
}

#[test]
fn names_parse() {
    for v in Variant::ALL {
        assert_eq!(v.as_str().parse::<Variant>().unwrap(), v);
    }
    assert!("pair_t".parse::<Variant>().is_err());
    assert_eq!("orbit".parse::<RigChoice>().unwrap(), RigChoice::Orbit);
    assert_eq!("facade".parse::<RigChoice>().unwrap(), RigChoice::Facade);
    assert!(matches!("x/y.txt".parse::<RigChoice>().unwrap(), RigChoice::File(_)));
    assert_eq!(
        report::with_suffix("out/a.json".as_ref(), "orbit"),
        std::path::PathBuf::from("out/a-orbit.json")
    );
}

#[test]
fn cli_runs_both_rigs_and_writes_json_and_plots() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("r.json");
    let plot = dir.path().join("p.png");
    let o = Command::new(env!("CARGO_BIN_EXE_tgraph"))
        .args(["experiment", "--steps", "3", "--eval-sequences", "2", "--batch-size", "4", "--json"])
        .arg(&json)
        .arg("--plot")
        .arg(&plot)
        .output()
        .unwrap();
    let (out, err) = (String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success(), "{err}");
    assert!(out.contains("orbit — 3 step(s)") && out.contains("facade — 3 step(s)"), "{out}");
    for rig in ["orbit", "facade"] {
        let text = std::fs::read_to_string(dir.path().join(format!("r-{rig}.json"))).unwrap();
        let j: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert_eq!(j["rig"], rig);
        assert_eq!(j["steps"], 3);
        for v in ["none", "pair-t", "relative-t"] {
            for n in 2..=8 {
                assert!(j["results"][v][n.to_string()]["std"]["rotation_acc"].is_number(), "{rig} {v} {n}");
            }
        }
    }
    for p in [plot.clone(), dir.path().join("p-loss.png")] {
        let bytes = std::fs::read(&p).unwrap();
        assert_eq!(&bytes[1..4], b"PNG", "{}", p.display());
    }
}

#[test]
fn cli_rejects_an_unknown_variant_in_one_line() {
    let o = Command::new(env!("CARGO_BIN_EXE_tgraph"))
        .args(["experiment", "--variants", "none,pairt"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert!(err.starts_with("error: ") && err.contains("pairt"), "{err}");
}
