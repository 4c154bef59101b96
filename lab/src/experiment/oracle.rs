//! The oracle ceiling of protocol amendment 1 (item 2 of docs/experiment.md): features that
//! hold all a cross-view host could know, and the T-Graph head trained alone on them.
//!
//! Per camera, in its sequence's normalised frame (RelPose++'s, `super::frame`; camera 0 at
//! the identity): its rotation relative to camera 0 (9 numbers, row-major), its translation
//! (3), the sequence's T-Graph target normaliser in that frame (1: the largest norm of the
//! representation's valid rows, `Targets::scale`) and a one-hot of n (7, n = 2..8), then
//! zeros up to the feature width. They enter the tape as inputs without gradient (detached).
use super::batches::{batch_seed, training_batch};
use super::config::ExperimentConfig;
use super::data::{Batch, Dataset};
use super::fit::{fit_ratio, ConstantCache};
use super::frame::NormFrame;
use super::scene::MAX_VIEWS;
use tgraph::geometry::pose::Pose;
use tgraph::geometry::targets::{build_targets, TargetOptions};
use tgraph::gpu::Engine;
use tgraph::Repr;
use tgraph::Tape;
use tgraph::{BatchLayout, Error, Result, Tensor};
use tgraph::{HeadConfig, TGraphHead};

/// Numbers of the oracle features before the zero padding (defined beside the config check
/// that needs it, so that config does not depend on the oracle).
pub use super::config::ORACLE_FEATURES;

/// The oracle features of a batch, `[N, width]` row-major, for the targets of `repr`.
pub fn oracle_features(batch: &Batch, repr: Repr, width: usize) -> Result<Vec<f32>> {
    if width < ORACLE_FEATURES {
        return Err(Error::InvalidInput(format!(
            "the oracle features need a feature width of at least {ORACLE_FEATURES}, got {width}"
        )));
    }
    let layout = &batch.layout;
    let mut out = vec![0.0f32; layout.num_cameras() * width];
    for s in 0..layout.num_sequences() {
        let range = layout.cameras(s);
        let cams = &batch.poses[range.clone()];
        let n = cams.len();
        if !(2..=MAX_VIEWS).contains(&n) {
            return Err(Error::InvalidInput(format!("oracle features for n = {n} (2..={MAX_VIEWS})")));
        }
        let frame = NormFrame::of(cams)?;
        let local: Vec<Pose> = cams.iter().map(|p| frame.apply(p)).collect();
        let scale =
            build_targets(&local, &BatchLayout::uniform(1, n)?, repr, &TargetOptions::default())?.scale[0];
        for (j, p) in local.iter().enumerate() {
            let row = &mut out[(range.start + j) * width..(range.start + j + 1) * width];
            for r in 0..3 {
                for c in 0..3 {
                    row[3 * r + c] = p.r.col(c)[r] as f32;
                }
            }
            row[9..12].copy_from_slice(&p.t.to_array().map(|v| v as f32));
            row[12] = scale as f32;
            row[13 + (n - 2)] = 1.0;
        }
    }
    Ok(out)
}

/// Trains the T-Graph head of `repr` alone on the oracle features (seed `seed`'s batches and
/// initial head weights, the run's schedule, loss weight 1, no host) and returns its fit
/// ratio against the per-n constant of the same batches.
pub fn oracle_ratio(
    engine: &Engine,
    data: &Dataset,
    cfg: &ExperimentConfig,
    repr: Repr,
    seed: u64,
    constants: &ConstantCache,
) -> Result<f64> {
    let t = &cfg.train;
    let d = cfg.feature_dim();
    let mut hc = HeadConfig::new(d, t.tgraph_hidden.0, t.tgraph_hidden.1, repr);
    hc.loss_weight = 1.0;
    hc.adamw = t.adamw(0);
    hc.seed = batch_seed(seed, u64::MAX - 1);
    let reduction = hc.reduction;
    let mut head = TGraphHead::with_options(engine, hc, cfg.head_options)?;
    let constant = constants.get(data, cfg, seed, repr, reduction)?;
    let mut points = Vec::new();
    for step in 0..t.steps {
        let batch = training_batch(data, cfg, seed, step)?;
        let tg = build_targets(&batch.poses, &batch.layout, repr, &TargetOptions::default())?;
        let feats = oracle_features(&batch, repr, d)?;
        let mut cmds = engine.commands("oracle step");
        let mut tape = Tape::new(engine);
        let x = tape.input(Tensor::from_host(engine, &feats, batch.layout.num_cameras(), d)?, false);
        head.set_adamw(t.adamw(step));
        let loss = head.record_loss(&mut tape, &mut cmds, x, &batch.layout, &tg.targets, &tg.mask)?;
        tape.backward(&mut cmds)?;
        head.update(&mut cmds)?;
        let read = step % t.log_every == 0 || step + 1 == t.steps;
        let id = if read { Some(tape.value(loss).readback(&mut cmds)?) } else { None };
        let done = cmds.submit()?;
        if let Some(id) = id {
            let l = done.read_f32(id)?.first().copied().unwrap_or(f32::NAN) as f64;
            points.push((l, constant.loss(&batch.layout, reduction, &tg.targets, &tg.mask)));
        }
    }
    fit_ratio(&points).ok_or_else(|| Error::InvalidInput("the oracle run logged no loss".into()))
}
