//! The page's training run: a small pair-t head (D = 32, hidden 64 / 32) learns the pairwise
//! translations of random camera rigs from features that encode each camera's centre and
//! axis through a fixed random projection; a fresh batch every step, the loss reported after
//! each one.
use glam::DVec3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tgraph::geometry::{build_targets, Pose, TargetOptions};
use tgraph::{BatchLayout, Engine, Error, Features, HeadConfig, Repr, Result, StepOptions, TGraphHead};

const D: usize = 32;
/// What the features encode per camera: its centre and its viewing axis.
const OBS: usize = 6;

/// A batch of `b` rigs of `n` cameras looking at the origin, and each camera's features.
fn batch(
    rng: &mut ChaCha8Rng,
    projection: &[f32],
    b: usize,
    n: usize,
) -> Result<(BatchLayout, Vec<Pose>, Vec<f32>)> {
    let mut poses = Vec::with_capacity(b * n);
    let mut features = Vec::with_capacity(b * n * D);
    for _ in 0..b * n {
        let dir =
            DVec3::new(rng.random_range(-1.0..1.0), rng.random_range(-0.5..0.5), rng.random_range(-1.0..1.0));
        let eye = dir.normalize_or(DVec3::X) * rng.random_range(2.0..4.0);
        let pose = Pose::look_at(eye, DVec3::ZERO, DVec3::Y).unwrap_or(Pose::IDENTITY);
        let (c, a) = (pose.center() / 4.0, pose.axis());
        let obs = [c.x, c.y, c.z, a.x, a.y, a.z];
        for j in 0..D {
            features.push((0..OBS).map(|k| projection[j * OBS + k] * obs[k] as f32).sum());
        }
        poses.push(pose);
    }
    Ok((BatchLayout::uniform(b, n)?, poses, features))
}

/// Trains for `steps` steps, calling `on_step(step, loss)` after each; returns the losses.
pub async fn run(engine: &Engine, steps: usize, on_step: &dyn Fn(usize, f32)) -> Result<Vec<f32>> {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let projection: Vec<f32> = (0..D * OBS).map(|_| rng.random_range(-1.0..1.0)).collect();
    let mut head = TGraphHead::new(engine, HeadConfig::new(D, 64, 32, Repr::PairT))?;
    let opts = StepOptions { read_loss: true, ..Default::default() };
    let mut losses = Vec::with_capacity(steps);
    for step in 0..steps {
        let (layout, poses, features) = batch(&mut rng, &projection, 8, 2 + step % 5)?;
        let t = build_targets(&poses, &layout, Repr::PairT, &TargetOptions::default())?;
        let out = head.step_async(&layout, Features::Host(&features), &t.targets, &t.mask, &opts).await?;
        let loss = out.loss.ok_or_else(|| Error::Readback("the step's loss was not read".into()))?;
        on_step(step, loss);
        losses.push(loss);
    }
    Ok(losses)
}
