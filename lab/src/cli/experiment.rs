//! `tgraph experiment`: train the baseline with and without a T-Graph branch on seeded
//! synthetic rigs (or a real rig file), print the paper-style tables, write JSON and plots.
use super::gpu::{progress, GpuOpts};
use anyhow::Context;
use std::path::{Path, PathBuf};
use std::time::Instant;
use tgraph_lab::experiment::report::{self, loss_path, with_suffix};
use tgraph_lab::experiment::{
    run_rig, ExperimentConfig, Progress, RigChoice, RigRun, SceneSource, TrainConfig, Variant,
};

#[derive(clap::Args)]
pub struct Args {
    /// `orbit` (CO3D-like), `facade` (IMC-like) or a rig file (COLMAP images.txt, NeRF
    /// transforms.json, TUM, KITTI) [default: both orbit and facade].
    #[arg(long)]
    pub rig: Option<String>,
    /// Comma-separated variants to train.
    #[arg(long, value_delimiter = ',', default_value = "none,pair-t,relative-t")]
    pub variants: Vec<String>,
    /// Training steps per variant and seed [quick: 800, full: 3000].
    #[arg(long)]
    pub steps: Option<usize>,
    /// Seeds per variant [quick: 1, full: 3].
    #[arg(long)]
    pub seeds: Option<usize>,
    /// The quick default (this is what runs without --full).
    #[arg(long, conflicts_with = "full")]
    pub quick: bool,
    /// The longer run: 3000 steps, 3 seeds, 200 held-out sequences per n.
    #[arg(long)]
    pub full: bool,
    /// Write the results as JSON; with both synthetic rigs, one file per rig with the rig
    /// name inserted (OUT-orbit.json, OUT-facade.json).
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Accuracy-vs-n plot (PNG); the loss curves go next to it as OUT-loss.png.
    #[arg(long, default_value = "tgraph-experiment.png")]
    pub plot: PathBuf,
    /// Sequences per batch.
    #[arg(long)]
    pub batch_size: Option<usize>,
    /// Held-out sequences per n.
    #[arg(long)]
    pub eval_sequences: Option<usize>,
    /// λ of L_full = L_ori + λ·L_T-Graph.
    #[arg(long)]
    pub lambda: Option<f64>,
    /// AdamW learning rate.
    #[arg(long)]
    pub lr: Option<f64>,
    /// Landmarks per scene (the input has 3 numbers per landmark).
    #[arg(long)]
    pub landmarks: Option<usize>,
    /// σ of the image-coordinate noise (normalised units; 0.01 ≈ 3 px at 640 px).
    #[arg(long)]
    pub pixel_noise: Option<f64>,
    /// Probability that a visible landmark is dropped.
    #[arg(long)]
    pub dropout: Option<f64>,
    #[command(flatten)]
    pub gpu: GpuOpts,
}

fn config(args: &Args) -> ExperimentConfig {
    let mut c = ExperimentConfig::quick();
    if args.full {
        c.train = TrainConfig::full();
    }
    let t = &mut c.train;
    if let Some(s) = args.steps {
        t.steps = s;
    }
    if let Some(b) = args.batch_size {
        t.batch_size = b;
    }
    if let Some(e) = args.eval_sequences {
        t.eval_sequences = e;
    }
    if let Some(l) = args.lambda {
        t.lambda = l;
    }
    if let Some(lr) = args.lr {
        t.lr = lr;
    }
    if let Some(m) = args.landmarks {
        c.scene.landmarks = m;
    }
    if let Some(p) = args.pixel_noise {
        c.observe.pixel_noise = p;
    }
    if let Some(d) = args.dropout {
        c.observe.dropout = d;
    }
    c
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let cfg = config(&args);
    cfg.validate()?;
    let seeds = args.seeds.unwrap_or(if args.full { 3 } else { 1 });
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
    // Rig files are read before the adapter starts, so a bad path fails at once.
    let sources = rigs
        .iter()
        .map(|rig| SceneSource::new(rig, &cfg.scene).with_context(|| format!("setting up rig {rig}")))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let engine = args.gpu.engine()?;
    let m = cfg.model();
    eprintln!(
        "experiment on {}: rigs {}, variants {}, {} step(s) × {} seed(s), batch {}, n = {}..={}",
        engine.adapter().label(),
        rigs.iter().map(|r| r.name()).collect::<Vec<_>>().join(", "),
        variants.iter().map(|v| v.as_str()).collect::<Vec<_>>().join(", "),
        cfg.train.steps,
        seeds,
        cfg.train.batch_size,
        cfg.train.n_min,
        cfg.train.n_max
    );
    eprintln!(
        "model: encoder {} → {} → {}, pose head {} → {} → {} → 9 + 3 ({} parameters); T-Graph head H1 = {}, H2 = {}",
        m.input_dim,
        m.encoder_hidden,
        m.feature_dim,
        2 * m.feature_dim,
        m.pose_hidden,
        m.pose_hidden,
        m.num_params(),
        cfg.train.tgraph_hidden.0,
        cfg.train.tgraph_hidden.1
    );
    let t_all = Instant::now();
    let mut runs: Vec<RigRun> = Vec::new();
    for (rig, source) in rigs.iter().zip(&sources) {
        let bar = std::cell::RefCell::new(None::<indicatif::ProgressBar>);
        let mut on_start = |v: Variant, seed: u64| {
            if let Some(b) = bar.borrow_mut().take() {
                b.finish_and_clear();
            }
            let b = progress(cfg.train.steps as u64, &format!("{} {} s{seed}", rig.slug(), v));
            *bar.borrow_mut() = Some(b);
        };
        let mut on_step = |p: Progress| {
            let Progress::Step { step, .. } = p;
            if let Some(b) = bar.borrow().as_ref() {
                b.set_position(step as u64);
            }
        };
        let result = run_rig(&engine, source, &cfg, &variants, seeds, &mut on_start, &mut on_step);
        if let Some(b) = bar.borrow_mut().take() {
            b.finish_and_clear();
        }
        let result = result.with_context(|| format!("running the experiment on {rig}"))?;
        for (v, seed_runs) in &result.runs {
            for s in seed_runs {
                let (first, last) = (s.losses.first(), s.losses.last());
                eprintln!(
                    "{} {v} seed {}: {} steps in {:.1} s, L_ori {:.4} → {:.4}{}",
                    rig.slug(),
                    s.seed,
                    cfg.train.steps,
                    s.train_seconds,
                    first.map(|p| p.l_ori).unwrap_or(f32::NAN),
                    last.map(|p| p.l_ori).unwrap_or(f32::NAN),
                    match (first.and_then(|p| p.l_tgraph), last.and_then(|p| p.l_tgraph)) {
                        (Some(a), Some(b)) => format!(", L_T-Graph {a:.4} → {b:.4}"),
                        _ => String::new(),
                    }
                );
            }
        }
        println!("{}", report::table(&result));
        if let Some(out) = &args.json {
            let path = if rigs.len() > 1 { with_suffix(out, &rig.slug()) } else { out.clone() };
            report::write_json(&path, &report::json(&result)?)
                .with_context(|| format!("writing {}", path.display()))?;
            eprintln!("wrote {}", path.display());
        }
        runs.push(result);
    }
    write_plots(&args.plot, &runs)?;
    eprintln!("total {:.1} s", t_all.elapsed().as_secs_f64());
    Ok(())
}

fn write_plots(plot: &Path, runs: &[RigRun]) -> anyhow::Result<()> {
    report::accuracy_figure(runs).save_png(plot).with_context(|| format!("writing {}", plot.display()))?;
    let lp = loss_path(plot);
    report::loss_figure(runs).save_png(&lp).with_context(|| format!("writing {}", lp.display()))?;
    eprintln!("wrote {} and {}", plot.display(), lp.display());
    Ok(())
}
