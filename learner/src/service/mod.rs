//! The learner as a gRPC service: takes its own fleet's episodes from actors (committed only
//! whole), trains on them one update per episode, and publishes each new version's weights.
//!
//! Every check on incoming data happens before anything changes: a refused episode leaves the
//! counters (but the refusal counter), the queue, the known episode ids and the policy as
//! they were.

use std::collections::{HashMap, HashSet, VecDeque};
use std::path::PathBuf;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use futures::{Stream, StreamExt};
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::Histogram;
use prometheus_client::registry::Registry;
use skysep_node::identity::{Identity, Peer, peer_of};
use skysep_node::ticket::{self, TicketKeys};
use skysep_proto::convert;
use skysep_proto::v1::{self, learner_server::Learner};
use skysep_sim::trajectory::Transitions;
use tokio::sync::{Semaphore, mpsc, watch};
use tokio_util::sync::CancellationToken;
use tonic::{Request, Response, Status, Streaming};

use crate::act::{ActEpisode, ActLimits, Batcher};
use crate::ppo::{Trainer, UpdateStats};
use skysep_node::tensorboard::EventWriter;
use skysep_sim::model::ACTIONS;
use skysep_sim::policy::{ActionMode, Ppoa2cWeights, Sampler};

/// One update: which episode it trained on and what it did.
#[derive(Debug, Clone, PartialEq)]
pub struct UpdateRecord {
    /// The committed episode.
    pub episode_id: String,
    /// Version the update produced.
    pub version: u64,
    /// Its statistics.
    pub stats: UpdateStats,
}

/// Updates remembered for [`LearnerService::updates`].
pub const UPDATE_LOG_CAP: usize = 100_000;

/// Snapshots kept at most (the oldest go first).
const SNAPSHOT_CAP: usize = 64;

/// What a learner is and how it treats input.
#[derive(Debug, Clone)]
pub struct LearnerSettings {
    /// The fleet (company) it trains; it takes no other fleet's transitions.
    pub fleet: String,
    /// Aircraft configuration of that fleet, e.g. `X`.
    pub config: String,
    /// Episodes produced by a version older than `version − max_policy_lag` are refused.
    pub max_policy_lag: u64,
    /// Most transitions one episode may carry.
    pub max_episode_transitions: usize,
    /// Where to checkpoint (and what was resumed from), if anywhere.
    pub checkpoint: Option<PathBuf>,
    /// Checkpoint every this many versions, at the first batch boundary (and at shutdown).
    pub checkpoint_every: u64,
    /// Checkpoints kept, newest first (see [`crate::checkpoint::save_rotating`]).
    pub keep_checkpoints: usize,
    /// Committed episodes waiting for training, at most.
    pub queue: usize,
    /// Labels written into checkpoints (fleet and config are always there).
    pub labels: HashMap<String, String>,
    /// False: accept, check and count episodes but do not train on them (benchmarks, dry
    /// runs); the weights stay at their version.
    pub train: bool,
    /// What one caller, and all of them, may cost this learner.
    pub limits: LearnerLimits,
    /// Keep the weights private (`--private`, docs/privacy.md): GetWeights and WatchWeights
    /// answer only this company's operators (nobody under plaintext); actors act through
    /// `Act`.
    pub private: bool,
    /// Bounds and batching of `Act`.
    pub act: ActLimits,
    /// Directory to write TensorBoard scalars into after each update (`--tensorboard`;
    /// docs/observability.md#tensorboard), if any.
    pub tensorboard: Option<PathBuf>,
    /// Keep the weights of every this-many-th version until [`LearnerService::snapshot`]
    /// takes them (0: none), so that checks of a run see exact versions, not whichever was
    /// current when they looked.
    pub snapshot_every: u64,
    /// libtorch threads of the thread that trains (`None`: the process's setting). libtorch
    /// keeps this per OS thread, so it is set where the update runs.
    pub threads: Option<i32>,
}

/// Bounds on what pushes and watchers may cost a learner (each a `skysep-learner` flag;
/// docs/security.md#bounded-resources).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LearnerLimits {
    /// `PushEpisode` streams open at once (`--max-inflight-pushes`); more are refused with
    /// RESOURCE_EXHAUSTED.
    pub inflight_pushes: usize,
    /// Bytes of transitions all open pushes may hold before they are committed
    /// (`--max-inflight-bytes`); a chunk that does not fit within `stream_idle` is refused.
    pub inflight_bytes: usize,
    /// A push that sends no chunk for this long is dropped (`--stream-idle-s`).
    pub stream_idle: Duration,
    /// `WatchWeights` streams open at once (`--max-weight-watchers`).
    pub weight_watchers: usize,
    /// Committed episode ids remembered to refuse duplicates (`--remember-episodes`); under
    /// tickets an id is also forgotten once its ticket has expired (a replay is then refused
    /// as expired).
    pub remembered_ids: usize,
    /// Calls one identity (one IP under plaintext) may have open (`--max-calls-per-identity`).
    pub calls_per_identity: usize,
    /// HTTP/2 streams one connection may open (`--max-streams-per-connection`).
    pub streams_per_connection: u32,
}

impl Default for LearnerLimits {
    fn default() -> Self {
        Self {
            inflight_pushes: 64,
            inflight_bytes: 256 << 20,
            stream_idle: Duration::from_secs(10),
            weight_watchers: 16,
            remembered_ids: 100_000,
            calls_per_identity: skysep_node::authz::CallLimits::default().per_identity,
            streams_per_connection: skysep_node::server::STREAMS_PER_CONNECTION,
        }
    }
}

impl Default for LearnerSettings {
    fn default() -> Self {
        Self {
            fleet: "A".into(),
            config: "X".into(),
            max_policy_lag: 4,
            max_episode_transitions: 200_000,
            checkpoint: None,
            checkpoint_every: 50,
            keep_checkpoints: 3,
            queue: 8,
            labels: HashMap::new(),
            train: true,
            limits: LearnerLimits::default(),
            private: false,
            act: ActLimits::default(),
            tensorboard: None,
            snapshot_every: 0,
            threads: None,
        }
    }
}

/// The learner's Prometheus metrics.
#[derive(Debug, Clone)]
pub struct LearnerMetrics {
    episodes: Counter,
    stale: Counter,
    rejected: Counter,
    transitions: Counter,
    version: Gauge,
    queued: Gauge,
    skipped: Counter,
    lag: Histogram,
    update_ms: Histogram,
    weights_sent: Counter,
    act_steps: Histogram,
    act_rows: Histogram,
    act_streams: Counter,
}

impl LearnerMetrics {
    fn new() -> Self {
        Self {
            lag: Histogram::new([0.0, 1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 16.0, 32.0]),
            update_ms: Histogram::new(prometheus_client::metrics::histogram::exponential_buckets(
                5.0, 2.0, 10,
            )),
            episodes: Counter::default(),
            stale: Counter::default(),
            rejected: Counter::default(),
            transitions: Counter::default(),
            version: Gauge::default(),
            queued: Gauge::default(),
            skipped: Counter::default(),
            weights_sent: Counter::default(),
            act_steps: Histogram::new(prometheus_client::metrics::histogram::exponential_buckets(
                1.0, 2.0, 10,
            )),
            act_rows: Histogram::new(prometheus_client::metrics::histogram::exponential_buckets(
                1.0, 2.0, 13,
            )),
            act_streams: Counter::default(),
        }
    }

    /// Registers every metric under `skysep_learner_*`.
    pub fn register(&self, r: &mut Registry) {
        let sub = r.sub_registry_with_prefix("skysep_learner");
        sub.register(
            "episodes_accepted",
            "Episodes committed",
            self.episodes.clone(),
        );
        sub.register(
            "episodes_stale",
            "Episodes refused as too old",
            self.stale.clone(),
        );
        sub.register(
            "episodes_rejected",
            "Episodes refused as bad input",
            self.rejected.clone(),
        );
        sub.register(
            "transitions_accepted",
            "Transitions committed",
            self.transitions.clone(),
        );
        sub.register(
            "weights_version",
            "Published policy version",
            self.version.clone(),
        );
        sub.register(
            "queued_episodes",
            "Committed, not yet trained",
            self.queued.clone(),
        );
        sub.register(
            "updates_skipped",
            "Updates skipped as not finite (weights unchanged)",
            self.skipped.clone(),
        );
        sub.register(
            "policy_lag",
            "Learner version minus the episode's version",
            self.lag.clone(),
        );
        sub.register(
            "update_ms",
            "Milliseconds per PPO update",
            self.update_ms.clone(),
        );
        sub.register(
            "weights_sent",
            "Weights messages this learner sent (GetWeights answers and WatchWeights items)",
            self.weights_sent.clone(),
        );
        sub.register(
            "act_batch_steps",
            "Act steps (episodes) per batched forward",
            self.act_steps.clone(),
        );
        sub.register(
            "act_batch_rows",
            "Aircraft rows per batched forward",
            self.act_rows.clone(),
        );
        sub.register(
            "act_streams",
            "Act streams opened",
            self.act_streams.clone(),
        );
    }
}

/// Episode ids already committed, remembered up to `cap` (oldest forgotten first) and, for
/// ticketed episodes, until their ticket expires: after that a replay fails the ticket check.
#[derive(Debug)]
struct SeenIds {
    set: HashSet<String>,
    /// Insertion order with each id's expiry (Unix ms; `u64::MAX` without a ticket).
    order: VecDeque<(String, u64)>,
    cap: usize,
}

impl SeenIds {
    fn new(cap: usize) -> Self {
        Self {
            set: HashSet::new(),
            order: VecDeque::new(),
            cap: cap.max(1),
        }
    }

    fn contains(&self, id: &str) -> bool {
        self.set.contains(id)
    }

    fn insert(&mut self, id: &str, expires_ms: u64, now_ms: u64) -> bool {
        // Tickets are issued with expiries in the order they are committed, give or take a
        // lease, so expired ids gather at the front.
        while let Some((old, exp)) = self.order.front()
            && (*exp < now_ms || self.order.len() >= self.cap)
        {
            self.set.remove(old);
            self.order.pop_front();
        }
        if !self.set.insert(id.to_string()) {
            return false;
        }
        self.order.push_back((id.to_string(), expires_ms));
        true
    }

    fn len(&self) -> usize {
        self.set.len()
    }

    /// Forgets `id` (its push was cancelled before the episode reached the queue), so a retry
    /// of the same push is taken, not refused as already committed.
    fn forget(&mut self, id: &str) {
        self.set.remove(id);
    }
}

/// What a ticket grants an episode (docs/privacy.md#what-a-ticket-lets-an-actor-ask).
#[derive(Debug, Clone, Copy)]
struct Grant {
    /// Unix ms.
    expires_unix_ms: u64,
    /// `Act` steps; 0: only the learner's `--max-act-steps`.
    max_steps: u32,
    /// `Act` rows per step; 0: only the learner's `--max-act-rows`.
    max_rows: u32,
    /// The ownship check's bounds, when the ticket gives them.
    ownship: Option<crate::ownship::OwnshipBounds>,
}

impl Grant {
    /// Plaintext: no tickets, so only the learner's flags bound an episode.
    const UNTICKETED: Self = Self {
        expires_unix_ms: u64::MAX,
        max_steps: 0,
        max_rows: 0,
        ownship: None,
    };
}

struct Shared {
    settings: LearnerSettings,
    version: AtomicU64,
    accepted: AtomicU64,
    stale: AtomicU64,
    rejected: AtomicU64,
    transitions: AtomicU64,
    queued: AtomicU64,
    skipped: AtomicU64,
    superseded: std::sync::atomic::AtomicBool,
    seen: Mutex<SeenIds>,
    /// Episode ids opened on `Act`, remembered like committed ones: a ticket grants one open.
    act_opened: Mutex<SeenIds>,
    /// Tickets: required once [`LearnerService::require_tickets`] is called (TLS with a
    /// coordinator), checked against these keys and this generation.
    tickets: Mutex<Option<(TicketKeys, u64)>>,
    pushes: Arc<Semaphore>,
    push_bytes: Arc<Semaphore>,
    watchers: Arc<AtomicUsize>,
    queue: mpsc::Sender<Queued>,
    updates: Mutex<Vec<UpdateRecord>>,
    /// Published weights at every `snapshot_every`-th version, until taken.
    snapshots: Mutex<std::collections::BTreeMap<u64, Arc<v1::Weights>>>,
    weights: watch::Receiver<Arc<v1::Weights>>,
    /// The published weights parsed for `Act`, made when a stream first needs a version.
    act_weights: Mutex<Option<Arc<Ppoa2cWeights>>>,
    batcher: Batcher,
    info: (u32, u32, String),
    metrics: LearnerMetrics,
    shutdown: CancellationToken,
}

/// The gRPC learner service; [`LearnerService::start`] also starts its training task.
#[derive(Clone)]
pub struct LearnerService {
    shared: Arc<Shared>,
}

/// Handle of a running learner's training task.
pub struct TrainerTask {
    /// Ends after the last update and the final checkpoint.
    pub handle: tokio::task::JoinHandle<Result<(), String>>,
}

/// A committed episode waiting for its update: id, the policy version it acted with, rows.
type Queued = (String, u64, Transitions);

/// The training task: one update per committed episode, in commit order, each published as
/// it finishes ([`publish_update`]), a checkpoint every `checkpoint_every` updates between
/// batches, and a final one when the queue closes or `shutdown` fires.
async fn train_loop(
    sh: Arc<Shared>,
    trainer: Trainer,
    mut qrx: mpsc::Receiver<Queued>,
    wtx: watch::Sender<Arc<v1::Weights>>,
    mut board: Option<EventWriter>,
) -> Result<(), String> {
    let mut trainer = Some(trainer);
    let mut since_ckpt = 0u64;
    loop {
        let ep = tokio::select! {
            e = qrx.recv() => match e { Some(e) => e, None => break },
            _ = sh.shutdown.cancelled() => break,
        };
        let Some(mut t) = trainer.take() else { break };
        let (id, acted, ep) = ep;
        let lag = t.version.saturating_sub(acted);
        let threads = sh.settings.threads;
        let (t, stats, scalars) = tokio::task::spawn_blocking(move || {
            // libtorch's thread count is per OS thread: set it on the one that trains.
            if let Some(n) = threads {
                tch::set_num_threads(n);
            }
            let mut scalars = crate::board::episode_scalars(lag, &ep);
            let s = t.learn(ep);
            if let Some(s) = &s {
                scalars.extend(crate::board::update_scalars(s));
            }
            (t, s.unwrap_or_default(), scalars)
        })
        .await
        .map_err(|e| format!("update task: {e}"))?;
        if let Some(w) = board.as_mut()
            && let Err(e) = w.scalars(t.version, &scalars)
        {
            // Scalars are for looking at, not part of training: say so once, go on.
            tracing::warn!(fleet = %sh.settings.fleet, error = %e, "TensorBoard file not writable; no more scalars");
            board = None;
        }
        publish_update(&sh, &t, id, stats, &wtx)?;
        since_ckpt += 1;
        // Only between batches: a checkpoint's version is what its weights learned.
        if since_ckpt >= sh.settings.checkpoint_every.max(1) && t.pending.is_empty() {
            since_ckpt = 0;
            checkpoint(&sh.settings, &t)?;
        }
        trainer = Some(t);
    }
    if let Some(t) = &trainer {
        if !t.pending.is_empty() {
            tracing::warn!(fleet = %sh.settings.fleet, held = t.pending.len(), "stopping mid-batch: the held episodes are not trained on");
        }
        checkpoint(&sh.settings, t)?;
    }
    Ok(())
}

/// What follows one episode's update: its metrics and log entry, the weights published (the
/// snapshot first, so whoever sees the version finds it), and the episode no longer queued.
fn publish_update(
    sh: &Shared,
    t: &Trainer,
    id: String,
    stats: UpdateStats,
    wtx: &watch::Sender<Arc<v1::Weights>>,
) -> Result<(), String> {
    let updated = stats.samples > 0 || stats.skipped;
    if updated {
        sh.metrics.update_ms.observe(stats.ms);
    }
    if stats.skipped {
        sh.skipped.fetch_add(1, Ordering::Relaxed);
        sh.metrics.skipped.inc();
        tracing::warn!(
            fleet = %sh.settings.fleet,
            episode = %id,
            version = t.version,
            "update skipped: its loss, gradients or weights were not finite; weights unchanged"
        );
    }
    if updated
        && let Ok(mut u) = sh.updates.lock()
        && u.len() < UPDATE_LOG_CAP
    {
        u.push(UpdateRecord {
            episode_id: id,
            version: t.version,
            stats,
        });
    }
    let w = Arc::new(weights_msg(&sh.settings.fleet, t)?);
    let every = sh.settings.snapshot_every;
    if every > 0
        && t.version.is_multiple_of(every)
        && let Ok(mut snaps) = sh.snapshots.lock()
    {
        snaps.insert(t.version, Arc::clone(&w));
        while snaps.len() > SNAPSHOT_CAP {
            snaps.pop_first();
        }
    }
    sh.version.store(t.version, Ordering::SeqCst);
    sh.metrics.version.set(t.version as i64);
    tracing::debug!(fleet = %sh.settings.fleet, version = t.version, ms = stats.ms, "updated");
    wtx.send_replace(w);
    // Counted as queued until its update is published, so "queued = 0" means every
    // committed episode is in the published weights.
    sh.queued.fetch_sub(1, Ordering::SeqCst);
    sh.metrics.queued.dec();
    Ok(())
}

fn weights_msg(fleet: &str, t: &Trainer) -> Result<v1::Weights, String> {
    Ok(v1::Weights {
        fleet: fleet.to_string(),
        version: t.version,
        safetensors: t.net.to_safetensors(t.version).map_err(|e| e.to_string())?,
        // The coordinator stamps its registration generation when it relays them.
        learner_generation: 0,
    })
}

fn labels(s: &LearnerSettings) -> HashMap<String, String> {
    let mut l = s.labels.clone();
    l.insert("fleet".to_string(), s.fleet.clone());
    l.insert("config".to_string(), s.config.clone());
    l
}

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
        let first = weights_msg(&settings.fleet, &trainer)?;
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
            act_weights: Mutex::new(None),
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

    /// The weights `Act` decides with now: the published version, parsed once per version.
    fn act_weights(&self) -> Result<Arc<Ppoa2cWeights>, Status> {
        let published = Arc::clone(&*self.shared.weights.borrow());
        let mut c = self
            .shared
            .act_weights
            .lock()
            .map_err(|_| Status::internal("lock"))?;
        if let Some(w) = c.as_ref()
            && w.version == published.version
        {
            return Ok(Arc::clone(w));
        }
        let w = Arc::new(
            Ppoa2cWeights::from_safetensors(&published.safetensors)
                .map_err(|e| Status::internal(format!("this learner's own weights: {e}")))?,
        );
        *c = Some(Arc::clone(&w));
        Ok(w)
    }

    /// The next request of an `Act` stream, within the idle bound and until shutdown.
    async fn act_next(
        &self,
        inbound: &mut Streaming<v1::ActRequest>,
    ) -> Result<Option<v1::ActRequest>, Status> {
        let idle = self.shared.settings.limits.stream_idle;
        tokio::select! {
            m = tokio::time::timeout(idle, inbound.message()) => m.map_err(|_| {
                Status::deadline_exceeded(format!(
                    "no Act request for {} s (--stream-idle-s); stream ended",
                    idle.as_secs_f64()
                ))
            })?,
            _ = self.shared.shutdown.cancelled() => Err(Status::unavailable("learner is shutting down")),
        }
    }

    /// Opens one episode of an `Act` stream: checked (handle, fleet, episode id, ticket),
    /// then the version it asks for awaited; its pinned weights and sampler.
    async fn act_open(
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
    fn act_step(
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
    async fn act_request(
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
        // The request's good steps, grouped by the weights their episodes pinned.
        let mut groups: Vec<StepGroup> = Vec::new();
        let mut stepped = HashSet::new();
        for (k, st) in req.step.iter().enumerate() {
            let twice = !stepped.insert(st.handle);
            match self.act_step(st, open.get(&st.handle), twice) {
                Ok(rows) => {
                    let w = Arc::clone(&open[&st.handle].weights);
                    let g = match groups.iter().position(|g| Arc::ptr_eq(&g.0, &w)) {
                        Some(g) => g,
                        None => {
                            groups.push((w, Vec::new(), convert::ActRows::default()));
                            groups.len() - 1
                        }
                    };
                    let (_, items, all) = &mut groups[g];
                    items.push((st.handle, k, rows.len()));
                    all.own.extend_from_slice(&rows.own);
                    all.intruders.extend_from_slice(&rows.intruders);
                    all.counts.extend_from_slice(&rows.counts);
                }
                Err(e) => {
                    // A bad step ends its episode; the stream's others go on.
                    open.remove(&st.handle);
                    resp.refused.push(refused(st.handle, &e));
                }
            }
        }
        let (items, forwards): (Vec<_>, Vec<_>) = groups
            .into_iter()
            .map(|(w, items, rows)| (items, s.batcher.forward(w, rows)))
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

    async fn receive(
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
            if chunk.fleet != s.settings.fleet {
                return Err(Status::permission_denied(format!(
                    "this learner trains fleet `{}` only; got fleet `{}`",
                    s.settings.fleet, chunk.fleet
                )));
            }
            if chunk.episode_id.is_empty() || chunk.episode_id.len() > 256 {
                return Err(Status::invalid_argument(
                    "episode_id: 1 to 256 bytes required",
                ));
            }
            match &head {
                None => {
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
                Some((id, v)) => {
                    if *id != chunk.episode_id || *v != chunk.policy_version {
                        return Err(Status::invalid_argument(
                            "episode_id and policy_version must be the same in every chunk",
                        ));
                    }
                }
            }
            if chunk.seq != next_seq {
                return Err(Status::invalid_argument(format!(
                    "seq {} out of order (expected {next_seq})",
                    chunk.seq
                )));
            }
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

fn checkpoint(s: &LearnerSettings, t: &Trainer) -> Result<(), String> {
    if let Some(p) = &s.checkpoint {
        crate::save_rotating(t, &labels(s), p, s.keep_checkpoints).map_err(|e| e.to_string())?;
    }
    Ok(())
}

type WeightsStream = Pin<Box<dyn Stream<Item = Result<v1::Weights, Status>> + Send>>;
/// An open `Act` stream's state between its requests (its slot freed when it ends).
struct ActStream {
    service: LearnerService,
    peer: Peer,
    inbound: Streaming<v1::ActRequest>,
    open: HashMap<u32, ActEpisode>,
    _slot: crate::act::StreamSlot,
}

/// One request's steps under one weights version: (handle, index in the request, rows) of
/// each, and all rows.
type StepGroup = (
    Arc<Ppoa2cWeights>,
    Vec<(u32, usize, usize)>,
    convert::ActRows,
);
type ActResponses = Pin<Box<dyn Stream<Item = Result<v1::ActResponse, Status>> + Send>>;
type VersionStream = Pin<Box<dyn Stream<Item = Result<v1::PolicyVersion, Status>> + Send>>;

/// One open `WatchWeights` stream, uncounted when the stream is dropped.
struct WatcherSlot(Arc<AtomicUsize>);

impl Drop for WatcherSlot {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

fn unix_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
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

#[cfg(test)]
mod tests {
    use super::*;
    use skysep_sim::model::NetSpec;

    use crate::ppo::PpoConfig;

    fn trainer(version: u64) -> Trainer {
        let mut t = Trainer::new(
            NetSpec::default(),
            PpoConfig::default(),
            0,
            tch::Device::Cpu,
        );
        t.version = version;
        t
    }

    /// A service of its own (its training task idle, nothing queued) and a weights channel
    /// to publish into.
    fn service(snapshot_every: u64) -> (LearnerService, watch::Sender<Arc<v1::Weights>>) {
        let settings = LearnerSettings {
            snapshot_every,
            ..Default::default()
        };
        let (svc, _task) = LearnerService::start(
            trainer(0),
            settings,
            &mut Registry::default(),
            CancellationToken::new(),
        )
        .unwrap();
        let first = weights_msg("A", &trainer(0)).unwrap();
        (svc, watch::channel(Arc::new(first)).0)
    }

    fn trained(samples: usize) -> UpdateStats {
        UpdateStats {
            samples,
            ..Default::default()
        }
    }

    #[tokio::test]
    async fn an_update_is_published_logged_and_its_episode_leaves_the_queue() {
        let (svc, wtx) = service(0);
        let rx = wtx.subscribe();
        svc.shared.queued.store(1, Ordering::SeqCst);
        publish_update(&svc.shared, &trainer(3), "ep-7".into(), trained(120), &wtx).unwrap();
        assert_eq!(rx.borrow().version, 3);
        assert_eq!(svc.version(), 3);
        assert_eq!(svc.queued(), 0);
        let log = svc.updates();
        assert_eq!(log.len(), 1);
        assert_eq!((log[0].episode_id.as_str(), log[0].version), ("ep-7", 3));
        assert_eq!(log[0].stats.samples, 120);
        assert!(svc.snapshot(3).is_none(), "no snapshots unless asked");
    }

    #[tokio::test]
    async fn an_episode_held_for_its_batch_is_published_but_not_logged_as_an_update() {
        let (svc, wtx) = service(0);
        let rx = wtx.subscribe();
        svc.shared.queued.store(1, Ordering::SeqCst);
        publish_update(&svc.shared, &trainer(1), "ep-0".into(), trained(0), &wtx).unwrap();
        assert_eq!(rx.borrow().version, 1);
        assert_eq!(svc.queued(), 0);
        assert!(svc.updates().is_empty());
    }

    #[tokio::test]
    async fn a_skipped_update_is_counted_and_logged() {
        let (svc, wtx) = service(0);
        svc.shared.queued.store(1, Ordering::SeqCst);
        let stats = UpdateStats {
            skipped: true,
            ..Default::default()
        };
        publish_update(&svc.shared, &trainer(2), "ep-1".into(), stats, &wtx).unwrap();
        assert_eq!(svc.shared.skipped.load(Ordering::Relaxed), 1);
        assert_eq!(svc.updates().len(), 1);
    }

    #[tokio::test]
    async fn every_nth_version_is_snapshotted_and_only_the_newest_are_kept() {
        let (svc, wtx) = service(2);
        let n = 2 * SNAPSHOT_CAP as u64 + 12;
        svc.shared.queued.store(n, Ordering::SeqCst);
        for v in 1..=n {
            publish_update(
                &svc.shared,
                &trainer(v),
                format!("ep-{v}"),
                trained(1),
                &wtx,
            )
            .unwrap();
        }
        let kept: Vec<u64> = svc
            .shared
            .snapshots
            .lock()
            .unwrap()
            .keys()
            .copied()
            .collect();
        let even: Vec<u64> = (1..=n).filter(|v| v % 2 == 0).collect();
        let newest = even[even.len() - SNAPSHOT_CAP..].to_vec();
        assert_eq!(kept, newest);
        assert_eq!(svc.queued(), 0);
    }
}
