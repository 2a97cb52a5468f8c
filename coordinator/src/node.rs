//! A running coordinator: the service on a bound address with health, reflection and a
//! metrics endpoint. The `skysep-coordinator` binary and the embedded run both start it here.

use std::net::SocketAddr;
use std::sync::Arc;

use prometheus_client::registry::Registry;
use skysep_node::authz::{Rule, Rules};
use skysep_node::identity::Identity;
use skysep_node::server::Guard;
use skysep_node::telemetry;
use skysep_node::tls::Transport;
use skysep_proto::v1::coordinator_server::CoordinatorServer;
use tokio_util::sync::CancellationToken;

use crate::service::{CoordinatorService, CoordinatorSettings, dashboard};

/// A started coordinator.
pub struct CoordinatorNode {
    /// gRPC address.
    pub addr: SocketAddr,
    /// Prometheus endpoint (and, without TLS, the dashboard), if asked for.
    pub metrics_addr: Option<SocketAddr>,
    /// The dashboard's own listener (HTTPS for operators under TLS), if asked for.
    pub dashboard_addr: Option<SocketAddr>,
    /// The service (for in-process callers).
    pub service: CoordinatorService,
    /// Finishes when the server has drained.
    pub done: tokio::task::JoinHandle<anyhow::Result<()>>,
}

/// The coordinator's rule table (docs/security.md#authorization). The fleet of a
/// registration and the id of a session are checked against the caller in the handlers.
pub fn rules() -> Rules {
    const S: &str = "/skysep.v1.Coordinator/";
    Rules::default()
        .allow(
            &format!("{S}RegisterLearner"),
            Rule::new("a company's learner, for its own company", |i| {
                matches!(i, Identity::Learner { .. })
            }),
        )
        .allow(
            &format!("{S}ActorSession"),
            Rule::new("actors, under their own id", |i| {
                matches!(i, Identity::Actor { .. })
            }),
        )
        .allow(
            &format!("{S}Status"),
            Rule::new("operators (of the platform or of any company)", |i| {
                matches!(i, Identity::Operator { .. })
            }),
        )
}

/// Starts a coordinator on `listen`; it runs until `shutdown`.
pub async fn start(
    settings: CoordinatorSettings,
    listen: SocketAddr,
    metrics: Option<SocketAddr>,
    shutdown: CancellationToken,
) -> anyhow::Result<CoordinatorNode> {
    let mut registry = Registry::default();
    let mut guard = Guard::new(settings.transport.clone(), rules());
    guard.calls.per_identity = settings.calls_per_identity.max(1);
    guard.streams_per_connection = settings.streams_per_connection.max(1);
    if let Some(h) = settings.health_listen {
        guard.health_listener = Some(skysep_node::server::bind(h).await?.0);
    }
    let transport = settings.transport.clone();
    let dashboard_listen = settings.dashboard_listen;
    let metrics_token = settings.metrics_token.clone();
    let service = CoordinatorService::new(settings, &mut registry, shutdown.clone())?;
    let (listener, addr) = skysep_node::server::bind(listen).await?;
    let registry = Arc::new(registry);
    let everything = || {
        telemetry::metrics_router(Arc::clone(&registry)).merge(dashboard::router(service.clone()))
    };
    // The metrics port is plaintext: it carries the dashboard only where a per-run token
    // guards it (the embedded run) or nothing is authenticated anyway (--insecure); under TLS
    // without a token the dashboard is on --dashboard-listen, for operators only.
    let metrics_addr = match (metrics, metrics_token) {
        (Some(m), Some(token)) => {
            Some(telemetry::serve_http_with_token(m, everything(), token, shutdown.clone()).await?)
        }
        (Some(m), None) => {
            let app = if transport.is_tls() {
                telemetry::metrics_router(Arc::clone(&registry))
            } else {
                everything()
            };
            Some(telemetry::serve_http(m, app, shutdown.clone()).await?)
        }
        (None, _) => None,
    };
    let dashboard_addr = match (dashboard_listen, &transport) {
        (None, _) => None,
        (Some(d), Transport::Tls(files)) => Some(
            telemetry::serve_operators(d, everything(), files, shutdown.clone())
                .await
                .map_err(|e| anyhow::anyhow!("--dashboard-listen {d}: {e}"))?,
        ),
        (Some(d), Transport::Insecure) => {
            Some(telemetry::serve_http(d, everything(), shutdown.clone()).await?)
        }
    };
    let routes = tonic::service::Routes::new(
        CoordinatorServer::new(service.clone())
            .max_decoding_message_size(skysep_proto::MAX_MESSAGE_BYTES)
            .max_encoding_message_size(skysep_proto::MAX_MESSAGE_BYTES),
    );
    let done = tokio::spawn(async move {
        skysep_node::server::serve::<CoordinatorServer<CoordinatorService>>(
            listener, routes, shutdown, guard,
        )
        .await?;
        Ok(())
    });
    tracing::info!(%addr, "coordinator serving");
    Ok(CoordinatorNode {
        addr,
        metrics_addr,
        dashboard_addr,
        service,
        done,
    })
}

/// What an embedded coordinator adds to the defaults of [`start_local`].
#[derive(Debug, Clone)]
pub struct LocalOptions {
    /// Where to write each company's TensorBoard scalars.
    pub tensorboard: Option<std::path::PathBuf>,
    /// Where to serve metrics and the dashboard (port 0 picks one), if anywhere.
    pub http: Option<SocketAddr>,
    /// The token that HTTP endpoint requires (see [`CoordinatorSettings::metrics_token`]).
    pub http_token: Option<String>,
    /// Its gRPC transport: the embedded run's throwaway mutual TLS, or plaintext.
    pub transport: Transport,
}

impl Default for LocalOptions {
    fn default() -> Self {
        Self {
            tensorboard: None,
            http: None,
            http_token: None,
            transport: Transport::Insecure,
        }
    }
}

/// Starts a coordinator for `campaign` on a free loopback port with the default session
/// timeout (30 s) and heartbeat (1 s): the embedded run's (with its throwaway identities;
/// docs/security.md#the-embedded-run) and the tests' coordinator.
pub async fn start_local(
    campaign: crate::CampaignSpec,
    scenario: Arc<skysep_sim::Scenario>,
    out: Option<std::path::PathBuf>,
    opts: LocalOptions,
    shutdown: CancellationToken,
) -> anyhow::Result<CoordinatorNode> {
    start(
        CoordinatorSettings {
            campaign,
            scenario,
            out,
            session_timeout: std::time::Duration::from_secs(30),
            heartbeat: std::time::Duration::from_secs(1),
            transport: opts.transport,
            max_actor_sessions: crate::service::MAX_ACTOR_SESSIONS,
            calls_per_identity: skysep_node::authz::CallLimits::default().per_identity,
            streams_per_connection: skysep_node::server::STREAMS_PER_CONNECTION,
            health_listen: None,
            tensorboard: opts.tensorboard,
            dashboard_listen: None,
            metrics_token: opts.http_token,
        },
        SocketAddr::from(([127, 0, 0, 1], 0)),
        opts.http,
        shutdown,
    )
    .await
}
