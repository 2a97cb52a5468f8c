//! What a coordinator runs and the bounds it holds its peers to.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use skysep_node::tls::Transport;
use skysep_sim::Scenario;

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
pub(super) const TICKET_GRACE: Duration = Duration::from_secs(60);
