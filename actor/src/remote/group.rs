//! Groups: one thread each, keyed by the private learners their episodes need, with their
//! own runtime and connections; an episode goes to the least loaded group of its key, and an
//! idle group ends.

use std::collections::HashMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use skysep_proto::v1::{self};
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

use crate::remote::cycle::Cycle;
use crate::remote::episode::{ActCounters, LearnerKey, PrivateEpisode};
use crate::remote::link::{Link, Stream};
use crate::remote::spare;

/// How long a group with no episodes waits for one before its thread ends.
pub(super) const GROUP_IDLE: Duration = Duration::from_secs(10);

/// How long a group with no episodes keeps its streams. A group's episodes often end in the
/// same cycle, and the next ones are a coordinator round trip away: a stream kept meanwhile
/// saves a new connection's TLS handshake on both sides (docs/privacy.md#speed). Well below
/// the learner's idle bound (`--stream-idle-s`, at least 1 s), so the learner never ends a
/// kept stream.
pub(super) const STREAM_LINGER: Duration = Duration::from_millis(500);

/// The group threads of one session, by the private learners their episodes need.
#[derive(Clone, Default)]
pub struct Groups {
    pub(super) inner: Arc<Mutex<HashMap<Vec<LearnerKey>, Vec<Group>>>>,
    /// Threads per set of learners beyond the slots' own, while the host has spare cores
    /// ([`govern`]).
    extra: Arc<AtomicUsize>,
}

/// One group thread's entry point.
#[derive(Clone)]
pub(super) struct Group {
    pub(super) tx: mpsc::UnboundedSender<PrivateEpisode>,
    pub(super) load: Arc<AtomicUsize>,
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
        let want = per_key.max(1) + self.extra.load(Ordering::Relaxed);
        while groups.len() < want {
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
        let g = pick(groups, want).ok_or("no private rollout group")?;
        g.load.fetch_add(1, Ordering::Relaxed);
        g.tx.send(e)
            .map_err(|_| "private rollout group stopped".to_string())
    }

    /// Private episodes running or waiting in the session's threads.
    pub fn running(&self) -> usize {
        self.inner.lock().map_or(0, |m| {
            m.values()
                .flatten()
                .map(|g| g.load.load(Ordering::Relaxed))
                .sum()
        })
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

/// The least loaded of the first `want` groups: threads past it (for spare cores that are
/// gone) take no more episodes, and end once idle.
fn pick(groups: &[Group], want: usize) -> Option<&Group> {
    groups
        .iter()
        .take(want)
        .min_by_key(|g| g.load.load(Ordering::Relaxed))
}

/// Adds a thread per set of private learners while the host has a spare core, up to `max`,
/// and takes it away when the host is busy ([`spare`]), until `stop`; counted in
/// `counters.extra_threads`. Nothing where the host's idle time cannot be read.
pub async fn govern(
    groups: Groups,
    max: usize,
    stop: CancellationToken,
    counters: Arc<ActCounters>,
) {
    let Some(mut before) = spare::CpuTimes::read() else {
        tracing::debug!("no /proc/stat: private rollout threads stay as the slots say");
        return;
    };
    let mut s = spare::Spare::default();
    let mut tick = tokio::time::interval(spare::WINDOW);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            _ = tick.tick() => {}
            _ = stop.cancelled() => return,
        }
        let Some(now) = spare::CpuTimes::read() else {
            return;
        };
        let Some(idle) = now.idle_cores_since(&before) else {
            continue;
        };
        before = now;
        let next = s.next(idle, max, groups.running() > 0);
        if next.extra != s.extra {
            tracing::debug!(
                extra = next.extra,
                idle_cores = idle,
                "private rollout threads"
            );
            groups.extra.store(next.extra, Ordering::Relaxed);
            counters
                .extra_threads
                .store(next.extra as u64, Ordering::Relaxed);
        }
        s = next;
    }
}

/// A group thread: runs its episodes in step until the session ends, or until it has had
/// none for [`GROUP_IDLE`].
pub(super) fn run_group(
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
            // Waiting on the runtime keeps the idle connections answering keepalives.
            match rt.block_on(tokio::time::timeout(Duration::from_millis(100), rx.recv())) {
                Ok(Some(e)) => c.add(e),
                Err(_) => {
                    if idle_since.elapsed() > STREAM_LINGER {
                        // Nothing open for a while: the streams go (the learner forgets
                        // their episodes).
                        for l in &mut c.links {
                            l.stream = None;
                            l.closing.clear();
                        }
                    }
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
        // While the learners decide the private fleets, the thread decides the shared ones:
        // their forward needs only this step's observations, not the answers.
        let reqs = c.requests();
        let sent = rt.block_on(send(&mut c.links, reqs, &stop, &counters));
        c.decide_locally();
        let answers = rt.block_on(receive(&mut c.links, sent, &stop, &counters));
        c.dispatch(answers);
        c.step();
        load.fetch_sub(before - c.running.len(), Ordering::Relaxed);
        idle_since = Instant::now();
    }
}

/// The requests of one cycle on their way: for each learner, whether one was sent (or why
/// it could not be), and when.
pub(super) struct Sent {
    links: Vec<Option<Result<(), String>>>,
    at: Instant,
}

/// Yields that let the group's runtime write out what [`send`] queued before the thread
/// turns to its own work: at a yield the runtime runs its ready tasks, the request body's
/// (which hands the message on) and then the connection's (which writes it to the socket).
/// One was enough in docs/privacy.md#speed's measurements; the second is a margin.
const FLUSH_YIELDS: u32 = 2;

/// Sends each learner its request (those with anything in it), opening its stream first if
/// needed, and lets the runtime write them out; [`receive`] takes the answers.
pub(super) async fn send(
    links: &mut [Link],
    reqs: Vec<v1::ActRequest>,
    stop: &CancellationToken,
    counters: &ActCounters,
) -> Sent {
    let n = links.len();
    let at = Instant::now();
    let calls = links.iter_mut().zip(reqs).map(|(l, req)| async move {
        if req.open.is_empty() && req.step.is_empty() {
            // Closes alone wait for the next request (or the stream's end).
            l.closing.extend(req.close);
            return None;
        }
        if l.stream.is_none() {
            if l.client.is_none() {
                match (l.connect)() {
                    Ok(c) => l.client = Some(c),
                    Err(e) => return Some(Err(e)),
                }
            }
            match Stream::open(l.client.as_mut()?).await {
                Ok(s) => l.stream = Some(s),
                Err(e) => return Some(Err(e)),
            }
        }
        counters.requests.fetch_add(1, Ordering::Relaxed);
        let s = l.stream.as_mut()?;
        Some(s.send(req).await)
    });
    // Opening a stream waits for the learner (up to its deadline): the session's end cuts it.
    let sent: Vec<Option<Result<(), String>>> = tokio::select! {
        l = futures::future::join_all(calls) => l,
        _ = stop.cancelled() => (0..n).map(|_| Some(Err("session ended".to_string()))).collect(),
    };
    // What went on the Act connection is on the wire already; the `Act` stream's tasks
    // write only when the runtime runs them.
    let queued = sent.iter().zip(links.iter()).any(|(s, l)| {
        matches!(s, Some(Ok(()))) && l.stream.as_ref().is_some_and(Stream::writes_later)
    });
    if queued {
        for _ in 0..FLUSH_YIELDS {
            tokio::task::yield_now().await;
        }
    }
    Sent { links: sent, at }
}

/// Waits for the answers of every learner [`send`] reached, all at once; `None` for a
/// learner sent nothing.
pub(super) async fn receive(
    links: &mut [Link],
    sent: Sent,
    stop: &CancellationToken,
    counters: &ActCounters,
) -> Vec<Option<Result<v1::ActResponse, String>>> {
    let n = links.len();
    let calls = links.iter_mut().zip(sent.links).map(|(l, s)| async move {
        match s? {
            Err(e) => Some(Err(e)),
            Ok(()) => match l.stream.as_mut() {
                Some(s) => Some(s.receive().await),
                None => Some(Err("Act stream closed".to_string())),
            },
        }
    });
    let answers = tokio::select! {
        a = futures::future::join_all(calls) => a,
        _ = stop.cancelled() => return (0..n).map(|_| Some(Err("session ended".to_string()))).collect(),
    };
    let ns = sent.at.elapsed().as_nanos() as u64;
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

    fn group() -> Group {
        let (tx, _rx) = mpsc::unbounded_channel();
        Group {
            tx,
            load: Arc::new(AtomicUsize::new(0)),
        }
    }

    #[test]
    fn a_group_still_holding_episodes_stays_and_an_idle_one_is_forgotten_with_its_key() {
        let key: Vec<LearnerKey> = vec![("A".into(), "https://a:1".into(), String::new())];
        let (busy, idle) = (group(), group());
        busy.load.store(2, Ordering::Relaxed);
        let groups = Groups::default();
        groups
            .inner
            .lock()
            .unwrap()
            .insert(key.clone(), vec![busy.clone(), idle.clone()]);
        assert!(
            !groups.retire(&key, &busy.load),
            "busy: its thread must keep running"
        );
        assert!(groups.retire(&key, &idle.load));
        assert_eq!(groups.inner.lock().unwrap()[&key].len(), 1);
        busy.load.store(0, Ordering::Relaxed);
        assert!(groups.retire(&key, &busy.load));
        assert!(
            !groups.inner.lock().unwrap().contains_key(&key),
            "last group: key dropped"
        );
    }

    #[test]
    fn a_spare_core_adds_a_thread_and_once_it_is_gone_new_episodes_skip_that_thread() {
        let groups = Groups::default();
        let (stop, counters) = (CancellationToken::new(), Arc::new(ActCounters::default()));
        let threads = |g: &Groups| {
            g.inner
                .lock()
                .unwrap()
                .values()
                .map(Vec::len)
                .sum::<usize>()
        };
        let (e, _r0) = crate::remote::testing::private_episode(1);
        groups.submit(e, 1, &stop, &counters).unwrap();
        assert_eq!(threads(&groups), 1, "the slots' own thread");
        groups.extra.store(1, Ordering::Relaxed);
        let (e, _r1) = crate::remote::testing::private_episode(2);
        groups.submit(e, 1, &stop, &counters).unwrap();
        assert_eq!(threads(&groups), 2, "one more for the spare core");
        stop.cancel();
        // With the spare core gone, the busy first thread is still the one picked.
        let (busy, idle) = (group(), group());
        busy.load.store(5, Ordering::Relaxed);
        let both = [busy.clone(), idle];
        assert!(Arc::ptr_eq(&pick(&both, 1).unwrap().load, &busy.load));
        assert!(!Arc::ptr_eq(&pick(&both, 2).unwrap().load, &busy.load));
    }

    #[test]
    fn the_sessions_end_cuts_a_stream_open_the_learner_never_answers() {
        // A "learner" that accepts the connection and never speaks: the open would wait out
        // its whole deadline.
        let silent = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = format!("http://{}", silent.local_addr().unwrap());
        let held = std::thread::spawn(move || silent.accept().map(|(s, _)| s));
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        let _in_rt = rt.enter();
        let mut links = vec![Link {
            connect: Arc::new(move || {
                let ch = tonic::transport::Endpoint::from_shared(addr.clone())
                    .map_err(|e| e.to_string())?
                    .connect_lazy();
                Ok(crate::remote::episode::Route {
                    grpc: skysep_proto::v1::learner_client::LearnerClient::new(ch),
                    connection: None,
                })
            }),
            client: None,
            stream: None,
            next_handle: 0,
            closing: Vec::new(),
        }];
        let req = v1::ActRequest {
            open: vec![v1::ActOpen::default()],
            ..Default::default()
        };
        let stop = CancellationToken::new();
        let cut = stop.clone();
        std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(200));
            cut.cancel();
        });
        let sent = rt.block_on(send(&mut links, vec![req], &stop, &ActCounters::default()));
        match &sent.links[0] {
            Some(Err(why)) => assert_eq!(why, "session ended", "cut by the stop, not the deadline"),
            other => panic!("expected the open cut by the session's end, got {other:?}"),
        }
        let answers = rt.block_on(receive(&mut links, sent, &stop, &ActCounters::default()));
        assert!(matches!(&answers[0], Some(Err(w)) if w == "session ended"));
        drop(held);
    }
}
