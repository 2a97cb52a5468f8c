//! Disturbances: the ways a real airspace departs from the simulator's exact one, each seeded
//! per episode so a disturbed episode is as reproducible as an exact one.
//!
//! The exact simulator gives every aircraft the true, current state of everyone around it and
//! flies every speed command at once and exactly. A [`Disturbance`] relaxes that (all levels
//! default to 0, which is the exact simulator bit for bit):
//!
//! - **position noise** σ (m): every aircraft's broadcast position is off by an error drawn
//!   from N(0, σ²) per axis, per aircraft and decision step, the same for every observer (it is
//!   the sender's navigation error). Its along-track component also moves where the aircraft
//!   appears along its route, so "who is in front" can be wrong as well as the distance.
//!   Distances to the others, their ordering, the sensing cut-off and the rule-based policy's
//!   gaps all use the reported positions; the ownship's own state is exact.
//! - **observation delay** d (decision steps): what an aircraft observes of the others is d
//!   steps old (surveillance latency); an aircraft launched less than d steps ago is seen as
//!   it was first reported. Noise, if any, is added to the delayed report.
//! - **command delay** d (decision steps): a speed command takes effect d steps after it was
//!   decided; until then the one decided d steps earlier flies (hold before the first). The
//!   reward's action terms still see the decided command; the acceleration an aircraft
//!   observes of itself and of others is the one in force.
//! - **wind** w (m/s): each route gets an along-track wind component drawn per episode
//!   uniformly from [−w, w] (positive is a tailwind). Ground speed is airspeed plus wind,
//!   never below 0 (a multirotor holds position in a headwind above its airspeed); speed
//!   limits, the speed reward and every observed speed are airspeeds, positions are ground
//!   truth. An aircraft launches at the initial ground speed, so launches keep their
//!   spacing. Routes get different winds, so aircraft that would have met at a bottleneck
//!   in still air arrive out of step.
//!
//! NMACs, arrivals and rewards always use the true state: a disturbance changes what the
//! aircraft know and do, never what happened.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::Action;
use crate::env::{AircraftState, Status};
use crate::geometry::Vec2;
use crate::scenario::Scenario;

/// Longest observation or command delay accepted, in decision steps (a minute at Δt = 3 s).
pub const MAX_DELAY_STEPS: u32 = 20;
/// Largest position noise accepted, metres (1σ per axis).
pub const MAX_POSITION_NOISE_M: f64 = 1000.0;
/// Largest wind accepted, m/s.
pub const MAX_WIND_MPS: f64 = 30.0;

/// Disturbance levels (the scenario's `[disturbance]` section; `skysep eval` can override them).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Disturbance {
    /// σ of the error of every broadcast position, per axis, metres.
    pub position_noise_m: f64,
    /// Age of what an aircraft observes of the others, decision steps.
    pub observation_delay_steps: u32,
    /// Decision steps between a speed command and its effect.
    pub command_delay_steps: u32,
    /// Half-width of the per-route along-track wind drawn per episode, m/s.
    pub wind_mps: f64,
    /// Dead reckoning: every aircraft extrapolates each delayed report along its route by
    /// the reported speed times the report's age (a mitigation, not a disturbance).
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub extrapolate: bool,
}

/// Why a disturbance level is not usable; names the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("disturbance.{field}: {message}")]
pub struct DisturbanceError {
    /// The field, e.g. `position_noise_m`.
    pub field: &'static str,
    /// What is wrong with its value.
    pub message: String,
}

impl Disturbance {
    /// Whether every level is 0 (the exact simulator; dead reckoning of exact reports
    /// changes nothing).
    pub fn is_none(&self) -> bool {
        Self {
            extrapolate: false,
            ..*self
        } == Self::default()
    }

    /// Whether aircraft observe each other exactly (no noise, no delay).
    pub fn observes_exactly(&self) -> bool {
        self.position_noise_m == 0.0 && self.observation_delay_steps == 0
    }

    /// Checks every level's range.
    pub fn validate(&self) -> Result<(), DisturbanceError> {
        let range = |field, v: f64, max: f64| {
            if v.is_finite() && (0.0..=max).contains(&v) {
                Ok(())
            } else {
                Err(DisturbanceError {
                    field,
                    message: format!("must be in [0, {max}], got {v}"),
                })
            }
        };
        range(
            "position_noise_m",
            self.position_noise_m,
            MAX_POSITION_NOISE_M,
        )?;
        range("wind_mps", self.wind_mps, MAX_WIND_MPS)?;
        for (field, v) in [
            ("observation_delay_steps", self.observation_delay_steps),
            ("command_delay_steps", self.command_delay_steps),
        ] {
            if v > MAX_DELAY_STEPS {
                return Err(DisturbanceError {
                    field,
                    message: format!("must be at most {MAX_DELAY_STEPS}, got {v}"),
                });
            }
        }
        Ok(())
    }
}

/// What the others see of one aircraft at a decision step.
#[derive(Debug, Clone, Copy, Default)]
pub struct Report {
    /// Reported position.
    pub pos: Vec2,
    /// Reported along-route distance.
    pub s: f64,
    /// Leg of the reported along-route distance.
    pub leg: usize,
    /// Reported airspeed.
    pub v: f64,
    /// Reported acceleration in force.
    pub accel: f64,
}

/// The per-episode state a [`Disturbance`] needs inside the environment.
#[derive(Debug, Clone)]
pub(crate) struct DisturbanceState {
    pub(crate) levels: Disturbance,
    rng: ChaCha8Rng,
    route_wind: Vec<f64>,
    /// Per aircraft, `command_delay_steps` commands in flight (a ring indexed by step).
    commands: Vec<Action>,
    /// Per aircraft, the true state of the last `observation_delay_steps + 1` steps.
    history: Vec<Report>,
    /// Step each aircraft was first reported at (u32::MAX: not yet).
    first_seen: Vec<u32>,
    /// What the others see of each aircraft at the current step.
    pub(crate) reports: Vec<Report>,
}

impl DisturbanceState {
    pub(crate) fn new(levels: Disturbance, aircraft: usize, routes: usize) -> Self {
        let d = levels.command_delay_steps as usize;
        let h = levels.observation_delay_steps as usize + 1;
        Self {
            levels,
            rng: ChaCha8Rng::seed_from_u64(0),
            route_wind: vec![0.0; routes],
            commands: vec![Action::Hold; aircraft * d],
            history: vec![Report::default(); aircraft * h],
            first_seen: vec![u32::MAX; aircraft],
            reports: vec![Report::default(); aircraft],
        }
    }

    /// Starts an episode: its own random stream, fresh winds, no commands in flight.
    pub(crate) fn reset(&mut self, episode_seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(crate::seed::disturbance(episode_seed));
        let w = self.levels.wind_mps;
        for x in &mut self.route_wind {
            *x = if w > 0.0 {
                self.rng.random_range(-w..=w)
            } else {
                0.0
            };
        }
        self.commands.fill(Action::Hold);
        self.first_seen.fill(u32::MAX);
    }

    /// Along-track wind on route `r` this episode, m/s.
    pub(crate) fn wind(&self, r: usize) -> f64 {
        self.route_wind[r]
    }

    /// The command aircraft `i` flies at `step` when it decided `decided`.
    pub(crate) fn command(&mut self, i: usize, step: u32, decided: Action) -> Action {
        let d = self.levels.command_delay_steps as usize;
        if d == 0 {
            return decided;
        }
        let slot = &mut self.commands[i * d + step as usize % d];
        std::mem::replace(slot, decided)
    }

    /// Records every active aircraft's true state at `step` and computes what the others see.
    pub(crate) fn report(&mut self, step: u32, ac: &[AircraftState], sc: &Scenario) {
        let h = self.levels.observation_delay_steps + 1;
        let sigma = self.levels.position_noise_m;
        for (i, a) in ac.iter().enumerate() {
            if a.status != Status::Active {
                continue;
            }
            self.history[i * h as usize + (step % h) as usize] = Report {
                pos: a.pos,
                s: a.s,
                leg: a.leg,
                v: a.v,
                accel: a.accel,
            };
            if self.first_seen[i] == u32::MAX || self.first_seen[i] > step {
                self.first_seen[i] = step;
            }
            let seen = step.saturating_sub(h - 1).max(self.first_seen[i]);
            let mut r = self.history[i * h as usize + (seen % h) as usize];
            let geom = &sc.routes[a.route].geom;
            if self.levels.extrapolate && seen < step {
                let age_s = f64::from(step - seen) * sc.timing.dt_s;
                r.s = (r.s + r.v * age_s).min(geom.length);
                r.leg = geom.leg_at(r.s);
                r.pos = geom.pos_on_leg(r.leg, r.s);
            }
            if sigma > 0.0 {
                let ex: f64 = self.rng.sample(StandardNormal);
                let ey: f64 = self.rng.sample(StandardNormal);
                let e = Vec2::new(ex * sigma, ey * sigma);
                let along = e.x * geom.dir[r.leg].x + e.y * geom.dir[r.leg].y;
                r.pos = r.pos + e;
                r.s = (r.s + along).clamp(0.0, geom.length);
                r.leg = geom.leg_at(r.s);
            }
            self.reports[i] = r;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_level_out_of_range_is_refused_with_its_field() {
        let bad = [
            Disturbance {
                position_noise_m: -1.0,
                ..Default::default()
            },
            Disturbance {
                position_noise_m: f64::NAN,
                ..Default::default()
            },
            Disturbance {
                wind_mps: 31.0,
                ..Default::default()
            },
            Disturbance {
                observation_delay_steps: 21,
                ..Default::default()
            },
            Disturbance {
                command_delay_steps: 1000,
                ..Default::default()
            },
        ];
        let fields = [
            "position_noise_m",
            "position_noise_m",
            "wind_mps",
            "observation_delay_steps",
            "command_delay_steps",
        ];
        for (d, f) in bad.iter().zip(fields) {
            assert_eq!(d.validate().map_err(|e| e.field), Err(f), "{d:?}");
        }
        assert!(Disturbance::default().validate().is_ok());
        assert!(Disturbance::default().is_none());
    }

    #[test]
    fn a_command_takes_effect_after_its_delay() {
        let levels = Disturbance {
            command_delay_steps: 2,
            ..Default::default()
        };
        let mut st = DisturbanceState::new(levels, 1, 1);
        st.reset(7);
        let decided = [
            Action::Accelerate,
            Action::Decelerate,
            Action::Hold,
            Action::Accelerate,
        ];
        let flown: Vec<Action> = decided
            .iter()
            .enumerate()
            .map(|(k, &a)| st.command(0, k as u32, a))
            .collect();
        assert_eq!(
            flown,
            [
                Action::Hold,
                Action::Hold,
                Action::Accelerate,
                Action::Decelerate
            ]
        );
    }

    #[test]
    fn winds_are_drawn_within_the_level_and_repeat_per_seed() {
        let levels = Disturbance {
            wind_mps: 5.0,
            ..Default::default()
        };
        let mut a = DisturbanceState::new(levels, 1, 4);
        let mut b = DisturbanceState::new(levels, 1, 4);
        a.reset(3);
        b.reset(3);
        assert_eq!(a.route_wind, b.route_wind);
        assert!(a.route_wind.iter().all(|w| w.abs() <= 5.0));
        b.reset(4);
        assert_ne!(a.route_wind, b.route_wind);
    }
}
