//! `skysep-coordinator`: pairs fleets per episode, hands out assignments, relays weights and
//! collects reports for one campaign file; exits when the campaign is done (or on
//! Ctrl-C/SIGTERM, draining first).

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use clap::Parser;
use skysep_coordinator::{CampaignSpec, CoordinatorSettings, node};
use skysep_node::telemetry::{LogFormat, init_logs};
use tokio_util::sync::CancellationToken;

/// The coordinator.
#[derive(Debug, Parser)]
#[command(name = "skysep-coordinator", version, about)]
struct Args {
    /// Campaign TOML: companies with policy and config, pairing, episodes, evaluation
    /// (docs/service.md#the-campaign-file). `--experiment` is its older name.
    #[arg(
        long,
        alias = "experiment",
        env = "SKYSEP_CAMPAIGN",
        required_unless_present = "health_check"
    )]
    campaign: Option<PathBuf>,
    /// Override the campaign's training episodes.
    #[arg(long)]
    episodes: Option<u64>,
    /// Override the campaign's evaluation episodes.
    #[arg(long)]
    eval_episodes: Option<u64>,
    /// gRPC listen address (port 0 picks a free one).
    #[arg(long, env = "SKYSEP_LISTEN", default_value = "0.0.0.0:50050")]
    listen: SocketAddr,
    /// Prometheus /metrics listen address.
    #[arg(long, env = "SKYSEP_METRICS_LISTEN")]
    metrics_listen: Option<SocketAddr>,
    /// Directory for episodes.jsonl; a restarted coordinator resumes from it.
    #[arg(long, env = "SKYSEP_OUT")]
    out: Option<PathBuf>,
    /// Drop actors silent for this many seconds.
    #[arg(long, default_value_t = 10)]
    session_timeout_s: u64,
    /// Heartbeat to actors (and lease check) every this many milliseconds.
    #[arg(long, default_value_t = 1000, value_parser = clap::value_parser!(u64).range(10..=60_000))]
    heartbeat_ms: u64,
    /// Keep serving after the campaign is done (for status queries).
    #[arg(long)]
    stay: bool,
    /// Log format.
    #[arg(long, env = "SKYSEP_LOG_FORMAT", default_value = "text")]
    log_format: LogFormat,
    /// This coordinator's TLS directory (ca.pem, cert.pem, key.pem; `skysep pki`).
    #[arg(long, env = "SKYSEP_TLS_DIR")]
    tls_dir: Option<PathBuf>,
    /// Plaintext gRPC, nobody authenticated (only on a trusted network).
    #[arg(long, env = "SKYSEP_INSECURE", conflicts_with = "tls_dir")]
    insecure: bool,
    /// Check the gRPC health of the coordinator at ADDR (e.g. http://127.0.0.1:50050) and
    /// exit: 0 if it is SERVING, 1 otherwise (for container health checks).
    #[arg(long, value_name = "ADDR")]
    health_check: Option<String>,
    /// Also serve gRPC health alone, in plaintext, on this address (for probes that cannot
    /// speak TLS, such as Kubernetes' native gRPC probes).
    #[arg(long, env = "SKYSEP_HEALTH_LISTEN")]
    health_listen: Option<SocketAddr>,
    /// Write each company's per-episode TensorBoard scalars (return, arrivals, NMAC losses,
    /// truncations, mission time) into DIR/<company> (docs/observability.md#tensorboard).
    #[arg(long, env = "SKYSEP_TENSORBOARD", value_name = "DIR")]
    tensorboard: Option<PathBuf>,
    /// Serve the live dashboard on this address: HTTPS for operator certificates only under
    /// TLS, plain HTTP with --insecure (where --metrics-listen also serves it;
    /// docs/observability.md#the-dashboard).
    #[arg(long, env = "SKYSEP_DASHBOARD_LISTEN", value_name = "ADDR")]
    dashboard_listen: Option<SocketAddr>,
    /// Actor sessions open at once, at most.
    #[arg(long, default_value_t = skysep_coordinator::service::MAX_ACTOR_SESSIONS)]
    max_actor_sessions: usize,
    /// Calls one identity (one IP under --insecure) may have open, at most.
    #[arg(long, default_value_t = skysep_node::authz::CallLimits::default().per_identity)]
    max_calls_per_identity: usize,
    /// HTTP/2 streams one connection may open, at most.
    #[arg(long, default_value_t = skysep_node::server::STREAMS_PER_CONNECTION)]
    max_streams_per_connection: u32,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let a = Args::parse();
    init_logs(a.log_format);
    let transport = skysep_node::tls::Transport::for_role(
        a.tls_dir.as_deref(),
        a.insecure,
        "the coordinator",
        |i| *i == skysep_node::identity::Identity::Coordinator,
    )
    .context("--tls-dir")?;
    if let Some(addr) = &a.health_check {
        let me = skysep_node::identity::Identity::Coordinator;
        if !skysep_node::health::run_health_check(&transport, addr, &me).await {
            std::process::exit(1);
        }
        return Ok(());
    }
    let campaign = a.campaign.clone().context("--campaign: required")?;
    let (mut e, sc) = CampaignSpec::from_path(&campaign).context("--campaign")?;
    if let Some(n) = a.episodes {
        e.episodes = n;
    }
    if let Some(n) = a.eval_episodes {
        e.eval_episodes = n;
    }
    let shutdown = CancellationToken::new();
    let n = node::start(
        CoordinatorSettings {
            campaign: e,
            scenario: Arc::new(sc),
            out: a.out.clone(),
            session_timeout: Duration::from_secs(a.session_timeout_s.max(1)),
            heartbeat: Duration::from_millis(a.heartbeat_ms),
            transport,
            max_actor_sessions: a.max_actor_sessions.max(1),
            calls_per_identity: a.max_calls_per_identity,
            streams_per_connection: a.max_streams_per_connection,
            health_listen: a.health_listen,
            tensorboard: a.tensorboard.clone(),
            dashboard_listen: a.dashboard_listen,
            metrics_token: None,
        },
        a.listen,
        a.metrics_listen,
        shutdown.clone(),
    )
    .await?;
    println!(
        "{{\"grpc\":\"{}\",\"metrics\":\"{}\",\"dashboard\":\"{}\"}}",
        n.addr,
        n.metrics_addr.map(|m| m.to_string()).unwrap_or_default(),
        n.dashboard_addr.map(|m| m.to_string()).unwrap_or_default()
    );
    let svc = n.service.clone();
    tokio::select! {
        _ = skysep_node::telemetry::terminated() => tracing::info!("shutting down"),
        _ = async { svc.wait_finished().await; if a.stay { std::future::pending::<()>().await } } => {
            tracing::info!("campaign finished");
            // Give sessions a moment to deliver `finished` to actors.
            tokio::time::sleep(Duration::from_millis(500)).await;
        }
    }
    shutdown.cancel();
    n.done.await??;
    if let Some(why) = svc.fatal() {
        anyhow::bail!("{why}");
    }
    Ok(())
}
