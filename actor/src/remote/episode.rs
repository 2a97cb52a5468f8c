//! What the worker hands a group: a private episode (its private fleets with their learners
//! and tickets, its shared learning fleets) and what comes back, and the round trips counted.

use std::sync::atomic::AtomicU64;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use skysep_node::identity::Identity;
use skysep_node::tls::TlsFiles;
use skysep_proto::v1::{self, learner_client::LearnerClient};
use skysep_sim::metrics::EpisodeRecord;
use skysep_sim::policy::{ActionMode, Ppoa2cWeights};
use skysep_sim::rollout::Episode;
use skysep_sim::trajectory::Transitions;
use tokio::sync::oneshot;
use tonic::transport::Channel;

use crate::remote::policy::DecisionSlot;

/// Deadline of one `Act` round trip (open or step).
pub const ACT_STEP_DEADLINE: Duration = Duration::from_secs(10);

/// Round trips an actor made, for `skysep bench service` and the metrics.
#[derive(Debug, Default)]
pub struct ActCounters {
    /// Decisions received.
    pub steps: AtomicU64,
    /// Their round trips, summed (ns).
    pub rtt_ns: AtomicU64,
    /// Rows of the learner's forwards they were batched into, summed.
    pub batch_rows: AtomicU64,
    /// Requests sent (each with one cycle's steps of a group's episodes).
    pub requests: AtomicU64,
    /// Private rollout threads now run per set of learners beyond the slots' own, for the
    /// host's spare cores (a gauge).
    pub extra_threads: AtomicU64,
}

/// A private learner: its fleet, address and Act socket. A learner restarted in place has a new
/// socket, so its episodes get groups (and connections) of their own.
pub type LearnerKey = (String, String, String);

/// Makes a client of one private learner on the calling thread's runtime: each group
/// owns its connection, so a round trip runs on the group's thread alone (no hand-off to
/// the process's runtime and back).
pub type Connector = Arc<dyn Fn() -> Result<Route, String> + Send + Sync>;

/// How a group reaches one private learner.
pub struct Route {
    /// The gRPC client (the `Act` stream).
    pub grpc: LearnerClient<Channel>,
    /// Under TLS, what the Act connection needs; `None` to use the `Act` stream only.
    pub connection: Option<ActDial>,
}

/// What dialling a learner's Act connection needs.
pub struct ActDial {
    /// Our certificates.
    pub files: Arc<TlsFiles>,
    /// The learner's gRPC address.
    pub addr: String,
    /// Whom its certificate must name.
    pub server: Identity,
    /// Its Unix socket, tried first (docs/privacy.md#the-act-socket).
    pub socket: Option<String>,
}

/// One private fleet of an episode handed to a group.
pub struct PrivateFleet {
    /// The fleet's index in the scenario.
    pub index: usize,
    /// Its learner.
    pub learner: LearnerKey,
    /// How to connect to that learner.
    pub connect: Connector,
    /// The episode's open (its handle is the group's to set).
    pub open: v1::ActOpen,
    /// Shared with the fleet's [`RemotePolicy`] in the episode.
    pub slot: Arc<Mutex<DecisionSlot>>,
}

/// A shared learning fleet of a private episode: the group runs its network, batched across
/// the group's episodes, each with its own sampling generator (seeded as local inference is,
/// so the actions are the same).
pub struct LocalFleet {
    /// The fleet's index in the scenario.
    pub index: usize,
    /// Its weights.
    pub weights: Arc<Ppoa2cWeights>,
    /// Sampled or greedy.
    pub mode: ActionMode,
    /// Its policy seed (`skysep_sim::seed::policy(episode seed, index)`).
    pub seed: u64,
    /// Shared with the fleet's [`RemotePolicy`] in the episode.
    pub slot: Arc<Mutex<DecisionSlot>>,
}

/// An episode ready to run in a group: reset, with a [`RemotePolicy`] for each private fleet
/// and each shared learning fleet.
pub struct PrivateEpisode {
    /// The episode, not yet stepped.
    pub episode: Episode,
    /// Its private fleets.
    pub private: Vec<PrivateFleet>,
    /// Its shared learning fleets.
    pub local: Vec<LocalFleet>,
    /// Where its outcome goes.
    pub reply: oneshot::Sender<Outcome>,
}

/// How a private episode ended.
pub struct Outcome {
    /// Its record.
    pub record: EpisodeRecord,
    /// Each fleet's recorded flights.
    pub flights: Vec<Transitions>,
    /// Why it stopped early (then it is to be discarded).
    pub failure: Option<String>,
    /// The version each private fleet's learner pinned, by fleet index.
    pub versions: Vec<(usize, u64)>,
}
