//! What every fleet policy does: decide for all its active aircraft at once.

use crate::{Action, Env};

/// A fleet's policy, shared by all its aircraft and asked for all of them in one batch.
pub trait Policy: Send {
    /// Short name, e.g. `rule-based`.
    fn name(&self) -> &str;

    /// Prepares for a new episode; stochastic policies reseed from `seed`.
    fn reset(&mut self, seed: u64);

    /// Chooses `out[k]` for aircraft `ids[k]` from the current state of `env`.
    fn act(&mut self, env: &Env, ids: &[usize], out: &mut [Action]);

    /// For learnable policies: log π(action) and V(s) of each aircraft of the last
    /// [`Policy::act`] call, which training needs; `None` for fixed policies.
    fn learning_outputs(&self) -> Option<(&[f32], &[f32])> {
        None
    }

    /// Why this policy could not decide (a remote policy whose learner went away), once it
    /// could not: the runner stops the episode there and its caller discards it. Local
    /// policies never fail.
    fn failure(&self) -> Option<String> {
        None
    }
}
