//! Episodes stepped from outside: a caller (the Python environments, docs/python.md) supplies
//! the actions of the fleets it controls, fixed policies decide for the others, and every
//! per-aircraft result comes out as flat arrays in one layout.
//!
//! A [`Stepper`] is one episode. Its decision steps are the [`crate::rollout::Runner`]'s: the
//! same seed, the same actions and the same fixed policies give the same
//! [`EpisodeRecord`], value for value. Steps where no aircraft of a controlled fleet is
//! flying (before the first launch, gaps between launches, after the controlled fleets have
//! all landed) are taken at once, so every call returns at a step where the caller has
//! something to decide, or at the end of the episode.
//!
//! A [`Batch`] is many steppers advanced in one call, each starting its next episode as soon
//! as one ends (episode `e` of a batch with base seed `b` has seed
//! [`crate::seed::eval_episode`]`(b, e)`: the episodes `skysep eval --seed b` runs, in order).
//!
//! The layout, per stepper with N aircraft, K intruder slots and F features, aircraft in id
//! order: ownship features `[N, F]`, intruder features `[N, K, F]` (closest first, zero
//! padded), the mask of real intruder slots `[N, K]`, and one value per aircraft for
//! "decides next", reward, terminated and truncated. A batch lays its steppers end to end.

use std::sync::Arc;

use crate::metrics::EpisodeRecord;
use crate::observation::FEATURES;
use crate::policy::Policy;
use crate::reward::RewardTerms;
use crate::scenario::AircraftConfig;
use crate::{Action, Env, NmacEvent, Outcome, Scenario, Status};

/// One episode whose controlled fleets are decided by the caller.
pub struct Stepper {
    env: Env,
    /// Per fleet: the policy that decides for it, or None where the caller does.
    fixed: Vec<Option<Box<dyn Policy>>>,
    actions: Vec<Action>,
    out: Vec<Action>,
    episode: u64,
    seed: u64,
    /// Per aircraft, since the last [`Stepper::step`]: summed reward, and whether it acted.
    reward: Vec<f64>,
    acted: Vec<bool>,
    /// Per aircraft: whether its flight ended since the last step.
    ended: Vec<bool>,
    /// Index into the episode's NMACs where this call's start.
    nmac_from: usize,
    /// Decision steps taken by the last call (1 plus the steps taken at once).
    last_steps: u32,
    fleet_reward: Vec<RewardTerms>,
    fleet_steps: Vec<u64>,
}

impl std::fmt::Debug for Stepper {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Stepper")
            .field("episode", &self.episode)
            .field("seed", &self.seed)
            .field("steps", &self.env.steps())
            .finish_non_exhaustive()
    }
}

impl Stepper {
    /// A stepper for `sc` where fleet `f` flies `configs[f]` and is decided by `fixed[f]`, or
    /// by the caller where that is None. Call [`Stepper::reset`] before stepping.
    ///
    /// # Panics
    /// If `configs` or `fixed` do not have one entry per fleet (a caller bug, not input).
    pub fn new(
        sc: Arc<Scenario>,
        configs: Vec<AircraftConfig>,
        fixed: Vec<Option<Box<dyn Policy>>>,
    ) -> Self {
        assert_eq!(fixed.len(), sc.fleets.len(), "one policy slot per fleet");
        let nf = fixed.len();
        let env = Env::new(sc, configs);
        let n = env.aircraft().len();
        Self {
            env,
            fixed,
            actions: vec![Action::Hold; n],
            out: Vec::new(),
            episode: 0,
            seed: 0,
            reward: vec![0.0; n],
            acted: vec![false; n],
            ended: vec![false; n],
            nmac_from: 0,
            last_steps: 0,
            fleet_reward: vec![RewardTerms::default(); nf],
            fleet_steps: vec![0; nf],
        }
    }

    /// Starts episode `episode` with seed `seed` (fixed policies reset as the runner resets
    /// them) and takes the steps before the first controlled decision.
    pub fn reset(&mut self, episode: u64, seed: u64) {
        self.episode = episode;
        self.seed = seed;
        self.env.reset(seed);
        // Under a traffic mix the episode's aircraft follow from its seed.
        let n = self.env.aircraft().len();
        self.reward.resize(n, 0.0);
        self.acted.resize(n, false);
        self.ended.resize(n, false);
        self.actions.resize(n, Action::Hold);
        for (f, p) in self.fixed.iter_mut().enumerate() {
            if let Some(p) = p {
                p.reset(crate::seed::policy(seed, f));
            }
        }
        self.actions.fill(Action::Hold);
        self.fleet_reward.fill(RewardTerms::default());
        self.fleet_steps.fill(0);
        self.begin_call();
        self.advance_idle();
    }

    /// One decision step with `actions[i]` for every aircraft `i` that
    /// [`Stepper::decides`] (other entries are not read), then the steps before the next
    /// controlled decision. Nothing once the episode is over.
    ///
    /// # Panics
    /// If `actions` is shorter than the number of aircraft (a caller bug).
    pub fn step(&mut self, actions: &[Action]) {
        assert!(
            actions.len() >= self.actions.len(),
            "one action per aircraft"
        );
        self.begin_call();
        if self.env.is_over() {
            return;
        }
        for (i, &a) in actions.iter().enumerate().take(self.actions.len()) {
            if self.decides(i) {
                self.actions[i] = a;
            }
        }
        self.tick();
        self.advance_idle();
    }

    /// The simulator, as it stands before the next decision.
    pub fn env(&self) -> &Env {
        &self.env
    }

    /// Whether every aircraft has launched and ended.
    pub fn is_over(&self) -> bool {
        self.env.is_over()
    }

    /// Whether aircraft `i`'s fleet is decided by the caller.
    pub fn controlled(&self, i: usize) -> bool {
        self.fixed[self.env.aircraft()[i].fleet].is_none()
    }

    /// Whether aircraft `i` is flying and decided by the caller: it needs an action next.
    pub fn decides(&self, i: usize) -> bool {
        self.env.aircraft()[i].status == Status::Active && self.controlled(i)
    }

    /// Reward of aircraft `i` summed over the last call's steps (0 where it did not act).
    pub fn reward(&self, i: usize) -> f64 {
        self.reward[i]
    }

    /// Whether aircraft `i` acted in the last call (and so has a reward).
    pub fn acted(&self, i: usize) -> bool {
        self.acted[i]
    }

    /// How aircraft `i`'s flight ended, if it ended in the last call.
    pub fn ended(&self, i: usize) -> Option<Outcome> {
        match (self.ended[i], self.env.aircraft()[i].status) {
            (true, Status::Done(o)) => Some(o),
            _ => None,
        }
    }

    /// NMACs of the last call.
    pub fn nmacs(&self) -> &[NmacEvent] {
        &self.env.nmacs()[self.nmac_from..]
    }

    /// Decision steps the last call took (0 once over; more than 1 where steps without a
    /// controlled decision were taken at once).
    pub fn last_steps(&self) -> u32 {
        self.last_steps
    }

    /// The episode index and seed.
    pub fn episode(&self) -> (u64, u64) {
        (self.episode, self.seed)
    }

    /// The episode's record so far (the runner's record once it is over).
    pub fn record(&self) -> EpisodeRecord {
        EpisodeRecord::from_env(
            &self.env,
            self.episode,
            self.seed,
            &self.fleet_reward,
            &self.fleet_steps,
        )
    }

    /// Writes the observations of every aircraft in the module's layout (zeros for aircraft
    /// not flying): `own` holds N×F values, `intr` N×K×F and `mask` N×K.
    ///
    /// # Panics
    /// If a slice has another length (a caller bug).
    pub fn write_observations(&self, own: &mut [f32], intr: &mut [f32], mask: &mut [bool]) {
        let env = &self.env;
        let (n, k) = (env.aircraft().len(), env.max_intruders());
        assert_eq!(own.len(), n * FEATURES, "ownship buffer");
        assert_eq!(intr.len(), n * k * FEATURES, "intruder buffer");
        assert_eq!(mask.len(), n * k, "mask buffer");
        let rows = own
            .chunks_exact_mut(FEATURES)
            .zip(intr.chunks_exact_mut(k * FEATURES))
            .zip(mask.chunks_exact_mut(k));
        for (i, ((o, x), m)) in rows.enumerate() {
            if env.aircraft()[i].status != Status::Active {
                o.fill(0.0);
                x.fill(0.0);
                m.fill(false);
                continue;
            }
            o.copy_from_slice(env.ownship_features(i));
            for (dst, src) in x.chunks_exact_mut(FEATURES).zip(env.intruder_features(i)) {
                dst.copy_from_slice(src);
            }
            let real = env.intruder_count(i);
            m[..real].fill(true);
            m[real..].fill(false);
        }
    }

    /// The last call's results and the observations now, as [`Arrays`] of one stepper.
    pub fn arrays(&self) -> Arrays {
        let mut a = Arrays::zeros(1, self.env.aircraft().len(), self.env.max_intruders());
        a.write_results(0, self);
        a.write_observations(0, self);
        a
    }

    fn begin_call(&mut self) {
        self.reward.fill(0.0);
        self.acted.fill(false);
        self.ended.fill(false);
        self.nmac_from = self.env.nmacs().len();
        self.last_steps = 0;
    }

    /// Steps while no controlled aircraft is flying and the episode goes on.
    fn advance_idle(&mut self) {
        while !self.env.is_over() && !(0..self.actions.len()).any(|i| self.decides(i)) {
            self.tick();
        }
    }

    /// One decision step: the fixed policies decide, the simulator steps, rewards land (as
    /// the runner's step).
    fn tick(&mut self) {
        for (f, p) in self.fixed.iter_mut().enumerate() {
            let Some(p) = p else { continue };
            let ids = self.env.fleet_active(f);
            self.out.clear();
            self.out.resize(ids.len(), Action::Hold);
            p.act(&self.env, ids, &mut self.out);
            for (&i, &a) in ids.iter().zip(&self.out) {
                self.actions[i] = a;
            }
        }
        self.env.step(&self.actions);
        self.last_steps += 1;
        for (i, a) in self.env.aircraft().iter().enumerate() {
            if self.env.ended_last_step(i) {
                self.ended[i] = true;
            }
            if !self.env.acted(i) {
                continue;
            }
            let r = self.env.reward_terms(i);
            self.reward[i] += r.total();
            self.acted[i] = true;
            self.fleet_reward[a.fleet] = self.fleet_reward[a.fleet].add(r);
            self.fleet_steps[a.fleet] += 1;
        }
    }
}

/// The per-aircraft results and observations of a call, in the module's layout, for S
/// steppers of N aircraft each (index `k·N + i`).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Arrays {
    /// Ownship features, S×N×F.
    pub own: Vec<f32>,
    /// Intruder features, S×N×K×F.
    pub intr: Vec<f32>,
    /// Real intruder slots, S×N×K.
    pub mask: Vec<bool>,
    /// Whether the aircraft needs an action at the next call, S×N.
    pub decides: Vec<bool>,
    /// Reward summed over the call's steps (0 where it did not act), S×N.
    pub reward: Vec<f32>,
    /// Its flight ended in the call by arrival or NMAC, S×N.
    pub terminated: Vec<bool>,
    /// Its flight ended in the call at the horizon, S×N.
    pub truncated: Vec<bool>,
    /// Per stepper: its episode ended in the call (the observations are then the next
    /// episode's first), S.
    pub episode_done: Vec<bool>,
}

impl Arrays {
    /// Zeroed arrays for `steppers` steppers of `n` aircraft with `k` intruder slots.
    pub fn zeros(steppers: usize, n: usize, k: usize) -> Self {
        let m = steppers * n;
        Self {
            own: vec![0.0; m * FEATURES],
            intr: vec![0.0; m * k * FEATURES],
            mask: vec![false; m * k],
            decides: vec![false; m],
            reward: vec![0.0; m],
            terminated: vec![false; m],
            truncated: vec![false; m],
            episode_done: vec![false; steppers],
        }
    }

    /// Writes stepper `k`'s results of its last call (reward, ends, episode end).
    fn write_results(&mut self, k: usize, s: &Stepper) {
        let n = s.env().aircraft().len();
        for i in 0..n {
            let j = k * n + i;
            self.reward[j] = s.reward(i) as f32;
            self.terminated[j] = matches!(s.ended(i), Some(Outcome::Success | Outcome::Nmac));
            self.truncated[j] = s.ended(i) == Some(Outcome::Truncated);
        }
        self.episode_done[k] = s.is_over();
    }

    /// Writes stepper `k`'s observations and who decides next.
    fn write_observations(&mut self, k: usize, s: &Stepper) {
        let n = s.env().aircraft().len();
        let kk = s.env().max_intruders();
        s.write_observations(
            &mut self.own[k * n * FEATURES..(k + 1) * n * FEATURES],
            &mut self.intr[k * n * kk * FEATURES..(k + 1) * n * kk * FEATURES],
            &mut self.mask[k * n * kk..(k + 1) * n * kk],
        );
        for i in 0..n {
            self.decides[k * n + i] = s.decides(i);
        }
    }
}

/// Many episodes advanced together, each starting the next episode as soon as one ends.
#[derive(Debug)]
pub struct Batch {
    steppers: Vec<Stepper>,
    base_seed: u64,
    next_episode: u64,
    finished: Vec<EpisodeRecord>,
}

impl Batch {
    /// A batch of `steppers` (built as [`Stepper::new`], all for one scenario) running
    /// episodes 0, 1, 2, ... of base seed `seed`; stepper `k` starts with episode `k`.
    pub fn new(mut steppers: Vec<Stepper>, seed: u64) -> Self {
        for (k, s) in steppers.iter_mut().enumerate() {
            s.reset(k as u64, crate::seed::eval_episode(seed, k as u64));
        }
        Self {
            next_episode: steppers.len() as u64,
            steppers,
            base_seed: seed,
            finished: Vec::new(),
        }
    }

    /// The steppers, in order.
    pub fn steppers(&self) -> &[Stepper] {
        &self.steppers
    }

    /// Aircraft per episode (the same in every stepper).
    pub fn aircraft(&self) -> usize {
        self.steppers
            .first()
            .map_or(0, |s| s.env().aircraft().len())
    }

    /// Intruder slots per aircraft (K).
    pub fn max_intruders(&self) -> usize {
        self.steppers.first().map_or(0, |s| s.env().max_intruders())
    }

    /// The observations and who decides, before any step.
    pub fn observe(&self) -> Arrays {
        let mut out = Arrays::zeros(self.steppers.len(), self.aircraft(), self.max_intruders());
        for (k, s) in self.steppers.iter().enumerate() {
            out.write_observations(k, s);
        }
        out
    }

    /// One [`Stepper::step`] on every stepper, `actions[k·N + i]` for aircraft `i` of stepper
    /// `k`; a stepper whose episode ended starts the next one, and the observations returned
    /// are that episode's first.
    ///
    /// # Panics
    /// If `actions` does not hold steppers × aircraft entries (a caller bug).
    pub fn step(&mut self, actions: &[Action]) -> Arrays {
        let n = self.aircraft();
        assert_eq!(
            actions.len(),
            self.steppers.len() * n,
            "one action per slot"
        );
        let mut out = Arrays::zeros(self.steppers.len(), n, self.max_intruders());
        for (k, s) in self.steppers.iter_mut().enumerate() {
            s.step(&actions[k * n..(k + 1) * n]);
            out.write_results(k, s);
            if s.is_over() {
                self.finished.push(s.record());
                let e = self.next_episode;
                self.next_episode += 1;
                s.reset(e, crate::seed::eval_episode(self.base_seed, e));
            }
            out.write_observations(k, s);
        }
        out
    }

    /// The records of the episodes that ended since the last call of this, in the order they
    /// ended.
    pub fn take_finished(&mut self) -> Vec<EpisodeRecord> {
        std::mem::take(&mut self.finished)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::{RandomPolicy, RulePolicy};
    use crate::rollout::Runner;

    fn frisco() -> (Arc<Scenario>, Vec<AircraftConfig>) {
        let sc = Arc::new(Scenario::frisco());
        let configs = vec![sc.config("X").unwrap(), sc.config("Y").unwrap()];
        (sc, configs)
    }

    /// Fleet A decided by the caller with the rule, fleet B by a fixed random policy.
    fn rule_a_random_b() -> Stepper {
        let (sc, configs) = frisco();
        Stepper::new(
            sc,
            configs,
            vec![
                None,
                Some(Box::new(RandomPolicy::new(0)) as Box<dyn Policy>),
            ],
        )
    }

    fn runner_record(seed: u64, episode: u64) -> EpisodeRecord {
        let (sc, configs) = frisco();
        let mut env = Env::new(sc, configs);
        let mut policies: Vec<Box<dyn Policy>> = vec![
            Box::new(RulePolicy::default()),
            Box::new(RandomPolicy::new(0)),
        ];
        Runner::default().run(&mut env, &mut policies, episode, seed)
    }

    /// Drives `s` to its end with the rule deciding for the caller; returns the calls made and
    /// each fleet's reward summed from the per-call results.
    fn drive_with_rule(s: &mut Stepper) -> (u32, Vec<f64>, u32) {
        let rule = RulePolicy::default();
        let n = s.env().aircraft().len();
        let mut actions = vec![Action::Hold; n];
        let (mut calls, mut steps) = (0, 0);
        let mut reward = vec![0.0; s.env().scenario().fleets.len()];
        // The steps reset took count too (fleet B may launch first).
        for i in 0..n {
            reward[s.env().aircraft()[i].fleet] += s.reward(i);
        }
        while !s.is_over() {
            assert!(
                (0..n).any(|i| s.decides(i)),
                "a call returns where the caller decides"
            );
            for (i, a) in actions.iter_mut().enumerate() {
                *a = if s.decides(i) {
                    rule.decide(s.env(), i)
                } else {
                    Action::Accelerate // never read
                };
            }
            s.step(&actions);
            calls += 1;
            steps += s.last_steps();
            for i in 0..n {
                reward[s.env().aircraft()[i].fleet] += s.reward(i);
            }
        }
        (calls, reward, steps)
    }

    #[test]
    fn an_episode_driven_from_outside_gives_the_runners_record_value_for_value() {
        let mut nmacs = 0;
        for e in 0..4u64 {
            let seed = crate::seed::eval_episode(11, e);
            let want = runner_record(seed, e);
            let mut s = rule_a_random_b();
            s.reset(e, seed);
            let first = s.last_steps();
            let (calls, reward, steps) = drive_with_rule(&mut s);
            let got = s.record();
            assert_eq!(got, want, "episode {e}");
            nmacs += want.nmac_total;
            assert_eq!(
                first + steps,
                want.steps,
                "every decision step was taken once"
            );
            assert!(calls <= want.steps);
            for (f, r) in reward.iter().enumerate() {
                assert!(
                    (r - want.fleets[f].reward_sum).abs() < 1e-9,
                    "fleet {f}: {r}"
                );
            }
        }
        assert!(nmacs > 0, "random B gives NMACs to compare");
    }

    #[test]
    fn steps_without_a_controlled_aircraft_flying_are_taken_at_once() {
        let mut s = rule_a_random_b();
        s.reset(0, 5);
        let (calls, _, _) = drive_with_rule(&mut s);
        let rec = s.record();
        // Fleet B flies on after fleet A's last arrival and before its first launch.
        assert!(calls < rec.steps, "{calls} calls for {} steps", rec.steps);
        // With every fleet fixed, reset runs the whole episode.
        let (sc, configs) = frisco();
        let mut all = Stepper::new(
            sc,
            configs,
            vec![
                Some(Box::new(RulePolicy::default()) as Box<dyn Policy>),
                Some(Box::new(RandomPolicy::new(0))),
            ],
        );
        all.reset(3, 77);
        assert!(all.is_over());
        assert_eq!(all.record(), runner_record(77, 3));
        all.step(&vec![Action::Hold; all.env().aircraft().len()]);
        assert_eq!(all.last_steps(), 0, "nothing once over");
    }

    #[test]
    fn the_flat_layout_holds_each_flying_aircrafts_observation_and_zeros_elsewhere() {
        let mut s = rule_a_random_b();
        s.reset(0, 9);
        let rule = RulePolicy::default();
        let n = s.env().aircraft().len();
        for _ in 0..40 {
            let actions: Vec<Action> = (0..n).map(|i| rule.decide(s.env(), i)).collect();
            s.step(&actions);
        }
        let k = s.env().max_intruders();
        let (mut own, mut intr, mut mask) = (
            vec![9.0; n * FEATURES],
            vec![9.0; n * k * FEATURES],
            vec![true; n * k],
        );
        s.write_observations(&mut own, &mut intr, &mut mask);
        let env = s.env();
        let flying: Vec<usize> = (0..n)
            .filter(|&i| env.aircraft()[i].status == Status::Active)
            .collect();
        assert!(flying.len() >= 2, "a step with traffic");
        assert!(flying.iter().any(|&i| env.intruder_count(i) > 0));
        for i in 0..n {
            let o = &own[i * FEATURES..(i + 1) * FEATURES];
            let x = &intr[i * k * FEATURES..(i + 1) * k * FEATURES];
            let m = &mask[i * k..(i + 1) * k];
            if flying.contains(&i) {
                assert_eq!(o, env.ownship_features(i));
                assert_eq!(x, env.intruder_features(i).concat());
                assert_eq!(m.iter().filter(|&&b| b).count(), env.intruder_count(i));
                assert!(m[..env.intruder_count(i)].iter().all(|&b| b));
            } else {
                assert!(o.iter().chain(x).all(|&v| v == 0.0) && m.iter().all(|&b| !b));
            }
        }
    }

    #[test]
    fn a_batch_runs_skysep_evals_episodes_in_order_restarting_each_stepper_as_it_ends() {
        let (seed, width) = (4, 3usize);
        let mut batch = Batch::new((0..width).map(|_| rule_a_random_b()).collect(), seed);
        let n = batch.aircraft();
        let k = batch.max_intruders();
        let rule = RulePolicy::default();
        let mut obs = batch.observe();
        let mut finished = Vec::new();
        let mut fleet_reward = vec![vec![0.0f64; 2]; width];
        let mut summed = Vec::new();
        while finished.len() < 7 {
            let mut actions = vec![Action::Hold; width * n];
            for (j, a) in actions.iter_mut().enumerate() {
                let (s, i) = (&batch.steppers()[j / n], j % n);
                assert_eq!(obs.decides[j], s.decides(i));
                if obs.decides[j] {
                    *a = rule.decide(s.env(), i);
                }
            }
            obs = batch.step(&actions);
            assert_eq!(obs.own.len(), width * n * FEATURES);
            assert_eq!(obs.intr.len(), width * n * k * FEATURES);
            for j in 0..width * n {
                let f = batch.steppers()[j / n].env().aircraft()[j % n].fleet;
                fleet_reward[j / n][f] += f64::from(obs.reward[j]);
                assert!(!(obs.terminated[j] && obs.truncated[j]));
            }
            for (kk, done) in obs.episode_done.iter().enumerate() {
                if *done {
                    summed.push(std::mem::take(&mut fleet_reward[kk]));
                    fleet_reward[kk] = vec![0.0; 2];
                }
            }
            finished.extend(batch.take_finished());
        }
        let mut episodes: Vec<u64> = finished.iter().map(|r| r.episode).collect();
        episodes.sort_unstable();
        assert_eq!(episodes, (0..finished.len() as u64).collect::<Vec<_>>());
        for (rec, r) in finished.iter().zip(&summed) {
            let want = runner_record(crate::seed::eval_episode(seed, rec.episode), rec.episode);
            assert_eq!(*rec, want, "episode {}", rec.episode);
            assert!(
                (r[0] - want.fleets[0].reward_sum).abs()
                    < 1e-3 * want.fleets[0].aircraft_steps as f64
            );
        }
    }
}
