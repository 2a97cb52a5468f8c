//! The per-aircraft, per-step reward of the paper: r = R_LoS + R_V + R_A + R_M + R_T.

use crate::Action;
use crate::scenario::{AircraftConfig, RewardParams, Separation};

/// The five reward terms of one aircraft's step.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RewardTerms {
    /// Loss of separation: −1 on NMAC (−`nmac_penalty`), a ramp from −α at d_NMAC to 0 at
    /// d_LoWC.
    pub los: f64,
    /// Speed-limit penalty.
    pub speed: f64,
    /// Action penalty (changes and non-hold).
    pub action: f64,
    /// Mission bonus on arrival, plus the progress shaping `psi_progress` (off in the paper)
    /// while flying.
    pub mission: f64,
    /// Time penalty, or the truncation penalty at the horizon.
    pub time: f64,
}

impl RewardTerms {
    /// Term-wise sum.
    pub fn add(&self, o: &RewardTerms) -> RewardTerms {
        RewardTerms {
            los: self.los + o.los,
            speed: self.speed + o.speed,
            action: self.action + o.action,
            mission: self.mission + o.mission,
            time: self.time + o.time,
        }
    }

    /// Every term times `k`.
    pub fn scale(&self, k: f64) -> RewardTerms {
        RewardTerms {
            los: self.los * k,
            speed: self.speed * k,
            action: self.action * k,
            mission: self.mission * k,
            time: self.time * k,
        }
    }

    /// The total reward.
    pub fn total(&self) -> f64 {
        self.los + self.speed + self.action + self.mission + self.time
    }
}

/// What happened to one aircraft in one step, as the reward needs it.
#[derive(Debug, Clone, Copy)]
pub struct StepFacts {
    /// It had an NMAC during the step.
    pub nmac: bool,
    /// Distance to the closest other aircraft at the end of the step (∞ if none).
    pub closest_m: f64,
    /// Speed at the end of the step.
    pub speed_mps: f64,
    /// The action it took.
    pub action: Action,
    /// The action it took the step before (hold before its first decision).
    pub prev_action: Action,
    /// It arrived during the step.
    pub arrived: bool,
    /// The step ended at the horizon with it still flying.
    pub truncated: bool,
    /// Fraction of its route flown during the step.
    pub progress: f64,
}

/// R_LoS for a closest distance `d` (no NMAC).
pub fn los_term(p: &RewardParams, sep: &Separation, d: f64) -> f64 {
    if d < sep.nmac_m {
        -p.nmac_penalty
    } else if d <= sep.lowc_m {
        p.alpha * (-1.0 + (d - sep.nmac_m) / (sep.lowc_m - sep.nmac_m))
    } else {
        0.0
    }
}

/// The reward terms of one aircraft's step.
pub fn terms(
    p: &RewardParams,
    sep: &Separation,
    cfg: &AircraftConfig,
    f: &StepFacts,
) -> RewardTerms {
    // −1 exactly when the continuous check found an NMAC; otherwise the ramp, clamped at
    // d_NMAC so float noise at exactly 100 m cannot turn into a phantom collision.
    let los = if f.nmac {
        -p.nmac_penalty
    } else {
        los_term(p, sep, f.closest_m.max(sep.nmac_m))
    };
    let mut speed = 0.0;
    if f.speed_mps < cfg.speed_min_mps + p.speed_low_margin_mps {
        speed -= p.psi_speed_low;
    }
    if f.speed_mps > cfg.speed_max_mps - p.speed_high_margin_mps {
        speed -= p.psi_speed_high;
    }
    let mut action = 0.0;
    if f.action != f.prev_action {
        action -= p.psi_action_change;
    }
    if f.action != Action::Hold {
        action -= p.psi_action_nonhold;
    }
    let mission = if f.arrived { p.psi_mission } else { 0.0 } + p.psi_progress * f.progress;
    let time = if f.truncated {
        -p.truncation_penalty
    } else {
        -p.psi_time
    };
    RewardTerms {
        los,
        speed,
        action,
        mission,
        time,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::Scenario;

    fn facts() -> StepFacts {
        StepFacts {
            nmac: false,
            closest_m: f64::INFINITY,
            speed_mps: 20.0,
            action: Action::Hold,
            prev_action: Action::Hold,
            arrived: false,
            truncated: false,
            progress: 0.0,
        }
    }

    fn eval(f: StepFacts) -> RewardTerms {
        let sc = Scenario::frisco();
        let x = sc.config("X").expect("X");
        terms(&sc.reward, &sc.separation, &x, &f)
    }

    #[test]
    fn quiet_step_costs_only_time() {
        let t = eval(facts());
        assert_eq!(
            t,
            RewardTerms {
                time: -1e-4,
                ..Default::default()
            }
        );
        assert_eq!(t.total(), -1e-4);
    }

    #[test]
    fn loss_of_separation_ramp() {
        let close = |d| {
            eval(StepFacts {
                closest_m: d,
                ..facts()
            })
            .los
        };
        assert_eq!(close(600.0), 0.0);
        assert_eq!(close(500.0), 0.0);
        assert!((close(300.0) - 0.1 * (-1.0 + 0.5)).abs() < 1e-12);
        assert!((close(100.0) + 0.1).abs() < 1e-12);
        assert!(
            (close(99.0) + 0.1).abs() < 1e-12,
            "no NMAC flagged: clamped ramp"
        );
        let sc = Scenario::frisco();
        assert_eq!(los_term(&sc.reward, &sc.separation, 99.0), -1.0);
        assert_eq!(
            eval(StepFacts {
                nmac: true,
                closest_m: 400.0,
                ..facts()
            })
            .los,
            -1.0
        );
    }

    #[test]
    fn an_nmac_costs_the_scenarios_nmac_penalty_and_the_ramp_is_unchanged_by_it() {
        let mut sc = Scenario::frisco();
        sc.reward.nmac_penalty = 5.0;
        let x = sc.config("X").expect("X");
        let los = |nmac, d| {
            terms(
                &sc.reward,
                &sc.separation,
                &x,
                &StepFacts {
                    nmac,
                    closest_m: d,
                    ..facts()
                },
            )
            .los
        };
        assert_eq!(los(true, 400.0), -5.0);
        assert!((los(false, 300.0) - 0.1 * (-1.0 + 0.5)).abs() < 1e-12);
        assert_eq!(los_term(&sc.reward, &sc.separation, 99.0), -5.0);
    }

    #[test]
    fn speed_margins_for_x() {
        // X: [0, 44.88]; penalties below 5.14 and above 42.31.
        let sp = |v| {
            eval(StepFacts {
                speed_mps: v,
                ..facts()
            })
            .speed
        };
        assert_eq!(sp(5.0), -1e-3);
        assert_eq!(sp(5.2), 0.0);
        assert_eq!(sp(42.3), 0.0);
        assert_eq!(sp(42.4), -1e-4);
    }

    #[test]
    fn action_penalties() {
        let ac = |a, p| {
            eval(StepFacts {
                action: a,
                prev_action: p,
                ..facts()
            })
            .action
        };
        assert_eq!(ac(Action::Hold, Action::Hold), 0.0);
        assert_eq!(ac(Action::Accelerate, Action::Accelerate), -1e-4);
        assert!((ac(Action::Decelerate, Action::Hold) - (-1e-4 - 1e-5)).abs() < 1e-15);
        assert_eq!(ac(Action::Hold, Action::Accelerate), -1e-5);
    }

    #[test]
    fn mission_and_truncation() {
        assert_eq!(
            eval(StepFacts {
                arrived: true,
                ..facts()
            })
            .mission,
            0.1
        );
        let t = eval(StepFacts {
            truncated: true,
            ..facts()
        });
        assert_eq!(t.time, -1.0);
        assert_eq!(t.mission, 0.0);
    }
}
