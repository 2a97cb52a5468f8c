//! `PushEpisode`: an actor's episode taken chunk by chunk, every check made before anything
//! changes, committed only whole and queued for its update.

use std::sync::Arc;
use std::sync::atomic::Ordering;

use skysep_node::identity::Peer;
use skysep_proto::convert;
use skysep_proto::v1;
use skysep_sim::trajectory::Transitions;
use tonic::{Status, Streaming};

use crate::service::state::{LearnerService, Shared, unix_ms};

impl LearnerService {
    pub(super) async fn receive(
        &self,
        peer: &Peer,
        mut stream: Streaming<v1::TrajectoryChunk>,
    ) -> Result<v1::PushEpisodeResponse, Status> {
        let s = &self.shared;
        let limits = s.settings.limits;
        let _push = Arc::clone(&s.pushes).try_acquire_owned().map_err(|_| {
            tracing::warn!(target: "skysep::audit", event = "limit", limit = "inflight_pushes", value = limits.inflight_pushes, peer = %peer, "push refused");
            Status::resource_exhausted(format!(
                "{} pushes are in flight on this learner (the limit, --max-inflight-pushes)",
                limits.inflight_pushes
            ))
        })?;
        // Memory the open pushes hold, in KiB, released when this push ends.
        let mut held = Vec::new();
        let mut steps = Transitions::default();
        let mut head: Option<(String, u64)> = None;
        let mut expires_ms = u64::MAX;
        let mut done = false;
        let mut next_seq = 0u32;
        loop {
            let next = tokio::time::timeout(limits.stream_idle, stream.message())
                .await
                .map_err(|_| {
                    Status::deadline_exceeded(format!(
                        "no chunk for {} s (--stream-idle-s); episode dropped",
                        limits.stream_idle.as_secs_f64()
                    ))
                })??;
            let Some(chunk) = next else { break };
            let kib = (prost::Message::encoded_len(&chunk) / 1024 + 1) as u32;
            let permit = tokio::time::timeout(
                limits.stream_idle,
                Arc::clone(&s.push_bytes).acquire_many_owned(kib),
            )
            .await
            .map_err(|_| {
                tracing::warn!(target: "skysep::audit", event = "limit", limit = "inflight_bytes", value = limits.inflight_bytes, peer = %peer, "push refused");
                Status::resource_exhausted(format!(
                    "open pushes hold {} MiB (the limit, --max-inflight-bytes); episode dropped",
                    limits.inflight_bytes >> 20
                ))
            })?
            .map_err(|_| Status::unavailable("learner is shutting down"))?;
            held.push(permit);
            if done {
                return Err(Status::invalid_argument("chunk after the last chunk"));
            }
            check_chunk_identity(&s.settings.fleet, &chunk)?;
            if head.is_none() {
                expires_ms = self
                    .check_ticket(peer, &chunk.episode_id, chunk.ticket.as_ref())?
                    .expires_unix_ms;
                if s.seen
                    .lock()
                    .map_err(|_| Status::internal("lock"))?
                    .contains(&chunk.episode_id)
                {
                    return Err(Status::already_exists(format!(
                        "episode {} was already committed",
                        chunk.episode_id
                    )));
                }
                self.check_version(chunk.policy_version)?;
                head = Some((chunk.episode_id.clone(), chunk.policy_version));
            }
            check_chunk_order(head.as_ref(), &chunk, next_seq)?;
            next_seq += 1;
            let t = chunk
                .transitions
                .ok_or_else(|| Status::invalid_argument("transitions: missing"))?;
            // Bounded before decoding: the count comes from the length of one column.
            if steps.len() + t.actions.len() > s.settings.max_episode_transitions {
                return Err(Status::resource_exhausted(format!(
                    "episode exceeds {} transitions",
                    s.settings.max_episode_transitions
                )));
            }
            convert::append_chunk(&mut steps, chunk.features, t)
                .map_err(|e| Status::invalid_argument(e.to_string()))?;
            done = chunk.last;
        }
        let Some((id, v)) = head else {
            return Err(Status::invalid_argument("empty stream: no chunks"));
        };
        if !done {
            return Err(Status::invalid_argument(
                "stream ended before the chunk with last = true; episode dropped",
            ));
        }
        let lag = self.check_version(v)?;
        if !s
            .seen
            .lock()
            .map_err(|_| Status::internal("lock"))?
            .insert(&id, expires_ms, unix_ms())
        {
            return Err(Status::already_exists(format!(
                "episode {id} was already committed"
            )));
        }
        let n = steps.len() as u64;
        if n > 0 && s.settings.train {
            let slot = QueuedSlot::enter(s, &id);
            // Back-pressure: a full queue holds the actor's stream open until there is room.
            // A push cancelled while it waits drops `slot`, which uncounts the episode.
            s.queue
                .send((id.clone(), v, steps))
                .await
                .map_err(|_| Status::unavailable("learner is shutting down"))?;
            slot.hand_over();
        }
        s.accepted.fetch_add(1, Ordering::Relaxed);
        s.transitions.fetch_add(n, Ordering::Relaxed);
        s.metrics.episodes.inc();
        s.metrics.transitions.inc_by(n);
        s.metrics.lag.observe(lag as f64);
        Ok(v1::PushEpisodeResponse {
            transitions: n,
            learner_version: self.version(),
        })
    }
}

/// A chunk is for this learner's fleet and names its episode in at most 256 bytes.
fn check_chunk_identity(fleet: &str, chunk: &v1::TrajectoryChunk) -> Result<(), Status> {
    if chunk.fleet != fleet {
        return Err(Status::permission_denied(format!(
            "this learner trains fleet `{fleet}` only; got fleet `{}`",
            chunk.fleet
        )));
    }
    if chunk.episode_id.is_empty() || chunk.episode_id.len() > 256 {
        return Err(Status::invalid_argument(
            "episode_id: 1 to 256 bytes required",
        ));
    }
    Ok(())
}

/// A chunk continues the episode its stream began (`head`: id and policy version) and comes
/// in sequence.
fn check_chunk_order(
    head: Option<&(String, u64)>,
    chunk: &v1::TrajectoryChunk,
    next_seq: u32,
) -> Result<(), Status> {
    if let Some((id, v)) = head
        && (*id != chunk.episode_id || *v != chunk.policy_version)
    {
        return Err(Status::invalid_argument(
            "episode_id and policy_version must be the same in every chunk",
        ));
    }
    if chunk.seq != next_seq {
        return Err(Status::invalid_argument(format!(
            "seq {} out of order (expected {next_seq})",
            chunk.seq
        )));
    }
    Ok(())
}

/// An episode counted in `queued` on its way into the training queue. Once handed over, the
/// training task uncounts it when its update is published; dropped before (the push was
/// cancelled or the queue closed), it uncounts itself and forgets the episode id, so no fault
/// leaves a count behind for the coordinator's evaluation barrier to wait on, and a retry of
/// the same push is trained on rather than refused as a duplicate.
struct QueuedSlot<'a> {
    shared: &'a Shared,
    id: &'a str,
    handed_over: bool,
}

impl<'a> QueuedSlot<'a> {
    fn enter(shared: &'a Shared, id: &'a str) -> Self {
        shared.queued.fetch_add(1, Ordering::SeqCst);
        shared.metrics.queued.inc();
        Self {
            shared,
            id,
            handed_over: false,
        }
    }

    fn hand_over(mut self) {
        self.handed_over = true;
    }
}

impl Drop for QueuedSlot<'_> {
    fn drop(&mut self) {
        if !self.handed_over {
            self.shared.queued.fetch_sub(1, Ordering::SeqCst);
            self.shared.metrics.queued.dec();
            if let Ok(mut seen) = self.shared.seen.lock() {
                seen.forget(self.id);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::settings::LearnerSettings;
    use crate::service::testing;

    fn chunk(fleet: &str, id: &str, version: u64, seq: u32) -> v1::TrajectoryChunk {
        v1::TrajectoryChunk {
            fleet: fleet.into(),
            episode_id: id.into(),
            policy_version: version,
            seq,
            ..Default::default()
        }
    }

    #[test]
    fn a_chunk_of_another_fleet_or_with_a_bad_id_is_refused_naming_why() {
        assert!(check_chunk_identity("A", &chunk("A", "e1", 0, 0)).is_ok());
        let e = check_chunk_identity("A", &chunk("B", "e1", 0, 0)).unwrap_err();
        assert_eq!(e.code(), tonic::Code::PermissionDenied);
        assert!(
            e.message().contains("fleet `A` only; got fleet `B`"),
            "{e:?}"
        );
        for id in [String::new(), "x".repeat(257)] {
            let e = check_chunk_identity("A", &chunk("A", &id, 0, 0)).unwrap_err();
            assert!(e.message().contains("1 to 256 bytes"), "{e:?}");
        }
    }

    #[test]
    fn a_chunk_must_continue_its_streams_episode_and_version_in_sequence() {
        let head = ("e1".to_string(), 4);
        assert!(check_chunk_order(None, &chunk("A", "e1", 4, 0), 0).is_ok());
        assert!(check_chunk_order(Some(&head), &chunk("A", "e1", 4, 2), 2).is_ok());
        for other in [chunk("A", "e2", 4, 2), chunk("A", "e1", 5, 2)] {
            let e = check_chunk_order(Some(&head), &other, 2).unwrap_err();
            assert!(
                e.message().contains("must be the same in every chunk"),
                "{e:?}"
            );
        }
        let e = check_chunk_order(Some(&head), &chunk("A", "e1", 4, 3), 2).unwrap_err();
        assert!(
            e.message().contains("seq 3 out of order (expected 2)"),
            "{e:?}"
        );
    }

    #[tokio::test]
    async fn an_episode_dropped_before_the_queue_takes_it_is_uncounted_and_forgotten() {
        let svc = testing::learner(LearnerSettings::default());
        let s = &svc.shared;
        assert!(s.seen.lock().unwrap().insert("e1", u64::MAX, 0));
        let slot = QueuedSlot::enter(s, "e1");
        assert_eq!(svc.queued(), 1);
        drop(slot); // the push was cancelled while it waited for room
        assert_eq!(svc.queued(), 0);
        assert!(
            !s.seen.lock().unwrap().contains("e1"),
            "a retry must be taken"
        );
        assert!(s.seen.lock().unwrap().insert("e2", u64::MAX, 0));
        QueuedSlot::enter(s, "e2").hand_over();
        assert_eq!(
            svc.queued(),
            1,
            "handed over: the training task uncounts it"
        );
        assert!(s.seen.lock().unwrap().contains("e2"));
    }
}
