//! The track of one episode: where every aircraft was, how fast it flew, what it decided and
//! whom it observed at each decision step, and every NMAC. Replays and exports draw from it
//! (docs/observability.md#replays); it is recorded by [`crate::rollout::Runner::run_tracked`]
//! and changes nothing in the episode.

use serde::{Deserialize, Serialize};

use crate::geometry::Vec2;
use crate::{Action, Env, NmacEvent, Outcome, Status};

/// Fixed facts of one aircraft of the episode and how its flight ended.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrackAircraft {
    /// Fleet index.
    pub fleet: usize,
    /// Route index.
    pub route: usize,
    /// Episode time of spawn, seconds.
    pub spawn_s: f64,
    /// How its flight ended (None if the episode ended first, which only a failed policy causes).
    pub outcome: Option<Outcome>,
    /// Episode time it was removed, seconds (None while it was not).
    pub end_s: Option<f64>,
    /// Where it was removed.
    pub end: Vec2,
}

/// One aircraft at one decision step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrackPoint {
    /// Aircraft index.
    pub id: usize,
    /// East, metres.
    pub x: f64,
    /// North, metres.
    pub y: f64,
    /// Speed, m/s.
    pub v: f64,
    /// The action it chose at this step.
    pub action: Action,
    /// The intruders it observed (front intruders, then the follower slot where the scenario
    /// has one), closest first.
    pub observed: Vec<usize>,
}

/// Every flying aircraft at one decision step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Frame {
    /// Episode time, seconds.
    pub t_s: f64,
    /// Decision step index.
    pub step: u32,
    /// Flying aircraft, in id order.
    pub aircraft: Vec<TrackPoint>,
}

/// One episode, step by step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Track {
    /// Scenario name.
    pub scenario: String,
    /// Decision step Δt, seconds.
    pub dt_s: f64,
    /// Fleet names, in scenario order.
    pub fleets: Vec<String>,
    /// Every aircraft, indexed by id.
    pub aircraft: Vec<TrackAircraft>,
    /// One frame per decision step, then one after the last step (nobody flying).
    pub frames: Vec<Frame>,
    /// Every NMAC, in the order they happened.
    pub nmacs: Vec<NmacEvent>,
}

/// Builds a [`Track`] frame by frame.
pub(crate) struct TrackRecorder {
    frames: Vec<Frame>,
    follower: bool,
}

impl TrackRecorder {
    pub(crate) fn new(env: &Env) -> Self {
        Self {
            frames: Vec::with_capacity(env.scenario().horizon_steps as usize + 1),
            follower: env.scenario().observation.include_follower,
        }
    }

    /// Records the state at a decision step and the actions just decided.
    pub(crate) fn frame(&mut self, env: &Env, actions: &[Action]) {
        let aircraft = env
            .aircraft()
            .iter()
            .enumerate()
            .filter(|(_, a)| a.status == Status::Active)
            .map(|(i, a)| {
                let mut observed: Vec<usize> =
                    env.front_intruders(i).iter().map(|e| e.id).collect();
                if self.follower
                    && let Some(f) = env.nearest_follower(i)
                    && observed.len() < env.intruder_count(i)
                {
                    observed.push(f.id);
                }
                TrackPoint {
                    id: i,
                    x: a.pos.x,
                    y: a.pos.y,
                    v: a.v,
                    action: actions.get(i).copied().unwrap_or_default(),
                    observed,
                }
            })
            .collect();
        self.frames.push(Frame {
            t_s: env.time_s(),
            step: env.steps(),
            aircraft,
        });
    }

    pub(crate) fn finish(self, env: &Env) -> Track {
        let sc = env.scenario();
        Track {
            scenario: sc.name.clone(),
            dt_s: sc.timing.dt_s,
            fleets: sc.fleets.iter().map(|f| f.name.clone()).collect(),
            aircraft: env
                .aircraft()
                .iter()
                .map(|a| {
                    let outcome = match a.status {
                        Status::Done(o) => Some(o),
                        _ => None,
                    };
                    TrackAircraft {
                        fleet: a.fleet,
                        route: a.route,
                        spawn_s: a.spawn_s,
                        outcome,
                        end_s: outcome.map(|_| a.end_s),
                        end: a.pos,
                    }
                })
                .collect(),
            frames: self.frames,
            nmacs: env.nmacs().to_vec(),
        }
    }
}

impl Track {
    /// Speed of aircraft `id` at each frame where it flies: (time, speed).
    pub fn speed_profile(&self, id: usize) -> Vec<(f64, f64)> {
        self.frames
            .iter()
            .filter_map(|f| f.aircraft.iter().find(|p| p.id == id).map(|p| (f.t_s, p.v)))
            .collect()
    }
}
