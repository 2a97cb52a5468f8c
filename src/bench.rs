//! `skysep bench sim`: simulator speed, the policy's own time excluded.

use std::sync::Arc;
use std::time::{Duration, Instant};

use skysep_actor::policy::{Policy, RandomPolicy};
use skysep_actor::rollout::eval_seed;
use skysep_actor::scenario::AircraftConfig;
use skysep_actor::{Action, Env, Scenario};

/// What `bench sim` measured.
#[derive(Debug, Clone, Copy)]
pub struct SimBench {
    /// Episodes run.
    pub episodes: u64,
    /// Decision steps stepped.
    pub steps: u64,
    /// Aircraft-steps (decisions) taken.
    pub aircraft_steps: u64,
    /// Time inside the simulator (reset + step: dynamics, separation, reward, observations).
    pub sim_time: Duration,
}

impl SimBench {
    /// Nanoseconds per decision step.
    pub fn ns_per_step(&self) -> f64 {
        self.sim_time.as_nanos() as f64 / self.steps.max(1) as f64
    }
    /// Nanoseconds per aircraft-step.
    pub fn ns_per_aircraft_step(&self) -> f64 {
        self.sim_time.as_nanos() as f64 / self.aircraft_steps.max(1) as f64
    }
    /// Simulated episodes per second of simulator time.
    pub fn episodes_per_s(&self) -> f64 {
        self.episodes as f64 / self.sim_time.as_secs_f64()
    }
}

/// Runs `episodes` random-policy episodes on one thread, timing only the simulator.
pub fn sim(sc: Arc<Scenario>, configs: Vec<AircraftConfig>, episodes: u64, seed: u64) -> SimBench {
    let nf = sc.fleets.len();
    let mut env = Env::new(sc, configs);
    let mut policies: Vec<RandomPolicy> = (0..nf).map(|f| RandomPolicy::new(f as u64)).collect();
    let mut actions = vec![Action::Hold; env.aircraft().len()];
    let mut out = Vec::new();
    let mut r = SimBench {
        episodes,
        steps: 0,
        aircraft_steps: 0,
        sim_time: Duration::ZERO,
    };
    for e in 0..episodes {
        let t = Instant::now();
        env.reset(eval_seed(seed, e));
        r.sim_time += t.elapsed();
        while !env.is_over() {
            for (f, p) in policies.iter_mut().enumerate() {
                let ids = env.fleet_active(f);
                out.clear();
                out.resize(ids.len(), Action::Hold);
                p.act(&env, ids, &mut out);
                for (&i, &a) in ids.iter().zip(&out) {
                    actions[i] = a;
                }
                r.aircraft_steps += ids.len() as u64;
            }
            let t = Instant::now();
            env.step(&actions);
            r.sim_time += t.elapsed();
            r.steps += 1;
        }
    }
    r
}
