//! The coordinator's state, shared by its sessions, its learner followers and its pages.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use skysep_node::tensorboard::EventWriter;
use skysep_node::ticket::TicketSigner;
use skysep_proto::v1::{self};
use tokio::sync::{broadcast, watch};
use tokio_util::sync::CancellationToken;
use tonic::Status;

use crate::campaign::Campaign;
use crate::journal::Journal;
use crate::service::settings::CoordinatorSettings;

#[derive(Debug, Clone, PartialEq, Eq, Hash, EncodeLabelSet)]
pub(super) struct FleetLabel {
    pub(super) fleet: String,
}

#[derive(Debug, Clone, Default)]
pub(super) struct Metrics {
    pub(super) episodes: Counter,
    pub(super) lost: Counter,
    pub(super) actors: Gauge,
    pub(super) versions: Family<FleetLabel, Gauge>,
    pub(super) relayed: Family<FleetLabel, Counter>,
}

/// What [`CoordinatorService::follow`] follows.
#[derive(Debug, Clone)]
pub(super) struct Follow {
    pub(super) fleet: String,
    pub(super) address: String,
    pub(super) generation: u64,
    /// Versions only: the fleet's weights are private.
    pub(super) private: bool,
}

#[derive(Debug)]
pub(super) struct LearnerEntry {
    pub(super) address: String,
    /// Its Act socket on its host ("" for none).
    pub(super) act_socket: String,
    pub(super) generation: u64,
    pub(super) registered_ms: u64,
    /// When the learner process started (0: not said).
    pub(super) started_ms: u64,
    pub(super) stop: CancellationToken,
}

#[derive(Debug)]
pub(super) struct State {
    pub(super) learners: HashMap<String, LearnerEntry>,
    pub(super) generations: HashMap<String, u64>,
    /// Shared fleets' latest weights, relayed to actors.
    pub(super) weights: HashMap<String, Arc<v1::Weights>>,
    /// Every learning fleet's latest version from its current learner (a private fleet's
    /// from its version notices: its weights never reach the coordinator).
    pub(super) versions: HashMap<String, u64>,
    /// Highest version known per fleet, over all its learners.
    pub(super) max_relayed: HashMap<String, u64>,
    pub(super) actors: HashMap<String, u32>,
    pub(super) campaign: Campaign,
    /// Shared fleets' last relayed weights, to re-simulate recent episodes for the dashboard.
    pub(super) weight_history: HashMap<String, std::collections::VecDeque<Arc<v1::Weights>>>,
    /// Per learning fleet, the policy lag of its last reported training episodes: the
    /// highest version known at the report minus the version that flew.
    pub(super) lags: HashMap<String, std::collections::VecDeque<u64>>,
}

pub(super) struct Inner {
    pub(super) settings: CoordinatorSettings,
    pub(super) scenario_toml: String,
    pub(super) started: Instant,
    pub(super) state: Mutex<State>,
    pub(super) work: watch::Sender<u64>,
    pub(super) weights_tx: broadcast::Sender<Arc<v1::Weights>>,
    pub(super) metrics: Metrics,
    pub(super) shutdown: CancellationToken,
    pub(super) journal: Mutex<Option<Journal>>,
    pub(super) fatal: Mutex<Option<String>>,
    /// Signs assignments' tickets under TLS.
    pub(super) tickets: Option<TicketSigner>,
    /// Each company's TensorBoard file, opened at its first episode.
    pub(super) board: Mutex<HashMap<String, EventWriter>>,
    /// What the dashboard keeps between polls.
    pub(super) dashboard: super::cache::SharedCache,
}

/// The coordinator; clones share one state.
#[derive(Clone)]
pub struct CoordinatorService {
    pub(super) inner: Arc<Inner>,
}

/// Now, in Unix milliseconds.
pub(super) fn unix_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

/// A poisoned lock, as a status.
pub(super) fn lock_err<T>(_: T) -> Status {
    Status::internal("coordinator state lock poisoned")
}
