//! Shared by the learner's integration tests.

use rand::{Rng, SeedableRng};
use skysep_learner::{Batch, PpoConfig, Step};

/// A batch of `flights` random flights of `len` steps each (drawn from the range) with up to
/// `max_intruders - 1` intruders per step.
pub fn random_batch(
    seed: u64,
    flights: usize,
    len: std::ops::Range<usize>,
    max_intruders: usize,
) -> Batch {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let flights: Vec<Vec<Step>> = (0..flights)
        .map(|_| {
            (0..rng.random_range(len.clone()))
                .map(|_| Step {
                    own: std::array::from_fn(|_| rng.random_range(-1.0..1.0)),
                    intr: (0..rng.random_range(0..max_intruders))
                        .map(|_| std::array::from_fn(|_| rng.random_range(-1.0..1.0)))
                        .collect(),
                    action: rng.random_range(0..3),
                    logp: -(3f32.ln()),
                    value: rng.random_range(-0.1..0.1),
                    reward: rng.random_range(-0.1..0.0),
                })
                .collect()
        })
        .collect();
    Batch::from_trajectories(&flights, &PpoConfig::default())
}
