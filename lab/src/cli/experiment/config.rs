//! The experiment's configuration from the command line: the flags over the quick default,
//! the variants, rigs and engines they name.
use super::Args;
use anyhow::Context;
use tgraph_lab::experiment::scene::MAX_VIEWS;
use tgraph_lab::experiment::{ExperimentConfig, FeatureTap, HostKind, RigChoice, TrainConfig, Variant};

/// `--jobs` when not given: one training per CPU core (on a CPU adapter such as lavapipe a
/// small model's dispatches mostly run on one thread), at most 4.
pub(super) fn default_jobs() -> usize {
    std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1).clamp(1, 4)
}

/// The experiment's configuration: the quick default (or `--full`) with the flags applied.
pub(super) fn config(args: &Args) -> anyhow::Result<ExperimentConfig> {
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

/// `--variants`, each once, in the order given; with `heads_only`, those with a T-Graph head.
pub(super) fn variants(names: &[String], heads_only: bool) -> anyhow::Result<Vec<Variant>> {
    let mut variants: Vec<Variant> = Vec::new();
    for v in names {
        let v: Variant = v.parse()?;
        if (!heads_only || v.repr().is_some()) && !variants.contains(&v) {
            variants.push(v);
        }
    }
    Ok(variants)
}

/// `--rig`, or both synthetic rigs.
pub(super) fn rigs(args: &Args) -> anyhow::Result<Vec<RigChoice>> {
    Ok(match &args.rig {
        Some(r) => vec![r.parse()?],
        None => vec![RigChoice::Orbit, RigChoice::Facade],
    })
}

/// `--jobs` engines on the chosen adapter, one per concurrent training.
pub(super) fn engines(args: &Args) -> anyhow::Result<Vec<tgraph::Engine>> {
    let jobs = args.jobs.unwrap_or_else(default_jobs);
    anyhow::ensure!(jobs >= 1, "--jobs must be at least 1");
    (0..jobs).map(|_| args.gpu.engine()).collect()
}
