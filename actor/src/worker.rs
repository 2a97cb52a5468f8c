//! The rollout worker as a network client: holds a session with the coordinator, runs the
//! episodes it is assigned (several at once, one per slot) with local pure-Rust inference on
//! the weights it was sent, streams each learning fleet's transitions to that fleet's
//! learner only, and reports every episode. Reconnects with backoff when the coordinator
//! goes away.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use skysep_node::client::Backoff;
use skysep_node::identity::Identity;
use skysep_node::tls::Transport;
use skysep_proto::v1::{
    self, actor_message::Msg as Out, coordinator_client::CoordinatorClient,
    coordinator_message::Msg as In, learner_client::LearnerClient,
};
use tokio::sync::{mpsc, watch};
use tokio_util::sync::CancellationToken;

use skysep_proto::convert;
use skysep_sim::policy::{ActionMode, Policy, PolicySpec, Ppoa2cWeights, RuleParams};
use skysep_sim::rollout::{Episode, Runner};
use skysep_sim::setup::EpisodeSetup;

use crate::remote::{
    ActCounters, Groups, LocalFleet, PrivateEpisode, PrivateFleet, RemotePolicy, govern, spare,
};
use skysep_sim::Scenario;

/// How an actor runs.
#[derive(Debug, Clone)]
pub struct WorkerSettings {
    /// Coordinator address, `http://host:port`.
    pub coordinator: String,
    /// Name in logs and in the coordinator's registry.
    pub actor_id: String,
    /// Episodes run at once.
    pub slots: u32,
    /// Leave when the coordinator says the campaign is finished.
    pub exit_when_finished: bool,
    /// TLS (with this actor's identity; its id must be `actor_id`) or plaintext.
    pub transport: Transport,
    /// Threads stepping the episodes of each set of private learners; 0: [`act_groups_for`]
    /// the slots, plus one per spare core of the host while it has one
    /// ([`crate::remote::spare`]; docs/privacy.md#speed).
    pub act_groups: u32,
    /// Act over the gRPC `Act` stream even where the learner offers the Act connection
    /// (docs/privacy.md#the-act-connection).
    pub act_stream_only: bool,
}

/// Threads per set of private learners unless told: 0, chosen from the slots.
pub const DEFAULT_ACT_GROUPS: u32 = 0;

/// Slots one private rollout thread steps before a second one pays off.
pub const SLOTS_PER_ACT_GROUP: u32 = 32;

/// Private rollout threads per set of learners for `slots` episodes at once: one per
/// [`SLOTS_PER_ACT_GROUP`], 1 to 4. Every extra thread splits the episodes' steps over more
/// round trips, and below about 32 slots the round trips' cost outweighs the overlap
/// (docs/privacy.md#speed).
pub fn act_groups_for(slots: u32) -> u32 {
    slots.div_ceil(SLOTS_PER_ACT_GROUP).clamp(1, 4)
}

/// Learner clients by (fleet, address): under TLS a channel checks one fleet's learner.
type LearnerClients =
    Arc<Mutex<HashMap<(String, String), LearnerClient<tonic::transport::Channel>>>>;

/// A fleet, as a metrics label.
#[derive(Debug, Clone, PartialEq, Eq, Hash, EncodeLabelSet)]
pub struct FleetLabel {
    /// The fleet's name.
    pub fleet: String,
}

/// What an actor did.
#[derive(Debug, Default)]
pub struct WorkerStats {
    /// Episodes reported.
    pub episodes: AtomicU64,
    /// Transitions learners committed.
    pub transitions: AtomicU64,
    /// Episodes that failed (a learner refused or was unreachable).
    pub failed: AtomicU64,
    /// Weights messages received, per fleet (never any of a private fleet).
    pub weights_received: Family<FleetLabel, Counter>,
    /// Private fleets' `Act` round trips.
    pub act: Arc<ActCounters>,
}

/// Each fleet's latest weights, with the registration generation of the learner they came from.
type WeightsCache = Arc<Mutex<HashMap<String, (u64, Arc<Ppoa2cWeights>)>>>;

/// Runs the worker until the campaign is finished (if `exit_when_finished`) or `shutdown`.
pub async fn run(settings: WorkerSettings, stats: Arc<WorkerStats>, shutdown: CancellationToken) {
    let mut backoff = Backoff::default();
    loop {
        match session(&settings, &stats, &shutdown, &mut backoff).await {
            Ok(true) => return,
            Ok(false) => {}
            Err(e) => {
                tracing::warn!(actor = %settings.actor_id, error = %e, "session ended; reconnecting")
            }
        }
        if shutdown.is_cancelled() {
            return;
        }
        tokio::select! {
            _ = tokio::time::sleep(backoff.next_delay()) => {}
            _ = shutdown.cancelled() => return,
        }
    }
}

/// One session; `Ok(true)` when the worker should stop.
async fn session(
    settings: &WorkerSettings,
    stats: &Arc<WorkerStats>,
    shutdown: &CancellationToken,
    backoff: &mut Backoff,
) -> anyhow::Result<bool> {
    let ch = settings
        .transport
        .endpoint(&settings.coordinator, &Identity::Coordinator)?
        .connect()
        .await?;
    let mut client =
        CoordinatorClient::new(ch).max_decoding_message_size(skysep_proto::MAX_MESSAGE_BYTES);
    let (out_tx, out_rx) = mpsc::channel::<v1::ActorMessage>(64);
    out_tx
        .send(v1::ActorMessage {
            msg: Some(Out::Hello(v1::ActorHello {
                actor_id: settings.actor_id.clone(),
                slots: settings.slots,
            })),
        })
        .await?;
    let mut inbound = client
        .actor_session(tokio_stream::wrappers::ReceiverStream::new(out_rx))
        .await?
        .into_inner();
    backoff.reset();
    let start = match inbound.message().await? {
        Some(v1::CoordinatorMessage {
            msg: Some(In::Start(s)),
        }) => s,
        _ => anyhow::bail!("coordinator did not start the session"),
    };
    let scenario = Arc::new(Scenario::from_toml_str(
        &start.scenario_toml,
        "coordinator",
    )?);
    let rule: RuleParams = if start.rule_params_toml.is_empty() {
        RuleParams::default()
    } else {
        toml::from_str(&start.rule_params_toml)?
    };
    tracing::info!(actor = %settings.actor_id, scenario = %scenario.name, "session started");
    let cache: WeightsCache = Arc::default();
    let (changed_tx, changed_rx) = watch::channel(0u64);
    let session_end = shutdown.child_token();
    let _guard = session_end.clone().drop_guard();
    let hb_every = Duration::from_millis((start.session_timeout_ms / 4).clamp(100, 2000));
    let hb_tx = out_tx.clone();
    let hb_stop = session_end.clone();
    tokio::spawn(async move {
        let mut t = tokio::time::interval(hb_every);
        loop {
            tokio::select! {
                _ = t.tick() => {
                    let m = v1::ActorMessage { msg: Some(Out::Heartbeat(v1::Heartbeat { unix_ms: 0 })) };
                    if hb_tx.send(m).await.is_err() { return; }
                }
                _ = hb_stop.cancelled() => return,
            }
        }
    });
    let learners: LearnerClients = Arc::default();
    let groups = Groups::default();
    if settings.act_groups == 0 {
        // Threads chosen from the slots: spare cores on the host may add some.
        let cores = std::thread::available_parallelism().map_or(1, usize::from);
        let slots = settings.slots as usize;
        let max = spare::max_extra(act_groups_for(settings.slots) as usize, slots, cores);
        if max > 0 {
            let stop = session_end.clone();
            tokio::spawn(govern(groups.clone(), max, stop, Arc::clone(&stats.act)));
        }
    }
    let failures: Arc<Mutex<Backoff>> = Arc::default();
    let mut running = tokio::task::JoinSet::new();
    let mut finished = false;
    loop {
        if finished && running.is_empty() {
            return Ok(settings.exit_when_finished);
        }
        tokio::select! {
            m = inbound.message() => match m? {
                None => return Ok(false),
                Some(v1::CoordinatorMessage { msg: Some(m) }) => match m {
                    In::Weights(w) => match Ppoa2cWeights::from_safetensors(&w.safetensors) {
                        Ok(p) => {
                            stats.weights_received.get_or_create(&FleetLabel { fleet: w.fleet.clone() }).inc();
                            if let Ok(mut c) = cache.lock() { c.insert(w.fleet.clone(), (w.learner_generation, Arc::new(p))); }
                            changed_tx.send_modify(|v| *v += 1);
                        }
                        Err(e) => tracing::warn!(fleet = %w.fleet, error = %e, "unreadable weights; ignored"),
                    },
                    In::Assignment(a) => {
                        let job = Job {
                            assignment: a,
                            scenario: Arc::clone(&scenario),
                            rule,
                            cache: Arc::clone(&cache),
                            changed: changed_rx.clone(),
                            learners: Arc::clone(&learners),
                            groups: groups.clone(),
                            act_groups: match settings.act_groups {
                                0 => act_groups_for(settings.slots),
                                g => g,
                            } as usize,
                            act_stream_only: settings.act_stream_only,
                            transport: settings.transport.clone(),
                            out: out_tx.clone(),
                            stats: Arc::clone(stats),
                            failures: Arc::clone(&failures),
                            stop: session_end.clone(),
                        };
                        running.spawn(job.run());
                    }
                    In::Finished(_) => finished = true,
                    In::Heartbeat(_) | In::Start(_) => {}
                },
                Some(_) => {}
            },
            Some(_) = running.join_next(), if !running.is_empty() => {}
            _ = shutdown.cancelled() => return Ok(true),
        }
    }
}

/// Largest progress-reward weight an actor accepts; the coordinator clamps to [1/4, 4]
/// (docs/learning.md#fairness), so anything past this is a buggy or hostile peer.
const MAX_PROGRESS_SCALE: f64 = 16.0;

/// Each fleet's progress-reward weight from its assignment (0, the proto default, means 1).
fn progress_scales(fleets: &[v1::FleetAssignment]) -> anyhow::Result<Vec<f64>> {
    fleets
        .iter()
        .map(|fa| {
            let s = fa.progress_scale;
            if !(s.is_finite() && (0.0..=MAX_PROGRESS_SCALE).contains(&s)) {
                anyhow::bail!(
                    "assignment: fleet {}: progress_scale {s} is outside [0, {MAX_PROGRESS_SCALE}]",
                    fa.policy.as_ref().map_or("?", |p| p.fleet.as_str())
                );
            }
            Ok(if s == 0.0 { 1.0 } else { s })
        })
        .collect()
}

/// Whether cached weights (learner generation `g`, `version`) may play an episode that asks
/// for generation `want_g` (0: any) and at least `min_version`.
fn usable(g: u64, version: u64, want_g: u64, min_version: u64) -> bool {
    (want_g == 0 || g == want_g) && version >= min_version
}

struct Job {
    assignment: v1::Assignment,
    scenario: Arc<Scenario>,
    rule: RuleParams,
    cache: WeightsCache,
    changed: watch::Receiver<u64>,
    learners: LearnerClients,
    groups: Groups,
    act_groups: usize,
    /// Act over the gRPC stream even where the learner offers the Act connection.
    act_stream_only: bool,
    transport: Transport,
    out: mpsc::Sender<v1::ActorMessage>,
    stats: Arc<WorkerStats>,
    /// Shared by the session's jobs: consecutive failed episodes back off.
    failures: Arc<Mutex<Backoff>>,
    stop: CancellationToken,
}

/// Deadline of one episode's PushEpisode stream.
const PUSH_DEADLINE: Duration = Duration::from_secs(60);

/// How long a push to an unreachable learner is retried before the episode fails.
const PUSH_RETRY_BUDGET: Duration = Duration::from_secs(20);

/// Whether a failed push may succeed if tried again unchanged: the learner was unreachable,
/// or at its bound of open pushes or their memory (docs/security.md#bounded-resources), not
/// refusing the episode.
fn push_retryable(code: tonic::Code) -> bool {
    matches!(
        code,
        tonic::Code::Unavailable
            | tonic::Code::Unknown
            | tonic::Code::Cancelled
            | tonic::Code::ResourceExhausted
    )
}

/// How long an assignment waits for weights it needs.
const WEIGHTS_WAIT: Duration = Duration::from_secs(10);

impl Job {
    async fn run(mut self) {
        let id = self.assignment.episode_id.clone();
        let msg = match self.execute().await {
            Ok(report) => {
                self.stats.episodes.fetch_add(1, Ordering::Relaxed);
                if let Ok(mut b) = self.failures.lock() {
                    b.reset();
                }
                Out::Report(report)
            }
            Err(e) => {
                self.stats.failed.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(episode = %id, error = %e, "episode failed");
                // Failures in a row back off before the slot is handed back (the coordinator
                // refills it at once), so a fault costs a few episodes, not a retry storm.
                let delay = self
                    .failures
                    .lock()
                    .map(|mut b| b.next_delay())
                    .unwrap_or_default();
                tokio::select! {
                    _ = tokio::time::sleep(delay) => {}
                    _ = self.stop.cancelled() => {}
                }
                Out::Failed(v1::EpisodeFailed {
                    episode_id: id,
                    reason: e.to_string(),
                })
            }
        };
        if !self.stop.is_cancelled() {
            let _ = self.out.send(v1::ActorMessage { msg: Some(msg) }).await;
        }
    }

    /// Waits for `fleet`'s weights of at least `min_version` from learner generation
    /// `generation` (0: any). Checking the generation keeps a swapped-out learner's weights,
    /// whose versions can exceed its successor's, out of the successor's episodes.
    async fn weights_for(
        &mut self,
        fleet: &str,
        min_version: u64,
        generation: u64,
    ) -> anyhow::Result<Arc<Ppoa2cWeights>> {
        let deadline = tokio::time::Instant::now() + WEIGHTS_WAIT;
        loop {
            if let Some((g, w)) = self.cache.lock().ok().and_then(|c| c.get(fleet).cloned())
                && usable(g, w.version, generation, min_version)
            {
                return Ok(w);
            }
            tokio::select! {
                r = self.changed.changed() => r?,
                _ = tokio::time::sleep_until(deadline) => anyhow::bail!("no weights of version {min_version} or later (learner generation {generation}) for fleet {fleet}"),
                _ = self.stop.cancelled() => anyhow::bail!("session ended"),
            }
        }
    }

    async fn execute(&mut self) -> anyhow::Result<v1::EpisodeReport> {
        let a = self.assignment.clone();
        let sc = Arc::clone(&self.scenario);
        if a.fleets.len() != sc.fleets.len() {
            anyhow::bail!(
                "assignment has {} fleets, scenario {}",
                a.fleets.len(),
                sc.fleets.len()
            );
        }
        // Checked before any policy opens a stream: a bad weight refuses the whole episode.
        let scales = progress_scales(&a.fleets)?;
        for fa in a.fleets.iter().filter(|fa| !fa.act_socket.is_empty()) {
            skysep_node::act_wire::check_socket_path(&fa.act_socket)
                .map_err(|e| anyhow::anyhow!("assignment: act_socket: {e}"))?;
        }
        // Every slot goes into the episode's set-up (as a replay or the dashboard builds it
        // again); a private slot's policy is the learner's, reached through `remote`.
        let mut setup = EpisodeSetup::new(Arc::clone(&sc), self.rule).with_progress_scales(scales);
        let mut policies: Vec<Box<dyn Policy>> = Vec::new();
        let mut names = Vec::new();
        let mut versions = Vec::new();
        let mut record = Vec::new();
        let mut private = Vec::new();
        let (mut shared_nets, mut local) = (Vec::new(), Vec::new());
        for fa in &a.fleets {
            let p = fa.policy.clone().unwrap_or_default();
            let spec = PolicySpec::new(
                convert::policy_kind(&p).map_err(|e| anyhow::anyhow!(e))?,
                p.config.clone(),
            );
            spec.resolve_config(&sc)?; // refused before any weights are fetched
            let mode = if fa.sample {
                ActionMode::Sample
            } else {
                ActionMode::Greedy
            };
            let learns = spec.kind.is_learnable();
            record.push(a.train && learns);
            if learns && fa.private_weights {
                // The fleet's weights stay with its learner: it decides every step.
                let open = v1::ActOpen {
                    handle: 0, // set by the group
                    fleet: p.fleet.clone(),
                    episode_id: a.episode_id.clone(),
                    ticket: fa.ticket.clone(),
                    seed: skysep_sim::seed::policy(a.seed, policies.len()),
                    sample: fa.sample,
                    min_version: fa.min_version,
                };
                let (policy, slot) = RemotePolicy::new(open.seed);
                private.push(PrivateFleet {
                    index: policies.len(),
                    learner: (
                        p.fleet.clone(),
                        fa.learner_address.clone(),
                        fa.act_socket.clone(),
                    ),
                    connect: self.connector(&p.fleet, &fa.learner_address, &fa.act_socket),
                    open,
                    slot,
                });
                versions.push(0); // the version the learner pins, from the outcome
                setup = setup.slot(spec, None, mode);
                policies.push(Box::new(policy));
                names.push(p.fleet);
                continue;
            }
            let weights = if learns {
                Some(
                    self.weights_for(&p.fleet, fa.min_version, fa.learner_generation)
                        .await?,
                )
            } else {
                None
            };
            let v = weights.as_ref().map_or(0, |w| w.version);
            setup = setup.slot(spec, weights.clone(), mode);
            let pol = setup.policy(policies.len())?;
            if let Some(w) = &weights {
                shared_nets.push((policies.len(), Arc::clone(w), mode));
            }
            policies.push(pol);
            names.push(p.fleet);
            versions.push(v);
        }
        if !private.is_empty() {
            // The shared learning fleets of a private episode decide in its rollout thread
            // too, their forwards batched across the thread's episodes.
            for (f, w, mode) in shared_nets {
                let seed = skysep_sim::seed::policy(a.seed, f);
                let (policy, slot) = RemotePolicy::new(seed);
                policies[f] = Box::new(policy);
                local.push(LocalFleet {
                    index: f,
                    weights: w,
                    mode,
                    seed,
                    slot,
                });
            }
        }
        let (episode, seed) = (a.episode, a.seed);
        let rec_mask = record.clone();
        let (rec, flights, failure) = if private.is_empty() {
            // The environment is made on the blocking thread too (a dense layout's lookup
            // tables take a while), not on the session's runtime.
            tokio::task::spawn_blocking(move || {
                let mut env = setup.env()?;
                let (rec, flights) = Runner::default().run_recording(
                    &mut env,
                    &mut policies,
                    &rec_mask,
                    episode,
                    seed,
                );
                let failure = policies.iter().find_map(|p| p.failure());
                anyhow::Ok((rec, flights, failure))
            })
            .await??
        } else {
            // A private fleet decides through its learner: the episode joins one of the
            // threads that step many such episodes at once (crate::remote).
            let env = setup.env()?;
            let (reply, outcome) = tokio::sync::oneshot::channel();
            let e = PrivateEpisode {
                episode: Episode::start(env, policies, rec_mask, episode, seed),
                private,
                local,
                reply,
            };
            self.groups
                .submit(e, self.act_groups, &self.stop, &self.stats.act)
                .map_err(|e| anyhow::anyhow!(e))?;
            let o = tokio::select! {
                o = outcome => o.map_err(|_| anyhow::anyhow!("private rollout group stopped"))?,
                _ = self.stop.cancelled() => anyhow::bail!("session ended"),
            };
            for (f, v) in o.versions {
                versions[f] = v;
            }
            (o.record, o.flights, o.failure)
        };
        if let Some(why) = failure {
            anyhow::bail!("episode stopped: {why}");
        }
        // Each learning fleet's half goes to its learner at once, side by side: one learner
        // being retried (restarting) must not hold the other's half back until it is stale.
        let (this, names_ref, flights_ref) = (&*self, &names, &flights);
        let pushes = a
            .fleets
            .iter()
            .enumerate()
            .filter(|(f, _)| record[*f])
            .map(|(f, fa)| {
                let mut chunks =
                    convert::chunks(&names_ref[f], &a.episode_id, versions[f], &flights_ref[f]);
                // The coordinator's ticket for this fleet's part goes with the first chunk.
                if let Some(c) = chunks.first_mut() {
                    c.ticket = fa.ticket.clone();
                }
                async move {
                    let n = this
                        .push(
                            &names_ref[f],
                            &fa.learner_address,
                            fa.learner_generation,
                            chunks,
                        )
                        .await?;
                    anyhow::Ok((f, n))
                }
            });
        let mut committed = vec![0u64; a.fleets.len()];
        for r in futures::future::join_all(pushes).await {
            let (f, n) = r?;
            committed[f] = n;
            self.stats.transitions.fetch_add(n, Ordering::Relaxed);
        }
        Ok(convert::report(
            &rec,
            &a.episode_id,
            &names,
            &versions,
            &committed,
        ))
    }

    /// Pushes one fleet's episode to its learner; returns the transitions it committed. A
    /// learner that is unreachable (restarting, or a connection that broke) is tried again
    /// with backoff until [`PUSH_RETRY_BUDGET`] has passed or weights arrive from a newer
    /// registration of the fleet, holding the slot meanwhile, so a learner restart costs a
    /// wait, not a storm of failed episodes. A refusal (stale, bad input, wrong fleet) is
    /// final: the coordinator re-issues the episode.
    async fn push(
        &self,
        fleet: &str,
        addr: &str,
        generation: u64,
        chunks: Vec<v1::TrajectoryChunk>,
    ) -> anyhow::Result<u64> {
        let n: u64 = chunks
            .iter()
            .map(|c| c.transitions.as_ref().map_or(0, |t| t.actions.len() as u64))
            .sum();
        let deadline = tokio::time::Instant::now() + PUSH_RETRY_BUDGET;
        let mut backoff = Backoff::default();
        let mut attempt = 0u32;
        loop {
            let mut client = self.learner(fleet, addr)?;
            let mut req = tonic::Request::new(tokio_stream::iter(chunks.clone()));
            // Generous: a learner with a full queue holds the stream open (back-pressure).
            req.set_timeout(PUSH_DEADLINE);
            let st = match client.push_episode(req).await {
                Ok(r) => return Ok(r.into_inner().transitions),
                Err(st) => st,
            };
            // A retry of a push whose answer was lost: the learner has the episode.
            if attempt > 0 && st.code() == tonic::Code::AlreadyExists {
                return Ok(n);
            }
            // Weights from a newer registration of this fleet: the learner was replaced (a
            // restart elsewhere, a swap) and this episode's is gone for good.
            let replaced = generation != 0
                && self
                    .cache
                    .lock()
                    .ok()
                    .and_then(|c| c.get(fleet).map(|(g, _)| *g > generation))
                    .unwrap_or(false);
            let delay = backoff.next_delay();
            if !push_retryable(st.code())
                || replaced
                || tokio::time::Instant::now() + delay > deadline
            {
                anyhow::bail!(
                    "learner {fleet} ({addr}): {:?}: {}{}",
                    st.code(),
                    st.message(),
                    if attempt > 0 {
                        format!(" (after {} attempts)", attempt + 1)
                    } else {
                        String::new()
                    }
                );
            }
            tracing::debug!(%fleet, %addr, code = ?st.code(), attempt, "push failed; retrying");
            attempt += 1;
            tokio::select! {
                _ = tokio::time::sleep(delay) => {}
                _ = self.stop.cancelled() => anyhow::bail!("session ended"),
            }
        }
    }

    /// How a private rollout group connects to `fleet`'s learner at `addr` (on its own
    /// runtime, so not through the shared clients).
    fn connector(&self, fleet: &str, addr: &str, socket: &str) -> crate::remote::Connector {
        let (transport, fleet, addr) =
            (self.transport.clone(), fleet.to_string(), addr.to_string());
        let socket = (!socket.is_empty()).then(|| socket.to_string());
        let connection = !self.act_stream_only;
        Arc::new(move || {
            let id = Identity::learner(&fleet);
            let ch = transport
                .channel(&addr, &id)
                .map_err(|e| format!("learner {fleet} ({addr}): {e}"))?;
            Ok(crate::remote::Route {
                grpc: LearnerClient::new(ch)
                    .max_encoding_message_size(skysep_proto::MAX_MESSAGE_BYTES),
                connection: match &transport {
                    Transport::Tls(files) if connection => Some(crate::remote::ActDial {
                        files: Arc::clone(files),
                        addr: addr.clone(),
                        server: id,
                        socket: socket.clone(),
                    }),
                    _ => None,
                },
            })
        })
    }

    fn learner(
        &self,
        fleet: &str,
        addr: &str,
    ) -> anyhow::Result<LearnerClient<tonic::transport::Channel>> {
        let mut m = self.learners.lock().map_err(|_| anyhow::anyhow!("lock"))?;
        let key = (fleet.to_string(), addr.to_string());
        if let Some(c) = m.get(&key) {
            return Ok(c.clone());
        }
        let ch = self.transport.channel(addr, &Identity::learner(fleet))?;
        let c = LearnerClient::new(ch).max_encoding_message_size(skysep_proto::MAX_MESSAGE_BYTES);
        m.insert(key, c.clone());
        Ok(c)
    }
}

#[cfg(test)]
mod tests {
    use super::{act_groups_for, progress_scales, usable, v1};

    #[test]
    fn a_few_slots_get_one_private_rollout_thread_and_many_get_up_to_four() {
        let got: Vec<u32> = [1, 8, 32, 33, 64, 96, 128, 1000]
            .into_iter()
            .map(act_groups_for)
            .collect();
        assert_eq!(got, vec![1, 1, 1, 2, 2, 3, 4, 4]);
    }

    #[test]
    fn progress_scales_outside_their_range_refuse_the_assignment() {
        let fa = |s: f64| v1::FleetAssignment {
            progress_scale: s,
            ..Default::default()
        };
        assert_eq!(
            progress_scales(&[fa(0.0), fa(2.5)]).unwrap(),
            vec![1.0, 2.5]
        );
        for bad in [-0.1, 16.5, f64::NAN, f64::INFINITY] {
            let e = progress_scales(&[fa(1.0), fa(bad)])
                .unwrap_err()
                .to_string();
            assert!(
                e.contains("progress_scale") && e.contains("[0, 16]"),
                "{bad}: {e}"
            );
        }
    }

    #[test]
    fn weights_must_come_from_the_assigned_learner_generation() {
        // A swapped-out learner (generation 1) at version 5 must not play for its successor
        // (generation 2), which restarts at version 0.
        assert!(!usable(1, 5, 2, 0));
        assert!(usable(2, 0, 2, 0));
        // The version floor still holds within a generation.
        assert!(!usable(2, 3, 2, 4));
        assert!(usable(2, 4, 2, 4));
        // Generation 0 in the assignment accepts any learner's weights.
        assert!(usable(7, 3, 0, 3));
        assert!(!usable(7, 2, 0, 3));
    }
}
