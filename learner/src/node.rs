//! A running learner: the gRPC service on a bound address, its training task, its metrics
//! endpoint, and (optionally) its registration with a coordinator, kept up while it runs.
//! The `skysep-learner` binary and the embedded all-in-one run both start learners here.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use prometheus_client::registry::Registry;
use skysep_proto::client::{Backoff, channel, request};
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
}

/// Starts a learner; it runs until `shutdown`.
pub async fn start(
    trainer: Trainer,
    settings: LearnerSettings,
    addrs: NodeAddrs,
    shutdown: CancellationToken,
) -> anyhow::Result<LearnerNode> {
    let mut registry = Registry::default();
    let fleet = settings.fleet.clone();
    let (service, task) = LearnerService::start(trainer, settings, &mut registry, shutdown.clone())
        .map_err(anyhow::Error::msg)?;
    let (listener, addr) = skysep_proto::server::bind(addrs.listen).await?;
    let metrics_addr = match addrs.metrics {
        Some(m) => Some(
            skysep_proto::telemetry::serve_metrics(m, Arc::new(registry), shutdown.clone()).await?,
        ),
        None => None,
    };
    let routes = tonic::service::Routes::new(
        LearnerServer::new(service.clone())
            .max_decoding_message_size(skysep_proto::MAX_MESSAGE_BYTES)
            .max_encoding_message_size(skysep_proto::MAX_MESSAGE_BYTES),
    );
    let advertise = addrs.advertise.unwrap_or_else(|| format!("http://{addr}"));
    if let Some(c) = addrs.coordinator {
        tokio::spawn(keep_registered(
            c,
            fleet.clone(),
            advertise,
            shutdown.clone(),
        ));
    }
    let sd = shutdown.clone();
    let done = tokio::spawn(async move {
        skysep_proto::server::serve::<LearnerServer<LearnerService>>(listener, routes, sd).await?;
        task.handle
            .await
            .map_err(|e| anyhow::anyhow!("trainer task: {e}"))?
            .map_err(anyhow::Error::msg)?;
        Ok(())
    });
    tracing::info!(%fleet, %addr, "learner serving");
    Ok(LearnerNode {
        addr,
        metrics_addr,
        service,
        done,
    })
}

/// Registers `fleet` at `advertise` with the coordinator every [`REGISTER_EVERY`], backing
/// off while it is unreachable, until `shutdown`.
pub async fn keep_registered(
    coordinator: String,
    fleet: String,
    advertise: String,
    shutdown: CancellationToken,
) {
    let mut backoff = Backoff::default();
    let mut announced = false;
    loop {
        let r = async {
            let mut c = CoordinatorClient::new(channel(&coordinator)?);
            c.register_learner(request(skysep_proto::v1::RegisterLearnerRequest {
                fleet: fleet.clone(),
                address: advertise.clone(),
            }))
            .await
            .map_err(anyhow::Error::from)
        }
        .await;
        let wait = match r {
            Ok(resp) => {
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
