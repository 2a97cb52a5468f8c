//! One episode of the shared airspace: spawning, stepping, NMACs, arrivals, truncation,
//! rewards and observations.
//!
//! [`Env::step`] takes one action per aircraft and advances Δt. Results of the step (rewards of
//! the aircraft that acted, NMAC events, who ended) and the observations for the next decision
//! are left in the environment for the caller to read; nothing is allocated per step.

use std::sync::Arc;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::Action;
pub use crate::aircraft::{AircraftState, Outcome, Status};
use crate::disturbance::episode::{DisturbanceState, Report};
use crate::draws::{Draws, launch_slots};
use crate::dynamics::{MotionInput, StepMotion, integrate};
use crate::geometry::Vec2;
use crate::neighbours::{CUT_MARGIN, Grid, Neighbours};
use crate::observation::{
    FEATURES, Front, Kin, Normaliser, front_given, front_of, next_bottleneck,
};
use crate::reward::{RewardTerms, StepFacts, terms};
use crate::scenario::{AircraftConfig, Attribution, Scenario};
use crate::separation::{first_breach, sampled_breach};

/// One near mid-air collision.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct NmacEvent {
    /// Episode time the pair first came closer than d_NMAC.
    pub t_s: f64,
    /// The two aircraft (lower index first).
    pub aircraft: (usize, usize),
    /// Their fleets, in the same order.
    pub fleets: (usize, usize),
    /// Closest approach distance within the step.
    pub d_min_m: f64,
    /// Bottleneck nearest to the pair's midpoint at the closest approach (None if the
    /// scenario has none).
    pub bottleneck: Option<usize>,
    /// The midpoint at the closest approach.
    pub midpoint: Vec2,
}

/// An intruder in front of an ownship (or its follower), as the rule-based policy reads it.
#[derive(Debug, Clone, Copy)]
pub struct FrontEntry {
    /// The other aircraft.
    pub id: usize,
    /// Euclidean distance, metres.
    pub dist: f64,
    /// Why it is in front and the along-path gap.
    pub front: Front,
}

/// The simulator state of one episode, with reusable per-step buffers.
#[derive(Debug, Clone)]
pub struct Env {
    sc: Arc<Scenario>,
    cfg: Vec<AircraftConfig>,
    norm: Normaliser,
    ac: Vec<AircraftState>,
    step: u32,
    t: f64,
    k: usize,
    // results of the last step
    acted: Vec<bool>,
    reward: Vec<RewardTerms>,
    step_events: std::ops::Range<usize>,
    events: Vec<NmacEvent>,
    // observations for the next decision
    own: Vec<[f32; FEATURES]>,
    intr: Vec<[f32; FEATURES]>,
    front: Vec<FrontEntry>,
    n_front: Vec<usize>,
    n_intr: Vec<usize>,
    follower: Vec<Option<FrontEntry>>,
    fleet_active: Vec<Vec<usize>>,
    // scratch
    motion: Vec<StepMotion>,
    present: Vec<usize>,
    breaches: Vec<(f64, usize, usize, crate::separation::Breach)>,
    nmac_now: Vec<bool>,
    prev: Vec<Action>,
    alive: Vec<usize>,
    /// How aircraft near another are found (docs/dense.md).
    neighbours: Neighbours,
    /// The alive aircraft's true positions, cells [`Env::cell_m`] wide.
    grid: Grid,
    /// The alive aircraft as others see them (disturbed reports), cells as wide.
    grid_seen: Grid,
    /// The aircraft present during a step, cells as wide as a pair's reach over it.
    grid_present: Grid,
    /// The grids' cell width: the smallest radius a neighbour is looked for at (a sensing
    /// range or the LoWC distance).
    cell_m: f64,
    /// Candidate pairs of the NMAC search (scratch).
    pairs: Vec<(usize, usize)>,
    /// The candidates one observation looks at, with their squared distances (scratch).
    near: Vec<(usize, f64)>,
    /// One aircraft's front intruders in range, before the nearest k are kept (scratch).
    in_front: Vec<FrontEntry>,
    /// Per route, the earliest spawn time of its aircraft not yet launched.
    next_spawn: Vec<f64>,
    /// Per route, its aircraft in launch order (spawn time, then id): the launched ones are
    /// always a prefix, so a step looks at the next few only, not at every pending aircraft.
    launch_order: Vec<Vec<usize>>,
    /// Per route, where its not-yet-launched aircraft start in `launch_order`.
    launch_next: Vec<usize>,
    /// Aircraft not yet launched.
    pending: usize,
    /// The aircraft that decided in the last step (active at its start), in id order.
    acted_ids: Vec<usize>,
    /// Aircraft launching in this step (scratch).
    launches: Vec<usize>,
    /// Commands in force this step (the decided ones unless a command delay holds them).
    applied: Vec<Action>,
    /// Fraction of its route each aircraft flew in the last step.
    progress: Vec<f64>,
    /// Step-relative detection times of the step (sampled detection only).
    samples: Vec<f64>,
    /// Present when the scenario has disturbances.
    dist: Option<DisturbanceState>,
    /// Per fleet, the weight of its progress reward (1: the scenario's ψp).
    progress_scale: Vec<f64>,
    /// The scenario with a traffic mix this environment was made for: each reset flies
    /// the multiple its seed draws ([`Scenario::for_episode`]), which `sc` then is.
    mixed: Option<Arc<Scenario>>,
}

/// Airspeed at launch: the initial speed, or in wind the airspeed that gives it as ground
/// speed (so launches keep their spacing in ground terms).
fn launch_speed(
    initial: f64,
    dist: &Option<DisturbanceState>,
    route: usize,
    cfg: &AircraftConfig,
) -> f64 {
    let w = dist.as_ref().map_or(0.0, |d| d.wind(route));
    if w == 0.0 {
        initial
    } else {
        (initial - w).clamp(cfg.speed_min_mps, cfg.speed_max_mps)
    }
}

impl Env {
    /// An environment for `sc` where fleet `f` flies configuration `configs[f]`.
    ///
    /// # Panics
    /// If `configs` does not have one entry per fleet (a caller bug, not input).
    pub fn new(sc: Arc<Scenario>, configs: Vec<AircraftConfig>) -> Self {
        assert_eq!(
            configs.len(),
            sc.fleets.len(),
            "one configuration per fleet"
        );
        let routes = sc.routes.len();
        let mut ac = Vec::new();
        for (f, fleet) in sc.fleets.iter().enumerate() {
            for &r in &fleet.routes {
                for _ in 0..fleet.aircraft_per_route {
                    ac.push(AircraftState {
                        fleet: f,
                        route: r,
                        spawn_s: f64::INFINITY,
                        status: Status::Pending,
                        s: 0.0,
                        v: 0.0,
                        accel: 0.0,
                        last_action: Action::Hold,
                        pos: sc.routes[r].geom.points[0],
                        leg: 0,
                        end_s: f64::NAN,
                    });
                }
            }
        }
        let n = ac.len();
        let k = sc.max_intruders();
        let norm = Normaliser::new(&sc.observation);
        let nf = sc.fleets.len();
        // Cells as wide as the smallest radius asked: a query for a wider one (the sensing
        // range) takes more rings of cells, rather than every query taking the widest.
        let cell_m = configs
            .iter()
            .map(|c| c.sensing_m)
            .fold(sc.separation.lowc_m, f64::min);
        Self {
            cfg: configs,
            norm,
            ac,
            step: 0,
            t: 0.0,
            k,
            acted: vec![false; n],
            reward: vec![RewardTerms::default(); n],
            step_events: 0..0,
            events: Vec::new(),
            own: vec![[0.0; FEATURES]; n],
            intr: vec![[0.0; FEATURES]; n * k],
            front: vec![
                FrontEntry {
                    id: 0,
                    dist: 0.0,
                    front: Front {
                        kind: crate::observation::FrontKind::SharedLeg,
                        gap: 0.0
                    }
                };
                n * k
            ],
            n_front: vec![0; n],
            n_intr: vec![0; n],
            follower: vec![None; n],
            fleet_active: vec![Vec::new(); nf],
            motion: vec![StepMotion::default(); n],
            present: Vec::with_capacity(n),
            breaches: Vec::new(),
            nmac_now: vec![false; n],
            prev: vec![Action::Hold; n],
            alive: Vec::with_capacity(n),
            neighbours: Neighbours::default(),
            grid: Grid::default(),
            grid_seen: Grid::default(),
            grid_present: Grid::default(),
            cell_m,
            pairs: Vec::new(),
            near: Vec::new(),
            in_front: Vec::new(),
            next_spawn: vec![f64::INFINITY; routes],
            launch_order: vec![Vec::new(); routes],
            launch_next: vec![0; routes],
            pending: 0,
            acted_ids: Vec::new(),
            launches: Vec::new(),
            applied: vec![Action::Hold; n],
            progress: vec![0.0; n],
            samples: Vec::new(),
            dist: (!sc.disturbance.is_none())
                .then(|| DisturbanceState::new(sc.disturbance, n, routes)),
            progress_scale: vec![1.0; nf],
            mixed: (!sc.traffic_multiples().is_empty()).then(|| Arc::clone(&sc)),
            sc,
        }
    }

    /// Under a traffic mix, makes this the environment of the scenario the episode of
    /// `seed` flies, keeping the settings made after [`Env::new`].
    fn fly_traffic_of(&mut self, seed: u64) {
        let Some(v) = self.mixed.as_ref().and_then(|m| m.for_episode(seed)) else {
            return;
        };
        if Arc::ptr_eq(v, &self.sc) {
            return;
        }
        let mut e = Env::new(Arc::clone(v), std::mem::take(&mut self.cfg));
        e.neighbours = self.neighbours;
        e.progress_scale = std::mem::take(&mut self.progress_scale);
        e.mixed = self.mixed.take();
        *self = e;
    }

    /// Starts a new episode whose spawn times are drawn from `seed` (and under a traffic
    /// mix, its traffic: the aircraft, launch slots and horizon then change with the seed).
    pub fn reset(&mut self, seed: u64) {
        self.reset_drawn(seed, None);
    }

    /// Starts the episode of `seed` with `draws`' launch slots and winds in place of the
    /// seed's own (the rest of what the seed decides, such as position noise, is kept):
    /// `reset_with(seed, &Draws::of_seed(sc, seed))` is `reset(seed)`.
    ///
    /// # Panics
    /// If `draws` do not fit the scenario ([`Draws::validate`] them first), or the scenario
    /// mixes traffic multiples (whose seeds pick the scenario): caller bugs.
    pub fn reset_with(&mut self, seed: u64, draws: &Draws) {
        assert!(self.mixed.is_none(), "explicit draws under a traffic mix");
        if let Err(e) = draws.validate(&self.sc) {
            panic!("draws that do not fit the scenario: {e}");
        }
        self.reset_drawn(seed, Some(draws));
    }

    fn reset_drawn(&mut self, seed: u64, draws: Option<&Draws>) {
        self.fly_traffic_of(seed);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let spawn = self.sc.spawn;
        let mut i = 0;
        let mut group = 0;
        for fleet in &self.sc.fleets {
            for _ in &fleet.routes {
                let own;
                let ks = match draws {
                    Some(d) => &d.slots[group],
                    None => {
                        own = launch_slots(&mut rng, spawn.slots, fleet.aircraft_per_route);
                        &own
                    }
                };
                for &k in ks {
                    self.ac[i].spawn_s = spawn.base_s + spawn.interval_s * f64::from(k);
                    i += 1;
                }
                group += 1;
            }
        }
        if let Some(d) = &mut self.dist {
            d.reset(seed);
            if let Some(dr) = draws {
                d.set_winds(&dr.wind_mps);
            }
        }
        for a in &mut self.ac {
            a.status = Status::Pending;
            a.s = 0.0;
            a.v = launch_speed(
                spawn.initial_speed_mps,
                &self.dist,
                a.route,
                &self.cfg[a.fleet],
            );
            a.accel = 0.0;
            a.last_action = Action::Hold;
            a.pos = self.sc.routes[a.route].geom.points[0];
            a.leg = 0;
            a.end_s = f64::NAN;
            if a.spawn_s <= 0.0 {
                a.status = Status::Active;
            }
        }
        self.step = 0;
        self.t = 0.0;
        self.events.clear();
        self.step_events = 0..0;
        self.acted.fill(false);
        self.acted_ids.clear();
        self.order_launches();
        self.observe(false);
    }

    /// Sorts each route's aircraft into launch order and counts those not yet launched
    /// (after a reset or a staging: the only changes of status outside a step).
    fn order_launches(&mut self) {
        for l in &mut self.launch_order {
            l.clear();
        }
        for (i, a) in self.ac.iter().enumerate() {
            self.launch_order[a.route].push(i);
        }
        let ac = &self.ac;
        for l in &mut self.launch_order {
            l.sort_by(|&x, &y| ac[x].spawn_s.total_cmp(&ac[y].spawn_s).then(x.cmp(&y)));
        }
        self.launch_next.fill(0);
        self.pending = ac.iter().filter(|a| a.status == Status::Pending).count();
    }

    /// Moves each route's start of not-yet-launched aircraft past those that launched, and
    /// notes the earliest spawn time still to come on it.
    fn skip_launched(&mut self) {
        for (r, order) in self.launch_order.iter().enumerate() {
            let next = &mut self.launch_next[r];
            while *next < order.len() && self.ac[order[*next]].status != Status::Pending {
                *next += 1;
            }
            self.next_spawn[r] = order
                .get(*next)
                .map_or(f64::INFINITY, |&i| self.ac[i].spawn_s);
        }
    }

    /// Puts the listed aircraft `(id, s, v)` in flight and parks every other one (never
    /// spawns): for hand-made situations in tests and tools.
    pub fn stage(&mut self, flying: &[(usize, f64, f64)]) {
        for a in &mut self.ac {
            a.status = Status::Pending;
            a.spawn_s = f64::INFINITY;
        }
        for &(id, s, v) in flying {
            let geom = &self.sc.routes[self.ac[id].route].geom;
            let a = &mut self.ac[id];
            a.status = Status::Active;
            a.spawn_s = 0.0;
            a.s = s;
            a.v = v;
            a.leg = geom.leg_at(s);
            a.pos = geom.pos_on_leg(a.leg, s);
            a.accel = 0.0;
            a.last_action = Action::Hold;
        }
        self.order_launches();
        self.observe(false);
    }

    /// Advances one decision step. `actions[i]` is used for every active aircraft `i`.
    ///
    /// # Panics
    /// If `actions` is shorter than the number of aircraft (a caller bug).
    pub fn step(&mut self, actions: &[Action]) {
        assert!(actions.len() >= self.ac.len(), "one action per aircraft");
        let sc = Arc::clone(&self.sc);
        let dt = sc.timing.dt_s;
        let t0 = self.t;
        let nmac_m = sc.separation.nmac_m;

        // 1. Motion of everyone present during the step: the active aircraft and those
        // launching, in id order (the pair search and its tie-breaks rely on it).
        for &i in &self.present {
            self.acted[i] = false;
        }
        self.launches.clear();
        for (order, &next) in self.launch_order.iter().zip(&self.launch_next) {
            let due = order[next..]
                .iter()
                .take_while(|&&i| self.ac[i].spawn_s <= t0 + dt);
            self.launches.extend(due);
        }
        self.launches.sort_unstable();
        debug_assert!(
            self.launches.len() <= self.pending,
            "launching only pending aircraft"
        );
        self.pending = self.pending.saturating_sub(self.launches.len());
        merge_sorted(&self.alive, &self.launches, &mut self.present);
        self.acted_ids.clear();
        for &i in &self.present {
            let (a, action) = (&mut self.ac[i], actions[i]);
            let t_on = match a.status {
                Status::Active => 0.0,
                Status::Pending => {
                    a.s = 0.0;
                    // Launches keep their spacing in ground terms: in wind an aircraft
                    // launches at the initial *ground* speed.
                    a.v = launch_speed(
                        sc.spawn.initial_speed_mps,
                        &self.dist,
                        a.route,
                        &self.cfg[a.fleet],
                    );
                    a.pos = sc.routes[a.route].geom.points[0];
                    a.leg = 0;
                    a.spawn_s - t0
                }
                _ => continue,
            };
            let cfg = &self.cfg[a.fleet];
            let accel = if t_on == 0.0 {
                self.acted[i] = true;
                self.acted_ids.push(i);
                self.applied[i] = match &mut self.dist {
                    Some(d) => d.command(i, self.step, action),
                    None => action,
                };
                self.applied[i].accel(cfg.accel_mps2)
            } else {
                0.0
            };
            let route = &sc.routes[a.route].geom;
            let wind = self.dist.as_ref().map_or(0.0, |d| d.wind(a.route));
            let mut input = MotionInput {
                s: a.s,
                v: a.v,
                a: accel,
                vmin: cfg.speed_min_mps,
                vmax: cfg.speed_max_mps,
                t_on,
                dt,
                s_arrive: route.length - sc.separation.arrival_m,
            };
            if wind != 0.0 {
                // Integrate ground speed (airspeed + wind, never below 0), then convert back.
                input.vmin = (input.vmin + wind).max(0.0);
                input.vmax = (input.vmax + wind).max(0.0);
                input.v = (input.v + wind).clamp(input.vmin, input.vmax);
            }
            let mut m = integrate(route, input);
            if wind != 0.0 {
                m.v_end = (m.v_end - wind).clamp(cfg.speed_min_mps, cfg.speed_max_mps);
            }
            self.motion[i] = m;
        }

        // 2. Separation over the step (exactly, or at the sampling times), for pairs that
        // could come close at all.
        self.samples.clear();
        if let Some(h) = sc.separation.detection_sample_s {
            let mut k = (t0 / h + 1e-9).floor() + 1.0;
            while k * h <= t0 + dt + 1e-9 {
                self.samples.push(k * h - t0);
                k += 1.0;
            }
        }
        let sampled = sc.separation.detection_sample_s.is_some();
        self.breaches.clear();
        let on_grid = self.neighbours.grid_for(self.present.len());
        let mut reach_max = 0.0;
        if on_grid {
            // No pair farther apart than d_NMAC plus both travels can breach.
            let travel = self
                .present
                .iter()
                .map(|&i| self.motion[i].travel(self.ac[i].s))
                .fold(0.0, f64::max);
            reach_max = nmac_m + 2.0 * travel;
            let (ac, motion) = (&self.ac, &self.motion);
            // A hair wider than the reach, so two cells apart is strictly out of reach.
            self.grid_present.build(
                reach_max * (1.0 + CUT_MARGIN),
                self.present
                    .iter()
                    .filter(|&&i| motion[i].len > 0)
                    .map(|&i| (i, ac[i].pos)),
            );
        }
        // Every pair (i < j) of aircraft that move during the step, from the grid's pairs
        // or all of them; one loop over them keeps the test inline.
        let mut pairs = std::mem::take(&mut self.pairs);
        pairs.clear();
        if on_grid {
            self.grid_present.pairs(reach_max, &mut pairs);
        } else {
            for (pi, &i) in self.present.iter().enumerate() {
                if self.motion[i].len > 0 {
                    pairs.extend(self.present[pi + 1..].iter().map(|&j| (i, j)));
                }
            }
        }
        for &(i, j) in &pairs {
            let (mi, mj) = (&self.motion[i], &self.motion[j]);
            if mj.len == 0 {
                continue;
            }
            let reach = nmac_m + mi.travel(self.ac[i].s) + mj.travel(self.ac[j].s);
            if (self.ac[i].pos - self.ac[j].pos).norm2() >= reach * reach {
                continue;
            }
            let breach = if sampled {
                sampled_breach(mi.segments(), mj.segments(), nmac_m, &self.samples)
            } else {
                first_breach(mi.segments(), mj.segments(), nmac_m)
            };
            if let Some(b) = breach {
                self.breaches.push((b.t_entry, i, j, b));
            }
        }
        self.pairs = pairs;
        self.breaches
            .sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
        for &i in &self.present {
            self.nmac_now[i] = false;
        }
        let first_event = self.events.len();
        for &(t_entry, i, j, b) in &self.breaches {
            if self.nmac_now[i] || self.nmac_now[j] {
                continue;
            }
            self.nmac_now[i] = true;
            self.nmac_now[j] = true;
            let bottleneck = match sc.separation.attribution {
                Attribution::Nearest => sc.nearest_bottleneck(b.midpoint),
                Attribution::Routes => {
                    sc.route_bottleneck[self.ac[i].route * sc.routes.len() + self.ac[j].route]
                }
            };
            self.events.push(NmacEvent {
                t_s: t0 + t_entry,
                aircraft: (i, j),
                fleets: (self.ac[i].fleet, self.ac[j].fleet),
                d_min_m: b.d_min,
                bottleneck,
                midpoint: b.midpoint,
            });
        }
        self.step_events = first_event..self.events.len();

        // 3. Apply the motion; remove NMACs and arrivals.
        self.step += 1;
        self.t = t0 + dt;
        let truncate = self.step >= sc.horizon_steps;
        for &i in &self.present {
            let m = &self.motion[i];
            let a = &mut self.ac[i];
            if self.acted[i] {
                self.prev[i] = a.last_action;
                a.last_action = actions[i];
                a.accel = self.applied[i].accel(self.cfg[a.fleet].accel_mps2);
            }
            a.status = Status::Active;
            self.progress[i] = (m.s_end - a.s) / sc.routes[a.route].geom.length;
            a.s = m.s_end;
            a.v = m.v_end;
            let geom = &sc.routes[a.route].geom;
            a.leg = geom.leg_at(a.s);
            a.pos = geom.pos_on_leg(a.leg, a.s);
            if self.nmac_now[i] {
                a.status = Status::Done(Outcome::Nmac);
                a.end_s = self.events[self.step_events.clone()]
                    .iter()
                    .find(|e| e.aircraft.0 == i || e.aircraft.1 == i)
                    .map_or(self.t, |e| e.t_s);
            } else if m.arrived {
                a.status = Status::Done(Outcome::Success);
                a.end_s = t0 + m.t_off;
            }
        }

        // 4. Distances at the end of the step among those still flying, then rewards.
        let (present, ac) = (&self.present, &self.ac);
        self.alive.clear();
        self.alive.extend(
            present
                .iter()
                .copied()
                .filter(|&i| ac[i].status == Status::Active),
        );
        self.index_alive();
        let on_grid = self.neighbours.grid_for(self.alive.len());
        for &i in &self.present {
            if !self.acted[i] {
                continue;
            }
            let a = &self.ac[i];
            let own_alive = a.status == Status::Active;
            // Beyond the LoWC distance the closest distance gives no reward term, so the
            // aircraft within it decide it.
            let closest2 = if on_grid {
                self.grid.nearest_d2(a.pos, sc.separation.lowc_m, i)
            } else {
                self.alive
                    .iter()
                    .filter(|&&j| j != i)
                    .map(|&j| (a.pos - self.ac[j].pos).norm2())
                    .fold(f64::INFINITY, f64::min)
            };
            let facts = StepFacts {
                nmac: self.nmac_now[i],
                closest_m: closest2.sqrt(),
                speed_mps: a.v,
                action: actions[i],
                prev_action: self.prev[i],
                arrived: a.status == Status::Done(Outcome::Success),
                truncated: truncate && own_alive,
                progress: self.progress[i] * self.progress_scale[a.fleet],
            };
            self.reward[i] = terms(&sc.reward, &sc.separation, &self.cfg[a.fleet], &facts);
        }

        // 5. Truncation at the horizon.
        let fresh = !truncate;
        if truncate {
            for a in &mut self.ac {
                if matches!(a.status, Status::Active | Status::Pending) {
                    a.status = Status::Done(Outcome::Truncated);
                    a.end_s = self.t;
                }
            }
            self.pending = 0;
        }
        self.observe(fresh);
    }

    /// Lists the active aircraft (looking at every aircraft: after a reset, a staging or
    /// the horizon) and indexes their positions.
    fn refresh_distances(&mut self) {
        let n = self.ac.len();
        self.alive.clear();
        self.alive
            .extend((0..n).filter(|&i| self.ac[i].status == Status::Active));
        self.index_alive();
    }

    /// Indexes the positions of the active aircraft listed in `alive`.
    fn index_alive(&mut self) {
        if self.neighbours.grid_for(self.alive.len()) {
            let ac = &self.ac;
            self.grid
                .build(self.cell_m, self.alive.iter().map(|&i| (i, ac[i].pos)));
        }
    }

    /// Finds neighbours with `n` from now on; every choice gives the same episodes
    /// (`sim/tests/neighbours.rs`).
    pub fn set_neighbours(&mut self, n: Neighbours) {
        self.neighbours = n;
        self.refresh_distances();
    }

    /// Recomputes every active aircraft's observation, front list and follower.
    /// `distances_fresh`: [`Env::refresh_distances`] already ran for the current states.
    fn observe(&mut self, distances_fresh: bool) {
        if !distances_fresh {
            self.refresh_distances();
        }
        self.skip_launched();
        let sc = &*self.sc;
        let k = self.k;
        // What aircraft see of each other: the truth, or the disturbed reports.
        let reports: Option<&[Report]> = match &mut self.dist {
            Some(d) if !d.levels.observes_exactly() => {
                d.report(self.step, &self.ac, sc);
                Some(&d.reports)
            }
            _ => None,
        };
        let on_grid = self.neighbours.grid_for(self.alive.len());
        if let (Some(r), true) = (reports, on_grid) {
            self.grid_seen
                .build(self.cell_m, self.alive.iter().map(|&j| (j, r[j].pos)));
        }
        let mut in_front = std::mem::take(&mut self.in_front);
        let mut near = std::mem::take(&mut self.near);
        let ac = &self.ac;
        let seen = |j: usize| match reports {
            Some(r) => r[j],
            None => {
                let b = &ac[j];
                Report {
                    pos: b.pos,
                    s: b.s,
                    leg: b.leg,
                    v: b.v,
                    accel: b.accel,
                }
            }
        };
        // The aircraft active at the last observation are the only ones whose lists can
        // be non-empty: clear theirs, then list the active ones by fleet.
        for list in &mut self.fleet_active {
            for &i in list.iter() {
                self.n_front[i] = 0;
                self.n_intr[i] = 0;
                self.follower[i] = None;
            }
            list.clear();
        }
        for &i in &self.alive {
            self.fleet_active[ac[i].fleet].push(i);
        }
        let clearance = sc.observation.clearance_m;
        let pending_s = sc.observation.pending_follower_s;
        for &o in &self.alive {
            let a = &ac[o];
            let geom = &sc.routes[a.route].geom;
            let d_wp = geom.cum[a.leg + 1] - a.s;
            self.own[o] = self.norm.ownship(d_wp, a.v, geom.heading[a.leg], a.accel);
            let ko = Kin {
                id: o,
                route: a.route,
                leg: a.leg,
                s: a.s,
            };
            let next_o = next_bottleneck(sc, &ko);
            let sensing = self.cfg[a.fleet].sensing_m;
            let r2 = sensing.powi(2);
            let base = o * k;
            let mut follower: Option<FrontEntry> = None;
            // The candidates in range (a distance that is not a number too, as before the
            // grid) on a route related to o's, with their squared distances (the grid hands
            // them over as computed below). Neither in front nor behind when o's and j's
            // routes share nothing.
            let wanted = |j: usize, d2: f64| {
                j != o && (d2 <= r2 || d2.is_nan()) && sc.routes_related(a.route, ac[j].route)
            };
            near.clear();
            let mut gather = |j: usize, d2: f64| {
                if wanted(j, d2) {
                    near.push((j, d2));
                }
            };
            match (on_grid, reports) {
                (false, Some(r)) => {
                    for &j in &self.alive {
                        gather(j, (a.pos - r[j].pos).norm2());
                    }
                }
                (false, None) => {
                    for &j in &self.alive {
                        gather(j, (a.pos - ac[j].pos).norm2());
                    }
                }
                (true, Some(_)) => self.grid_seen.near_each(a.pos, sensing, gather),
                (true, None) => self.grid.near_each(a.pos, sensing, gather),
            }
            for &(j, d2) in &near {
                let b = seen(j);
                let kj = Kin {
                    id: j,
                    route: ac[j].route,
                    leg: b.leg,
                    s: b.s,
                };
                if let Some(front) = front_given(sc, &ko, next_o, &kj, clearance) {
                    in_front.push(FrontEntry {
                        id: j,
                        dist: d2.sqrt(),
                        front,
                    });
                } else if let Some(front) = front_of(sc, &kj, &ko, clearance)
                    // Equal gaps: the lower index, whatever order the candidates came in.
                    && follower.is_none_or(|f| {
                        front.gap < f.front.gap || (front.gap == f.front.gap && j < f.id)
                    })
                {
                    follower = Some(FrontEntry {
                        id: j,
                        dist: d2.sqrt(),
                        front,
                    });
                }
            }
            // Closest first; ties by id keep the order deterministic. The nearest k keep a
            // slot (all of them unless the scenario caps the slots).
            in_front.sort_unstable_by(|x, y| x.dist.total_cmp(&y.dist).then(x.id.cmp(&y.id)));
            let count = in_front.len().min(k);
            self.front[base..base + count].copy_from_slice(&in_front[..count]);
            in_front.clear();
            let list = &self.front[base..base + count];
            for (slot, e) in list.iter().enumerate() {
                let b = seen(e.id);
                let hdg = sc.routes[ac[e.id].route].geom.heading[b.leg];
                self.intr[base + slot] = self.norm.intruder(e.dist, b.v, hdg, b.accel);
            }
            let mut slots = count;
            if sc.observation.include_follower && count < k {
                if let Some(f) = follower {
                    let b = seen(f.id);
                    let hdg = sc.routes[ac[f.id].route].geom.heading[b.leg];
                    // Negative distance: behind the ownship.
                    self.intr[base + slots] = self.norm.intruder(-f.dist, b.v, hdg, b.accel);
                    slots += 1;
                } else if self.next_spawn[a.route] - self.t <= pending_s {
                    // The next launch on this route, where and how it will appear.
                    let d = (a.pos - geom.points[0]).norm();
                    if d * d <= r2 {
                        let v0 = sc.spawn.initial_speed_mps;
                        self.intr[base + slots] = self.norm.intruder(-d, v0, geom.heading[0], 0.0);
                        slots += 1;
                    }
                }
            }
            // Masked slots are zero, so stale values never leak into a batch.
            for slot in slots..k {
                self.intr[base + slot] = [0.0; FEATURES];
            }
            self.n_front[o] = count;
            self.n_intr[o] = slots;
            self.follower[o] = follower;
        }
        self.in_front = in_front;
        self.near = near;
    }

    /// The scenario.
    pub fn scenario(&self) -> &Arc<Scenario> {
        &self.sc
    }

    /// Distance of the closest two active aircraft of different routes now (true
    /// positions), metres; infinite without such a pair. Aircraft of one route are left out:
    /// each launches a fixed spacing behind the one before, so they would make every
    /// episode's closest pair that spacing. Every pair is measured: for the occasional caller
    /// that scores how near an episode came to an NMAC, not for every step of every
    /// evaluation.
    pub fn closest_pair_m(&self) -> f64 {
        let mut best = f64::INFINITY;
        for (k, &i) in self.alive.iter().enumerate() {
            let (p, r) = (self.ac[i].pos, self.ac[i].route);
            for &j in &self.alive[k + 1..] {
                if self.ac[j].route != r {
                    best = best.min((self.ac[j].pos - p).norm2());
                }
            }
        }
        best.sqrt()
    }

    /// Along-track wind on route `r` this episode, m/s (0 without a wind disturbance).
    pub fn route_wind(&self, r: usize) -> f64 {
        self.dist.as_ref().map_or(0.0, |d| d.wind(r))
    }

    /// Sets each fleet's progress-reward weight (the scenario's ψp times `scales[f]`) for
    /// the following episodes: how the fairness option makes one company hurry more.
    ///
    /// # Panics
    /// If `scales` does not have one entry per fleet (a caller bug).
    pub fn set_progress_scales(&mut self, scales: &[f64]) {
        assert_eq!(
            scales.len(),
            self.progress_scale.len(),
            "one scale per fleet"
        );
        self.progress_scale.copy_from_slice(scales);
    }

    /// Configuration of fleet `f`.
    pub fn config(&self, f: usize) -> &AircraftConfig {
        &self.cfg[f]
    }

    /// Every aircraft, indexed by id.
    pub fn aircraft(&self) -> &[AircraftState] {
        &self.ac
    }

    /// Decision steps taken so far.
    pub fn steps(&self) -> u32 {
        self.step
    }

    /// Episode time, seconds.
    pub fn time_s(&self) -> f64 {
        self.t
    }

    /// Whether every aircraft has spawned and been removed.
    pub fn is_over(&self) -> bool {
        self.pending == 0 && self.alive.is_empty()
    }

    /// The aircraft that decided in the last step (those active at its start), in id order.
    pub fn acted_ids(&self) -> &[usize] {
        &self.acted_ids
    }

    /// Active aircraft of fleet `f` (those that decide next), in id order.
    pub fn fleet_active(&self, f: usize) -> &[usize] {
        &self.fleet_active[f]
    }

    /// Intruder slots per aircraft (N − 1): observations are padded to this and masked.
    pub fn max_intruders(&self) -> usize {
        self.k
    }

    /// Normalised ownship features of aircraft `i`.
    pub fn ownship_features(&self, i: usize) -> &[f32; FEATURES] {
        &self.own[i]
    }

    /// Normalised intruder features of aircraft `i`, closest first, padded with zeros to
    /// [`Env::max_intruders`]; the first [`Env::intruder_count`] slots are real.
    pub fn intruder_features(&self, i: usize) -> &[[f32; FEATURES]] {
        &self.intr[i * self.k..(i + 1) * self.k]
    }

    /// How many intruder slots of aircraft `i` are real (front intruders, then the nearest
    /// follower when the scenario's `observation.include_follower` is on).
    pub fn intruder_count(&self, i: usize) -> usize {
        self.n_intr[i]
    }

    /// Front intruders of aircraft `i`, closest first.
    pub fn front_intruders(&self, i: usize) -> &[FrontEntry] {
        &self.front[i * self.k..i * self.k + self.n_front[i]]
    }

    /// Nearest follower of aircraft `i` within its sensing range (the aircraft behind it with
    /// the smallest along-path gap).
    pub fn nearest_follower(&self, i: usize) -> Option<FrontEntry> {
        self.follower[i]
    }

    /// Whether aircraft `i` acted in the last step (and so has a reward for it).
    pub fn acted(&self, i: usize) -> bool {
        self.acted[i]
    }

    /// Reward terms of aircraft `i` for the last step (meaningful where [`Env::acted`]).
    pub fn reward_terms(&self, i: usize) -> &RewardTerms {
        &self.reward[i]
    }

    /// Whether aircraft `i`'s flight ended in the last step.
    pub fn ended_last_step(&self, i: usize) -> bool {
        self.acted[i] && matches!(self.ac[i].status, Status::Done(_))
    }

    /// NMACs of the last step.
    pub fn step_nmacs(&self) -> &[NmacEvent] {
        &self.events[self.step_events.clone()]
    }

    /// Every NMAC of the episode so far.
    pub fn nmacs(&self) -> &[NmacEvent] {
        &self.events
    }
}

/// `a` and `b` (each ascending, no common element) merged into `out`, ascending.
fn merge_sorted(a: &[usize], b: &[usize], out: &mut Vec<usize>) {
    out.clear();
    let (mut i, mut j) = (0, 0);
    while i < a.len() && j < b.len() {
        if a[i] < b[j] {
            out.push(a[i]);
            i += 1;
        } else {
            out.push(b[j]);
            j += 1;
        }
    }
    out.extend_from_slice(&a[i..]);
    out.extend_from_slice(&b[j..]);
}
