//! The learner service in process, on an ephemeral loopback port: what its counters say
//! after faults.

#![allow(clippy::unwrap_used)]

use std::time::{Duration, Instant};

use skysep_learner::node::{self, NodeAddrs};
use skysep_learner::service::LearnerSettings;
use skysep_learner::{PpoConfig, Trainer};
use skysep_proto::convert;
use skysep_proto::v1::learner_client::LearnerClient;
use skysep_sim::model::NetSpec;
use skysep_sim::trajectory::Transitions;
use tch::Device;
use tokio_util::sync::CancellationToken;

/// One episode of `n` transitions, in 10 flights.
fn episode(n: usize) -> Transitions {
    let mut t = Transitions::default();
    for k in 0..n {
        let intr = vec![[0.2, 0.1, -0.3, 0.0]; k % 3];
        t.push(
            (k * 10 / n) as u32,
            &[0.5, 0.1, 0.0, 0.0],
            &intr,
            (k % 3) as u8,
            -1.1,
            0.0,
            -0.01,
        );
    }
    t
}

/// A fresh fleet learner on an ephemeral loopback port, registering with `coordinator` if
/// given.
async fn start(
    settings: LearnerSettings,
    coordinator: Option<String>,
    stop: &CancellationToken,
) -> node::LearnerNode {
    let trainer = Trainer::new(NetSpec::default(), PpoConfig::default(), 0, Device::Cpu);
    let addrs = NodeAddrs {
        listen: "127.0.0.1:0".parse().unwrap(),
        advertise: None,
        coordinator,
        metrics: None,
        transport: skysep_node::tls::Transport::Insecure,
        health: None,
        act_socket_dir: None,
    };
    node::start(trainer, settings, addrs, stop.clone())
        .await
        .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cancelled_pushes_waiting_on_a_full_queue_leave_no_queued_count_behind() {
    tch::set_num_threads(1);
    let stop = CancellationToken::new();
    let _g = stop.clone().drop_guard();
    let settings = LearnerSettings {
        fleet: "A".into(),
        queue: 1,
        max_policy_lag: u64::MAX / 2,
        ..Default::default()
    };
    let l = start(settings, None, &stop).await;
    let addr = format!("http://{}", l.addr);
    // Eight large episodes at once: one trains, one waits in the queue (capacity 1), the rest
    // wait for room, holding their streams open; then every client gives up.
    let ep = episode(6000);
    let mut pushes = Vec::new();
    for e in 0..8 {
        let chunks = convert::chunks("A", &format!("e{e}"), 0, &ep);
        let addr = addr.clone();
        pushes.push(tokio::spawn(async move {
            let mut c = LearnerClient::new(skysep_node::client::channel(&addr).unwrap());
            c.push_episode(tokio_stream::iter(chunks)).await
        }));
    }
    let t0 = Instant::now();
    while l.service.queued() < 3 {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "pushes never queued up"
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    pushes.iter().for_each(|p| p.abort());
    // Whatever was handed to training is trained; the cancelled rest must not stay counted.
    let t0 = Instant::now();
    while l.service.queued() > 0 {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "queued stuck at {} after the pushes were cancelled",
            l.service.queued()
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let trained = l.service.updates().len();
    assert!(
        trained < 8,
        "no push was cancelled while waiting; the test proved nothing"
    );
    assert_eq!(l.service.version(), trained as u64);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_learner_whose_checkpoints_fail_reports_not_serving_and_stops_with_the_reason() {
    use tonic_health::pb::health_check_response::ServingStatus;
    use tonic_health::pb::{HealthCheckRequest, health_client::HealthClient};
    tch::set_num_threads(1);
    let stop = CancellationToken::new();
    let _g = stop.clone().drop_guard();
    // A path under /dev/null cannot be created, for root too: every checkpoint fails, as on
    // a full or lost volume.
    let settings = LearnerSettings {
        fleet: "A".into(),
        checkpoint: Some("/dev/null/A.safetensors".into()),
        checkpoint_every: 1,
        max_policy_lag: u64::MAX / 2,
        ..Default::default()
    };
    let l = start(settings, None, &stop).await;
    let addr = format!("http://{}", l.addr);
    let ch = skysep_node::client::channel(&addr).unwrap();
    let status = |ch| async move {
        HealthClient::new(ch)
            .check(HealthCheckRequest {
                service: String::new(),
            })
            .await
            .map(|r| r.into_inner().status)
    };
    assert_eq!(
        status(ch.clone()).await.unwrap(),
        ServingStatus::Serving as i32
    );
    let mut c = LearnerClient::new(ch.clone());
    c.push_episode(tokio_stream::iter(convert::chunks(
        "A",
        "e0",
        0,
        &episode(600),
    )))
    .await
    .unwrap();
    // The first update's checkpoint fails: health says so while the process still answers.
    let t0 = Instant::now();
    loop {
        match status(ch.clone()).await {
            Ok(s) if s == ServingStatus::NotServing as i32 => break,
            Ok(_) => {}
            Err(e) => panic!("health stopped answering before it said NOT_SERVING: {e}"),
        }
        assert!(t0.elapsed() < Duration::from_secs(20), "never NOT_SERVING");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    // Then it stops on its own, with the reason, within the grace.
    let done = tokio::time::timeout(Duration::from_secs(20), l.done).await;
    let err = done
        .expect("no exit 20 s after the failure")
        .unwrap()
        .unwrap_err();
    let msg = format!("{err:#}");
    assert!(
        msg.contains("training stopped") && msg.contains("dev/null"),
        "{msg}"
    );
    assert!(
        stop.is_cancelled(),
        "the process-wide token must stop the rest"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_swapped_in_learner_owns_its_fleet_and_the_old_one_stops_registering() {
    use skysep_coordinator::{CampaignSpec, Company, Pairing};
    use skysep_proto::v1::coordinator_client::CoordinatorClient;
    use skysep_sim::policy::PolicyKind;
    tch::set_num_threads(1);
    let stop = CancellationToken::new();
    let _g = stop.clone().drop_guard();
    let company = |name: &str, policy, config: &str| Company::new(name, policy, config);
    let campaign = CampaignSpec {
        scenario: None,
        episodes: 0,
        eval_episodes: 0,
        seed: 0,
        pairing: Pairing::Fixed,
        lockstep: false,
        lease_s: 60,
        fairness: 0.0,
        fleets: vec![
            company("A", PolicyKind::RuleBased, "X"),
            company("B", PolicyKind::Ppoa2c, "Y"),
        ],
    };
    let sc = std::sync::Arc::new(skysep_sim::Scenario::frisco());
    let coord =
        skysep_coordinator::node::start_local(campaign, sc, None, Default::default(), stop.clone())
            .await
            .unwrap();
    let caddr = format!("http://{}", coord.addr);
    let b = || LearnerSettings {
        fleet: "B".into(),
        config: "Y".into(),
        ..Default::default()
    };
    let owner = |caddr: String| async move {
        let mut c = CoordinatorClient::new(skysep_node::client::channel(&caddr).unwrap());
        let st = c
            .status(skysep_proto::v1::StatusRequest {})
            .await
            .unwrap()
            .into_inner();
        st.learners
            .into_iter()
            .find(|l| l.fleet == "B")
            .map(|l| (l.address, l.generation))
    };
    let wait_owner = |want: String| {
        let caddr = caddr.clone();
        async move {
            let t0 = Instant::now();
            loop {
                if let Some((a, g)) = owner(caddr.clone()).await
                    && a == want
                {
                    return g;
                }
                assert!(
                    t0.elapsed() < Duration::from_secs(20),
                    "{want} never owned B"
                );
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
        }
    };
    let old = start(b(), Some(caddr.clone()), &stop).await;
    wait_owner(format!("http://{}", old.addr)).await;
    // The swap: a new learner of B starts while the old one still runs (and re-registers
    // every 2 s).
    let new = start(b(), Some(caddr.clone()), &stop).await;
    let new_addr = format!("http://{}", new.addr);
    let g = wait_owner(new_addr.clone()).await;
    let t0 = Instant::now();
    while !old.service.superseded() {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "the old learner never learned it"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    // Past two more registration periods the owner has not flipped back.
    tokio::time::sleep(node::REGISTER_EVERY * 2 + Duration::from_millis(500)).await;
    assert_eq!(owner(caddr.clone()).await, Some((new_addr, g)));
    assert!(!new.service.superseded());
}

/// Fleet A's learner with `limits` (any policy lag accepted), its address, and the guard that
/// stops it.
async fn start_limited(
    limits: skysep_learner::service::LearnerLimits,
    train: bool,
) -> (node::LearnerNode, String, tokio_util::sync::DropGuard) {
    tch::set_num_threads(1);
    let stop = CancellationToken::new();
    let settings = LearnerSettings {
        fleet: "A".into(),
        max_policy_lag: u64::MAX / 2,
        limits,
        train,
        ..Default::default()
    };
    let l = start(settings, None, &stop).await;
    let addr = format!("http://{}", l.addr);
    (l, addr, stop.drop_guard())
}

/// The first chunk of episode `id` of fleet A, marked not last: a push that will never end.
fn first_chunk(id: &str, ep: &Transitions) -> Vec<skysep_proto::v1::TrajectoryChunk> {
    let mut chunks = convert::chunks("A", id, 0, ep);
    chunks.truncate(1);
    chunks[0].last = false;
    chunks
}

/// Opens a push of `chunks` that then neither sends more nor ends.
fn hanging_push(
    addr: &str,
    chunks: Vec<skysep_proto::v1::TrajectoryChunk>,
) -> (
    tokio::task::JoinHandle<Result<(), tonic::Status>>,
    tokio::sync::mpsc::Sender<skysep_proto::v1::TrajectoryChunk>,
) {
    let (tx, rx) = tokio::sync::mpsc::channel(chunks.len().max(1));
    for c in chunks {
        tx.try_send(c).unwrap();
    }
    let addr = addr.to_string();
    let h = tokio::spawn(async move {
        let mut c = LearnerClient::new(skysep_node::client::channel(&addr).unwrap())
            .max_encoding_message_size(64 << 20);
        c.push_episode(tokio_stream::wrappers::ReceiverStream::new(rx))
            .await
            .map(|_| ())
    });
    (h, tx)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flood_of_never_finishing_pushes_is_bounded_and_dropped_and_real_pushes_still_land() {
    use skysep_learner::service::LearnerLimits;
    // The idle timeout is far longer than the flood takes, so no slot frees while it lasts
    // and the counts do not depend on the machine's speed: whichever eight arrive first hold
    // the eight slots, and every other push is refused at once.
    let limits = LearnerLimits {
        inflight_pushes: 8,
        stream_idle: Duration::from_secs(60),
        ..Default::default()
    };
    let (_l, addr, _g) = start_limited(limits, true).await;
    let ep = episode(400);
    // 40 pushes that send their first chunk and then hang.
    let mut flood = Vec::new();
    for e in 0..40 {
        flood.push(hanging_push(&addr, first_chunk(&format!("flood-{e}"), &ep)));
    }
    // 32 refusals come back; the eight holding slots stay open.
    let t0 = Instant::now();
    while flood.iter().filter(|(h, _)| h.is_finished()).count() < 32 {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "only {} of the 32 pushes beyond the limit were answered",
            flood.iter().filter(|(h, _)| h.is_finished()).count()
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let (refused, held): (Vec<_>, Vec<_>) = flood.into_iter().partition(|(h, _)| h.is_finished());
    assert_eq!((refused.len(), held.len()), (32, 8));
    for (h, _tx) in refused {
        let st = h.await.unwrap().unwrap_err();
        assert_eq!(st.code(), tonic::Code::ResourceExhausted, "{st:?}");
        assert!(st.message().contains("--max-inflight-pushes"), "{st:?}");
    }
    // The eight held pushes end without their last chunk: each is refused, nothing is
    // committed, and their slots are released.
    for (h, tx) in held {
        drop(tx);
        let r = tokio::time::timeout(Duration::from_secs(10), h).await;
        let st = r
            .expect("an ended push was never answered")
            .unwrap()
            .unwrap_err();
        assert_ne!(st.code(), tonic::Code::ResourceExhausted, "{st:?}");
    }
    // The slots are free again: a real episode is committed and trained on.
    let mut c = LearnerClient::new(skysep_node::client::channel(&addr).unwrap());
    let r = c
        .push_episode(tokio_stream::iter(convert::chunks("A", "real", 0, &ep)))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.transitions, 400);
    let info = c
        .info(skysep_proto::v1::InfoRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(info.episodes_accepted, 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_push_that_stops_sending_is_dropped_after_the_idle_timeout_and_frees_its_slot() {
    use skysep_learner::service::LearnerLimits;
    let limits = LearnerLimits {
        inflight_pushes: 1,
        stream_idle: Duration::from_secs(1),
        ..Default::default()
    };
    let (_l, addr, _g) = start_limited(limits, false).await;
    let ep = episode(400);
    let t0 = Instant::now();
    let (h, _tx) = hanging_push(&addr, first_chunk("idle", &ep));
    // No upper bound on when (a loaded machine may be late); a generous one on never.
    let st = tokio::time::timeout(Duration::from_secs(30), h)
        .await
        .expect("an idle push was never dropped")
        .unwrap()
        .unwrap_err();
    assert_eq!(st.code(), tonic::Code::DeadlineExceeded, "{st:?}");
    assert!(st.message().contains("--stream-idle-s"), "{st:?}");
    assert!(
        t0.elapsed() >= Duration::from_secs(1),
        "dropped before the timeout"
    );
    // The one slot is free again.
    let mut c = LearnerClient::new(skysep_node::client::channel(&addr).unwrap());
    let r = c
        .push_episode(tokio_stream::iter(convert::chunks("A", "real", 0, &ep)))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.transitions, 400);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn open_pushes_hold_at_most_the_memory_budget_and_watchers_and_ids_are_bounded() {
    use skysep_learner::service::LearnerLimits;
    let limits = LearnerLimits {
        inflight_bytes: 1 << 20,
        stream_idle: Duration::from_secs(1),
        weight_watchers: 2,
        remembered_ids: 5,
        ..Default::default()
    };
    let (l, addr, _g) = start_limited(limits, false).await;
    // ~2.6 MiB of chunks in one push that never ends: past 1 MiB the next chunk waits for
    // room, and then the push is refused.
    let mut chunks = convert::chunks("A", "big", 0, &episode(48_000));
    chunks.last_mut().unwrap().last = false;
    let (h, _tx) = hanging_push(&addr, chunks);
    let st = tokio::time::timeout(Duration::from_secs(10), h)
        .await
        .unwrap()
        .unwrap()
        .unwrap_err();
    assert_eq!(st.code(), tonic::Code::ResourceExhausted, "{st:?}");
    assert!(
        st.message().contains("--max-inflight-bytes"),
        "{}",
        st.message()
    );
    // Its memory is released: a real episode fits.
    let mut c = LearnerClient::new(skysep_node::client::channel(&addr).unwrap());
    c.push_episode(tokio_stream::iter(convert::chunks(
        "A",
        "small",
        0,
        &episode(100),
    )))
    .await
    .unwrap();
    // Two watchers at most; a third is refused until one leaves.
    let w1 = c
        .watch_weights(skysep_proto::v1::WatchWeightsRequest {})
        .await
        .unwrap();
    // WatchVersion streams count against the same bound.
    let w2 = c
        .watch_version(skysep_proto::v1::WatchVersionRequest {})
        .await
        .unwrap();
    let third = c
        .watch_weights(skysep_proto::v1::WatchWeightsRequest {})
        .await
        .unwrap_err();
    assert_eq!(third.code(), tonic::Code::ResourceExhausted, "{third:?}");
    assert!(
        third.message().contains("--max-weight-watchers"),
        "{third:?}"
    );
    let fourth = c
        .watch_version(skysep_proto::v1::WatchVersionRequest {})
        .await
        .unwrap_err();
    assert_eq!(fourth.code(), tonic::Code::ResourceExhausted, "{fourth:?}");
    drop(w1);
    let mut ok = false;
    for _ in 0..100 {
        if c.watch_weights(skysep_proto::v1::WatchWeightsRequest {})
            .await
            .is_ok()
        {
            ok = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert!(ok, "a watcher slot was not given back");
    drop(w2);
    // Remembered ids stay within their bound.
    for e in 0..12 {
        c.push_episode(tokio_stream::iter(convert::chunks(
            "A",
            &format!("id-{e}"),
            0,
            &episode(8),
        )))
        .await
        .unwrap();
    }
    // Exactly the last five are remembered: the newest is still refused as a duplicate, the
    // oldest was forgotten (without tickets nothing else refuses its replay).
    assert_eq!(l.service.remembered_ids(), 5);
    let push = |id: &str| {
        let mut c = c.clone();
        let chunks = convert::chunks("A", id, 0, &episode(8));
        async move { c.push_episode(tokio_stream::iter(chunks)).await }
    };
    let dup = push("id-11").await.unwrap_err();
    assert_eq!(dup.code(), tonic::Code::AlreadyExists, "{dup:?}");
    push("id-0").await.unwrap();
    assert_eq!(l.service.remembered_ids(), 5);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_caller_gets_at_most_its_calls_and_a_connection_at_most_its_streams() {
    use skysep_learner::service::LearnerLimits;
    use skysep_proto::v1::{InfoRequest, WatchWeightsRequest};
    let limits = LearnerLimits {
        calls_per_identity: 3,
        streams_per_connection: 2,
        ..Default::default()
    };
    let (_l, addr, _g) = start_limited(limits, false).await;
    let client = || LearnerClient::new(skysep_node::client::channel(&addr).unwrap());
    // Two streams fill one connection; a third call on it waits for one to end.
    let mut one = client();
    let w1 = one.watch_weights(WatchWeightsRequest {}).await.unwrap();
    let _w2 = one.watch_weights(WatchWeightsRequest {}).await.unwrap();
    let mut third = one.clone();
    let waiting = tokio::spawn(async move { third.info(InfoRequest {}).await });
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert!(
        !waiting.is_finished(),
        "a third stream ran on a full connection"
    );
    drop(w1);
    let r = tokio::time::timeout(Duration::from_secs(5), waiting)
        .await
        .expect("the waiting call never ran")
        .unwrap();
    assert!(r.is_ok(), "{r:?}");
    // The same caller (one IP, plaintext) on other connections: with three calls open, a
    // fourth is refused until one ends.
    let mut other = client();
    let _w3 = other.watch_weights(WatchWeightsRequest {}).await.unwrap();
    let _w4 = other.watch_weights(WatchWeightsRequest {}).await.unwrap();
    let mut other = client();
    let refused = other.info(InfoRequest {}).await.unwrap_err();
    assert_eq!(
        refused.code(),
        tonic::Code::ResourceExhausted,
        "{refused:?}"
    );
    assert!(refused.message().contains("--max-calls-per-identity"));
    drop(_w2);
    let mut ok = false;
    for _ in 0..100 {
        if other.info(InfoRequest {}).await.is_ok() {
            ok = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert!(ok, "the caller's call count was not given back");
}

/// Fleet A's learner with private weights and `settings`' limits, a client of it, and the
/// guard that stops it.
async fn private_learner(
    settings: LearnerSettings,
) -> (
    node::LearnerNode,
    LearnerClient<tonic::transport::Channel>,
    tokio_util::sync::DropGuard,
) {
    tch::set_num_threads(1);
    let stop = CancellationToken::new();
    let settings = LearnerSettings {
        fleet: "A".into(),
        private: true,
        ..settings
    };
    let l = start(settings, None, &stop).await;
    let c = LearnerClient::connect(format!("http://{}", l.addr))
        .await
        .unwrap();
    (l, c, stop.drop_guard())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn act_refuses_a_bad_episode_with_its_status_keeps_the_others_and_ends_a_silent_stream() {
    use skysep_proto::v1;
    use tonic::Code;
    let (_l, mut c, _g) = private_learner(LearnerSettings {
        limits: skysep_learner::service::LearnerLimits {
            stream_idle: Duration::from_secs(1),
            ..Default::default()
        },
        act: skysep_learner::act::ActLimits {
            version_wait: Duration::from_millis(300),
            ..Default::default()
        },
        ..Default::default()
    })
    .await;
    let open = |handle: u32, fleet: &str, min_version: u64| v1::ActOpen {
        handle,
        fleet: fleet.into(),
        episode_id: format!("e{handle}"),
        ticket: None,
        seed: 1,
        sample: true,
        min_version,
    };
    let step = |handle: u32, step: u32, x: f32| v1::ActStep {
        handle,
        step,
        features: 4,
        own: vec![x, 0.1, 0.2, 0.0],
        intruder_counts: vec![0],
        intruders: vec![],
        aircraft: vec![0],
    };
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let mut s = c
        .act(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    let codes = |r: &v1::ActResponse| -> Vec<(u32, Code)> {
        r.refused
            .iter()
            .map(|x| (x.handle, Code::from(x.code)))
            .collect()
    };
    // One good open; another fleet's and a version never reached are refused, each alone.
    tx.send(v1::ActRequest {
        open: vec![open(1, "A", 0), open(2, "B", 0), open(3, "A", 99)],
        ..Default::default()
    })
    .await
    .unwrap();
    let r = s.message().await.unwrap().unwrap();
    assert_eq!(r.opened.len(), 1);
    assert_eq!(r.opened[0].handle, 1);
    assert_eq!(
        codes(&r),
        vec![(2, Code::PermissionDenied), (3, Code::FailedPrecondition)]
    );
    // A good step is decided; a step of an episode not open and an out-of-range feature
    // refuse their episodes only.
    tx.send(v1::ActRequest {
        open: vec![open(4, "A", 0)],
        step: vec![step(1, 0, 0.5), step(9, 0, 0.5)],
        ..Default::default()
    })
    .await
    .unwrap();
    let r = s.message().await.unwrap().unwrap();
    assert_eq!(r.decision.len(), 1);
    assert_eq!((r.decision[0].handle, r.decision[0].actions.len()), (1, 1));
    assert_eq!(codes(&r), vec![(9, Code::InvalidArgument)]);
    tx.send(v1::ActRequest {
        step: vec![step(4, 0, 65.0), step(1, 5, 0.5)],
        ..Default::default()
    })
    .await
    .unwrap();
    let r = s.message().await.unwrap().unwrap();
    assert!(r.decision.is_empty());
    assert_eq!(
        codes(&r),
        vec![(4, Code::InvalidArgument), (1, Code::InvalidArgument)]
    );
    assert!(r.refused[0].message.contains("step.own[0] = 65"), "{r:?}");
    assert!(r.refused[1].message.contains("out of order"), "{r:?}");
    // A stream that goes silent is ended, not held.
    let t0 = Instant::now();
    let e = s.message().await.unwrap_err();
    assert_eq!(e.code(), Code::DeadlineExceeded, "{}", e.message());
    assert!(t0.elapsed() < Duration::from_secs(5));
    drop(tx);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_episode_of_200000_transitions_lands_and_one_more_is_refused_resource_exhausted() {
    assert_eq!(LearnerSettings::default().max_episode_transitions, 200_000);
    let (_l, addr, _g) = start_limited(Default::default(), false).await;
    let mut c = LearnerClient::new(skysep_node::client::channel(&addr).unwrap());
    let at = c
        .push_episode(tokio_stream::iter(convert::chunks(
            "A",
            "at-limit",
            0,
            &episode(200_000),
        )))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(at.transitions, 200_000);
    let st = c
        .push_episode(tokio_stream::iter(convert::chunks(
            "A",
            "past-limit",
            0,
            &episode(200_001),
        )))
        .await
        .unwrap_err();
    assert_eq!(st.code(), tonic::Code::ResourceExhausted, "{st:?}");
    assert!(
        st.message().contains("exceeds 200000 transitions"),
        "{}",
        st.message()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn act_refuses_streams_episodes_rows_steps_and_reopens_past_their_limits_naming_the_bound() {
    use skysep_proto::v1;
    use tonic::Code;
    let (_l, mut c, _g) = private_learner(LearnerSettings {
        act: skysep_learner::act::ActLimits {
            streams: 1,
            episodes: 2,
            rows: 2,
            steps: 2,
            ..Default::default()
        },
        ..Default::default()
    })
    .await;
    let open = |handle: u32| v1::ActOpen {
        handle,
        fleet: "A".into(),
        episode_id: format!("e{handle}"),
        ticket: None,
        seed: 1,
        sample: true,
        min_version: 0,
    };
    let step = |handle: u32, step: u32, rows: usize| v1::ActStep {
        handle,
        step,
        features: 4,
        own: [0.5, 0.1, 0.2, 0.0].repeat(rows),
        intruder_counts: vec![0; rows],
        intruders: vec![],
        aircraft: (0..rows as u32).collect(),
    };
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let mut s = c
        .act(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    let mut exchange = async |req: v1::ActRequest| {
        tx.send(req).await.unwrap();
        s.message().await.unwrap().unwrap()
    };
    // Two episodes open at most on one stream: the third is refused alone.
    let r = exchange(v1::ActRequest {
        open: vec![open(1), open(2), open(3)],
        ..Default::default()
    })
    .await;
    let opened: Vec<u32> = r.opened.iter().map(|o| o.handle).collect();
    assert_eq!(opened, [1, 2]);
    assert_eq!(r.refused.len(), 1, "{r:?}");
    assert_eq!(
        (r.refused[0].handle, Code::from(r.refused[0].code)),
        (3, Code::ResourceExhausted)
    );
    assert!(r.refused[0].message.contains("--max-act-episodes"), "{r:?}");
    // Two rows per step at most: episode 1's step of three rows refuses episode 1.
    let r = exchange(v1::ActRequest {
        step: vec![step(1, 0, 3), step(2, 0, 2)],
        ..Default::default()
    })
    .await;
    assert_eq!(r.decision.len(), 1, "{r:?}");
    assert_eq!((r.decision[0].handle, r.decision[0].actions.len()), (2, 2));
    assert_eq!(
        (r.refused[0].handle, Code::from(r.refused[0].code)),
        (1, Code::InvalidArgument)
    );
    assert!(r.refused[0].message.contains("--max-act-rows"), "{r:?}");
    // Two steps per episode at most: episode 2's third step is refused.
    let r = exchange(v1::ActRequest {
        step: vec![step(2, 1, 1)],
        ..Default::default()
    })
    .await;
    assert_eq!(r.decision.len(), 1, "{r:?}");
    let r = exchange(v1::ActRequest {
        step: vec![step(2, 2, 1)],
        ..Default::default()
    })
    .await;
    assert!(r.decision.is_empty(), "{r:?}");
    assert_eq!(
        (r.refused[0].handle, Code::from(r.refused[0].code)),
        (2, Code::ResourceExhausted)
    );
    assert!(r.refused[0].message.contains("--max-act-steps"), "{r:?}");
    // An episode opens once: its id again is refused (a re-run is a new episode), a new one
    // opens.
    let r = exchange(v1::ActRequest {
        open: vec![open(1), open(5)],
        ..Default::default()
    })
    .await;
    let opened: Vec<u32> = r.opened.iter().map(|o| o.handle).collect();
    assert_eq!(opened, [5]);
    assert_eq!(
        (r.refused[0].handle, Code::from(r.refused[0].code)),
        (1, Code::AlreadyExists)
    );
    assert!(
        r.refused[0].message.contains("a ticket grants one open"),
        "{r:?}"
    );
    // One stream at most: a second is refused while the first is open.
    let (_tx2, rx2) = tokio::sync::mpsc::channel::<v1::ActRequest>(1);
    let second = match c
        .act(tokio_stream::wrappers::ReceiverStream::new(rx2))
        .await
    {
        Err(e) => e,
        Ok(r) => r.into_inner().message().await.unwrap_err(),
    };
    assert_eq!(second.code(), Code::ResourceExhausted, "{second:?}");
    assert!(second.message().contains("--max-act-streams"), "{second:?}");
    // A client that hangs up frees its stream's slot: the next stream is served.
    drop((tx, s));
    let mut served = None;
    for _ in 0..100 {
        let (tx3, rx3) = tokio::sync::mpsc::channel(1);
        tx3.send(v1::ActRequest {
            open: vec![open(9)],
            ..Default::default()
        })
        .await
        .unwrap();
        let r = match c
            .act(tokio_stream::wrappers::ReceiverStream::new(rx3))
            .await
        {
            Ok(r) => r.into_inner().message().await,
            Err(e) => Err(e),
        };
        match r {
            Ok(Some(m)) => {
                served = Some(m);
                break;
            }
            Err(e) if e.code() == Code::ResourceExhausted => {
                tokio::time::sleep(std::time::Duration::from_millis(50)).await
            }
            other => panic!("expected an answer or RESOURCE_EXHAUSTED, got {other:?}"),
        }
    }
    let m = served.expect("the ended stream's slot was never freed");
    assert_eq!(m.opened.len(), 1, "{m:?}");
}
