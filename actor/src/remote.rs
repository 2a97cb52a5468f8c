//! A private fleet's policy as an actor sees it (docs/privacy.md): the actor holds no
//! weights, and every decision is a round trip to the fleet's learner. One [`ActMux`] per
//! private fleet's learner carries all of this actor's episodes of that fleet on one `Act`
//! stream, gathering the steps its slots ask for at about the same moment into one request
//! (SEED RL's batching, on the actor's side too), so the per-message cost is paid once per
//! gathered step, not once per episode step.
//!
//! A [`RemotePolicy`] runs on its episode's own blocking thread and waits on the runtime
//! from there, so a slow learner holds up only the slots whose episodes it is deciding; each
//! wait is bounded, and a broken stream fails the episodes on it (the runner stops them; the
//! coordinator re-issues them).

use std::collections::{HashMap, HashSet};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use skysep_proto::convert::{LOGP_RANGE, VALUE_RANGE};
use skysep_proto::v1::{self, learner_client::LearnerClient};
use skysep_sim::model::FEATURES;
use skysep_sim::policy::Policy;
use skysep_sim::{Action, Env};
use tokio::sync::{mpsc, oneshot};
use tokio_util::sync::CancellationToken;

/// Deadline of one `Act` round trip (open or step).
pub const ACT_STEP_DEADLINE: Duration = Duration::from_secs(10);

/// How long the mux waits for its other open episodes' steps before it sends a request.
pub const GATHER_WINDOW: Duration = Duration::from_micros(300);

/// Round trips an actor made, for `skysep bench service` and the metrics.
#[derive(Debug, Default)]
pub struct ActCounters {
    /// Decisions received.
    pub steps: AtomicU64,
    /// Their round trips, summed (ns).
    pub rtt_ns: AtomicU64,
    /// Rows of the learner's forwards they were batched into, summed.
    pub batch_rows: AtomicU64,
    /// Requests sent (each with the steps gathered at once).
    pub requests: AtomicU64,
}

/// Where an open's answer goes: the episode's handle and pinned version.
type OpenReply = oneshot::Sender<Result<(u32, u64), String>>;
/// Where a step's decision goes.
type StepReply = oneshot::Sender<Result<v1::ActDecision, String>>;

enum Cmd {
    Open(v1::ActOpen, OpenReply),
    Step(v1::ActStep, StepReply),
    /// The episode has no aircraft of this fleet this step: nothing to wait for from it.
    Idle(u32),
    Close(u32),
}

/// This actor's `Act` stream to one private fleet's learner, shared by its slots.
#[derive(Clone)]
pub struct ActMux {
    tx: mpsc::Sender<Cmd>,
}

impl ActMux {
    /// Starts the mux's task on `client`; it (re)opens its stream when an episode needs it.
    pub fn start(
        client: LearnerClient<tonic::transport::Channel>,
        stop: CancellationToken,
        counters: Arc<ActCounters>,
    ) -> Self {
        let (tx, rx) = mpsc::channel(1024);
        tokio::spawn(run_mux(client, rx, stop, counters));
        Self { tx }
    }

    /// Whether its task has ended (a new mux is needed).
    pub fn is_closed(&self) -> bool {
        self.tx.is_closed()
    }

    /// Opens an episode (the mux sets its handle); its handle and pinned version.
    pub async fn open(&self, open: v1::ActOpen) -> Result<(u32, u64), String> {
        let (tx, rx) = oneshot::channel();
        self.tx
            .send(Cmd::Open(open, tx))
            .await
            .map_err(|_| "act mux stopped".to_string())?;
        rx.await.map_err(|_| "act mux stopped".to_string())?
    }

    /// One step's decision.
    pub async fn step(&self, step: v1::ActStep) -> Result<v1::ActDecision, String> {
        let (tx, rx) = oneshot::channel();
        self.tx
            .send(Cmd::Step(step, tx))
            .await
            .map_err(|_| "act mux stopped".to_string())?;
        rx.await.map_err(|_| "act mux stopped".to_string())?
    }

    /// The episode is done.
    pub fn close(&self, handle: u32) {
        let _ = self.tx.try_send(Cmd::Close(handle));
    }

    /// The episode skips a step (no aircraft of this fleet).
    pub fn idle(&self, handle: u32) {
        let _ = self.tx.try_send(Cmd::Idle(handle));
    }
}

/// The mux's state between requests.
#[derive(Default)]
struct Mux {
    next_handle: u32,
    pending: v1::ActRequest,
    opening: HashMap<u32, OpenReply>,
    stepping: HashMap<u32, StepReply>,
    /// Episodes given their answer and simulating now: each will ask for a step soon.
    simulating: HashSet<u32>,
}

impl Mux {
    fn add(&mut self, c: Cmd) {
        match c {
            Cmd::Open(mut o, reply) => {
                let h = self.next_handle;
                self.next_handle = self.next_handle.wrapping_add(1);
                o.handle = h;
                self.pending.open.push(o);
                self.opening.insert(h, reply);
            }
            Cmd::Step(st, reply) => {
                self.simulating.remove(&st.handle);
                self.stepping.insert(st.handle, reply);
                self.pending.step.push(st);
            }
            Cmd::Idle(h) => {
                self.simulating.remove(&h);
            }
            Cmd::Close(h) => {
                self.simulating.remove(&h);
                self.pending.close.push(h);
            }
        }
    }

    /// No episode is simulating toward its next step: every one that will ask soon has its
    /// step in (or in flight), so waiting longer gathers nothing.
    fn all_in(&self) -> bool {
        self.simulating.is_empty()
    }

    /// Fails every waiting episode (the stream broke) and forgets the stream's episodes.
    fn fail_all(&mut self, why: &str) {
        for (_, r) in self.opening.drain() {
            let _ = r.send(Err(why.to_string()));
        }
        for (_, r) in self.stepping.drain() {
            let _ = r.send(Err(why.to_string()));
        }
        self.simulating.clear();
        self.pending = v1::ActRequest::default();
    }

    fn dispatch(&mut self, r: v1::ActResponse) {
        for o in r.opened {
            if let Some(tx) = self.opening.remove(&o.handle) {
                self.simulating.insert(o.handle);
                let _ = tx.send(Ok((o.handle, o.policy_version)));
            }
        }
        for d in r.decision {
            if let Some(tx) = self.stepping.remove(&d.handle) {
                self.simulating.insert(d.handle);
                let _ = tx.send(Ok(d));
            }
        }
        for x in r.refused {
            let why = format!("{:?}: {}", tonic::Code::from(x.code), x.message);
            self.simulating.remove(&x.handle);
            if let Some(tx) = self.opening.remove(&x.handle) {
                let _ = tx.send(Err(why.clone()));
            }
            if let Some(tx) = self.stepping.remove(&x.handle) {
                let _ = tx.send(Err(why));
            }
        }
    }
}

type Conn = (
    mpsc::Sender<v1::ActRequest>,
    tonic::Streaming<v1::ActResponse>,
);

async fn run_mux(
    mut client: LearnerClient<tonic::transport::Channel>,
    mut rx: mpsc::Receiver<Cmd>,
    stop: CancellationToken,
    counters: Arc<ActCounters>,
) {
    let mut m = Mux::default();
    let mut conn: Option<Conn> = None;
    loop {
        tokio::select! {
            c = rx.recv() => {
                let Some(c) = c else { return };
                m.add(c);
                // Gather: the other open episodes' steps, for at most the window.
                let deadline = tokio::time::Instant::now() + GATHER_WINDOW;
                loop {
                    while let Ok(c) = rx.try_recv() {
                        m.add(c);
                    }
                    if m.all_in() {
                        break;
                    }
                    tokio::select! {
                        c = rx.recv() => match c { Some(c) => m.add(c), None => return },
                        _ = tokio::time::sleep_until(deadline) => break,
                    }
                }
                let req = std::mem::take(&mut m.pending);
                if req.open.is_empty() && req.step.is_empty() && conn.is_none() {
                    continue;
                }
                if conn.is_none() {
                    let (tx, out) = mpsc::channel(4);
                    let call = client.act(tokio_stream::wrappers::ReceiverStream::new(out));
                    let r = tokio::select! {
                        r = tokio::time::timeout(ACT_STEP_DEADLINE, call) => r,
                        _ = stop.cancelled() => return,
                    };
                    match r {
                        Ok(Ok(resp)) => conn = Some((tx, resp.into_inner())),
                        Ok(Err(st)) => {
                            m.fail_all(&format!("{:?}: {}", st.code(), st.message()));
                            continue;
                        }
                        Err(_) => {
                            m.fail_all("Act: no answer from the learner");
                            continue;
                        }
                    }
                }
                if let Some((tx, _)) = &conn {
                    counters.requests.fetch_add(1, Ordering::Relaxed);
                    if tx.send(req).await.is_err() {
                        m.fail_all("Act stream closed");
                        conn = None;
                    }
                }
            }
            r = async {
                match conn.as_mut() {
                    Some(c) => c.1.message().await,
                    None => std::future::pending().await,
                }
            }, if conn.is_some() => match r {
                Ok(Some(resp)) => m.dispatch(resp),
                Ok(None) => {
                    m.fail_all("learner ended the Act stream");
                    conn = None;
                }
                Err(st) => {
                    m.fail_all(&format!("{:?}: {}", st.code(), st.message()));
                    conn = None;
                }
            },
            _ = stop.cancelled() => {
                m.fail_all("session ended");
                return;
            }
        }
    }
}

/// A fleet policy deciding through its learner's `Act`, over its actor's [`ActMux`].
pub struct RemotePolicy {
    handle: tokio::runtime::Handle,
    mux: ActMux,
    episode: u32,
    /// The sampling seed the episode was opened with (the runner must reset to it).
    seed: u64,
    /// The version the learner pinned for this episode.
    pub version: u64,
    step: u32,
    logp: Vec<f32>,
    values: Vec<f32>,
    failure: Option<String>,
    stop: CancellationToken,
    counters: Arc<ActCounters>,
}

impl RemotePolicy {
    /// Opens `open`'s episode on `mux` and waits (at most [`ACT_STEP_DEADLINE`]) for the
    /// learner to pin a version.
    pub async fn open(
        mux: ActMux,
        open: v1::ActOpen,
        stop: CancellationToken,
        counters: Arc<ActCounters>,
    ) -> Result<Self, String> {
        let seed = open.seed;
        let (episode, version) = tokio::select! {
            r = tokio::time::timeout(ACT_STEP_DEADLINE, mux.open(open)) => r.map_err(|_| format!("Act open: no answer in {} s", ACT_STEP_DEADLINE.as_secs()))??,
            _ = stop.cancelled() => return Err("session ended".into()),
        };
        Ok(Self {
            handle: tokio::runtime::Handle::current(),
            mux,
            episode,
            seed,
            version,
            step: 0,
            logp: Vec::new(),
            values: Vec::new(),
            failure: None,
            stop,
            counters,
        })
    }

    /// One round trip: `step` out, its decision back, within the deadline.
    fn round_trip(&mut self, step: v1::ActStep, rows: usize) -> Result<v1::ActDecision, String> {
        let want = self.step;
        let t0 = Instant::now();
        let (mux, stop) = (&self.mux, &self.stop);
        let r = self.handle.block_on(async {
            tokio::select! {
                r = tokio::time::timeout(ACT_STEP_DEADLINE, mux.step(step)) => r.map_err(|_| format!("no decision in {} s", ACT_STEP_DEADLINE.as_secs()))?,
                _ = stop.cancelled() => Err("session ended".to_string()),
            }
        })?;
        let c = &self.counters;
        c.steps.fetch_add(1, Ordering::Relaxed);
        c.rtt_ns
            .fetch_add(t0.elapsed().as_nanos() as u64, Ordering::Relaxed);
        c.batch_rows
            .fetch_add(u64::from(r.batch_rows), Ordering::Relaxed);
        check_decision(&r, want, rows)?;
        Ok(r)
    }
}

impl Drop for RemotePolicy {
    fn drop(&mut self) {
        self.mux.close(self.episode);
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

    fn act(&mut self, env: &Env, ids: &[usize], out: &mut [Action]) {
        self.logp.clear();
        self.values.clear();
        if ids.is_empty() && self.failure.is_none() {
            self.mux.idle(self.episode);
        }
        if self.failure.is_some() || ids.is_empty() {
            // No aircraft: no decision (local inference draws nothing either).
            out.iter_mut().for_each(|o| *o = Action::Hold);
            self.logp.resize(ids.len(), 0.0);
            self.values.resize(ids.len(), 0.0);
            return;
        }
        let mut own = Vec::with_capacity(ids.len() * FEATURES);
        let mut counts = Vec::with_capacity(ids.len());
        let mut intruders = Vec::new();
        for &i in ids {
            own.extend_from_slice(env.ownship_features(i));
            let n = env.intruder_count(i);
            counts.push(n as u32);
            intruders.extend(env.intruder_features(i)[..n].iter().flatten());
        }
        let step = v1::ActStep {
            handle: self.episode,
            step: self.step,
            features: FEATURES as u32,
            own,
            intruder_counts: counts,
            intruders,
        };
        match self.round_trip(step, ids.len()) {
            Ok(d) => {
                for (o, &a) in out.iter_mut().zip(&d.actions) {
                    *o = Action::ALL[a as usize];
                }
                self.logp = d.logp;
                self.values = d.value;
                self.step += 1;
            }
            Err(e) => {
                self.failure = Some(format!("Act step {}: {e}", self.step));
                out.iter_mut().for_each(|o| *o = Action::Hold);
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

    fn step(handle: u32) -> v1::ActStep {
        v1::ActStep {
            handle,
            ..Default::default()
        }
    }

    #[test]
    fn the_mux_gathers_until_no_episode_is_still_simulating_and_fails_all_when_its_stream_breaks() {
        let mut m = Mux::default();
        let (o1, mut r1) = oneshot::channel();
        let (o2, _r2) = oneshot::channel();
        m.add(Cmd::Open(v1::ActOpen::default(), o1));
        m.add(Cmd::Open(v1::ActOpen::default(), o2));
        assert_eq!(
            m.pending.open.iter().map(|o| o.handle).collect::<Vec<_>>(),
            vec![0, 1]
        );
        m.dispatch(v1::ActResponse {
            opened: vec![
                v1::ActOpened {
                    handle: 0,
                    policy_version: 4,
                },
                v1::ActOpened {
                    handle: 1,
                    policy_version: 4,
                },
            ],
            ..Default::default()
        });
        assert_eq!(r1.try_recv().unwrap(), Ok((0, 4)));
        // Both simulate: a step of one waits for the other's...
        let (s0, mut d0) = oneshot::channel();
        m.add(Cmd::Step(step(0), s0));
        assert!(!m.all_in());
        // ...unless it has no aircraft this step.
        m.add(Cmd::Idle(1));
        assert!(m.all_in());
        m.dispatch(v1::ActResponse {
            decision: vec![v1::ActDecision {
                handle: 0,
                ..Default::default()
            }],
            ..Default::default()
        });
        assert!(d0.try_recv().unwrap().is_ok());
        assert!(!m.all_in(), "episode 0 simulates toward its next step");
        let (s0, mut d0) = oneshot::channel();
        m.add(Cmd::Step(step(0), s0));
        m.fail_all("stream broke");
        assert_eq!(d0.try_recv().unwrap(), Err("stream broke".to_string()));
        assert!(m.all_in() && m.pending.step.is_empty());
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
}
