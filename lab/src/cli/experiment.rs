//! `tgraph experiment`: train a host pose estimator with and without a T-Graph branch on
//! finite synthetic data with unseen test templates (or a real rig file), print the
//! paper-style tables and the pre-registered verdict, write JSON and plots.
use super::gpu::{progress, GpuOpts};
use anyhow::Context;
use std::path::{Path, PathBuf};
use std::time::Instant;
use tgraph_lab::experiment::report::{self, loss_path, paired_path, with_suffix};
use tgraph_lab::experiment::scene::MAX_VIEWS;
use tgraph_lab::experiment::{
    run_rigs, Dataset, ExperimentConfig, FeatureTap, HostKind, Progress, RigChoice, RigRun, TrainConfig,
    Variant,
};

/// Seeds of the quick default and of `--full` (see docs/experiment.md for how they were sized).
pub const QUICK_SEEDS: usize = 3;
/// Seeds of `--full`.
pub const FULL_SEEDS: usize = 8;

#[derive(clap::Args)]
pub struct Args {
    /// `orbit` (CO3D-like), `facade` (IMC-like) or a rig file (COLMAP images.txt, NeRF
    /// transforms.json, TUM, KITTI) [default: both orbit and facade].
    #[arg(long)]
    pub rig: Option<String>,
    /// Comma-separated variants to train.
    #[arg(long, value_delimiter = ',', default_value = "none,pair-t,relative-t")]
    pub variants: Vec<String>,
    /// The host: `transformer` (RelPose++ in miniature) or `mlp` (the per-camera baseline).
    #[arg(long, default_value = "transformer")]
    pub host: String,
    /// What the T-Graph head reads: `post` (the transformer's output), `pre` (its input tokens)
    /// or `oracle` (detached ground truth: each camera's pose relative to camera 0 in the
    /// normalised frame, the target normaliser, a one-hot of n).
    #[arg(long, default_value = "post")]
    pub tgraph_features: String,
    /// Training steps per variant and seed [quick and full: 600].
    #[arg(long)]
    pub steps: Option<usize>,
    /// Seeds per variant [quick: 3, full: 8].
    #[arg(long)]
    pub seeds: Option<usize>,
    /// The quick default (this is what runs without --full).
    #[arg(long, conflicts_with = "full")]
    pub quick: bool,
    /// Enough seeds to resolve ±0.01 in the primary measure, more test sequences.
    #[arg(long)]
    pub full: bool,
    /// The pre-registered plateau measure instead of the experiment: orbit (or --rig), none
    /// against relative-t (or --variants), seeds 0..15 (or --seeds), training curves only,
    /// the two-sided Fisher exact test; --json writes its result.
    #[arg(long, conflicts_with = "full")]
    pub plateau: bool,
    /// Only the oracle ratio of each T-Graph variant of --variants on each rig (the head
    /// trained alone on the oracle features, seed 0, no host).
    #[arg(long, conflicts_with = "plateau")]
    pub oracle_only: bool,
    /// Write the results as JSON; with both synthetic rigs, one file per rig with the rig
    /// name inserted (OUT-orbit.json, OUT-facade.json).
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Accuracy-vs-n plot, SVG or PNG by the extension (OUT.svg, OUT.png); training curves go
    /// next to it as OUT-loss.EXT, the paired differences as OUT-paired.EXT.
    #[arg(long, default_value = "tgraph-experiment.png")]
    pub plot: PathBuf,
    /// Views per sequence, `A..K` (both included, within 2..8): training draws n from it and
    /// every n is scored. A rig file too small for K runs with the largest n it holds.
    #[arg(long, default_value = "2..8")]
    pub views: String,
    /// Sequences per batch.
    #[arg(long)]
    pub batch_size: Option<usize>,
    /// Test sequences per n (unseen templates).
    #[arg(long)]
    pub eval_sequences: Option<usize>,
    /// λ of L_full = L_ori + λ·L_T-Graph; a comma-separated list trains every value.
    #[arg(long, value_delimiter = ',')]
    pub lambda: Option<Vec<f64>>,
    /// AdamW learning rate.
    #[arg(long)]
    pub lr: Option<f64>,
    /// Linear learning-rate warm-up steps.
    #[arg(long)]
    pub warmup: Option<usize>,
    /// Landmarks per template (the input has 3 numbers per landmark).
    #[arg(long)]
    pub landmarks: Option<usize>,
    /// σ of the image-coordinate noise (normalised units; 0.01 ≈ 3 px at 640 px).
    #[arg(long)]
    pub pixel_noise: Option<f64>,
    /// How the landmark slots of a family's templates relate: σ (template-size units) of
    /// each template's displacement from the family's canonical slot, or `independent`
    /// (unrelated slots) [default: orbit 0.5, facade 0.05].
    #[arg(long)]
    pub slot_jitter: Option<String>,
    /// The orbit family's aim jitter, degrees [default: 5].
    #[arg(long)]
    pub aim_jitter: Option<f64>,
    /// The orbit family's radius wobble, a share of the radius range [default: 1].
    #[arg(long)]
    pub radius_wobble: Option<f64>,
    /// Cameras per facade scene (a quarter of a training scene's are held out for validation).
    #[arg(long)]
    pub facade_cameras: Option<usize>,
    /// Probability that a visible landmark is dropped.
    #[arg(long)]
    pub dropout: Option<f64>,
    /// Transformer width d.
    #[arg(long)]
    pub width: Option<usize>,
    /// Transformer layers.
    #[arg(long)]
    pub layers: Option<usize>,
    /// Trainings run at once, each on its own device queue of the adapter; the results do
    /// not depend on it [default: the CPU cores, at most 4].
    #[arg(long)]
    pub jobs: Option<usize>,
    #[command(flatten)]
    pub gpu: GpuOpts,
}

/// `--jobs` when not given: one training per CPU core (on a CPU adapter such as lavapipe a
/// small model's dispatches mostly run on one thread), at most 4.
fn default_jobs() -> usize {
    std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1).clamp(1, 4)
}

fn config(args: &Args) -> anyhow::Result<ExperimentConfig> {
    let mut c = ExperimentConfig::quick();
    c.head_options = tgraph::HeadOptions::default().with_vars(|k| std::env::var(k).ok())?;
    if args.full {
        c.train = TrainConfig::full();
    }
    c.host = args.host.parse::<HostKind>()?;
    c.tgraph_features = args.tgraph_features.parse::<FeatureTap>()?;
    let t = &mut c.train;
    (t.n_min, t.n_max) = parse_views(&args.views)?;
    if let Some(s) = args.steps {
        t.steps = s;
    }
    if let Some(b) = args.batch_size {
        t.batch_size = b;
    }
    if let Some(e) = args.eval_sequences {
        t.eval_sequences = e;
    }
    if let Some(l) = &args.lambda {
        t.lambdas = l.clone();
    }
    if let Some(lr) = args.lr {
        t.lr = lr;
    }
    if let Some(w) = args.warmup {
        t.warmup_steps = w;
    }
    if let Some(m) = args.landmarks {
        c.scene.landmarks = m;
        c.sync_input_dim();
    }
    if let Some(p) = args.pixel_noise {
        c.observe.pixel_noise = p;
    }
    if let Some(s) = &args.slot_jitter {
        let jitter =
            match s.as_str() {
                "independent" => None,
                v => Some(v.parse::<f64>().with_context(|| {
                    format!("--slot-jitter takes a number ≥ 0 or `independent`, got `{v}`")
                })?),
            };
        c.scene.orbit_slot_jitter = jitter;
        c.scene.facade_slot_jitter = jitter;
    }
    if let Some(j) = args.aim_jitter {
        c.scene.orbit_jitter_deg = j;
    }
    if let Some(w) = args.radius_wobble {
        c.scene.orbit_radius_wobble = w;
    }
    if let Some(k) = args.facade_cameras {
        c.data.facade_cameras = k;
    }
    if let Some(d) = args.dropout {
        c.observe.dropout = d;
    }
    if let Some(w) = args.width {
        c.transformer.width = w;
        c.transformer.head_hidden = w;
    }
    if let Some(l) = args.layers {
        c.transformer.layers = l;
    }
    Ok(c)
}

/// `A..K` (or `A..=K`) → (A, K).
fn parse_views(v: &str) -> anyhow::Result<(usize, usize)> {
    let bad = || anyhow::anyhow!("--views takes a range A..K within 2..{MAX_VIEWS} (e.g. 2..8), got `{v}`");
    let (a, k) = v.split_once("..").ok_or_else(bad)?;
    let k = k.strip_prefix('=').unwrap_or(k);
    let (a, k) =
        (a.trim().parse::<usize>().map_err(|_| bad())?, k.trim().parse::<usize>().map_err(|_| bad())?);
    anyhow::ensure!(2 <= a && a <= k && k <= MAX_VIEWS, bad());
    Ok((a, k))
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let mut cfg = config(&args)?;
    // A plot name that is neither .svg nor .png fails now, not after the training.
    tgraph_lab::plot::PlotFormat::of(&args.plot)?;
    cfg.validate()?;
    if args.plateau {
        return run_plateau_cli(&args, &cfg);
    }
    if args.oracle_only {
        return run_oracle_cli(&args, &cfg);
    }
    let seeds = args.seeds.unwrap_or(if args.full { FULL_SEEDS } else { QUICK_SEEDS });
    anyhow::ensure!(seeds >= 1, "--seeds must be at least 1");
    let mut variants: Vec<Variant> = Vec::new();
    for v in &args.variants {
        let v: Variant = v.parse()?;
        if !variants.contains(&v) {
            variants.push(v);
        }
    }
    anyhow::ensure!(!variants.is_empty(), "--variants is empty");
    let rigs: Vec<RigChoice> = match &args.rig {
        Some(r) => vec![r.parse()?],
        None => vec![RigChoice::Orbit, RigChoice::Facade],
    };
    // The data (and rig files) are made before the adapter starts, so a bad path fails at once.
    let datasets = rigs
        .iter()
        .map(|rig| {
            Dataset::with_views(rig, &cfg.scene, &cfg.observe, &cfg.data, cfg.train.n_max)
                .with_context(|| format!("setting up rig {rig}"))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    for (rig, d) in rigs.iter().zip(&datasets) {
        let Some(s) = &d.rig_split else { continue };
        // An impossible --views fails in one line, before anything is printed.
        if d.max_views < cfg.train.n_min {
            anyhow::bail!(
                "rig {rig}: its parts hold at most n = {}, fewer than the {} that --views asks for",
                d.max_views,
                cfg.train.n_min
            );
        }
        eprintln!(
            "rig {rig}: {} frames split into train {}, validation {}, test {} frames{}",
            s.train.len() + s.val.len() + s.test.len(),
            s.train.len(),
            s.val.len(),
            s.test.len(),
            if s.block > 1 {
                format!(" (blocks of {}, sequence frames ≥ {} apart)", s.block, s.gap)
            } else {
                String::new()
            }
        );
        if d.max_views < cfg.train.n_max {
            eprintln!(
                "rig {rig}: too few frames for n = {}; running n = {}..{}, the largest its parts hold",
                cfg.train.n_max, cfg.train.n_min, d.max_views
            );
            cfg.train.n_max = d.max_views;
        }
    }
    let jobs = args.jobs.unwrap_or_else(default_jobs);
    anyhow::ensure!(jobs >= 1, "--jobs must be at least 1");
    let engines = (0..jobs).map(|_| args.gpu.engine()).collect::<anyhow::Result<Vec<_>>>()?;
    let tr = &cfg.transformer;
    eprintln!(
        "experiment on {} ({jobs} at once): rigs {}, variants {}, λ {}, {} step(s) × {} seed(s), batch {}, n = {}..={}",
        engines[0].adapter().label(),
        rigs.iter().map(|r| r.name()).collect::<Vec<_>>().join(", "),
        variants.iter().map(|v| v.as_str()).collect::<Vec<_>>().join(", "),
        cfg.train.lambdas.iter().map(|l| l.to_string()).collect::<Vec<_>>().join(", "),
        cfg.train.steps,
        seeds,
        cfg.train.batch_size,
        cfg.train.n_min,
        cfg.train.n_max
    );
    match cfg.host {
        HostKind::Transformer => eprintln!(
            "host: transformer, d = {}, {} heads, {} layers, pose heads {} wide ({} parameters); T-Graph head reads {} features, H1 = {}, H2 = {}",
            tr.width,
            tr.heads,
            tr.layers,
            tr.head_hidden,
            cfg.host_params(),
            match cfg.tgraph_features {
                FeatureTap::Pre => "pre-transformer",
                FeatureTap::Post => "post-transformer",
                FeatureTap::Oracle => "oracle (ground truth, detached)",
            },
            cfg.train.tgraph_hidden.0,
            cfg.train.tgraph_hidden.1
        ),
        HostKind::Mlp => eprintln!(
            "host: per-camera mlp, encoder {} → {} → {}, pose head {} ({} parameters); T-Graph head H1 = {}, H2 = {}",
            cfg.mlp.input_dim,
            cfg.mlp.encoder_hidden,
            cfg.mlp.feature_dim,
            cfg.mlp.pose_hidden,
            cfg.host_params(),
            cfg.train.tgraph_hidden.0,
            cfg.train.tgraph_hidden.1
        ),
    }
    let t_all = Instant::now();
    let check_lambda_zero = variants.iter().any(|v| v.repr().is_some());
    // One bar per worker (its current training) and one for the whole run.
    let multi = indicatif::MultiProgress::new();
    let bars: Vec<indicatif::ProgressBar> =
        (0..jobs).map(|_| multi.add(progress(cfg.train.steps as u64, "starting"))).collect();
    let overall = multi.add(progress(0, "trainings"));
    let on_progress = |worker: usize, p: Progress| match p {
        Progress::Start { label, steps } => {
            if let Some(b) = bars.get(worker) {
                b.set_length(steps as u64);
                b.set_position(0);
                b.reset_elapsed();
                b.set_message(label);
            }
        }
        Progress::Step { step, .. } => {
            if let Some(b) = bars.get(worker) {
                b.set_position(step as u64);
            }
        }
        Progress::Done { done, total } => {
            overall.set_length(total as u64);
            overall.set_position(done as u64);
        }
    };
    let data_refs: Vec<&Dataset> = datasets.iter().collect();
    let result = run_rigs(&engines, &data_refs, &cfg, &variants, seeds, check_lambda_zero, &on_progress);
    for b in bars.iter().chain([&overall]) {
        b.finish_and_clear();
    }
    let runs = result.context("running the experiment")?;
    for (rig, result) in rigs.iter().zip(&runs) {
        for (lambda, by_variant) in &result.by_lambda {
            for (v, seed_runs) in by_variant {
                if v.repr().is_none() && *lambda != result.by_lambda[0].0 {
                    continue;
                }
                for s in seed_runs {
                    let (first, last) = (s.losses.first(), s.losses.last());
                    eprintln!(
                        "{} {v}{} seed {}: {} steps in {:.1} s, early-stopped at {}, L_ori {:.4} → {:.4}{}",
                        rig.slug(),
                        s.lambda.map(|l| format!(" λ {l}")).unwrap_or_default(),
                        s.seed,
                        cfg.train.steps,
                        s.train_seconds,
                        s.best_step,
                        first.map(|p| p.l_ori).unwrap_or(f32::NAN),
                        last.map(|p| p.l_ori).unwrap_or(f32::NAN),
                        match (s.tgraph_fit(), first.and_then(|p| p.l_tgraph), last.and_then(|p| p.l_tgraph))
                        {
                            (Some(f), Some(a), Some(b)) =>
                                format!(", L_T-Graph {a:.4} → {b:.4} ({f:.2} of the per-n constant's)"),
                            _ => String::new(),
                        }
                    );
                }
            }
        }
        println!("{}", report::table(result));
        println!("{}", report::verdict_text(result));
        if let Some(out) = &args.json {
            let path = if rigs.len() > 1 { with_suffix(out, &rig.slug()) } else { out.clone() };
            report::write_json(&path, &report::json(result)?)
                .with_context(|| format!("writing {}", path.display()))?;
            eprintln!("wrote {}", path.display());
        }
    }
    write_plots(&args.plot, &runs)?;
    eprintln!("total {:.1} s", t_all.elapsed().as_secs_f64());
    Ok(())
}

/// `tgraph experiment --oracle-only`.
fn run_oracle_cli(args: &Args, cfg: &ExperimentConfig) -> anyhow::Result<()> {
    let rigs: Vec<RigChoice> = match &args.rig {
        Some(r) => vec![r.parse()?],
        None => vec![RigChoice::Orbit, RigChoice::Facade],
    };
    let mut variants: Vec<Variant> = Vec::new();
    for v in &args.variants {
        let v: Variant = v.parse()?;
        if v.repr().is_some() && !variants.contains(&v) {
            variants.push(v);
        }
    }
    anyhow::ensure!(!variants.is_empty(), "--oracle-only needs a T-Graph variant in --variants");
    let engine = args.gpu.engine()?;
    let t_all = Instant::now();
    let mut out = serde_json::Map::new();
    for rig in &rigs {
        let data = Dataset::with_views(rig, &cfg.scene, &cfg.observe, &cfg.data, cfg.train.n_max)
            .with_context(|| format!("setting up rig {rig}"))?;
        let mut per = serde_json::Map::new();
        for v in &variants {
            let repr = v.repr().ok_or_else(|| anyhow::anyhow!("{v} has no T-Graph head"))?;
            let r = tgraph_lab::experiment::oracle::oracle_ratio(
                &engine,
                &data,
                cfg,
                repr,
                0,
                &Default::default(),
            )?;
            println!(
                "{rig} {v}: oracle ratio {r:.3} (head alone on the oracle features, seed 0, {} steps; {})",
                cfg.train.steps,
                if r < tgraph_lab::experiment::verdict::FIT_RATIO { "testable" } else { "untestable" }
            );
            per.insert(v.as_str().into(), serde_json::json!(r));
        }
        out.insert(rig.name(), serde_json::Value::Object(per));
    }
    if let Some(path) = &args.json {
        let v = serde_json::json!({"steps": cfg.train.steps, "oracle_ratio": out, "config": cfg});
        report::write_json(path, &v).with_context(|| format!("writing {}", path.display()))?;
        eprintln!("wrote {}", path.display());
    }
    eprintln!("total {:.1} s", t_all.elapsed().as_secs_f64());
    Ok(())
}

/// Seeds of `--plateau` (pre-registered: seeds 0..15).
pub const PLATEAU_SEEDS: usize = 16;

/// `tgraph experiment --plateau`.
fn run_plateau_cli(args: &Args, cfg: &ExperimentConfig) -> anyhow::Result<()> {
    let seeds = args.seeds.unwrap_or(PLATEAU_SEEDS);
    anyhow::ensure!(seeds >= 1, "--seeds must be at least 1");
    let rig: RigChoice = match &args.rig {
        Some(r) => r.parse()?,
        None => RigChoice::Orbit,
    };
    // The default variant list is the experiment's; the plateau compares none and relative-t.
    let mut variants: Vec<Variant> = Vec::new();
    let given = args.variants.join(",") != "none,pair-t,relative-t";
    for v in if given { args.variants.clone() } else { vec!["none".into(), "relative-t".into()] } {
        let v: Variant = v.parse()?;
        if !variants.contains(&v) {
            variants.push(v);
        }
    }
    anyhow::ensure!(
        (1..=2).contains(&variants.len()),
        "--plateau compares two variants (default none,relative-t), got {}",
        variants.len()
    );
    let data = Dataset::with_views(&rig, &cfg.scene, &cfg.observe, &cfg.data, cfg.train.n_max)
        .with_context(|| format!("setting up rig {rig}"))?;
    let jobs = args.jobs.unwrap_or_else(default_jobs);
    anyhow::ensure!(jobs >= 1, "--jobs must be at least 1");
    let engines = (0..jobs).map(|_| args.gpu.engine()).collect::<anyhow::Result<Vec<_>>>()?;
    eprintln!(
        "plateau on {} ({jobs} at once): rig {rig}, variants {}, {} step(s) × {seeds} seed(s), training curves only",
        engines[0].adapter().label(),
        variants.iter().map(|v| v.as_str()).collect::<Vec<_>>().join(", "),
        cfg.train.steps
    );
    let t_all = Instant::now();
    let bar = progress(0, "trainings");
    let on_progress = |_: usize, p: Progress| {
        if let Progress::Done { done, total } = p {
            bar.set_length(total as u64);
            bar.set_position(done as u64);
        }
    };
    let result =
        tgraph_lab::experiment::plateau::run_plateau(&engines, &data, cfg, &variants, seeds, &on_progress);
    bar.finish_and_clear();
    let result = result.context("running the plateau measure")?;
    print!("{}", result.text());
    if let Some(out) = &args.json {
        report::write_json(out, &result.json()).with_context(|| format!("writing {}", out.display()))?;
        eprintln!("wrote {}", out.display());
    }
    eprintln!("total {:.1} s", t_all.elapsed().as_secs_f64());
    Ok(())
}

fn write_plots(plot: &Path, runs: &[RigRun]) -> anyhow::Result<()> {
    report::accuracy_figure(runs).save(plot).with_context(|| format!("writing {}", plot.display()))?;
    let lp = loss_path(plot);
    report::loss_figure(runs).save(&lp).with_context(|| format!("writing {}", lp.display()))?;
    let pp = paired_path(plot);
    if runs.iter().any(|r| r.runs().len() > 1) {
        report::paired_figure(runs).save(&pp).with_context(|| format!("writing {}", pp.display()))?;
        eprintln!("wrote {}, {} and {}", plot.display(), lp.display(), pp.display());
    } else {
        eprintln!("wrote {} and {}", plot.display(), lp.display());
    }
    Ok(())
}
