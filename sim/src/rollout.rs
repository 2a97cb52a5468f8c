//! Running whole episodes: fleet policies decide, the simulator steps, records come out.

use crate::draws::Draws;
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
    /// Each fleet's recorded flights, in order of removal.
    done: Vec<Transitions>,
    /// Each fleet's flights recorded so far.
    flights: Vec<u32>,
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
        self.begin(env, policies, seed, None);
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
        self.run_tracked_drawn(env, policies, episode, seed, None)
    }

    /// [`Runner::run_tracked`] with `draws` in place of the seed's own ([`Env::reset_with`]):
    /// the replay of an episode a proposal or a search chose.
    pub fn run_tracked_drawn(
        &mut self,
        env: &mut Env,
        policies: &mut [Box<dyn Policy>],
        episode: u64,
        seed: u64,
        draws: Option<&Draws>,
    ) -> (EpisodeRecord, Track) {
        let mut rec = TrackRecorder::new(env);
        self.begin(env, policies, seed, draws);
        let (record, _) = self.run_inner(env, policies, &[], episode, seed, &mut |env, actions| {
            rec.frame(env, actions)
        });
        (record, rec.finish(env))
    }

    /// The loop of an episode [`Runner::begin`] started; `observe` sees the environment and
    /// the actions decided at every decision step, and once more after the last step (before
    /// anything is decided, with the actions of the step before).
    fn run_inner(
        &mut self,
        env: &mut Env,
        policies: &mut [Box<dyn Policy>],
        record: &[bool],
        episode: u64,
        seed: u64,
        observe: &mut dyn FnMut(&Env, &[Action]),
    ) -> (EpisodeRecord, Vec<Transitions>) {
        while !env.is_over() {
            if !self.step(env, policies, record, observe) {
                break;
            }
        }
        if env.is_over() {
            observe(env, &self.actions);
        }
        self.end(env, episode, seed)
    }

    /// Resets `env` and `policies` for an episode of `seed` and clears the buffers.
    fn begin(
        &mut self,
        env: &mut Env,
        policies: &mut [Box<dyn Policy>],
        seed: u64,
        draws: Option<&Draws>,
    ) {
        // First: under a traffic mix the reset sets how many aircraft the episode has.
        match draws {
            Some(d) => env.reset_with(seed, d),
            None => env.reset(seed),
        }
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
        self.done.clear();
        self.done.resize_with(nf, Transitions::default);
        self.flights.clear();
        self.flights.resize(nf, 0);
        for (f, p) in policies.iter_mut().enumerate() {
            p.reset(crate::seed::policy(seed, f));
        }
    }

    /// One decision step: every fleet's policy decides, the simulator steps, the rewards
    /// land. `false` when a policy could not decide (the episode stops there; the caller
    /// sees why in the policy and discards what ran).
    fn step(
        &mut self,
        env: &mut Env,
        policies: &mut [Box<dyn Policy>],
        record: &[bool],
        observe: &mut dyn FnMut(&Env, &[Action]),
    ) -> bool {
        for (f, p) in policies.iter_mut().enumerate() {
            let ids = env.fleet_active(f);
            self.out.clear();
            self.out.resize(ids.len(), Action::Hold);
            p.act(env, ids, &mut self.out);
            if p.failure().is_some() {
                return false;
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
        for &i in env.acted_ids() {
            let a = &env.aircraft()[i];
            let r = env.reward_terms(i);
            self.rewards[a.fleet] = self.rewards[a.fleet].add(r);
            self.steps[a.fleet] += 1;
            if std::mem::take(&mut self.staged[i]) {
                let cur = &mut self.current[i];
                if let Some(last) = cur.reward.last_mut() {
                    *last = r.total() as f32;
                }
                if env.ended_last_step(i) {
                    self.done[a.fleet].append_as_flight(self.flights[a.fleet], cur);
                    self.flights[a.fleet] += 1;
                    cur.clear();
                }
            }
        }
        true
    }

    /// The episode's record and each fleet's recorded flights (taken from the buffers).
    fn end(&mut self, env: &Env, episode: u64, seed: u64) -> (EpisodeRecord, Vec<Transitions>) {
        let rec = EpisodeRecord::from_env(env, episode, seed, &self.rewards, &self.steps);
        (rec, std::mem::take(&mut self.done))
    }
}

/// One episode in progress, stepped by its caller: what a vectorised rollout holds for each
/// of the many episodes it advances in one thread (docs/privacy.md#speed), so that a batch of
/// remote decisions can be fetched for all of them between two steps. Stepping one to its
/// end gives exactly what [`Runner::run_recording`] gives.
pub struct Episode {
    runner: Runner,
    env: Env,
    policies: Vec<Box<dyn Policy>>,
    record: Vec<bool>,
    episode: u64,
    seed: u64,
    stopped: bool,
}

impl Episode {
    /// Resets `env` and `policies` for episode `episode` of `seed`, recording the fleets
    /// `record` marks (as [`Runner::run_recording`]).
    pub fn start(
        env: Env,
        policies: Vec<Box<dyn Policy>>,
        record: Vec<bool>,
        episode: u64,
        seed: u64,
    ) -> Self {
        Self::start_drawn(env, policies, record, episode, seed, None)
    }

    /// [`Episode::start`] with `draws` in place of the seed's own ([`Env::reset_with`]).
    pub fn start_drawn(
        mut env: Env,
        mut policies: Vec<Box<dyn Policy>>,
        record: Vec<bool>,
        episode: u64,
        seed: u64,
        draws: Option<&Draws>,
    ) -> Self {
        let mut runner = Runner::default();
        runner.begin(&mut env, &mut policies, seed, draws);
        Self {
            runner,
            env,
            policies,
            record,
            episode,
            seed,
            stopped: false,
        }
    }

    /// The environment as it stands before the next step.
    pub fn env(&self) -> &Env {
        &self.env
    }

    /// Whether the episode has ended, or stopped because a policy could not decide.
    pub fn is_done(&self) -> bool {
        self.stopped || self.env.is_over()
    }

    /// One decision step (nothing once [`Episode::is_done`]).
    pub fn step(&mut self) {
        if self.is_done() {
            return;
        }
        let ok = self.runner.step(
            &mut self.env,
            &mut self.policies,
            &self.record,
            &mut |_, _| {},
        );
        self.stopped = !ok;
    }

    /// This episode's record, with episode `episode` of `seed` begun in its place on the
    /// same environment and policies (a lane of [`crate::batch::Lanes`] between episodes).
    pub fn restart(&mut self, episode: u64, seed: u64) -> EpisodeRecord {
        self.restart_drawn(episode, seed, None)
    }

    /// [`Episode::restart`] with `draws` in place of the seed's own ([`Env::reset_with`]).
    pub fn restart_drawn(
        &mut self,
        episode: u64,
        seed: u64,
        draws: Option<&Draws>,
    ) -> EpisodeRecord {
        let (rec, _) = self.runner.end(&self.env, self.episode, self.seed);
        self.runner
            .begin(&mut self.env, &mut self.policies, seed, draws);
        self.episode = episode;
        self.seed = seed;
        self.stopped = false;
        rec
    }

    /// The record, each fleet's recorded flights, and why a policy could not decide if one
    /// could not (then the episode is to be discarded).
    pub fn finish(mut self) -> (EpisodeRecord, Vec<Transitions>, Option<String>) {
        let failure = self.policies.iter().find_map(|p| p.failure());
        let (rec, flights) = self.runner.end(&self.env, self.episode, self.seed);
        (rec, flights, failure)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Scenario;
    use crate::model::{NetSpec, random_weights, to_safetensors};
    use crate::policy::{ActionMode, Ppoa2cPolicy, Ppoa2cWeights, RulePolicy};
    use std::sync::Arc;

    fn setup() -> (Env, Vec<Box<dyn Policy>>) {
        let sc = Arc::new(Scenario::frisco());
        let configs = vec![sc.config("X").unwrap(), sc.config("Y").unwrap()];
        let bytes = to_safetensors(&random_weights(NetSpec::default(), 5), 0).unwrap();
        let w = Arc::new(Ppoa2cWeights::from_safetensors(&bytes).unwrap());
        let policies: Vec<Box<dyn Policy>> = vec![
            Box::new(Ppoa2cPolicy::new(w, ActionMode::Sample)),
            Box::new(RulePolicy::new(Default::default())),
        ];
        (Env::new(sc, configs), policies)
    }

    #[test]
    fn an_episode_stepped_by_its_caller_gives_what_the_runner_gives() {
        for e in 0..3u64 {
            let seed = crate::seed::train_episode(7, e);
            let (mut env, mut policies) = setup();
            let want =
                Runner::default().run_recording(&mut env, &mut policies, &[true, false], e, seed);
            let (env, policies) = setup();
            let mut ep = Episode::start(env, policies, vec![true, false], e, seed);
            let mut steps = 0;
            while !ep.is_done() {
                ep.step();
                steps += 1;
            }
            let (rec, flights, failure) = ep.finish();
            assert_eq!(failure, None);
            assert_eq!(rec.steps, steps);
            assert_eq!((rec, flights), want, "episode {e}");
        }
    }
}
