//! Running whole episodes: fleet policies decide, the simulator steps, records come out.

use crate::metrics::EpisodeRecord;
use crate::policy::Policy;
use crate::reward::RewardTerms;
use crate::trajectory::{Flight, Step};
use crate::{Action, Env};

/// Reusable buffers for running episodes on one environment.
#[derive(Debug, Default)]
pub struct Runner {
    actions: Vec<Action>,
    out: Vec<Action>,
    rewards: Vec<RewardTerms>,
    steps: Vec<u64>,
    pending: Vec<Option<Step>>,
    current: Vec<Flight>,
}

impl Runner {
    /// Runs one episode to its end with `policies[f]` deciding for fleet `f`.
    ///
    /// The spawn draw uses `seed`; policy `f` is reset with a seed derived from it, so the
    /// record depends on nothing but (scenario, configs, policies, seed).
    pub fn run(
        &mut self,
        env: &mut Env,
        policies: &mut [Box<dyn Policy>],
        episode: u64,
        seed: u64,
    ) -> EpisodeRecord {
        self.run_recording(env, policies, &[], episode, seed).0
    }

    /// [`Runner::run`], also recording the flights of every fleet `f` with `record[f]` (whose
    /// policy must give [`Policy::learning_outputs`]): `flights[f]` in order of removal.
    pub fn run_recording(
        &mut self,
        env: &mut Env,
        policies: &mut [Box<dyn Policy>],
        record: &[bool],
        episode: u64,
        seed: u64,
    ) -> (EpisodeRecord, Vec<Vec<Flight>>) {
        let nf = env.scenario().fleets.len();
        let n = env.aircraft().len();
        self.actions.clear();
        self.actions.resize(n, Action::Hold);
        self.rewards.clear();
        self.rewards.resize(nf, RewardTerms::default());
        self.steps.clear();
        self.steps.resize(nf, 0);
        self.pending.clear();
        self.pending.resize(n, None);
        self.current.clear();
        self.current.resize(n, Vec::new());
        let mut flights: Vec<Vec<Flight>> = vec![Vec::new(); nf];
        env.reset(seed);
        for (f, p) in policies.iter_mut().enumerate() {
            p.reset(crate::seed::policy(seed, f));
        }
        while !env.is_over() {
            for (f, p) in policies.iter_mut().enumerate() {
                let ids = env.fleet_active(f);
                self.out.clear();
                self.out.resize(ids.len(), Action::Hold);
                p.act(env, ids, &mut self.out);
                if record.get(f).copied().unwrap_or(false)
                    && let Some((logp, value)) = p.learning_outputs()
                {
                    for (k, &i) in ids.iter().enumerate() {
                        self.pending[i] = Some(Step {
                            own: *env.ownship_features(i),
                            intr: env.intruder_features(i)[..env.intruder_count(i)].to_vec(),
                            action: self.out[k].index() as u8,
                            logp: logp[k],
                            value: value[k],
                            reward: 0.0,
                        });
                    }
                }
                for (&i, &a) in ids.iter().zip(&self.out) {
                    self.actions[i] = a;
                }
            }
            env.step(&self.actions);
            for (i, a) in env.aircraft().iter().enumerate() {
                if !env.acted(i) {
                    continue;
                }
                let r = env.reward_terms(i);
                self.rewards[a.fleet] = self.rewards[a.fleet].add(r);
                self.steps[a.fleet] += 1;
                if let Some(mut s) = self.pending[i].take() {
                    s.reward = r.total() as f32;
                    self.current[i].push(s);
                    if env.ended_last_step(i) {
                        flights[a.fleet].push(std::mem::take(&mut self.current[i]));
                    }
                }
            }
        }
        let rec = EpisodeRecord::from_env(env, episode, seed, &self.rewards, &self.steps);
        (rec, flights)
    }
}
