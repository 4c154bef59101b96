//! The experiment's jobs: the variants, rigs, data and engines a run trains on, announced,
//! then trained with a progress bar per worker.
use super::super::gpu::progress;
use super::{config, Args, FULL_SEEDS, QUICK_SEEDS};
use anyhow::Context;
use tgraph_lab::experiment::{
    run_rigs, Dataset, ExperimentConfig, FeatureTap, HostKind, Progress, RigChoice, RigRun, Variant,
};

/// What one run trains: the configuration (its n range fitted to the rigs' data), the rigs
/// with their data, the variants, the seeds and one engine per concurrent training.
pub(super) struct Setup {
    pub cfg: ExperimentConfig,
    pub rigs: Vec<RigChoice>,
    pub datasets: Vec<Dataset>,
    pub variants: Vec<Variant>,
    pub seeds: usize,
    pub engines: Vec<tgraph::Engine>,
}

impl Setup {
    /// Checks the flags and makes the data (and reads rig files) before the adapter starts,
    /// so a bad value or path fails at once, in one line.
    pub fn new(args: &Args, mut cfg: ExperimentConfig) -> anyhow::Result<Setup> {
        let seeds = args.seeds.unwrap_or(if args.full { FULL_SEEDS } else { QUICK_SEEDS });
        anyhow::ensure!(seeds >= 1, "--seeds must be at least 1");
        let variants = config::variants(&args.variants, false)?;
        anyhow::ensure!(!variants.is_empty(), "--variants is empty");
        let rigs = config::rigs(args)?;
        let datasets = rigs
            .iter()
            .map(|rig| {
                Dataset::with_views(rig, &cfg.scene, &cfg.observe, &cfg.data, cfg.train.n_max)
                    .with_context(|| format!("setting up rig {rig}"))
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        for (rig, d) in rigs.iter().zip(&datasets) {
            fit_views(&mut cfg, rig, d)?;
        }
        let engines = config::engines(args)?;
        Ok(Setup { cfg, rigs, datasets, variants, seeds, engines })
    }

    /// Prints what the run trains: adapter, rigs, variants, sizes, the host and the head.
    pub fn announce(&self) {
        let cfg = &self.cfg;
        eprintln!(
            "experiment on {} ({} at once): rigs {}, variants {}, λ {}, {} step(s) × {} seed(s), batch {}, n = {}..={}",
            self.engines[0].adapter().label(),
            self.engines.len(),
            self.rigs.iter().map(|r| r.name()).collect::<Vec<_>>().join(", "),
            self.variants.iter().map(|v| v.as_str()).collect::<Vec<_>>().join(", "),
            cfg.train.lambdas.iter().map(|l| l.to_string()).collect::<Vec<_>>().join(", "),
            cfg.train.steps,
            self.seeds,
            cfg.train.batch_size,
            cfg.train.n_min,
            cfg.train.n_max
        );
        let (tr, (h1, h2)) = (&cfg.transformer, cfg.train.tgraph_hidden);
        match cfg.host {
            HostKind::Transformer => eprintln!(
                "host: transformer, d = {}, {} heads, {} layers, pose heads {} wide ({} parameters); T-Graph head reads {} features, H1 = {h1}, H2 = {h2}",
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
            ),
            HostKind::Mlp => eprintln!(
                "host: per-camera mlp, encoder {} → {} → {}, pose head {} ({} parameters); T-Graph head H1 = {h1}, H2 = {h2}",
                cfg.mlp.input_dim,
                cfg.mlp.encoder_hidden,
                cfg.mlp.feature_dim,
                cfg.mlp.pose_hidden,
                cfg.host_params(),
            ),
        }
    }

    /// Trains every job (the λ = 0 check too where a variant has a T-Graph head), with one
    /// bar per worker (its current training) and one for the whole run.
    pub fn train(&self) -> anyhow::Result<Vec<RigRun>> {
        let cfg = &self.cfg;
        let check_lambda_zero = self.variants.iter().any(|v| v.repr().is_some());
        let multi = indicatif::MultiProgress::new();
        let bars: Vec<indicatif::ProgressBar> =
            self.engines.iter().map(|_| multi.add(progress(cfg.train.steps as u64, "starting"))).collect();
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
        let data_refs: Vec<&Dataset> = self.datasets.iter().collect();
        let result = run_rigs(
            &self.engines,
            &data_refs,
            cfg,
            &self.variants,
            self.seeds,
            check_lambda_zero,
            &on_progress,
        );
        for b in bars.iter().chain([&overall]) {
            b.finish_and_clear();
        }
        result.context("running the experiment")
    }
}

/// A rig file's split, said; an impossible `--views` for it an error; the n range cut to
/// what its parts hold.
fn fit_views(cfg: &mut ExperimentConfig, rig: &RigChoice, d: &Dataset) -> anyhow::Result<()> {
    let Some(s) = &d.rig_split else { return Ok(()) };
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
    Ok(())
}
