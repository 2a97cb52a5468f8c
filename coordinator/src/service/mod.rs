//! The coordinator service: the learner registry, actor sessions, the weights relay from
//! learners to actors, and the tonic impl, around one [`Campaign`] (the accounting of which
//! episode runs where, in [`crate::campaign`]) and its [`Journal`]; [`dashboard`] is the
//! live page served beside its metrics.

pub mod dashboard;

use std::collections::{HashMap, HashSet};
use std::path::PathBuf;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use futures::Stream;
use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::registry::Registry;
use skysep_node::authz::require_company;
use skysep_node::client::{Backoff, request};
use skysep_node::identity::{Identity, Peer, peer_of};
use skysep_node::tensorboard::{self, EventWriter};
use skysep_node::ticket::TicketSigner;
use skysep_node::tls::Transport;
use skysep_proto::convert;
use skysep_proto::v1::{self, coordinator_server::Coordinator, learner_client::LearnerClient};
use skysep_sim::Scenario;
use skysep_sim::metrics::pair_names;
use skysep_sim::policy::Ppoa2cWeights;
use tokio::sync::{broadcast, mpsc, watch};
use tokio_util::sync::CancellationToken;
use tonic::{Request, Response, Status, Streaming};

use crate::campaign::{Campaign, Finished, LearnerView, Next, Phase};
use crate::journal::Journal;
use crate::spec::CampaignSpec;

/// Coordinator settings.
#[derive(Debug, Clone)]
pub struct CoordinatorSettings {
    /// The campaign.
    pub campaign: CampaignSpec,
    /// Its scenario.
    pub scenario: Arc<Scenario>,
    /// Directory of the journal, `episodes.jsonl` (resumed from when present).
    pub out: Option<PathBuf>,
    /// Drop an actor not heard from for this long.
    pub session_timeout: Duration,
    /// Heartbeat interval to actors.
    pub heartbeat: Duration,
    /// TLS (with this coordinator's identity) or plaintext, for its server and its channels.
    pub transport: Transport,
    /// Actor sessions open at once, at most (`--max-actor-sessions`).
    pub max_actor_sessions: usize,
    /// Calls one identity (one IP under plaintext) may have open (`--max-calls-per-identity`).
    pub calls_per_identity: usize,
    /// HTTP/2 streams one connection may open (`--max-streams-per-connection`).
    pub streams_per_connection: u32,
    /// Plaintext gRPC health listener for probes (`--health-listen`).
    pub health_listen: Option<std::net::SocketAddr>,
    /// Directory to write each company's per-episode TensorBoard scalars into, one
    /// subdirectory per company (`--tensorboard`; docs/observability.md#tensorboard).
    pub tensorboard: Option<PathBuf>,
    /// Serve the dashboard (and metrics) here: HTTPS for operators only under TLS, plain
    /// HTTP otherwise (`--dashboard-listen`; docs/observability.md#the-dashboard).
    pub dashboard_listen: Option<std::net::SocketAddr>,
    /// A per-run token the metrics port then requires of every request, and with which it
    /// serves the dashboard too, TLS or not (the embedded run; docs/security.md#the-embedded-run).
    pub metrics_token: Option<String>,
}

/// Default of [`CoordinatorSettings::max_actor_sessions`].
pub const MAX_ACTOR_SESSIONS: usize = 1024;

/// How long past its lease a ticket stays valid: the actor's push retries (20 s) and the
/// learner's queue wait fit in it.
const TICKET_GRACE: Duration = Duration::from_secs(60);

#[derive(Debug, Clone, PartialEq, Eq, Hash, EncodeLabelSet)]
struct FleetLabel {
    fleet: String,
}

#[derive(Debug, Clone, Default)]
struct Metrics {
    episodes: Counter,
    lost: Counter,
    actors: Gauge,
    versions: Family<FleetLabel, Gauge>,
    relayed: Family<FleetLabel, Counter>,
}

/// What [`CoordinatorService::follow`] follows.
#[derive(Debug, Clone)]
struct Follow {
    fleet: String,
    address: String,
    generation: u64,
    /// Versions only: the fleet's weights are private.
    private: bool,
}

#[derive(Debug)]
struct LearnerEntry {
    address: String,
    generation: u64,
    registered_ms: u64,
    /// When the learner process started (0: not said).
    started_ms: u64,
    stop: CancellationToken,
}

#[derive(Debug)]
struct State {
    learners: HashMap<String, LearnerEntry>,
    generations: HashMap<String, u64>,
    /// Shared fleets' latest weights, relayed to actors.
    weights: HashMap<String, Arc<v1::Weights>>,
    /// Every learning fleet's latest version from its current learner (a private fleet's
    /// from its version notices: its weights never reach the coordinator).
    versions: HashMap<String, u64>,
    /// Highest version known per fleet, over all its learners.
    max_relayed: HashMap<String, u64>,
    actors: HashMap<String, u32>,
    campaign: Campaign,
    /// Shared fleets' last relayed weights, to re-simulate recent episodes for the dashboard.
    weight_history: HashMap<String, std::collections::VecDeque<Arc<v1::Weights>>>,
    /// Per learning fleet, the policy lag of its last reported training episodes: the
    /// highest version known at the report minus the version that flew.
    lags: HashMap<String, std::collections::VecDeque<u64>>,
}

struct Inner {
    settings: CoordinatorSettings,
    scenario_toml: String,
    started: Instant,
    state: Mutex<State>,
    work: watch::Sender<u64>,
    weights_tx: broadcast::Sender<Arc<v1::Weights>>,
    metrics: Metrics,
    shutdown: CancellationToken,
    journal: Mutex<Option<Journal>>,
    fatal: Mutex<Option<String>>,
    /// Signs assignments' tickets under TLS.
    tickets: Option<TicketSigner>,
    /// Each company's TensorBoard file, opened at its first episode.
    board: Mutex<HashMap<String, EventWriter>>,
    /// What the dashboard keeps between polls.
    dashboard: dashboard::SharedCache,
}

/// The coordinator; clones share one state.
#[derive(Clone)]
pub struct CoordinatorService {
    inner: Arc<Inner>,
}

fn unix_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

fn lock_err<T>(_: T) -> Status {
    Status::internal("coordinator state lock poisoned")
}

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
                dashboard: dashboard::SharedCache::default(),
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

    /// A channel to `fleet`'s learner at `address` (under TLS it must present that learner's
    /// certificate).
    fn learner_channel(
        &self,
        fleet: &str,
        address: &str,
    ) -> Result<tonic::transport::Channel, Status> {
        self.inner
            .settings
            .transport
            .channel(address, &Identity::learner(fleet))
            .map_err(|e| Status::invalid_argument(e.to_string()))
    }

    /// Signs a ticket for each learning fleet of `a`, held by `actor` (under TLS).
    fn sign_tickets(&self, actor: &str, a: &mut v1::Assignment) {
        let Some(signer) = &self.inner.tickets else {
            return;
        };
        let expires = unix_ms()
            + (Duration::from_secs(self.inner.settings.campaign.lease_s) + TICKET_GRACE).as_millis()
                as u64;
        let sc = &self.inner.settings.scenario;
        for fa in &mut a.fleets {
            let (Some(p), false) = (&fa.policy, fa.learner_address.is_empty()) else {
                continue;
            };
            fa.ticket = Some(
                signer.sign(v1::TicketClaims {
                    episode_id: a.episode_id.clone(),
                    fleet: p.fleet.clone(),
                    learner_generation: fa.learner_generation,
                    seed: a.seed,
                    actor_id: actor.to_string(),
                    expires_unix_ms: expires,
                    key_id: Vec::new(),
                    max_steps: sc.horizon_steps,
                    max_rows: sc
                        .fleet_index(&p.fleet)
                        .map_or(0, |f| sc.fleets[f].aircraft() as u32),
                    max_speed_change: sc.config(&p.config).map_or(0.0, |c| {
                        (c.accel_mps2 * sc.timing.dt_s / sc.observation.speed_scale_mps) as f32
                    }),
                    command_delay_steps: sc.disturbance.command_delay_steps,
                }),
            );
        }
    }

    /// The next assignment for `actor`, if any episode can run now.
    fn take_assignment(&self, actor: &str) -> Option<v1::Assignment> {
        let mut a = self.take_unsigned(actor)?;
        self.sign_tickets(actor, &mut a);
        Some(a)
    }

    fn take_unsigned(&self, actor: &str) -> Option<v1::Assignment> {
        let mut guard = self.inner.state.lock().ok()?;
        let s = &mut *guard;
        let (learners, versions) = (&s.learners, &s.versions);
        let view = |f: &str| {
            let l = learners.get(f)?;
            Some(LearnerView {
                address: l.address.clone(),
                generation: l.generation,
                weights_version: *versions.get(f)?,
            })
        };
        match s.campaign.take(actor, self.inner.started.elapsed(), view) {
            Next::Assign(a) => Some(a),
            Next::Wait => None,
            Next::CheckLearners => {
                tokio::spawn(self.clone().await_learners());
                None
            }
        }
    }

    /// Waits until every learning fleet's learner has trained on all it committed and its
    /// final weights are cached, then opens evaluation.
    async fn await_learners(self) {
        let learned = match self.inner.state.lock() {
            Ok(s) => s.campaign.learning_fleets(),
            Err(_) => return,
        };
        loop {
            let mut ready = true;
            for fleet in &learned {
                let (addr, cached) = match self.inner.state.lock() {
                    Ok(s) => (
                        s.learners.get(fleet).map(|l| l.address.clone()),
                        s.versions.get(fleet).copied(),
                    ),
                    Err(_) => return,
                };
                let Some(addr) = addr else {
                    ready = false;
                    break;
                };
                let info = match self.learner_channel(fleet, &addr) {
                    Ok(ch) => {
                        LearnerClient::new(ch)
                            .info(request(v1::InfoRequest {}))
                            .await
                    }
                    Err(e) => Err(e),
                };
                match info {
                    Ok(i) if i.get_ref().queued == 0 && cached == Some(i.get_ref().version) => {}
                    _ => {
                        ready = false;
                        break;
                    }
                }
            }
            if ready {
                if let Ok(mut s) = self.inner.state.lock() {
                    s.campaign.open_eval();
                }
                tracing::info!("training done; every learner is up to date; evaluating");
                self.bump();
                return;
            }
            tokio::select! {
                _ = tokio::time::sleep(Duration::from_millis(100)) => {}
                _ = self.inner.shutdown.cancelled() => return,
            }
        }
    }

    /// Puts the episodes back in the queue (their actor is gone or failed them).
    fn lose(&self, ids: impl IntoIterator<Item = String>) {
        let Ok(mut s) = self.inner.state.lock() else {
            return;
        };
        let n = s.campaign.lose(ids);
        drop(s);
        if n > 0 {
            self.inner.metrics.lost.inc_by(n);
            self.bump();
        }
    }

    /// Takes back episodes held past their lease; they are re-issued.
    fn expire_leases(&self) {
        let Ok(mut s) = self.inner.state.lock() else {
            return;
        };
        let ids = s.campaign.expire(self.inner.started.elapsed());
        drop(s);
        if !ids.is_empty() {
            tracing::warn!(
                episodes = ids.len(),
                first = %ids[0],
                "episodes held past their lease; taken back and re-issued"
            );
            self.inner.metrics.lost.inc_by(ids.len() as u64);
            self.bump();
        }
    }

    /// Records a report; `Err` means the report is malformed.
    fn complete(&self, actor: &str, r: &v1::EpisodeReport) -> Result<bool, Status> {
        let sc = &self.inner.settings.scenario;
        let rec = convert::record(
            r,
            sc.fleets.len(),
            pair_names(sc).len(),
            sc.bottlenecks.len(),
        )
        .map_err(|e| Status::invalid_argument(e.to_string()))?;
        let t_s = self.inner.started.elapsed().as_secs_f64();
        let mut s = self.inner.state.lock().map_err(lock_err)?;
        // Actors act with the weights this coordinator relayed (or a private learner's Act,
        // whose versions it follows), so no report can name a version above the highest it
        // knows for that fleet, in any generation (a fabricated 10^12 is refused).
        for fr in &r.fleets {
            if let Some(&top) = s.max_relayed.get(&fr.fleet)
                && fr.policy_version > top
            {
                return Err(Status::invalid_argument(format!(
                    "report {}: fleet {} policy_version {} is above any version published for it ({top})",
                    r.episode_id, fr.fleet, fr.policy_version
                )));
            }
        }
        let lags: Vec<(String, u64)> = r
            .fleets
            .iter()
            .filter_map(|fr| {
                let top = *s.max_relayed.get(&fr.fleet)?;
                Some((fr.fleet.clone(), top.saturating_sub(fr.policy_version)))
            })
            .collect();
        let done = s
            .campaign
            .complete(actor, r, rec, t_s)
            .map_err(|e| Status::invalid_argument(e.to_string()))?;
        let Some(f) = done else {
            tracing::warn!(episode = %r.episode_id, %actor, "report for an episode not outstanding; ignored");
            return Ok(false);
        };
        if let Ok(mut j) = self.inner.journal.lock()
            && let Some(j) = j.as_mut()
            && let Err(e) = j.append(f)
        {
            // The campaign's record of what is done can no longer be trusted to survive a
            // restart: stop now and say why, rather than run on and lose it.
            drop(s);
            self.fail(format!("journal write failed, stopping: {e}"));
            return Err(Status::unavailable("coordinator journal failed"));
        }
        self.board(f);
        if f.phase == Phase::Train {
            for (fleet, lag) in lags {
                let q = s.lags.entry(fleet).or_default();
                q.push_back(lag);
                if q.len() > dashboard::LAG_WINDOW {
                    q.pop_front();
                }
            }
        }
        let (n, total) = (s.campaign.done(), s.campaign.target());
        drop(s);
        if n % 100 == 0 || n == total {
            tracing::info!(done = n, total, "episodes");
        }
        self.inner.metrics.episodes.inc();
        self.bump();
        Ok(true)
    }

    /// Writes a finished episode's scalars into each of its companies' TensorBoard files.
    fn board(&self, f: &Finished) {
        let Some(dir) = &self.inner.settings.tensorboard else {
            return;
        };
        let Ok(mut board) = self.inner.board.lock() else {
            return;
        };
        let prefix = match f.phase {
            Phase::Train => "episode",
            Phase::Eval => "eval",
        };
        for (slot, company) in f.fleets.iter().enumerate() {
            let Some(fe) = f.record.fleets.get(slot) else {
                continue;
            };
            let w = match board.entry(company.clone()) {
                std::collections::hash_map::Entry::Occupied(o) => o.into_mut(),
                std::collections::hash_map::Entry::Vacant(v) => {
                    match EventWriter::create(&dir.join(company), "coordinator") {
                        Ok(w) => v.insert(w),
                        Err(e) => {
                            tracing::warn!(%company, error = %e, "TensorBoard file not created");
                            continue;
                        }
                    }
                }
            };
            let version = f.versions.get(slot).copied().unwrap_or(0);
            let mut scalars = tensorboard::episode_scalars(prefix, fe, version);
            scalars.push((
                format!("{prefix}/nmac_total"),
                f64::from(f.record.nmac_total),
            ));
            if let Err(e) = tensorboard::write_owned(w, f.record.episode, &scalars) {
                tracing::warn!(%company, error = %e, "TensorBoard scalars not written");
            }
        }
    }

    /// Registers (or refreshes, or swaps) fleet `fleet`'s learner at `address`.
    async fn register(
        &self,
        peer: &Peer,
        fleet: &str,
        address: &str,
        started_ms: u64,
    ) -> Result<v1::RegisterLearnerResponse, Status> {
        // Only company F's learner may register (and so swap) F's learner.
        if let Peer::Verified(id) = peer
            && *id != Identity::learner(fleet)
        {
            require_company(peer, fleet, "register a learner")?;
            if !matches!(id, Identity::Learner { .. }) {
                return Err(Status::permission_denied(format!(
                    "{id} may not register a learner for company `{fleet}`: rule `only company {fleet}'s learner`"
                )));
            }
        }
        let ticket_key = self
            .inner
            .tickets
            .as_ref()
            .map(TicketSigner::public_key)
            .unwrap_or_default();
        let e = &self.inner.settings.campaign;
        let Some(co) = e.fleets.iter().find(|c| c.name == fleet) else {
            let known: Vec<&str> = e.fleets.iter().map(|c| c.name.as_str()).collect();
            return Err(Status::not_found(format!(
                "unknown fleet `{fleet}` (this campaign has: {})",
                known.join(", ")
            )));
        };
        if !co.policy.is_learnable() {
            return Err(Status::failed_precondition(format!(
                "fleet `{fleet}` flies the fixed {} policy and takes no learner",
                co.policy.as_str()
            )));
        }
        if !(address.starts_with("http://") || address.starts_with("https://")) {
            return Err(Status::invalid_argument(format!(
                "address `{address}`: expected http://host:port"
            )));
        }
        {
            let mut s = self.inner.state.lock().map_err(lock_err)?;
            if let Some(l) = s.learners.get_mut(fleet) {
                // The same process again is a refresh. A process started later at the same
                // address (restarted in place, as under compose) is a new learner: its
                // versions may have gone back to its checkpoint's, so it gets a new
                // generation and actors wait for its weights.
                let restarted = l.started_ms > 0 && started_ms > l.started_ms;
                if l.address == address && !restarted {
                    l.started_ms = l.started_ms.max(started_ms);
                    return Ok(v1::RegisterLearnerResponse {
                        generation: l.generation,
                        info: None,
                        ticket_key,
                    });
                }
                // A swap has one owner: the learner started later. The older one learns it
                // here, before anything is dialled, and stops registering.
                if started_ms > 0 && l.started_ms > 0 && started_ms < l.started_ms {
                    return Err(superseded(peer, fleet, address, l));
                }
            }
        }
        // A new learner: check that it is who it says before routing episodes to it (under
        // TLS its server certificate must be F's learner's, too).
        let ch = self.learner_channel(fleet, address)?;
        let info = LearnerClient::new(ch)
            .info(request(v1::InfoRequest {}))
            .await
            .map_err(|e| {
                Status::unavailable(format!(
                    "learner at {address} did not answer Info: {}",
                    e.message()
                ))
            })?
            .into_inner();
        if info.fleet != fleet {
            return Err(Status::failed_precondition(format!(
                "learner at {address} trains fleet `{}`, not `{fleet}`",
                info.fleet
            )));
        }
        if info.weights_private && !co.is_private() {
            return Err(Status::failed_precondition(format!(
                "learner at {address} keeps fleet `{fleet}`'s weights private (--private), but this campaign shares them: set weights = \"private\" for `{fleet}` in the campaign file"
            )));
        }
        if info.features != skysep_proto::FEATURES {
            return Err(Status::failed_precondition(format!(
                "learner at {address} uses {} features; this coordinator {}",
                info.features,
                skysep_proto::FEATURES
            )));
        }
        let stop = CancellationToken::new();
        let generation = {
            let mut s = self.inner.state.lock().map_err(lock_err)?;
            // Checked again under the lock: a later learner may have registered meanwhile.
            if let Some(l) = s.learners.get(fleet)
                && l.address != address
                && started_ms > 0
                && started_ms < l.started_ms
            {
                return Err(superseded(peer, fleet, address, l));
            }
            let g = s.generations.entry(fleet.to_string()).or_insert(0);
            *g += 1;
            let g = *g;
            if let Some(old) = s.learners.insert(
                fleet.to_string(),
                LearnerEntry {
                    address: address.to_string(),
                    generation: g,
                    registered_ms: unix_ms(),
                    started_ms,
                    stop: stop.clone(),
                },
            ) {
                old.stop.cancel();
            }
            // New assignments wait for the new learner's weights (or version).
            s.weights.remove(fleet);
            s.versions.remove(fleet);
            s.campaign.learner_replaced(fleet);
            g
        };
        tracing::info!(
            target: "skysep::audit",
            event = "registered",
            peer = %peer,
            %fleet,
            %address,
            generation,
            version = info.version,
            swap = generation > 1,
            "learner registered"
        );
        let follow = Follow {
            fleet: fleet.to_string(),
            address: address.to_string(),
            generation,
            private: co.is_private(),
        };
        tokio::spawn(self.clone().follow(follow, stop));
        self.bump();
        Ok(v1::RegisterLearnerResponse {
            generation,
            info: Some(info),
            ticket_key,
        })
    }

    /// Follows a learner while it is `fleet`'s current learner: its weights (relayed to
    /// actors), or for a private fleet only its versions.
    async fn follow(self, f: Follow, stop: CancellationToken) {
        let mut backoff = Backoff::default();
        let token = self.inner.shutdown.child_token();
        loop {
            let r: Result<(), Status> = async {
                let ch = self.learner_channel(&f.fleet, &f.address)?;
                let mut client = LearnerClient::new(ch);
                if f.private {
                    let mut s = client
                        .watch_version(v1::WatchVersionRequest {})
                        .await?
                        .into_inner();
                    backoff.reset();
                    while let Some(v) = s.message().await? {
                        if v.fleet != f.fleet {
                            return Err(Status::failed_precondition("version of another fleet"));
                        }
                        if !self.publish(&f, v.version, None) {
                            return Ok(());
                        }
                    }
                    return Ok(());
                }
                let mut s = client
                    .watch_weights(v1::WatchWeightsRequest {})
                    .await?
                    .into_inner();
                backoff.reset();
                while let Some(w) = s.message().await? {
                    if w.fleet != f.fleet {
                        return Err(Status::failed_precondition("weights of another fleet"));
                    }
                    if let Err(e) = Ppoa2cWeights::from_safetensors(&w.safetensors) {
                        tracing::warn!(fleet = %f.fleet, error = %e, "learner sent unreadable weights; ignored");
                        continue;
                    }
                    let w = Arc::new(v1::Weights {
                        learner_generation: f.generation,
                        ..w
                    });
                    if !self.publish(&f, w.version, Some(w)) {
                        return Ok(());
                    }
                }
                Ok(())
            }
            .await;
            if let Err(e) = r {
                tracing::debug!(fleet = %f.fleet, error = %e, "learner stream ended");
            }
            let delay = backoff.next_delay();
            tokio::select! {
                _ = tokio::time::sleep(delay) => {}
                _ = stop.cancelled() => return,
                _ = token.cancelled() => return,
            }
        }
    }

    /// Records `f`'s new `version` (and relays its `weights`, if shared); false once its
    /// learner is no longer the fleet's current one.
    fn publish(&self, f: &Follow, version: u64, weights: Option<Arc<v1::Weights>>) -> bool {
        {
            let Ok(mut st) = self.inner.state.lock() else {
                return false;
            };
            if st.learners.get(&f.fleet).map(|l| l.generation) != Some(f.generation) {
                return false;
            }
            st.versions.insert(f.fleet.clone(), version);
            let top = st.max_relayed.entry(f.fleet.clone()).or_insert(0);
            *top = (*top).max(version);
            if let Some(w) = weights {
                st.weights.insert(f.fleet.clone(), Arc::clone(&w));
                Self::keep_weights(
                    st.weight_history.entry(f.fleet.clone()).or_default(),
                    Arc::clone(&w),
                );
                // Broadcast inside the same critical section as the generation check: a
                // swapped-out learner's last weights then can't reach actors after its
                // successor's (the actor keeps the last weights it is sent).
                self.inner
                    .metrics
                    .relayed
                    .get_or_create(&FleetLabel {
                        fleet: f.fleet.clone(),
                    })
                    .inc();
                let _ = self.inner.weights_tx.send(w);
            }
        }
        self.inner
            .metrics
            .versions
            .get_or_create(&FleetLabel {
                fleet: f.fleet.clone(),
            })
            .set(version as i64);
        self.bump();
        true
    }

    async fn session(
        self,
        hello: v1::ActorHello,
        mut inbound: Streaming<v1::ActorMessage>,
        tx: mpsc::Sender<Result<v1::CoordinatorMessage, Status>>,
    ) {
        use v1::actor_message::Msg as In;
        use v1::coordinator_message::Msg as Out;
        let inner = Arc::clone(&self.inner);
        let actor = hello.actor_id.clone();
        let slots = hello.slots.clamp(1, 256) as usize;
        // A peer that stops reading fills the session's channel; the send then waits at most
        // the session timeout, so a reader that has gone quiet is dropped like a silent one.
        let send_timeout = inner.settings.session_timeout;
        let send = |m: Out| {
            let tx = tx.clone();
            let actor = actor.clone();
            async move {
                let msg = Ok(v1::CoordinatorMessage { msg: Some(m) });
                match tokio::time::timeout(send_timeout, tx.send(msg)).await {
                    Ok(r) => r.is_ok(),
                    Err(_) => {
                        tracing::warn!(%actor, "actor stopped reading past the session timeout; dropping it");
                        false
                    }
                }
            }
        };
        if let Ok(mut s) = inner.state.lock() {
            s.actors.insert(actor.clone(), slots as u32);
            inner.metrics.actors.set(s.actors.len() as i64);
        }
        tracing::info!(%actor, slots, "actor connected");
        let mut weights_rx = inner.weights_tx.subscribe();
        let cached: Vec<Arc<v1::Weights>> = inner
            .state
            .lock()
            .map(|s| s.weights.values().cloned().collect())
            .unwrap_or_default();
        let mut ok = send(Out::Start(v1::SessionStart {
            scenario_toml: inner.scenario_toml.clone(),
            session_timeout_ms: inner.settings.session_timeout.as_millis() as u64,
            rule_params_toml: String::new(),
        }))
        .await;
        for w in cached {
            ok = ok && send(Out::Weights((*w).clone())).await;
        }
        let mut running: HashSet<String> = HashSet::new();
        let mut work = inner.work.subscribe();
        let mut hb = tokio::time::interval(inner.settings.heartbeat);
        let mut last_heard = Instant::now();
        let mut told_finished = false;
        while ok {
            while running.len() < slots {
                match self.take_assignment(&actor) {
                    Some(a) => {
                        running.insert(a.episode_id.clone());
                        if !send(Out::Assignment(a)).await {
                            ok = false;
                            break;
                        }
                    }
                    None => break,
                }
            }
            if !ok {
                break;
            }
            if self.is_finished() && running.is_empty() && !told_finished {
                told_finished = send(Out::Finished(v1::Finished {})).await;
            }
            tokio::select! {
                m = inbound.message() => match m {
                    Ok(Some(v1::ActorMessage { msg: Some(m) })) => {
                        last_heard = Instant::now();
                        match m {
                            In::Hello(_) | In::Heartbeat(_) => {}
                            In::Report(r) => match self.complete(&actor, &r) {
                                Ok(_) => { running.remove(&r.episode_id); }
                                Err(st) => {
                                    tracing::warn!(%actor, error = %st.message(), "bad report; closing session");
                                    let _ = tx.try_send(Err(st));
                                    break;
                                }
                            },
                            In::Failed(f) => {
                                // Only the episodes this session holds: an actor can't cancel
                                // another's.
                                if running.remove(&f.episode_id) {
                                    tracing::warn!(%actor, episode = %f.episode_id, reason = %f.reason, "episode failed");
                                    self.lose([f.episode_id]);
                                } else {
                                    tracing::warn!(target: "skysep::audit", event = "refused", %actor, episode = %f.episode_id, "failure for an episode this actor does not hold; ignored");
                                }
                            }
                        }
                    }
                    Ok(Some(_)) => {
                        let _ = tx.try_send(Err(Status::invalid_argument("empty actor message")));
                        break;
                    }
                    Ok(None) | Err(_) => break,
                },
                w = weights_rx.recv() => match w {
                    Ok(w) => ok = send(Out::Weights((*w).clone())).await,
                    Err(broadcast::error::RecvError::Lagged(_)) => {
                        let cached: Vec<Arc<v1::Weights>> = inner.state.lock().map(|s| s.weights.values().cloned().collect()).unwrap_or_default();
                        for w in cached { ok = ok && send(Out::Weights((*w).clone())).await; }
                    }
                    Err(broadcast::error::RecvError::Closed) => break,
                },
                r = work.changed() => if r.is_err() { break },
                _ = hb.tick() => {
                    self.expire_leases();
                    if last_heard.elapsed() > inner.settings.session_timeout {
                        tracing::warn!(%actor, "actor silent past the session timeout; dropping it");
                        break;
                    }
                    ok = send(Out::Heartbeat(v1::Heartbeat { unix_ms: unix_ms() })).await;
                }
                _ = inner.shutdown.cancelled() => break,
            }
        }
        if !running.is_empty() {
            tracing::warn!(%actor, episodes = running.len(), "actor left with episodes running; they are lost and re-run");
        }
        self.lose(running);
        if let Ok(mut s) = inner.state.lock() {
            s.actors.remove(&actor);
            inner.metrics.actors.set(s.actors.len() as i64);
        }
        tracing::info!(%actor, "actor disconnected");
    }
}

/// The refusal of a registration by a learner started before `owner`, fleet's current one
/// (written to the audit log).
fn superseded(peer: &Peer, fleet: &str, address: &str, owner: &LearnerEntry) -> Status {
    tracing::info!(
        target: "skysep::audit",
        event = "superseded",
        peer = %peer,
        %fleet,
        %address,
        owner = %owner.address,
        generation = owner.generation,
        "registration refused: a learner started later owns the fleet"
    );
    Status::failed_precondition(format!(
        "superseded: fleet `{fleet}` is owned by the learner at {} (started later; generation {})",
        owner.address, owner.generation
    ))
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
        self.register(&peer, &r.fleet, &r.address, r.started_unix_ms)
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
