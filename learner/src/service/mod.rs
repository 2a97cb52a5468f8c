//! The learner as a gRPC service: takes its own fleet's episodes from actors (committed only
//! whole), trains on them one update per episode, and publishes each new version's weights.
//!
//! Every check on incoming data happens before anything changes: a refused episode leaves the
//! counters (but the refusal counter), the queue, the known episode ids and the policy as
//! they were.
//!
//! One file per concern: `settings` (what a learner is, the bounds on a peer), `state` (what
//! the handlers and the training task share), `metrics`, `grant` (episodes taken once; what a
//! ticket grants), `push` (`PushEpisode`), `act_stream` (`Act`, private inference), `act_conn` (the same on the Act connection) and
//! `train_loop` (updates and publishing). This file starts the service and answers the RPCs
//! by calling them.

mod act_conn;
mod act_stream;
mod grant;
mod metrics;
mod push;
mod settings;
mod state;
#[cfg(test)]
mod testing;
mod train_loop;

pub use metrics::LearnerMetrics;
pub use settings::{LearnerLimits, LearnerSettings};
pub use state::{LearnerService, TrainerTask, UPDATE_LOG_CAP, UpdateRecord};

use std::collections::HashMap;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use futures::{Stream, StreamExt};
use prometheus_client::registry::Registry;
use skysep_node::identity::{Identity, Peer, peer_of};
use skysep_node::ticket::{self, TicketKeys};
use skysep_proto::v1::{self, learner_server::Learner};
use tokio::sync::{Semaphore, mpsc, watch};
use tokio_util::sync::CancellationToken;
use tonic::{Request, Response, Status, Streaming};

use crate::act::Batcher;
use crate::ppo::Trainer;
use skysep_node::tensorboard::EventWriter;

use act_stream::ActStream;
use grant::{Grant, SeenIds};
use state::{Queued, Shared, unix_ms};
use train_loop::{train_loop, weights_of};

impl LearnerService {
    /// Wraps `trainer` as fleet `settings.fleet`'s learner and starts training on what
    /// arrives; the task stops (after a final checkpoint) when `shutdown` fires.
    pub fn start(
        trainer: Trainer,
        settings: LearnerSettings,
        registry: &mut Registry,
        shutdown: CancellationToken,
    ) -> Result<(Self, TrainerTask), String> {
        let (qtx, qrx) = mpsc::channel::<Queued>(settings.queue.max(1));
        let board = match &settings.tensorboard {
            Some(dir) => Some(
                EventWriter::create(dir, &format!("learner-{}", settings.fleet))
                    .map_err(|e| format!("--tensorboard {}: {e}", dir.display()))?,
            ),
            None => None,
        };
        let (first, first_act) = weights_of(&settings.fleet, &trainer)?;
        let (wtx, wrx) = watch::channel(Arc::new(first));
        let metrics = LearnerMetrics::new();
        metrics.register(registry);
        metrics.version.set(trainer.version as i64);
        let device = format!("{:?}", trainer.net.device()).to_lowercase();
        let shared = Arc::new(Shared {
            version: AtomicU64::new(trainer.version),
            accepted: AtomicU64::new(0),
            stale: AtomicU64::new(0),
            rejected: AtomicU64::new(0),
            transitions: AtomicU64::new(0),
            queued: AtomicU64::new(0),
            skipped: AtomicU64::new(0),
            superseded: std::sync::atomic::AtomicBool::new(false),
            seen: Mutex::new(SeenIds::new(settings.limits.remembered_ids)),
            act_opened: Mutex::new(SeenIds::new(settings.limits.remembered_ids)),
            tickets: Mutex::new(None),
            pushes: Arc::new(Semaphore::new(settings.limits.inflight_pushes.max(1))),
            push_bytes: Arc::new(Semaphore::new(
                (settings.limits.inflight_bytes / 1024).clamp(1, Semaphore::MAX_PERMITS),
            )),
            watchers: Arc::new(AtomicUsize::new(0)),
            queue: qtx,
            updates: Mutex::new(Vec::new()),
            snapshots: Mutex::new(Default::default()),
            weights: wrx,
            act_weights: Mutex::new(first_act),
            batcher: Batcher::start(
                settings.act,
                metrics.act_steps.clone(),
                metrics.act_rows.clone(),
            ),
            info: (
                trainer.net.spec.embed as u32,
                trainer.net.spec.hidden as u32,
                device,
            ),
            metrics,
            shutdown: shutdown.clone(),
            settings,
        });
        let handle = tokio::spawn(train_loop(Arc::clone(&shared), trainer, qrx, wtx, board));
        Ok((Self { shared }, TrainerTask { handle }))
    }

    /// From now on every episode needs a valid ticket (docs/security.md#tickets); called by
    /// the node under TLS with a coordinator. Until a key is learned pushes are refused
    /// UNAVAILABLE (actors retry them).
    pub fn require_tickets(&self) {
        if let Ok(mut t) = self.shared.tickets.lock() {
            t.get_or_insert_with(|| (TicketKeys::default(), 0));
        }
    }

    /// What the coordinator answered a registration: its ticket key and this learner's
    /// generation.
    pub fn registered(&self, ticket_key: &[u8], generation: u64) {
        if let Ok(mut t) = self.shared.tickets.lock()
            && let Some((keys, g)) = t.as_mut()
        {
            if !ticket_key.is_empty() && !keys.learn(ticket_key) {
                tracing::warn!("the coordinator's ticket key is not an Ed25519 key; ignored");
            }
            *g = generation;
        }
    }

    /// Episode ids remembered now.
    pub fn remembered_ids(&self) -> usize {
        self.shared.seen.lock().map_or(0, |s| s.len())
    }

    /// The weights published at `version` if a snapshot was kept (see
    /// [`LearnerSettings::snapshot_every`]); it and every older snapshot are dropped.
    pub fn snapshot(&self, version: u64) -> Option<Arc<v1::Weights>> {
        let mut snaps = self.shared.snapshots.lock().ok()?;
        let w = snaps.remove(&version);
        snaps.retain(|&v, _| v > version);
        w
    }

    /// The updates so far (the first [`UPDATE_LOG_CAP`]), in order.
    pub fn updates(&self) -> Vec<UpdateRecord> {
        self.shared
            .updates
            .lock()
            .map(|u| u.clone())
            .unwrap_or_default()
    }

    /// The published weights as they change (in-process subscribers).
    pub fn weights_watch(&self) -> watch::Receiver<Arc<v1::Weights>> {
        self.shared.weights.clone()
    }

    /// Committed episodes whose update is not yet published.
    pub fn queued(&self) -> u64 {
        self.shared.queued.load(Ordering::SeqCst)
    }

    /// A learner started later owns this learner's fleet now (see
    /// `node::keep_registered`).
    pub fn superseded(&self) -> bool {
        self.shared.superseded.load(Ordering::SeqCst)
    }

    /// Records that a newer learner owns the fleet.
    pub fn mark_superseded(&self) {
        self.shared.superseded.store(true, Ordering::SeqCst);
    }

    /// `Act` so far: episode steps decided, requests they came in, forwards run, rows in
    /// those forwards.
    pub fn act_counters(&self) -> (u64, u64, u64, u64) {
        let c = &self.shared.batcher.counters;
        (
            c.decisions.load(Ordering::Relaxed),
            c.requests.load(Ordering::Relaxed),
            c.batches.load(Ordering::Relaxed),
            c.rows.load(Ordering::Relaxed),
        )
    }

    /// The current policy version.
    pub fn version(&self) -> u64 {
        self.shared.version.load(Ordering::SeqCst)
    }

    fn info(&self) -> v1::LearnerInfo {
        let s = &self.shared;
        v1::LearnerInfo {
            fleet: s.settings.fleet.clone(),
            config: s.settings.config.clone(),
            policy: format!("ppoa2c:{}", s.settings.config),
            version: self.version(),
            embed: s.info.0,
            hidden: s.info.1,
            features: skysep_proto::FEATURES,
            max_policy_lag: s.settings.max_policy_lag,
            episodes_accepted: s.accepted.load(Ordering::Relaxed),
            episodes_stale: s.stale.load(Ordering::Relaxed),
            episodes_rejected: s.rejected.load(Ordering::Relaxed),
            transitions_accepted: s.transitions.load(Ordering::Relaxed),
            device: s.info.2.clone(),
            queued: s.queued.load(Ordering::SeqCst),
            updates_skipped: s.skipped.load(Ordering::Relaxed),
            weights_private: s.settings.private,
            act_decisions: s.batcher.counters.decisions.load(Ordering::Relaxed),
            act_forwards: s.batcher.counters.batches.load(Ordering::Relaxed),
            act_requests: s.batcher.counters.requests.load(Ordering::Relaxed),
        }
    }

    /// Checks version lag; `Err` is the status to return.
    fn check_version(&self, v: u64) -> Result<u64, Status> {
        let cur = self.version();
        if v > cur {
            return Err(Status::invalid_argument(format!(
                "policy_version {v} is newer than this learner's version {cur}"
            )));
        }
        let lag = cur - v;
        if lag > self.shared.settings.max_policy_lag {
            return Err(Status::failed_precondition(format!(
                "stale: policy_version {v}, learner at {cur}, max policy lag {}",
                self.shared.settings.max_policy_lag
            )));
        }
        Ok(lag)
    }

    /// Checks the ticket of an episode's first chunk, or of an `Act` open (when tickets are
    /// required); what it grants.
    fn check_ticket(
        &self,
        peer: &Peer,
        episode_id: &str,
        ticket: Option<&v1::Ticket>,
    ) -> Result<Grant, Status> {
        let t = self
            .shared
            .tickets
            .lock()
            .map_err(|_| Status::internal("lock"))?;
        let Some((keys, generation)) = t.as_ref() else {
            return Ok(Grant::UNTICKETED);
        };
        if keys.is_empty() {
            return Err(Status::unavailable(
                "this learner has not registered with its coordinator yet; retry",
            ));
        }
        let actor = match peer.identity() {
            Some(i @ Identity::Actor { .. }) => i,
            _ => {
                return Err(Status::permission_denied(
                    "only actors push or act in episodes",
                ));
            }
        };
        let c = ticket::check(
            keys,
            ticket,
            ticket::Expect {
                episode_id,
                fleet: &self.shared.settings.fleet,
                generation: *generation,
                actor,
                now_ms: unix_ms(),
            },
        );
        match c {
            Ok(c) => Ok(Grant {
                expires_unix_ms: c.expires_unix_ms,
                max_steps: c.max_steps,
                max_rows: c.max_rows,
                // A coordinator older than the ownship fields (0), or a bound that is no
                // number: no check rather than one that refuses every step.
                ownship: (c.max_speed_change > 0.0
                    && c.max_speed_change.is_finite()
                    && c.max_rows > 0)
                    .then_some(crate::ownship::OwnshipBounds {
                        max_speed_change: c.max_speed_change,
                        command_delay: c.command_delay_steps,
                        max_aircraft: c.max_rows as usize,
                    }),
            }),
            // A key not learned yet: the coordinator restarted and this learner has not
            // re-registered; the actor's retry will find it.
            Err(e @ ticket::TicketError::UnknownKey) => Err(Status::unavailable(e.to_string())),
            Err(e) => {
                tracing::warn!(target: "skysep::audit", event = "refused", peer = %peer, episode = %episode_id, reason = %e, "episode refused: ticket");
                Err(Status::permission_denied(e.to_string()))
            }
        }
    }

    /// Refuses a weights call on a private learner to anyone but its company's operators
    /// (whom the rule table alone admits); under plaintext nobody is, so nobody gets them.
    fn check_weights_caller(&self, peer: &Peer) -> Result<(), Status> {
        let fleet = &self.shared.settings.fleet;
        match peer {
            _ if !self.shared.settings.private => Ok(()),
            Peer::Verified(i @ Identity::Operator { .. }) if i.company() == Some(fleet) => Ok(()),
            _ => {
                let s = Status::permission_denied(format!(
                    "{peer} may not have company `{fleet}`'s weights: they are private (--private) and go only to its operators, over mutual TLS"
                ));
                tracing::warn!(target: "skysep::audit", event = "refused", peer = %peer, reason = s.message(), "weights refused: private");
                Err(s)
            }
        }
    }
}

type WeightsStream = Pin<Box<dyn Stream<Item = Result<v1::Weights, Status>> + Send>>;

type ActResponses = Pin<Box<dyn Stream<Item = Result<v1::ActResponse, Status>> + Send>>;
type VersionStream = Pin<Box<dyn Stream<Item = Result<v1::PolicyVersion, Status>> + Send>>;

/// One open `WatchWeights` stream, uncounted when the stream is dropped.
struct WatcherSlot(Arc<AtomicUsize>);

impl Drop for WatcherSlot {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

#[tonic::async_trait]
impl Learner for LearnerService {
    async fn push_episode(
        &self,
        req: Request<Streaming<v1::TrajectoryChunk>>,
    ) -> Result<Response<v1::PushEpisodeResponse>, Status> {
        let t0 = Instant::now();
        let peer = peer_of(&req);
        let r = self.receive(&peer, req.into_inner()).await;
        match &r {
            Ok(ok) => tracing::trace!(
                n = ok.transitions,
                us = t0.elapsed().as_micros() as u64,
                "episode committed"
            ),
            Err(st) => {
                if st.code() == tonic::Code::FailedPrecondition {
                    self.shared.stale.fetch_add(1, Ordering::Relaxed);
                    self.shared.metrics.stale.inc();
                } else {
                    self.shared.rejected.fetch_add(1, Ordering::Relaxed);
                    self.shared.metrics.rejected.inc();
                }
                tracing::debug!(code = ?st.code(), message = st.message(), "episode refused");
            }
        }
        r.map(Response::new)
    }

    type WatchWeightsStream = WeightsStream;

    async fn watch_weights(
        &self,
        req: Request<v1::WatchWeightsRequest>,
    ) -> Result<Response<WeightsStream>, Status> {
        self.check_weights_caller(&peer_of(&req))?;
        let max = self.shared.settings.limits.weight_watchers;
        let n = Arc::clone(&self.shared.watchers);
        if n.fetch_add(1, Ordering::SeqCst) >= max {
            n.fetch_sub(1, Ordering::SeqCst);
            tracing::warn!(target: "skysep::audit", event = "limit", limit = "weight_watchers", value = max, "WatchWeights refused");
            return Err(Status::resource_exhausted(format!(
                "{max} WatchWeights streams are open (the limit, --max-weight-watchers)"
            )));
        }
        let guard = WatcherSlot(n);
        let rx = self.shared.weights.clone();
        let stop = self.shared.shutdown.clone().cancelled_owned();
        let sent = self.shared.metrics.weights_sent.clone();
        let s = tokio_stream::wrappers::WatchStream::new(rx)
            .map(move |w| {
                let _held = &guard;
                sent.inc();
                Ok((*w).clone())
            })
            .take_until(stop);
        Ok(Response::new(Box::pin(s)))
    }

    async fn get_weights(
        &self,
        req: Request<v1::GetWeightsRequest>,
    ) -> Result<Response<v1::Weights>, Status> {
        self.check_weights_caller(&peer_of(&req))?;
        self.shared.metrics.weights_sent.inc();
        Ok(Response::new((**self.shared.weights.borrow()).clone()))
    }

    type ActStream = ActResponses;

    async fn act(
        &self,
        req: Request<Streaming<v1::ActRequest>>,
    ) -> Result<Response<ActResponses>, Status> {
        let peer = peer_of(&req);
        let max = self.shared.settings.act.streams;
        let slot = self.shared.batcher.open_stream(max).ok_or_else(|| {
            tracing::warn!(target: "skysep::audit", event = "limit", limit = "act_streams", value = max, peer = %peer, "Act refused");
            Status::resource_exhausted(format!(
                "{max} Act streams are open on this learner (the limit, --max-act-streams)"
            ))
        })?;
        self.shared.metrics.act_streams.inc();
        // Each request is read and answered as the response stream is polled, on the task
        // that sends the answers: no hand-off to another task and back per round trip.
        let stream = ActStream {
            service: self.clone(),
            peer,
            inbound: req.into_inner(),
            open: HashMap::new(),
            _slot: slot,
        };
        let answers = futures::stream::unfold(Some(stream), |st| async move {
            let mut st = st?;
            let answer = match st.service.act_next(&mut st.inbound).await {
                Ok(Some(req)) => st.service.act_request(&st.peer, req, &mut st.open).await,
                Ok(None) => return None,
                Err(e) => Err(e),
            };
            match answer {
                Ok(resp) => Some((Ok(resp), Some(st))),
                Err(e) => {
                    tracing::debug!(code = ?e.code(), message = e.message(), "Act stream refused");
                    Some((Err(e), None))
                }
            }
        });
        Ok(Response::new(Box::pin(answers)))
    }

    type WatchVersionStream = VersionStream;

    async fn watch_version(
        &self,
        _req: Request<v1::WatchVersionRequest>,
    ) -> Result<Response<VersionStream>, Status> {
        let max = self.shared.settings.limits.weight_watchers;
        let n = Arc::clone(&self.shared.watchers);
        if n.fetch_add(1, Ordering::SeqCst) >= max {
            n.fetch_sub(1, Ordering::SeqCst);
            return Err(Status::resource_exhausted(format!(
                "{max} WatchWeights and WatchVersion streams are open (the limit, --max-weight-watchers)"
            )));
        }
        let guard = WatcherSlot(n);
        let stop = self.shared.shutdown.clone().cancelled_owned();
        let s = tokio_stream::wrappers::WatchStream::new(self.shared.weights.clone())
            .map(move |w| {
                let _held = &guard;
                Ok(v1::PolicyVersion {
                    fleet: w.fleet.clone(),
                    version: w.version,
                })
            })
            .take_until(stop);
        Ok(Response::new(Box::pin(s)))
    }

    async fn info(
        &self,
        _req: Request<v1::InfoRequest>,
    ) -> Result<Response<v1::LearnerInfo>, Status> {
        Ok(Response::new(self.info()))
    }
}
