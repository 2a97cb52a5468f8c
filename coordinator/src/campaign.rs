//! A campaign's accounting, as plain synchronous state: which episode index runs next, who
//! holds which episode, what is done, when evaluation may start. The service
//! ([`crate::service`]) wraps it with sessions, the learner registry and the weights relay;
//! here nothing waits, sleeps or touches the network, so every rule is a unit test.
//!
//! Episodes are counted when their report arrives. An episode whose actor goes away is
//! counted lost and its index is handed out again under a new id, so a campaign always ends
//! with exactly its target of completed episodes, none of them partial.

use std::collections::{HashMap, HashSet, VecDeque};
use std::time::Duration;

use skysep_proto::v1;
use skysep_sim::metrics::EpisodeRecord;
use skysep_sim::seed;

use crate::pairing::pair;
use crate::spec::CampaignSpec;

/// Training or evaluation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Phase {
    /// Sampled actions, transitions streamed to learners.
    Train,
    /// Greedy actions, reports only.
    Eval,
}

impl Phase {
    fn as_str(self) -> &'static str {
        match self {
            Phase::Train => "train",
            Phase::Eval => "eval",
        }
    }
}

/// A finished episode as the coordinator keeps it (one record of the journal).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Finished {
    /// The id it ran under.
    pub episode_id: String,
    /// Its phase.
    pub phase: Phase,
    /// Company flying each slot.
    pub fleets: Vec<String>,
    /// Policy version each slot flew (0 for fixed policies).
    pub versions: Vec<u64>,
    /// Actor that ran it.
    pub actor: String,
    /// Seconds since the coordinator started.
    pub t_s: f64,
    /// The record.
    pub record: EpisodeRecord,
    /// Progress-reward weight of each slot when the fairness rule set one (docs/learning.md#fairness);
    /// empty where every slot had 1. A re-simulation needs them to reproduce the rewards.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub progress_scales: Vec<f64>,
}

/// Training episodes the fairness rule averages mission times over.
pub const FAIRNESS_WINDOW: usize = 100;

/// What the campaign knows of a learning company's current learner when it assigns.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LearnerView {
    /// Its address, for the actors.
    pub address: String,
    /// Its Act socket on its host, for actors there ("" for none).
    pub act_socket: String,
    /// Its registration generation.
    pub generation: u64,
    /// Its latest policy version the coordinator knows: of the weights it relays, or for a
    /// private company, of the learner's version notices.
    pub weights_version: u64,
}

/// What [`Campaign::take`] decided.
#[derive(Debug, Clone, PartialEq)]
pub enum Next {
    /// Run this episode.
    Assign(v1::Assignment),
    /// Nothing can run now; ask again when something changes.
    Wait,
    /// Training is complete: the caller must confirm that every learner has published the
    /// weights of everything it committed, then call [`Campaign::open_eval`].
    CheckLearners,
}

/// Why a report was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ReportError {
    /// The report names an episode held by another actor, or another index, seed or
    /// company in a slot.
    #[error("report for episode {0} does not match its assignment")]
    Mismatch(String),
}

/// Indices of one phase: handed out in order, lost ones first again.
#[derive(Debug)]
struct PhaseState {
    target: u64,
    next: u64,
    retry: VecDeque<u64>,
    done: HashSet<u64>,
}

impl PhaseState {
    fn new(target: u64) -> Self {
        Self {
            target,
            next: 0,
            retry: VecDeque::new(),
            done: HashSet::new(),
        }
    }

    fn take(&mut self) -> Option<u64> {
        while let Some(i) = self.retry.pop_front() {
            if !self.done.contains(&i) {
                return Some(i);
            }
        }
        while self.next < self.target {
            let i = self.next;
            self.next += 1;
            if !self.done.contains(&i) {
                return Some(i);
            }
        }
        None
    }

    fn complete(&self) -> bool {
        self.done.len() as u64 >= self.target
    }
}

#[derive(Debug)]
struct Outstanding {
    actor: String,
    phase: Phase,
    index: u64,
    seed: u64,
    fleets: Vec<String>,
    /// Each slot's progress-reward weight as assigned (empty: all 1).
    progress_scales: Vec<f64>,
    /// When the lease runs out (time since the campaign started).
    deadline: Duration,
}

/// One campaign's state; see the module doc.
#[derive(Debug)]
pub struct Campaign {
    spec: CampaignSpec,
    slots: usize,
    run_nonce: String,
    train: PhaseState,
    eval: PhaseState,
    outstanding: HashMap<String, Outstanding>,
    lost: u64,
    attempts: u64,
    finished: Vec<Finished>,
    eval_ready: bool,
    barrier_started: bool,
    /// Lockstep: the version each learner must publish before the next training episode.
    await_version: HashMap<String, u64>,
}

impl Campaign {
    /// A fresh campaign of `spec` over a scenario with `slots` fleet slots; episode ids start
    /// with `run_nonce`, so ids of two coordinator runs never collide.
    pub fn new(spec: CampaignSpec, slots: usize, run_nonce: String) -> Self {
        Self {
            train: PhaseState::new(spec.episodes),
            eval: PhaseState::new(spec.eval_episodes),
            spec,
            slots,
            run_nonce,
            outstanding: HashMap::new(),
            lost: 0,
            attempts: 0,
            finished: Vec::new(),
            eval_ready: false,
            barrier_started: false,
            await_version: HashMap::new(),
        }
    }

    /// Counts finished episodes of an earlier run (from the journal) as done; a second record
    /// of the same phase and index is ignored. Returns how many were taken.
    pub fn resume(&mut self, records: impl IntoIterator<Item = Finished>) -> usize {
        let mut n = 0;
        for f in records {
            if self.phase_mut(f.phase).done.insert(f.record.episode) {
                self.finished.push(f);
                n += 1;
            }
        }
        n
    }

    /// The campaign's file.
    pub fn spec(&self) -> &CampaignSpec {
        &self.spec
    }

    fn phase_mut(&mut self, p: Phase) -> &mut PhaseState {
        match p {
            Phase::Train => &mut self.train,
            Phase::Eval => &mut self.eval,
        }
    }

    /// Names of the companies that train (whose learners matter for evaluation).
    pub fn learning_fleets(&self) -> Vec<String> {
        self.spec
            .fleets
            .iter()
            .filter(|c| c.policy.is_learnable())
            .map(|c| c.name.clone())
            .collect()
    }

    /// The next episode for `actor` at time `now` (since the campaign started), given each
    /// learning company's current learner (`learner(name)`, `None` while it has none or no
    /// weights yet). The assignment is a lease of `lease_s` seconds ([`Campaign::expire`]).
    pub fn take(
        &mut self,
        actor: &str,
        now: Duration,
        learner: impl Fn(&str) -> Option<LearnerView>,
    ) -> Next {
        let lockstep = self.spec.lockstep;
        if lockstep && !self.train.complete() {
            let behind = self
                .await_version
                .iter()
                .any(|(f, v)| learner(f).is_none_or(|l| l.weights_version < *v));
            if !self.outstanding.is_empty() || behind {
                return Next::Wait;
            }
        }
        let (phase, index) = if let Some(i) = self.train.take() {
            (Phase::Train, i)
        } else if self.train.complete() {
            if !self.eval_ready {
                if !self.barrier_started {
                    self.barrier_started = true;
                    return Next::CheckLearners;
                }
                return Next::Wait;
            }
            match self.eval.take() {
                Some(i) => (Phase::Eval, i),
                None => return Next::Wait,
            }
        } else {
            return Next::Wait;
        };
        let seed = match phase {
            Phase::Train => seed::train_episode(self.spec.seed, index),
            Phase::Eval => seed::eval_episode(self.spec.seed, index),
        };
        let who = pair(
            self.spec.pairing,
            self.spec.fleets.len(),
            self.slots,
            index,
            seed,
        );
        let scales = if phase == Phase::Train && self.spec.fairness > 0.0 {
            self.progress_scales()
        } else {
            HashMap::new()
        };
        if !scales.is_empty() && index.is_multiple_of(100) {
            tracing::info!(
                episode = index,
                ?scales,
                "fairness: progress-reward weights"
            );
        }
        let mut fleets = Vec::with_capacity(self.slots);
        for (slot, &c) in who.iter().enumerate() {
            let co = &self.spec.fleets[c];
            let (address, act_socket, min_version, learner_generation) = if co.policy.is_learnable()
            {
                match learner(&co.name) {
                    Some(l) => (l.address, l.act_socket, l.weights_version, l.generation),
                    None => {
                        // Not ready: put the episode back and wait for a learner.
                        self.phase_mut(phase).retry.push_front(index);
                        return Next::Wait;
                    }
                }
            } else {
                (String::new(), String::new(), 0, 0)
            };
            fleets.push(v1::FleetAssignment {
                slot: slot as u32,
                policy: Some(co.wire_policy()),
                learner_address: address,
                sample: phase == Phase::Train,
                min_version,
                learner_generation,
                // Signed by the service for the actor that takes it.
                ticket: None,
                private_weights: co.is_private(),
                progress_scale: scales.get(&co.name).copied().unwrap_or(0.0),
                // Only a private fleet's actors ask its learner through Act.
                act_socket: if co.is_private() {
                    act_socket
                } else {
                    String::new()
                },
            });
        }
        self.attempts += 1;
        let id = format!(
            "{}-{}-{index}-{}",
            self.run_nonce,
            phase.as_str(),
            self.attempts
        );
        self.outstanding.insert(
            id.clone(),
            Outstanding {
                actor: actor.to_string(),
                phase,
                index,
                seed,
                fleets: fleets
                    .iter()
                    .map(|f| f.policy.as_ref().map_or(String::new(), |p| p.fleet.clone()))
                    .collect(),
                // 0 on the wire means 1, as the actor reads it.
                progress_scales: if scales.is_empty() {
                    Vec::new()
                } else {
                    fleets
                        .iter()
                        .map(|f| {
                            if f.progress_scale == 0.0 {
                                1.0
                            } else {
                                f.progress_scale
                            }
                        })
                        .collect()
                },
                deadline: now + Duration::from_secs(self.spec.lease_s),
            },
        );
        Next::Assign(v1::Assignment {
            episode_id: id,
            seed,
            episode: index,
            fleets,
            train: phase == Phase::Train,
        })
    }

    /// Each company's progress-reward weight under the fairness rule: (T_c / T̄)^κ from the
    /// mean mission times of the last [`FAIRNESS_WINDOW`] finished training episodes, clamped
    /// to [1/4, 4]; empty (everyone 1) until every company has an arrival in the window.
    pub fn progress_scales(&self) -> HashMap<String, f64> {
        let mut sums: HashMap<&str, (f64, u64)> = HashMap::new();
        for f in self
            .finished
            .iter()
            .rev()
            .filter(|f| f.phase == Phase::Train)
            .take(FAIRNESS_WINDOW)
        {
            for (name, fl) in f.fleets.iter().zip(&f.record.fleets) {
                let e = sums.entry(name.as_str()).or_default();
                e.0 += fl.mission_time_sum_s;
                e.1 += u64::from(fl.successes);
            }
        }
        let times: Vec<(&str, f64)> = self
            .spec
            .fleets
            .iter()
            .filter_map(|c| {
                let (t, n) = sums.get(c.name.as_str()).copied().unwrap_or_default();
                (n > 0).then(|| (c.name.as_str(), t / n as f64))
            })
            .collect();
        if times.len() < self.spec.fleets.len() || times.is_empty() {
            return HashMap::new();
        }
        let mean = times.iter().map(|t| t.1).sum::<f64>() / times.len() as f64;
        times
            .into_iter()
            .map(|(n, t)| {
                let s = (t / mean).powf(self.spec.fairness).clamp(0.25, 4.0);
                (n.to_string(), s)
            })
            .collect()
    }

    /// Every learner is up to date after training: evaluation may start.
    pub fn open_eval(&mut self) {
        self.eval_ready = true;
    }

    /// A company's learner was replaced: lockstep stops waiting for the old one's versions.
    pub fn learner_replaced(&mut self, fleet: &str) {
        self.await_version.remove(fleet);
    }

    /// Puts these episodes back in the queue (their actor is gone or failed them); ids not
    /// outstanding are ignored. Returns how many were lost.
    pub fn lose(&mut self, ids: impl IntoIterator<Item = String>) -> u64 {
        let mut n = 0;
        for id in ids {
            if let Some(o) = self.outstanding.remove(&id) {
                self.phase_mut(o.phase).retry.push_back(o.index);
                n += 1;
            }
        }
        self.lost += n;
        n
    }

    /// Takes back every episode whose lease ran out by `now`: they count as lost and are
    /// re-issued; a report under their old ids is ignored. Returns the expired ids.
    pub fn expire(&mut self, now: Duration) -> Vec<String> {
        let mut ids: Vec<String> = self
            .outstanding
            .iter()
            .filter(|(_, o)| o.deadline <= now)
            .map(|(id, _)| id.clone())
            .collect();
        ids.sort();
        self.lose(ids.clone());
        ids
    }

    /// Records `actor`'s report of an episode (already checked against the scenario and
    /// decoded as `record`, `t_s` seconds into the run). `Ok(Some(f))`: newly finished, to be
    /// journaled; `Ok(None)`: not outstanding or already done, ignored.
    pub fn complete(
        &mut self,
        actor: &str,
        r: &v1::EpisodeReport,
        record: EpisodeRecord,
        t_s: f64,
    ) -> Result<Option<&Finished>, ReportError> {
        match self.outstanding.get(&r.episode_id) {
            None => return Ok(None),
            // A report must be the episode that was assigned: same actor, index, seed and
            // companies in each slot, or it is not a real episode of this campaign.
            Some(o)
                if o.actor != actor
                    || o.index != r.episode
                    || o.seed != record.seed
                    || o.fleets.len() != r.fleets.len()
                    || o.fleets.iter().zip(&r.fleets).any(|(a, b)| *a != b.fleet) =>
            {
                return Err(ReportError::Mismatch(r.episode_id.clone()));
            }
            Some(_) => {}
        }
        let Some(o) = self.outstanding.remove(&r.episode_id) else {
            return Ok(None);
        };
        if !self.phase_mut(o.phase).done.insert(o.index) {
            return Ok(None);
        }
        if self.spec.lockstep && o.phase == Phase::Train {
            for fr in &r.fleets {
                let learns = self
                    .spec
                    .fleets
                    .iter()
                    .any(|c| c.name == fr.fleet && c.policy.is_learnable());
                if learns {
                    self.await_version
                        .insert(fr.fleet.clone(), fr.policy_version + 1);
                }
            }
        }
        self.finished.push(Finished {
            episode_id: r.episode_id.clone(),
            phase: o.phase,
            fleets: o.fleets,
            versions: r.fleets.iter().map(|f| f.policy_version).collect(),
            actor: actor.to_string(),
            t_s,
            record,
            progress_scales: o.progress_scales,
        });
        Ok(self.finished.last())
    }

    /// Every finished episode so far, in order of arrival.
    pub fn finished(&self) -> &[Finished] {
        &self.finished
    }

    /// Episodes done, of both phases.
    pub fn done(&self) -> u64 {
        (self.train.done.len() + self.eval.done.len()) as u64
    }

    /// Episodes the campaign runs, of both phases.
    pub fn target(&self) -> u64 {
        self.train.target + self.eval.target
    }

    /// Episodes lost so far (and re-run).
    pub fn lost(&self) -> u64 {
        self.lost
    }

    /// True once every training and evaluation episode has been reported.
    pub fn is_finished(&self) -> bool {
        self.train.complete() && self.eval.complete()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::spec::{Company, Pairing};
    use skysep_sim::policy::PolicyKind;

    fn spec(lockstep: bool, episodes: u64, eval: u64) -> CampaignSpec {
        CampaignSpec {
            scenario: None,
            episodes,
            eval_episodes: eval,
            seed: 3,
            pairing: Pairing::Fixed,
            lockstep,
            lease_s: 10,
            fairness: 0.0,
            fleets: vec![
                Company::new("A", PolicyKind::Ppoa2c, "X"),
                Company::new("B", PolicyKind::RuleBased, "Y"),
            ],
        }
    }

    fn view(version: u64, generation: u64) -> impl Fn(&str) -> Option<LearnerView> {
        move |f| {
            (f == "A").then(|| LearnerView {
                address: "http://a".into(),
                act_socket: String::new(),
                generation,
                weights_version: version,
            })
        }
    }

    fn assign(c: &mut Campaign, actor: &str, version: u64) -> v1::Assignment {
        match c.take(actor, Duration::ZERO, view(version, 1)) {
            Next::Assign(a) => a,
            other => panic!("expected an assignment, got {other:?}"),
        }
    }

    fn report(a: &v1::Assignment, version: u64) -> v1::EpisodeReport {
        v1::EpisodeReport {
            episode_id: a.episode_id.clone(),
            episode: a.episode,
            seed: a.seed,
            fleets: vec![
                v1::FleetReport {
                    fleet: "A".into(),
                    policy_version: version,
                    ..Default::default()
                },
                v1::FleetReport {
                    fleet: "B".into(),
                    ..Default::default()
                },
            ],
            ..Default::default()
        }
    }

    fn record(a: &v1::Assignment) -> EpisodeRecord {
        EpisodeRecord {
            episode: a.episode,
            seed: a.seed,
            ..Default::default()
        }
    }

    fn finish(c: &mut Campaign, actor: &str, a: &v1::Assignment, version: u64) {
        let f = c
            .complete(actor, &report(a, version), record(a), 0.0)
            .unwrap();
        assert!(f.is_some(), "{} should finish", a.episode_id);
    }

    #[test]
    fn lockstep_waits_for_the_learner_to_publish_each_update() {
        let mut c = Campaign::new(spec(true, 3, 0), 2, "n".into());
        let a = assign(&mut c, "x", 0);
        assert_eq!(
            c.take("y", Duration::ZERO, view(0, 1)),
            Next::Wait,
            "one episode at a time"
        );
        finish(&mut c, "x", &a, 0);
        assert_eq!(
            c.take("x", Duration::ZERO, view(0, 1)),
            Next::Wait,
            "version 1 not published yet"
        );
        let b = assign(&mut c, "x", 1);
        assert_eq!((b.episode, b.fleets[0].min_version), (1, 1));
    }

    #[test]
    fn a_lost_episode_is_reissued_under_a_new_id_and_counted_once() {
        let mut c = Campaign::new(spec(false, 2, 0), 2, "n".into());
        let a = assign(&mut c, "x", 0);
        let b = assign(&mut c, "y", 0);
        assert_eq!(c.lose([a.episode_id.clone(), "unknown".into()]), 1);
        let again = assign(&mut c, "y", 0);
        assert_eq!(again.episode, a.episode);
        assert_ne!(again.episode_id, a.episode_id);
        // The lost id's late report is ignored; the re-issued one counts.
        assert_eq!(c.complete("x", &report(&a, 0), record(&a), 0.0), Ok(None));
        finish(&mut c, "y", &again, 0);
        finish(&mut c, "y", &b, 0);
        assert!(c.is_finished());
        assert_eq!((c.done(), c.lost(), c.finished().len()), (2, 1, 2));
    }

    #[test]
    fn an_episode_held_past_its_lease_is_taken_back_and_reissued() {
        let mut c = Campaign::new(spec(false, 2, 0), 2, "n".into());
        let a = assign(&mut c, "stuck", 0); // at t = 0, lease 10 s
        assert!(c.expire(Duration::from_secs(9)).is_empty());
        assert_eq!(
            c.expire(Duration::from_secs(10)),
            vec![a.episode_id.clone()]
        );
        assert_eq!(c.lost(), 1);
        let again = assign(&mut c, "other", 0);
        assert_eq!(again.episode, a.episode);
        // The stuck actor's late report counts for nothing; the re-issued one counts once.
        assert_eq!(
            c.complete("stuck", &report(&a, 0), record(&a), 11.0),
            Ok(None)
        );
        finish(&mut c, "other", &again, 0);
        assert_eq!(c.done(), 1);
    }

    #[test]
    fn a_report_from_the_wrong_actor_is_refused_and_changes_nothing() {
        let mut c = Campaign::new(spec(false, 1, 0), 2, "n".into());
        let a = assign(&mut c, "x", 0);
        let e = c
            .complete("y", &report(&a, 0), record(&a), 0.0)
            .unwrap_err();
        assert_eq!(e, ReportError::Mismatch(a.episode_id.clone()));
        assert_eq!(c.done(), 0);
        finish(&mut c, "x", &a, 0);
    }

    #[test]
    fn a_report_of_another_seed_or_company_is_refused_and_changes_nothing() {
        let mut c = Campaign::new(spec(false, 1, 0), 2, "n".into());
        let a = assign(&mut c, "x", 0);
        let mut other_seed = record(&a);
        other_seed.seed ^= 1;
        let e = c.complete("x", &report(&a, 0), other_seed, 0.0);
        assert_eq!(e, Err(ReportError::Mismatch(a.episode_id.clone())));
        let mut swapped = report(&a, 0);
        swapped.fleets.swap(0, 1);
        let e = c.complete("x", &swapped, record(&a), 0.0);
        assert_eq!(e, Err(ReportError::Mismatch(a.episode_id.clone())));
        assert_eq!(c.done(), 0);
        finish(&mut c, "x", &a, 0);
        assert_eq!(c.done(), 1);
    }

    #[test]
    fn evaluation_opens_only_after_the_learner_check() {
        let mut c = Campaign::new(spec(false, 1, 2), 2, "n".into());
        let a = assign(&mut c, "x", 0);
        finish(&mut c, "x", &a, 0);
        assert_eq!(c.take("x", Duration::ZERO, view(1, 1)), Next::CheckLearners);
        assert_eq!(
            c.take("x", Duration::ZERO, view(1, 1)),
            Next::Wait,
            "the check is asked for once"
        );
        c.open_eval();
        let e = assign(&mut c, "x", 1);
        assert!(!e.train && !e.fleets[0].sample);
        assert_eq!(e.seed, seed::eval_episode(3, 0));
    }

    #[test]
    fn no_learner_means_the_episode_waits_at_the_front_of_the_queue() {
        let mut c = Campaign::new(spec(false, 2, 0), 2, "n".into());
        assert_eq!(c.take("x", Duration::ZERO, |_| None), Next::Wait);
        assert_eq!(assign(&mut c, "x", 0).episode, 0);
    }

    #[test]
    fn resumed_records_are_not_run_again() {
        let mut c = Campaign::new(spec(false, 3, 0), 2, "n".into());
        let a = assign(&mut c, "x", 0);
        finish(&mut c, "x", &a, 0);
        let journal = c.finished().to_vec();
        let mut d = Campaign::new(spec(false, 3, 0), 2, "m".into());
        assert_eq!(d.resume(journal.iter().cloned().chain(journal.clone())), 1);
        let next: Vec<u64> = (0..2).map(|_| assign(&mut d, "x", 0).episode).collect();
        assert_eq!(next, vec![1, 2]);
        assert_eq!(d.take("x", Duration::ZERO, view(0, 1)), Next::Wait);
    }

    #[test]
    fn assignments_carry_the_current_learner_generation() {
        let mut c = Campaign::new(spec(true, 2, 0), 2, "n".into());
        let a = match c.take("x", Duration::ZERO, view(0, 7)) {
            Next::Assign(a) => a,
            n => panic!("{n:?}"),
        };
        assert_eq!(a.fleets[0].learner_generation, 7);
        assert_eq!(a.fleets[1].learner_generation, 0, "fixed policies take any");
        finish(&mut c, "x", &a, 0);
        // Swapped: the new learner restarts at version 0; lockstep must not wait for 1.
        assert_eq!(c.take("x", Duration::ZERO, view(0, 8)), Next::Wait);
        c.learner_replaced("A");
        let b = match c.take("x", Duration::ZERO, view(0, 8)) {
            Next::Assign(b) => b,
            n => panic!("{n:?}"),
        };
        assert_eq!(b.fleets[0].learner_generation, 8);
    }

    #[test]
    fn the_fairness_rule_weights_the_slower_company_up_from_public_mission_times() {
        let mut sp = spec(false, 4, 0);
        sp.fairness = 1.0;
        let mut c = Campaign::new(sp, 2, "f".into());
        let a = assign(&mut c, "x", 0);
        assert!(
            a.fleets.iter().all(|f| f.progress_scale == 0.0),
            "no times yet: everyone 1"
        );
        // A flew 2 aircraft home in 600 s in all, B 2 in 1200 s: T_A 300 s, T_B 600 s.
        let mut rec = record(&a);
        rec.fleets = vec![
            skysep_sim::metrics::FleetEpisode {
                successes: 2,
                mission_time_sum_s: 600.0,
                ..Default::default()
            },
            skysep_sim::metrics::FleetEpisode {
                successes: 2,
                mission_time_sum_s: 1200.0,
                ..Default::default()
            },
        ];
        c.complete("x", &report(&a, 0), rec, 0.0).unwrap();
        let b = assign(&mut c, "x", 0);
        let (sa, sb) = (b.fleets[0].progress_scale, b.fleets[1].progress_scale);
        assert!((sa - 300.0 / 450.0).abs() < 1e-12, "{sa}");
        assert!((sb - 600.0 / 450.0).abs() < 1e-12, "{sb}");
        // A coordinator killed -9 and restarted on its journal weighs the same: the weights
        // come from the journaled outcomes only.
        let mut sp = spec(false, 4, 0);
        sp.fairness = 1.0;
        let mut d = Campaign::new(sp, 2, "f".into());
        assert_eq!(d.resume(c.finished().to_vec()), 1);
        assert_eq!(d.progress_scales(), c.progress_scales());
        let e = assign(&mut d, "x", 0);
        assert_eq!(
            (e.fleets[0].progress_scale, e.fleets[1].progress_scale),
            (sa, sb)
        );
    }
}
