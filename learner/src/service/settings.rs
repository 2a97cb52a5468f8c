//! What a learner is and how it treats input: its settings and the bounds on what a peer may
//! cost it (each a `skysep-learner` flag).

use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Duration;

use crate::act::ActLimits;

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
