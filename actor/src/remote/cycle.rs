//! A group's cycle: gather every running episode's private rows into one request per
//! learner, hand the answers to the episodes' policies, decide the shared learning fleets in
//! one batched forward, step every episode, and finish the ones that ended or failed.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use skysep_proto::v1::{self};
use skysep_sim::model::{ACTIONS, FEATURES};
use skysep_sim::policy::ppoa2c::Workspace;
use skysep_sim::policy::{Ppoa2cWeights, Sampler};
use skysep_sim::rollout::Episode;
use tokio::sync::oneshot;

use crate::remote::episode::{LearnerKey, Outcome, PrivateEpisode};
use crate::remote::link::Link;
use crate::remote::policy::{DecisionSlot, observe};

/// A private fleet of a running episode.
pub(super) struct Seat {
    pub(super) index: usize,
    pub(super) link: usize,
    pub(super) handle: u32,
    pub(super) open: Option<v1::ActOpen>,
    pub(super) version: Option<u64>,
    pub(super) slot: Arc<Mutex<DecisionSlot>>,
}

/// A shared learning fleet of a running episode.
pub(super) struct LocalSeat {
    pub(super) index: usize,
    pub(super) weights: Arc<Ppoa2cWeights>,
    pub(super) sampler: Sampler,
    pub(super) slot: Arc<Mutex<DecisionSlot>>,
}

/// An episode a group is running.
pub(super) struct Running {
    pub(super) episode: Episode,
    pub(super) seats: Vec<Seat>,
    pub(super) locals: Vec<LocalSeat>,
    pub(super) reply: oneshot::Sender<Outcome>,
}

/// Fails a seat's next step with `why` (the policy stops its episode).
pub(super) fn fail_seat(seat: &Seat, why: &str) {
    if let Ok(mut s) = seat.slot.lock()
        && s.failure.is_none()
    {
        s.failure = Some(why.to_string());
    }
}

/// A group's state: its learners and its running episodes.
#[derive(Default)]
pub(super) struct Cycle {
    pub(super) links: Vec<Link>,
    pub(super) keys: Vec<LearnerKey>,
    pub(super) running: Vec<Running>,
    /// Buffers of the shared fleets' batched forward.
    pub(super) ws: Workspace,
    pub(super) own: Vec<[f32; FEATURES]>,
    pub(super) logits: Vec<f32>,
    pub(super) values: Vec<f32>,
}

impl Cycle {
    pub(super) fn add(&mut self, e: PrivateEpisode) {
        let mut seats = Vec::with_capacity(e.private.len());
        for mut pf in e.private {
            let link = match self.keys.iter().position(|k| *k == pf.learner) {
                Some(l) => l,
                None => {
                    self.keys.push(pf.learner.clone());
                    self.links.push(Link {
                        connect: Arc::clone(&pf.connect),
                        client: None,
                        stream: None,
                        next_handle: 0,
                        closing: Vec::new(),
                    });
                    self.keys.len() - 1
                }
            };
            let l = &mut self.links[link];
            // Handles are not reused within a stream before 2^32 opens.
            let handle = l.next_handle;
            l.next_handle = l.next_handle.wrapping_add(1);
            pf.open.handle = handle;
            seats.push(Seat {
                index: pf.index,
                link,
                handle,
                open: Some(pf.open),
                version: None,
                slot: pf.slot,
            });
        }
        let locals = e
            .local
            .into_iter()
            .map(|l| LocalSeat {
                index: l.index,
                weights: l.weights,
                sampler: Sampler::new(l.mode, l.seed),
                slot: l.slot,
            })
            .collect();
        self.running.push(Running {
            episode: e.episode,
            seats,
            locals,
            reply: e.reply,
        });
    }

    /// This cycle's request to each learner: new episodes' opens, every episode's step for
    /// the private aircraft alive now, and the ended episodes' closes.
    pub(super) fn requests(&mut self) -> Vec<v1::ActRequest> {
        let mut reqs = vec![v1::ActRequest::default(); self.links.len()];
        for (req, l) in reqs.iter_mut().zip(&mut self.links) {
            req.close = std::mem::take(&mut l.closing);
        }
        for r in &mut self.running {
            for seat in &mut r.seats {
                let req = &mut reqs[seat.link];
                if let Some(o) = seat.open.take() {
                    req.open.push(o);
                }
                let ids = r.episode.env().fleet_active(seat.index);
                if ids.is_empty() {
                    continue;
                }
                let step = seat.slot.lock().map(|s| s.step).unwrap_or(0);
                req.step
                    .push(observe(r.episode.env(), ids, seat.handle, step));
            }
        }
        reqs
    }

    /// Hands each learner's answer to the seats it concerns; a learner that gave none
    /// fails every seat waiting on it, and its stream is dropped (reopened next cycle).
    pub(super) fn dispatch(&mut self, answers: Vec<Option<Result<v1::ActResponse, String>>>) {
        let mut by_handle: Vec<HashMap<u32, (usize, usize)>> =
            vec![HashMap::new(); self.links.len()];
        for (ri, r) in self.running.iter().enumerate() {
            for (si, s) in r.seats.iter().enumerate() {
                by_handle[s.link].insert(s.handle, (ri, si));
            }
        }
        for (link, a) in answers.into_iter().enumerate() {
            let resp = match a {
                None => continue,
                Some(Ok(r)) => r,
                Some(Err(why)) => {
                    let (fleet, addr, _) = &self.keys[link];
                    let why = format!("learner {fleet} ({addr}): {why}");
                    self.links[link].stream = None;
                    for s in self.running.iter().flat_map(|r| &r.seats) {
                        if s.link == link {
                            fail_seat(s, &why);
                        }
                    }
                    continue;
                }
            };
            let seat = |h: u32| by_handle[link].get(&h).copied();
            for o in resp.opened {
                if let Some((ri, si)) = seat(o.handle) {
                    self.running[ri].seats[si].version = Some(o.policy_version);
                }
            }
            for d in resp.decision {
                if let Some((ri, si)) = seat(d.handle)
                    && let Ok(mut s) = self.running[ri].seats[si].slot.lock()
                {
                    s.decision = Some(d);
                }
            }
            for x in resp.refused {
                if let Some((ri, si)) = seat(x.handle) {
                    let (fleet, addr, _) = &self.keys[link];
                    let why = format!(
                        "learner {fleet} ({addr}): {:?}: {}",
                        tonic::Code::from(x.code),
                        x.message
                    );
                    fail_seat(&self.running[ri].seats[si], &why);
                }
            }
        }
        // An episode whose open was never answered cannot act.
        for s in self.running.iter().flat_map(|r| &r.seats) {
            if s.version.is_none() {
                fail_seat(s, "the learner did not answer the episode's open");
            }
        }
    }

    /// Decides the shared learning fleets of every episode: one forward per set of weights
    /// over all their aircraft alive now, then each episode's draws from its own generator
    /// in aircraft order, as its local policy would.
    pub(super) fn decide_locally(&mut self) {
        let Cycle {
            running,
            ws,
            own,
            logits,
            values,
            ..
        } = self;
        let mut pending: Vec<(usize, usize)> = Vec::new();
        for (ri, r) in running.iter().enumerate() {
            for (li, l) in r.locals.iter().enumerate() {
                if !r.episode.env().fleet_active(l.index).is_empty() {
                    pending.push((ri, li));
                }
            }
        }
        while let Some(&(r0, l0)) = pending.first() {
            let w = Arc::clone(&running[r0].locals[l0].weights);
            let (batch, rest): (Vec<_>, Vec<_>) = pending
                .into_iter()
                .partition(|&(ri, li)| Arc::ptr_eq(&running[ri].locals[li].weights, &w));
            pending = rest;
            own.clear();
            for &(ri, li) in &batch {
                let env = running[ri].episode.env();
                let ids = env.fleet_active(running[ri].locals[li].index);
                own.extend(ids.iter().map(|&i| *env.ownship_features(i)));
            }
            let run: &[Running] = running;
            let intr = batch.iter().flat_map(|&(ri, li)| {
                let env = run[ri].episode.env();
                env.fleet_active(run[ri].locals[li].index)
                    .iter()
                    .map(move |&i| &env.intruder_features(i)[..env.intruder_count(i)])
            });
            w.forward_iter(own, intr, ws, logits, values);
            let rows = own.len() as u32;
            let mut at = 0;
            for (ri, li) in batch {
                let r = &mut running[ri];
                let n = r.episode.env().fleet_active(r.locals[li].index).len();
                let l = &mut r.locals[li];
                let (actions, logp) = l.sampler.decide(&logits[at * ACTIONS..(at + n) * ACTIONS]);
                if let Ok(mut s) = l.slot.lock() {
                    s.decision = Some(v1::ActDecision {
                        handle: 0,
                        step: s.step,
                        actions,
                        logp,
                        value: values[at..at + n].to_vec(),
                        batch_rows: rows,
                    });
                }
                at += n;
            }
        }
    }

    /// Steps every episode once with the decisions handed to its policies (the private
    /// fleets' by [`Cycle::dispatch`], the shared ones' by [`Cycle::decide_locally`]), then
    /// hands back those that ended.
    pub(super) fn step(&mut self) {
        for r in &mut self.running {
            r.episode.step();
        }
        let mut i = 0;
        while i < self.running.len() {
            if self.running[i].episode.is_done() {
                let r = self.running.swap_remove(i);
                self.finish(r, None);
            } else {
                i += 1;
            }
        }
    }

    fn finish(&mut self, r: Running, why: Option<&str>) {
        for s in &r.seats {
            self.links[s.link].closing.push(s.handle);
        }
        let versions = r
            .seats
            .iter()
            .map(|s| (s.index, s.version.unwrap_or(0)))
            .collect();
        // A refusal still pending (the fleet had no aircraft to act for since) stops it too.
        let pending = r.seats.iter().find_map(|s| match s.version {
            None => Some("the learner did not answer the episode's open".to_string()),
            Some(_) => s.slot.lock().ok().and_then(|x| x.failure.clone()),
        });
        let (record, flights, failure) = r.episode.finish();
        let _ = r.reply.send(Outcome {
            record,
            flights,
            failure: why.map(str::to_string).or(failure).or(pending),
            versions,
        });
    }

    pub(super) fn fail_all(&mut self, why: &str) {
        for r in std::mem::take(&mut self.running) {
            self.finish(r, Some(why));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use skysep_sim::policy::{ActionMode, Policy};
    use skysep_sim::{Action, Env};

    use crate::remote::episode::LocalFleet;
    use crate::remote::policy::RemotePolicy;
    use crate::remote::testing::private_episode;

    /// What a well-behaved learner answers: every open opened at version 7, every step
    /// decided (action 1 for every aircraft).
    fn answer(req: &v1::ActRequest) -> v1::ActResponse {
        v1::ActResponse {
            opened: req
                .open
                .iter()
                .map(|o| v1::ActOpened {
                    handle: o.handle,
                    policy_version: 7,
                })
                .collect(),
            decision: req
                .step
                .iter()
                .map(|st| {
                    let rows = st.intruder_counts.len();
                    v1::ActDecision {
                        handle: st.handle,
                        step: st.step,
                        actions: vec![1; rows],
                        logp: vec![-1.0; rows],
                        value: vec![0.5; rows],
                        batch_rows: rows as u32,
                    }
                })
                .collect(),
            refused: vec![],
        }
    }

    /// Runs cycles with well-behaved answers until some private aircraft is alive (the
    /// first aircraft launch after a few steps).
    fn cycle_until_stepping(c: &mut Cycle) -> v1::ActRequest {
        for _ in 0..1000 {
            let reqs = c.requests();
            assert_eq!(reqs.len(), 1, "one request per learner");
            if !reqs[0].step.is_empty() {
                return reqs.into_iter().next().unwrap();
            }
            let a = answer(&reqs[0]);
            c.dispatch(vec![Some(Ok(a))]);
            c.decide_locally();
            c.step();
        }
        panic!("no private aircraft in 1000 steps");
    }

    #[tokio::test]
    async fn a_group_asks_once_per_cycle_for_all_its_episodes_and_a_refusal_fails_only_its_own() {
        let mut c = Cycle::default();
        let (e0, _r0) = private_episode(1);
        let (e1, mut r1) = private_episode(1);
        c.add(e0);
        c.add(e1);
        let first = c.requests();
        assert_eq!(
            first[0].open.len(),
            2,
            "both episodes open in the first request"
        );
        assert_eq!(
            first[0].open.iter().map(|o| o.handle).collect::<Vec<_>>(),
            vec![0, 1]
        );
        c.dispatch(vec![Some(Ok(answer(&first[0])))]);
        c.decide_locally();
        c.step();
        let req = cycle_until_stepping(&mut c);
        assert!(req.open.is_empty(), "an episode is opened once");
        // The two episodes have one seed: each asks for the same aircraft, in one request.
        assert_eq!(req.step.len(), 2);
        assert_eq!(req.step[0].own, req.step[1].own);
        // The learner refuses episode 1; episode 0 is decided.
        let mut a = answer(&req);
        a.decision.retain(|d| d.handle == 0);
        a.refused.push(v1::ActRefused {
            handle: 1,
            code: tonic::Code::PermissionDenied as i32,
            message: "ticket revoked".into(),
        });
        c.dispatch(vec![Some(Ok(a))]);
        c.decide_locally();
        c.step();
        let o1 = r1.try_recv().expect("episode 1 ended");
        let why = o1.failure.expect("episode 1 failed");
        assert!(
            why.contains("PermissionDenied") && why.contains("ticket revoked"),
            "{why}"
        );
        assert_eq!(o1.versions, vec![(0, 7)]);
        assert_eq!(c.running.len(), 1, "episode 0 goes on");
        // Its close rides on the next request.
        let next = c.requests();
        assert_eq!(next[0].close, vec![1]);
    }

    #[tokio::test]
    async fn a_broken_stream_fails_every_episode_waiting_on_that_learner_and_is_reopened() {
        let mut c = Cycle::default();
        let (e0, mut r0) = private_episode(2);
        c.add(e0);
        let first = c.requests();
        c.dispatch(vec![Some(Ok(answer(&first[0])))]);
        c.decide_locally();
        c.step();
        let _ = cycle_until_stepping(&mut c);
        c.dispatch(vec![Some(Err("Unavailable: connection reset".into()))]);
        assert!(
            c.links[0].stream.is_none(),
            "the stream is dropped, to be reopened"
        );
        c.decide_locally();
        c.step();
        let o = r0.try_recv().expect("the episode ended");
        let why = o.failure.expect("it failed");
        assert!(
            why.contains("learner A") && why.contains("connection reset"),
            "{why}"
        );
        assert!(c.running.is_empty());
    }

    #[tokio::test]
    async fn an_episode_whose_open_went_unanswered_cannot_act() {
        let mut c = Cycle::default();
        let (e0, mut r0) = private_episode(3);
        c.add(e0);
        let first = c.requests();
        let mut a = answer(&first[0]);
        a.opened.clear();
        c.dispatch(vec![Some(Ok(a))]);
        c.decide_locally();
        c.step();
        cycle_until_done(&mut c);
        let o = r0.try_recv().expect("the episode ended");
        assert!(
            o.failure
                .unwrap()
                .contains("did not answer the episode's open")
        );
    }

    /// Cycles with well-behaved answers until no episode is left.
    fn cycle_until_done(c: &mut Cycle) {
        for _ in 0..10_000 {
            if c.running.is_empty() {
                return;
            }
            let reqs = c.requests();
            let a = answer(&reqs[0]);
            c.dispatch(vec![Some(Ok(a))]);
            c.decide_locally();
            c.step();
        }
        panic!("the episode did not end");
    }

    /// Decides action 1 for every aircraft, as `answer` does for the private fleet.
    struct Ones(Vec<f32>, Vec<f32>);

    impl Policy for Ones {
        fn name(&self) -> &str {
            "ones"
        }
        fn reset(&mut self, _: u64) {}
        fn act(&mut self, _: &Env, ids: &[usize], out: &mut [Action]) {
            out.iter_mut().for_each(|o| *o = Action::ALL[1]);
            self.0 = vec![-1.0; ids.len()];
            self.1 = vec![0.5; ids.len()];
        }
        fn learning_outputs(&self) -> Option<(&[f32], &[f32])> {
            Some((&self.0, &self.1))
        }
    }

    #[tokio::test]
    async fn a_shared_fleets_forward_batched_across_a_groups_episodes_acts_as_local_inference() {
        let sc = Arc::new(skysep_sim::Scenario::frisco());
        let configs = || vec![sc.config("X").unwrap(), sc.config("Y").unwrap()];
        let bytes = skysep_sim::model::to_safetensors(
            &skysep_sim::model::random_weights(skysep_sim::model::NetSpec::default(), 4),
            0,
        )
        .unwrap();
        let w = Arc::new(Ppoa2cWeights::from_safetensors(&bytes).unwrap());
        let seeds = [11u64, 12, 13];
        let mut c = Cycle::default();
        let mut replies = Vec::new();
        for &seed in &seeds {
            // PPOA2C(X) private (answered by `answer`), PPOA2C(Y) shared: both in the group.
            let (mut e, rx) = private_episode(seed);
            let (a, a_slot) = RemotePolicy::new(skysep_sim::seed::policy(seed, 0));
            let (b, slot) = RemotePolicy::new(skysep_sim::seed::policy(seed, 1));
            e.private[0].slot = a_slot;
            e.episode = Episode::start(
                Env::new(Arc::clone(&sc), configs()),
                vec![Box::new(a), Box::new(b)],
                vec![true, true],
                0,
                seed,
            );
            e.local.push(LocalFleet {
                index: 1,
                weights: Arc::clone(&w),
                mode: ActionMode::Sample,
                seed: skysep_sim::seed::policy(seed, 1),
                slot,
            });
            c.add(e);
            replies.push(rx);
        }
        cycle_until_done(&mut c);
        for (k, (&seed, mut rx)) in seeds.iter().zip(replies).enumerate() {
            let got = rx.try_recv().expect("the episode ended");
            assert_eq!(got.failure, None);
            let mut env = Env::new(Arc::clone(&sc), configs());
            let mut local: Vec<Box<dyn Policy>> = vec![
                Box::new(Ones(vec![], vec![])),
                Box::new(skysep_sim::policy::Ppoa2cPolicy::new(
                    Arc::clone(&w),
                    ActionMode::Sample,
                )),
            ];
            let (rec, flights) = skysep_sim::rollout::Runner::default().run_recording(
                &mut env,
                &mut local,
                &[true, true],
                0,
                seed,
            );
            assert_eq!(got.record, rec, "episode {k}: the same episode");
            let (g, l) = (&got.flights[1], &flights[1]);
            assert_eq!(g.actions, l.actions, "episode {k}: B's actions");
            for (x, y) in g
                .logp
                .iter()
                .chain(&g.value)
                .zip(l.logp.iter().chain(&l.value))
            {
                assert!((x - y).abs() <= 1e-5 * (1.0 + y.abs()), "{x} vs {y}");
            }
        }
    }
}
