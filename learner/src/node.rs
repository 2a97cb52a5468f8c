//! A running learner: the gRPC service on a bound address, its training task, its metrics
//! endpoint, and (optionally) its registration with a coordinator, kept up while it runs.
//! The `skysep-learner` binary and the embedded all-in-one run both start learners here.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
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
    /// Its Act socket (`--act-socket-dir`), as bound.
    pub act_socket: Option<PathBuf>,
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
    /// Directory of the Unix socket that serves the Act connection to actors on this host
    /// (`--act-socket-dir`; TLS only, docs/privacy.md#the-act-socket).
    pub act_socket_dir: Option<PathBuf>,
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
    // The Act socket carries the same TLS as the port, so there is none in plaintext.
    let act_socket = match (&addrs.act_socket_dir, addrs.transport.is_tls()) {
        (Some(dir), true) => Some(bind_act_socket(dir, &fleet)?),
        (Some(_), false) => {
            tracing::warn!(
                "--act-socket-dir is ignored under --insecure (the Act connection needs TLS)"
            );
            None
        }
        (None, _) => None,
    };
    let act_socket_path = act_socket.as_ref().map(|(_, p)| p.clone());
    if let Some(c) = addrs.coordinator {
        if addrs.transport.is_tls() {
            service.require_tickets();
        }
        tokio::spawn(keep_registered(
            addrs.transport.clone(),
            c,
            Announce {
                fleet: fleet.clone(),
                address: advertise,
                act_socket: act_socket_path
                    .as_ref()
                    .map(|p| p.display().to_string())
                    .unwrap_or_default(),
            },
            service.clone(),
            shutdown.clone(),
        ));
    }
    let mut guard = Guard::new(addrs.transport.clone(), rules(&fleet, private));
    guard.calls.per_identity = limits.calls_per_identity.max(1);
    guard.streams_per_connection = limits.streams_per_connection.max(1);
    guard.side = Some(service.act_side_protocol());
    guard.side_socket = act_socket.map(|(l, _)| l);
    let mut health_addr = None;
    if let Some(h) = addrs.health {
        let (l, a) = skysep_node::server::bind(h).await?;
        guard.health_listener = Some(l);
        health_addr = Some(a);
    }
    let sd = shutdown.clone();
    let failing = CancellationToken::new();
    let socket_file = act_socket_path.clone();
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
        let served = server.await;
        if let Some(p) = &socket_file {
            let _ = std::fs::remove_file(p);
        }
        served.map_err(|e| anyhow::anyhow!("server task: {e}"))??;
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
        act_socket: act_socket_path,
        service,
        done,
    })
}

/// Binds this learner's Act socket in `dir` (made, readable by its owner only, if missing):
/// `act-<fleet>-<random>.sock`, a new name per process, so that no actor mistakes a restarted
/// or another host's learner for this one.
fn bind_act_socket(dir: &Path, fleet: &str) -> anyhow::Result<(tokio::net::UnixListener, PathBuf)> {
    use std::os::unix::fs::DirBuilderExt;
    use std::os::unix::fs::PermissionsExt;
    match std::fs::metadata(dir) {
        Err(_) => std::fs::DirBuilder::new()
            .recursive(true)
            .mode(0o700)
            .create(dir)
            .map_err(|e| anyhow::anyhow!("--act-socket-dir {}: {e}", dir.display()))?,
        // Who can write there can swap the socket for one of theirs: actors then fail its
        // handshake and use TCP, so it costs speed, not privacy.
        Ok(m) if m.permissions().mode() & 0o022 != 0 => tracing::warn!(
            dir = %dir.display(),
            "--act-socket-dir is writable by other users: any of them can turn actors off the Act socket (they then use TCP)"
        ),
        Ok(_) => {}
    }
    // Absolute, since actors get it through the coordinator.
    let dir = std::path::absolute(dir)
        .map_err(|e| anyhow::anyhow!("--act-socket-dir {}: {e}", dir.display()))?;
    let path = dir.join(format!("act-{fleet}-{:08x}.sock", rand::random::<u32>()));
    let shown = path.display().to_string();
    skysep_node::act_wire::check_socket_path(&shown)
        .map_err(|e| anyhow::anyhow!("--act-socket-dir: the socket {shown}: {e}"))?;
    let l = tokio::net::UnixListener::bind(&path)
        .map_err(|e| anyhow::anyhow!("--act-socket-dir: binding {shown}: {e}"))?;
    tracing::info!(%fleet, socket = %shown, "Act connection also on a Unix socket");
    Ok((l, path))
}

/// What a learner tells the coordinator about itself.
#[derive(Debug, Clone)]
pub struct Announce {
    /// Its company.
    pub fleet: String,
    /// Where actors and the coordinator reach its gRPC port.
    pub address: String,
    /// Its Act socket ("" for none).
    pub act_socket: String,
}

/// Registers `me` with the coordinator every [`REGISTER_EVERY`], backing
/// off while it is unreachable, until `shutdown`, or until the coordinator answers that a
/// learner started later owns the fleet (a swap): then it says so and stops registering, and
/// `service` reports [`LearnerService::superseded`]. It keeps serving: actors finish the
/// episodes they were assigned with it, and no new ones come.
pub async fn keep_registered(
    transport: Transport,
    coordinator: String,
    me: Announce,
    service: LearnerService,
    shutdown: CancellationToken,
) {
    let fleet = me.fleet.clone();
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
                fleet: me.fleet.clone(),
                address: me.address.clone(),
                started_unix_ms,
                act_socket: me.act_socket.clone(),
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
