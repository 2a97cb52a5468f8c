//! The scenario as data: waypoints, routes, bottlenecks, aircraft configurations, fleets,
//! spawn rule, episode timing and reward constants, loaded from TOML and validated.
//!
//! The Frisco layout of the paper is the built-in default ([`Scenario::frisco`]); any other
//! layout with any number of routes and fleets is a file in the same format
//! (documented in `docs/scenario.md`).

use std::collections::{BTreeMap, HashMap};
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::disturbance::Disturbance;
use crate::geometry::{RouteGeom, Vec2};
use crate::neighbours::Grid;

/// The Frisco scenario file that ships inside the binary.
pub const FRISCO_TOML: &str = include_str!("frisco.toml");

/// Why a scenario could not be loaded. Every variant names where the problem is.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    /// The text is not valid TOML of the scenario format (the message names the key and line).
    #[error("scenario {origin}: {message}")]
    Parse {
        /// Where the text came from.
        origin: String,
        /// The parser's message.
        message: String,
    },
    /// The file parsed but a field's value is not usable.
    #[error("scenario field `{field}`: {message}")]
    Invalid {
        /// Dotted path of the field, e.g. `routes[1].waypoints[2]`.
        field: String,
        /// What is wrong with it.
        message: String,
    },
}

fn invalid(field: impl Into<String>, message: impl Into<String>) -> ScenarioError {
    ScenarioError::Invalid {
        field: field.into(),
        message: message.into(),
    }
}

/// Geographic reference of the local frame's origin (for map plots and exports).
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Geo {
    /// Latitude of the origin, degrees.
    pub lat: f64,
    /// Longitude of the origin, degrees.
    pub lon: f64,
}

/// Episode timing.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Timing {
    /// Decision step Δt, seconds.
    pub dt_s: f64,
    /// Horizon T, seconds from episode start; aircraft still flying then are truncated.
    pub horizon_s: f64,
}

/// Separation and arrival thresholds.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Separation {
    /// d_NMAC: a true closest approach strictly below this is a near mid-air collision.
    pub nmac_m: f64,
    /// d_LoWC: loss of well clear, where the separation penalty starts.
    pub lowc_m: f64,
    /// η_m: an aircraft within this distance of its final waypoint has arrived.
    pub arrival_m: f64,
    /// Left out (the default): NMACs are detected exactly, at any moment. Set: only at
    /// episode times that are multiples of this many seconds, as a simulator that checks
    /// sampled positions does (a crossing between two samples goes unseen).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub detection_sample_s: Option<f64>,
    /// Which bottleneck an NMAC counts for (docs/scenario.md#separation-and-nmacs).
    #[serde(default, skip_serializing_if = "Attribution::is_nearest")]
    pub attribution: Attribution,
}

/// Which bottleneck an NMAC is attributed to.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Attribution {
    /// The bottleneck nearest to the pair's midpoint at the closest approach.
    #[default]
    Nearest,
    /// The first bottleneck both aircraft's routes pass through (for two aircraft of one
    /// route, its first bottleneck): the pair's conflict, wherever it happened.
    Routes,
}

impl Attribution {
    fn is_nearest(&self) -> bool {
        *self == Attribution::Nearest
    }
}

/// Spawn rule: aircraft n of a route spawns at `base_s + interval_s * k`, with k drawn without
/// replacement per route from `0..slots`.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SpawnRule {
    /// Earliest spawn time, seconds.
    pub base_s: f64,
    /// Spacing between spawn slots, seconds.
    pub interval_s: f64,
    /// Number of slots per route (must be at least the aircraft per route).
    pub slots: u32,
    /// Speed of every aircraft at spawn, m/s.
    pub initial_speed_mps: f64,
}

/// An aircraft configuration (performance and sensing).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AircraftConfig {
    /// Lowest speed, m/s.
    pub speed_min_mps: f64,
    /// Highest speed, m/s.
    pub speed_max_mps: f64,
    /// Magnitude a_f of the accelerate/decelerate actions, m/s².
    pub accel_mps2: f64,
    /// Radius within which intruders are observed, metres.
    pub sensing_m: f64,
}

/// The reward constants of docs/study.md#4-observation-action-reward (the paper's values
/// are the defaults).
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RewardParams {
    /// α, weight of the loss-of-well-clear ramp.
    pub alpha: f64,
    /// η1v: penalise speeds below v_min + this.
    pub speed_low_margin_mps: f64,
    /// η2v: penalise speeds above v_max − this.
    pub speed_high_margin_mps: f64,
    /// ψ1v.
    pub psi_speed_low: f64,
    /// ψ2v.
    pub psi_speed_high: f64,
    /// ψ1a: penalty for changing action.
    pub psi_action_change: f64,
    /// ψ2a: penalty for any action but hold.
    pub psi_action_nonhold: f64,
    /// ψm: bonus on arrival.
    pub psi_mission: f64,
    /// ψt: per-step time penalty.
    pub psi_time: f64,
    /// Penalty on truncation at the horizon (1 in the paper).
    pub truncation_penalty: f64,
    /// ψp, progress shaping (not in the paper; 0 turns it off): every step pays ψp times the
    /// fraction of its route the aircraft flew, so a whole flight earns ψp at any speed but
    /// under discounting the earlier the better (docs/learning.md).
    #[serde(skip_serializing_if = "is_zero")]
    pub psi_progress: f64,
    /// Penalty of an NMAC, R_LoS's −1 in the paper (not in it: other values; 1 is left out of
    /// written files).
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub nmac_penalty: f64,
}

/// The largest NMAC penalty a scenario may set: beyond it one NMAC outweighs ten thousand
/// flights' progress and mission rewards, and returns lose float precision.
const MAX_NMAC_PENALTY: f64 = 1000.0;

fn one() -> f64 {
    1.0
}

fn is_one(v: &f64) -> bool {
    *v == 1.0
}

fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

impl Default for RewardParams {
    fn default() -> Self {
        Self {
            alpha: 0.1,
            speed_low_margin_mps: 5.14,
            speed_high_margin_mps: 2.57,
            psi_speed_low: 1e-3,
            psi_speed_high: 1e-4,
            psi_action_change: 1e-5,
            psi_action_nonhold: 1e-4,
            psi_mission: 0.1,
            psi_time: 1e-4,
            truncation_penalty: 1.0,
            psi_progress: 0.0,
            nmac_penalty: 1.0,
        }
    }
}

/// Observation settings. Every scale left out is derived from the scenario (docs/scenario.md).
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ObservationFile {
    /// An intruder that has passed the ownship's next bottleneck stays "in front" while it is
    /// within this distance past it (default d_LoWC); 0 gives the study's literal rule.
    pub clearance_m: Option<f64>,
    /// Scale of the ownship's distance to its next waypoint (default: longest leg).
    pub waypoint_distance_scale_m: Option<f64>,
    /// Scale of the ownship–intruder distance (default: largest sensing range).
    pub intruder_distance_scale_m: Option<f64>,
    /// Scale of speeds (default: largest v_max).
    pub speed_scale_mps: Option<f64>,
    /// Scale of accelerations (default: largest a_f).
    pub accel_scale_mps2: Option<f64>,
    /// Also observe the nearest follower, as one more intruder slot whose distance feature
    /// is negative (behind). Default false (the study observes front intruders only).
    pub include_follower: Option<bool>,
    /// With `include_follower`: while nobody follows the ownship yet, the next aircraft its
    /// route will launch within this many seconds fills the follower slot, at the route
    /// origin where it will appear (a company knows its own launch schedule). Default 0: off.
    pub pending_follower_s: Option<f64>,
    /// At most this many intruder slots per observation: the nearest front intruders
    /// within sensing range (and the follower's slot, if any, among them). Default: one per
    /// other aircraft, so nobody in range is ever left out (the study's observation); dense
    /// layouts set it so that an observation's size, and the network's cost, stay bounded.
    pub max_intruders: Option<u32>,
}

/// Resolved observation settings.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct ObservationParams {
    /// See [`ObservationFile::clearance_m`].
    pub clearance_m: f64,
    /// Divides the distance to the next waypoint.
    pub waypoint_distance_scale_m: f64,
    /// Divides the ownship–intruder distance.
    pub intruder_distance_scale_m: f64,
    /// Divides speeds.
    pub speed_scale_mps: f64,
    /// Divides accelerations.
    pub accel_scale_mps2: f64,
    /// Headings (degrees, in (-180, 180]) are divided by 180.
    pub heading_scale_deg: f64,
    /// See [`ObservationFile::include_follower`].
    pub include_follower: bool,
    /// See [`ObservationFile::pending_follower_s`] (0: off).
    pub pending_follower_s: f64,
    /// See [`ObservationFile::max_intruders`] (none: one slot per other aircraft).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_intruders: Option<u32>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct WaypointFile {
    name: String,
    x: f64,
    y: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct BottleneckFile {
    name: String,
    waypoint: String,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct RouteFile {
    name: String,
    waypoints: Vec<String>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct FleetFile {
    name: String,
    routes: Vec<String>,
    aircraft_per_route: u32,
    config: String,
}

/// The scenario file's layout (see docs/scenario.md).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ScenarioFile {
    name: String,
    geo: Geo,
    timing: Timing,
    separation: Separation,
    spawn: SpawnRule,
    waypoints: Vec<WaypointFile>,
    #[serde(default)]
    bottlenecks: Vec<BottleneckFile>,
    routes: Vec<RouteFile>,
    configs: BTreeMap<String, AircraftConfig>,
    fleets: Vec<FleetFile>,
    #[serde(default)]
    reward: RewardParams,
    #[serde(default)]
    observation: ObservationFile,
    #[serde(default, skip_serializing_if = "Disturbance::is_none")]
    disturbance: Disturbance,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    traffic: Option<TrafficFile>,
}

/// A mix of densities (docs/dense.md#a-mix-of-densities-episode-by-episode): each episode
/// flies the file's traffic times one of `multiples`, the one its seed draws.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct TrafficFile {
    /// The multiples an episode draws from, equally likely (repeat one to weight it).
    multiples: Vec<u32>,
}

/// Largest multiple a traffic mix may name (100x the file's traffic).
pub const MAX_TRAFFIC_MULTIPLE: u32 = 100;
/// Most entries a traffic mix may list.
pub const MAX_TRAFFIC_MIX: usize = 16;

/// A named waypoint.
#[derive(Debug, Clone)]
pub struct Waypoint {
    /// Its name, e.g. `WP9`.
    pub name: String,
    /// Its position.
    pub pos: Vec2,
}

/// A named bottleneck (merge or intersection) at a waypoint.
#[derive(Debug, Clone)]
pub struct Bottleneck {
    /// Its name, e.g. `IN`.
    pub name: String,
    /// Index of its waypoint.
    pub waypoint: usize,
}

/// A compiled route.
#[derive(Debug, Clone)]
pub struct Route {
    /// Its name, e.g. `III`.
    pub name: String,
    /// Its geometry.
    pub geom: RouteGeom,
    /// This route's bottlenecks as (along-route distance, bottleneck), nearest first (ties
    /// by index): the next one ahead is a binary search, not a scan of every bottleneck.
    pub bottlenecks_along: Vec<(f64, usize)>,
    /// Where each scenario leg starts on this route and where each bottleneck lies on it
    /// (NaN where absent), one table over every leg then every bottleneck, kept only while
    /// the scenario's tables stay small ([`LOOKUP_TABLES_MAX_BYTES`]); empty beyond.
    lookup: Vec<f64>,
    /// Scenario legs (the first part of `lookup`).
    legs_total: usize,
}

/// One bit per pair of routes: set when the two share a leg or a bottleneck. Only such a
/// pair can be in front of one another or follow one another (the front test asks "is j's
/// leg on o's route" and "is o's next bottleneck on j's route", and the follower test the
/// same with the two swapped), so an observation can pass over every aircraft of an
/// unrelated route with one bit read instead of the front test's scans.
#[derive(Debug, Clone, Default)]
struct RouteRelation {
    /// Words per route's row.
    words: usize,
    bits: Vec<u64>,
}

impl RouteRelation {
    fn new(routes: &[Route], route_bottleneck: &[Option<usize>]) -> Self {
        let nr = routes.len();
        let words = nr.div_ceil(64);
        let mut bits = vec![0u64; nr * words];
        for r in 0..nr {
            for q in 0..nr {
                let shares_leg = || {
                    routes[r]
                        .geom
                        .legs
                        .iter()
                        .any(|&l| routes[q].leg_start(l).is_some())
                };
                if r == q || route_bottleneck[r * nr + q].is_some() || shares_leg() {
                    bits[r * words + q / 64] |= 1 << (q % 64);
                }
            }
        }
        Self { words, bits }
    }

    fn get(&self, r: usize, q: usize) -> bool {
        self.bits
            .get(r * self.words + q / 64)
            .is_some_and(|w| w >> (q % 64) & 1 == 1)
    }
}

/// Bottlenecks up to which [`Scenario::nearest_bottleneck`] scans them all: a grid search
/// costs more than comparing a few dozen distances (Frisco has 6).
const NEAREST_BOTTLENECK_SCAN_UP_TO: usize = 32;

/// A grid over the bottlenecks' waypoints, cells wide enough for about one bottleneck each.
fn bottleneck_grid(waypoints: &[Waypoint], bottlenecks: &[Bottleneck]) -> Grid {
    let pos = |b: &Bottleneck| waypoints[b.waypoint].pos;
    let (mut lo, mut hi) = (Vec2::new(f64::MAX, f64::MAX), Vec2::new(f64::MIN, f64::MIN));
    for b in bottlenecks {
        let p = pos(b);
        lo = Vec2::new(lo.x.min(p.x), lo.y.min(p.y));
        hi = Vec2::new(hi.x.max(p.x), hi.y.max(p.y));
    }
    let area = ((hi.x - lo.x) * (hi.y - lo.y)).max(1.0);
    let cell = (area / bottlenecks.len().max(1) as f64).sqrt();
    let mut grid = Grid::default();
    grid.build(cell, bottlenecks.iter().map(pos).enumerate());
    grid
}

/// Largest size of all routes' lookup tables together. The front test asks "where does this
/// route fly leg l" and "where is bottleneck b on it" for every pair in range: a table
/// answers at once while it stays in cache, but the tables grow with routes × (legs +
/// bottlenecks) (30 MB on the 64-hub radial layout), and there a scan of the route's own few
/// legs and bottlenecks, which are in cache, is faster. Both give the same answers.
pub const LOOKUP_TABLES_MAX_BYTES: usize = 2 << 20;

impl Route {
    /// Along-route distance at which scenario leg `leg` starts on this route, if it flies it.
    pub fn leg_start(&self, leg: usize) -> Option<f64> {
        if !self.lookup.is_empty() {
            let s = *self.lookup[..self.legs_total].get(leg)?;
            return (!s.is_nan()).then_some(s);
        }
        // A route never repeats a waypoint, so it flies a leg at most once.
        let k = self.geom.legs.iter().position(|&l| l == leg)?;
        Some(self.geom.cum[k])
    }

    /// Along-route distance of scenario bottleneck `b` on this route, if it lies on it.
    pub fn bottleneck_at(&self, b: usize) -> Option<f64> {
        if !self.lookup.is_empty() {
            let s = *self.lookup.get(self.legs_total + b)?;
            return (!s.is_nan()).then_some(s);
        }
        self.bottlenecks_along
            .iter()
            .find(|&&(_, x)| x == b)
            .map(|&(s, _)| s)
    }
}

/// A fleet (company).
#[derive(Debug, Clone)]
pub struct Fleet {
    /// Its name, e.g. `A`.
    pub name: String,
    /// The routes it flies.
    pub routes: Vec<usize>,
    /// Aircraft per route.
    pub aircraft_per_route: u32,
    /// Name of its default aircraft configuration.
    pub config: String,
}

impl Fleet {
    /// Aircraft it flies in an episode.
    pub fn aircraft(&self) -> usize {
        self.routes.len() * self.aircraft_per_route as usize
    }
}

/// A validated scenario, ready to simulate.
#[derive(Debug, Clone)]
pub struct Scenario {
    /// Scenario name.
    pub name: String,
    /// Geo reference.
    pub geo: Geo,
    /// Timing.
    pub timing: Timing,
    /// Number of decision steps in the horizon.
    pub horizon_steps: u32,
    /// Thresholds.
    pub separation: Separation,
    /// Spawn rule.
    pub spawn: SpawnRule,
    /// Waypoints.
    pub waypoints: Vec<Waypoint>,
    /// Bottlenecks.
    pub bottlenecks: Vec<Bottleneck>,
    /// Directed legs `(from waypoint, to waypoint)` that some route flies.
    pub legs: Vec<(usize, usize)>,
    /// Routes.
    pub routes: Vec<Route>,
    /// Aircraft configurations by name.
    pub configs: BTreeMap<String, AircraftConfig>,
    /// Fleets.
    pub fleets: Vec<Fleet>,
    /// Reward constants.
    pub reward: RewardParams,
    /// Observation settings.
    pub observation: ObservationParams,
    /// `route_bottleneck[r1 * routes + r2]`: the first bottleneck routes r1 and r2 share.
    pub route_bottleneck: Vec<Option<usize>>,
    /// Which routes share a leg or a bottleneck with which, one bit per pair (see
    /// [`Scenario::routes_related`]).
    related: RouteRelation,
    /// The bottlenecks' positions on a grid, for [`Scenario::nearest_bottleneck`].
    bottleneck_grid: Grid,
    /// Disturbances every episode of this scenario runs under (none by default).
    pub disturbance: Disturbance,
    /// Under a traffic mix, the scenario of each entry of `traffic.multiples` (empty
    /// otherwise); this scenario is then the largest of them, an upper bound on every
    /// episode's aircraft and steps.
    mix: Vec<Arc<Scenario>>,
    source: ScenarioFile,
}

fn finite(field: &str, v: f64) -> Result<f64, ScenarioError> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(invalid(field, format!("must be a finite number, got {v}")))
    }
}

fn positive(field: &str, v: f64) -> Result<f64, ScenarioError> {
    if finite(field, v)? > 0.0 {
        Ok(v)
    } else {
        Err(invalid(field, format!("must be > 0, got {v}")))
    }
}

fn non_negative(field: &str, v: f64) -> Result<f64, ScenarioError> {
    if finite(field, v)? >= 0.0 {
        Ok(v)
    } else {
        Err(invalid(field, format!("must be >= 0, got {v}")))
    }
}

fn unique_names<'a>(
    section: &str,
    names: impl Iterator<Item = &'a str>,
) -> Result<HashMap<&'a str, usize>, ScenarioError> {
    let mut map = HashMap::new();
    for (i, n) in names.enumerate() {
        if n.is_empty() {
            return Err(invalid(format!("{section}[{i}].name"), "must not be empty"));
        }
        if map.insert(n, i).is_some() {
            return Err(invalid(
                format!("{section}[{i}].name"),
                format!("duplicate name \"{n}\""),
            ));
        }
    }
    Ok(map)
}

impl Scenario {
    /// Whether routes `r` and `q` share a leg or a bottleneck (every route is related to
    /// itself): when not, no aircraft of one is in front of or behind one of the other
    /// ([`crate::observation::front_of`] gives `None` both ways), whatever their positions.
    pub fn routes_related(&self, r: usize, q: usize) -> bool {
        self.related.get(r, q)
    }

    /// The bottleneck nearest to `p` (the lowest index among equally near ones), `None`
    /// without bottlenecks: the answer of a scan of every bottleneck, found on a grid of
    /// them by a search that widens until it holds a bottleneck. Every bottleneck within
    /// the radius searched is a candidate, so the nearest, found among them, is the
    /// nearest of all.
    pub fn nearest_bottleneck(&self, p: Vec2) -> Option<usize> {
        // Equally near: the lower index, as a scan in index order keeps the first.
        let keep = |best: &mut Option<(f64, usize)>, b: usize, d2: f64| {
            if best.is_none_or(|(bd, bi)| d2.total_cmp(&bd).then(b.cmp(&bi)).is_lt()) {
                *best = Some((d2, b));
            }
        };
        if self.bottlenecks.len() > NEAREST_BOTTLENECK_SCAN_UP_TO
            && p.x.is_finite()
            && p.y.is_finite()
        {
            let mut radius = self.bottleneck_grid.cell_m();
            // Past 2^40 times a cell the radius covers any scenario a file can hold.
            for _ in 0..40 {
                let mut best = None;
                self.bottleneck_grid
                    .near_each(p, radius, |b, d2| keep(&mut best, b, d2));
                if let Some((_, b)) = best {
                    return Some(b);
                }
                radius *= 2.0;
            }
        }
        let mut best = None;
        for (b, bn) in self.bottlenecks.iter().enumerate() {
            keep(&mut best, b, (p - self.waypoints[bn.waypoint].pos).norm2());
        }
        best.map(|(_, b)| b)
    }

    /// The built-in Frisco scenario (docs/study.md#1-the-scenario).
    pub fn frisco() -> Self {
        // The built-in file is covered by tests; failing here is a build defect, not input.
        #[allow(clippy::expect_used)]
        Self::from_toml_str(FRISCO_TOML, "built-in frisco").expect("built-in scenario is valid")
    }

    /// Parses and validates scenario TOML; `origin` names the source in errors.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, ScenarioError> {
        let file: ScenarioFile = toml::from_str(text).map_err(|e| ScenarioError::Parse {
            origin: origin.to_string(),
            message: e.to_string(),
        })?;
        Self::compile(file)
    }

    /// The scenario as TOML text (what a run directory records).
    pub fn to_toml(&self) -> String {
        toml::to_string(&self.source).unwrap_or_default()
    }

    fn compile(f: ScenarioFile) -> Result<Self, ScenarioError> {
        if let Some(t) = &f.traffic {
            let multiples = t.multiples.clone();
            return Self::compile_mix(f, &multiples);
        }
        if f.name.trim().is_empty() {
            return Err(invalid("name", "must not be empty"));
        }
        finite("geo.lat", f.geo.lat)?;
        finite("geo.lon", f.geo.lon)?;
        positive("timing.dt_s", f.timing.dt_s)?;
        positive("timing.horizon_s", f.timing.horizon_s)?;
        let nmac = positive("separation.nmac_m", f.separation.nmac_m)?;
        let lowc = positive("separation.lowc_m", f.separation.lowc_m)?;
        if lowc <= nmac {
            return Err(invalid(
                "separation.lowc_m",
                format!("must be greater than separation.nmac_m ({nmac}), got {lowc}"),
            ));
        }
        non_negative("separation.arrival_m", f.separation.arrival_m)?;
        if let Some(h) = f.separation.detection_sample_s {
            positive("separation.detection_sample_s", h)?;
        }
        f.disturbance
            .validate()
            .map_err(|e| invalid(format!("disturbance.{}", e.field), e.message))?;
        non_negative("spawn.base_s", f.spawn.base_s)?;
        positive("spawn.interval_s", f.spawn.interval_s)?;
        if f.spawn.slots == 0 {
            return Err(invalid("spawn.slots", "must be at least 1"));
        }
        non_negative("spawn.initial_speed_mps", f.spawn.initial_speed_mps)?;

        let wp_index = unique_names("waypoints", f.waypoints.iter().map(|w| w.name.as_str()))?;
        for (i, w) in f.waypoints.iter().enumerate() {
            finite(&format!("waypoints[{i}].x"), w.x)?;
            finite(&format!("waypoints[{i}].y"), w.y)?;
        }
        let waypoints: Vec<Waypoint> = f
            .waypoints
            .iter()
            .map(|w| Waypoint {
                name: w.name.clone(),
                pos: Vec2::new(w.x, w.y),
            })
            .collect();

        unique_names("bottlenecks", f.bottlenecks.iter().map(|b| b.name.as_str()))?;
        let mut bottlenecks = Vec::new();
        for (i, b) in f.bottlenecks.iter().enumerate() {
            let wp = *wp_index.get(b.waypoint.as_str()).ok_or_else(|| {
                invalid(
                    format!("bottlenecks[{i}].waypoint"),
                    format!("unknown waypoint \"{}\"", b.waypoint),
                )
            })?;
            if bottlenecks.iter().any(|x: &Bottleneck| x.waypoint == wp) {
                return Err(invalid(
                    format!("bottlenecks[{i}].waypoint"),
                    format!("waypoint \"{}\" is already a bottleneck", b.waypoint),
                ));
            }
            bottlenecks.push(Bottleneck {
                name: b.name.clone(),
                waypoint: wp,
            });
        }

        if f.routes.is_empty() {
            return Err(invalid("routes", "at least one route is needed"));
        }
        let route_index = unique_names("routes", f.routes.iter().map(|r| r.name.as_str()))?;
        let mut legs: Vec<(usize, usize)> = Vec::new();
        let mut geoms = Vec::new();
        for (i, r) in f.routes.iter().enumerate() {
            if r.waypoints.len() < 2 {
                return Err(invalid(
                    format!("routes[{i}].waypoints"),
                    "a route needs at least two waypoints",
                ));
            }
            let mut ids = Vec::new();
            for (j, name) in r.waypoints.iter().enumerate() {
                let id = *wp_index.get(name.as_str()).ok_or_else(|| {
                    invalid(
                        format!("routes[{i}].waypoints[{j}]"),
                        format!("unknown waypoint \"{name}\""),
                    )
                })?;
                if ids.contains(&id) {
                    return Err(invalid(
                        format!("routes[{i}].waypoints[{j}]"),
                        format!("waypoint \"{name}\" appears twice in the route"),
                    ));
                }
                ids.push(id);
            }
            let mut leg_ids = Vec::new();
            for (j, w) in ids.windows(2).enumerate() {
                if (waypoints[w[1]].pos - waypoints[w[0]].pos).norm() < 1e-6 {
                    return Err(invalid(
                        format!("routes[{i}].waypoints[{}]", j + 1),
                        "zero-length leg (two waypoints at the same position)",
                    ));
                }
                let key = (w[0], w[1]);
                let id = match legs.iter().position(|l| *l == key) {
                    Some(id) => id,
                    None => {
                        legs.push(key);
                        legs.len() - 1
                    }
                };
                leg_ids.push(id);
            }
            let points = ids.iter().map(|&w| waypoints[w].pos).collect();
            geoms.push(RouteGeom::new(ids, points, leg_ids));
        }
        let routes: Vec<Route> = f
            .routes
            .iter()
            .zip(geoms)
            .map(|(r, geom)| {
                let mut bottlenecks_along: Vec<(f64, usize)> = bottlenecks
                    .iter()
                    .enumerate()
                    .filter_map(|(b, bn)| {
                        let k = geom.waypoints.iter().position(|&w| w == bn.waypoint)?;
                        Some((geom.cum[k], b))
                    })
                    .collect();
                bottlenecks_along.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
                let tables = f.routes.len() * (legs.len() + bottlenecks.len()) * 8;
                let lookup = if tables <= LOOKUP_TABLES_MAX_BYTES {
                    let mut t = vec![f64::NAN; legs.len() + bottlenecks.len()];
                    // First occurrence, as the scans find it.
                    for (k, &l) in geom.legs.iter().enumerate().rev() {
                        t[l] = geom.cum[k];
                    }
                    for &(s, b) in bottlenecks_along.iter().rev() {
                        t[legs.len() + b] = s;
                    }
                    t
                } else {
                    Vec::new()
                };
                Route {
                    name: r.name.clone(),
                    geom,
                    bottlenecks_along,
                    lookup,
                    legs_total: legs.len(),
                }
            })
            .collect();
        let arrival = f.separation.arrival_m;
        for (i, r) in routes.iter().enumerate() {
            if r.geom.length <= arrival {
                return Err(invalid(
                    format!("routes[{i}]"),
                    format!(
                        "route length {:.1} m must exceed separation.arrival_m ({arrival} m)",
                        r.geom.length
                    ),
                ));
            }
        }

        if f.configs.is_empty() {
            return Err(invalid(
                "configs",
                "at least one aircraft configuration is needed",
            ));
        }
        for (name, c) in &f.configs {
            let p = |k: &str| format!("configs.{name}.{k}");
            let lo = non_negative(&p("speed_min_mps"), c.speed_min_mps)?;
            let hi = positive(&p("speed_max_mps"), c.speed_max_mps)?;
            if hi <= lo {
                return Err(invalid(
                    p("speed_max_mps"),
                    format!("must be greater than speed_min_mps ({lo}), got {hi}"),
                ));
            }
            positive(&p("accel_mps2"), c.accel_mps2)?;
            positive(&p("sensing_m"), c.sensing_m)?;
        }

        if f.fleets.is_empty() {
            return Err(invalid("fleets", "at least one fleet is needed"));
        }
        unique_names("fleets", f.fleets.iter().map(|x| x.name.as_str()))?;
        let mut fleets = Vec::new();
        let mut used_routes = vec![false; routes.len()];
        for (i, fl) in f.fleets.iter().enumerate() {
            if fl.routes.is_empty() {
                return Err(invalid(
                    format!("fleets[{i}].routes"),
                    "must name at least one route",
                ));
            }
            let mut rs = Vec::new();
            for (j, name) in fl.routes.iter().enumerate() {
                let r = *route_index.get(name.as_str()).ok_or_else(|| {
                    invalid(
                        format!("fleets[{i}].routes[{j}]"),
                        format!("unknown route \"{name}\""),
                    )
                })?;
                if used_routes[r] {
                    return Err(invalid(
                        format!("fleets[{i}].routes[{j}]"),
                        format!("route \"{name}\" is already flown by a fleet"),
                    ));
                }
                used_routes[r] = true;
                rs.push(r);
            }
            if fl.aircraft_per_route == 0 {
                return Err(invalid(
                    format!("fleets[{i}].aircraft_per_route"),
                    "must be at least 1",
                ));
            }
            if fl.aircraft_per_route > f.spawn.slots {
                return Err(invalid(
                    format!("fleets[{i}].aircraft_per_route"),
                    format!(
                        "{} aircraft cannot draw distinct spawn slots from spawn.slots = {}",
                        fl.aircraft_per_route, f.spawn.slots
                    ),
                ));
            }
            if !f.configs.contains_key(&fl.config) {
                return Err(invalid(
                    format!("fleets[{i}].config"),
                    format!("unknown configuration \"{}\"", fl.config),
                ));
            }
            fleets.push(Fleet {
                name: fl.name.clone(),
                routes: rs,
                aircraft_per_route: fl.aircraft_per_route,
                config: fl.config.clone(),
            });
        }

        let o = f.observation;
        let max_leg = routes
            .iter()
            .flat_map(|r| r.geom.cum.windows(2).map(|w| w[1] - w[0]))
            .fold(0.0, f64::max);
        let cfgs = || f.configs.values();
        let scale = |field: &str, v: Option<f64>, default: f64| match v {
            Some(v) => positive(&format!("observation.{field}"), v),
            None => Ok(default),
        };
        let observation = ObservationParams {
            clearance_m: match o.clearance_m {
                Some(v) => non_negative("observation.clearance_m", v)?,
                None => lowc,
            },
            waypoint_distance_scale_m: scale(
                "waypoint_distance_scale_m",
                o.waypoint_distance_scale_m,
                max_leg,
            )?,
            intruder_distance_scale_m: scale(
                "intruder_distance_scale_m",
                o.intruder_distance_scale_m,
                cfgs().map(|c| c.sensing_m).fold(0.0, f64::max),
            )?,
            speed_scale_mps: scale(
                "speed_scale_mps",
                o.speed_scale_mps,
                cfgs().map(|c| c.speed_max_mps).fold(0.0, f64::max),
            )?,
            accel_scale_mps2: scale(
                "accel_scale_mps2",
                o.accel_scale_mps2,
                cfgs().map(|c| c.accel_mps2).fold(0.0, f64::max),
            )?,
            heading_scale_deg: 180.0,
            include_follower: o.include_follower.unwrap_or(false),
            pending_follower_s: match o.pending_follower_s {
                Some(v) => non_negative("observation.pending_follower_s", v)?,
                None => 0.0,
            },
            max_intruders: match o.max_intruders {
                Some(0) => {
                    return Err(invalid(
                        "observation.max_intruders",
                        "must be at least 1, got 0",
                    ));
                }
                k => k,
            },
        };
        let nr = routes.len();
        let mut route_bottleneck = vec![None; nr * nr];
        for (r1, a) in routes.iter().enumerate() {
            for (r2, b) in routes.iter().enumerate() {
                route_bottleneck[r1 * nr + r2] = a.geom.waypoints.iter().find_map(|w| {
                    if !b.geom.waypoints.contains(w) {
                        return None;
                    }
                    bottlenecks.iter().position(|x| x.waypoint == *w)
                });
            }
        }
        let r = f.reward;
        for (k, v) in [
            ("alpha", r.alpha),
            ("speed_low_margin_mps", r.speed_low_margin_mps),
            ("speed_high_margin_mps", r.speed_high_margin_mps),
            ("psi_speed_low", r.psi_speed_low),
            ("psi_speed_high", r.psi_speed_high),
            ("psi_action_change", r.psi_action_change),
            ("psi_action_nonhold", r.psi_action_nonhold),
            ("psi_mission", r.psi_mission),
            ("psi_time", r.psi_time),
            ("truncation_penalty", r.truncation_penalty),
        ] {
            finite(&format!("reward.{k}"), v)?;
        }
        non_negative("reward.psi_progress", r.psi_progress)?;
        if non_negative("reward.nmac_penalty", r.nmac_penalty)? > MAX_NMAC_PENALTY {
            return Err(invalid(
                "reward.nmac_penalty",
                format!("must be at most {MAX_NMAC_PENALTY}, got {}", r.nmac_penalty),
            ));
        }

        let related = RouteRelation::new(&routes, &route_bottleneck);
        let bottleneck_grid = bottleneck_grid(&waypoints, &bottlenecks);
        Ok(Self {
            name: f.name.clone(),
            geo: f.geo,
            timing: f.timing,
            horizon_steps: (f.timing.horizon_s / f.timing.dt_s - 1e-9).ceil() as u32,
            separation: f.separation,
            spawn: f.spawn,
            waypoints,
            bottlenecks,
            legs,
            routes,
            configs: f.configs.clone(),
            fleets,
            reward: f.reward,
            observation,
            related,
            bottleneck_grid,
            route_bottleneck,
            disturbance: f.disturbance,
            mix: Vec::new(),
            source: f,
        })
    }

    /// A scenario under a traffic mix: the file without it at each multiple, and as the
    /// scenario itself the largest of them (so that bounds taken from it hold for every
    /// episode). Every episode must observe through as many intruder slots, so the file
    /// caps them, at no more than the smallest multiple's traffic fills.
    fn compile_mix(f: ScenarioFile, multiples: &[u32]) -> Result<Self, ScenarioError> {
        if multiples.is_empty() || multiples.len() > MAX_TRAFFIC_MIX {
            return Err(invalid(
                "traffic.multiples",
                format!(
                    "must list 1 to {MAX_TRAFFIC_MIX} multiples, got {}",
                    multiples.len()
                ),
            ));
        }
        for (i, &m) in multiples.iter().enumerate() {
            if !(1..=MAX_TRAFFIC_MULTIPLE).contains(&m) {
                return Err(invalid(
                    format!("traffic.multiples[{i}]"),
                    format!("must be from 1 to {MAX_TRAFFIC_MULTIPLE}, got {m}"),
                ));
            }
        }
        let mut plain = f.clone();
        plain.traffic = None;
        let base = Self::compile(plain)?;
        if f.observation.max_intruders.is_none() {
            return Err(invalid(
                "observation.max_intruders",
                "a traffic mix needs a cap on intruder slots, so that every episode's \
                 observation has the same size",
            ));
        }
        let mut mix: Vec<Arc<Scenario>> = Vec::with_capacity(multiples.len());
        for (i, &m) in multiples.iter().enumerate() {
            let same = multiples[..i].iter().position(|&x| x == m);
            let v = match same {
                Some(j) => Arc::clone(&mix[j]),
                None => Arc::new(base.with_traffic_times(m).map_err(|e| match e {
                    ScenarioError::Invalid { message, .. } => {
                        invalid(format!("traffic.multiples[{i}]"), message)
                    }
                    other => other,
                })?),
            };
            mix.push(v);
        }
        let slots = mix.iter().map(|v| v.max_intruders()).min().unwrap_or(0);
        if mix.iter().any(|v| v.max_intruders() != slots) {
            return Err(invalid(
                "observation.max_intruders",
                format!(
                    "must be at most {slots} (one per other aircraft at the mix's smallest \
                     traffic), so that every episode observes through as many intruder slots"
                ),
            ));
        }
        let largest = mix
            .iter()
            .max_by_key(|v| (v.aircraft_count(), v.horizon_steps))
            .map(|v| (**v).clone())
            .ok_or_else(|| invalid("traffic.multiples", "must not be empty"))?;
        Ok(Self {
            mix,
            source: f,
            ..largest
        })
    }

    /// The multiples of this scenario's traffic mix (empty: every episode flies the file's
    /// traffic).
    pub fn traffic_multiples(&self) -> &[u32] {
        self.source
            .traffic
            .as_ref()
            .map_or(&[], |t| t.multiples.as_slice())
    }

    /// Under a traffic mix, the scenario the episode of `seed` flies: the file at the
    /// multiple the seed draws (docs/dense.md#a-mix-of-densities-episode-by-episode). None
    /// without a mix (every episode flies this scenario).
    pub fn for_episode(&self, seed: u64) -> Option<&Arc<Scenario>> {
        if self.mix.is_empty() {
            return None;
        }
        let k = (crate::seed::traffic_draw(seed) % self.mix.len() as u64) as usize;
        self.mix.get(k)
    }

    /// This scenario under other disturbance levels (checked; recorded in [`Scenario::to_toml`]).
    pub fn with_disturbance(&self, d: Disturbance) -> Result<Self, ScenarioError> {
        let mut f = self.source.clone();
        f.disturbance = d;
        Self::compile(f)
    }

    /// This scenario with NMACs attributed to bottlenecks by `a`.
    pub fn with_attribution(&self, a: Attribution) -> Result<Self, ScenarioError> {
        let mut f = self.source.clone();
        f.separation.attribution = a;
        Self::compile(f)
    }

    /// This scenario with NMACs detected only every `sample_s` seconds (None: exactly).
    pub fn with_detection_sample(&self, sample_s: Option<f64>) -> Result<Self, ScenarioError> {
        let mut f = self.source.clone();
        f.separation.detection_sample_s = sample_s;
        Self::compile(f)
    }

    /// This scenario with `m` times its traffic (docs/dense.md#the-density-study): each
    /// company's aircraft per route and the launch slots `m` times the file's, so the
    /// launches keep their spacing and the launch window is `m` times as long, and the
    /// horizon longer by the window added (rounded up to whole steps), so the last aircraft
    /// launched has the time to fly that the file gives the first ones.
    pub fn with_traffic_times(&self, m: u32) -> Result<Self, ScenarioError> {
        if m == 0 {
            return Err(invalid("traffic multiple", "must be at least 1"));
        }
        let mut f = self.source.clone();
        let too_many = || invalid("traffic multiple", format!("{m} makes too many aircraft"));
        for fl in &mut f.fleets {
            fl.aircraft_per_route = fl.aircraft_per_route.checked_mul(m).ok_or_else(too_many)?;
        }
        f.spawn.slots = f.spawn.slots.checked_mul(m).ok_or_else(too_many)?;
        let added = f64::from(m - 1) * f64::from(self.source.spawn.slots) * f.spawn.interval_s;
        f.timing.horizon_s += (added / f.timing.dt_s - 1e-9).ceil().max(0.0) * f.timing.dt_s;
        Self::compile(f)
    }

    /// This scenario observed as `other` is (its scales, clearance and follower slot, written
    /// out even where `other` derives them), keeping this one's intruder cap: a policy
    /// trained on `other` then sees this layout in the units it learned in.
    pub fn with_observation_of(&self, other: &Scenario) -> Result<Self, ScenarioError> {
        let mut f = self.source.clone();
        let o = &other.observation;
        f.observation = ObservationFile {
            clearance_m: Some(o.clearance_m),
            waypoint_distance_scale_m: Some(o.waypoint_distance_scale_m),
            intruder_distance_scale_m: Some(o.intruder_distance_scale_m),
            speed_scale_mps: Some(o.speed_scale_mps),
            accel_scale_mps2: Some(o.accel_scale_mps2),
            include_follower: Some(o.include_follower),
            pending_follower_s: Some(o.pending_follower_s),
            max_intruders: self.source.observation.max_intruders,
        };
        Self::compile(f)
    }

    /// Total number of aircraft in an episode.
    pub fn aircraft_count(&self) -> usize {
        self.fleets.iter().map(Fleet::aircraft).sum()
    }

    /// Intruder slots of every observation: one per other aircraft (at least one), so an
    /// observation never needs more, or `observation.max_intruders` if fewer (`Env` pads
    /// to this; the Python spaces use it).
    pub fn max_intruders(&self) -> usize {
        let all = self.aircraft_count().saturating_sub(1).max(1);
        self.observation
            .max_intruders
            .map_or(all, |k| all.min(k as usize))
    }

    /// Index of the fleet with this name.
    pub fn fleet_index(&self, name: &str) -> Option<usize> {
        self.fleets.iter().position(|f| f.name == name)
    }

    /// The named aircraft configuration.
    pub fn config(&self, name: &str) -> Option<AircraftConfig> {
        self.configs.get(name).copied()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn with(edit: impl FnOnce(&mut String)) -> Result<Scenario, ScenarioError> {
        let mut text = FRISCO_TOML.to_string();
        edit(&mut text);
        Scenario::from_toml_str(&text, "test")
    }

    fn field_of(e: ScenarioError) -> String {
        match e {
            ScenarioError::Invalid { field, .. } => field,
            other => panic!("expected an invalid-field error, got {other}"),
        }
    }

    #[test]
    fn frisco_routes_are_10_33_km() {
        let sc = Scenario::frisco();
        assert_eq!(sc.routes.len(), 4);
        for r in &sc.routes {
            let rel = (r.geom.length - 10_330.0).abs() / 10_330.0;
            assert!(rel < 0.005, "route {} is {:.1} m", r.name, r.geom.length);
        }
        assert_eq!(sc.aircraft_count(), 20);
        assert_eq!(sc.horizon_steps, 360);
    }

    #[test]
    fn traffic_times_m_multiplies_aircraft_and_slots_and_lengthens_the_horizon_by_the_added_window()
    {
        let sc = Scenario::frisco();
        let x3 = sc.with_traffic_times(3).unwrap();
        assert_eq!(x3.aircraft_count(), 3 * sc.aircraft_count());
        assert_eq!(x3.spawn.slots, 3 * sc.spawn.slots);
        assert_eq!(x3.spawn.interval_s, sc.spawn.interval_s);
        // Two more windows of 11 slots x 5 s = 110 s, rounded up to 37 steps of 3 s.
        assert_eq!(x3.timing.horizon_s, 1080.0 + 111.0);
        assert_eq!(x3.horizon_steps, sc.horizon_steps + 37);
        assert_eq!(sc.with_traffic_times(1).unwrap().to_toml(), sc.to_toml());
        assert_eq!(
            field_of(sc.with_traffic_times(0).unwrap_err()),
            "traffic multiple"
        );
        assert_eq!(
            field_of(sc.with_traffic_times(u32::MAX).unwrap_err()),
            "traffic multiple"
        );
    }

    /// A scenario file committed in docs/experiments.
    fn read(name: &str) -> Scenario {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../docs/experiments/");
        let text = std::fs::read_to_string(format!("{path}{name}")).unwrap();
        Scenario::from_toml_str(&text, name).unwrap()
    }

    #[test]
    fn the_committed_five_times_grid_is_the_grid_at_five_times_its_traffic() {
        let x1 = read("dense-grid-4x4-steady.toml");
        let x5 = read("dense-grid-4x4-steady-x5.toml");
        assert_eq!(x5.aircraft_count(), 5 * x1.aircraft_count());
        assert_eq!(
            x5.to_toml().replacen("-x5\"", "\"", 1),
            x1.with_traffic_times(5).unwrap().to_toml()
        );
    }

    #[test]
    fn the_committed_nmac5_files_are_their_base_files_with_only_the_nmac_penalty_raised_to_5() {
        for base in ["dense-grid-4x4-steady", "dense-grid-4x4-steady-x5"] {
            let b = read(&format!("{base}.toml"));
            let p5 = read(&format!("{base}-nmac5.toml"));
            assert_eq!((b.reward.nmac_penalty, p5.reward.nmac_penalty), (1.0, 5.0));
            assert_eq!(
                p5.to_toml()
                    .replacen("-nmac5\"", "\"", 1)
                    .replacen("nmac_penalty = 5.0\n", "", 1),
                b.to_toml(),
                "{base}"
            );
        }
    }

    #[test]
    fn observation_of_another_scenario_takes_its_scales_and_follower_slot_and_keeps_the_cap() {
        let trained = with(|t| {
            t.push_str("\n[observation]\ninclude_follower = true\npending_follower_s = 10.0\n")
        })
        .unwrap();
        let layout = with(|t| {
            t.push_str("\n[observation]\nmax_intruders = 3\nwaypoint_distance_scale_m = 77.0\n")
        })
        .unwrap();
        let seen = layout.with_observation_of(&trained).unwrap();
        let (o, t) = (&seen.observation, &trained.observation);
        assert!(o.include_follower);
        assert_eq!(o.pending_follower_s, 10.0);
        assert_eq!(o.waypoint_distance_scale_m, t.waypoint_distance_scale_m);
        assert_ne!(o.waypoint_distance_scale_m, 77.0);
        assert_eq!(o.intruder_distance_scale_m, t.intruder_distance_scale_m);
        assert_eq!(o.max_intruders, Some(3));
    }

    #[test]
    fn a_route_answers_from_its_table_as_its_scan_does() {
        let sc = Scenario::frisco();
        for r in &sc.routes {
            assert!(!r.lookup.is_empty(), "Frisco's tables are small");
            let scan = Route {
                lookup: Vec::new(),
                ..r.clone()
            };
            for l in 0..sc.legs.len() + 2 {
                assert_eq!(
                    r.leg_start(l),
                    scan.leg_start(l),
                    "route {} leg {l}",
                    r.name
                );
            }
            for b in 0..sc.bottlenecks.len() + 2 {
                assert_eq!(
                    r.bottleneck_at(b),
                    scan.bottleneck_at(b),
                    "route {} bottleneck {b}",
                    r.name
                );
            }
        }
    }

    #[test]
    fn frisco_bottlenecks_sit_on_the_right_routes() {
        let sc = Scenario::frisco();
        let on = |route: usize, b: usize| sc.routes[route].bottleneck_at(b).is_some();
        // M1 on I, II; M2 on III, IV; IN on all four.
        assert!(on(0, 0) && on(1, 0) && !on(2, 0) && !on(3, 0));
        assert!(!on(0, 1) && !on(1, 1) && on(2, 1) && on(3, 1));
        assert!((0..4).all(|r| on(r, 2)));
        // Routes I and II share the legs after WP3.
        assert_eq!(sc.routes[0].geom.legs[1..], sc.routes[1].geom.legs[1..]);
        assert_ne!(sc.routes[0].geom.legs[0], sc.routes[1].geom.legs[0]);
    }

    #[test]
    fn derived_observation_scales() {
        let o = Scenario::frisco().observation;
        assert!((o.waypoint_distance_scale_m - 3500.0).abs() < 0.5);
        assert_eq!(o.intruder_distance_scale_m, 1000.0);
        assert_eq!(o.speed_scale_mps, 44.88);
        assert_eq!(o.accel_scale_mps2, 1.71);
        assert_eq!(o.clearance_m, 500.0);
    }

    #[test]
    fn unknown_waypoint_is_named() {
        let e = with(|t| *t = t.replace("\"WP1\", \"WP3\"", "\"WP1\", \"WP10\"")).unwrap_err();
        assert!(e.to_string().contains("WP10"), "{e}");
        assert_eq!(field_of(e), "routes[0].waypoints[1]");
    }

    #[test]
    fn bad_values_are_named() {
        let e =
            with(|t| *t = t.replace("speed_max_mps = 30.12", "speed_max_mps = -1.0")).unwrap_err();
        assert_eq!(field_of(e), "configs.Y.speed_max_mps");
        let e = with(|t| {
            *t = t.replace(
                "aircraft_per_route = 5\nconfig = \"Y\"",
                "aircraft_per_route = 12\nconfig = \"Y\"",
            )
        })
        .unwrap_err();
        assert_eq!(field_of(e), "fleets[1].aircraft_per_route");
        let e = with(|t| *t = t.replace("lowc_m = 500.0", "lowc_m = 50.0")).unwrap_err();
        assert_eq!(field_of(e), "separation.lowc_m");
        let e = with(|t| *t = t.replace("config = \"Y\"", "config = \"Z\"")).unwrap_err();
        assert_eq!(field_of(e), "fleets[1].config");
        let e = with(|t| *t = t.replace("routes = [\"II\", \"IV\"]", "routes = [\"II\", \"I\"]"))
            .unwrap_err();
        assert_eq!(field_of(e), "fleets[1].routes[1]");
    }

    #[test]
    fn an_intruder_cap_of_zero_is_refused_and_a_cap_bounds_the_slots() {
        let e = with(|t| t.push_str("\n[observation]\nmax_intruders = 0\n")).unwrap_err();
        assert_eq!(field_of(e), "observation.max_intruders");
        let sc = with(|t| t.push_str("\n[observation]\nmax_intruders = 3\n")).unwrap();
        assert_eq!(
            (sc.max_intruders(), Scenario::frisco().max_intruders()),
            (3, 19)
        );
    }

    #[test]
    fn an_nmac_penalty_outside_zero_to_a_thousand_is_refused_and_one_is_the_papers() {
        assert_eq!(Scenario::frisco().reward.nmac_penalty, 1.0);
        for bad in ["-1.0", "1001.0", "nan"] {
            let e = with(|t| {
                *t = t.replace("[reward]\n", &format!("[reward]\nnmac_penalty = {bad}\n"))
            })
            .unwrap_err();
            assert_eq!(field_of(e), "reward.nmac_penalty", "{bad}");
        }
        let sc = with(|t| *t = t.replace("[reward]\n", "[reward]\nnmac_penalty = 5.0\n")).unwrap();
        assert_eq!(sc.reward.nmac_penalty, 5.0);
    }

    #[test]
    fn parse_errors_name_the_key() {
        let e = with(|t| *t = t.replace("dt_s = 3.0", "dt_s = \"three\"")).unwrap_err();
        let msg = e.to_string();
        assert!(matches!(e, ScenarioError::Parse { .. }));
        assert!(msg.contains("dt_s"), "{msg}");
        let e = with(|t| *t = t.replace("dt_s = 3.0", "dt_s = 3.0\ndt = 1.0")).unwrap_err();
        assert!(e.to_string().contains("dt"), "{e}");
    }

    #[test]
    fn three_fleets_need_no_code_change() {
        let sc = with(|t| {
            *t = t.replace(
                "[[fleets]]\nname = \"B\"\nroutes = [\"II\", \"IV\"]",
                "[[fleets]]\nname = \"C\"\nroutes = [\"IV\"]\naircraft_per_route = 3\nconfig = \"X\"\n\n[[fleets]]\nname = \"B\"\nroutes = [\"II\"]",
            )
        })
        .unwrap();
        assert_eq!(sc.fleets.len(), 3);
        assert_eq!(sc.aircraft_count(), 10 + 3 + 5);
    }

    #[test]
    fn round_trips_through_toml() {
        let sc = Scenario::frisco();
        let again = Scenario::from_toml_str(&sc.to_toml(), "round trip").unwrap();
        assert_eq!(again.routes.len(), sc.routes.len());
        assert_eq!(again.aircraft_count(), sc.aircraft_count());
    }

    /// The committed mix file, and its text without the `[traffic]` table.
    fn mix_and_plain() -> (Scenario, Scenario) {
        let mix = read("dense-grid-4x4-steady-mix-nmac5.toml");
        let text = mix.to_toml();
        let plain = text[..text.find("[traffic]").unwrap()].to_string();
        (mix, Scenario::from_toml_str(&plain, "plain").unwrap())
    }

    #[test]
    fn a_traffic_mix_flies_each_episode_at_the_multiple_its_seed_draws_and_is_bounded_by_the_largest()
     {
        let (mix, plain) = mix_and_plain();
        assert_eq!(mix.traffic_multiples(), &[1, 5]);
        assert!(plain.traffic_multiples().is_empty() && plain.for_episode(3).is_none());
        let x5 = plain.with_traffic_times(5).unwrap();
        // The scenario itself bounds every episode: the 5x one's aircraft and steps.
        assert_eq!(mix.aircraft_count(), x5.aircraft_count());
        assert_eq!(mix.horizon_steps, x5.horizon_steps);
        let (one, five) = (plain.to_toml(), x5.to_toml());
        let mut at = [0, 0];
        for seed in 0..400 {
            let ep = mix.for_episode(seed).unwrap().to_toml();
            at[usize::from(ep == five)] += 1;
            assert!(
                ep == one || ep == five,
                "seed {seed} flies neither multiple"
            );
            assert_eq!(mix.for_episode(seed).unwrap().max_intruders(), 8);
        }
        // Equally likely: 200 of 400 each, give or take 3 standard deviations (30).
        assert!(at.iter().all(|&n| (170..=230).contains(&n)), "{at:?}");
        // The mix travels as text (an actor's session start) and draws the same.
        let again = Scenario::from_toml_str(&mix.to_toml(), "round trip").unwrap();
        for seed in 0..50 {
            assert_eq!(
                again.for_episode(seed).unwrap().to_toml(),
                mix.for_episode(seed).unwrap().to_toml()
            );
        }
    }

    #[test]
    fn the_committed_mix_files_are_the_nmac5_grid_with_only_a_traffic_mix_added() {
        let base = read("dense-grid-4x4-steady-nmac5.toml").to_toml();
        for (name, multiples) in [
            ("dense-grid-4x4-steady-mix-nmac5", &[1, 5][..]),
            (
                "dense-grid-4x4-steady-mix-balanced-nmac5",
                &[1, 1, 1, 1, 1, 5][..],
            ),
        ] {
            let mix = read(&format!("{name}.toml"));
            assert_eq!(mix.traffic_multiples(), multiples, "{name}");
            let text = mix.to_toml();
            let plain = &text[..text.find("[traffic]").unwrap()];
            assert_eq!(
                plain
                    .replacen(name, "dense-grid-4x4-steady-nmac5", 1)
                    .trim_end(),
                base.trim_end()
            );
        }
    }

    #[test]
    fn a_traffic_mix_names_the_field_it_cannot_take() {
        let (mix, _) = mix_and_plain();
        let text = mix.to_toml();
        let with = |line: &str| text.replace("multiples = [1, 5]", line);
        let bad = |t: String| field_of(Scenario::from_toml_str(&t, "t").unwrap_err());
        assert_eq!(bad(with("multiples = []")), "traffic.multiples");
        assert_eq!(bad(with("multiples = [1, 0]")), "traffic.multiples[1]");
        assert_eq!(bad(with("multiples = [5, 101]")), "traffic.multiples[1]");
        let seventeen = format!("multiples = [{}]", ["1"; 17].join(", "));
        assert_eq!(bad(with(&seventeen)), "traffic.multiples");
        // Without a cap on intruder slots, or one the 1x traffic cannot fill, episodes
        // would observe through different numbers of slots.
        assert_eq!(
            bad(text.replace("max_intruders = 8\n", "")),
            "observation.max_intruders"
        );
        assert_eq!(
            bad(text.replace("max_intruders = 8", "max_intruders = 60")),
            "observation.max_intruders"
        );
        assert!(matches!(
            Scenario::from_toml_str(&with("multiples = [1]\nweights = [1]"), "t"),
            Err(ScenarioError::Parse { .. })
        ));
    }
}
