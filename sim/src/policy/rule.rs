//! The strong fixed baseline: gap keeping in the style of Chen et al. 2024, with the paper's
//! three enhancements.
//!
//! Chen's rule accelerates when every aircraft ahead within range is beyond a speed-up
//! distance and decelerates when one ahead is closer. Here that distance is a desired gap
//! and the rule steers speed towards `v_intruder + (gap − desired)/τ` (bang-bang with a
//! half-step deadband), so a chain of aircraft spawned 100 m apart opens up from its head
//! instead of braking into the next spawn. "Ahead" is the simulator's front-intruder
//! relation, which (1) covers merging and crossing routes, not only the same route, and (2)
//! compares the ownship's and the intruder's distances to the next bottleneck (who gets
//! there first): the gap is that difference. (3) The nearest follower sets a floor on the
//! target speed (do not brake into it) unless the way ahead is critical. Speeds stay inside
//! the reward's speed-penalty margins.
//! The thresholds were tuned on the Frisco scenario (docs/scenario.md).

use serde::{Deserialize, Serialize};

use crate::policy::decide::Policy;
use crate::{Action, Env};

/// Thresholds of the rule-based policy.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RuleParams {
    /// Gap to keep to every front intruder, metres (the speed-up/slow-down distance).
    pub desired_gap_m: f64,
    /// Gap errors are closed over about this time, seconds.
    pub time_constant_s: f64,
    /// Below this gap to a front intruder that is not pulling away, brake whatever is
    /// behind, metres.
    pub critical_gap_m: f64,
    /// A follower closer than this sets a floor on the target speed, metres.
    pub follower_gap_m: f64,
    /// No braking within this distance of the route origin, where the route's next aircraft
    /// may spawn (d = v₀ × spawn interval behind), metres.
    pub origin_guard_m: f64,
}

impl Default for RuleParams {
    fn default() -> Self {
        Self {
            desired_gap_m: 650.0,
            time_constant_s: 15.0,
            critical_gap_m: 150.0,
            follower_gap_m: 350.0,
            origin_guard_m: 150.0,
        }
    }
}

/// The rule-based policy.
#[derive(Debug, Clone, Default)]
pub struct RulePolicy {
    /// Its thresholds.
    pub params: RuleParams,
}

impl RulePolicy {
    /// A rule-based policy with these thresholds.
    pub fn new(params: RuleParams) -> Self {
        Self { params }
    }

    /// The decision for one aircraft.
    pub fn decide(&self, env: &Env, o: usize) -> Action {
        let p = &self.params;
        let sc = env.scenario();
        let own = &env.aircraft()[o];
        let cfg = env.config(own.fleet);
        let dt = sc.timing.dt_s;
        let step_dv = cfg.accel_mps2 * dt;
        let margin_hi = cfg.speed_max_mps - sc.reward.speed_high_margin_mps;
        let margin_lo = cfg.speed_min_mps + sc.reward.speed_low_margin_mps;

        // Target speed: cruise at the top of the margin, unless an intruder ahead needs a gap.
        let mut target = margin_hi;
        let mut critical = false;
        for e in env.front_intruders(o) {
            let vj = env.aircraft()[e.id].v;
            target = target.min(vj + (e.front.gap - p.desired_gap_m) / p.time_constant_s);
            critical |= e.front.gap < p.critical_gap_m && own.v >= vj;
        }
        // Do not brake into the nearest follower: it sets a floor unless the way ahead is critical.
        if let (false, Some(f)) = (critical, env.nearest_follower(o))
            && f.front.gap < p.follower_gap_m
        {
            let vf = env.aircraft()[f.id].v;
            target = target.max(vf + (p.follower_gap_m - f.front.gap) / p.time_constant_s);
        }
        let want = if critical || target < own.v - 0.5 * step_dv {
            Action::Decelerate
        } else if target > own.v + 0.5 * step_dv {
            Action::Accelerate
        } else {
            Action::Hold
        };
        match want {
            Action::Decelerate if own.s < p.origin_guard_m => Action::Hold,
            Action::Decelerate if own.v - step_dv < margin_lo => Action::Hold,
            Action::Accelerate if own.v + step_dv > margin_hi => Action::Hold,
            a => a,
        }
    }
}

impl Policy for RulePolicy {
    fn name(&self) -> &str {
        "rule-based"
    }

    fn reset(&mut self, _seed: u64) {}

    fn act(&mut self, env: &Env, ids: &[usize], out: &mut [Action]) {
        for (o, &id) in out.iter_mut().zip(ids) {
            *o = self.decide(env, id);
        }
    }
}
