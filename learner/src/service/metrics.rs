//! The learner's Prometheus metrics (docs/observability.md#metrics).

use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::Histogram;
use prometheus_client::registry::Registry;

/// The learner's Prometheus metrics.
#[derive(Debug, Clone)]
pub struct LearnerMetrics {
    pub(super) episodes: Counter,
    pub(super) stale: Counter,
    pub(super) rejected: Counter,
    pub(super) transitions: Counter,
    pub(super) version: Gauge,
    pub(super) queued: Gauge,
    pub(super) skipped: Counter,
    pub(super) lag: Histogram,
    pub(super) update_ms: Histogram,
    pub(super) weights_sent: Counter,
    pub(super) act_steps: Histogram,
    pub(super) act_rows: Histogram,
    pub(super) act_streams: Counter,
    pub(super) act_socket_connections: Counter,
}

impl LearnerMetrics {
    /// Fresh metrics, registered by [`LearnerMetrics::register`].
    pub(super) fn new() -> Self {
        Self {
            lag: Histogram::new([0.0, 1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 16.0, 32.0]),
            update_ms: Histogram::new(prometheus_client::metrics::histogram::exponential_buckets(
                5.0, 2.0, 10,
            )),
            episodes: Counter::default(),
            stale: Counter::default(),
            rejected: Counter::default(),
            transitions: Counter::default(),
            version: Gauge::default(),
            queued: Gauge::default(),
            skipped: Counter::default(),
            weights_sent: Counter::default(),
            act_steps: Histogram::new(prometheus_client::metrics::histogram::exponential_buckets(
                1.0, 2.0, 10,
            )),
            act_rows: Histogram::new(prometheus_client::metrics::histogram::exponential_buckets(
                1.0, 2.0, 13,
            )),
            act_streams: Counter::default(),
            act_socket_connections: Counter::default(),
        }
    }

    /// Registers every metric under `skysep_learner_*`.
    pub fn register(&self, r: &mut Registry) {
        let sub = r.sub_registry_with_prefix("skysep_learner");
        sub.register(
            "episodes_accepted",
            "Episodes committed",
            self.episodes.clone(),
        );
        sub.register(
            "episodes_stale",
            "Episodes refused as too old",
            self.stale.clone(),
        );
        sub.register(
            "episodes_rejected",
            "Episodes refused as bad input",
            self.rejected.clone(),
        );
        sub.register(
            "transitions_accepted",
            "Transitions committed",
            self.transitions.clone(),
        );
        sub.register(
            "weights_version",
            "Published policy version",
            self.version.clone(),
        );
        sub.register(
            "queued_episodes",
            "Committed, not yet trained",
            self.queued.clone(),
        );
        sub.register(
            "updates_skipped",
            "Updates skipped as not finite (weights unchanged)",
            self.skipped.clone(),
        );
        sub.register(
            "policy_lag",
            "Learner version minus the episode's version",
            self.lag.clone(),
        );
        sub.register(
            "update_ms",
            "Milliseconds per PPO update",
            self.update_ms.clone(),
        );
        sub.register(
            "weights_sent",
            "Weights messages this learner sent (GetWeights answers and WatchWeights items)",
            self.weights_sent.clone(),
        );
        sub.register(
            "act_batch_steps",
            "Act steps (episodes) per batched forward",
            self.act_steps.clone(),
        );
        sub.register(
            "act_batch_rows",
            "Aircraft rows per batched forward",
            self.act_rows.clone(),
        );
        sub.register(
            "act_streams",
            "Act streams opened",
            self.act_streams.clone(),
        );
        sub.register(
            "act_socket_connections",
            "Act connections by authenticated actors over the Unix socket (docs/privacy.md#the-act-socket)",
            self.act_socket_connections.clone(),
        );
    }
}
