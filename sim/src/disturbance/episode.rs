//! A [`Disturbance`] realised in one episode: its own random stream, the routes' winds, the
//! commands in flight and what the others see of each aircraft (docs in the parent module).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use super::Disturbance;
use crate::Action;
use crate::aircraft::{AircraftState, Status};
use crate::geometry::Vec2;
use crate::scenario::Scenario;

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
        crate::draws::route_winds(&mut self.rng, self.levels.wind_mps, &mut self.route_wind);
        self.commands.fill(Action::Hold);
        self.first_seen.fill(u32::MAX);
    }

    /// Replaces this episode's winds (drawn by [`Self::reset`], whose stream goes on to the
    /// noise as if they had been kept).
    pub(crate) fn set_winds(&mut self, winds: &[f64]) {
        self.route_wind.copy_from_slice(winds);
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
