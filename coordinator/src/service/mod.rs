//! The coordinator service: the learner registry, actor sessions, the weights relay from
//! learners to actors, and the tonic impl, around one [`Campaign`] (the accounting of which
//! episode runs where, in [`crate::campaign`]) and its [`Journal`]; [`dashboard`] is the
//! live page served beside its metrics.
//!
//! One file per concern: `settings`, `state` (what everything shares), `registry` (learners
//! registering, followed, awaited), `relay` (their weights to the actors), `session` (actor
//! sessions: assignments, tickets, reports, leases), `cache` and `dashboard` (the live page).
//! This file makes the service and answers the RPCs by calling them.

mod cache;
pub mod dashboard;
mod registry;
mod relay;
mod session;
mod settings;
mod state;
#[cfg(test)]
mod testing;

pub use settings::{CoordinatorSettings, MAX_ACTOR_SESSIONS};
pub use state::CoordinatorService;

use std::collections::HashMap;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use futures::Stream;
use prometheus_client::registry::Registry;
use skysep_node::identity::{Peer, peer_of};
use skysep_node::ticket::TicketSigner;
use skysep_proto::v1::{self, coordinator_server::Coordinator};
use tokio::sync::{broadcast, mpsc, watch};
use tokio_util::sync::CancellationToken;
use tonic::{Request, Response, Status, Streaming};

use crate::campaign::{Campaign, Finished};
use crate::journal::Journal;

use state::{Inner, Metrics, State, lock_err, unix_ms};

impl CoordinatorService {
    /// A coordinator for `settings`; resumes finished episodes from `out/episodes.jsonl`.
    pub fn new(
        settings: CoordinatorSettings,
        registry: &mut Registry,
        shutdown: CancellationToken,
    ) -> std::io::Result<Self> {
        let mut campaign = Campaign::new(
            settings.campaign.clone(),
            settings.scenario.fleets.len(),
            format!("{:x}", unix_ms()),
        );
        let mut journal = None;
        if let Some(dir) = &settings.out {
            let (j, rec) = Journal::open(dir).map_err(std::io::Error::other)?;
            if rec.cut_bytes > 0 {
                tracing::warn!(
                    path = %j.path().display(),
                    cut_bytes = rec.cut_bytes,
                    cut_lines = rec.cut_lines,
                    reason = rec.reason.as_deref().unwrap_or(""),
                    kept = rec.records.len(),
                    "journal: cut a torn or corrupt tail back to the last good record; those episodes run again"
                );
            }
            let n = campaign.resume(rec.records);
            if n > 0 {
                tracing::info!(episodes = n, "resumed finished episodes");
            }
            journal = Some(j);
        }
        let st = State {
            learners: HashMap::new(),
            generations: HashMap::new(),
            weights: HashMap::new(),
            versions: HashMap::new(),
            max_relayed: HashMap::new(),
            actors: HashMap::new(),
            campaign,
            weight_history: HashMap::new(),
            lags: HashMap::new(),
        };
        let metrics = Metrics::default();
        let sub = registry.sub_registry_with_prefix("skysep_coordinator");
        sub.register(
            "episodes_done",
            "Episodes reported complete",
            metrics.episodes.clone(),
        );
        sub.register(
            "episodes_lost",
            "Episodes lost with their actor",
            metrics.lost.clone(),
        );
        sub.register(
            "connected_actors",
            "Actor sessions open",
            metrics.actors.clone(),
        );
        sub.register(
            "weights_version",
            "Latest policy version per fleet",
            metrics.versions.clone(),
        );
        sub.register(
            "weights_relayed",
            "Weights messages received from a fleet's learner and relayed (never for a private fleet)",
            metrics.relayed.clone(),
        );
        metrics.episodes.inc_by(st.campaign.finished().len() as u64);
        let (work, _) = watch::channel(0);
        let (weights_tx, _) = broadcast::channel(64);
        let scenario_toml = settings.scenario.to_toml();
        let tickets = if settings.transport.is_tls() {
            Some(TicketSigner::generate().map_err(std::io::Error::other)?)
        } else {
            None
        };
        Ok(Self {
            inner: Arc::new(Inner {
                settings,
                scenario_toml,
                started: Instant::now(),
                state: Mutex::new(st),
                work,
                weights_tx,
                metrics,
                shutdown,
                journal: Mutex::new(journal),
                fatal: Mutex::new(None),
                tickets,
                board: Mutex::new(HashMap::new()),
                dashboard: cache::SharedCache::default(),
            }),
        })
    }

    /// Every finished episode so far, in order of arrival.
    pub fn finished(&self) -> Vec<Finished> {
        self.inner
            .state
            .lock()
            .map(|s| s.campaign.finished().to_vec())
            .unwrap_or_default()
    }

    /// How many episodes have finished (without copying their records).
    pub fn finished_len(&self) -> usize {
        self.inner
            .state
            .lock()
            .map(|s| s.campaign.finished().len())
            .unwrap_or(0)
    }

    /// True once every training and evaluation episode has been reported.
    pub fn is_finished(&self) -> bool {
        self.inner
            .state
            .lock()
            .map(|s| s.campaign.is_finished())
            .unwrap_or(false)
    }

    /// Resolves when the campaign is finished (or shutdown fires).
    pub async fn wait_finished(&self) {
        let mut rx = self.inner.work.subscribe();
        while !self.is_finished() {
            tokio::select! {
                r = rx.changed() => if r.is_err() { return },
                _ = self.inner.shutdown.cancelled() => return,
            }
        }
    }

    /// Why the coordinator stopped on its own (a journal that cannot be written), if it did.
    pub fn fatal(&self) -> Option<String> {
        self.inner.fatal.lock().ok().and_then(|f| f.clone())
    }

    /// Stops the coordinator for `why`: logged at once, kept for [`CoordinatorService::fatal`].
    fn fail(&self, why: String) {
        tracing::error!("{why}");
        if let Ok(mut f) = self.inner.fatal.lock() {
            f.get_or_insert(why);
        }
        self.inner.shutdown.cancel();
    }

    fn bump(&self) {
        self.inner.work.send_modify(|v| *v += 1);
    }

    fn status(&self) -> Result<v1::CoordinatorStatus, Status> {
        let s = self.inner.state.lock().map_err(lock_err)?;
        let mut learners: Vec<v1::LearnerEntry> = s
            .learners
            .iter()
            .map(|(f, l)| v1::LearnerEntry {
                fleet: f.clone(),
                address: l.address.clone(),
                generation: l.generation,
                weights_version: s.versions.get(f).copied().unwrap_or(0),
                registered_unix_ms: l.registered_ms,
            })
            .collect();
        learners.sort_by(|a, b| a.fleet.cmp(&b.fleet));
        let c = &s.campaign;
        Ok(v1::CoordinatorStatus {
            episodes_done: c.done(),
            episodes_target: c.target(),
            episodes_lost: c.lost(),
            actors: s.actors.len() as u32,
            learners,
            finished: c.is_finished(),
            fleets: c.spec().fleets.iter().map(|c| c.wire_policy()).collect(),
        })
    }
}

/// Messages queued to one actor before a send waits (and, past the session timeout, drops it).
const SESSION_BUFFER: usize = 16;

type SessionStream = Pin<Box<dyn Stream<Item = Result<v1::CoordinatorMessage, Status>> + Send>>;

#[tonic::async_trait]
impl Coordinator for CoordinatorService {
    async fn register_learner(
        &self,
        req: Request<v1::RegisterLearnerRequest>,
    ) -> Result<Response<v1::RegisterLearnerResponse>, Status> {
        let peer = peer_of(&req);
        let r = req.into_inner();
        self.register(
            &peer,
            &r.fleet,
            &r.address,
            r.started_unix_ms,
            &r.act_socket,
        )
        .await
        .map(Response::new)
    }

    type ActorSessionStream = SessionStream;

    async fn actor_session(
        &self,
        req: Request<Streaming<v1::ActorMessage>>,
    ) -> Result<Response<SessionStream>, Status> {
        let peer = peer_of(&req);
        let mut inbound = req.into_inner();
        let first = tokio::time::timeout(self.inner.settings.session_timeout, inbound.message())
            .await
            .map_err(|_| Status::deadline_exceeded("no hello within the session timeout"))??;
        let hello = match first {
            Some(v1::ActorMessage {
                msg: Some(v1::actor_message::Msg::Hello(h)),
            }) => h,
            _ => {
                return Err(Status::invalid_argument(
                    "the first message of a session must be hello",
                ));
            }
        };
        if hello.actor_id.is_empty()
            || hello.actor_id.len() > skysep_node::identity::MAX_SESSION_BYTES
        {
            return Err(Status::invalid_argument(format!(
                "hello.actor_id: 1 to {} bytes required",
                skysep_node::identity::MAX_SESSION_BYTES
            )));
        }
        // Under TLS an actor is the id its certificate names (or an instance of it).
        if let Peer::Verified(id) = &peer
            && !id.owns_session(&hello.actor_id)
        {
            return Err(Status::permission_denied(format!(
                "{id} may not open a session as actor `{}`: rule `an actor's session carries its certificate's id, or id/instance`",
                hello.actor_id
            )));
        }
        {
            let s = self.inner.state.lock().map_err(lock_err)?;
            if s.actors.contains_key(&hello.actor_id) {
                return Err(Status::already_exists(format!(
                    "actor `{}` already has a session",
                    hello.actor_id
                )));
            }
            let max = self.inner.settings.max_actor_sessions;
            if s.actors.len() >= max {
                tracing::warn!(target: "skysep::audit", event = "limit", limit = "actor_sessions", value = max, actor = %hello.actor_id, "session refused");
                return Err(Status::resource_exhausted(format!(
                    "{max} actor sessions are open (the limit, --max-actor-sessions)"
                )));
            }
        }
        let (tx, rx) = mpsc::channel(SESSION_BUFFER);
        tokio::spawn(self.clone().session(hello, inbound, tx));
        Ok(Response::new(Box::pin(
            tokio_stream::wrappers::ReceiverStream::new(rx),
        )))
    }

    async fn status(
        &self,
        _req: Request<v1::StatusRequest>,
    ) -> Result<Response<v1::CoordinatorStatus>, Status> {
        self.status().map(Response::new)
    }
}
