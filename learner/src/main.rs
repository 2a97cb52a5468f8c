//! `skysep-learner`: one company's learner process. Serves gRPC (Learner, health,
//! reflection), trains that fleet's PPOA2C policy on the episodes actors send, publishes
//! versioned weights, checkpoints, and keeps itself registered with the coordinator.

use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::Context;
use clap::Parser;
use skysep_learner::act::ActLimits;
use skysep_learner::device::DeviceChoice;
use skysep_learner::node::{self, NodeAddrs};
use skysep_learner::service::{LearnerLimits, LearnerSettings};
use skysep_learner::{PpoConfig, Trainer, load_checkpoint, load_newest_good};
use skysep_node::telemetry::{LogFormat, init_logs};
use skysep_sim::model::NetSpec;
use tokio_util::sync::CancellationToken;

/// One fleet's learner.
#[derive(Debug, Parser)]
#[command(name = "skysep-learner", version, about)]
struct Args {
    /// Fleet (company) name; only this fleet's transitions are accepted.
    #[arg(long, env = "SKYSEP_FLEET", required_unless_present = "health_check")]
    fleet: Option<String>,
    /// Aircraft configuration of the fleet (label reported to the coordinator).
    #[arg(long, env = "SKYSEP_CONFIG", default_value = "X")]
    config: String,
    /// gRPC listen address (port 0 picks a free one).
    #[arg(long, env = "SKYSEP_LISTEN", default_value = "0.0.0.0:50051")]
    listen: SocketAddr,
    /// Address the coordinator and actors reach this learner at (default http://<listen>).
    #[arg(long, env = "SKYSEP_ADVERTISE")]
    advertise: Option<String>,
    /// Coordinator to register with, e.g. http://coordinator:50050.
    #[arg(long, env = "SKYSEP_COORDINATOR")]
    coordinator: Option<String>,
    /// Prometheus /metrics listen address.
    #[arg(long, env = "SKYSEP_METRICS_LISTEN")]
    metrics_listen: Option<SocketAddr>,
    /// Checkpoint file: resumed from when it exists, written every --checkpoint-every
    /// updates and at shutdown.
    #[arg(long, env = "SKYSEP_CHECKPOINT")]
    checkpoint: Option<PathBuf>,
    /// Updates between checkpoints.
    #[arg(long, default_value_t = 50)]
    checkpoint_every: u64,
    /// Write TensorBoard scalars (losses, entropy, KL, clip fraction, update time, policy
    /// lag, transitions/s, return per aircraft) into this directory after each update
    /// (docs/observability.md#tensorboard).
    #[arg(long, env = "SKYSEP_TENSORBOARD", value_name = "DIR")]
    tensorboard: Option<PathBuf>,
    /// Checkpoints kept (the newest at --checkpoint, older ones as NAME.1.safetensors, ...);
    /// a resume starts from the newest one that loads.
    #[arg(long, default_value_t = 3)]
    keep_checkpoints: usize,
    /// Start from these weights and optimizer state but checkpoint to --checkpoint.
    #[arg(long)]
    init_from: Option<PathBuf>,
    /// PPO hyperparameters (TOML with fields of PpoConfig; see docs/learning.md).
    #[arg(long)]
    ppo: Option<PathBuf>,
    /// Embedding width of a fresh network.
    #[arg(long, default_value_t = 64)]
    embed: usize,
    /// Hidden width of a fresh network.
    #[arg(long, default_value_t = 128)]
    hidden: usize,
    /// Seed of a fresh network and of minibatch shuffling.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Device: cpu, cuda or auto.
    #[arg(long, env = "SKYSEP_DEVICE", default_value = "auto")]
    device: DeviceChoice,
    /// libtorch threads (default: the CPUs this process may use, its container's CPU quota
    /// included; libtorch's own default counts every core of the host).
    #[arg(long, env = "SKYSEP_THREADS", value_parser = clap::value_parser!(i32).range(1..=1024))]
    threads: Option<i32>,
    /// Refuse episodes from versions older than current − this.
    #[arg(long, default_value_t = 4)]
    max_policy_lag: u64,
    /// Log format.
    #[arg(long, env = "SKYSEP_LOG_FORMAT", default_value = "text")]
    log_format: LogFormat,
    /// This learner's TLS directory (ca.pem, cert.pem, key.pem of company FLEET's learner;
    /// `skysep pki`).
    #[arg(long, env = "SKYSEP_TLS_DIR")]
    tls_dir: Option<PathBuf>,
    /// Plaintext gRPC, nobody authenticated (only on a trusted network).
    #[arg(long, env = "SKYSEP_INSECURE", conflicts_with = "tls_dir")]
    insecure: bool,
    /// PushEpisode streams open at once, at most.
    #[arg(long, default_value_t = LearnerLimits::default().inflight_pushes)]
    max_inflight_pushes: usize,
    /// Bytes of transitions open pushes may hold before they are committed.
    #[arg(long, default_value_t = LearnerLimits::default().inflight_bytes)]
    max_inflight_bytes: usize,
    /// Drop a push that sends no chunk for this many seconds.
    #[arg(long, default_value_t = LearnerLimits::default().stream_idle.as_secs())]
    stream_idle_s: u64,
    /// WatchWeights streams open at once, at most.
    #[arg(long, default_value_t = LearnerLimits::default().weight_watchers)]
    max_weight_watchers: usize,
    /// Committed episode ids remembered (to refuse duplicates), at most.
    #[arg(long, default_value_t = LearnerLimits::default().remembered_ids)]
    remember_episodes: usize,
    /// Calls one identity (one IP under --insecure) may have open, at most.
    #[arg(long, default_value_t = LearnerLimits::default().calls_per_identity)]
    max_calls_per_identity: usize,
    /// HTTP/2 streams one connection may open, at most.
    #[arg(long, default_value_t = LearnerLimits::default().streams_per_connection)]
    max_streams_per_connection: u32,
    /// Also serve gRPC health alone, in plaintext, on this address (for probes that cannot
    /// speak TLS, such as Kubernetes' native gRPC probes).
    #[arg(long, env = "SKYSEP_HEALTH_LISTEN")]
    health_listen: Option<SocketAddr>,
    /// Also serve the Act connection on a Unix socket in DIR (made if missing), for actors on
    /// this host: the same mutual TLS on a cheaper path than TCP (docs/privacy.md#the-act-socket).
    /// Actors elsewhere, or that cannot open it, use the gRPC port. TLS only.
    #[arg(long, env = "SKYSEP_ACT_SOCKET_DIR", value_name = "DIR")]
    act_socket_dir: Option<PathBuf>,
    /// Check the gRPC health of the learner at ADDR (e.g. http://127.0.0.1:50051) and exit:
    /// 0 if it is SERVING, 1 otherwise (for container health checks; under TLS it expects
    /// the identity of --tls-dir).
    #[arg(long, value_name = "ADDR")]
    health_check: Option<String>,
    /// Transitions one episode may carry, at most.
    #[arg(long, default_value_t = LearnerSettings::default().max_episode_transitions)]
    max_episode_transitions: usize,
    /// Keep this company's weights private (docs/privacy.md): GetWeights and WatchWeights
    /// answer only its operators, the coordinator follows versions only, and actors act
    /// through Act. The campaign must say weights = "private" for the company.
    #[arg(long, env = "SKYSEP_PRIVATE")]
    private: bool,
    /// Act streams open at once, at most.
    #[arg(long, default_value_t = ActLimits::default().streams)]
    max_act_streams: usize,
    /// Aircraft one Act step may carry, at most.
    #[arg(long, default_value_t = ActLimits::default().rows)]
    max_act_rows: usize,
    /// Steps one episode may take through Act, at most.
    #[arg(long, default_value_t = ActLimits::default().steps)]
    max_act_steps: u32,
    /// Episodes one Act stream (one actor) may have open, at most.
    #[arg(long, default_value_t = ActLimits::default().episodes)]
    max_act_episodes: usize,
    /// How long (µs) a batched Act forward waits for the other open streams' steps; 0 (the
    /// default): no batching thread, each request's forward runs at once (docs/privacy.md#speed).
    #[arg(long, default_value_t = ActLimits::default().window.as_micros() as u64, value_parser = clap::value_parser!(u64).range(0..=100_000))]
    act_window_us: u64,
    /// How long an Act open waits for the version it asks for.
    #[arg(long, default_value_t = ActLimits::default().version_wait.as_secs())]
    act_version_wait_s: u64,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let a = Args::parse();
    init_logs(a.log_format);
    if let Some(addr) = &a.health_check {
        let t = skysep_node::tls::Transport::for_role(
            a.tls_dir.as_deref(),
            a.insecure,
            "a learner",
            |i| matches!(i, skysep_node::identity::Identity::Learner { .. }),
        )
        .context("--tls-dir")?;
        let any = skysep_node::identity::Identity::learner(a.fleet.as_deref().unwrap_or("A"));
        if !skysep_node::health::run_health_check(&t, addr, &any).await {
            std::process::exit(1);
        }
        return Ok(());
    }
    let fleet = a.fleet.clone().context("--fleet: required")?;
    skysep_node::identity::check_name("company", &fleet).context("--fleet")?;
    let want = fleet.clone();
    let transport = skysep_node::tls::Transport::for_role(
        a.tls_dir.as_deref(),
        a.insecure,
        &format!("company {fleet}'s learner"),
        move |i| *i == skysep_node::identity::Identity::learner(&want),
    )
    .context("--tls-dir")?;
    let threads = a
        .threads
        .unwrap_or_else(skysep_learner::device::default_threads);
    tch::set_num_threads(threads);
    let device = a
        .device
        .resolve()
        .map_err(anyhow::Error::msg)
        .context("--device")?;
    let ppo = match &a.ppo {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("--ppo {}", p.display()))?;
            let c = toml::from_str::<PpoConfig>(&text)
                .with_context(|| format!("--ppo {}", p.display()))?;
            c.validate()
                .map_err(|e| anyhow::anyhow!("--ppo {}: {e}", p.display()))?;
            c
        }
        None => PpoConfig::default(),
    };
    if a.keep_checkpoints == 0 {
        anyhow::bail!("--keep-checkpoints: must be at least 1");
    }
    // --init-from is loaded as given; --checkpoint resumes from its newest good file.
    let resumed = match (&a.init_from, &a.checkpoint) {
        (Some(p), _) => Some(
            load_checkpoint(p, device).with_context(|| format!("--init-from {}", p.display()))?,
        ),
        (None, Some(p)) => match load_newest_good(p, a.keep_checkpoints, device) {
            Ok(None) => None,
            Ok(Some((t, c, used, skipped))) => {
                for e in &skipped {
                    tracing::warn!(error = %e, "checkpoint skipped");
                }
                if !skipped.is_empty() {
                    tracing::warn!(
                        path = %used.display(),
                        version = c.version,
                        "resuming from an older checkpoint: the newer ones did not load"
                    );
                }
                Some((t, c))
            }
            Err(all) => {
                let why: Vec<String> = all.iter().map(|e| e.to_string()).collect();
                anyhow::bail!(
                    "--checkpoint {}: no checkpoint loads ({}); move them away to start fresh",
                    p.display(),
                    why.join("; ")
                );
            }
        },
        (None, None) => None,
    };
    let resume = a.init_from.clone().or_else(|| a.checkpoint.clone());
    let trainer = match resumed {
        Some((t, c)) => {
            let p = resume.as_ref().map_or_else(PathBuf::new, PathBuf::clone);
            if let Some(f) = c.labels.get("fleet").filter(|f| **f != fleet) {
                anyhow::bail!(
                    "--fleet {}: checkpoint {} belongs to fleet {f}",
                    fleet,
                    p.display()
                );
            }
            tracing::info!(path = %p.display(), version = t.version, "resumed");
            let mut t = t;
            if a.ppo.is_some() {
                // An explicit --ppo replaces the checkpoint's settings.
                t.cfg = ppo;
            }
            t
        }
        None => Trainer::new(
            NetSpec {
                embed: a.embed,
                hidden: a.hidden,
            },
            ppo,
            a.seed,
            device,
        ),
    };
    let settings = LearnerSettings {
        fleet: fleet.clone(),
        config: a.config.clone(),
        max_policy_lag: a.max_policy_lag,
        checkpoint: a.checkpoint.clone(),
        checkpoint_every: a.checkpoint_every,
        keep_checkpoints: a.keep_checkpoints,
        threads: Some(threads),
        max_episode_transitions: a.max_episode_transitions.max(1),
        limits: LearnerLimits {
            inflight_pushes: a.max_inflight_pushes.max(1),
            inflight_bytes: a.max_inflight_bytes.max(1024),
            stream_idle: std::time::Duration::from_secs(a.stream_idle_s.max(1)),
            weight_watchers: a.max_weight_watchers.max(1),
            remembered_ids: a.remember_episodes.max(1),
            calls_per_identity: a.max_calls_per_identity,
            streams_per_connection: a.max_streams_per_connection,
        },
        private: a.private,
        tensorboard: a.tensorboard.clone(),
        act: ActLimits {
            streams: a.max_act_streams.max(1),
            rows: a.max_act_rows.max(1),
            steps: a.max_act_steps.max(1),
            episodes: a.max_act_episodes.max(1),
            window: std::time::Duration::from_micros(a.act_window_us),
            version_wait: std::time::Duration::from_secs(a.act_version_wait_s.max(1)),
            ..ActLimits::default()
        },
        ..Default::default()
    };
    let shutdown = CancellationToken::new();
    let n = node::start(
        trainer,
        settings,
        NodeAddrs {
            listen: a.listen,
            advertise: a.advertise.clone(),
            coordinator: a.coordinator.clone(),
            metrics: a.metrics_listen,
            transport,
            health: a.health_listen,
            act_socket_dir: a.act_socket_dir.clone(),
        },
        shutdown.clone(),
    )
    .await?;
    // One machine-readable line, so scripts and tests find the ports picked.
    println!(
        "{{\"grpc\":\"{}\",\"metrics\":\"{}\",\"health\":\"{}\"}}",
        n.addr,
        n.metrics_addr.map(|m| m.to_string()).unwrap_or_default(),
        n.health_addr.map(|m| m.to_string()).unwrap_or_default()
    );
    tokio::select! {
        _ = skysep_node::telemetry::terminated() => {
            tracing::info!("shutting down");
            shutdown.cancel();
        }
        _ = shutdown.cancelled() => {}
    }
    n.done.await??;
    Ok(())
}
