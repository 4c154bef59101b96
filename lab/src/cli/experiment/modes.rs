//! The experiment's other two modes: `--oracle-only` (the oracle ratios alone) and
//! `--plateau` (training curves over many seeds).
use super::super::gpu::progress;
use super::{config, Args, PLATEAU_SEEDS};
use anyhow::Context;
use std::time::Instant;
use tgraph_lab::experiment::report;
use tgraph_lab::experiment::{Dataset, ExperimentConfig, Progress, RigChoice};

/// `tgraph experiment --oracle-only`.
pub(super) fn oracle(args: &Args, cfg: &ExperimentConfig) -> anyhow::Result<()> {
    let rigs = config::rigs(args)?;
    let variants = config::variants(&args.variants, true)?;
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

/// `tgraph experiment --plateau`.
pub(super) fn plateau(args: &Args, cfg: &ExperimentConfig) -> anyhow::Result<()> {
    let seeds = args.seeds.unwrap_or(PLATEAU_SEEDS);
    anyhow::ensure!(seeds >= 1, "--seeds must be at least 1");
    let rig: RigChoice = match &args.rig {
        Some(r) => r.parse()?,
        None => RigChoice::Orbit,
    };
    // The default variant list is the experiment's; the plateau compares none and relative-t.
    let given = args.variants.join(",") != "none,pair-t,relative-t";
    let names = if given { args.variants.clone() } else { vec!["none".into(), "relative-t".into()] };
    let variants = config::variants(&names, false)?;
    anyhow::ensure!(
        (1..=2).contains(&variants.len()),
        "--plateau compares two variants (default none,relative-t), got {}",
        variants.len()
    );
    let data = Dataset::with_views(&rig, &cfg.scene, &cfg.observe, &cfg.data, cfg.train.n_max)
        .with_context(|| format!("setting up rig {rig}"))?;
    let engines = config::engines(args)?;
    let jobs = engines.len();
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
