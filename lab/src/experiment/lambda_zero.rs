//! The λ = 0 check: a T-Graph variant with λ = 0 must train the host bitwise as `none`.
use super::config::{ExperimentConfig, Variant};
use super::data::Dataset;
use super::eval::EvalSets;
use super::seed_run::run_one;
use super::trainer::Progress;
use tgraph::gpu::Engine;
use tgraph::Result;

/// Steps of the λ = 0 bitwise check.
pub const LAMBDA_ZERO_STEPS: usize = 20;

/// `pair-t` and `relative-t` with λ = 0 against `none` over [`LAMBDA_ZERO_STEPS`] steps,
/// seed 0: the host parameters and the test accuracies must agree bitwise.
pub fn lambda_zero_check(
    engine: &Engine,
    data: &Dataset,
    cfg: &ExperimentConfig,
    sets: &EvalSets,
) -> Result<bool> {
    let mut short = cfg.clone();
    short.train.steps = LAMBDA_ZERO_STEPS.min(cfg.train.steps);
    short.train.evals = 1;
    let mut quiet = |_: Progress| {};
    let constants = super::fit::ConstantCache::default();
    let (a, ta) = run_one(engine, data, &short, sets, Variant::None, 0.0, 0, &constants, &mut quiet)?;
    let pa = ta.host.flat_values()?;
    for v in [Variant::PairT, Variant::RelativeT] {
        let (b, tb) = run_one(engine, data, &short, sets, v, 0.0, 0, &constants, &mut quiet)?;
        let pb = tb.host.flat_values()?;
        let same_params = pa.len() == pb.len()
            && pa.iter().zip(&pb).all(|(x, y)| x.to_bits() == y.to_bits() || (*x == 0.0 && *y == 0.0));
        let same_metrics = a.metrics.iter().zip(&b.metrics).all(|((n, x), (m, y))| {
            n == m
                && x.rotation_acc.to_bits() == y.rotation_acc.to_bits()
                && x.camera_center_acc.to_bits() == y.camera_center_acc.to_bits()
                && x.translation_acc.to_bits() == y.translation_acc.to_bits()
        });
        if !(same_params && same_metrics) {
            return Ok(false);
        }
    }
    Ok(true)
}
