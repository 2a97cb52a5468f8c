//! Shared by the learner's integration tests.

use rand::{Rng, SeedableRng};
use skysep_learner::{Batch, PpoConfig};
use skysep_sim::model::FEATURES;
use skysep_sim::trajectory::Transitions;

/// A batch of `flights` random flights of `len` steps each (drawn from the range) with up to
/// `max_intruders - 1` intruders per step.
pub fn random_batch(
    seed: u64,
    flights: usize,
    len: std::ops::Range<usize>,
    max_intruders: usize,
) -> Batch {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut t = Transitions::default();
    for f in 0..flights as u32 {
        for _ in 0..rng.random_range(len.clone()) {
            let own: [f32; FEATURES] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
            let intr: Vec<[f32; FEATURES]> = (0..rng.random_range(0..max_intruders))
                .map(|_| std::array::from_fn(|_| rng.random_range(-1.0..1.0)))
                .collect();
            let action = rng.random_range(0..3);
            let value = rng.random_range(-0.1..0.1);
            let reward = rng.random_range(-0.1..0.0);
            t.push(f, &own, &intr, action, -(3f32.ln()), value, reward);
        }
    }
    Batch::new(t, &PpoConfig::default())
}
