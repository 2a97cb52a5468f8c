//! Running whole episodes: fleet policies decide, the simulator steps, records come out.

use crate::metrics::EpisodeRecord;
use crate::policy::Policy;
use crate::reward::RewardTerms;
use crate::track::{Track, TrackRecorder};
use crate::trajectory::Transitions;
use crate::{Action, Env};

/// Reusable buffers for running episodes on one environment.
#[derive(Debug, Default)]
pub struct Runner {
    actions: Vec<Action>,
    out: Vec<Action>,
    rewards: Vec<RewardTerms>,
    steps: Vec<u64>,
    /// Whether aircraft i's last row in `current[i]` awaits the step's reward.
    staged: Vec<bool>,
    /// Each aircraft's flight so far (reused across episodes: no allocation per step).
    current: Vec<Transitions>,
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

    /// [`Runner::run`], also recording the transitions of every fleet `f` with `record[f]`
    /// (whose policy must give [`Policy::learning_outputs`]): `out[f]`, flights numbered in
    /// order of removal.
    pub fn run_recording(
        &mut self,
        env: &mut Env,
        policies: &mut [Box<dyn Policy>],
        record: &[bool],
        episode: u64,
        seed: u64,
    ) -> (EpisodeRecord, Vec<Transitions>) {
        self.run_inner(env, policies, record, episode, seed, &mut |_, _| {})
    }

    /// [`Runner::run`], also recording what happened at every decision step as a
    /// [`Track`] (for replays and exports). The record is the one [`Runner::run`] gives.
    pub fn run_tracked(
        &mut self,
        env: &mut Env,
        policies: &mut [Box<dyn Policy>],
        episode: u64,
        seed: u64,
    ) -> (EpisodeRecord, Track) {
        let mut rec = TrackRecorder::new(env);
        let (record, _) = self.run_inner(env, policies, &[], episode, seed, &mut |env, actions| {
            rec.frame(env, actions)
        });
        (record, rec.finish(env))
    }

    /// The episode loop; `observe` sees the environment and the actions decided at every
    /// decision step, and once more after the last step (before anything is decided, with
    /// the actions of the step before).
    fn run_inner(
        &mut self,
        env: &mut Env,
        policies: &mut [Box<dyn Policy>],
        record: &[bool],
        episode: u64,
        seed: u64,
        observe: &mut dyn FnMut(&Env, &[Action]),
    ) -> (EpisodeRecord, Vec<Transitions>) {
        let nf = env.scenario().fleets.len();
        let n = env.aircraft().len();
        self.actions.clear();
        self.actions.resize(n, Action::Hold);
        self.rewards.clear();
        self.rewards.resize(nf, RewardTerms::default());
        self.steps.clear();
        self.steps.resize(nf, 0);
        self.staged.clear();
        self.staged.resize(n, false);
        self.current.resize_with(n, Transitions::default);
        self.current.iter_mut().for_each(Transitions::clear);
        let mut out: Vec<Transitions> = vec![Transitions::default(); nf];
        let mut flights = vec![0u32; nf];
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
                if p.failure().is_some() {
                    // A policy that cannot decide ends the episode; the caller sees why in
                    // the policy and discards what ran.
                    let rec =
                        EpisodeRecord::from_env(env, episode, seed, &self.rewards, &self.steps);
                    return (rec, out);
                }
                if record.get(f).copied().unwrap_or(false)
                    && let Some((logp, value)) = p.learning_outputs()
                {
                    for (k, &i) in ids.iter().enumerate() {
                        if self.staged[i] {
                            self.current[i].pop();
                        }
                        self.current[i].push(
                            0,
                            env.ownship_features(i),
                            &env.intruder_features(i)[..env.intruder_count(i)],
                            self.out[k].index() as u8,
                            logp[k],
                            value[k],
                            0.0,
                        );
                        self.staged[i] = true;
                    }
                }
                for (&i, &a) in ids.iter().zip(&self.out) {
                    self.actions[i] = a;
                }
            }
            observe(env, &self.actions);
            env.step(&self.actions);
            for (i, a) in env.aircraft().iter().enumerate() {
                if !env.acted(i) {
                    continue;
                }
                let r = env.reward_terms(i);
                self.rewards[a.fleet] = self.rewards[a.fleet].add(r);
                self.steps[a.fleet] += 1;
                if std::mem::take(&mut self.staged[i]) {
                    let cur = &mut self.current[i];
                    if let Some(last) = cur.reward.last_mut() {
                        *last = r.total() as f32;
                    }
                    if env.ended_last_step(i) {
                        out[a.fleet].append_as_flight(flights[a.fleet], cur);
                        flights[a.fleet] += 1;
                        cur.clear();
                    }
                }
            }
        }
        observe(env, &self.actions);
        let rec = EpisodeRecord::from_env(env, episode, seed, &self.rewards, &self.steps);
        (rec, out)
    }
}
