//! The training batches of a seed: the same for every variant, drawn from the seed's own
//! stream per step. Its own module so that the trainer, the fit bar and the oracle all draw
//! them without depending on each other.
use super::config::ExperimentConfig;
use super::data::{Batch, Dataset};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tgraph::Result;

/// Seed of step `step`'s batch for model seed `seed` (SplitMix64 of both, so neighbouring
/// seeds and steps give unrelated streams).
pub fn batch_seed(seed: u64, step: u64) -> u64 {
    let mut z = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ step.wrapping_add(0x632b_e59b_d9b4_e019);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The training batch of step `step` for model seed `seed` (the same for every variant).
pub fn training_batch(data: &Dataset, cfg: &ExperimentConfig, seed: u64, step: usize) -> Result<Batch> {
    let t = &cfg.train;
    let mut rng = ChaCha8Rng::seed_from_u64(batch_seed(seed, step as u64));
    let n = rng.random_range(t.n_min..=t.n_max);
    data.train.batch(n, t.batch_size, cfg.scene.random_world, &mut rng)
}
