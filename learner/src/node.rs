//! A running learner: the gRPC service on a bound address, its training task, its metrics
//! endpoint, and (optionally) its registration with a coordinator, kept up while it runs.
//! The `skysep-learner` binary and the embedded all-in-one run both start learners here.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use prometheus_client::registry::Registry;
use skysep_node::authz::{Rule, Rules};
use skysep_node::client::{Backoff, request};
use skysep_node::identity::Identity;
use skysep_node::server::Guard;
use skysep_node::tls::Transport;
use skysep_proto::v1::coordinator_client::CoordinatorClient;
use skysep_proto::v1::learner_server::LearnerServer;
use tokio_util::sync::CancellationToken;

use crate::ppo::Trainer;
use crate::service::{LearnerService, LearnerSettings};

/// How often a learner re-announces itself, so a restarted coordinator learns of it.
pub const REGISTER_EVERY: Duration = Duration::from_secs(2);

/// A started learner.
pub struct LearnerNode {
    /// gRPC address it serves on.
    pub addr: SocketAddr,
    /// Prometheus endpoint, if one was asked for.
    pub metrics_addr: Option<SocketAddr>,
    /// Plaintext health endpoint (`--health-listen`), as bound (port 0 picks one).
    pub health_addr: Option<SocketAddr>,
    /// The service (for in-process callers).
    pub service: LearnerService,
    /// Finishes when the server has drained and the trainer has checkpointed.
    pub done: tokio::task::JoinHandle<anyhow::Result<()>>,
}

/// Where a learner listens and whom it tells.
#[derive(Debug, Clone)]
pub struct NodeAddrs {
    /// gRPC listen address (port 0 picks one).
    pub listen: SocketAddr,
    /// Address to advertise to the coordinator (default: `http://<bound address>`).
    pub advertise: Option<String>,
    /// Coordinator to register with.
    pub coordinator: Option<String>,
    /// Prometheus listen address.
    pub metrics: Option<SocketAddr>,
    /// TLS (with this learner's identity) or plaintext, for its server and its channel to
    /// the coordinator.
    pub transport: Transport,
    /// Plaintext gRPC health listener for probes (`--health-listen`).
    pub health: Option<SocketAddr>,
}

/// The rule table of company `fleet`'s learner (docs/security.md#authorization); a `private`
/// learner's weights go to its own operators only (docs/privacy.md). That chunks and Act
/// streams are of this fleet, and carry a ticket of the calling actor, is checked in the
/// handler.
pub fn rules(fleet: &str, private: bool) -> Rules {
    const S: &str = "/skysep.v1.Learner/";
    let own = |f: &str| {
        let f = f.to_string();
        move |i: &Identity| i.company() == Some(f.as_str())
    };
    let is_own = own(fleet);
    let weights = move |i: &Identity| {
        (*i == Identity::Coordinator && !private)
            || matches!(i, Identity::Operator { .. }) && is_own(i)
    };
    let weights_text = if private {
        format!("company {fleet}'s operators (its weights are private)")
    } else {
        format!("the coordinator and company {fleet}'s operators")
    };
    let is_own = own(fleet);
    let info = move |i: &Identity| {
        matches!(
            i,
            Identity::Coordinator | Identity::Operator { company: None, .. }
        ) || is_own(i)
    };
    Rules::default()
        .allow(
            &format!("{S}PushEpisode"),
            Rule::new("actors (with a ticket for this fleet)", |i| {
                matches!(i, Identity::Actor { .. })
            }),
        )
        .allow(
            &format!("{S}GetWeights"),
            Rule::new(weights_text.clone(), weights.clone()),
        )
        .allow(
            &format!("{S}WatchWeights"),
            Rule::new(weights_text, weights),
        )
        .allow(
            &format!("{S}Act"),
            Rule::new("actors (with a ticket for this fleet)", |i| {
                matches!(i, Identity::Actor { .. })
            }),
        )
        .allow(
            &format!("{S}WatchVersion"),
            Rule::new(
                format!("the coordinator, platform operators and company {fleet}'s own identities"),
                info.clone(),
            ),
        )
        .allow(
            &format!("{S}Info"),
            Rule::new(
                format!("the coordinator, platform operators and company {fleet}'s own identities"),
                info,
            ),
        )
}

/// How long a learner whose training stopped keeps answering (NOT_SERVING) before it exits,
/// so health checks and operators see why.
pub const FAIL_GRACE: Duration = Duration::from_secs(2);

/// Starts a learner; it runs until `shutdown`, or until its training stops on an error, when
/// it reports NOT_SERVING, cancels `shutdown` after [`FAIL_GRACE`] and its `done` fails.
pub async fn start(
    trainer: Trainer,
    settings: LearnerSettings,
    addrs: NodeAddrs,
    shutdown: CancellationToken,
) -> anyhow::Result<LearnerNode> {
    let mut registry = Registry::default();
    let fleet = settings.fleet.clone();
    let limits = settings.limits;
    let private = settings.private;
    let (service, task) = LearnerService::start(trainer, settings, &mut registry, shutdown.clone())
        .map_err(anyhow::Error::msg)?;
    let (listener, addr) = skysep_node::server::bind(addrs.listen).await?;
    let metrics_addr = match addrs.metrics {
        Some(m) => Some(
            skysep_node::telemetry::serve_metrics(m, Arc::new(registry), shutdown.clone()).await?,
        ),
        None => None,
    };
    let routes = tonic::service::Routes::new(
        LearnerServer::new(service.clone())
            .max_decoding_message_size(skysep_proto::MAX_MESSAGE_BYTES)
            .max_encoding_message_size(skysep_proto::MAX_MESSAGE_BYTES),
    );
    let scheme = if addrs.transport.is_tls() {
        "https"
    } else {
        "http"
    };
    let advertise = addrs
        .advertise
        .unwrap_or_else(|| format!("{scheme}://{addr}"));
    if let Some(c) = addrs.coordinator {
        if addrs.transport.is_tls() {
            service.require_tickets();
        }
        tokio::spawn(keep_registered(
            addrs.transport.clone(),
            c,
            fleet.clone(),
            advertise,
            service.clone(),
            shutdown.clone(),
        ));
    }
    let mut guard = Guard::new(addrs.transport.clone(), rules(&fleet, private));
    guard.calls.per_identity = limits.calls_per_identity.max(1);
    guard.streams_per_connection = limits.streams_per_connection.max(1);
    guard.side = Some(service.act_side_protocol());
    let mut health_addr = None;
    if let Some(h) = addrs.health {
        let (l, a) = skysep_node::server::bind(h).await?;
        guard.health_listener = Some(l);
        health_addr = Some(a);
    }
    let sd = shutdown.clone();
    let failing = CancellationToken::new();
    let server = tokio::spawn(skysep_node::server::serve_with_health::<
        LearnerServer<LearnerService>,
    >(listener, routes, sd.clone(), failing.clone(), guard));
    let who = fleet.clone();
    let done = tokio::spawn(async move {
        // The training task ends at shutdown; ending before it is a failure the process must
        // not hide: say why at once, report NOT_SERVING, and stop after a short grace.
        let trained = task.handle.await;
        let failure = match trained {
            Ok(Ok(())) if sd.is_cancelled() => None,
            Ok(Ok(())) => Some("the training task ended".to_string()),
            Ok(Err(e)) => Some(e),
            Err(e) => Some(format!("the training task panicked: {e}")),
        };
        if let Some(why) = &failure {
            tracing::error!(
                fleet = %who,
                "training stopped: {why}; health NOT_SERVING, exiting in {} s",
                FAIL_GRACE.as_secs()
            );
            failing.cancel();
            tokio::select! {
                _ = tokio::time::sleep(FAIL_GRACE) => {}
                _ = sd.cancelled() => {}
            }
            sd.cancel();
        }
        server
            .await
            .map_err(|e| anyhow::anyhow!("server task: {e}"))??;
        match failure {
            Some(why) => Err(anyhow::anyhow!("learner {who}: training stopped: {why}")),
            None => Ok(()),
        }
    });
    tracing::info!(%fleet, %addr, "learner serving");
    Ok(LearnerNode {
        addr,
        metrics_addr,
        health_addr,
        service,
        done,
    })
}

/// Registers `fleet` at `advertise` with the coordinator every [`REGISTER_EVERY`], backing
/// off while it is unreachable, until `shutdown`, or until the coordinator answers that a
/// learner started later owns the fleet (a swap): then it says so and stops registering, and
/// `service` reports [`LearnerService::superseded`]. It keeps serving: actors finish the
/// episodes they were assigned with it, and no new ones come.
pub async fn keep_registered(
    transport: Transport,
    coordinator: String,
    fleet: String,
    advertise: String,
    service: LearnerService,
    shutdown: CancellationToken,
) {
    let started_unix_ms = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64);
    let mut backoff = Backoff::default();
    let mut announced = false;
    loop {
        let r = async {
            let mut c =
                CoordinatorClient::new(transport.channel(&coordinator, &Identity::Coordinator)?);
            c.register_learner(request(skysep_proto::v1::RegisterLearnerRequest {
                fleet: fleet.clone(),
                address: advertise.clone(),
                started_unix_ms,
            }))
            .await
            .map_err(anyhow::Error::from)
        }
        .await;
        if let Err(e) = &r
            && let Some(st) = e.downcast_ref::<tonic::Status>()
            && st.code() == tonic::Code::FailedPrecondition
            && st.message().starts_with("superseded")
        {
            tracing::warn!(
                %fleet,
                reason = st.message(),
                "superseded by a newer learner of this fleet; no longer registering. \
                 Episodes already assigned to this learner still finish here; stop it when its queue is empty"
            );
            service.mark_superseded();
            return;
        }
        let wait = match r {
            Ok(resp) => {
                service.registered(&resp.get_ref().ticket_key, resp.get_ref().generation);
                if !announced {
                    tracing::info!(%fleet, generation = resp.get_ref().generation, "registered with coordinator");
                    announced = true;
                }
                backoff.reset();
                REGISTER_EVERY
            }
            Err(e) => {
                if announced {
                    tracing::warn!(%fleet, error = %e, "coordinator unreachable; retrying");
                    announced = false;
                }
                backoff.next_delay()
            }
        };
        tokio::select! {
            _ = tokio::time::sleep(wait) => {}
            _ = shutdown.cancelled() => return,
        }
    }
}
