//! A coordinator for the service's unit tests: plaintext, no journal, no listeners.

use std::sync::Arc;
use std::time::Duration;

use prometheus_client::registry::Registry;
use skysep_node::tls::Transport;
use skysep_sim::Scenario;
use tokio_util::sync::CancellationToken;

use crate::service::settings::{CoordinatorSettings, MAX_ACTOR_SESSIONS};
use crate::service::state::CoordinatorService;
use crate::spec::CampaignSpec;

/// Two companies on the Frisco layout, A with `a` (e.g. `ppoa2c`) and B rule-based.
pub(super) fn coordinator(a: &str, episodes: u64) -> CoordinatorService {
    let text = format!(
        "episodes = {episodes}\neval_episodes = 0\nseed = 3\n[[fleets]]\nname = \"A\"\npolicy = \"{a}\"\nconfig = \"X\"\n[[fleets]]\nname = \"B\"\npolicy = \"rule-based\"\nconfig = \"Y\"\n"
    );
    let campaign = CampaignSpec::from_toml_str(&text, "test").expect("campaign");
    let settings = CoordinatorSettings {
        campaign,
        scenario: Arc::new(Scenario::frisco()),
        out: None,
        session_timeout: Duration::from_secs(30),
        heartbeat: Duration::from_secs(1),
        transport: Transport::Insecure,
        max_actor_sessions: MAX_ACTOR_SESSIONS,
        calls_per_identity: 8,
        streams_per_connection: 64,
        health_listen: None,
        tensorboard: None,
        dashboard_listen: None,
        metrics_token: None,
    };
    CoordinatorService::new(settings, &mut Registry::default(), CancellationToken::new())
        .expect("coordinator")
}
