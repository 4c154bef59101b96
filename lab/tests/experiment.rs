//! `tgraph experiment`: the finite data and its template split (CPU), RelPose++'s
//! normalised frame, the verdict rule, a tiny end-to-end experiment on the GPU (losses
//! decrease, it beats the untrained host, bitwise reproducible, λ = 0 is `none`), the
//! T-Graph gradient reaching the host through the attention, the JSON contract and the CLI.
use rand::SeedableRng;
use std::collections::{BTreeMap, BTreeSet, HashSet};
use std::process::Command;
use std::sync::OnceLock;
use tgraph::geometry::pose::Pose;
use tgraph::{BatchLayout, Engine};
use tgraph_lab::experiment::frame::{HostTargets, NormFrame};
use tgraph_lab::experiment::model::project_to_so3;
use tgraph_lab::experiment::observe::{input_dim, observe};
use tgraph_lab::experiment::report;
use tgraph_lab::experiment::run::{run_one, training_batch, EvalSets};
use tgraph_lab::experiment::verdict::{self, Checks, Interval, Paired, Verdict};
use tgraph_lab::experiment::workers::run_jobs;
use tgraph_lab::experiment::{
    run_rig, Dataset, ExperimentConfig, FeatureTap, Host, HostKind, ObserveConfig, Progress, RigChoice,
    RigRun, SceneConfig, Split, Trainer, Variant,
};

/// The defaults with the variables the CLI maps (`TGRAPH_KERNELS=portable cargo test` runs
/// these on the portable kernels too).
fn engine_options() -> tgraph::gpu::EngineOptions {
    match tgraph::gpu::EngineOptions::default().with_vars(|k| std::env::var(k).ok()) {
        Ok(o) => o,
        Err(e) => panic!("{e}"),
    }
}

fn engine() -> &'static Engine {
    static ENGINE: OnceLock<Engine> = OnceLock::new();
    ENGINE.get_or_init(|| match Engine::with_options(engine_options()) {
        Ok(e) => e,
        Err(e) => panic!("no usable GPU adapter for the tests: {e}"),
    })
}

fn rng(seed: u64) -> rand_chacha::ChaCha8Rng {
    rand_chacha::ChaCha8Rng::seed_from_u64(seed)
}

fn tum_path() -> &'static str {
    concat!(env!("CARGO_MANIFEST_DIR"), "/../tests/data/tum_fr1_xyz_groundtruth.txt")
}

/// Small enough for seconds on lavapipe in the dev profile, big enough to learn something.
fn tiny() -> ExperimentConfig {
    let mut c = ExperimentConfig::quick();
    c.scene.landmarks = 16;
    c.sync_input_dim();
    c.transformer.width = 16;
    c.transformer.heads = 2;
    c.transformer.layers = 1;
    c.transformer.head_hidden = 16;
    c.data.orbit_split = (6, 3);
    c.data.facade_split = (4, 2);
    c.data.facade_cameras = 32;
    let t = &mut c.train;
    t.steps = 120;
    t.batch_size = 8;
    t.n_max = 4;
    t.tgraph_hidden = (16, 16);
    t.log_every = 4;
    t.evals = 3;
    t.eval_sequences = 8;
    t.val_sequences = 6;
    t.lr = 3e-3;
    t.warmup_steps = 0;
    c
}

fn data(cfg: &ExperimentConfig, rig: RigChoice) -> Dataset {
    Dataset::new(&rig, &cfg.scene, &cfg.observe, &cfg.data).unwrap()
}

fn run_with(cfg: &ExperimentConfig, check: bool) -> RigRun {
    let d = data(cfg, RigChoice::Facade);
    run_rig(std::slice::from_ref(engine()), &d, cfg, &Variant::ALL, 1, check, &|_, _| {}).unwrap()
}

/// The tiny run, shared by the tests that only read it.
fn shared_run() -> &'static RigRun {
    static RUN: OnceLock<RigRun> = OnceLock::new();
    RUN.get_or_init(|| run_with(&tiny(), true))
}

fn bits(m: &BTreeMap<usize, tgraph::geometry::NMetrics>) -> Vec<u64> {
    m.values()
        .flat_map(|x| [x.rotation_acc.to_bits(), x.camera_center_acc.to_bits(), x.translation_acc.to_bits()])
        .collect()
}

#[test]
fn tiny_experiment_learns_and_reports() {
    let run = shared_run();
    let runs = run.runs();
    assert_eq!(runs.len(), 3);
    for (v, seeds) in runs {
        let s = &seeds[0];
        let ori: Vec<f32> = s.losses.iter().map(|p| p.l_ori).collect();
        assert!(ori.len() >= 20, "{v}: {} logged points", ori.len());
        let k = ori.len() / 4;
        let (first, last) =
            (ori[..k].iter().sum::<f32>() / k as f32, ori[ori.len() - k..].iter().sum::<f32>() / k as f32);
        assert!(last < 0.8 * first, "{v}: L_ori {first} → {last} did not decrease");
        if v.repr().is_some() {
            assert!(s.losses.iter().all(|p| p.l_tgraph.is_some() && p.l_tgraph_const.is_some()));
            assert!(s.tgraph_fit().unwrap().is_finite());
        } else {
            assert!(s.losses.iter().all(|p| p.l_tgraph.is_none()));
        }
        assert_eq!(s.metrics.keys().copied().collect::<Vec<_>>(), vec![2, 3, 4]);
        assert_eq!(s.evals.len(), 3);
        assert!(s.evals.iter().any(|e| e.step == s.best_step));
        assert_eq!(s.last, s.evals.last().unwrap().test);
    }
    assert_eq!(run.lambda_zero_bitwise, Some(true), "λ = 0 must reproduce none bitwise");
    // The trained host beats the untrained one on the unseen templates.
    let score = |m: &BTreeMap<usize, tgraph::geometry::NMetrics>| {
        m.iter().filter(|(n, _)| **n > 2).map(|(_, x)| x.rotation_acc + x.translation_acc).sum::<f64>()
    };
    let (u, t) = (score(&run.untrained), score(&runs[&Variant::None][0].metrics));
    assert!(t > u + 0.2, "trained {t:.3} vs untrained {u:.3}");
    let text = report::verdict_text(run);
    assert!(
        text.contains("pair-t") && text.contains("relative-t") && text.contains("INCONCLUSIVE"),
        "{text}"
    );
    let table = report::table(run);
    assert!(table.contains("rotation accuracy @15°") && table.contains('*'), "{table}");
}

#[test]
fn lambda_zero_gives_a_table_bitwise_identical_to_none() {
    let mut cfg = tiny();
    cfg.train.steps = 30;
    cfg.train.lambdas = vec![0.0];
    let run = run_with(&cfg, false);
    let runs = run.runs();
    let none = &runs[&Variant::None][0];
    for v in [Variant::PairT, Variant::RelativeT] {
        let r = &runs[&v][0];
        assert_eq!(bits(&r.metrics), bits(&none.metrics), "{v}: test accuracies differ from none");
        assert_eq!(bits(&r.last), bits(&none.last), "{v}");
        let la: Vec<u32> = none.losses.iter().map(|p| p.l_ori.to_bits()).collect();
        let lb: Vec<u32> = r.losses.iter().map(|p| p.l_ori.to_bits()).collect();
        assert_eq!(la, lb, "{v}: loss curves differ");
    }
    // The table's rows of the three variants are the same numbers.
    let table = report::table(&run);
    let rows: Vec<&str> =
        table.lines().filter(|l| l.starts_with("none") || l.starts_with("pair-t")).collect();
    let strip = |l: &str| {
        l.split_whitespace().skip(1).map(|t| t.trim_end_matches('*').to_string()).collect::<Vec<_>>()
    };
    assert_eq!(rows.len(), 8, "{table}");
    for pair in rows.chunks(2) {
        assert_eq!(strip(pair[0]), strip(pair[1]), "{table}");
    }
}

/// Host gradients after one step of `variant` (λ = 1) from seed 0's initial weights.
fn host_grads(cfg: &ExperimentConfig, d: &Dataset, variant: Variant) -> BTreeMap<String, Vec<f32>> {
    let mut t = Trainer::new(engine(), cfg, variant, 1.0, 0).unwrap();
    let batch = training_batch(d, cfg, 0, 0).unwrap();
    t.step(&batch, 0, false).unwrap();
    match &t.host {
        Host::Transformer(h) => h.params().grads().unwrap().into_iter().map(|(n, _, v)| (n, v)).collect(),
        Host::Mlp(_) => panic!("transformer expected"),
    }
}

#[test]
fn the_tgraph_gradient_reaches_the_host_through_the_attention() {
    let mut cfg = tiny();
    cfg.transformer.layers = 2;
    let d = data(&cfg, RigChoice::Orbit);
    let none = host_grads(&cfg, &d, Variant::None);
    for v in [Variant::PairT, Variant::RelativeT] {
        let g = host_grads(&cfg, &d, v);
        // Post-transformer features: the T-Graph loss changes the gradient of every layer
        // below the features — the attention's q | k | v projections and the token MLP.
        for name in [
            "layers.0.qkv.weight",
            "layers.1.qkv.weight",
            "layers.0.out.weight",
            "tok.0.weight",
            "norm.weight",
        ] {
            assert_ne!(g[name], none[name], "{v}: {name} unchanged by the T-Graph term");
        }
        // The host's own heads sit beside the branch: their gradients do not change.
        for name in ["rot.out.weight", "trans.out.weight", "trans0.out.weight"] {
            assert_eq!(g[name], none[name], "{v}: {name}");
        }
    }
    // Pre-transformer tokens: the branch reaches the token MLP and nothing above it.
    cfg.tgraph_features = FeatureTap::Pre;
    let none = host_grads(&cfg, &d, Variant::None);
    let g = host_grads(&cfg, &d, Variant::PairT);
    assert_ne!(g["tok.0.weight"], none["tok.0.weight"]);
    for name in ["layers.0.qkv.weight", "layers.1.mlp.0.weight", "norm.weight"] {
        assert_eq!(g[name], none[name], "pre: {name} must not see the T-Graph term");
    }
}

/// A second device on the same adapter, for the runs with two workers.
fn second_engine() -> &'static Engine {
    static ENGINE: OnceLock<Engine> = OnceLock::new();
    ENGINE.get_or_init(|| match Engine::with_options(engine_options()) {
        Ok(e) => e,
        Err(e) => panic!("no usable GPU adapter for the tests: {e}"),
    })
}

#[test]
fn same_seed_gives_a_bitwise_identical_run_on_one_worker_or_two() {
    let mut cfg = tiny();
    cfg.train.steps = 24;
    let d = data(&cfg, RigChoice::Facade);
    let quiet = |_: usize, _: Progress| {};
    let one = [engine().clone()];
    let two = [engine().clone(), second_engine().clone()];
    let a = run_rig(&one, &d, &cfg, &Variant::ALL, 2, false, &quiet).unwrap();
    let b = run_rig(&two, &d, &cfg, &Variant::ALL, 2, false, &quiet).unwrap();
    assert_eq!(report::table(&a), report::table(&b));
    for (v, seeds) in a.runs() {
        assert_eq!(seeds.len(), 2);
        for (x, y) in seeds.iter().zip(&b.runs()[v]) {
            assert_eq!(x.seed, y.seed, "{v}: runs out of seed order");
            assert_eq!(bits(&x.metrics), bits(&y.metrics), "{v} seed {}", x.seed);
            let la: Vec<u32> = x.losses.iter().map(|p| p.l_ori.to_bits()).collect();
            let lb: Vec<u32> = y.losses.iter().map(|p| p.l_ori.to_bits()).collect();
            assert_eq!(la, lb, "{v} seed {}: loss curves differ", x.seed);
        }
    }
}

#[test]
fn workers_return_results_in_job_order_and_the_earliest_error() {
    let two = [engine().clone(), engine().clone()];
    let jobs: Vec<u64> = (0..12).collect();
    // Later jobs finish first, so completion order is not job order.
    let out = run_jobs(&two, &jobs, |_, _, &j| {
        std::thread::sleep(std::time::Duration::from_millis(5 * (12 - j)));
        Ok(j * j)
    })
    .unwrap();
    assert_eq!(out, jobs.iter().map(|j| j * j).collect::<Vec<_>>());
    let started = std::sync::atomic::AtomicUsize::new(0);
    let err = run_jobs(&two, &jobs, |_, _, &j| {
        started.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        if j >= 3 {
            return Err(tgraph::Error::InvalidInput(format!("job {j} failed")));
        }
        Ok(j)
    })
    .unwrap_err();
    assert!(err.to_string().contains("job 3 failed"), "{err}");
    assert!(started.load(std::sync::atomic::Ordering::SeqCst) < jobs.len(), "jobs went on after an error");
    // A job's panic (a bug) is the caller's panic, not an error.
    let panicked = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        run_jobs(&two, &jobs, |_, _, &j| if j == 5 { panic!("boom") } else { Ok(j) })
    }))
    .unwrap_err();
    assert_eq!(panicked.downcast_ref::<&str>(), Some(&"boom"));
    assert!(run_jobs(&[], &jobs, |_, _, &j| Ok(j)).is_err());
}

#[test]
fn json_follows_the_contract() {
    let run = shared_run();
    let j = report::json(run).unwrap();
    assert_eq!(j["rig"], "facade");
    assert_eq!(j["steps"], 120);
    assert_eq!(j["seeds"], 1);
    assert_eq!(j["host"], "transformer");
    assert_eq!(j["split"]["train_templates"], 4);
    assert_eq!(j["split"]["test_templates"], 2);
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
    for v in ["pair-t", "relative-t"] {
        for k in ["camera_center_acc", "rotation_acc", "translation_acc"] {
            let p = &j["paired"][v][k];
            assert!(p["mean"].is_number(), "{v} {k}: {p}");
            // One seed: the interval is unbounded, written as nulls.
            assert_eq!(p["ci95"].as_array().unwrap().len(), 2);
        }
        let verdict = j["verdict"][v].as_str().unwrap();
        assert!(["reproduced", "refuted", "inconclusive"].contains(&verdict));
    }
    assert!(j["paired"].get("none").is_none() && j["verdict"].get("none").is_none());
    assert!(j.get("by_lambda").is_none(), "one λ has no by_lambda");
}

#[test]
fn no_test_template_ever_appears_in_a_training_batch() {
    let cfg = ExperimentConfig::quick();
    for rig in [RigChoice::Orbit, RigChoice::Facade] {
        let d = data(&cfg, rig.clone());
        assert_eq!(
            (d.train_templates, d.test_templates),
            if rig == RigChoice::Orbit { (41, 10) } else { (10, 8) }
        );
        let rows = |split: Split| -> HashSet<Vec<u32>> {
            let w = d.input_dim;
            d.part(split)
                .tracks
                .iter()
                .flat_map(|t| {
                    t.observations.chunks(w).map(|r| r.iter().map(|x| x.to_bits()).collect::<Vec<_>>())
                })
                .collect()
        };
        let (train_rows, val_rows, test_rows) = (rows(Split::Train), rows(Split::Val), rows(Split::Test));
        assert!(d.train.tracks.iter().all(|t| t.template < d.train_templates));
        assert!(d.val.tracks.iter().all(|t| t.template < d.train_templates));
        assert!(d.test.tracks.iter().all(|t| t.template >= d.train_templates));
        let mut seen = BTreeSet::new();
        for step in 0..200 {
            let b = training_batch(&d, &cfg, 3, step).unwrap();
            for (s, &t) in b.templates.iter().enumerate() {
                assert!(t < d.train_templates, "{rig}: test template {t} in training batch {step}");
                seen.insert(t);
                for row in b.layout.cameras(s) {
                    let r: Vec<u32> = b.observations[row * d.input_dim..(row + 1) * d.input_dim]
                        .iter()
                        .map(|x| x.to_bits())
                        .collect();
                    assert!(
                        train_rows.contains(&r),
                        "{rig}: a training observation not from the training tracks"
                    );
                    assert!(
                        !test_rows.contains(&r) && !val_rows.contains(&r),
                        "{rig}: held-out view in training"
                    );
                }
            }
        }
        assert_eq!(seen.len(), d.train_templates, "{rig}: every training template is used");
        // The test set draws from unseen templates only.
        let sets = EvalSets::new(&d, &cfg).unwrap();
        assert!(sets.test.batches.iter().all(|b| b.templates.iter().all(|t| *t >= d.train_templates)));
        assert!(sets.val.batches.iter().all(|b| b.templates.iter().all(|t| *t < d.train_templates)));
    }
}

#[test]
fn the_data_are_finite_and_fixed() {
    let cfg = ExperimentConfig::quick();
    let (a, b) = (data(&cfg, RigChoice::Orbit), data(&cfg, RigChoice::Orbit));
    assert_eq!(a.train.tracks.len(), 41 * cfg.data.orbit_train_tracks);
    assert_eq!(a.test.tracks.len(), 10 * cfg.data.orbit_test_tracks);
    for (x, y) in a.train.tracks.iter().zip(&b.train.tracks) {
        assert_eq!(x.observations, y.observations, "generation is seeded");
    }
    let f = data(&cfg, RigChoice::Facade);
    let per_scene = f.train.tracks[0].poses.len() + f.val.tracks[0].poses.len();
    assert_eq!(per_scene, cfg.data.facade_cameras);
}

#[test]
fn normalised_frame_is_relpose_plus_plus() {
    let cfg = SceneConfig { random_world: false, ..Default::default() };
    let ecfg = ExperimentConfig { scene: cfg, ..ExperimentConfig::quick() };
    let d = data(&ecfg, RigChoice::Orbit);
    let mut r = rng(9);
    let b = d.train.batch(6, 4, true, &mut r).unwrap();
    for s in 0..4 {
        let cams = &b.poses[b.layout.cameras(s)];
        let f = NormFrame::of(cams).unwrap();
        assert!(!f.fallback, "orbit axes meet");
        let p0 = f.apply(&cams[0]);
        assert!(p0.r.abs_diff_eq(glam::DMat3::IDENTITY, 1e-9));
        assert!((p0.t.length() - 1.0).abs() < 1e-9, "camera 0 at unit distance");
        // The origin is where the axes meet: the least-squares gradient vanishes there.
        let g: glam::DVec3 = cams
            .iter()
            .map(|p| {
                let (c, a) = (p.center() - f.origin, p.axis());
                c - a * a.dot(c)
            })
            .sum();
        assert!(g.length() < 1e-6 * f.scale, "not the nearest point: {g:?}");
    }
    // The targets do not depend on the world frame.
    let t1 = HostTargets::new(&b.poses, &b.layout).unwrap();
    let mut moved = b.poses.clone();
    let q = tgraph_lab::experiment::scene::random_rotation(&mut r);
    for p in &mut moved {
        *p = p.transformed_world(2.5, q, glam::DVec3::new(1.0, -2.0, 0.5));
    }
    let t2 = HostTargets::new(&moved, &b.layout).unwrap();
    let diff = t1.translation.iter().zip(&t2.translation).fold(0.0f32, |m, (x, y)| m.max((x - y).abs()));
    assert!(diff < 1e-4, "normalised translations differ by {diff}");
    // Parallel axes fall back to a point on camera 0's axis.
    let par: Vec<Pose> = (0..3)
        .map(|k| Pose::from_center(glam::DMat3::IDENTITY, glam::DVec3::new(k as f64, 0.0, 0.0)))
        .collect();
    let f = NormFrame::of(&par).unwrap();
    assert!(f.fallback);
    assert!((f.origin - glam::DVec3::new(0.0, 0.0, 4.0)).length() < 1e-9, "{:?}", f.origin);
}

fn iv(mean: f64, lo: f64, hi: f64) -> Interval {
    Interval { mean, std: (hi - lo) / 4.0, ci95: [lo, hi], k: 5 }
}

#[test]
fn the_rule_is_applied_in_order() {
    assert!((verdict::t975(1) - 12.706).abs() < 1e-9);
    assert!((verdict::t975(7) - 2.365).abs() < 1e-9);
    let i = verdict::interval(&[0.01, 0.02, 0.03]);
    assert!((i.mean - 0.02).abs() < 1e-12 && (i.ci95[1] - i.mean - 4.303 * 0.01 / 3f64.sqrt()).abs() < 1e-9);
    let good = Checks {
        baseline_test: 0.6,
        baseline_train: 0.8,
        overfits: true,
        not_saturated: true,
        fit_ratio: BTreeMap::from([(Variant::PairT, 0.5)]),
        lambda_zero_bitwise: Some(true),
    };
    let p = |cc: Interval, rot: Interval| Paired {
        camera_center: cc,
        rotation: rot,
        translation: iv(0.0, -0.01, 0.01),
        per_seed: vec![],
    };
    let v = Variant::PairT;
    let d = verdict::decide(&p(iv(0.02, 0.005, 0.035), iv(0.0, -0.01, 0.01)), &good, v);
    assert_eq!(d.verdict, Verdict::Reproduced);
    // A significant rotation loss blocks "reproduced".
    let d = verdict::decide(&p(iv(0.02, 0.005, 0.035), iv(-0.02, -0.03, -0.01)), &good, v);
    assert_eq!(d.verdict, Verdict::Inconclusive);
    let d = verdict::decide(&p(iv(-0.002, -0.006, 0.002), iv(0.0, -0.01, 0.01)), &good, v);
    assert_eq!(d.verdict, Verdict::Refuted);
    // Refuted needs every check.
    for broken in [
        Checks { overfits: false, ..good.clone() },
        Checks { not_saturated: false, ..good.clone() },
        Checks { fit_ratio: BTreeMap::from([(Variant::PairT, 0.95)]), ..good.clone() },
        Checks { lambda_zero_bitwise: Some(false), ..good.clone() },
    ] {
        let d = verdict::decide(&p(iv(-0.002, -0.006, 0.002), iv(0.0, -0.01, 0.01)), &broken, v);
        assert_eq!(d.verdict, Verdict::Inconclusive, "{broken:?}");
        assert!(d.reason.contains("checks fail"), "{}", d.reason);
    }
    // Straddling: inconclusive with a seed count larger than the seeds used.
    let d = verdict::decide(&p(iv(0.004, -0.006, 0.014), iv(0.0, -0.01, 0.01)), &good, v);
    assert_eq!(d.verdict, Verdict::Inconclusive);
    assert!(d.seeds_needed.unwrap() > 5, "{d:?}");
    // t(7) · 0.012 / √8 = 0.01003, t(8) · 0.012 / 3 = 0.0092.
    assert_eq!(verdict::seeds_for(0.012, 0.01), Some(9));
}

#[test]
fn scenes_are_valid_and_rigs_differ_as_intended() {
    let cfg = ExperimentConfig::quick();
    let angle = |rig: RigChoice| {
        let d = data(&cfg, rig);
        let mut r = rng(1);
        let mut angles = Vec::new();
        for _ in 0..40 {
            let b = d.train.batch(8, 4, true, &mut r).unwrap();
            for s in 0..4 {
                let ps = &b.poses[b.layout.cameras(s)];
                for (k, p) in ps.iter().enumerate() {
                    p.validate(k).unwrap();
                }
                assert!(b.scales[s] > 0.0);
                for i in 0..8 {
                    for j in i + 1..8 {
                        angles.push(ps[i].axis().dot(ps[j].axis()).clamp(-1.0, 1.0).acos().to_degrees());
                    }
                }
            }
        }
        angles.sort_by(f64::total_cmp);
        angles[angles.len() / 2]
    };
    let (orbit, facade) = (angle(RigChoice::Orbit), angle(RigChoice::Facade));
    assert!(orbit > 45.0, "orbit median axis angle {orbit:.1}°");
    assert!(facade < 20.0, "facade median axis angle {facade:.1}°");
}

#[test]
fn observations_do_not_depend_on_the_world_frame_and_mark_invisible_landmarks() {
    let cfg = SceneConfig { random_world: false, ..Default::default() };
    let tpl = tgraph_lab::experiment::scene::object_template(0, cfg.landmarks, cfg.orbit_slot_jitter);
    let mut scene = tgraph_lab::experiment::scene::orbit_track(&tpl, &cfg, 3, &mut rng(2)).unwrap();
    let ocfg = ObserveConfig { pixel_noise: 0.0, dropout: 0.0 };
    let mut a = Vec::new();
    observe(&scene, &cfg, &ocfg, &mut rng(0), &mut a);
    // The same scene in another world frame observes the same.
    let mut moved = scene.clone();
    let q = tgraph_lab::experiment::scene::random_rotation(&mut rng(3));
    for p in &mut moved.poses {
        *p = p.transformed_world(1.7, q, glam::DVec3::new(0.3, 2.0, -1.0));
    }
    for x in &mut moved.landmarks {
        *x = 1.7 * (q * *x) + glam::DVec3::new(0.3, 2.0, -1.0);
    }
    for n in moved.normals.iter_mut().flatten() {
        *n = q * *n;
    }
    let mut b = Vec::new();
    observe(&moved, &cfg, &ocfg, &mut rng(0), &mut b);
    let diff = a.iter().zip(&b).fold(0.0f32, |m, (x, y)| m.max((x - y).abs()));
    assert!(diff < 1e-4, "observations differ by {diff}");
    // Camera 1 turned around: every landmark is behind it.
    let p = scene.poses[1];
    scene.poses[1] = Pose::from_center(glam::DMat3::from_rotation_y(std::f64::consts::PI) * p.r, p.center());
    let mut out = Vec::new();
    observe(&scene, &cfg, &ocfg, &mut rng(0), &mut out);
    let w = input_dim(cfg.landmarks);
    assert!(out[w..2 * w].iter().all(|v| *v == 0.0), "a camera facing away sees nothing");
    assert!(out[..w].chunks(3).any(|c| c[2] == 1.0));
}

#[test]
fn a_real_rig_gives_sequences_from_disjoint_frames() {
    let mut cfg = ExperimentConfig::quick();
    cfg.scene.random_world = false;
    let d = data(&cfg, RigChoice::File(tum_path().into()));
    assert_eq!((d.train_templates, d.test_templates), (1, 0));
    let rig = tgraph::geometry::load_rig(tum_path()).unwrap();
    let frame_of = |p: &Pose| rig.poses.iter().position(|q| q == p).unwrap();
    let mut r = rng(5);
    let mut frames: [BTreeSet<usize>; 3] = Default::default();
    for (k, split) in [Split::Train, Split::Val, Split::Test].into_iter().enumerate() {
        for _ in 0..10 {
            let b = d.part(split).batch(8, 2, false, &mut r).unwrap();
            frames[k].extend(b.poses.iter().map(frame_of));
        }
    }
    assert!(
        frames[0].is_disjoint(&frames[1])
            && frames[0].is_disjoint(&frames[2])
            && frames[1].is_disjoint(&frames[2])
    );
}

#[test]
fn projection_to_so3() {
    let r = tgraph_lab::experiment::scene::random_rotation(&mut rng(4));
    let rows = tgraph::geometry::pose::mat3_to_rows(r);
    assert!(project_to_so3(rows).abs_diff_eq(r, 1e-12));
    let p = project_to_so3([[-2.0, 0.1, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 2.0]]);
    assert!((p.determinant() - 1.0).abs() < 1e-9);
    assert_eq!(project_to_so3([[f64::NAN; 3]; 3]), glam::DMat3::IDENTITY);
}

#[test]
fn names_parse() {
    for v in Variant::ALL {
        assert_eq!(v.as_str().parse::<Variant>().unwrap(), v);
    }
    assert!("pair_t".parse::<Variant>().is_err());
    assert_eq!("mlp".parse::<HostKind>().unwrap(), HostKind::Mlp);
    assert!("cnn".parse::<HostKind>().is_err());
    assert_eq!("pre".parse::<FeatureTap>().unwrap(), FeatureTap::Pre);
    assert_eq!("orbit".parse::<RigChoice>().unwrap(), RigChoice::Orbit);
    assert!(matches!("x/y.txt".parse::<RigChoice>().unwrap(), RigChoice::File(_)));
    assert_eq!(
        report::with_suffix("out/a.json".as_ref(), "orbit"),
        std::path::PathBuf::from("out/a-orbit.json")
    );
    let _ = (BatchLayout::uniform(1, 2).unwrap(), run_one);
}

fn cli(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_tgraph")).args(args).output().unwrap()
}

#[test]
fn cli_runs_both_rigs_with_a_lambda_list_and_writes_json_and_plots() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("r.json");
    let plot = dir.path().join("p.png");
    let o = Command::new(env!("CARGO_BIN_EXE_tgraph"))
        .args(["experiment", "--steps", "3", "--seeds", "2", "--eval-sequences", "2", "--batch-size", "4"])
        .args(["--width", "16", "--layers", "1", "--lambda", "0.5,1", "--json"])
        .arg(&json)
        .arg("--plot")
        .arg(&plot)
        .output()
        .unwrap();
    let (out, err) = (String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success(), "{err}");
    assert!(
        out.contains("orbit — host transformer, 3 step(s)") && out.contains("facade — host transformer"),
        "{out}"
    );
    assert!(out.contains("verdict (orbit") && out.contains("λ = 0.5"), "{out}");
    for rig in ["orbit", "facade"] {
        let text = std::fs::read_to_string(dir.path().join(format!("r-{rig}.json"))).unwrap();
        let j: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert_eq!(j["rig"], rig);
        assert_eq!(j["steps"], 3);
        assert_eq!(j["seeds"], 2);
        assert_eq!(j["host"], "transformer");
        for l in ["0.5", "1"] {
            let b = &j["by_lambda"][l];
            for key in ["rig", "steps", "seeds", "host", "split", "results", "paired", "verdict"] {
                assert!(b.get(key).is_some(), "{rig} λ {l}: no {key}");
            }
            for v in ["pair-t", "relative-t"] {
                assert!(b["paired"][v]["camera_center_acc"]["ci95"][0].is_number(), "{rig} {l} {v}");
            }
        }
        for v in ["none", "pair-t", "relative-t"] {
            for n in 2..=8 {
                assert!(j["results"][v][n.to_string()]["std"]["rotation_acc"].is_number(), "{rig} {v} {n}");
            }
        }
    }
    for p in [plot.clone(), dir.path().join("p-loss.png"), dir.path().join("p-paired.png")] {
        let bytes = std::fs::read(&p).unwrap();
        assert_eq!(&bytes[1..4], b"PNG", "{}", p.display());
    }
}

#[test]
fn cli_runs_the_mlp_host_and_rejects_bad_names_in_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("m.json");
    let o = Command::new(env!("CARGO_BIN_EXE_tgraph"))
        .args([
            "experiment",
            "--host",
            "mlp",
            "--rig",
            "orbit",
            "--steps",
            "2",
            "--seeds",
            "1",
            "--eval-sequences",
            "2",
        ])
        .arg("--json")
        .arg(&json)
        .arg("--plot")
        .arg(dir.path().join("m.png"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let j: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(j["host"], "mlp");
    for args in [
        &["experiment", "--variants", "none,pairt"][..],
        &["experiment", "--host", "cnn"][..],
        &["experiment", "--host", "mlp", "--tgraph-features", "pre"][..],
    ] {
        let o = cli(args);
        assert!(!o.status.success(), "{args:?}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(err.trim_end().lines().count(), 1, "{err}");
        assert!(err.starts_with("error: "), "{err}");
    }
}

#[test]
fn landmark_slots_are_shared_by_the_family_unless_independent() {
    use tgraph_lab::experiment::scene::{facade_template, object_template};
    let m = 48;
    // Median angle between slot k of two orbit templates (directions from the centre).
    let orbit_angle = |jitter: Option<f64>| {
        let (a, b) = (object_template(3, m, jitter), object_template(17, m, jitter));
        let mut v: Vec<f64> =
            a.points.iter().zip(&b.points).map(|(p, q)| p.angle_between(*q).to_degrees()).collect();
        v.sort_by(f64::total_cmp);
        v[m / 2]
    };
    let (shared, loose, independent) = (orbit_angle(Some(0.0)), orbit_angle(Some(0.5)), orbit_angle(None));
    // σ = 0: slot k lies in the same direction on every template, seen through each
    // template's own ellipsoid axes (a few degrees).
    assert!(shared < 10.0, "σ = 0: slot k where the family puts it ({shared}°)");
    assert!(loose > shared + 5.0 && loose < 60.0, "σ = 0.5: slots displaced, still related ({loose}°)");
    assert!(independent > 65.0, "independent slots are unrelated ({independent}°)");
    // Facade: slot k at the same relative place (x, z / height) for σ = 0.
    let rel = |t: &tgraph_lab::experiment::scene::Template| -> Vec<(f64, f64)> {
        t.points.iter().map(|p| (p.x, p.z / t.height)).collect()
    };
    let (a, b) = (facade_template(1, m, Some(0.0)), facade_template(12, m, Some(0.0)));
    assert!(a.height != b.height);
    for ((xa, za), (xb, zb)) in rel(&a).into_iter().zip(rel(&b)) {
        assert!(
            (xa - xb).abs() < 1e-12 && (za - zb).abs() < 1e-9,
            "facade slot moved: {xa},{za} vs {xb},{zb}"
        );
    }
    let (a, b) = (facade_template(1, m, None), facade_template(12, m, None));
    let moved = rel(&a).into_iter().zip(rel(&b)).filter(|((xa, _), (xb, _))| (xa - xb).abs() > 0.1).count();
    assert!(moved > m / 2, "independent facade slots are unrelated ({moved} of {m} moved)");
}

#[test]
fn the_learning_rate_warms_up_then_drops() {
    let t = tgraph_lab::experiment::TrainConfig {
        steps: 1000,
        warmup_steps: 100,
        ..tgraph_lab::experiment::TrainConfig::quick()
    };
    let lr = |s| t.lr_at(s);
    assert!((lr(0) - t.lr / 100.0).abs() < 1e-15);
    assert!((lr(49) - t.lr / 2.0).abs() < 1e-15);
    assert_eq!(lr(99), t.lr);
    assert_eq!(lr(500), t.lr);
    assert!((lr(800) - 0.1 * t.lr).abs() < 1e-15);
    let none = tgraph_lab::experiment::TrainConfig { warmup_steps: 0, ..t.clone() };
    assert_eq!(none.lr_at(0), t.lr);
}
