//! `skysep-actor`: a rollout worker process. Connects to the coordinator, runs the episodes
//! it is assigned, streams each learning fleet's transitions to that fleet's learner, and
//! reports them. Pure Rust: no libtorch.

use std::net::SocketAddr;
use std::sync::Arc;

use clap::Parser;
use prometheus_client::metrics::counter::ConstCounter;
use prometheus_client::metrics::gauge::ConstGauge;
use skysep_actor::worker::{self, WorkerSettings, WorkerStats};
use skysep_node::telemetry::{LogFormat, init_logs};
use tokio_util::sync::CancellationToken;

/// A rollout worker.
#[derive(Debug, Parser)]
#[command(name = "skysep-actor", version, about)]
struct Args {
    /// Coordinator address.
    #[arg(
        long,
        env = "SKYSEP_COORDINATOR",
        default_value = "http://127.0.0.1:50050"
    )]
    coordinator: String,
    /// Actor name (default: actor-<pid>).
    #[arg(long, env = "SKYSEP_ACTOR_ID")]
    id: Option<String>,
    /// This process's instance name, when several share one actor certificate (a scaled
    /// compose service, a Deployment): the session is `<id>/<instance>`. `hostname` takes the
    /// host name (a container's id, a pod's name).
    #[arg(long, env = "SKYSEP_ACTOR_INSTANCE")]
    instance: Option<String>,
    /// Episodes run at once (default: the machine's cores).
    #[arg(long, env = "SKYSEP_SLOTS")]
    slots: Option<u32>,
    /// Threads that step the episodes of each set of private learners, so one simulates
    /// while another waits for its learner's decisions; 0: one per 32 slots (1 to 4), plus
    /// one more while the host has an idle core (up to one per core, four in all;
    /// docs/privacy.md#speed).
    #[arg(long, env = "SKYSEP_ACT_GROUPS", default_value_t = worker::DEFAULT_ACT_GROUPS, value_parser = clap::value_parser!(u32).range(0..=64))]
    act_groups: u32,
    /// Ask private learners over the gRPC `Act` stream even where they offer the Act
    /// connection (its own TLS protocol on the learner's port; docs/privacy.md#the-act-connection).
    #[arg(long, env = "SKYSEP_ACT_STREAM_ONLY")]
    act_stream_only: bool,
    /// Stay connected after the campaign is finished.
    #[arg(long)]
    stay: bool,
    /// Prometheus /metrics listen address.
    #[arg(long, env = "SKYSEP_METRICS_LISTEN")]
    metrics_listen: Option<SocketAddr>,
    /// Log format.
    #[arg(long, env = "SKYSEP_LOG_FORMAT", default_value = "text")]
    log_format: LogFormat,
    /// This actor's TLS directory (ca.pem, cert.pem, key.pem; `skysep pki`). Its id is the
    /// certificate's unless --id says the same.
    #[arg(long, env = "SKYSEP_TLS_DIR")]
    tls_dir: Option<std::path::PathBuf>,
    /// Plaintext gRPC, nobody authenticated (only on a trusted network).
    #[arg(long, env = "SKYSEP_INSECURE", conflicts_with = "tls_dir")]
    insecure: bool,
}

#[derive(Debug)]
struct StatsCollector(Arc<WorkerStats>);

impl prometheus_client::collector::Collector for StatsCollector {
    fn encode(
        &self,
        mut enc: prometheus_client::encoding::DescriptorEncoder,
    ) -> Result<(), std::fmt::Error> {
        use prometheus_client::encoding::EncodeMetric;
        use std::sync::atomic::Ordering;
        for (name, help, v) in [
            (
                "skysep_actor_episodes",
                "Episodes reported",
                &self.0.episodes,
            ),
            (
                "skysep_actor_transitions",
                "Transitions learners committed",
                &self.0.transitions,
            ),
            (
                "skysep_actor_episodes_failed",
                "Episodes that failed",
                &self.0.failed,
            ),
            (
                "skysep_actor_act_steps",
                "Decisions received from private fleets' learners (Act)",
                &self.0.act.steps,
            ),
            (
                "skysep_actor_act_rtt_ns",
                "Act round trips, summed (ns)",
                &self.0.act.rtt_ns,
            ),
        ] {
            let c = ConstCounter::new(v.load(Ordering::Relaxed));
            let m = enc.encode_descriptor(name, help, None, c.metric_type())?;
            c.encode(m)?;
        }
        let g = ConstGauge::new(self.0.act.extra_threads.load(Ordering::Relaxed) as i64);
        let m = enc.encode_descriptor(
            "skysep_actor_act_extra_threads",
            "Private rollout threads per set of learners beyond the slots' own, for spare cores",
            None,
            g.metric_type(),
        )?;
        g.encode(m)?;
        Ok(())
    }
}

/// This host's name (Linux: the kernel's, as `hostname` prints it).
fn hostname() -> std::io::Result<String> {
    Ok(std::fs::read_to_string("/proc/sys/kernel/hostname")?
        .trim()
        .to_string())
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let a = Args::parse();
    init_logs(a.log_format);
    // Configuration errors end the process at once; only an unreachable coordinator is retried.
    if !(a.coordinator.starts_with("http://") || a.coordinator.starts_with("https://")) {
        anyhow::bail!(
            "--coordinator `{}`: expected http://host:port or https://host:port",
            a.coordinator
        );
    }
    skysep_node::client::endpoint(&a.coordinator)
        .map_err(|e| anyhow::anyhow!("--coordinator `{}`: {e}", a.coordinator))?;
    let transport =
        skysep_node::tls::Transport::for_role(a.tls_dir.as_deref(), a.insecure, "an actor", |i| {
            matches!(i, skysep_node::identity::Identity::Actor { .. })
        })
        .map_err(|e| anyhow::anyhow!("--tls-dir: {e}"))?;
    // Under TLS the actor is who its certificate says.
    let cert_id = match transport.identity() {
        Some(skysep_node::identity::Identity::Actor { id }) => Some(id.clone()),
        _ => None,
    };
    let base = match (cert_id, a.id) {
        (Some(c), Some(given)) if c != given => {
            anyhow::bail!("--id `{given}`: the certificate in --tls-dir is actor `{c}`")
        }
        (Some(c), _) => c,
        (None, Some(given)) => given,
        (None, None) => format!("actor-{}", std::process::id()),
    };
    let actor_id = match a.instance.as_deref() {
        None => base,
        Some(inst) => {
            let inst = if inst == "hostname" {
                hostname().map_err(|e| anyhow::anyhow!("--instance hostname: {e}"))?
            } else {
                inst.to_string()
            };
            skysep_node::identity::instance_session(&base, &inst)
                .map_err(|e| anyhow::anyhow!("--instance: {e}"))?
        }
    };
    let slots = match a.slots {
        Some(0) => anyhow::bail!("--slots: must be at least 1"),
        Some(n) => n,
        None => std::thread::available_parallelism().map_or(1, |n| n.get() as u32),
    };
    let stats = Arc::new(WorkerStats::default());
    let shutdown = CancellationToken::new();
    if let Some(m) = a.metrics_listen {
        let mut r = prometheus_client::registry::Registry::default();
        r.register_collector(Box::new(StatsCollector(Arc::clone(&stats))));
        r.register(
            "skysep_actor_weights_received",
            "Weights messages received per fleet (none of a private fleet)",
            stats.weights_received.clone(),
        );
        let bound = skysep_node::telemetry::serve_metrics(m, Arc::new(r), shutdown.clone()).await?;
        tracing::info!(%bound, "metrics");
        // One machine-readable line, as the learner and coordinator print, so scripts and
        // tests find the port picked for `--metrics-listen 127.0.0.1:0`. Only then: an actor
        // has no other listener to report.
        println!("{{\"metrics\":\"{bound}\"}}");
    }
    let settings = WorkerSettings {
        coordinator: a.coordinator,
        actor_id,
        slots,
        exit_when_finished: !a.stay,
        transport,
        act_groups: a.act_groups,
        act_stream_only: a.act_stream_only,
    };
    let run = worker::run(settings, Arc::clone(&stats), shutdown.clone());
    tokio::select! {
        _ = run => {}
        _ = skysep_node::telemetry::terminated() => shutdown.cancel(),
    }
    tracing::info!(
        episodes = stats.episodes.load(std::sync::atomic::Ordering::Relaxed),
        "actor done"
    );
    Ok(())
}
