//! A private fleet's policy as an actor sees it (docs/privacy.md): the actor holds no
//! weights, and every decision comes from the fleet's learner over its `Act` stream.
//!
//! The rollout is vectorised, as SEED RL's actors are: a [`Group`] is one thread that
//! advances many episodes in step. Each cycle it gathers the observations of every episode's
//! private aircraft into one request per learner, waits for the answers (all learners at
//! once), then steps every episode with them. One request per cycle, not per episode; each
//! group has its own single-threaded runtime and connections, so a round trip is written,
//! read and decoded on the group's thread without waking another. An actor runs a few
//! groups per set of private learners, so that one
//! simulates while another waits for its decisions (docs/privacy.md#speed).
//!
//! Groups are keyed by the private learners their episodes need: a slow learner holds up
//! only episodes that wait for it anyway. Every round trip has a deadline; a broken stream
//! or a refusal fails the episodes it concerns (the coordinator re-issues them), and the
//! group goes on with the others.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use skysep_proto::convert::{LOGP_RANGE, VALUE_RANGE};
use skysep_proto::v1::{self, learner_client::LearnerClient};
use skysep_sim::metrics::EpisodeRecord;
use skysep_sim::model::{ACTIONS, FEATURES};
use skysep_sim::policy::ppoa2c::Workspace;
use skysep_sim::policy::{ActionMode, Policy, Ppoa2cWeights, Sampler};
use skysep_sim::rollout::Episode;
use skysep_sim::trajectory::Transitions;
use skysep_sim::{Action, Env};
use tokio::sync::{mpsc, oneshot};
use tokio_util::sync::CancellationToken;
use tonic::transport::Channel;

/// Deadline of one `Act` round trip (open or step).
pub const ACT_STEP_DEADLINE: Duration = Duration::from_secs(10);

/// How long a group with no episodes waits for one before its thread ends.
const GROUP_IDLE: Duration = Duration::from_secs(10);

/// Round trips an actor made, for `skysep bench service` and the metrics.
#[derive(Debug, Default)]
pub struct ActCounters {
    /// Decisions received.
    pub steps: AtomicU64,
    /// Their round trips, summed (ns).
    pub rtt_ns: AtomicU64,
    /// Rows of the learner's forwards they were batched into, summed.
    pub batch_rows: AtomicU64,
    /// Requests sent (each with one cycle's steps of a group's episodes).
    pub requests: AtomicU64,
}

/// A private learner: its fleet and address.
pub type LearnerKey = (String, String);

/// Makes a client of one private learner on the calling thread's runtime: each group
/// owns its connection, so a round trip runs on the group's thread alone (no hand-off to
/// the process's runtime and back).
pub type Connector = Arc<dyn Fn() -> Result<LearnerClient<Channel>, String> + Send + Sync>;

/// What a group and one episode's [`RemotePolicy`] share: the decision fetched for the
/// episode's next step, or why there is none.
#[derive(Debug, Default)]
pub struct DecisionSlot {
    /// The decision for step `step`, when the group has fetched it.
    decision: Option<v1::ActDecision>,
    /// Why the learner gave none (a refusal, a broken stream).
    failure: Option<String>,
    /// The episode's next step number.
    step: u32,
}

/// One private fleet of an episode handed to a group.
pub struct PrivateFleet {
    /// The fleet's index in the scenario.
    pub index: usize,
    /// Its learner.
    pub learner: LearnerKey,
    /// How to connect to that learner.
    pub connect: Connector,
    /// The episode's open (its handle is the group's to set).
    pub open: v1::ActOpen,
    /// Shared with the fleet's [`RemotePolicy`] in the episode.
    pub slot: Arc<Mutex<DecisionSlot>>,
}

/// A shared learning fleet of a private episode: the group runs its network, batched across
/// the group's episodes, each with its own sampling generator (seeded as local inference is,
/// so the actions are the same).
pub struct LocalFleet {
    /// The fleet's index in the scenario.
    pub index: usize,
    /// Its weights.
    pub weights: Arc<Ppoa2cWeights>,
    /// Sampled or greedy.
    pub mode: ActionMode,
    /// Its policy seed (`skysep_sim::seed::policy(episode seed, index)`).
    pub seed: u64,
    /// Shared with the fleet's [`RemotePolicy`] in the episode.
    pub slot: Arc<Mutex<DecisionSlot>>,
}

/// An episode ready to run in a group: reset, with a [`RemotePolicy`] for each private fleet
/// and each shared learning fleet.
pub struct PrivateEpisode {
    /// The episode, not yet stepped.
    pub episode: Episode,
    /// Its private fleets.
    pub private: Vec<PrivateFleet>,
    /// Its shared learning fleets.
    pub local: Vec<LocalFleet>,
    /// Where its outcome goes.
    pub reply: oneshot::Sender<Outcome>,
}

/// How a private episode ended.
pub struct Outcome {
    /// Its record.
    pub record: EpisodeRecord,
    /// Each fleet's recorded flights.
    pub flights: Vec<Transitions>,
    /// Why it stopped early (then it is to be discarded).
    pub failure: Option<String>,
    /// The version each private fleet's learner pinned, by fleet index.
    pub versions: Vec<(usize, u64)>,
}

/// A private fleet's policy inside one episode: it acts on the decision its group fetched.
pub struct RemotePolicy {
    slot: Arc<Mutex<DecisionSlot>>,
    /// The sampling seed the episode is opened with (the runner must reset to it).
    seed: u64,
    logp: Vec<f32>,
    values: Vec<f32>,
    failure: Option<String>,
}

impl RemotePolicy {
    /// The policy of an episode opened with sampling seed `seed`, and the slot its group fills.
    pub fn new(seed: u64) -> (Self, Arc<Mutex<DecisionSlot>>) {
        let slot = Arc::new(Mutex::new(DecisionSlot::default()));
        let p = Self {
            slot: Arc::clone(&slot),
            seed,
            logp: Vec::new(),
            values: Vec::new(),
            failure: None,
        };
        (p, slot)
    }

    /// The decision for this step, checked.
    fn take(&mut self, rows: usize) -> Result<v1::ActDecision, String> {
        let mut s = self.slot.lock().map_err(|_| "decision slot poisoned")?;
        if let Some(e) = s.failure.take() {
            return Err(format!("Act step {}: {e}", s.step));
        }
        let d = s
            .decision
            .take()
            .ok_or_else(|| format!("Act step {}: the learner sent no decision", s.step))?;
        check_decision(&d, s.step, rows).map_err(|e| format!("Act step {}: {e}", s.step))?;
        s.step += 1;
        Ok(d)
    }
}

/// What the actor requires of a decision before acting on it (the learner is another
/// company's process: its answer is input like any other).
fn check_decision(d: &v1::ActDecision, step: u32, rows: usize) -> Result<(), String> {
    if d.step != step {
        return Err(format!("decision for step {}, expected {step}", d.step));
    }
    if d.actions.len() != rows || d.logp.len() != rows || d.value.len() != rows {
        return Err(format!(
            "decision has {}/{}/{} actions/logp/value for {rows} aircraft",
            d.actions.len(),
            d.logp.len(),
            d.value.len()
        ));
    }
    if let Some(i) = d.actions.iter().position(|&a| a > 2) {
        return Err(format!("decision.actions[{i}] = {}", d.actions[i]));
    }
    for (name, v, (lo, hi)) in [
        ("logp", &d.logp, LOGP_RANGE),
        ("value", &d.value, VALUE_RANGE),
    ] {
        if let Some(i) = v.iter().position(|x| !(lo..=hi).contains(x)) {
            return Err(format!(
                "decision.{name}[{i}] = {} is outside [{lo}, {hi}]",
                v[i]
            ));
        }
    }
    Ok(())
}

impl Policy for RemotePolicy {
    fn name(&self) -> &str {
        "ppoa2c"
    }

    fn reset(&mut self, seed: u64) {
        // The learner samples with the seed of the open; the runner's must be the same.
        if seed != self.seed && self.failure.is_none() {
            self.failure = Some(format!(
                "policy seed {seed} differs from the Act stream's {}",
                self.seed
            ));
        }
    }

    fn act(&mut self, _env: &Env, ids: &[usize], out: &mut [Action]) {
        self.logp.clear();
        self.values.clear();
        out.iter_mut().for_each(|o| *o = Action::Hold);
        if self.failure.is_some() || ids.is_empty() {
            // No aircraft: no decision was asked for (local inference draws nothing either).
            self.logp.resize(ids.len(), 0.0);
            self.values.resize(ids.len(), 0.0);
            return;
        }
        match self.take(ids.len()) {
            Ok(d) => {
                for (o, &a) in out.iter_mut().zip(&d.actions) {
                    *o = Action::ALL[a as usize];
                }
                self.logp = d.logp;
                self.values = d.value;
            }
            Err(e) => {
                self.failure = Some(e);
                self.logp.resize(ids.len(), 0.0);
                self.values.resize(ids.len(), 0.0);
            }
        }
    }

    fn learning_outputs(&self) -> Option<(&[f32], &[f32])> {
        Some((&self.logp, &self.values))
    }

    fn failure(&self) -> Option<String> {
        self.failure.clone()
    }
}

/// The observations of `ids` (one fleet's aircraft alive now) as one `Act` step.
fn observe(env: &Env, ids: &[usize], handle: u32, step: u32) -> v1::ActStep {
    let mut own = Vec::with_capacity(ids.len() * FEATURES);
    let mut counts = Vec::with_capacity(ids.len());
    let mut intruders = Vec::new();
    for &i in ids {
        own.extend_from_slice(env.ownship_features(i));
        let n = env.intruder_count(i);
        counts.push(n as u32);
        intruders.extend(env.intruder_features(i)[..n].iter().flatten());
    }
    v1::ActStep {
        handle,
        step,
        features: FEATURES as u32,
        own,
        intruder_counts: counts,
        intruders,
        aircraft: ids.iter().map(|&i| i as u32).collect(),
    }
}

/// An open `Act` stream: one response per request, in order.
struct Stream {
    tx: mpsc::Sender<v1::ActRequest>,
    rx: tonic::Streaming<v1::ActResponse>,
}

impl Stream {
    async fn open(mut client: LearnerClient<Channel>) -> Result<Self, String> {
        let (tx, out) = mpsc::channel(4);
        let call = client.act(tokio_stream::wrappers::ReceiverStream::new(out));
        match tokio::time::timeout(ACT_STEP_DEADLINE, call).await {
            Ok(Ok(r)) => Ok(Self {
                tx,
                rx: r.into_inner(),
            }),
            Ok(Err(st)) => Err(format!("{:?}: {}", st.code(), st.message())),
            Err(_) => Err(format!(
                "Act: no answer from the learner in {} s",
                ACT_STEP_DEADLINE.as_secs()
            )),
        }
    }

    async fn round_trip(&mut self, req: v1::ActRequest) -> Result<v1::ActResponse, String> {
        self.tx
            .send(req)
            .await
            .map_err(|_| "Act stream closed".to_string())?;
        match tokio::time::timeout(ACT_STEP_DEADLINE, self.rx.message()).await {
            Ok(Ok(Some(r))) => Ok(r),
            Ok(Ok(None)) => Err("the learner ended the Act stream".into()),
            Ok(Err(st)) => Err(format!("{:?}: {}", st.code(), st.message())),
            Err(_) => Err(format!("no decision in {} s", ACT_STEP_DEADLINE.as_secs())),
        }
    }
}

/// One learner's side of a group: its stream and the group's episodes' handles on it.
struct Link {
    connect: Connector,
    /// Made on the group's runtime at the first open.
    client: Option<LearnerClient<Channel>>,
    stream: Option<Stream>,
    next_handle: u32,
    /// Handles of episodes ended since the last request.
    closing: Vec<u32>,
}

/// A private fleet of a running episode.
struct Seat {
    index: usize,
    link: usize,
    handle: u32,
    open: Option<v1::ActOpen>,
    version: Option<u64>,
    slot: Arc<Mutex<DecisionSlot>>,
}

/// A shared learning fleet of a running episode.
struct LocalSeat {
    index: usize,
    weights: Arc<Ppoa2cWeights>,
    sampler: Sampler,
    slot: Arc<Mutex<DecisionSlot>>,
}

/// An episode a group is running.
struct Running {
    episode: Episode,
    seats: Vec<Seat>,
    locals: Vec<LocalSeat>,
    reply: oneshot::Sender<Outcome>,
}

/// Fails a seat's next step with `why` (the policy stops its episode).
fn fail_seat(seat: &Seat, why: &str) {
    if let Ok(mut s) = seat.slot.lock()
        && s.failure.is_none()
    {
        s.failure = Some(why.to_string());
    }
}

/// A group's state: its learners and its running episodes.
#[derive(Default)]
struct Cycle {
    links: Vec<Link>,
    keys: Vec<LearnerKey>,
    running: Vec<Running>,
    /// Buffers of the shared fleets' batched forward.
    ws: Workspace,
    own: Vec<[f32; FEATURES]>,
    logits: Vec<f32>,
    values: Vec<f32>,
}

impl Cycle {
    fn add(&mut self, e: PrivateEpisode) {
        let mut seats = Vec::with_capacity(e.private.len());
        for mut pf in e.private {
            let link = match self.keys.iter().position(|k| *k == pf.learner) {
                Some(l) => l,
                None => {
                    self.keys.push(pf.learner.clone());
                    self.links.push(Link {
                        connect: Arc::clone(&pf.connect),
                        client: None,
                        stream: None,
                        next_handle: 0,
                        closing: Vec::new(),
                    });
                    self.keys.len() - 1
                }
            };
            let l = &mut self.links[link];
            // Handles are not reused within a stream before 2^32 opens.
            let handle = l.next_handle;
            l.next_handle = l.next_handle.wrapping_add(1);
            pf.open.handle = handle;
            seats.push(Seat {
                index: pf.index,
                link,
                handle,
                open: Some(pf.open),
                version: None,
                slot: pf.slot,
            });
        }
        let locals = e
            .local
            .into_iter()
            .map(|l| LocalSeat {
                index: l.index,
                weights: l.weights,
                sampler: Sampler::new(l.mode, l.seed),
                slot: l.slot,
            })
            .collect();
        self.running.push(Running {
            episode: e.episode,
            seats,
            locals,
            reply: e.reply,
        });
    }

    /// This cycle's request to each learner: new episodes' opens, every episode's step for
    /// the private aircraft alive now, and the ended episodes' closes.
    fn requests(&mut self) -> Vec<v1::ActRequest> {
        let mut reqs = vec![v1::ActRequest::default(); self.links.len()];
        for (req, l) in reqs.iter_mut().zip(&mut self.links) {
            req.close = std::mem::take(&mut l.closing);
        }
        for r in &mut self.running {
            for seat in &mut r.seats {
                let req = &mut reqs[seat.link];
                if let Some(o) = seat.open.take() {
                    req.open.push(o);
                }
                let ids = r.episode.env().fleet_active(seat.index);
                if ids.is_empty() {
                    continue;
                }
                let step = seat.slot.lock().map(|s| s.step).unwrap_or(0);
                req.step
                    .push(observe(r.episode.env(), ids, seat.handle, step));
            }
        }
        reqs
    }

    /// Hands each learner's answer to the seats it concerns; a learner that gave none
    /// fails every seat waiting on it, and its stream is dropped (reopened next cycle).
    fn dispatch(&mut self, answers: Vec<Option<Result<v1::ActResponse, String>>>) {
        let mut by_handle: Vec<HashMap<u32, (usize, usize)>> =
            vec![HashMap::new(); self.links.len()];
        for (ri, r) in self.running.iter().enumerate() {
            for (si, s) in r.seats.iter().enumerate() {
                by_handle[s.link].insert(s.handle, (ri, si));
            }
        }
        for (link, a) in answers.into_iter().enumerate() {
            let resp = match a {
                None => continue,
                Some(Ok(r)) => r,
                Some(Err(why)) => {
                    let (fleet, addr) = &self.keys[link];
                    let why = format!("learner {fleet} ({addr}): {why}");
                    self.links[link].stream = None;
                    for s in self.running.iter().flat_map(|r| &r.seats) {
                        if s.link == link {
                            fail_seat(s, &why);
                        }
                    }
                    continue;
                }
            };
            let seat = |h: u32| by_handle[link].get(&h).copied();
            for o in resp.opened {
                if let Some((ri, si)) = seat(o.handle) {
                    self.running[ri].seats[si].version = Some(o.policy_version);
                }
            }
            for d in resp.decision {
                if let Some((ri, si)) = seat(d.handle)
                    && let Ok(mut s) = self.running[ri].seats[si].slot.lock()
                {
                    s.decision = Some(d);
                }
            }
            for x in resp.refused {
                if let Some((ri, si)) = seat(x.handle) {
                    let (fleet, addr) = &self.keys[link];
                    let why = format!(
                        "learner {fleet} ({addr}): {:?}: {}",
                        tonic::Code::from(x.code),
                        x.message
                    );
                    fail_seat(&self.running[ri].seats[si], &why);
                }
            }
        }
        // An episode whose open was never answered cannot act.
        for s in self.running.iter().flat_map(|r| &r.seats) {
            if s.version.is_none() {
                fail_seat(s, "the learner did not answer the episode's open");
            }
        }
    }

    /// Decides the shared learning fleets of every episode: one forward per set of weights
    /// over all their aircraft alive now, then each episode's draws from its own generator
    /// in aircraft order, as its local policy would.
    fn decide_locally(&mut self) {
        let Cycle {
            running,
            ws,
            own,
            logits,
            values,
            ..
        } = self;
        let mut pending: Vec<(usize, usize)> = Vec::new();
        for (ri, r) in running.iter().enumerate() {
            for (li, l) in r.locals.iter().enumerate() {
                if !r.episode.env().fleet_active(l.index).is_empty() {
                    pending.push((ri, li));
                }
            }
        }
        while let Some(&(r0, l0)) = pending.first() {
            let w = Arc::clone(&running[r0].locals[l0].weights);
            let (batch, rest): (Vec<_>, Vec<_>) = pending
                .into_iter()
                .partition(|&(ri, li)| Arc::ptr_eq(&running[ri].locals[li].weights, &w));
            pending = rest;
            own.clear();
            for &(ri, li) in &batch {
                let env = running[ri].episode.env();
                let ids = env.fleet_active(running[ri].locals[li].index);
                own.extend(ids.iter().map(|&i| *env.ownship_features(i)));
            }
            let run: &[Running] = running;
            let intr = batch.iter().flat_map(|&(ri, li)| {
                let env = run[ri].episode.env();
                env.fleet_active(run[ri].locals[li].index)
                    .iter()
                    .map(move |&i| &env.intruder_features(i)[..env.intruder_count(i)])
            });
            w.forward_iter(own, intr, ws, logits, values);
            let rows = own.len() as u32;
            let mut at = 0;
            for (ri, li) in batch {
                let r = &mut running[ri];
                let n = r.episode.env().fleet_active(r.locals[li].index).len();
                let l = &mut r.locals[li];
                let (actions, logp) = l.sampler.decide(&logits[at * ACTIONS..(at + n) * ACTIONS]);
                if let Ok(mut s) = l.slot.lock() {
                    s.decision = Some(v1::ActDecision {
                        handle: 0,
                        step: s.step,
                        actions,
                        logp,
                        value: values[at..at + n].to_vec(),
                        batch_rows: rows,
                    });
                }
                at += n;
            }
        }
    }

    /// Steps every episode once, then hands back those that ended.
    fn step(&mut self) {
        self.decide_locally();
        for r in &mut self.running {
            r.episode.step();
        }
        let mut i = 0;
        while i < self.running.len() {
            if self.running[i].episode.is_done() {
                let r = self.running.swap_remove(i);
                self.finish(r, None);
            } else {
                i += 1;
            }
        }
    }

    fn finish(&mut self, r: Running, why: Option<&str>) {
        for s in &r.seats {
            self.links[s.link].closing.push(s.handle);
        }
        let versions = r
            .seats
            .iter()
            .map(|s| (s.index, s.version.unwrap_or(0)))
            .collect();
        // A refusal still pending (the fleet had no aircraft to act for since) stops it too.
        let pending = r.seats.iter().find_map(|s| match s.version {
            None => Some("the learner did not answer the episode's open".to_string()),
            Some(_) => s.slot.lock().ok().and_then(|x| x.failure.clone()),
        });
        let (record, flights, failure) = r.episode.finish();
        let _ = r.reply.send(Outcome {
            record,
            flights,
            failure: why.map(str::to_string).or(failure).or(pending),
            versions,
        });
    }

    fn fail_all(&mut self, why: &str) {
        for r in std::mem::take(&mut self.running) {
            self.finish(r, Some(why));
        }
    }
}

/// The group threads of one session, by the private learners their episodes need.
#[derive(Clone, Default)]
pub struct Groups {
    inner: Arc<Mutex<HashMap<Vec<LearnerKey>, Vec<Group>>>>,
}

/// One group thread's entry point.
#[derive(Clone)]
struct Group {
    tx: mpsc::UnboundedSender<PrivateEpisode>,
    load: Arc<AtomicUsize>,
}

impl Groups {
    /// Runs `e` in the least loaded of the `per_key` groups for its learners (started as
    /// needed); its outcome arrives on its reply.
    pub fn submit(
        &self,
        e: PrivateEpisode,
        per_key: usize,
        stop: &CancellationToken,
        counters: &Arc<ActCounters>,
    ) -> Result<(), String> {
        let mut key: Vec<LearnerKey> = e.private.iter().map(|p| p.learner.clone()).collect();
        key.sort();
        let mut m = self.inner.lock().map_err(|_| "group registry poisoned")?;
        let groups = m.entry(key.clone()).or_default();
        while groups.len() < per_key.max(1) {
            let (tx, rx) = mpsc::unbounded_channel();
            // The group's own runtime: its connections' tasks run on its thread, polled
            // while it waits for answers.
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .map_err(|e| format!("starting a private rollout runtime: {e}"))?;
            let load = Arc::new(AtomicUsize::new(0));
            let g = Group {
                tx,
                load: Arc::clone(&load),
            };
            let (reg, stop, counters) = (self.clone(), stop.clone(), Arc::clone(counters));
            let id = groups.len();
            let k = key.clone();
            std::thread::Builder::new()
                .name(format!("private-rollout-{id}"))
                .spawn(move || run_group(rx, load, rt, stop, counters, reg, k))
                .map_err(|e| format!("starting a private rollout thread: {e}"))?;
            groups.push(g);
        }
        let g = groups
            .iter()
            .min_by_key(|g| g.load.load(Ordering::Relaxed))
            .ok_or("no private rollout group")?;
        g.load.fetch_add(1, Ordering::Relaxed);
        g.tx.send(e)
            .map_err(|_| "private rollout group stopped".to_string())
    }

    /// Forgets the group whose load is `load` (its thread is ending), under the lock, so no
    /// episode is sent to it after it has taken its last.
    fn retire(&self, key: &[LearnerKey], load: &Arc<AtomicUsize>) -> bool {
        let Ok(mut m) = self.inner.lock() else {
            return true;
        };
        if load.load(Ordering::Relaxed) != 0 {
            return false;
        }
        if let Some(v) = m.get_mut(key) {
            v.retain(|g| !Arc::ptr_eq(&g.load, load));
            if v.is_empty() {
                m.remove(key);
            }
        }
        true
    }
}

/// A group thread: runs its episodes in step until the session ends, or until it has had
/// none for [`GROUP_IDLE`].
fn run_group(
    mut rx: mpsc::UnboundedReceiver<PrivateEpisode>,
    load: Arc<AtomicUsize>,
    rt: tokio::runtime::Runtime,
    stop: CancellationToken,
    counters: Arc<ActCounters>,
    registry: Groups,
    key: Vec<LearnerKey>,
) {
    // Channels made here (the links' clients) spawn their tasks on the group's runtime.
    let _in_rt = rt.enter();
    let mut c = Cycle::default();
    let mut idle_since = Instant::now();
    loop {
        if c.running.is_empty() {
            // Nothing open: the streams go (the learner forgets their episodes).
            for l in &mut c.links {
                l.stream = None;
                l.closing.clear();
            }
            // Waiting on the runtime keeps the idle connections answering keepalives.
            match rt.block_on(tokio::time::timeout(Duration::from_millis(100), rx.recv())) {
                Ok(Some(e)) => c.add(e),
                Err(_) => {
                    if stop.is_cancelled()
                        || (idle_since.elapsed() > GROUP_IDLE && registry.retire(&key, &load))
                    {
                        return;
                    }
                    continue;
                }
                Ok(None) => return,
            }
        }
        while let Ok(e) = rx.try_recv() {
            c.add(e);
        }
        let before = c.running.len();
        if stop.is_cancelled() {
            c.fail_all("session ended");
            load.fetch_sub(before, Ordering::Relaxed);
            return;
        }
        let reqs = c.requests();
        let answers = rt.block_on(round_trips(&mut c.links, reqs, &stop, &counters));
        c.dispatch(answers);
        c.step();
        load.fetch_sub(before - c.running.len(), Ordering::Relaxed);
        idle_since = Instant::now();
    }
}

/// Sends each learner its request (those with anything in it) and waits for all answers at
/// once; `None` for a learner sent nothing.
async fn round_trips(
    links: &mut [Link],
    reqs: Vec<v1::ActRequest>,
    stop: &CancellationToken,
    counters: &ActCounters,
) -> Vec<Option<Result<v1::ActResponse, String>>> {
    let t0 = Instant::now();
    let n = links.len();
    let calls = links.iter_mut().zip(reqs).map(|(l, req)| async move {
        if req.open.is_empty() && req.step.is_empty() {
            // Closes alone wait for the next request (or the stream's end).
            l.closing.extend(req.close);
            return None;
        }
        if l.stream.is_none() {
            let client = match &l.client {
                Some(c) => c.clone(),
                None => match (l.connect)() {
                    Ok(c) => l.client.insert(c).clone(),
                    Err(e) => return Some(Err(e)),
                },
            };
            match Stream::open(client).await {
                Ok(s) => l.stream = Some(s),
                Err(e) => return Some(Err(e)),
            }
        }
        counters.requests.fetch_add(1, Ordering::Relaxed);
        let s = l.stream.as_mut()?;
        Some(s.round_trip(req).await)
    });
    let answers = tokio::select! {
        a = futures::future::join_all(calls) => a,
        _ = stop.cancelled() => return (0..n).map(|_| Some(Err("session ended".to_string()))).collect(),
    };
    let ns = t0.elapsed().as_nanos() as u64;
    for r in answers.iter().flatten().flatten() {
        let k = r.decision.len() as u64;
        counters.steps.fetch_add(k, Ordering::Relaxed);
        counters.rtt_ns.fetch_add(k * ns, Ordering::Relaxed);
        counters.batch_rows.fetch_add(
            r.decision.iter().map(|d| u64::from(d.batch_rows)).sum(),
            Ordering::Relaxed,
        );
    }
    answers
}

#[cfg(test)]
mod tests {
    use super::*;

    fn decision() -> v1::ActDecision {
        v1::ActDecision {
            handle: 0,
            step: 3,
            actions: vec![0, 2],
            logp: vec![-0.5, -1.0],
            value: vec![0.1, -3.0],
            batch_rows: 2,
        }
    }

    #[test]
    fn a_decision_must_answer_this_step_for_every_aircraft_within_range() {
        assert!(check_decision(&decision(), 3, 2).is_ok());
        assert!(
            check_decision(&decision(), 4, 2)
                .unwrap_err()
                .contains("step 3")
        );
        assert!(
            check_decision(&decision(), 3, 3)
                .unwrap_err()
                .contains("3 aircraft")
        );
        let mut d = decision();
        d.actions[1] = 3;
        assert!(check_decision(&d, 3, 2).unwrap_err().contains("actions[1]"));
        let mut d = decision();
        d.logp[0] = 0.5;
        assert!(check_decision(&d, 3, 2).unwrap_err().contains("logp[0]"));
        let mut d = decision();
        d.value[1] = f32::NAN;
        assert!(check_decision(&d, 3, 2).unwrap_err().contains("value[1]"));
    }

    #[test]
    fn the_policy_acts_on_its_slots_decision_and_fails_without_one() {
        let sc = Arc::new(skysep_sim::Scenario::frisco());
        let configs = vec![sc.config("X").unwrap(), sc.config("Y").unwrap()];
        let env = Env::new(sc, configs);
        let (mut p, slot) = RemotePolicy::new(9);
        p.reset(9);
        let mut d = decision();
        d.step = 0;
        slot.lock().unwrap().decision = Some(d);
        let mut out = [Action::Hold; 2];
        p.act(&env, &[0, 1], &mut out);
        assert_eq!(out, [Action::ALL[0], Action::ALL[2]]);
        assert_eq!(p.learning_outputs().unwrap().0, &[-0.5, -1.0]);
        assert_eq!(slot.lock().unwrap().step, 1);
        // No aircraft: nothing is taken, nothing fails.
        p.act(&env, &[], &mut []);
        assert!(p.failure().is_none());
        // Aircraft but no decision fetched: the episode stops.
        p.act(&env, &[0], &mut out[..1]);
        assert!(
            p.failure().unwrap().contains("no decision"),
            "{:?}",
            p.failure()
        );
    }

    /// A private episode of PPOA2C(X) (fleet 0, through the group) against Rule-based(Y).
    fn private_episode(seed: u64) -> (PrivateEpisode, oneshot::Receiver<Outcome>) {
        let sc = Arc::new(skysep_sim::Scenario::frisco());
        let configs = vec![sc.config("X").unwrap(), sc.config("Y").unwrap()];
        let (remote, slot) = RemotePolicy::new(skysep_sim::seed::policy(seed, 0));
        let policies: Vec<Box<dyn Policy>> = vec![
            Box::new(remote),
            Box::new(skysep_sim::policy::RulePolicy::new(Default::default())),
        ];
        let episode = Episode::start(Env::new(sc, configs), policies, vec![true, false], 0, seed);
        let (reply, rx) = oneshot::channel();
        let pf = PrivateFleet {
            index: 0,
            learner: ("A".into(), "http://127.0.0.1:1".into()),
            connect: Arc::new(|| {
                let ch =
                    tonic::transport::Endpoint::from_static("http://127.0.0.1:1").connect_lazy();
                Ok(LearnerClient::new(ch))
            }),
            open: v1::ActOpen {
                fleet: "A".into(),
                seed: skysep_sim::seed::policy(seed, 0),
                ..Default::default()
            },
            slot,
        };
        let e = PrivateEpisode {
            episode,
            private: vec![pf],
            local: vec![],
            reply,
        };
        (e, rx)
    }

    /// What a well-behaved learner answers: every open opened at version 7, every step
    /// decided (action 1 for every aircraft).
    fn answer(req: &v1::ActRequest) -> v1::ActResponse {
        v1::ActResponse {
            opened: req
                .open
                .iter()
                .map(|o| v1::ActOpened {
                    handle: o.handle,
                    policy_version: 7,
                })
                .collect(),
            decision: req
                .step
                .iter()
                .map(|st| {
                    let rows = st.intruder_counts.len();
                    v1::ActDecision {
                        handle: st.handle,
                        step: st.step,
                        actions: vec![1; rows],
                        logp: vec![-1.0; rows],
                        value: vec![0.5; rows],
                        batch_rows: rows as u32,
                    }
                })
                .collect(),
            refused: vec![],
        }
    }

    /// Runs cycles with well-behaved answers until some private aircraft is alive (the
    /// first aircraft launch after a few steps).
    fn cycle_until_stepping(c: &mut Cycle) -> v1::ActRequest {
        for _ in 0..1000 {
            let reqs = c.requests();
            assert_eq!(reqs.len(), 1, "one request per learner");
            if !reqs[0].step.is_empty() {
                return reqs.into_iter().next().unwrap();
            }
            let a = answer(&reqs[0]);
            c.dispatch(vec![Some(Ok(a))]);
            c.step();
        }
        panic!("no private aircraft in 1000 steps");
    }

    #[tokio::test]
    async fn a_group_asks_once_per_cycle_for_all_its_episodes_and_a_refusal_fails_only_its_own() {
        let mut c = Cycle::default();
        let (e0, _r0) = private_episode(1);
        let (e1, mut r1) = private_episode(1);
        c.add(e0);
        c.add(e1);
        let first = c.requests();
        assert_eq!(
            first[0].open.len(),
            2,
            "both episodes open in the first request"
        );
        assert_eq!(
            first[0].open.iter().map(|o| o.handle).collect::<Vec<_>>(),
            vec![0, 1]
        );
        c.dispatch(vec![Some(Ok(answer(&first[0])))]);
        c.step();
        let req = cycle_until_stepping(&mut c);
        assert!(req.open.is_empty(), "an episode is opened once");
        // The two episodes have one seed: each asks for the same aircraft, in one request.
        assert_eq!(req.step.len(), 2);
        assert_eq!(req.step[0].own, req.step[1].own);
        // The learner refuses episode 1; episode 0 is decided.
        let mut a = answer(&req);
        a.decision.retain(|d| d.handle == 0);
        a.refused.push(v1::ActRefused {
            handle: 1,
            code: tonic::Code::PermissionDenied as i32,
            message: "ticket revoked".into(),
        });
        c.dispatch(vec![Some(Ok(a))]);
        c.step();
        let o1 = r1.try_recv().expect("episode 1 ended");
        let why = o1.failure.expect("episode 1 failed");
        assert!(
            why.contains("PermissionDenied") && why.contains("ticket revoked"),
            "{why}"
        );
        assert_eq!(o1.versions, vec![(0, 7)]);
        assert_eq!(c.running.len(), 1, "episode 0 goes on");
        // Its close rides on the next request.
        let next = c.requests();
        assert_eq!(next[0].close, vec![1]);
    }

    #[tokio::test]
    async fn a_broken_stream_fails_every_episode_waiting_on_that_learner_and_is_reopened() {
        let mut c = Cycle::default();
        let (e0, mut r0) = private_episode(2);
        c.add(e0);
        let first = c.requests();
        c.dispatch(vec![Some(Ok(answer(&first[0])))]);
        c.step();
        let _ = cycle_until_stepping(&mut c);
        c.dispatch(vec![Some(Err("Unavailable: connection reset".into()))]);
        assert!(
            c.links[0].stream.is_none(),
            "the stream is dropped, to be reopened"
        );
        c.step();
        let o = r0.try_recv().expect("the episode ended");
        let why = o.failure.expect("it failed");
        assert!(
            why.contains("learner A") && why.contains("connection reset"),
            "{why}"
        );
        assert!(c.running.is_empty());
    }

    #[tokio::test]
    async fn an_episode_whose_open_went_unanswered_cannot_act() {
        let mut c = Cycle::default();
        let (e0, mut r0) = private_episode(3);
        c.add(e0);
        let first = c.requests();
        let mut a = answer(&first[0]);
        a.opened.clear();
        c.dispatch(vec![Some(Ok(a))]);
        c.step();
        cycle_until_done(&mut c);
        let o = r0.try_recv().expect("the episode ended");
        assert!(
            o.failure
                .unwrap()
                .contains("did not answer the episode's open")
        );
    }

    /// Cycles with well-behaved answers until no episode is left.
    fn cycle_until_done(c: &mut Cycle) {
        for _ in 0..10_000 {
            if c.running.is_empty() {
                return;
            }
            let reqs = c.requests();
            let a = answer(&reqs[0]);
            c.dispatch(vec![Some(Ok(a))]);
            c.step();
        }
        panic!("the episode did not end");
    }

    /// Decides action 1 for every aircraft, as `answer` does for the private fleet.
    struct Ones(Vec<f32>, Vec<f32>);

    impl Policy for Ones {
        fn name(&self) -> &str {
            "ones"
        }
        fn reset(&mut self, _: u64) {}
        fn act(&mut self, _: &Env, ids: &[usize], out: &mut [Action]) {
            out.iter_mut().for_each(|o| *o = Action::ALL[1]);
            self.0 = vec![-1.0; ids.len()];
            self.1 = vec![0.5; ids.len()];
        }
        fn learning_outputs(&self) -> Option<(&[f32], &[f32])> {
            Some((&self.0, &self.1))
        }
    }

    #[tokio::test]
    async fn a_shared_fleets_forward_batched_across_a_groups_episodes_acts_as_local_inference() {
        let sc = Arc::new(skysep_sim::Scenario::frisco());
        let configs = || vec![sc.config("X").unwrap(), sc.config("Y").unwrap()];
        let bytes = skysep_sim::model::to_safetensors(
            &skysep_sim::model::random_weights(skysep_sim::model::NetSpec::default(), 4),
            0,
        )
        .unwrap();
        let w = Arc::new(Ppoa2cWeights::from_safetensors(&bytes).unwrap());
        let seeds = [11u64, 12, 13];
        let mut c = Cycle::default();
        let mut replies = Vec::new();
        for &seed in &seeds {
            // PPOA2C(X) private (answered by `answer`), PPOA2C(Y) shared: both in the group.
            let (mut e, rx) = private_episode(seed);
            let (a, a_slot) = RemotePolicy::new(skysep_sim::seed::policy(seed, 0));
            let (b, slot) = RemotePolicy::new(skysep_sim::seed::policy(seed, 1));
            e.private[0].slot = a_slot;
            e.episode = Episode::start(
                Env::new(Arc::clone(&sc), configs()),
                vec![Box::new(a), Box::new(b)],
                vec![true, true],
                0,
                seed,
            );
            e.local.push(LocalFleet {
                index: 1,
                weights: Arc::clone(&w),
                mode: ActionMode::Sample,
                seed: skysep_sim::seed::policy(seed, 1),
                slot,
            });
            c.add(e);
            replies.push(rx);
        }
        cycle_until_done(&mut c);
        for (k, (&seed, mut rx)) in seeds.iter().zip(replies).enumerate() {
            let got = rx.try_recv().expect("the episode ended");
            assert_eq!(got.failure, None);
            let mut env = Env::new(Arc::clone(&sc), configs());
            let mut local: Vec<Box<dyn Policy>> = vec![
                Box::new(Ones(vec![], vec![])),
                Box::new(skysep_sim::policy::Ppoa2cPolicy::new(
                    Arc::clone(&w),
                    ActionMode::Sample,
                )),
            ];
            let (rec, flights) = skysep_sim::rollout::Runner::default().run_recording(
                &mut env,
                &mut local,
                &[true, true],
                0,
                seed,
            );
            assert_eq!(got.record, rec, "episode {k}: the same episode");
            let (g, l) = (&got.flights[1], &flights[1]);
            assert_eq!(g.actions, l.actions, "episode {k}: B's actions");
            for (x, y) in g
                .logp
                .iter()
                .chain(&g.value)
                .zip(l.logp.iter().chain(&l.value))
            {
                assert!((x - y).abs() <= 1e-5 * (1.0 + y.abs()), "{x} vs {y}");
            }
        }
    }

    #[test]
    fn a_policy_reset_to_another_seed_than_its_opens_fails() {
        let (mut p, _) = RemotePolicy::new(1);
        p.reset(2);
        assert!(p.failure().unwrap().contains("differs"));
    }
}
