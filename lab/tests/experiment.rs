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
use tgraph_lab::experiment::eval::EvalSets;
use tgraph_lab::experiment::frame::{HostTargets, NormFrame};
use tgraph_lab::experiment::model::project_to_so3;
use tgraph_lab::experiment::observe::{input_dim, observe};
use tgraph_lab::experiment::report;
use tgraph_lab::experiment::seed_run::run_one;
use tgraph_lab::experiment::trainer::training_batch;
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
    // 20 wide at least: the oracle features (each run with a T-Graph variant trains on them).
    c.transformer.width = 20;
    c.transformer.heads = 2;
    c.transformer.layers = 1;
    c.transformer.head_hidden = 20;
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
        text.contains("pair-t")
            && text.contains("relative-t")
            && (text.contains("INCONCLUSIVE") || text.contains("UNTESTABLE"))
            && text.contains("oracle"),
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
    assert_eq!(j["split"]["data_seeds"], serde_json::json!([0]), "the data seed follows the seed");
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
        assert!(["reproduced", "refuted", "untestable", "inconclusive"].contains(&verdict));
    }
    assert!(j["paired"].get("none").is_none() && j["verdict"].get("none").is_none());
    for v in ["pair-t", "relative-t"] {
        let f = &j["fit"][v];
        assert!(f["ratio"].as_f64().unwrap() > 0.0, "{v}: {f}");
        assert!(f["oracle_ratio"].as_f64().unwrap() > 0.0, "{v}: {f}");
        assert_eq!(f["constant"], "per-n");
    }
    assert!(j["fit"].get("none").is_none());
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
fn each_seed_draws_its_own_templates_tracks_and_test_sequences() {
    let cfg = ExperimentConfig::quick();
    for rig in [RigChoice::Orbit, RigChoice::Facade] {
        let d0 = data(&cfg, rig.clone());
        assert_eq!(d0.data_seed(), 0);
        let (again, d1) = (d0.reseeded(0).unwrap(), d0.reseeded(1).unwrap());
        assert_eq!(d1.data_seed(), 1);
        assert_eq!((d1.train_templates, d1.test_templates), (d0.train_templates, d0.test_templates));
        let obs = |d: &Dataset, p: Split| -> Vec<Vec<f32>> {
            d.part(p).tracks.iter().map(|t| t.observations.clone()).collect()
        };
        for p in [Split::Train, Split::Val, Split::Test] {
            assert_eq!(obs(&again, p), obs(&d0, p), "{rig}: data seed 0 is the same data");
            assert_eq!(obs(&d0.reseeded(1).unwrap(), p), obs(&d1, p), "{rig}: a data seed is reproducible");
            let (a, b) = (obs(&d0, p), obs(&d1, p));
            assert_eq!(a.len(), b.len());
            assert!(a.iter().zip(&b).all(|(x, y)| x != y), "{rig} {p:?}: every track differs between seeds");
        }
        // The evaluation sets follow the data seed.
        let (s0, s1) = (EvalSets::new(&d0, &cfg).unwrap(), EvalSets::new(&d1, &cfg).unwrap());
        assert_ne!(s0.test.batches[0].observations, s1.test.batches[0].observations, "{rig}");
        assert_ne!(s0.val.batches[0].observations, s1.val.batches[0].observations, "{rig}");
    }
    // The templates themselves are new realisations, not only new tracks.
    use tgraph_lab::experiment::scene::{facade_template, object_template};
    let m = cfg.scene.landmarks;
    assert_ne!(object_template(3, m, Some(0.5), 0).points, object_template(3, m, Some(0.5), 1).points);
    assert_ne!(facade_template(3, m, Some(0.05), 0).points, facade_template(3, m, Some(0.05), 1).points);
    assert_eq!(tgraph_lab::experiment::scheduler::data_seed(5), 5);
}

#[test]
fn the_spread_statistic_is_the_registered_one() {
    use tgraph::Repr;
    use tgraph_lab::experiment::spread::{family_spread, spread_of};
    // Median (0, 0, 1); deviations 1 (x of the last row); magnitudes 1 + 1 + 2.
    let rows = [[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [1.0, 0.0, 1.0]];
    assert!((spread_of(&rows) - 0.25).abs() < 1e-12);
    // An even count takes the mean of the middle two: median (0, 0, 1.5), deviations 2 × 0.5.
    assert!((spread_of(&[[0.0, 0.0, 1.0], [0.0, 0.0, 2.0]]) - 1.0 / 3.0).abs() < 1e-12);
    assert!(spread_of(&[]).is_nan());
    // Cameras aimed exactly at the object centre at a constant radius: pair-t's targets are all
    // (0, 0, 1), no spread; the amended orbit family (aim jitter, radius wobble) has some.
    let mut cfg = ExperimentConfig::quick();
    cfg.scene.orbit_jitter_deg = 0.0;
    cfg.scene.orbit_roll_deg = 0.0;
    cfg.scene.orbit_radius_wobble = 0.0;
    cfg.scene.orbit_elevation_deg = (20.0, 20.0);
    let d = data(&cfg, RigChoice::Orbit);
    let flat = family_spread(&d, Repr::PairT, 5, 200, 0).unwrap();
    assert!(flat < 0.02, "{flat}");
    let v3 =
        family_spread(&data(&ExperimentConfig::quick(), RigChoice::Orbit), Repr::PairT, 5, 2000, 0).unwrap();
    assert!((0.2..0.35).contains(&v3), "{v3}");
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
        oracle_ratio: BTreeMap::from([(Variant::PairT, 0.3)]),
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
    // Untestable: after reproduced and refuted, when the oracle ratio is at least 0.8.
    let oracle = |o: f64, fit: f64| Checks {
        oracle_ratio: BTreeMap::from([(Variant::PairT, o)]),
        fit_ratio: BTreeMap::from([(Variant::PairT, fit)]),
        ..good.clone()
    };
    let straddle = p(iv(0.004, -0.006, 0.014), iv(0.0, -0.01, 0.01));
    let d = verdict::decide(&straddle, &oracle(0.8, 0.9), v);
    assert_eq!(d.verdict, Verdict::Untestable, "{d:?}");
    assert!(d.reason.contains("oracle ratio 0.80") && d.seeds_needed.is_none(), "{}", d.reason);
    assert_eq!(verdict::decide(&straddle, &oracle(0.79, 0.9), v).verdict, Verdict::Inconclusive);
    // Reproduced and refuted come first.
    let up = p(iv(0.02, 0.005, 0.035), iv(0.0, -0.01, 0.01));
    assert_eq!(verdict::decide(&up, &oracle(1.2, 0.9), v).verdict, Verdict::Reproduced);
    let down = p(iv(-0.002, -0.006, 0.002), iv(0.0, -0.01, 0.01));
    assert_eq!(verdict::decide(&down, &oracle(0.85, 0.5), v).verdict, Verdict::Refuted);
    assert_eq!(verdict::decide(&down, &oracle(0.85, 0.9), v).verdict, Verdict::Untestable);
    // No oracle ratio measured: never untestable.
    let none = Checks { oracle_ratio: BTreeMap::new(), ..oracle(0.0, 0.9) };
    assert_eq!(verdict::decide(&straddle, &none, v).verdict, Verdict::Inconclusive);
    assert_eq!(Verdict::Untestable.as_str(), "untestable");
}

#[test]
fn the_per_n_constant_is_the_weighted_l1_minimum() {
    use rand::Rng;
    use tgraph::Reduction;
    use tgraph::Repr;
    use tgraph_lab::experiment::fit::{fit_ratio, weighted_median, ConstantBuilder};
    assert_eq!(weighted_median(&mut [(3.0, 1.0), (1.0, 1.0), (2.0, 1.0)]), 2.0);
    assert_eq!(weighted_median(&mut [(0.0, 1.0), (10.0, 3.0)]), 10.0);
    assert_eq!(weighted_median(&mut [(0.0, 3.0), (10.0, 1.0), (5.0, 0.5)]), 0.0);
    let mut r = rng(7);
    // Batches of several B and n (the per-sequence scale depends on both), random masks.
    let layouts = [(3, 3), (2, 3), (4, 2), (1, 3), (5, 2)];
    let repr = Repr::PairT;
    let red = Reduction::Mean;
    let mut batches = Vec::new();
    let mut b = ConstantBuilder::default();
    for (bs, n) in layouts {
        let layout = BatchLayout::uniform(bs, n).unwrap();
        let rows = layout.num_rows(repr);
        let targets: Vec<f32> = (0..3 * rows).map(|_| r.random_range(-1.0f32..1.0)).collect();
        let mask: Vec<f32> = (0..rows).map(|_| if r.random_bool(0.8) { 1.0 } else { 0.0 }).collect();
        b.add(&layout, repr, red, &targets, &mask);
        batches.push((layout, targets, mask));
    }
    let c = b.finish(repr);
    assert_eq!(c.by_n.keys().copied().collect::<Vec<_>>(), vec![2, 3]);
    // Brute force: the objective Σ over batches of that n of the head's loss formula is
    // piecewise linear and convex in each coordinate, so its minimum is at a data value.
    let scales = |l: &BatchLayout| tgraph::tgraph_scales(l, repr, red);
    for (&n, best) in &c.by_n {
        for k in 0..3 {
            let objective = |x: f64| -> f64 {
                batches
                    .iter()
                    .filter(|(l, _, _)| l.n(0) == n)
                    .map(|(l, t, m)| {
                        let (sc, offs) = (scales(l), l.row_offsets(repr));
                        (0..l.num_sequences())
                            .map(|s| {
                                (offs[s]..offs[s + 1])
                                    .filter(|&row| m[row] > 0.0)
                                    .map(|row| sc[s] * (t[3 * row + k] as f64 - x).abs())
                                    .sum::<f64>()
                            })
                            .sum::<f64>()
                    })
                    .sum()
            };
            let candidates: Vec<f64> = batches
                .iter()
                .filter(|(l, _, _)| l.n(0) == n)
                .flat_map(|(_, t, m)| {
                    (0..m.len())
                        .filter(|&row| m[row] > 0.0)
                        .map(|row| t[3 * row + k] as f64)
                        .collect::<Vec<_>>()
                })
                .collect();
            let brute = candidates.iter().map(|&x| objective(x)).fold(f64::INFINITY, f64::min);
            let got = objective(best[k]);
            assert!(got <= brute + 1e-12, "n = {n}, k = {k}: {got} vs brute-force {brute}");
            // And it beats nudging it either way.
            assert!(got <= objective(best[k] + 1e-3) && got <= objective(best[k] - 1e-3));
        }
    }
    // The constant's loss is the head's formula with the per-n constant.
    let total: f64 = batches.iter().map(|(l, t, m)| c.loss(l, red, t, m)).sum();
    assert!(total > 0.0);
    // The fit ratio: sums over the last fifth (at least one point).
    let pts: Vec<(f64, f64)> = (0..10).map(|i| (i as f64, 10.0)).collect();
    assert!((fit_ratio(&pts).unwrap() - (8.0 + 9.0) / 20.0).abs() < 1e-12);
    assert_eq!(fit_ratio(&[]), None);
}

#[test]
fn the_oracle_features_hold_the_ground_truth_in_the_registered_layout() {
    use tgraph::Repr;
    use tgraph_lab::experiment::oracle::{oracle_features, ORACLE_FEATURES};
    assert_eq!(ORACLE_FEATURES, 20);
    let cfg = ExperimentConfig::quick();
    let d = data(&cfg, RigChoice::Orbit);
    let mut seen_n = BTreeSet::new();
    for step in 0..12 {
        let batch = training_batch(&d, &cfg, 0, step).unwrap();
        let n = batch.layout.n(0);
        seen_n.insert(n);
        let w = 24;
        for repr in [Repr::PairT, Repr::RelativeT] {
            let x = oracle_features(&batch, repr, w).unwrap();
            assert_eq!(x.len(), batch.layout.num_cameras() * w);
            for s in 0..batch.layout.num_sequences() {
                let cams = &batch.poses[batch.layout.cameras(s)];
                let frame = NormFrame::of(cams).unwrap();
                let local: Vec<Pose> = cams.iter().map(|p| frame.apply(p)).collect();
                let t = tgraph::geometry::targets::build_targets(
                    &local,
                    &BatchLayout::uniform(1, n).unwrap(),
                    repr,
                    &Default::default(),
                )
                .unwrap();
                for (j, cam) in batch.layout.cameras(s).enumerate() {
                    let row = &x[cam * w..(cam + 1) * w];
                    // R_j R_0ᵀ row-major, then the translation in the normalised frame.
                    let rel = cams[j].r * cams[0].r.transpose();
                    for a in 0..3 {
                        for b in 0..3 {
                            assert!((row[3 * a + b] as f64 - rel.col(b)[a]).abs() < 1e-5);
                        }
                    }
                    let tj = frame.apply(&cams[j]).t;
                    for a in 0..3 {
                        assert!((row[9 + a] as f64 - tj[a]).abs() < 1e-4 * (1.0 + tj[a].abs()));
                    }
                    if j == 0 {
                        let n0 = (row[9].powi(2) + row[10].powi(2) + row[11].powi(2)).sqrt();
                        assert!((n0 - 1.0).abs() < 1e-4, "camera 0 at unit distance: {n0}");
                    }
                    assert!((row[12] as f64 - t.scale[0]).abs() < 1e-4 * t.scale[0]);
                    for k in 0..7 {
                        assert_eq!(row[13 + k], if k == n - 2 { 1.0 } else { 0.0 });
                    }
                    assert!(row[20..].iter().all(|v| *v == 0.0), "zero padding");
                }
            }
        }
    }
    assert!(seen_n.len() > 2, "{seen_n:?}");
    let batch = training_batch(&d, &cfg, 0, 0).unwrap();
    assert!(oracle_features(&batch, Repr::PairT, 19).is_err());
}

#[test]
fn the_oracle_features_are_detached_from_the_host() {
    // The head reads the oracle features, so its loss does not reach the host: the host
    // trains exactly as without the head.
    let mut cfg = tiny();
    cfg.train.steps = 20;
    cfg.train.evals = 1;
    cfg.tgraph_features = FeatureTap::Oracle;
    let d = data(&cfg, RigChoice::Orbit);
    let sets = EvalSets::new(&d, &cfg).unwrap();
    let mut quiet = |_: Progress| {};
    let constants = tgraph_lab::experiment::fit::ConstantCache::default();
    let (a, ta) = run_one(engine(), &d, &cfg, &sets, Variant::None, 0.0, 0, &constants, &mut quiet).unwrap();
    let (b, tb) = run_one(engine(), &d, &cfg, &sets, Variant::PairT, 1.0, 0, &constants, &mut quiet).unwrap();
    let (pa, pb) = (ta.host.flat_values().unwrap(), tb.host.flat_values().unwrap());
    assert!(pa.iter().zip(&pb).all(|(x, y)| x.to_bits() == y.to_bits()), "the host saw the head's gradient");
    assert_eq!(bits(&a.metrics), bits(&b.metrics));
    assert!(b.losses.iter().all(|p| p.l_tgraph.is_some() && p.l_tgraph_const.is_some()));
    // The head itself learns from them.
    let tg: Vec<f32> = b.losses.iter().filter_map(|p| p.l_tgraph).collect();
    assert!(tg.iter().all(|x| x.is_finite()));
}

#[test]
fn fisher_exact_test_gives_the_known_values() {
    use tgraph_lab::experiment::plateau::fisher_exact;
    // Fisher's lady tasting tea: [[3, 1], [1, 3]], two-sided p = 34/70.
    assert!((fisher_exact(3, 1, 1, 3) - 34.0 / 70.0).abs() < 1e-12);
    // [[1, 9], [11, 3]]: p = 0.002759 (R: fisher.test).
    assert!((fisher_exact(1, 9, 11, 3) - 0.002_759_5).abs() < 2e-7, "{}", fisher_exact(1, 9, 11, 3));
    // [[0, 5], [5, 0]]: p = 2 / C(10, 5).
    assert!((fisher_exact(0, 5, 5, 0) - 2.0 / 252.0).abs() < 1e-12);
    // Equal fractions: p = 1; symmetric in the rows and the columns.
    assert!((fisher_exact(8, 8, 8, 8) - 1.0).abs() < 1e-9);
    assert_eq!(fisher_exact(2, 14, 9, 7).to_bits(), fisher_exact(9, 7, 2, 14).to_bits());
    assert!((fisher_exact(2, 14, 9, 7) - fisher_exact(14, 2, 7, 9)).abs() < 1e-12);
    assert!((fisher_exact(0, 16, 0, 16) - 1.0).abs() < 1e-12);
}

#[test]
fn the_plateau_measure_follows_its_definition() {
    use tgraph_lab::experiment::plateau::{left_plateau, plateau_step, run_plateau};
    use tgraph_lab::experiment::LossPoint;
    assert_eq!(plateau_step(600), 400);
    let curve = |late: f32| -> Vec<LossPoint> {
        (0..60)
            .map(|i| LossPoint {
                step: 10 * i,
                n: 3,
                l_ori: if (110..=150).contains(&(10 * i)) {
                    0.4
                } else if 10 * i > 350 {
                    late
                } else {
                    0.9
                },
                l_tgraph: None,
                l_tgraph_const: None,
            })
            .collect()
    };
    assert_eq!(left_plateau(&curve(0.29), 400), Some(true), "0.29 ≤ 0.75 × 0.4");
    assert_eq!(left_plateau(&curve(0.31), 400), Some(false));
    assert_eq!(left_plateau(&curve(0.29)[..10], 400), None, "no logged step in the windows");
    // The machinery on a tiny schedule (not a result).
    let mut cfg = tiny();
    cfg.train.steps = 180;
    let d = data(&cfg, RigChoice::Orbit);
    let r = run_plateau(
        std::slice::from_ref(engine()),
        &d,
        &cfg,
        &[Variant::None, Variant::RelativeT],
        2,
        &|_, _| {},
    )
    .unwrap();
    assert_eq!((r.s, r.steps), (120, 180));
    for v in [Variant::None, Variant::RelativeT] {
        let seeds = &r.runs[&v];
        assert_eq!(seeds.iter().map(|s| s.seed).collect::<Vec<_>>(), vec![0, 1]);
        assert!(seeds.iter().all(|s| s.left.is_some() && s.level.unwrap() > 0.0));
        assert_eq!(r.left(v).measured, 2);
    }
    let p = r.fisher_p().unwrap();
    assert!((0.0..=1.0).contains(&p));
    let j = r.json();
    for k in ["rig", "steps", "S", "variants", "fisher_p", "alpha", "significant", "definition"] {
        assert!(j.get(k).is_some(), "no {k}");
    }
    assert_eq!(j["variants"]["relative-t"]["seeds"], 2);
    assert!(r.text().contains("Fisher"));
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
    let tpl = tgraph_lab::experiment::scene::object_template(0, cfg.landmarks, cfg.orbit_slot_jitter, 0);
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
        tgraph_lab::experiment::figures::with_suffix("out/a.json".as_ref(), "orbit"),
        std::path::PathBuf::from("out/a-orbit.json")
    );
    let _ = (BatchLayout::uniform(1, 2).unwrap(), run_one);
}

fn cli(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_tgraph")).args(args).output().unwrap()
}

#[test]
fn rig_stats_gives_the_spread_of_a_family_and_of_a_rig() {
    let o = cli(&["rig-stats", "orbit", "--spread-sequences", "300", "--aim-jitter", "0", "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!((j["rig"].as_str(), j["aim_jitter_deg"].as_f64()), (Some("orbit"), Some(0.0)));
    for repr in ["pair-t", "relative-t"] {
        for n in ["3", "5", "8"] {
            let v = j["spread"][repr][n].as_f64().unwrap();
            assert!(v > 0.0 && v < 1.5, "{repr} {n}: {v}");
        }
    }
    let o = cli(&["rig-stats", "facade", "--spread-sequences", "100"]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(out.contains("family: facade") && out.contains("relative-t"), "{out}");
    let o = cli(&["rig-stats", tum_path(), "--json", "--sequences", "20", "--spread-sequences", "50"]);
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(j["spread"]["pair-t"]["3"].as_f64().unwrap() > 0.0, "{}", j["spread"]);
    assert!(j["recommendation"].is_string(), "the rig's own statistics stay");
    let o = cli(&["rig-stats", tum_path(), "--aim-jitter", "3"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("orbit family only"), "{err}");
}

#[test]
fn cli_runs_the_oracle_features_the_oracle_ratios_and_the_plateau() {
    let dir = tempfile::tempdir().unwrap();
    let (json, pj) = (dir.path().join("o.json"), dir.path().join("p.json"));
    let plot = dir.path().join("o.png");
    let small =
        ["--steps", "3", "--seeds", "1", "--eval-sequences", "2", "--batch-size", "4", "--width", "24"];
    let mut args =
        vec!["experiment", "--rig", "facade", "--tgraph-features", "oracle", "--variants", "none,pair-t"];
    args.extend(small);
    args.extend(["--json", json.to_str().unwrap(), "--plot", plot.to_str().unwrap()]);
    let o = cli(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let j: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert!(j["fit"]["pair-t"]["oracle_ratio"].as_f64().unwrap() > 0.0, "{}", j["fit"]);
    assert_eq!(j["details"]["config"]["tgraph_features"], "oracle");
    let o =
        cli(&["experiment", "--oracle-only", "--rig", "orbit", "--steps", "5", "--variants", "relative-t"]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success() && out.contains("orbit relative-t: oracle ratio"), "{out}");
    let o = cli(&[
        "experiment",
        "--plateau",
        "--seeds",
        "2",
        "--steps",
        "160",
        "--width",
        "24",
        "--batch-size",
        "4",
        "--json",
        pj.to_str().unwrap(),
    ]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success() && out.contains("two-sided Fisher exact test"), "{out}");
    let p: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&pj).unwrap()).unwrap();
    assert_eq!((p["rig"].as_str(), p["S"].as_u64()), (Some("orbit"), Some(107)));
    assert_eq!(p["variants"]["none"]["seeds"], 2);
    assert_eq!(p["variants"]["relative-t"]["seeds"], 2);
    let o = cli(&["experiment", "--tgraph-features", "oracle", "--width", "16", "--steps", "1"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("at least 20") && err.trim().lines().count() == 1, "{err}");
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
        let (a, b) = (object_template(3, m, jitter, 0), object_template(17, m, jitter, 0));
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
    let (a, b) = (facade_template(1, m, Some(0.0), 0), facade_template(12, m, Some(0.0), 0));
    assert!(a.height != b.height);
    for ((xa, za), (xb, zb)) in rel(&a).into_iter().zip(rel(&b)) {
        assert!(
            (xa - xb).abs() < 1e-12 && (za - zb).abs() < 1e-9,
            "facade slot moved: {xa},{za} vs {xb},{zb}"
        );
    }
    let (a, b) = (facade_template(1, m, None, 0), facade_template(12, m, None, 0));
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

/// The per-n constant is computed once per seed and representation and shared: the cache
/// hands every job of the same key the same constant, equal to computing it afresh.
#[test]
fn the_per_n_constant_is_computed_once_per_seed_and_representation() {
    use tgraph::{Reduction, Repr};
    use tgraph_lab::experiment::fit::{ConstantCache, PerNConstant};
    let cfg = tiny();
    let d = data(&cfg, RigChoice::Facade);
    let cache = ConstantCache::default();
    let a = cache.get(&d, &cfg, 1, Repr::PairT, Reduction::Mean).unwrap();
    let b = cache.get(&d, &cfg, 1, Repr::PairT, Reduction::Mean).unwrap();
    assert!(std::sync::Arc::ptr_eq(&a, &b), "the second job computed the constant again");
    assert_eq!(cache.computed(), 1);
    let fresh = PerNConstant::of_seed(&d, &cfg, 1, Repr::PairT, Reduction::Mean).unwrap();
    assert_eq!(a.by_n, fresh.by_n);
    let r = cache.get(&d, &cfg, 1, Repr::RelativeT, Reduction::Mean).unwrap();
    let s = cache.get(&d, &cfg, 2, Repr::PairT, Reduction::Mean).unwrap();
    assert_eq!(cache.computed(), 3, "another representation or seed is another constant");
    assert_ne!(r.by_n, a.by_n);
    assert_ne!(s.by_n, a.by_n);
}
