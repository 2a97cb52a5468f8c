//! What a learner writes to TensorBoard after each update (docs/observability.md#tensorboard):
//! the lag of each episode it takes and the return its fleet's aircraft got in it, and the
//! losses and diagnostics of the update an episode completes, at step = the version after it.

use skysep_sim::trajectory::Transitions;

use crate::ppo::UpdateStats;

/// The scalars of one episode a learner took: its transitions `steps`, flown by a version
/// `lag` behind.
pub fn episode_scalars(lag: u64, steps: &Transitions) -> Vec<(&'static str, f64)> {
    let flights = steps.flight.last().map_or(0, |&f| f + 1);
    let reward: f64 = steps.reward.iter().map(|&r| f64::from(r)).sum();
    let mut v = vec![
        ("train/policy_lag", lag as f64),
        ("train/transitions", steps.len() as f64),
    ];
    if flights > 0 {
        v.push(("train/return_per_aircraft", reward / f64::from(flights)));
    }
    v
}

/// The scalars of the update an episode completed (its batch's).
pub fn update_scalars(stats: &UpdateStats) -> Vec<(&'static str, f64)> {
    let mut v = vec![
        ("train/policy_loss", stats.policy_loss),
        ("train/value_loss", stats.value_loss),
        ("train/entropy", stats.entropy),
        ("train/approx_kl", stats.approx_kl),
        ("train/clip_frac", stats.clip_frac),
        ("train/update_ms", stats.ms),
        ("train/minibatches", stats.minibatches as f64),
        ("train/skipped", f64::from(u8::from(stats.skipped))),
    ];
    if stats.ms > 0.0 {
        v.push((
            "train/transitions_per_s",
            stats.samples as f64 / (stats.ms / 1000.0),
        ));
    }
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_return_per_aircraft_is_the_reward_sum_over_flights() {
        let mut t = Transitions::default();
        let own = [0.0f32; skysep_sim::model::FEATURES];
        for (flight, r) in [(0, 1.0), (0, 2.0), (1, -1.0)] {
            t.push(flight, &own, &[], 1, -1.0, 0.0, r);
        }
        let stats = UpdateStats {
            samples: 3,
            ms: 10.0,
            ..UpdateStats::default()
        };
        let mut v = episode_scalars(2, &t);
        assert_eq!(v.len(), 3);
        v.extend(update_scalars(&stats));
        let get = |k: &str| v.iter().find(|(t, _)| *t == k).map(|(_, x)| *x);
        assert_eq!(get("train/return_per_aircraft"), Some(1.0));
        assert_eq!(get("train/policy_lag"), Some(2.0));
        assert_eq!(get("train/transitions_per_s"), Some(300.0));
    }
}
