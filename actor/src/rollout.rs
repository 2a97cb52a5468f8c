//! Running whole episodes: fleet policies decide, the simulator steps, records come out.

use crate::metrics::EpisodeRecord;
use crate::policy::Policy;
use crate::sim::env::derive_seed;
use crate::sim::reward::RewardTerms;
use crate::sim::{Action, Env};

/// Reusable buffers for running episodes on one environment.
#[derive(Debug, Default)]
pub struct Runner {
    actions: Vec<Action>,
    out: Vec<Action>,
    rewards: Vec<RewardTerms>,
    steps: Vec<u64>,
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
        let nf = env.scenario().fleets.len();
        let n = env.aircraft().len();
        self.actions.clear();
        self.actions.resize(n, Action::Hold);
        self.rewards.clear();
        self.rewards.resize(nf, RewardTerms::default());
        self.steps.clear();
        self.steps.resize(nf, 0);
        env.reset(seed);
        for (f, p) in policies.iter_mut().enumerate() {
            p.reset(derive_seed(seed, 1 + f as u64));
        }
        while !env.is_over() {
            for (f, p) in policies.iter_mut().enumerate() {
                let ids = env.fleet_active(f);
                self.out.clear();
                self.out.resize(ids.len(), Action::Hold);
                p.act(env, ids, &mut self.out);
                for (&i, &a) in ids.iter().zip(&self.out) {
                    self.actions[i] = a;
                }
            }
            env.step(&self.actions);
            for (i, a) in env.aircraft().iter().enumerate() {
                if env.acted(i) {
                    self.rewards[a.fleet] = self.rewards[a.fleet].add(env.reward_terms(i));
                    self.steps[a.fleet] += 1;
                }
            }
        }
        EpisodeRecord::from_env(env, episode, seed, &self.rewards, &self.steps)
    }
}

/// Stream of evaluation seeds, disjoint from training's.
const EVAL_STREAM: u64 = 0xE7A1_0000_0000_0001;
/// Stream of training seeds.
const TRAIN_STREAM: u64 = 0x7EA1_0000_0000_0002;

/// Seed of evaluation episode `i` of a run with base seed `base`.
pub fn eval_seed(base: u64, i: u64) -> u64 {
    derive_seed(derive_seed(base, EVAL_STREAM), i)
}

/// Seed of training episode `i` of a run with base seed `base`.
pub fn train_seed(base: u64, i: u64) -> u64 {
    derive_seed(derive_seed(base, TRAIN_STREAM), i)
}
