//! `skysep bench service`: what the distributed service carries over loopback — transitions
//! per second one learner accepts, latency from a learner publishing weights to 10 actor
//! sessions holding them, and episodes per second with 1 and 2 actor processes — plaintext
//! and with mutual TLS (certificates made for the run), in one run.

use std::collections::HashMap;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use skysep_coordinator::{CampaignSpec, Company, Pairing, WeightsMode};
use skysep_learner::node::{self as learner_node, NodeAddrs};
use skysep_learner::service::LearnerSettings;
use skysep_learner::{PpoConfig, Trainer};
use skysep_node::identity::Identity;
use skysep_node::tls::{TlsFiles, Transport};
use skysep_proto::convert;
use skysep_proto::v1;
use skysep_proto::v1::coordinator_client::CoordinatorClient;
use skysep_proto::v1::learner_client::LearnerClient;
use skysep_sim::Scenario;
use skysep_sim::model::NetSpec;
use skysep_sim::policy::{PolicyKind, Ppoa2cWeights};
use skysep_sim::trajectory::Transitions;
use tokio_util::sync::CancellationToken;

/// `skysep bench service`.
#[derive(clap::Args, Debug)]
pub struct BenchServiceArgs {
    /// Episodes pushed into the learner for the acceptance figure.
    #[arg(long, default_value_t = 200)]
    pub episodes: u64,
    /// Weight versions timed for the latency figure.
    #[arg(long, default_value_t = 30)]
    pub versions: u32,
    /// Episodes per actor-count setting.
    #[arg(long, default_value_t = 200)]
    pub actor_episodes: u64,
    /// Slots per actor process for the private-against-shared figure.
    #[arg(long, default_value_t = 8)]
    pub act_slots: u32,
    /// Threads per actor process stepping the private episodes (`skysep-actor --act-groups`;
    /// 0: one per 32 slots, 1 to 4, plus the host's spare cores).
    #[arg(long, default_value_t = skysep_actor::worker::DEFAULT_ACT_GROUPS, value_parser = clap::value_parser!(u32).range(0..=64))]
    pub act_groups: u32,
    /// The learners' `Act` batching window (`skysep-learner --act-window-us`).
    #[arg(long, default_value_t = skysep_learner::act::ActLimits::default().window.as_micros() as u64)]
    pub act_window_us: u64,
    /// Only the private-inference figures (the `Act` round trip and private against shared).
    #[arg(long)]
    pub private_only: bool,
    /// Actors ask over the gRPC `Act` stream even under TLS, where the learner offers the Act
    /// connection (`skysep-actor --act-stream-only`): the transport before it.
    #[arg(long)]
    pub act_stream_only: bool,
    /// The learners serve no Act socket, so the Act connection goes over TCP (as between
    /// hosts) rather than the Unix socket actors on the learner's host use.
    #[arg(long)]
    pub act_tcp_only: bool,
}

const LOOPBACK: SocketAddr =
    SocketAddr::new(std::net::IpAddr::V4(std::net::Ipv4Addr::LOCALHOST), 0);

/// Plaintext, or mutual TLS with every identity's directory under one PKI folder.
#[derive(Debug, Clone)]
struct Sec {
    pki: Option<PathBuf>,
    /// Where the learners put their Act sockets (TLS only; `None`: over TCP).
    act_sockets: Option<PathBuf>,
}

impl Sec {
    fn name(&self) -> &'static str {
        if self.pki.is_some() {
            "tls"
        } else {
            "plaintext"
        }
    }

    fn transport(&self, who: &Identity) -> anyhow::Result<Transport> {
        Ok(match &self.pki {
            None => Transport::Insecure,
            Some(d) => Transport::Tls(Arc::new(TlsFiles::load(&d.join(who.dir_name()))?)),
        })
    }

    /// The flags an actor process gets for identity `id`.
    fn actor_flags(&self, id: &str) -> Vec<String> {
        match &self.pki {
            None => vec!["--insecure".into()],
            Some(d) => vec![
                "--tls-dir".into(),
                d.join(Identity::actor(id).dir_name()).display().to_string(),
            ],
        }
    }
}

/// The learners' `Act` batching window in this run (`--act-window-us`).
static ACT_WINDOW_US: AtomicU64 = AtomicU64::new(250);
/// `--act-stream-only`, for the actor processes.
static ACT_STREAM_ONLY: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Alternating shared and private legs per actor count.
const PRIVATE_ROUNDS: usize = 3;

/// The median of `v` (NaN when empty).
fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

/// Actor identities the benchmark uses.
fn bench_actor(i: u32) -> String {
    format!("bench-actor-{i}")
}

/// Runs the three service benchmarks, plaintext and then TLS, and prints one line each.
pub fn run(args: &BenchServiceArgs) -> anyhow::Result<()> {
    let (episodes, versions, actor_episodes) = (args.episodes, args.versions, args.actor_episodes);
    let act_slots = args.act_slots.max(1);
    // 0 goes to the actors as is: threads from the slots, plus spare cores.
    let act_groups = args.act_groups;
    let threads = match act_groups {
        0 => format!(
            "{} private rollout thread(s) each, + spare cores",
            skysep_actor::worker::act_groups_for(act_slots)
        ),
        g => format!("{g} private rollout thread(s) each"),
    };
    let (act_window_us, private_only) = (args.act_window_us, args.private_only);
    ACT_WINDOW_US.store(act_window_us, Ordering::Relaxed);
    ACT_STREAM_ONLY.store(args.act_stream_only, Ordering::Relaxed);
    tch::set_num_threads(1);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let pki = std::env::temp_dir().join(format!("skysep-bench-pki-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&pki);
    let actors_ids: Vec<String> = (0..10).map(bench_actor).collect();
    skysep_node::pki::dev(&pki, &["A".into(), "B".into()], &actors_ids, 1)?;
    let r = rt.block_on(async {
        for sec in [
            Sec {
                pki: None,
                act_sockets: None,
            },
            Sec {
                pki: Some(pki.clone()),
                act_sockets: (!args.act_tcp_only).then(|| pki.join("act")),
            },
        ] {
            if sec.pki.is_none() && !private_only {
                // Where the broadcast's old ~45 ms tail came from: Nagle on the servers'
                // accepted sockets (a small last frame waits for the peer's delayed ACK).
                skysep_node::server::set_tcp_nodelay(false);
                let before = "Nagle on accepted sockets, as before";
                accept(&sec, episodes, before).await?;
                publish_latency(&sec, versions, before).await?;
                skysep_node::server::set_tcp_nodelay(true);
            }
            if !private_only {
                accept(&sec, episodes, "TCP_NODELAY").await?;
                publish_latency(&sec, versions, "TCP_NODELAY").await?;
            }
            act_latency(&sec, versions.max(10) * 20).await?;
            if !private_only {
                for n in [1, 2] {
                    actors(&sec, n, 1, actor_episodes, false, None, None).await?;
                }
            }
            // Private against shared, with slots enough that a group of an actor's episodes
            // simulates while another waits for its learner's decisions (SEED RL's way).
            // Legs alternate, shared then private, PRIVATE_ROUNDS times: the machine's speed
            // drifts between seconds, so the ratio is taken of the medians of neighbours.
            for n in [1, 2] {
                let (mut shared, mut private) = (Vec::new(), Vec::new());
                for _ in 0..PRIVATE_ROUNDS {
                    shared.push(actors(&sec, n, act_slots, actor_episodes, false, None, None).await?);
                    private.push(
                        actors(&sec, n, act_slots, actor_episodes, false, Some(act_groups), None)
                            .await?,
                    );
                }
                let ratios: Vec<String> = shared
                    .iter()
                    .zip(&private)
                    .map(|(s, p)| format!("{:.0} %", 100.0 * p / s))
                    .collect();
                let (shared, private) = (median(shared), median(private));
                let via = match (&sec.pki, &sec.act_sockets) {
                    (None, _) => "",
                    (Some(_), None) => ", Act over TCP",
                    (Some(_), Some(_)) => ", Act over the learner's Unix socket",
                };
                println!(
                    "service private [{}{via}]: {n} actor process(es) x {act_slots} slots, {threads}: A private runs at {:.0} % of all shared (medians of {PRIVATE_ROUNDS} alternating legs: {private:.1} vs {shared:.1} episodes/s; leg by leg {}; target >= 50 %)",
                    sec.name(),
                    100.0 * private / shared,
                    ratios.join(", ")
                );
            }
            if sec.pki.is_none() && !private_only {
                // The same two actors with the coordinator journaling every episode (one
                // write and one fdatasync per record): the cost of a crash-consistent journal.
                actors(&sec, 2, 1, actor_episodes, true, None, None).await?;
            }
        }
        anyhow::Ok(())
    });
    let _ = std::fs::remove_dir_all(&pki);
    r
}

/// A coordinator on loopback for A = PPOA2C(X) (its weights private if `private`) and
/// B = `b`(Y), fixed pairing.
async fn coordinator(
    sec: &Sec,
    episodes: u64,
    b: PolicyKind,
    out: Option<std::path::PathBuf>,
    private: bool,
    http: bool,
    stop: &CancellationToken,
) -> anyhow::Result<skysep_coordinator::node::CoordinatorNode> {
    let mut a = Company::new("A", PolicyKind::Ppoa2c, "X");
    if private {
        a.weights = WeightsMode::Private;
    }
    let exp = CampaignSpec {
        scenario: None,
        episodes,
        eval_episodes: 0,
        seed: 0,
        pairing: Pairing::Fixed,
        lockstep: false,
        lease_s: skysep_coordinator::spec::DEFAULT_LEASE_S,
        fairness: 0.0,
        fleets: vec![a, Company::new("B", b, "Y")],
    };
    skysep_coordinator::node::start(
        skysep_coordinator::CoordinatorSettings {
            campaign: exp,
            scenario: Arc::new(Scenario::frisco()),
            out,
            session_timeout: Duration::from_secs(30),
            heartbeat: Duration::from_secs(1),
            transport: sec.transport(&Identity::Coordinator)?,
            max_actor_sessions: skysep_coordinator::service::MAX_ACTOR_SESSIONS,
            calls_per_identity: skysep_node::authz::CallLimits::default().per_identity,
            streams_per_connection: skysep_node::server::STREAMS_PER_CONNECTION,
            health_listen: None,
            tensorboard: None,
            dashboard_listen: None,
            metrics_token: None,
        },
        LOOPBACK,
        http.then_some(LOOPBACK),
        stop.clone(),
    )
    .await
}

fn trainer() -> Trainer {
    Trainer::new(
        NetSpec::default(),
        PpoConfig::default(),
        0,
        tch::Device::Cpu,
    )
}

async fn start_learner(
    sec: &Sec,
    fleet: &str,
    train: bool,
    coordinator: Option<String>,
    private: bool,
    stop: &CancellationToken,
) -> anyhow::Result<learner_node::LearnerNode> {
    learner_node::start(
        trainer(),
        LearnerSettings {
            fleet: fleet.into(),
            train,
            queue: 64,
            max_policy_lag: u64::MAX / 2,
            private,
            act: skysep_learner::act::ActLimits {
                window: Duration::from_micros(ACT_WINDOW_US.load(Ordering::Relaxed)),
                ..Default::default()
            },
            ..Default::default()
        },
        NodeAddrs {
            listen: LOOPBACK,
            advertise: None,
            coordinator,
            metrics: None,
            transport: sec.transport(&Identity::learner(fleet))?,
            health: None,
            act_socket_dir: sec.act_sockets.clone(),
        },
        stop.clone(),
    )
    .await
}

/// An episode's worth of one fleet's transitions at the size a trained policy produces:
/// 10 flights of 240 decisions (12 min), 0–4 intruders each (2 on average).
fn sample_transitions() -> Transitions {
    let mut t = Transitions::default();
    for f in 0..10usize {
        for k in 0..240usize {
            let intr: Vec<[f32; 4]> = (0..(k + f) % 5)
                .map(|j| [0.1 * j as f32, 0.5, -0.5, 0.0])
                .collect();
            let own = [0.5 - k as f32 / 480.0, 0.6, 0.25 * f as f32, 0.0];
            t.push(
                f as u32,
                &own,
                &intr,
                ((k + f) % 3) as u8,
                -1.0986,
                -0.2,
                -0.01,
            );
        }
    }
    t
}

async fn accept(sec: &Sec, episodes: u64, note: &str) -> anyhow::Result<()> {
    let stop = CancellationToken::new();
    let _g = stop.clone().drop_guard();
    // No coordinator, so no tickets: the figure is the transport's and the learner's checks.
    let l = start_learner(sec, "A", false, None, false, &stop).await?;
    let client = sec.transport(&Identity::actor(&bench_actor(0)))?;
    let addr = format!("http://{}", l.addr);
    let flights = sample_transitions();
    let per = flights.len() as u64;
    // Protobuf bytes per transition (HTTP/2 and TLS framing add a little): for sizing.
    let wire: usize = convert::chunks("A", "bench-size", 0, &flights)
        .iter()
        .map(prost::Message::encoded_len)
        .sum();
    // Four concurrent streams, as four actors would send them; chunks are built beforehand
    // so the figure is the learner's (decode, checks, commit), not the encoder's.
    let streams = 4u64;
    let mut tasks = Vec::new();
    let t0 = Instant::now();
    for s in 0..streams {
        let addr = addr.clone();
        let client = client.clone();
        let eps: Vec<Vec<v1::TrajectoryChunk>> = (0..episodes / streams)
            .map(|e| convert::chunks("A", &format!("bench-{s}-{e}"), 0, &flights))
            .collect();
        tasks.push(tokio::spawn(async move {
            let mut c = LearnerClient::new(client.channel(&addr, &Identity::learner("A"))?);
            let mut n = 0u64;
            for ep in eps {
                n += c
                    .push_episode(tokio_stream::iter(ep))
                    .await?
                    .into_inner()
                    .transitions;
            }
            anyhow::Ok(n)
        }));
    }
    let mut total = 0;
    for t in tasks {
        total += t.await??;
    }
    let dt = t0.elapsed().as_secs_f64();
    println!(
        "service accept [{}, {note}]: {:.0} transitions/s into one learner over loopback ({total} transitions, {} episodes of {per}, 4 streams, {dt:.2} s; target >= 200,000/s)",
        sec.name(),
        total as f64 / dt,
        episodes / streams * streams
    );
    println!(
        "service wire [{}]: {:.1} bytes per transition on the wire (protobuf; {wire} bytes per episode of {per}, 2 intruders on average)",
        sec.name(),
        wire as f64 / per as f64
    );
    Ok(())
}

async fn publish_latency(sec: &Sec, versions: u32, note: &str) -> anyhow::Result<()> {
    let stop = CancellationToken::new();
    let _g = stop.clone().drop_guard();
    // Episodes would be assigned to our listening sessions; a campaign of 0 episodes has none.
    let coord = coordinator(sec, 0, PolicyKind::RuleBased, None, false, false, &stop).await?;
    let caddr = format!("http://{}", coord.addr);
    // The learner registers by our hand (with its own identity), not by itself, so it asks no
    // tickets of the benchmark's pushes.
    let l = start_learner(sec, "A", true, None, false, &stop).await?;
    let laddr = format!("http://{}", l.addr);
    let as_learner = sec.transport(&Identity::learner("A"))?;
    CoordinatorClient::new(as_learner.channel(&caddr, &Identity::Coordinator)?)
        .register_learner(v1::RegisterLearnerRequest {
            fleet: "A".into(),
            address: as_learner.url(&laddr)?,
            started_unix_ms: 1,
            ..Default::default()
        })
        .await?;
    // Ten actor sessions that record when each version arrives, parsed as actors parse it.
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel::<(u64, Instant)>();
    for i in 0..10 {
        let caddr = caddr.clone();
        let tx = tx.clone();
        let stop = stop.clone();
        let t = sec.transport(&Identity::actor(&bench_actor(i)))?;
        tokio::spawn(async move {
            let (otx, orx) = tokio::sync::mpsc::channel(8);
            let _ = otx
                .send(v1::ActorMessage {
                    msg: Some(v1::actor_message::Msg::Hello(v1::ActorHello {
                        actor_id: bench_actor(i),
                        slots: 1,
                    })),
                })
                .await;
            let Ok(ch) = t.channel(&caddr, &Identity::Coordinator) else {
                return;
            };
            let Ok(resp) = CoordinatorClient::new(ch)
                .max_decoding_message_size(skysep_proto::MAX_MESSAGE_BYTES)
                .actor_session(tokio_stream::wrappers::ReceiverStream::new(orx))
                .await
            else {
                return;
            };
            let mut s = resp.into_inner();
            loop {
                tokio::select! {
                    m = s.message() => match m {
                        Ok(Some(v1::CoordinatorMessage { msg: Some(v1::coordinator_message::Msg::Weights(w)) })) => {
                            if Ppoa2cWeights::from_safetensors(&w.safetensors).is_ok() {
                                let _ = tx.send((w.version, Instant::now()));
                            }
                        }
                        Ok(Some(_)) => {}
                        _ => return,
                    },
                    _ = stop.cancelled() => return,
                }
            }
        });
    }
    // Wait until the sessions hold version 0.
    let mut held: HashMap<u64, Vec<Instant>> = HashMap::new();
    let deadline = Instant::now() + Duration::from_secs(20);
    while held.get(&0).map_or(0, Vec::len) < 10 {
        let (v, t) = tokio::time::timeout_at(deadline.into(), rx.recv())
            .await?
            .context("sessions ended")?;
        held.entry(v).or_default().push(t);
    }
    // The learner's own channel tells the instant each version is published.
    let mut own = l.service.weights_watch();
    own.borrow_and_update();
    let small = sample_transitions().slice(0..20);
    let mut lat = Vec::new();
    let pusher = sec.transport(&Identity::actor(&bench_actor(0)))?;
    let mut c = LearnerClient::new(pusher.channel(&laddr, &Identity::learner("A"))?);
    for k in 0..versions {
        c.push_episode(tokio_stream::iter(convert::chunks(
            "A",
            &format!("lat-{k}"),
            k as u64,
            &small,
        )))
        .await?;
        own.changed().await?;
        let published = Instant::now();
        let version = own.borrow_and_update().version;
        let mut got = 0;
        while got < 10 {
            let (v, t) = tokio::time::timeout(Duration::from_secs(10), rx.recv())
                .await?
                .context("sessions ended")?;
            if v == version {
                got += 1;
                if got == 10 {
                    lat.push(t.saturating_duration_since(published).as_secs_f64() * 1e3);
                }
            }
        }
    }
    lat.sort_by(f64::total_cmp);
    println!(
        "service publish [{}, {note}]: learner publishes -> 10 actor sessions hold it: median {:.2} ms, p90 {:.2} ms, max {:.2} ms over {} versions (target: p90 < 10 ms)",
        sec.name(),
        lat[lat.len() / 2],
        lat[lat.len() * 9 / 10],
        lat[lat.len() - 1],
        lat.len()
    );
    Ok(())
}

fn actor_binary() -> anyhow::Result<PathBuf> {
    let me = std::env::current_exe()?;
    let p = me.with_file_name("skysep-actor");
    anyhow::ensure!(
        p.exists(),
        "{} not found: build it with `cargo build --release --workspace --bins` (./run.sh does)",
        p.display()
    );
    Ok(p)
}

/// Waits for `finished`, failing as soon as one of `kids` exits before it: an actor that died
/// (a panic at start, a flag it refused) would otherwise leave the bench waiting for
/// episodes nobody runs.
async fn until_finished_or_an_actor_exits(
    finished: impl std::future::Future<Output = ()>,
    kids: &mut [tokio::process::Child],
) -> anyhow::Result<()> {
    tokio::pin!(finished);
    let mut tick = tokio::time::interval(Duration::from_millis(100));
    loop {
        tokio::select! {
            () = &mut finished => return Ok(()),
            _ = tick.tick() => {
                for (i, k) in (0u32..).zip(kids.iter_mut()) {
                    if let Some(status) = k.try_wait()? {
                        anyhow::bail!(
                            "{} exited ({status}) before the bench's episodes finished; its log is above",
                            bench_actor(i)
                        );
                    }
                }
            }
        }
    }
}

/// Episodes per second through `n` actor processes (A's weights private if `private`).
async fn actors(
    sec: &Sec,
    n: u32,
    slots: u32,
    episodes: u64,
    journal: bool,
    private_groups: Option<u32>,
    pollers: Option<u32>,
) -> anyhow::Result<f64> {
    let private = private_groups.is_some();
    let stop = CancellationToken::new();
    let _g = stop.clone().drop_guard();
    let dir = std::env::temp_dir().join(format!("skysep-bench-journal-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let out = journal.then(|| dir.clone());
    let coord = coordinator(
        sec,
        episodes,
        PolicyKind::Ppoa2c,
        out,
        private,
        pollers.is_some(),
        &stop,
    )
    .await?;
    let caddr = format!("http://{}", coord.addr);
    // Learners accept and count but do not train, so the figure is the actors' (and, for a
    // private A, its learner's Act).
    let la = start_learner(sec, "A", false, Some(caddr.clone()), private, &stop).await?;
    let _lb = start_learner(sec, "B", false, Some(caddr.clone()), false, &stop).await?;
    let bin = actor_binary()?;
    let cpu0 = process_cpu_s();
    let polls = Arc::new(std::sync::Mutex::new(Vec::<(f64, f64)>::new()));
    if let Some(http) = coord.metrics_addr {
        for _ in 0..pollers.unwrap_or(0) {
            tokio::spawn(poll_like_a_page(http, Arc::clone(&polls), stop.clone()));
        }
    }
    let t0 = Instant::now();
    let mut kids = Vec::new();
    for i in 0..n {
        kids.push(
            tokio::process::Command::new(&bin)
                .args([
                    "--coordinator",
                    &caddr,
                    "--id",
                    &bench_actor(i),
                    "--slots",
                    &slots.to_string(),
                    "--act-groups",
                    &private_groups.unwrap_or(1).to_string(),
                ])
                .args(sec.actor_flags(&bench_actor(i)))
                .args(
                    ACT_STREAM_ONLY
                        .load(Ordering::Relaxed)
                        .then_some("--act-stream-only"),
                )
                .env("RUST_LOG", "warn")
                .kill_on_drop(true)
                .spawn()?,
        );
    }
    until_finished_or_an_actor_exits(coord.service.wait_finished(), &mut kids).await?;
    let dt = t0.elapsed().as_secs_f64();
    for mut k in kids {
        let _ = tokio::time::timeout(Duration::from_secs(5), k.wait()).await;
    }
    let steps: u64 = coord
        .service
        .finished()
        .iter()
        .map(|f| {
            f.record
                .fleets
                .iter()
                .map(|x| x.aircraft_steps)
                .sum::<u64>()
        })
        .sum();
    let _ = std::fs::remove_dir_all(&dir);
    let cpu = process_cpu_s() - cpu0;
    match pollers {
        None => {}
        Some(0) => println!(
            "service dashboard [{}]: {n} actor process(es), dashboard served, no page open: {:.1} episodes/s, coordinator process CPU {cpu:.2} s over {dt:.1} s",
            sec.name(),
            episodes as f64 / dt,
        ),
        Some(pages) => {
            let p = polls.lock().map(|p| p.clone()).unwrap_or_default();
            let state: Vec<f64> = p.iter().map(|x| x.0).collect();
            let latest: Vec<f64> = p.iter().map(|x| x.1).filter(|&x| x > 0.0).collect();
            println!(
                "service dashboard [{}]: {n} actor process(es), {pages} page(s) open (each polls /api/state every 2 s and /api/latest on a new episode): {:.1} episodes/s, coordinator process CPU {cpu:.2} s over {dt:.1} s; {} polls, /api/state median {:.1} ms, /api/latest (re-simulation) median {:.1} ms",
                sec.name(),
                episodes as f64 / dt,
                state.len(),
                median(state),
                median(latest)
            );
        }
    }
    let with = match (journal, private_groups) {
        (true, _) => ", journal fsync'd per episode".to_string(),
        (false, Some(0)) => ", A private (its learner decides through Act; rollout threads as the slots say, plus spare cores)".to_string(),
        (false, Some(g)) => format!(
            ", A private (its learner decides through Act; {g} rollout thread(s) step the slots' episodes)"
        ),
        (false, None) => String::new(),
    };
    println!(
        "service actors [{}]: {n} actor process(es), {slots} slot(s) each{with}: {:.1} episodes/s, {:.0} transitions/s streamed ({episodes} episodes of untrained PPOA2C(X)+PPOA2C(Y), {:.0} aircraft-steps each, {dt:.1} s)",
        sec.name(),
        episodes as f64 / dt,
        steps as f64 / dt,
        steps as f64 / episodes.max(1) as f64
    );
    if private {
        let (decisions, requests, forwards, rows) = la.service.act_counters();
        let f = forwards.max(1) as f64;
        println!(
            "service act batches [{}]: {n} actor process(es) x {slots} slots: learner A decided {decisions} episode steps, sent in {requests} requests ({:.1} steps each), in {forwards} forwards: {:.1} steps, {:.1} aircraft per forward; a slot takes {:.0} µs per episode step (simulation and round trip)",
            sec.name(),
            decisions as f64 / requests.max(1) as f64,
            decisions as f64 / f,
            rows as f64 / f,
            1e6 * dt * f64::from(slots * n) / decisions.max(1) as f64
        );
    }
    Ok(episodes as f64 / dt)
}

/// Round trips of `Act` on a quiet learner: one stream, then eight at once, each step the
/// 10 aircraft of a typical decision.
async fn act_latency(sec: &Sec, steps: u32) -> anyhow::Result<()> {
    let stop = CancellationToken::new();
    let _g = stop.clone().drop_guard();
    let l = start_learner(sec, "A", false, None, true, &stop).await?;
    let addr = format!("http://{}", l.addr);
    let t = sec.transport(&Identity::actor(&bench_actor(0)))?;
    let rows = sample_transitions().slice(0..10);
    let step = |k: u32| v1::ActRequest {
        step: vec![v1::ActStep {
            handle: 0,
            step: k,
            features: skysep_sim::model::FEATURES as u32,
            own: rows.own.clone(),
            intruder_counts: rows.intruder_counts.clone(),
            intruders: rows.intruders.clone(),
            aircraft: (0..10).collect(),
        }],
        ..Default::default()
    };
    for streams in [1usize, 8] {
        let before = l.service.act_counters();
        let mut tasks = Vec::new();
        for s in 0..streams {
            let ch = t.channel(&addr, &Identity::learner("A"))?;
            let reqs: Vec<v1::ActRequest> = (0..steps).map(step).collect();
            tasks.push(tokio::spawn(async move {
                let (tx, rx) = tokio::sync::mpsc::channel(2);
                tx.send(v1::ActRequest {
                    open: vec![v1::ActOpen {
                        handle: 0,
                        fleet: "A".into(),
                        // One open per episode id (docs/privacy.md): each leg's own ids.
                        episode_id: format!("bench-act-{streams}-{s}"),
                        ticket: None,
                        seed: s as u64,
                        sample: true,
                        min_version: 0,
                    }],
                    ..Default::default()
                })
                .await?;
                let mut inbound = LearnerClient::new(ch)
                    .act(tokio_stream::wrappers::ReceiverStream::new(rx))
                    .await?
                    .into_inner();
                inbound.message().await?.context("no opened")?;
                let mut lat = Vec::with_capacity(reqs.len());
                for r in reqs {
                    let t0 = Instant::now();
                    tx.send(r).await?;
                    inbound.message().await?.context("no decision")?;
                    lat.push(t0.elapsed().as_secs_f64() * 1e6);
                }
                anyhow::Ok(lat)
            }));
        }
        let mut lat = Vec::new();
        for t in tasks {
            lat.extend(t.await??);
        }
        let after = l.service.act_counters();
        lat.sort_by(f64::total_cmp);
        let batches = (after.2 - before.2).max(1) as f64;
        println!(
            "service act [{}]: {streams} stream(s) of one episode each, 10 aircraft per step: round trip median {:.0} µs, p90 {:.0} µs over {} steps; {:.2} steps per forward",
            sec.name(),
            lat[lat.len() / 2],
            lat[lat.len() * 9 / 10],
            lat.len(),
            (after.0 - before.0) as f64 / batches
        );
    }
    if let Transport::Tls(files) = &t {
        // The same lone episode over the Act connection (what actors use under TLS), over
        // TCP and, where the learner has one, over its Unix socket.
        let socket = l.act_socket.as_ref().map(|p| p.display().to_string());
        let ways = [
            Some((None, "TCP")),
            socket.as_deref().map(|p| (Some(p), "Unix socket")),
        ];
        for (socket, via) in ways.into_iter().flatten() {
            let mut c =
                skysep_node::act_wire::connect(files, &addr, &Identity::learner("A"), socket)
                    .await
                    .map_err(anyhow::Error::msg)?
                    .context("the learner did not offer the Act connection")?;
            let open = v1::ActRequest {
                open: vec![v1::ActOpen {
                    handle: 0,
                    fleet: "A".into(),
                    episode_id: format!("bench-act-connection-{via}"),
                    ticket: None,
                    seed: 0,
                    sample: true,
                    min_version: 0,
                }],
                ..Default::default()
            };
            let (mut out, mut inb) = (Vec::new(), Vec::new());
            let mut lat = Vec::new();
            for (k, r) in std::iter::once(open)
                .chain((0..steps).map(step))
                .enumerate()
            {
                let t0 = Instant::now();
                skysep_node::act_wire::write_frame(&mut c, &r, &mut out).await?;
                anyhow::ensure!(
                    skysep_node::act_wire::read_frame(
                        &mut c,
                        skysep_proto::MAX_MESSAGE_BYTES,
                        &mut inb
                    )
                    .await?,
                    "the learner ended the Act connection"
                );
                let f = <v1::ActFrame as prost::Message>::decode(&inb[..])?;
                anyhow::ensure!(f.response.is_some(), "Act connection ended: {:?}", f.end);
                if k > 0 {
                    lat.push(t0.elapsed().as_secs_f64() * 1e6);
                }
            }
            lat.sort_by(f64::total_cmp);
            println!(
                "service act [tls, Act connection over {via}]: 1 episode, 10 aircraft per step: round trip median {:.0} µs, p90 {:.0} µs over {} steps",
                lat[lat.len() / 2],
                lat[lat.len() * 9 / 10],
                lat.len()
            );
        }
    }
    Ok(())
}

/// CPU seconds (user + system) this process has used.
fn process_cpu_s() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else {
        return f64::NAN;
    };
    // Fields after the parenthesised command name: utime and stime are the 12th and 13th.
    let after = stat.rsplit(')').next().unwrap_or_default();
    let f: Vec<&str> = after.split_whitespace().collect();
    let ticks = |i: usize| {
        f.get(i)
            .and_then(|x| x.parse::<f64>().ok())
            .unwrap_or(f64::NAN)
    };
    (ticks(11) + ticks(12)) / 100.0
}

/// One GET on `addr`; the time to the whole answer, milliseconds.
async fn get_ms(addr: SocketAddr, path: &str) -> anyhow::Result<(f64, String)> {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let t = Instant::now();
    let mut s = tokio::net::TcpStream::connect(addr).await?;
    s.write_all(
        format!("GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n").as_bytes(),
    )
    .await?;
    let mut body = Vec::new();
    s.read_to_end(&mut body).await?;
    Ok((
        t.elapsed().as_secs_f64() * 1e3,
        String::from_utf8_lossy(&body).into_owned(),
    ))
}

/// What an open dashboard page asks the coordinator: `/api/state` every 2 s, and
/// `/api/latest` whenever the latest episode changed. Records (state ms, latest ms or 0).
async fn poll_like_a_page(
    addr: SocketAddr,
    out: Arc<std::sync::Mutex<Vec<(f64, f64)>>>,
    stop: CancellationToken,
) {
    let mut latest_id = String::new();
    loop {
        if let Ok((ms, body)) = get_ms(addr, "/api/state").await {
            let v: serde_json::Value = body
                .split_once("\r\n\r\n")
                .and_then(|(_, b)| serde_json::from_str(b).ok())
                .unwrap_or_default();
            let id = v["latest_episode"]["id"]
                .as_str()
                .unwrap_or_default()
                .to_string();
            let mut latest_ms = 0.0;
            if !id.is_empty() && id != latest_id {
                latest_id = id;
                latest_ms = get_ms(addr, "/api/latest").await.map_or(0.0, |r| r.0);
            }
            if let Ok(mut o) = out.lock() {
                o.push((ms, latest_ms));
            }
        }
        tokio::select! {
            _ = tokio::time::sleep(Duration::from_secs(2)) => {}
            _ = stop.cancelled() => return,
        }
    }
}

/// `skysep bench dashboard`: episodes/s and the coordinator's CPU with no page and with
/// `pages` pages open, 1 and 2 actor processes, plaintext (docs/observability.md).
pub fn dashboard(pages: u32, episodes: u64) -> anyhow::Result<()> {
    tch::set_num_threads(1);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    rt.block_on(async {
        let sec = Sec {
            pki: None,
            act_sockets: None,
        };
        for n in [1, 2] {
            let without = actors(&sec, n, 1, episodes, false, None, Some(0)).await?;
            let with = actors(&sec, n, 1, episodes, false, None, Some(pages.max(1))).await?;
            println!(
                "service dashboard [plaintext]: {n} actor process(es): with {} page(s) open {:.1} episodes/s, without {:.1} ({:.1} % of it)",
                pages.max(1),
                with,
                without,
                100.0 * with / without
            );
        }
        anyhow::Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spawn(program: &str, args: &[&str]) -> tokio::process::Child {
        tokio::process::Command::new(program)
            .args(args)
            .kill_on_drop(true)
            .spawn()
            .expect("spawn")
    }

    #[tokio::test]
    async fn the_bench_fails_naming_an_actor_that_exited_instead_of_waiting_for_its_episodes() {
        let mut kids = vec![spawn("sleep", &["30"]), spawn("sh", &["-c", "exit 3"])];
        let e = tokio::time::timeout(
            Duration::from_secs(20),
            until_finished_or_an_actor_exits(std::future::pending(), &mut kids),
        )
        .await
        .expect("an error, not a wait")
        .expect_err("the second actor exited");
        let msg = e.to_string();
        assert!(msg.contains("bench-actor-1") && msg.contains('3'), "{msg}");
        // While they all run, the campaign's end is what it waits for.
        let mut kids = vec![spawn("sleep", &["30"])];
        until_finished_or_an_actor_exits(async {}, &mut kids)
            .await
            .expect("finished");
    }
}
