//! An episode's random draws made explicit: the launch slots each route's aircraft take and
//! each route's wind, which [`crate::Env::reset`] otherwise draws from the episode's seed
//! (docs/safety.md#rare-event-estimation).
//!
//! Flying an episode with its seed's own draws ([`Draws::of_seed`] then
//! [`crate::Env::reset_with`]) is that seed's episode bit for bit, so what a seed draws can be
//! replaced by draws chosen elsewhere (an importance-sampling proposal, a stress-test search)
//! while everything else the seed decides (position noise, the policies' sampled actions)
//! stays as it was.
//!
//! Nominally each launch group (a fleet's aircraft on one of its routes) takes a uniformly
//! drawn set of `aircraft_per_route` of the scenario's `spawn.slots` launch slots, and each
//! route's along-track wind is uniform on [−w, w] (0 without wind).

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::scenario::Scenario;

/// What one episode draws: launch slots per launch group and wind per route.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Draws {
    /// Per launch group (fleets in scenario order, each fleet's routes in its order), the
    /// launch slots its aircraft take, ascending and distinct.
    pub slots: Vec<Vec<u32>>,
    /// Per scenario route, its along-track wind, m/s (positive: tailwind).
    pub wind_mps: Vec<f64>,
}

/// Why draws do not fit a scenario; names the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("draws.{field}: {message}")]
pub struct DrawsError {
    /// The field, e.g. `slots[2]`.
    pub field: String,
    /// What is wrong with it.
    pub message: String,
}

/// One launch group: the route it flies and how many aircraft it launches.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Group {
    /// Scenario route index.
    pub route: usize,
    /// Aircraft it launches (of `spawn.slots` slots).
    pub aircraft: u32,
}

/// The launch groups of `sc`, in the order [`Draws::slots`] lists them.
pub fn groups(sc: &Scenario) -> Vec<Group> {
    sc.fleets
        .iter()
        .flat_map(|f| {
            f.routes.iter().map(|&route| Group {
                route,
                aircraft: f.aircraft_per_route,
            })
        })
        .collect()
}

impl Draws {
    /// The draws `Env::reset(seed)` makes in `sc` (without a traffic mix).
    pub fn of_seed(sc: &Scenario, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let slots = groups(sc)
            .iter()
            .map(|g| launch_slots(&mut rng, sc.spawn.slots, g.aircraft))
            .collect();
        let mut rng = ChaCha8Rng::seed_from_u64(crate::seed::disturbance(seed));
        let mut wind_mps = vec![0.0; sc.routes.len()];
        route_winds(&mut rng, sc.disturbance.wind_mps, &mut wind_mps);
        Self { slots, wind_mps }
    }

    /// Checks these draws fit `sc`: one slot set per launch group of its size, slots within
    /// the scenario's and ascending, one finite wind per route within its level.
    pub fn validate(&self, sc: &Scenario) -> Result<(), DrawsError> {
        let err = |field: String, message: String| Err(DrawsError { field, message });
        let gs = groups(sc);
        if self.slots.len() != gs.len() {
            return err(
                "slots".into(),
                format!(
                    "{} launch groups, the scenario has {}",
                    self.slots.len(),
                    gs.len()
                ),
            );
        }
        for (k, (s, g)) in self.slots.iter().zip(&gs).enumerate() {
            if s.len() != g.aircraft as usize {
                return err(
                    format!("slots[{k}]"),
                    format!("{} slots for {} aircraft", s.len(), g.aircraft),
                );
            }
            if s.iter().any(|&x| x >= sc.spawn.slots) || s.windows(2).any(|w| w[0] >= w[1]) {
                return err(
                    format!("slots[{k}]"),
                    format!(
                        "must be distinct ascending slots below {}, got {s:?}",
                        sc.spawn.slots
                    ),
                );
            }
        }
        if self.wind_mps.len() != sc.routes.len() {
            return err(
                "wind_mps".into(),
                format!(
                    "{} winds, the scenario has {} routes",
                    self.wind_mps.len(),
                    sc.routes.len()
                ),
            );
        }
        let w = sc.disturbance.wind_mps;
        for (r, &x) in self.wind_mps.iter().enumerate() {
            if !(x.is_finite() && x.abs() <= w) {
                return err(
                    format!("wind_mps[{r}]"),
                    format!("must be in [-{w}, {w}] (the scenario's wind level), got {x}"),
                );
            }
        }
        Ok(())
    }
}

/// `n` distinct launch slots of `slots`, ascending, uniformly: the draw of one launch group.
pub(crate) fn launch_slots(rng: &mut ChaCha8Rng, slots: u32, n: u32) -> Vec<u32> {
    let mut ks: Vec<u32> = rand::seq::index::sample(rng, slots as usize, n as usize)
        .into_iter()
        .map(|k| k as u32)
        .collect();
    // Aircraft indices along a route follow spawn order.
    ks.sort_unstable();
    ks
}

/// Each route's wind, uniform on [−w, w], in route order (all 0 and nothing drawn at w = 0).
pub(crate) fn route_winds(rng: &mut ChaCha8Rng, w: f64, out: &mut [f64]) {
    for x in out {
        *x = if w > 0.0 {
            rand::Rng::random_range(rng, -w..=w)
        } else {
            0.0
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_seeds_draws_fit_its_scenario_and_differ_between_seeds() {
        let mut sc = Scenario::frisco();
        sc.disturbance.wind_mps = 3.0;
        let a = Draws::of_seed(&sc, 1);
        a.validate(&sc).unwrap();
        assert_eq!(a.slots.len(), 4);
        assert!(a.wind_mps.iter().any(|&w| w != 0.0));
        assert_ne!(a, Draws::of_seed(&sc, 2));
        assert_eq!(a, Draws::of_seed(&sc, 1));
    }

    #[test]
    fn draws_that_do_not_fit_are_refused_naming_the_field() {
        let sc = Scenario::frisco();
        let good = Draws::of_seed(&sc, 3);
        let mut bad = good.clone();
        bad.slots[1] = vec![0, 1, 2, 3, 11];
        assert_eq!(bad.validate(&sc).unwrap_err().field, "slots[1]");
        bad = good.clone();
        bad.slots[2] = vec![4, 3, 5, 6, 7];
        assert_eq!(bad.validate(&sc).unwrap_err().field, "slots[2]");
        bad = good.clone();
        bad.slots.pop();
        assert_eq!(bad.validate(&sc).unwrap_err().field, "slots");
        bad = good.clone();
        bad.wind_mps[0] = 0.5;
        let e = bad.validate(&sc).unwrap_err();
        assert_eq!(e.field, "wind_mps[0]", "no wind level, so no wind: {e}");
        bad = good;
        bad.slots[0].pop();
        assert_eq!(bad.validate(&sc).unwrap_err().field, "slots[0]");
    }
}
