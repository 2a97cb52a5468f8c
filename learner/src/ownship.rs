//! The ownship check of a private `Act` episode (docs/privacy.md#what-a-ticket-lets-an-actor-ask):
//! each step's ownship rows must continue the aircraft this learner has been deciding for,
//! as the dynamics allow, so that an actor cannot ask about made-up states.
//!
//! Every row names its aircraft (its id within the episode). For an aircraft seen at the
//! episode's previous `Act` step, its speed feature `v` may change by at most the ticket's
//! `max_speed_change` (a_f · Δt over the speed scale), and only in the direction of the
//! command in force over that step: the one this learner decided `d` steps earlier under a
//! command delay of `d` steps (hold before the aircraft's first `d` decisions), since the
//! simulator flies it exactly (docs/scenario.md#dynamics):
//!
//! ```text
//! accelerate:  −ε ≤ Δv ≤ max_speed_change + ε      (0 once at v_max)
//! hold:        |Δv| ≤ ε
//! decelerate:  −max_speed_change − ε ≤ Δv ≤ ε      (0 once at v_min)
//! ```
//!
//! with ε covering the features' f32 rounding. An aircraft that left (arrived or was lost)
//! does not come back, and an episode holds at most its fleet's aircraft. Steps with none of
//! the fleet's aircraft are never sent, so an aircraft at two consecutive `Act` steps flew
//! the decision steps in between without a gap.

use std::collections::{HashMap, VecDeque};

use skysep_sim::model::FEATURES;

/// Index of the speed among the ownship features (docs/scenario.md#observation).
const SPEED: usize = 1;
/// Slack for the features' f32 rounding (speed features are about 1; a ULP is ~1e-7).
const EPS: f32 = 1e-5;
/// The hold action's number.
const HOLD: u32 = 1;

/// What a ticket allows the ownship rows of one episode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OwnshipBounds {
    /// Largest speed-feature change over one decision step (> 0).
    pub max_speed_change: f32,
    /// Decision steps between a command and its effect.
    pub command_delay: u32,
    /// Aircraft one episode may have (its fleet's).
    pub max_aircraft: usize,
}

/// One aircraft as the learner last saw and decided it.
#[derive(Debug, Clone)]
struct Track {
    /// The `Act` step it was last in.
    last_step: u32,
    /// Its speed feature then.
    speed: f32,
    /// Its last `command_delay + 1` decisions, oldest first (fewer when it is younger).
    decided: VecDeque<u32>,
}

/// The aircraft of one open episode.
#[derive(Debug, Clone)]
pub struct Ownships {
    bounds: OwnshipBounds,
    tracks: HashMap<u32, Track>,
}

impl Ownships {
    /// An episode with no aircraft seen yet.
    pub fn new(bounds: OwnshipBounds) -> Self {
        Self {
            bounds,
            tracks: HashMap::new(),
        }
    }

    /// The command in force over the step after `t`'s last decision.
    fn in_force(&self, t: &Track) -> u32 {
        let d = self.bounds.command_delay as usize;
        // `decided` holds at most d + 1 decisions; the one d steps before the newest flies.
        if t.decided.len() > d {
            t.decided[t.decided.len() - 1 - d]
        } else {
            HOLD
        }
    }

    /// Checks step `step`'s rows (`aircraft[i]` flies the row `own[i*F..(i+1)*F]`) against
    /// what this learner saw and decided before; the reason when they cannot be.
    pub fn check(&self, step: u32, aircraft: &[u32], own: &[f32]) -> Result<(), String> {
        if aircraft.len() * FEATURES != own.len() {
            return Err(format!(
                "step.aircraft: {} ids for {} rows",
                aircraft.len(),
                own.len() / FEATURES
            ));
        }
        if let Some(w) = aircraft.windows(2).find(|w| w[0] >= w[1]) {
            return Err(format!(
                "step.aircraft: ids must be strictly ascending ({} then {})",
                w[0], w[1]
            ));
        }
        let new = aircraft
            .iter()
            .filter(|a| !self.tracks.contains_key(a))
            .count();
        if self.tracks.len() + new > self.bounds.max_aircraft {
            return Err(format!(
                "step.aircraft: {} aircraft in this episode; its ticket allows {} (its fleet's)",
                self.tracks.len() + new,
                self.bounds.max_aircraft
            ));
        }
        for (i, id) in aircraft.iter().enumerate() {
            let Some(t) = self.tracks.get(id) else {
                continue;
            };
            if t.last_step + 1 != step {
                return Err(format!(
                    "step.aircraft: aircraft {id} left at step {} and cannot come back at step {step}",
                    t.last_step
                ));
            }
            let v = own[i * FEATURES + SPEED];
            let dv = v - t.speed;
            let m = self.bounds.max_speed_change;
            let (lo, hi) = match self.in_force(t) {
                0 => (-m - EPS, EPS),
                2 => (-EPS, m + EPS),
                _ => (-EPS, EPS),
            };
            if !(lo..=hi).contains(&dv) {
                return Err(format!(
                    "step.own: aircraft {id}'s speed went {} -> {v} under action {} in force; the dynamics allow a change in [{lo}, {hi}]",
                    t.speed,
                    self.in_force(t)
                ));
            }
        }
        Ok(())
    }

    /// Records step `step`'s rows (already checked) and the actions decided for them.
    pub fn record(&mut self, step: u32, aircraft: &[u32], own: &[f32], actions: &[u32]) {
        let keep = self.bounds.command_delay as usize + 1;
        for (i, (&id, &a)) in aircraft.iter().zip(actions).enumerate() {
            let t = self.tracks.entry(id).or_insert_with(|| Track {
                last_step: step,
                speed: 0.0,
                decided: VecDeque::with_capacity(keep),
            });
            t.last_step = step;
            t.speed = own.get(i * FEATURES + SPEED).copied().unwrap_or(0.0);
            if t.decided.len() == keep {
                t.decided.pop_front();
            }
            t.decided.push_back(a);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const M: f32 = 0.114; // X: 1.71 m/s² · 3 s / 44.88 m/s

    fn bounds(command_delay: u32) -> OwnshipBounds {
        OwnshipBounds {
            max_speed_change: M,
            command_delay,
            max_aircraft: 3,
        }
    }

    fn rows(speeds: &[f32]) -> Vec<f32> {
        speeds.iter().flat_map(|&v| [0.5, v, 0.0, 0.0]).collect()
    }

    #[test]
    fn speeds_that_follow_the_decided_commands_pass_and_others_are_refused() {
        let mut o = Ownships::new(bounds(0));
        o.check(0, &[0, 1], &rows(&[0.5, 0.5])).unwrap();
        o.record(0, &[0, 1], &rows(&[0.5, 0.5]), &[2, 0]);
        // 0 accelerated by at most M, 1 decelerated; 2 is new.
        o.check(1, &[0, 1, 2], &rows(&[0.5 + M, 0.5 - M / 2.0, 0.9]))
            .unwrap();
        for (bad, why) in [
            (rows(&[0.5 + 1.5 * M, 0.5 - M, 0.9]), "faster than a_f"),
            (rows(&[0.5 - M, 0.5 - M, 0.9]), "slower under accelerate"),
            (rows(&[0.5 + M, 0.5 + M, 0.9]), "faster under decelerate"),
        ] {
            let e = o.check(1, &[0, 1, 2], &bad).unwrap_err();
            assert!(e.contains("speed went"), "{why}: {e}");
        }
        o.record(1, &[0, 1, 2], &rows(&[0.5 + M, 0.5 - M, 0.9]), &[1, 1, 1]);
        // Hold: no change (0 is gone: it arrived).
        assert!(o.check(2, &[1, 2], &rows(&[0.5 - M, 0.9])).is_ok());
        assert!(o.check(2, &[1, 2], &rows(&[0.5 - M, 0.9 + M])).is_err());
    }

    #[test]
    fn an_aircraft_that_left_cannot_come_back_and_ids_are_ascending_and_bounded() {
        let mut o = Ownships::new(bounds(0));
        o.record(0, &[0, 1], &rows(&[0.5, 0.5]), &[1, 1]);
        o.record(1, &[1], &rows(&[0.5]), &[1]);
        let e = o.check(2, &[0, 1], &rows(&[0.5, 0.5])).unwrap_err();
        assert!(e.contains("aircraft 0 left at step 0"), "{e}");
        let e = o.check(2, &[2, 1], &rows(&[0.5, 0.5])).unwrap_err();
        assert!(e.contains("strictly ascending"), "{e}");
        let e = o.check(2, &[1, 1], &rows(&[0.5, 0.5])).unwrap_err();
        assert!(e.contains("strictly ascending"), "{e}");
        let e = o.check(2, &[1, 2, 3], &rows(&[0.5, 0.5, 0.5])).unwrap_err();
        assert!(e.contains("4 aircraft in this episode"), "{e}");
        let e = o.check(2, &[1], &rows(&[0.5, 0.5])).unwrap_err();
        assert!(e.contains("1 ids for 2 rows"), "{e}");
        assert!(o.check(2, &[1, 2], &rows(&[0.5, 0.1])).is_ok());
    }

    #[test]
    fn under_a_command_delay_the_command_decided_that_many_steps_earlier_flies() {
        let mut o = Ownships::new(bounds(2));
        // Decided: accelerate, decelerate, hold, ...; in force from step k to k + 1: hold,
        // hold, accelerate, decelerate, hold.
        let mut v = 0.5;
        for (step, (a, dv)) in [(2, 0.0), (0, 0.0), (1, 0.0), (1, M), (1, -M), (1, 0.0)]
            .into_iter()
            .enumerate()
        {
            v += dv;
            let r = rows(&[v]);
            o.check(step as u32, &[7], &r)
                .unwrap_or_else(|e| panic!("step {step}: {e}"));
            o.record(step as u32, &[7], &r, &[a]);
        }
        // What decision 2 steps back would refuse: a change under the hold decided then.
        assert!(o.check(6, &[7], &rows(&[v + M])).is_err());
    }

    proptest! {
        /// Any speeds the dynamics can produce under the decided commands pass.
        #[test]
        fn every_speed_sequence_the_dynamics_allow_passes(
            delay in 0u32..3,
            actions in proptest::collection::vec(0u32..3, 1..40),
            fractions in proptest::collection::vec(0.0f32..=1.0, 40),
        ) {
            let mut o = Ownships::new(bounds(delay));
            let mut v: f32 = 0.5;
            let mut decided: Vec<u32> = Vec::new();
            for (step, &a) in actions.iter().enumerate() {
                if step > 0 {
                    let k = step as i64 - 1 - i64::from(delay);
                    let force = if k >= 0 { decided[k as usize] } else { 1 };
                    // Saturation: some fraction of the full change.
                    let dv = M * fractions[step];
                    v = match force { 0 => v - dv, 2 => v + dv, _ => v };
                }
                let r = rows(&[v]);
                prop_assert!(o.check(step as u32, &[0], &r).is_ok());
                o.record(step as u32, &[0], &r, &[a]);
                decided.push(a);
            }
        }
    }
}
