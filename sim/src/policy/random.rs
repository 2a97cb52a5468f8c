//! The weak baseline: uniform over the three actions.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::policy::decide::Policy;
use crate::{Action, Env};

/// Picks each aircraft's action uniformly at random.
#[derive(Debug, Clone)]
pub struct RandomPolicy {
    rng: ChaCha8Rng,
}

impl RandomPolicy {
    /// A random policy seeded with `seed` (reseeded by every [`Policy::reset`]).
    pub fn new(seed: u64) -> Self {
        Self {
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }
}

impl Policy for RandomPolicy {
    fn name(&self) -> &str {
        "random"
    }

    fn reset(&mut self, seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
    }

    fn act(&mut self, _env: &Env, ids: &[usize], out: &mut [Action]) {
        for o in out.iter_mut().take(ids.len()) {
            *o = Action::ALL[self.rng.random_range(0..3)];
        }
    }
}
