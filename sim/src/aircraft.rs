//! One aircraft as the simulator advances it: where it is in its life, where it is on its
//! route, what it flies. `env` owns the aircraft of an episode; `disturbance` reads them to
//! make what the others see.

use crate::Action;
use crate::geometry::Vec2;

/// How an aircraft's flight ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Outcome {
    /// Arrived within η_m of its final waypoint.
    Success,
    /// Removed by a near mid-air collision.
    Nmac,
    /// Still flying at the horizon.
    Truncated,
}

/// Where an aircraft is in its life.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Status {
    /// Not spawned yet.
    Pending,
    /// Flying.
    Active,
    /// Removed, with how.
    Done(Outcome),
}

/// One aircraft: fixed facts and its current state.
#[derive(Debug, Clone, Copy)]
pub struct AircraftState {
    /// Fleet index.
    pub fleet: usize,
    /// Route index.
    pub route: usize,
    /// Episode time of spawn, seconds.
    pub spawn_s: f64,
    /// Life status.
    pub status: Status,
    /// Along-route distance, metres.
    pub s: f64,
    /// Speed, m/s.
    pub v: f64,
    /// Commanded acceleration in force, m/s².
    pub accel: f64,
    /// Last action taken (hold before the first decision).
    pub last_action: Action,
    /// Position.
    pub pos: Vec2,
    /// Leg index within its route.
    pub leg: usize,
    /// Episode time it was removed, seconds (NaN while not removed).
    pub end_s: f64,
}
