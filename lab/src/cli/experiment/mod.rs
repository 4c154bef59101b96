//! `tgraph experiment`: train a host pose estimator with and without a T-Graph branch on
//! finite synthetic data with unseen test templates (or a real rig file), print the
//! paper-style tables and the pre-registered verdict, write JSON and plots.
//!
//! A run is a pipeline, each step visited once: the configuration from the flags
//! (config.rs) → the jobs: rigs, data, variants, seeds and engines (setup.rs) → their results
//! (`Setup::train`) → the report: tables, verdict, JSON, plots (summary.rs). The two other
//! modes, `--oracle-only` and `--plateau`, are in modes.rs.
mod config;
mod modes;
mod setup;
mod summary;

use super::gpu::GpuOpts;
use std::path::PathBuf;
use std::time::Instant;

/// Seeds of the quick default and of `--full` (see docs/experiment.md for how they were sized).
pub const QUICK_SEEDS: usize = 3;
/// Seeds of `--full`.
pub const FULL_SEEDS: usize = 8;
/// Seeds of `--plateau` (pre-registered: seeds 0..15).
pub const PLATEAU_SEEDS: usize = 16;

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

/// `tgraph experiment`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let cfg = config::config(&args)?;
    // A plot name that is neither .svg nor .png fails now, not after the training.
    tgraph_lab::plot::PlotFormat::of(&args.plot)?;
    cfg.validate()?;
    if args.plateau {
        return modes::plateau(&args, &cfg);
    }
    if args.oracle_only {
        return modes::oracle(&args, &cfg);
    }
    let setup = setup::Setup::new(&args, cfg)?;
    setup.announce();
    let t_all = Instant::now();
    let runs = setup.train()?;
    summary::report(&args, &setup.cfg, &setup.rigs, &runs)?;
    eprintln!("total {:.1} s", t_all.elapsed().as_secs_f64());
    Ok(())
}
