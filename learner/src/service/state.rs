//! The learner service's state, shared by its RPC handlers and its training task.

use std::sync::atomic::{AtomicU64, AtomicUsize};
use std::sync::{Arc, Mutex};

use skysep_node::ticket::TicketKeys;
use skysep_proto::v1;
use skysep_sim::policy::Ppoa2cWeights;
use skysep_sim::trajectory::Transitions;
use tokio::sync::{Semaphore, mpsc, watch};
use tokio_util::sync::CancellationToken;

use crate::act::Batcher;
use crate::ppo::UpdateStats;
use crate::service::grant::SeenIds;
use crate::service::metrics::LearnerMetrics;
use crate::service::settings::LearnerSettings;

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
pub(super) const SNAPSHOT_CAP: usize = 64;

/// A committed episode waiting for its update: id, the policy version it acted with, rows.
pub(super) type Queued = (String, u64, Transitions);

/// Everything the handlers and the training task share.
pub(super) struct Shared {
    pub(super) settings: LearnerSettings,
    pub(super) version: AtomicU64,
    pub(super) accepted: AtomicU64,
    pub(super) stale: AtomicU64,
    pub(super) rejected: AtomicU64,
    pub(super) transitions: AtomicU64,
    pub(super) queued: AtomicU64,
    pub(super) skipped: AtomicU64,
    pub(super) superseded: std::sync::atomic::AtomicBool,
    pub(super) seen: Mutex<SeenIds>,
    /// Episode ids opened on `Act`, remembered like committed ones: a ticket grants one open.
    pub(super) act_opened: Mutex<SeenIds>,
    /// Tickets: required once [`LearnerService::require_tickets`] is called (TLS with a
    /// coordinator), checked against these keys and this generation.
    pub(super) tickets: Mutex<Option<(TicketKeys, u64)>>,
    pub(super) pushes: Arc<Semaphore>,
    pub(super) push_bytes: Arc<Semaphore>,
    pub(super) watchers: Arc<AtomicUsize>,
    pub(super) queue: mpsc::Sender<Queued>,
    pub(super) updates: Mutex<Vec<UpdateRecord>>,
    /// Published weights at every `snapshot_every`-th version, until taken.
    pub(super) snapshots: Mutex<std::collections::BTreeMap<u64, Arc<v1::Weights>>>,
    pub(super) weights: watch::Receiver<Arc<v1::Weights>>,
    /// The published version's weights as `Act` decides with them (set before each publish).
    pub(super) act_weights: Mutex<Arc<Ppoa2cWeights>>,
    pub(super) batcher: Batcher,
    pub(super) info: (u32, u32, String),
    pub(super) metrics: LearnerMetrics,
    pub(super) shutdown: CancellationToken,
}

/// The gRPC learner service; [`LearnerService::start`] also starts its training task.
#[derive(Clone)]
pub struct LearnerService {
    pub(super) shared: Arc<Shared>,
}

/// Handle of a running learner's training task.
pub struct TrainerTask {
    /// Ends after the last update and the final checkpoint.
    pub handle: tokio::task::JoinHandle<Result<(), String>>,
}

/// Now, in Unix milliseconds.
pub(super) fn unix_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}
