//! The experiment's report: each training's log line, the tables and the verdict per rig,
//! the JSON and the plots.
use super::Args;
use anyhow::Context;
use std::path::Path;
use tgraph_lab::experiment::figures::{self, loss_path, paired_path, with_suffix};
use tgraph_lab::experiment::report;
use tgraph_lab::experiment::{ExperimentConfig, RigChoice, RigRun};

/// Prints and writes everything a run's results give.
pub(super) fn report(
    args: &Args,
    cfg: &ExperimentConfig,
    rigs: &[RigChoice],
    runs: &[RigRun],
) -> anyhow::Result<()> {
    for (rig, result) in rigs.iter().zip(runs) {
        log_trainings(cfg, rig, result);
        println!("{}", report::table(result));
        println!("{}", report::verdict_text(result));
        if let Some(out) = &args.json {
            let path = if rigs.len() > 1 { with_suffix(out, &rig.slug()) } else { out.clone() };
            report::write_json(&path, &report::json(result)?)
                .with_context(|| format!("writing {}", path.display()))?;
            eprintln!("wrote {}", path.display());
        }
    }
    write_plots(&args.plot, runs)
}

/// One line per training of a rig: its time, early-stopped step and losses (a variant
/// without a T-Graph head only at the first λ, where it ran).
fn log_trainings(cfg: &ExperimentConfig, rig: &RigChoice, result: &RigRun) {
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
                    match (s.tgraph_fit(), first.and_then(|p| p.l_tgraph), last.and_then(|p| p.l_tgraph)) {
                        (Some(f), Some(a), Some(b)) =>
                            format!(", L_T-Graph {a:.4} → {b:.4} ({f:.2} of the per-n constant's)"),
                        _ => String::new(),
                    }
                );
            }
        }
    }
}

/// The accuracy plot, the training curves beside it and, over several seeds, the paired
/// differences.
fn write_plots(plot: &Path, runs: &[RigRun]) -> anyhow::Result<()> {
    figures::accuracy_figure(runs).save(plot).with_context(|| format!("writing {}", plot.display()))?;
    let lp = loss_path(plot);
    figures::loss_figure(runs).save(&lp).with_context(|| format!("writing {}", lp.display()))?;
    let pp = paired_path(plot);
    if runs.iter().any(|r| r.runs().len() > 1) {
        figures::paired_figure(runs).save(&pp).with_context(|| format!("writing {}", pp.display()))?;
        eprintln!("wrote {}, {} and {}", plot.display(), lp.display(), pp.display());
    } else {
        eprintln!("wrote {} and {}", plot.display(), lp.display());
    }
    Ok(())
}
