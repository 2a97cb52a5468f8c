//! `Act`, private inference: a stream's opens checked against its ticket, each step against
//! the episode's bounds and the learner's own earlier decisions, and the good steps answered
//! one forward per weights version (docs/privacy.md).

use std::collections::{HashMap, HashSet};
use std::sync::Arc;
use std::sync::atomic::Ordering;

use skysep_node::identity::Peer;
use skysep_proto::convert;
use skysep_proto::v1;
use skysep_sim::model::ACTIONS;
use skysep_sim::policy::{ActionMode, Ppoa2cWeights, Sampler};
use tonic::{Status, Streaming};

use crate::act::{ActEpisode, group_by_weights};
use crate::service::state::{LearnerService, unix_ms};

impl LearnerService {
    /// The weights `Act` decides with now: the published version's.
    pub(super) fn act_weights(&self) -> Result<Arc<Ppoa2cWeights>, Status> {
        self.shared
            .act_weights
            .lock()
            .map(|w| Arc::clone(&w))
            .map_err(|_| Status::internal("lock"))
    }

    /// The next request of an `Act` stream, within the idle bound and until shutdown.
    pub(super) async fn act_next(
        &self,
        inbound: &mut Streaming<v1::ActRequest>,
    ) -> Result<Option<v1::ActRequest>, Status> {
        self.act_wait(inbound.message()).await?
    }

    /// Waits for an actor's next request (`next`), within the idle bound and until shutdown.
    pub(super) async fn act_wait<T>(&self, next: impl Future<Output = T>) -> Result<T, Status> {
        let idle = self.shared.settings.limits.stream_idle;
        tokio::select! {
            m = tokio::time::timeout(idle, next) => m.map_err(|_| {
                Status::deadline_exceeded(format!(
                    "no Act request for {} s (--stream-idle-s); stream ended",
                    idle.as_secs_f64()
                ))
            }),
            _ = self.shared.shutdown.cancelled() => Err(Status::unavailable("learner is shutting down")),
        }
    }

    /// Opens one episode of an `Act` stream: checked (handle, fleet, episode id, ticket),
    /// then the version it asks for awaited; its pinned weights and sampler.
    pub(super) async fn act_open(
        &self,
        peer: &Peer,
        open: v1::ActOpen,
        open_now: &HashMap<u32, ActEpisode>,
    ) -> Result<ActEpisode, Status> {
        let s = &self.shared;
        if open_now.contains_key(&open.handle) {
            return Err(Status::invalid_argument(format!(
                "open.handle {} is already open",
                open.handle
            )));
        }
        if open_now.len() >= s.settings.act.episodes {
            return Err(Status::resource_exhausted(format!(
                "{} episodes are open on this Act stream (the limit, --max-act-episodes)",
                s.settings.act.episodes
            )));
        }
        if open.fleet != s.settings.fleet {
            return Err(Status::permission_denied(format!(
                "this learner acts for fleet `{}` only; open names fleet `{}`",
                s.settings.fleet, open.fleet
            )));
        }
        if open.episode_id.is_empty() || open.episode_id.len() > 256 {
            return Err(Status::invalid_argument(
                "open.episode_id: 1 to 256 bytes required",
            ));
        }
        let grant = self.check_ticket(peer, &open.episode_id, open.ticket.as_ref())?;
        // One open per episode: an oracle costs an assignment per episode's worth of answers.
        // (An actor whose stream breaks fails the episode; the coordinator re-runs it under a
        // new id and ticket, so a legitimate actor never opens an id twice.)
        if !s
            .act_opened
            .lock()
            .map_err(|_| Status::internal("lock"))?
            .insert(&open.episode_id, grant.expires_unix_ms, unix_ms())
        {
            return Err(Status::already_exists(format!(
                "episode {} was already opened on this learner: a ticket grants one open",
                open.episode_id
            )));
        }
        let wait = s.settings.act.version_wait;
        let deadline = tokio::time::Instant::now() + wait;
        let mut rx = s.weights.clone();
        while rx.borrow_and_update().version < open.min_version {
            tokio::select! {
                r = rx.changed() => r.map_err(|_| Status::unavailable("learner is shutting down"))?,
                _ = tokio::time::sleep_until(deadline) => return Err(Status::failed_precondition(format!(
                    "open.min_version {} not reached in {} s (--act-version-wait-s); this learner is at version {}",
                    open.min_version, wait.as_secs_f64(), self.version()
                ))),
                _ = s.shutdown.cancelled() => return Err(Status::unavailable("learner is shutting down")),
            }
        }
        Ok(ActEpisode {
            weights: self.act_weights()?,
            sampler: Sampler::new(
                if open.sample {
                    ActionMode::Sample
                } else {
                    ActionMode::Greedy
                },
                open.seed,
            ),
            next: 0,
            max_steps: match grant.max_steps {
                0 => (s.settings.act.steps, "--max-act-steps"),
                n => (
                    n.min(s.settings.act.steps),
                    "its ticket's budget: the scenario's decision steps",
                ),
            },
            max_rows: (grant.max_rows as usize > 0)
                .then_some(grant.max_rows as usize)
                .filter(|&n| n < s.settings.act.rows),
            ownship: grant.ownship.map(crate::ownship::Ownships::new),
        })
    }

    /// Checks one step of an open episode; its rows.
    pub(super) fn act_step(
        &self,
        step: &v1::ActStep,
        ep: Option<&ActEpisode>,
        twice: bool,
    ) -> Result<convert::ActRows, Status> {
        let limits = self.shared.settings.act;
        let ep = ep.ok_or_else(|| {
            Status::invalid_argument(format!("step.handle {} is not open", step.handle))
        })?;
        if twice {
            return Err(Status::invalid_argument(format!(
                "two steps of episode handle {} in one request",
                step.handle
            )));
        }
        if step.step != ep.next {
            return Err(Status::invalid_argument(format!(
                "step.step {} out of order (expected {})",
                step.step, ep.next
            )));
        }
        let (max_steps, why) = ep.max_steps;
        if ep.next >= max_steps {
            return Err(Status::resource_exhausted(format!(
                "more than {max_steps} steps in one episode ({why})"
            )));
        }
        if let Some(max) = ep.max_rows
            && step.intruder_counts.len() > max
        {
            return Err(Status::invalid_argument(format!(
                "step.intruder_counts: {} rows; this episode's ticket allows {max} (its fleet's aircraft)",
                step.intruder_counts.len()
            )));
        }
        let rows = convert::act_rows(step, limits.rows)
            .map_err(|e| Status::invalid_argument(e.to_string()))?;
        if let Some(o) = &ep.ownship {
            o.check(step.step, &step.aircraft, &step.own)
                .map_err(Status::invalid_argument)?;
        }
        Ok(rows)
    }

    /// Answers one request of an actor's `Act` stream: its opens, then its steps in one
    /// batched forward per weights version, then its closes; `open` is the stream's
    /// episodes. `Err` ends the stream.
    pub(super) async fn act_request(
        &self,
        peer: &Peer,
        req: v1::ActRequest,
        open: &mut HashMap<u32, ActEpisode>,
    ) -> Result<v1::ActResponse, Status> {
        let s = &self.shared;
        let refused = |handle: u32, st: &Status| {
            tracing::warn!(target: "skysep::audit", event = "refused", peer = %peer, rpc = "Act", handle, code = ?st.code(), reason = st.message(), "Act open or step refused");
            v1::ActRefused {
                handle,
                code: st.code() as i32,
                message: st.message().to_string(),
            }
        };
        let mut resp = v1::ActResponse::default();
        for o in req.open {
            let handle = o.handle;
            match self.act_open(peer, o, open).await {
                Ok(ep) => {
                    resp.opened.push(v1::ActOpened {
                        handle,
                        policy_version: ep.weights.version,
                    });
                    open.insert(handle, ep);
                }
                Err(st) => resp.refused.push(refused(handle, &st)),
            }
        }
        // The request's good steps, grouped by the weights their episodes pinned: one
        // forward of all a group's rows, back to back.
        let mut good = Vec::new();
        let mut stepped = HashSet::new();
        for (k, st) in req.step.iter().enumerate() {
            let twice = !stepped.insert(st.handle);
            match self.act_step(st, open.get(&st.handle), twice) {
                Ok(rows) => {
                    let w = Arc::clone(&open[&st.handle].weights);
                    good.push((w, (st.handle, k, rows)));
                }
                Err(e) => {
                    // A bad step ends its episode; the stream's others go on.
                    open.remove(&st.handle);
                    resp.refused.push(refused(st.handle, &e));
                }
            }
        }
        let (items, forwards): (Vec<_>, Vec<_>) = group_by_weights(good)
            .into_iter()
            .map(|(w, steps)| {
                let mut all = convert::ActRows::default();
                let items: Vec<(u32, usize, usize)> = steps
                    .into_iter()
                    .map(|(handle, k, rows)| {
                        all.own.extend_from_slice(&rows.own);
                        all.intruders.extend_from_slice(&rows.intruders);
                        all.counts.extend_from_slice(&rows.counts);
                        (handle, k, rows.len())
                    })
                    .collect();
                (items, s.batcher.forward(w, all))
            })
            .unzip();
        let forwards = futures::future::join_all(forwards).await;
        for (items, f) in items.iter().zip(forwards) {
            let f = f.map_err(Status::unavailable)?;
            let mut r0 = 0;
            for &(handle, k, n) in items {
                let rows = r0..r0 + n;
                r0 += n;
                let Some(ep) = open.get_mut(&handle) else {
                    continue;
                };
                let (actions, logp) = ep
                    .sampler
                    .decide(&f.logits[rows.start * ACTIONS..rows.end * ACTIONS]);
                if let Some(o) = &mut ep.ownship {
                    let st = &req.step[k];
                    o.record(st.step, &st.aircraft, &st.own, &actions);
                }
                resp.decision.push(v1::ActDecision {
                    handle,
                    step: ep.next,
                    actions,
                    logp,
                    value: f.values[rows].to_vec(),
                    batch_rows: f.batch_rows,
                });
                ep.next += 1;
            }
        }
        for h in &req.close {
            open.remove(h);
        }
        s.batcher
            .counters
            .decisions
            .fetch_add(resp.decision.len() as u64, Ordering::Relaxed);
        Ok(resp)
    }
}

/// An open `Act` stream's state between its requests (its slot freed when it ends).
pub(super) struct ActStream {
    pub(super) service: LearnerService,
    pub(super) peer: Peer,
    pub(super) inbound: Streaming<v1::ActRequest>,
    pub(super) open: HashMap<u32, ActEpisode>,
    pub(super) _slot: crate::act::StreamSlot,
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::service::settings::LearnerSettings;
    use crate::service::testing;

    fn learner() -> LearnerService {
        testing::learner(LearnerSettings::default())
    }

    fn episode(
        svc: &LearnerService,
        next: u32,
        max_steps: u32,
        max_rows: Option<usize>,
    ) -> ActEpisode {
        ActEpisode {
            weights: svc.act_weights().unwrap(),
            sampler: Sampler::new(ActionMode::Greedy, 1),
            next,
            max_steps: (max_steps, "its ticket"),
            max_rows,
            ownship: None,
        }
    }

    /// Step `step` of handle 3 with `rows` aircraft, no intruders.
    fn step(step: u32, rows: usize) -> v1::ActStep {
        testing::act_step(3, step, rows)
    }

    #[tokio::test]
    async fn a_step_is_refused_unopened_twice_out_of_order_past_its_budget_or_wider_than_its_ticket()
     {
        let svc = learner();
        let ep = episode(&svc, 4, 5, Some(2));
        let msg = |r: Result<convert::ActRows, Status>| r.map(|_| ()).unwrap_err();
        let e = msg(svc.act_step(&step(4, 1), None, false));
        assert!(e.message().contains("handle 3 is not open"), "{e:?}");
        let e = msg(svc.act_step(&step(4, 1), Some(&ep), true));
        assert!(
            e.message().contains("two steps of episode handle 3"),
            "{e:?}"
        );
        let e = msg(svc.act_step(&step(3, 1), Some(&ep), false));
        assert!(e.message().contains("out of order (expected 4)"), "{e:?}");
        let e = msg(svc.act_step(&step(4, 3), Some(&ep), false));
        assert!(e.message().contains("ticket allows 2"), "{e:?}");
        let spent = episode(&svc, 5, 5, None);
        let e = msg(svc.act_step(&step(5, 1), Some(&spent), false));
        assert_eq!(e.code(), tonic::Code::ResourceExhausted);
        assert!(
            e.message()
                .contains("more than 5 steps in one episode (its ticket)"),
            "{e:?}"
        );
        let mut bad = step(4, 1);
        bad.own[0] = f32::NAN;
        assert!(svc.act_step(&bad, Some(&ep), false).is_err());
        let rows = svc.act_step(&step(4, 2), Some(&ep), false).unwrap();
        assert_eq!((rows.len(), rows.counts.clone()), (2, vec![0, 0]));
    }

    #[tokio::test]
    async fn act_decides_with_the_published_versions_weights() {
        let svc = learner();
        let w = svc.act_weights().unwrap();
        assert_eq!(w.version, svc.version());
        let published = svc.weights_watch().borrow().clone();
        let parsed = Ppoa2cWeights::from_safetensors(&published.safetensors).unwrap();
        let own = [[0.5f32, 0.4, 0.5, 0.0]];
        let mut ws = skysep_sim::policy::ppoa2c::Workspace::default();
        let (mut l1, mut v1, mut l2, mut v2) = (vec![], vec![], vec![], vec![]);
        w.forward(&own, &[&[]], &mut ws, &mut l1, &mut v1);
        parsed.forward(&own, &[&[]], &mut ws, &mut l2, &mut v2);
        assert_eq!((l1, v1), (l2, v2));
    }
}
