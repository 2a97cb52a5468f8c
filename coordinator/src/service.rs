//! The coordinator service: registry of learners and actors, per-episode pairing and
//! assignment, weight relay from learners to actors, episode reports, progress.
//!
//! Episodes are counted when their report arrives. An episode whose actor goes away is
//! counted lost and its index is handed out again under a new id, so a campaign always ends
//! with exactly its target of completed episodes, none of them partial.

use std::collections::{HashMap, HashSet, VecDeque};
use std::io::Write;
use std::path::PathBuf;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use futures::Stream;
use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::registry::Registry;
use skysep_proto::client::{Backoff, channel, request};
use skysep_proto::convert;
use skysep_proto::v1::{self, coordinator_server::Coordinator, learner_client::LearnerClient};
use skysep_sim::Scenario;
use skysep_sim::metrics::{EpisodeRecord, pair_names};
use skysep_sim::policy::Ppoa2cWeights;
use skysep_sim::seed;
use tokio::sync::{broadcast, mpsc, watch};
use tokio_util::sync::CancellationToken;
use tonic::{Request, Response, Status, Streaming};

use crate::experiment::{Experiment, Kind};
use crate::pairing::pair;

/// Training or evaluation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Phase {
    /// Sampled actions, transitions streamed to learners.
    Train,
    /// Greedy actions, reports only.
    Eval,
}

/// A finished episode as the coordinator keeps it (one line of `episodes.jsonl`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Finished {
    /// The id it ran under.
    pub episode_id: String,
    /// Its phase.
    pub phase: Phase,
    /// Company flying each slot.
    pub fleets: Vec<String>,
    /// Policy version each slot flew (0 for fixed policies).
    pub versions: Vec<u64>,
    /// Actor that ran it.
    pub actor: String,
    /// Seconds since the coordinator started.
    pub t_s: f64,
    /// The record.
    pub record: EpisodeRecord,
}

/// Coordinator settings.
#[derive(Debug, Clone)]
pub struct CoordinatorSettings {
    /// The experiment.
    pub experiment: Experiment,
    /// Its scenario.
    pub scenario: Arc<Scenario>,
    /// Directory for `episodes.jsonl` (resumed from when present).
    pub out: Option<PathBuf>,
    /// Drop an actor not heard from for this long.
    pub session_timeout: Duration,
    /// Heartbeat interval to actors.
    pub heartbeat: Duration,
}

#[derive(Debug, Clone, PartialEq, Eq, Hash, EncodeLabelSet)]
struct FleetLabel {
    fleet: String,
}

#[derive(Debug, Clone, Default)]
struct Metrics {
    episodes: Counter,
    lost: Counter,
    actors: Gauge,
    versions: Family<FleetLabel, Gauge>,
}

#[derive(Debug)]
struct LearnerEntry {
    address: String,
    generation: u64,
    registered_ms: u64,
    stop: CancellationToken,
}

#[derive(Debug)]
struct PhaseState {
    target: u64,
    next: u64,
    retry: VecDeque<u64>,
    done: HashSet<u64>,
}

impl PhaseState {
    fn new(target: u64) -> Self {
        Self {
            target,
            next: 0,
            retry: VecDeque::new(),
            done: HashSet::new(),
        }
    }

    fn take(&mut self) -> Option<u64> {
        while let Some(i) = self.retry.pop_front() {
            if !self.done.contains(&i) {
                return Some(i);
            }
        }
        while self.next < self.target {
            let i = self.next;
            self.next += 1;
            if !self.done.contains(&i) {
                return Some(i);
            }
        }
        None
    }

    fn complete(&self) -> bool {
        self.done.len() as u64 >= self.target
    }
}

#[derive(Debug)]
struct Outstanding {
    actor: String,
    phase: Phase,
    index: u64,
    fleets: Vec<String>,
}

#[derive(Debug)]
struct State {
    learners: HashMap<String, LearnerEntry>,
    generations: HashMap<String, u64>,
    weights: HashMap<String, Arc<v1::Weights>>,
    train: PhaseState,
    eval: PhaseState,
    outstanding: HashMap<String, Outstanding>,
    actors: HashMap<String, u32>,
    lost: u64,
    attempts: u64,
    finished: Vec<Finished>,
    /// Evaluation may start: training is done and every learner has published the weights
    /// of all the episodes it committed.
    eval_ready: bool,
    barrier_started: bool,
    /// Lockstep: the version each learner must publish before the next training episode.
    await_version: HashMap<String, u64>,
}

struct Inner {
    settings: CoordinatorSettings,
    scenario_toml: String,
    run_nonce: String,
    started: Instant,
    state: Mutex<State>,
    work: watch::Sender<u64>,
    weights_tx: broadcast::Sender<Arc<v1::Weights>>,
    metrics: Metrics,
    shutdown: CancellationToken,
    log: Mutex<Option<std::fs::File>>,
}

/// The coordinator; clones share one state.
#[derive(Clone)]
pub struct CoordinatorService {
    inner: Arc<Inner>,
}

fn unix_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

fn lock_err<T>(_: T) -> Status {
    Status::internal("coordinator state lock poisoned")
}

impl CoordinatorService {
    /// A coordinator for `settings`; resumes finished episodes from `out/episodes.jsonl`.
    pub fn new(
        settings: CoordinatorSettings,
        registry: &mut Registry,
        shutdown: CancellationToken,
    ) -> std::io::Result<Self> {
        let e = &settings.experiment;
        let mut st = State {
            learners: HashMap::new(),
            generations: HashMap::new(),
            weights: HashMap::new(),
            train: PhaseState::new(e.episodes),
            eval: PhaseState::new(e.eval_episodes),
            outstanding: HashMap::new(),
            actors: HashMap::new(),
            lost: 0,
            attempts: 0,
            finished: Vec::new(),
            eval_ready: false,
            barrier_started: false,
            await_version: HashMap::new(),
        };
        let mut log = None;
        if let Some(dir) = &settings.out {
            std::fs::create_dir_all(dir)?;
            let path = dir.join("episodes.jsonl");
            if let Ok(text) = std::fs::read_to_string(&path) {
                for (n, line) in text.lines().enumerate() {
                    match serde_json::from_str::<Finished>(line) {
                        Ok(f) => {
                            let ph = match f.phase {
                                Phase::Train => &mut st.train,
                                Phase::Eval => &mut st.eval,
                            };
                            if ph.done.insert(f.record.episode) {
                                st.finished.push(f);
                            }
                        }
                        Err(err) => {
                            tracing::warn!(line = n + 1, %err, "episodes.jsonl: skipping a bad line")
                        }
                    }
                }
                if !st.finished.is_empty() {
                    tracing::info!(episodes = st.finished.len(), "resumed finished episodes");
                }
            }
            log = Some(
                std::fs::OpenOptions::new()
                    .create(true)
                    .append(true)
                    .open(path)?,
            );
        }
        let metrics = Metrics::default();
        let sub = registry.sub_registry_with_prefix("skysep_coordinator");
        sub.register(
            "episodes_done",
            "Episodes reported complete",
            metrics.episodes.clone(),
        );
        sub.register(
            "episodes_lost",
            "Episodes lost with their actor",
            metrics.lost.clone(),
        );
        sub.register(
            "connected_actors",
            "Actor sessions open",
            metrics.actors.clone(),
        );
        sub.register(
            "weights_version",
            "Latest weights version per fleet",
            metrics.versions.clone(),
        );
        metrics.episodes.inc_by(st.finished.len() as u64);
        let (work, _) = watch::channel(0);
        let (weights_tx, _) = broadcast::channel(64);
        let scenario_toml = settings.scenario.to_toml();
        Ok(Self {
            inner: Arc::new(Inner {
                settings,
                scenario_toml,
                run_nonce: format!("{:x}", unix_ms()),
                started: Instant::now(),
                state: Mutex::new(st),
                work,
                weights_tx,
                metrics,
                shutdown,
                log: Mutex::new(log),
            }),
        })
    }

    /// Every finished episode so far, in order of arrival.
    pub fn finished(&self) -> Vec<Finished> {
        self.inner
            .state
            .lock()
            .map(|s| s.finished.clone())
            .unwrap_or_default()
    }

    /// How many episodes have finished (without copying their records).
    pub fn finished_len(&self) -> usize {
        self.inner
            .state
            .lock()
            .map(|s| s.finished.len())
            .unwrap_or(0)
    }

    /// True once every training and evaluation episode has been reported.
    pub fn is_finished(&self) -> bool {
        self.inner
            .state
            .lock()
            .map(|s| s.train.complete() && s.eval.complete())
            .unwrap_or(false)
    }

    /// Resolves when the campaign is finished (or shutdown fires).
    pub async fn wait_finished(&self) {
        let mut rx = self.inner.work.subscribe();
        while !self.is_finished() {
            tokio::select! {
                r = rx.changed() => if r.is_err() { return },
                _ = self.inner.shutdown.cancelled() => return,
            }
        }
    }

    fn bump(&self) {
        self.inner.work.send_modify(|v| *v += 1);
    }

    fn status(&self) -> Result<v1::CoordinatorStatus, Status> {
        let s = self.inner.state.lock().map_err(lock_err)?;
        let e = &self.inner.settings.experiment;
        let mut learners: Vec<v1::LearnerEntry> = s
            .learners
            .iter()
            .map(|(f, l)| v1::LearnerEntry {
                fleet: f.clone(),
                address: l.address.clone(),
                generation: l.generation,
                weights_version: s.weights.get(f).map_or(0, |w| w.version),
                registered_unix_ms: l.registered_ms,
            })
            .collect();
        learners.sort_by(|a, b| a.fleet.cmp(&b.fleet));
        Ok(v1::CoordinatorStatus {
            episodes_done: (s.train.done.len() + s.eval.done.len()) as u64,
            episodes_target: e.episodes + e.eval_episodes,
            episodes_lost: s.lost,
            actors: s.actors.len() as u32,
            learners,
            finished: s.train.complete() && s.eval.complete(),
            fleets: e
                .fleets
                .iter()
                .map(|c| v1::FleetPolicy {
                    fleet: c.name.clone(),
                    kind: c.policy.as_str().into(),
                    config: c.config.clone(),
                })
                .collect(),
        })
    }

    /// The next assignment for `actor`, if any episode can run now.
    fn take_assignment(&self, actor: &str) -> Option<v1::Assignment> {
        let inner = &self.inner;
        let e = &inner.settings.experiment;
        let mut s = inner.state.lock().ok()?;
        if e.lockstep && !s.train.complete() {
            let waiting = !s.outstanding.is_empty()
                || s.await_version
                    .iter()
                    .any(|(f, v)| s.weights.get(f).is_none_or(|w| w.version < *v));
            if waiting {
                return None;
            }
        }
        let (phase, index) = if let Some(i) = s.train.take() {
            (Phase::Train, i)
        } else if s.train.complete() {
            if !s.eval_ready {
                if !s.barrier_started {
                    s.barrier_started = true;
                    tokio::spawn(self.clone().await_learners());
                }
                return None;
            }
            (Phase::Eval, s.eval.take()?)
        } else {
            return None;
        };
        let seed = match phase {
            Phase::Train => seed::train_episode(e.seed, index),
            Phase::Eval => seed::eval_episode(e.seed, index),
        };
        let slots = inner.settings.scenario.fleets.len();
        let who = pair(e.pairing, e.fleets.len(), slots, index, seed);
        let mut fleets = Vec::with_capacity(slots);
        for (slot, &c) in who.iter().enumerate() {
            let co = &e.fleets[c];
            let (address, min_version, learner_generation) = if co.policy == Kind::Ppoa2c {
                match (s.learners.get(&co.name), s.weights.get(&co.name)) {
                    (Some(l), Some(w)) => (l.address.clone(), w.version, l.generation),
                    _ => {
                        // Not ready: put the episode back and wait for a learner.
                        let ph = match phase {
                            Phase::Train => &mut s.train,
                            Phase::Eval => &mut s.eval,
                        };
                        ph.retry.push_front(index);
                        return None;
                    }
                }
            } else {
                (String::new(), 0, 0)
            };
            fleets.push(v1::FleetAssignment {
                slot: slot as u32,
                policy: Some(v1::FleetPolicy {
                    fleet: co.name.clone(),
                    kind: co.policy.as_str().into(),
                    config: co.config.clone(),
                }),
                learner_address: address,
                sample: phase == Phase::Train,
                min_version,
                learner_generation,
            });
        }
        s.attempts += 1;
        let id = format!(
            "{}-{}-{index}-{}",
            inner.run_nonce,
            match phase {
                Phase::Train => "train",
                Phase::Eval => "eval",
            },
            s.attempts
        );
        s.outstanding.insert(
            id.clone(),
            Outstanding {
                actor: actor.to_string(),
                phase,
                index,
                fleets: fleets
                    .iter()
                    .map(|f| f.policy.as_ref().map_or(String::new(), |p| p.fleet.clone()))
                    .collect(),
            },
        );
        Some(v1::Assignment {
            episode_id: id,
            seed,
            episode: index,
            fleets,
            train: phase == Phase::Train,
        })
    }

    /// Waits until every learning fleet's learner has trained on all it committed and its
    /// final weights are cached, then opens evaluation.
    async fn await_learners(self) {
        let learned: Vec<String> = self
            .inner
            .settings
            .experiment
            .fleets
            .iter()
            .filter(|c| c.policy == Kind::Ppoa2c)
            .map(|c| c.name.clone())
            .collect();
        loop {
            let mut ready = true;
            for fleet in &learned {
                let (addr, cached) = match self.inner.state.lock() {
                    Ok(s) => (
                        s.learners.get(fleet).map(|l| l.address.clone()),
                        s.weights.get(fleet).map(|w| w.version),
                    ),
                    Err(_) => return,
                };
                let Some(addr) = addr else {
                    ready = false;
                    break;
                };
                let info = match channel(&addr) {
                    Ok(ch) => {
                        LearnerClient::new(ch)
                            .info(request(v1::InfoRequest {}))
                            .await
                    }
                    Err(e) => Err(Status::unavailable(e.to_string())),
                };
                match info {
                    Ok(i) if i.get_ref().queued == 0 && cached == Some(i.get_ref().version) => {}
                    _ => {
                        ready = false;
                        break;
                    }
                }
            }
            if ready {
                if let Ok(mut s) = self.inner.state.lock() {
                    s.eval_ready = true;
                }
                tracing::info!("training done; every learner is up to date; evaluating");
                self.bump();
                return;
            }
            tokio::select! {
                _ = tokio::time::sleep(Duration::from_millis(100)) => {}
                _ = self.inner.shutdown.cancelled() => return,
            }
        }
    }

    /// Puts the episodes back in the queue (their actor is gone or failed them).
    fn lose(&self, ids: impl IntoIterator<Item = String>) {
        let Ok(mut s) = self.inner.state.lock() else {
            return;
        };
        let mut n = 0;
        for id in ids {
            if let Some(o) = s.outstanding.remove(&id) {
                match o.phase {
                    Phase::Train => s.train.retry.push_back(o.index),
                    Phase::Eval => s.eval.retry.push_back(o.index),
                }
                n += 1;
            }
        }
        s.lost += n;
        drop(s);
        if n > 0 {
            self.inner.metrics.lost.inc_by(n);
            self.bump();
        }
    }

    /// Records a report; `Err` means the report is malformed.
    fn complete(&self, actor: &str, r: &v1::EpisodeReport) -> Result<bool, Status> {
        let sc = &self.inner.settings.scenario;
        let rec = convert::record(
            r,
            sc.fleets.len(),
            pair_names(sc).len(),
            sc.bottlenecks.len(),
        )
        .map_err(|e| Status::invalid_argument(e.to_string()))?;
        let mut s = self.inner.state.lock().map_err(lock_err)?;
        let Some(o) = s.outstanding.get(&r.episode_id) else {
            tracing::warn!(episode = %r.episode_id, %actor, "report for an episode not outstanding; ignored");
            return Ok(false);
        };
        if o.actor != actor || o.index != r.episode {
            return Err(Status::invalid_argument(format!(
                "report for episode {} does not match its assignment",
                r.episode_id
            )));
        }
        let Some(o) = s.outstanding.remove(&r.episode_id) else {
            return Ok(false);
        };
        let ph = match o.phase {
            Phase::Train => &mut s.train,
            Phase::Eval => &mut s.eval,
        };
        if !ph.done.insert(o.index) {
            return Ok(false);
        }
        if self.inner.settings.experiment.lockstep && o.phase == Phase::Train {
            for fr in &r.fleets {
                if self
                    .inner
                    .settings
                    .experiment
                    .fleets
                    .iter()
                    .any(|c| c.name == fr.fleet && c.policy == Kind::Ppoa2c)
                {
                    s.await_version
                        .insert(fr.fleet.clone(), fr.policy_version + 1);
                }
            }
        }
        let f = Finished {
            episode_id: r.episode_id.clone(),
            phase: o.phase,
            fleets: o.fleets,
            versions: r.fleets.iter().map(|f| f.policy_version).collect(),
            actor: actor.to_string(),
            t_s: self.inner.started.elapsed().as_secs_f64(),
            record: rec,
        };
        if let Ok(mut log) = self.inner.log.lock()
            && let Some(file) = log.as_mut()
            && let Ok(line) = serde_json::to_string(&f)
        {
            let _ = writeln!(file, "{line}");
        }
        s.finished.push(f);
        let n = s.train.done.len() + s.eval.done.len();
        let total = s.train.target + s.eval.target;
        drop(s);
        if n % 100 == 0 || n as u64 == total {
            tracing::info!(done = n, total, "episodes");
        }
        self.inner.metrics.episodes.inc();
        self.bump();
        Ok(true)
    }

    /// Registers (or refreshes, or swaps) fleet `fleet`'s learner at `address`.
    async fn register(
        &self,
        fleet: &str,
        address: &str,
    ) -> Result<v1::RegisterLearnerResponse, Status> {
        let e = &self.inner.settings.experiment;
        let Some(co) = e.fleets.iter().find(|c| c.name == fleet) else {
            let known: Vec<&str> = e.fleets.iter().map(|c| c.name.as_str()).collect();
            return Err(Status::not_found(format!(
                "unknown fleet `{fleet}` (this experiment has: {})",
                known.join(", ")
            )));
        };
        if co.policy != Kind::Ppoa2c {
            return Err(Status::failed_precondition(format!(
                "fleet `{fleet}` flies the fixed {} policy and takes no learner",
                co.policy.as_str()
            )));
        }
        if !(address.starts_with("http://") || address.starts_with("https://")) {
            return Err(Status::invalid_argument(format!(
                "address `{address}`: expected http://host:port"
            )));
        }
        {
            let s = self.inner.state.lock().map_err(lock_err)?;
            if let Some(l) = s.learners.get(fleet)
                && l.address == address
            {
                return Ok(v1::RegisterLearnerResponse {
                    generation: l.generation,
                    info: None,
                });
            }
        }
        // A new learner: check that it is who it says before routing episodes to it.
        let ch = channel(address)
            .map_err(|e| Status::invalid_argument(format!("address `{address}`: {e}")))?;
        let info = LearnerClient::new(ch)
            .info(request(v1::InfoRequest {}))
            .await
            .map_err(|e| {
                Status::unavailable(format!(
                    "learner at {address} did not answer Info: {}",
                    e.message()
                ))
            })?
            .into_inner();
        if info.fleet != fleet {
            return Err(Status::failed_precondition(format!(
                "learner at {address} trains fleet `{}`, not `{fleet}`",
                info.fleet
            )));
        }
        if info.features != skysep_proto::FEATURES {
            return Err(Status::failed_precondition(format!(
                "learner at {address} uses {} features; this coordinator {}",
                info.features,
                skysep_proto::FEATURES
            )));
        }
        let stop = CancellationToken::new();
        let generation = {
            let mut s = self.inner.state.lock().map_err(lock_err)?;
            let g = s.generations.entry(fleet.to_string()).or_insert(0);
            *g += 1;
            let g = *g;
            if let Some(old) = s.learners.insert(
                fleet.to_string(),
                LearnerEntry {
                    address: address.to_string(),
                    generation: g,
                    registered_ms: unix_ms(),
                    stop: stop.clone(),
                },
            ) {
                old.stop.cancel();
            }
            // New assignments wait for the new learner's weights.
            s.weights.remove(fleet);
            s.await_version.remove(fleet);
            g
        };
        tracing::info!(%fleet, %address, generation, version = info.version, "learner registered");
        tokio::spawn(
            self.clone()
                .follow(fleet.to_string(), address.to_string(), generation, stop),
        );
        self.bump();
        Ok(v1::RegisterLearnerResponse {
            generation,
            info: Some(info),
        })
    }

    /// Follows a learner's weights while it is `fleet`'s current learner.
    async fn follow(
        self,
        fleet: String,
        address: String,
        generation: u64,
        stop: CancellationToken,
    ) {
        let mut backoff = Backoff::default();
        let token = self.inner.shutdown.child_token();
        loop {
            let r: Result<(), Status> = async {
                let ch = channel(&address).map_err(|e| Status::unavailable(e.to_string()))?;
                let mut s = LearnerClient::new(ch)
                    .watch_weights(v1::WatchWeightsRequest {})
                    .await?
                    .into_inner();
                backoff.reset();
                while let Some(w) = s.message().await? {
                    if w.fleet != fleet {
                        return Err(Status::failed_precondition("weights of another fleet"));
                    }
                    if let Err(e) = Ppoa2cWeights::from_safetensors(&w.safetensors) {
                        tracing::warn!(%fleet, error = %e, "learner sent unreadable weights; ignored");
                        continue;
                    }
                    let w = Arc::new(v1::Weights {
                        learner_generation: generation,
                        ..w
                    });
                    {
                        let Ok(mut st) = self.inner.state.lock() else { break };
                        if st.learners.get(&fleet).map(|l| l.generation) != Some(generation) {
                            return Ok(());
                        }
                        st.weights.insert(fleet.clone(), Arc::clone(&w));
                        // Broadcast inside the same critical section as the generation check:
                        // a swapped-out learner's last weights then can't reach actors after
                        // its successor's (the actor keeps the last weights it is sent).
                        let _ = self.inner.weights_tx.send(Arc::clone(&w));
                    }
                    self.inner
                        .metrics
                        .versions
                        .get_or_create(&FleetLabel { fleet: fleet.clone() })
                        .set(w.version as i64);
                    self.bump();
                }
                Ok(())
            }
            .await;
            if let Err(e) = r {
                tracing::debug!(%fleet, error = %e, "weights stream ended");
            }
            let delay = backoff.next_delay();
            tokio::select! {
                _ = tokio::time::sleep(delay) => {}
                _ = stop.cancelled() => return,
                _ = token.cancelled() => return,
            }
        }
    }

    async fn session(
        self,
        hello: v1::ActorHello,
        mut inbound: Streaming<v1::ActorMessage>,
        tx: mpsc::Sender<Result<v1::CoordinatorMessage, Status>>,
    ) {
        use v1::actor_message::Msg as In;
        use v1::coordinator_message::Msg as Out;
        let inner = Arc::clone(&self.inner);
        let actor = hello.actor_id.clone();
        let slots = hello.slots.clamp(1, 256) as usize;
        let send = |m: Out| {
            let tx = tx.clone();
            async move {
                tx.send(Ok(v1::CoordinatorMessage { msg: Some(m) }))
                    .await
                    .is_ok()
            }
        };
        if let Ok(mut s) = inner.state.lock() {
            s.actors.insert(actor.clone(), slots as u32);
            inner.metrics.actors.set(s.actors.len() as i64);
        }
        tracing::info!(%actor, slots, "actor connected");
        let mut weights_rx = inner.weights_tx.subscribe();
        let cached: Vec<Arc<v1::Weights>> = inner
            .state
            .lock()
            .map(|s| s.weights.values().cloned().collect())
            .unwrap_or_default();
        let mut ok = send(Out::Start(v1::SessionStart {
            scenario_toml: inner.scenario_toml.clone(),
            session_timeout_ms: inner.settings.session_timeout.as_millis() as u64,
            rule_params_toml: String::new(),
        }))
        .await;
        for w in cached {
            ok = ok && send(Out::Weights((*w).clone())).await;
        }
        let mut running: HashSet<String> = HashSet::new();
        let mut work = inner.work.subscribe();
        let mut hb = tokio::time::interval(inner.settings.heartbeat);
        let mut last_heard = Instant::now();
        let mut told_finished = false;
        while ok {
            while running.len() < slots {
                match self.take_assignment(&actor) {
                    Some(a) => {
                        running.insert(a.episode_id.clone());
                        if !send(Out::Assignment(a)).await {
                            ok = false;
                            break;
                        }
                    }
                    None => break,
                }
            }
            if !ok {
                break;
            }
            if self.is_finished() && running.is_empty() && !told_finished {
                told_finished = send(Out::Finished(v1::Finished {})).await;
            }
            tokio::select! {
                m = inbound.message() => match m {
                    Ok(Some(v1::ActorMessage { msg: Some(m) })) => {
                        last_heard = Instant::now();
                        match m {
                            In::Hello(_) | In::Heartbeat(_) => {}
                            In::Report(r) => match self.complete(&actor, &r) {
                                Ok(_) => { running.remove(&r.episode_id); }
                                Err(st) => {
                                    tracing::warn!(%actor, error = %st.message(), "bad report; closing session");
                                    let _ = tx.send(Err(st)).await;
                                    break;
                                }
                            },
                            In::Failed(f) => {
                                tracing::warn!(%actor, episode = %f.episode_id, reason = %f.reason, "episode failed");
                                running.remove(&f.episode_id);
                                self.lose([f.episode_id]);
                            }
                        }
                    }
                    Ok(Some(_)) => {
                        let _ = tx.send(Err(Status::invalid_argument("empty actor message"))).await;
                        break;
                    }
                    Ok(None) | Err(_) => break,
                },
                w = weights_rx.recv() => match w {
                    Ok(w) => ok = send(Out::Weights((*w).clone())).await,
                    Err(broadcast::error::RecvError::Lagged(_)) => {
                        let cached: Vec<Arc<v1::Weights>> = inner.state.lock().map(|s| s.weights.values().cloned().collect()).unwrap_or_default();
                        for w in cached { ok = ok && send(Out::Weights((*w).clone())).await; }
                    }
                    Err(broadcast::error::RecvError::Closed) => break,
                },
                r = work.changed() => if r.is_err() { break },
                _ = hb.tick() => {
                    if last_heard.elapsed() > inner.settings.session_timeout {
                        tracing::warn!(%actor, "actor silent past the session timeout; dropping it");
                        break;
                    }
                    ok = send(Out::Heartbeat(v1::Heartbeat { unix_ms: unix_ms() })).await;
                }
                _ = inner.shutdown.cancelled() => break,
            }
        }
        if !running.is_empty() {
            tracing::warn!(%actor, episodes = running.len(), "actor left with episodes running; they are lost and re-run");
        }
        self.lose(running);
        if let Ok(mut s) = inner.state.lock() {
            s.actors.remove(&actor);
            inner.metrics.actors.set(s.actors.len() as i64);
        }
        tracing::info!(%actor, "actor disconnected");
    }
}

type SessionStream = Pin<Box<dyn Stream<Item = Result<v1::CoordinatorMessage, Status>> + Send>>;

#[tonic::async_trait]
impl Coordinator for CoordinatorService {
    async fn register_learner(
        &self,
        req: Request<v1::RegisterLearnerRequest>,
    ) -> Result<Response<v1::RegisterLearnerResponse>, Status> {
        let r = req.into_inner();
        self.register(&r.fleet, &r.address).await.map(Response::new)
    }

    type ActorSessionStream = SessionStream;

    async fn actor_session(
        &self,
        req: Request<Streaming<v1::ActorMessage>>,
    ) -> Result<Response<SessionStream>, Status> {
        let mut inbound = req.into_inner();
        let first = tokio::time::timeout(self.inner.settings.session_timeout, inbound.message())
            .await
            .map_err(|_| Status::deadline_exceeded("no hello within the session timeout"))??;
        let hello = match first {
            Some(v1::ActorMessage {
                msg: Some(v1::actor_message::Msg::Hello(h)),
            }) => h,
            _ => {
                return Err(Status::invalid_argument(
                    "the first message of a session must be hello",
                ));
            }
        };
        if hello.actor_id.is_empty() || hello.actor_id.len() > 128 {
            return Err(Status::invalid_argument(
                "hello.actor_id: 1 to 128 bytes required",
            ));
        }
        if self
            .inner
            .state
            .lock()
            .map_err(lock_err)?
            .actors
            .contains_key(&hello.actor_id)
        {
            return Err(Status::already_exists(format!(
                "actor `{}` already has a session",
                hello.actor_id
            )));
        }
        let (tx, rx) = mpsc::channel(64);
        tokio::spawn(self.clone().session(hello, inbound, tx));
        Ok(Response::new(Box::pin(
            tokio_stream::wrappers::ReceiverStream::new(rx),
        )))
    }

    async fn status(
        &self,
        _req: Request<v1::StatusRequest>,
    ) -> Result<Response<v1::CoordinatorStatus>, Status> {
        self.status().map(Response::new)
    }
}
