//! Private inference (docs/privacy.md): the learner decides for its own fleet's aircraft, so
//! its weights never leave it. Each private rollout thread of an actor has one `Act` stream
//! carrying all its episodes; every request's rows go to one [`Batcher`], which gathers the
//! requests of all open streams into one forward of the
//! pure-Rust network (`skysep_sim::policy::ppoa2c`, the actors' own inference) on a thread
//! of its own. Sampling stays with the stream, seeded per episode, through the same
//! [`skysep_sim::policy::choose`] the actors use: one seed and one set of weights give the same actions whether
//! an episode acts locally or here.
//!
//! The batching window: after the first request arrives the batcher takes whatever else is
//! queued, and waits for more only while some open stream has not sent its request yet, and
//! at most `window`; a lone stream is answered at once. With no window (the default) there
//! is no batching thread: each request's forward runs at once on the task that received it,
//! which saves two thread wake-ups per round trip and lets the streams' forwards run on every
//! core; waiting for other streams made the actors' rollout threads step in lockstep and
//! cost more than the bigger forwards gained (docs/privacy.md#speed).

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc as std_mpsc;
use std::time::{Duration, Instant};

use prometheus_client::metrics::histogram::Histogram;
use skysep_proto::convert::ActRows;
use skysep_sim::model::ACTIONS;
use skysep_sim::policy::ppoa2c::Workspace;
use skysep_sim::policy::{Ppoa2cWeights, Sampler};
use tokio::sync::oneshot;

/// Bounds and tuning of the `Act` service (each a `skysep-learner` flag).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ActLimits {
    /// `Act` streams (one per private rollout thread of an actor) open at once (`--max-act-streams`); more are
    /// refused RESOURCE_EXHAUSTED.
    pub streams: usize,
    /// Rows (aircraft) one step may carry (`--max-act-rows`).
    pub rows: usize,
    /// Steps one episode may take (`--max-act-steps`); an episode of the scenario takes at
    /// most its step limit.
    pub steps: u32,
    /// Episodes one stream may have open (`--max-act-episodes`).
    pub episodes: usize,
    /// How long the batcher waits for the other open streams' steps (`--act-window-us`).
    pub window: Duration,
    /// Rows one forward takes at most; more wait for the next.
    pub batch_rows: usize,
    /// How long an `open` waits for the version it asks for (`--act-version-wait-s`).
    pub version_wait: Duration,
}

impl Default for ActLimits {
    fn default() -> Self {
        Self {
            streams: 256,
            rows: 1024,
            steps: 100_000,
            episodes: 1024,
            window: Duration::ZERO,
            batch_rows: 4096,
            version_wait: Duration::from_secs(10),
        }
    }
}

/// One stream's step, waiting for the forward.
struct Job {
    weights: Arc<Ppoa2cWeights>,
    rows: ActRows,
    reply: oneshot::Sender<Forward>,
}

/// What the forward gave one step.
#[derive(Debug, Clone, PartialEq)]
pub struct Forward {
    /// `rows × 3` logits.
    pub logits: Vec<f32>,
    /// V(s) of each row.
    pub values: Vec<f32>,
    /// Rows of the forward this step was part of.
    pub batch_rows: u32,
}

/// Counters of the batcher (also in `Info` and the metrics).
#[derive(Debug, Default)]
pub struct BatchCounters {
    /// Requests (one stream's steps at once) answered.
    pub requests: AtomicU64,
    /// Forwards run.
    pub batches: AtomicU64,
    /// Rows of those forwards.
    pub rows: AtomicU64,
    /// Episode steps decided (counted by the service).
    pub decisions: AtomicU64,
}

/// The batching forward shared by every `Act` stream of one learner.
#[derive(Clone)]
pub struct Batcher {
    /// The batching thread's queue; `None` with no window (forwards run inline).
    tx: Option<std_mpsc::SyncSender<Job>>,
    open: Arc<AtomicUsize>,
    /// Steps and forwards so far.
    pub counters: Arc<BatchCounters>,
    /// Each forward's steps and rows (inline forwards observe them here).
    hists: Arc<(Histogram, Histogram)>,
}

/// An inline forward's buffers: workspace, ownship rows, logits, values.
type ForwardBuffers = (
    Workspace,
    Vec<[f32; skysep_sim::model::FEATURES]>,
    Vec<f32>,
    Vec<f32>,
);

thread_local! {
    /// Buffers of inline forwards, one set per runtime thread.
    static INLINE: std::cell::RefCell<ForwardBuffers> = std::cell::RefCell::new(Default::default());
}

/// `rows` through `w`: the network's forward over each row's ownship and intruders.
fn forward_rows(
    w: &Ppoa2cWeights,
    jobs: &[&ActRows],
    ws: &mut Workspace,
    own: &mut Vec<[f32; skysep_sim::model::FEATURES]>,
    logits: &mut Vec<f32>,
    values: &mut Vec<f32>,
) {
    own.clear();
    for r in jobs {
        own.extend_from_slice(&r.own);
    }
    let intr = jobs.iter().flat_map(|r| {
        let mut at = 0usize;
        r.counts.iter().map(move |&c| {
            let s = &r.intruders[at..at + c as usize];
            at += c as usize;
            s
        })
    });
    w.forward_iter(own, intr, ws, logits, values);
}

/// One open `Act` stream, counted by the batcher's window while it lives.
pub struct StreamSlot(Arc<AtomicUsize>);

impl Drop for StreamSlot {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

impl Batcher {
    /// Starts the batching thread; `steps_hist` and `rows_hist` observe each forward's
    /// steps and rows. The thread ends when every handle is dropped.
    pub fn start(limits: ActLimits, steps_hist: Histogram, rows_hist: Histogram) -> Self {
        let open = Arc::new(AtomicUsize::new(0));
        let counters = Arc::new(BatchCounters::default());
        let hists = Arc::new((steps_hist, rows_hist));
        if limits.window.is_zero() {
            return Self {
                tx: None,
                open,
                counters,
                hists,
            };
        }
        // A stream has one request in the batcher at a time, of one job per weights version
        // among its episodes (one, or two around an update).
        let (tx, rx) = std_mpsc::sync_channel::<Job>(limits.streams.max(1) * 8);
        let (o, c, h) = (Arc::clone(&open), Arc::clone(&counters), Arc::clone(&hists));
        std::thread::Builder::new()
            .name("act-batcher".into())
            .spawn(move || run(rx, o, c, limits, h))
            .expect("spawning the act batcher thread");
        Self {
            tx: Some(tx),
            open,
            counters,
            hists,
        }
    }

    /// Counts a stream as open (up to `max`); `None` at the limit.
    pub fn open_stream(&self, max: usize) -> Option<StreamSlot> {
        let n = self.open.fetch_add(1, Ordering::SeqCst);
        if n >= max {
            self.open.fetch_sub(1, Ordering::SeqCst);
            return None;
        }
        Some(StreamSlot(Arc::clone(&self.open)))
    }

    /// Streams open now.
    pub fn open_streams(&self) -> usize {
        self.open.load(Ordering::SeqCst)
    }

    /// The forward of `rows` under `weights`, batched with the other streams' steps.
    pub async fn forward(
        &self,
        weights: Arc<Ppoa2cWeights>,
        rows: ActRows,
    ) -> Result<Forward, &'static str> {
        let Some(tx) = &self.tx else {
            return Ok(self.forward_inline(&weights, &rows));
        };
        let (reply, rx) = oneshot::channel();
        let job = Job {
            weights,
            rows,
            reply,
        };
        tx.try_send(job).map_err(|e| match e {
            std_mpsc::TrySendError::Full(_) => "act batcher queue full",
            std_mpsc::TrySendError::Disconnected(_) => "act batcher stopped",
        })?;
        rx.await.map_err(|_| "act batcher stopped")
    }
}

impl Batcher {
    /// One request's forward, now, on this thread (no window).
    fn forward_inline(&self, w: &Ppoa2cWeights, rows: &ActRows) -> Forward {
        let n = rows.len();
        self.hists.0.observe(1.0);
        self.hists.1.observe(n as f64);
        let c = &self.counters;
        c.batches.fetch_add(1, Ordering::Relaxed);
        c.requests.fetch_add(1, Ordering::Relaxed);
        c.rows.fetch_add(n as u64, Ordering::Relaxed);
        INLINE.with_borrow_mut(|(ws, own, logits, values)| {
            forward_rows(w, &[rows], ws, own, logits, values);
            Forward {
                logits: logits[..n * ACTIONS].to_vec(),
                values: values[..n].to_vec(),
                batch_rows: n as u32,
            }
        })
    }
}

fn run(
    rx: std_mpsc::Receiver<Job>,
    open: Arc<AtomicUsize>,
    counters: Arc<BatchCounters>,
    limits: ActLimits,
    hists: Arc<(Histogram, Histogram)>,
) {
    let (steps_hist, rows_hist) = (&hists.0, &hists.1);
    let mut ws = Workspace::default();
    let (mut own, mut logits, mut values) = (Vec::new(), Vec::new(), Vec::new());
    let mut carry: Option<Job> = None;
    loop {
        let first = match carry.take() {
            Some(j) => j,
            None => match rx.recv() {
                Ok(j) => j,
                Err(_) => return,
            },
        };
        let deadline = Instant::now() + limits.window;
        let mut rows = first.rows.len();
        let mut jobs = vec![first];
        loop {
            let next = match rx.try_recv() {
                Ok(j) => Some(j),
                Err(std_mpsc::TryRecvError::Disconnected) => break,
                Err(std_mpsc::TryRecvError::Empty) => {
                    // Every open stream has its step here: nothing more can come.
                    let now = Instant::now();
                    if jobs.len() >= open.load(Ordering::SeqCst) || now >= deadline {
                        break;
                    }
                    match rx.recv_timeout(deadline - now) {
                        Ok(j) => Some(j),
                        Err(_) => break,
                    }
                }
            };
            let Some(j) = next else { break };
            if rows + j.rows.len() > limits.batch_rows {
                carry = Some(j);
                break;
            }
            rows += j.rows.len();
            jobs.push(j);
        }
        steps_hist.observe(jobs.len() as f64);
        rows_hist.observe(rows as f64);
        counters.batches.fetch_add(1, Ordering::Relaxed);
        counters
            .requests
            .fetch_add(jobs.len() as u64, Ordering::Relaxed);
        counters.rows.fetch_add(rows as u64, Ordering::Relaxed);
        // One forward per weights version among the batch (streams pin theirs at open; all
        // but a handful of steps around an update share one).
        for (w, group) in group_by_weights(jobs.into_iter().map(|j| (Arc::clone(&j.weights), j))) {
            let rows_of: Vec<&ActRows> = group.iter().map(|j| &j.rows).collect();
            forward_rows(&w, &rows_of, &mut ws, &mut own, &mut logits, &mut values);
            let mut r0 = 0;
            for j in group {
                let n = j.rows.len();
                let _ = j.reply.send(Forward {
                    logits: logits[r0 * ACTIONS..(r0 + n) * ACTIONS].to_vec(),
                    values: values[r0..r0 + n].to_vec(),
                    batch_rows: rows as u32,
                });
                r0 += n;
            }
        }
    }
}

/// `items` grouped by the weights they decide with (the same `Arc`): groups in the order
/// their weights first appear, items in their own order within each, so that every group
/// is one forward and its outputs slice back in order. The learner's request handler and
/// its batching thread both group this way.
pub fn group_by_weights<T>(
    items: impl IntoIterator<Item = (Arc<Ppoa2cWeights>, T)>,
) -> Vec<(Arc<Ppoa2cWeights>, Vec<T>)> {
    let mut groups: Vec<(Arc<Ppoa2cWeights>, Vec<T>)> = Vec::new();
    for (w, item) in items {
        match groups.iter_mut().find(|g| Arc::ptr_eq(&g.0, &w)) {
            Some(g) => g.1.push(item),
            None => groups.push((w, vec![item])),
        }
    }
    groups
}

/// One open episode of an `Act` stream.
pub struct ActEpisode {
    /// The weights it pinned at open.
    pub weights: Arc<Ppoa2cWeights>,
    /// Its action sampling.
    pub sampler: Sampler,
    /// The step it answers next.
    pub next: u32,
    /// Steps it may take, and the bound that sets it (its ticket's or `--max-act-steps`).
    pub max_steps: (u32, &'static str),
    /// Rows per step its ticket allows, where that is below `--max-act-rows`.
    pub max_rows: Option<usize>,
    /// Its aircraft as far as this learner has decided them, when its ticket bounds them.
    pub ownship: Option<crate::ownship::Ownships>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use skysep_sim::model::{NetSpec, random_weights, to_safetensors};
    use skysep_sim::policy::{ActionMode, choose};

    fn weights(seed: u64) -> Arc<Ppoa2cWeights> {
        let b = to_safetensors(&random_weights(NetSpec::default(), seed), 3).unwrap();
        Arc::new(Ppoa2cWeights::from_safetensors(&b).unwrap())
    }

    fn rows(k: usize, x: f32) -> ActRows {
        ActRows {
            own: (0..k).map(|i| [x, 0.1 * i as f32, -0.2, 0.5]).collect(),
            intruders: (0..k).map(|i| [0.3, x, 0.01 * i as f32, 0.0]).collect(),
            counts: vec![1; k],
        }
    }

    fn hist() -> Histogram {
        Histogram::new([1.0, 2.0, 4.0, 8.0])
    }

    /// A batching window (the default has none).
    fn windowed() -> ActLimits {
        ActLimits {
            window: Duration::from_millis(250),
            ..ActLimits::default()
        }
    }

    #[tokio::test]
    async fn with_no_window_each_request_is_its_own_forward_equal_to_a_lone_one() {
        let w = weights(5);
        let b = Batcher::start(ActLimits::default(), hist(), hist());
        assert!(b.tx.is_none(), "no batching thread by default");
        let (_s1, _s2) = (b.open_stream(8).unwrap(), b.open_stream(8).unwrap());
        let (x, y) = tokio::join!(
            b.forward(Arc::clone(&w), rows(3, 0.4)),
            b.forward(Arc::clone(&w), rows(2, -0.7))
        );
        let (x, y) = (x.unwrap(), y.unwrap());
        assert_eq!((x.batch_rows, y.batch_rows), (3, 2));
        assert_eq!(b.counters.batches.load(Ordering::Relaxed), 2);
        assert_eq!(b.counters.rows.load(Ordering::Relaxed), 5);
        for (r, got) in [(rows(3, 0.4), &x), (rows(2, -0.7), &y)] {
            let (mut ws, mut l, mut v) = (Workspace::default(), vec![], vec![]);
            let intr: Vec<&[[f32; 4]]> = r.intruders.chunks(1).collect();
            w.forward(&r.own, &intr, &mut ws, &mut l, &mut v);
            assert_eq!((&l, &v), (&got.logits, &got.values));
        }
    }

    #[tokio::test]
    async fn a_batched_step_gets_the_outputs_of_its_own_forward_under_a_window() {
        let w = weights(1);
        let b = Batcher::start(windowed(), hist(), hist());
        // Two streams open: the window waits for both steps and runs them as one forward.
        let (_s1, _s2) = (b.open_stream(8).unwrap(), b.open_stream(8).unwrap());
        let (x, y) = tokio::join!(
            b.forward(Arc::clone(&w), rows(3, 0.4)),
            b.forward(Arc::clone(&w), rows(2, -0.7))
        );
        let (x, y) = (x.unwrap(), y.unwrap());
        assert_eq!((x.batch_rows, y.batch_rows), (5, 5));
        assert_eq!(b.counters.batches.load(Ordering::Relaxed), 1);
        for (r, got) in [(rows(3, 0.4), &x), (rows(2, -0.7), &y)] {
            let (mut ws, mut l, mut v) = (Workspace::default(), vec![], vec![]);
            let intr: Vec<&[[f32; 4]]> = r.intruders.chunks(1).collect();
            w.forward(&r.own, &intr, &mut ws, &mut l, &mut v);
            // Equal up to float rounding: the SIMD kernel takes rows four at a time, so a
            // row's last bits depend on where it falls in the batch.
            for (x, y) in l.iter().chain(&v).zip(got.logits.iter().chain(&got.values)) {
                assert!((x - y).abs() <= 1e-5 * (1.0 + x.abs()), "{x} vs {y}");
            }
            assert_eq!((l.len(), v.len()), (got.logits.len(), got.values.len()));
        }
    }

    #[tokio::test]
    async fn a_lone_stream_is_answered_without_waiting_for_the_window() {
        let limits = ActLimits {
            window: Duration::from_secs(30),
            ..ActLimits::default()
        };
        let b = Batcher::start(limits, hist(), hist());
        let _s = b.open_stream(8).unwrap();
        let t = Instant::now();
        let f = b.forward(weights(2), rows(4, 0.1)).await.unwrap();
        assert_eq!(f.batch_rows, 4);
        assert!(t.elapsed() < Duration::from_secs(5), "{:?}", t.elapsed());
    }

    #[tokio::test]
    async fn steps_under_different_versions_are_answered_by_their_own_weights() {
        let (w1, w2) = (weights(3), weights(4));
        let b = Batcher::start(windowed(), hist(), hist());
        let (_s1, _s2) = (b.open_stream(8).unwrap(), b.open_stream(8).unwrap());
        let (x, y) = tokio::join!(
            b.forward(Arc::clone(&w1), rows(1, 0.4)),
            b.forward(Arc::clone(&w2), rows(1, 0.4))
        );
        assert_ne!(x.unwrap().logits, y.unwrap().logits);
    }

    #[test]
    fn streams_beyond_the_limit_are_refused_and_a_closed_one_frees_its_place() {
        let b = Batcher::start(ActLimits::default(), hist(), hist());
        let s1 = b.open_stream(2).unwrap();
        let _s2 = b.open_stream(2).unwrap();
        assert!(b.open_stream(2).is_none());
        drop(s1);
        assert!(b.open_stream(2).is_some());
    }

    #[test]
    fn rows_group_by_the_very_weights_they_pinned_in_first_seen_order() {
        let (a, b) = (weights(1), weights(1));
        // Equal values but two versions pinned apart: two groups, not one.
        let items = [(&a, 0), (&b, 1), (&a, 2), (&b, 3), (&a, 4)].map(|(w, i)| (Arc::clone(w), i));
        let g = group_by_weights(items);
        assert_eq!(g.len(), 2);
        assert!(Arc::ptr_eq(&g[0].0, &a) && Arc::ptr_eq(&g[1].0, &b));
        assert_eq!(
            (g[0].1.clone(), g[1].1.clone()),
            (vec![0, 2, 4], vec![1, 3])
        );
        assert!(group_by_weights(Vec::<(Arc<Ppoa2cWeights>, u8)>::new()).is_empty());
    }

    #[test]
    fn the_sampler_decides_as_local_inference_does() {
        let f = Forward {
            logits: vec![0.1, 0.5, -0.3, 2.0, -1.0, 0.0],
            values: vec![0.0, 0.0],
            batch_rows: 2,
        };
        let (a, lp) = Sampler::new(ActionMode::Sample, 42).decide(&f.logits);
        let mut rng = ChaCha8Rng::seed_from_u64(42);
        let want: Vec<(usize, f32)> = f
            .logits
            .chunks(3)
            .map(|l| choose(l, ActionMode::Sample, &mut rng))
            .collect();
        assert_eq!(a, want.iter().map(|x| x.0 as u32).collect::<Vec<_>>());
        assert_eq!(lp, want.iter().map(|x| x.1).collect::<Vec<_>>());
        let (g, _) = Sampler::new(ActionMode::Greedy, 0).decide(&f.logits);
        assert_eq!(g, vec![1, 0]);
    }
}
