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
//!
//! This module holds the levels (a scenario's `[disturbance]` section); [`episode`] realises
//! them in one episode (its random stream, winds, commands in flight and reports).

use serde::{Deserialize, Serialize};

pub mod episode;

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
}
