//! The distributed service as users run it: real `skysep-coordinator`, `skysep-learner` and
//! `skysep-actor` processes on 127.0.0.1 with ephemeral ports.

#![allow(clippy::unwrap_used)]

mod common;

use std::collections::HashMap;
use std::time::Duration;

use common::*;
use skysep_proto::convert;
use skysep_proto::v1;
use skysep_sim::Scenario;
use skysep_sim::trajectory::Transitions;
use tonic::Code;

const T: Duration = Duration::from_secs(120);

fn versions(eps: &[serde_json::Value], phase: &str, slot: usize) -> Vec<u64> {
    eps.iter()
        .filter(|e| e["phase"] == phase)
        .map(|e| e["versions"][slot].as_u64().unwrap())
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn distributed_training_two_learners_two_actors() {
    let dir = tmpdir("train");
    let exp = campaign(&dir, 16, 4, "ppoa2c:X", "ppoa2c:Y");
    let c = coordinator(
        &dir,
        &exp,
        "127.0.0.1:0",
        &["--metrics-listen", "127.0.0.1:0"],
    );
    let la = learner(
        &dir,
        "la",
        "A",
        Some(&c.grpc),
        &["--config", "X", "--metrics-listen", "127.0.0.1:0"],
    );
    let lb = learner(&dir, "lb", "B", Some(&c.grpc), &["--config", "Y"]);
    let _a1 = actor(&dir, "a1", &c.grpc, 2);
    let _a2 = actor(&dir, "a2", &c.grpc, 1);
    let exit = wait_exit_async(c).await;
    assert!(
        exit.1.is_some_and(|s| s.success()),
        "coordinator did not finish: {}",
        exit.0.log_text()
    );
    let eps = finished(&dir);
    assert_eq!(eps.iter().filter(|e| e["phase"] == "train").count(), 16);
    assert_eq!(eps.iter().filter(|e| e["phase"] == "eval").count(), 4);
    // Both actors worked, both learners trained on (only) their own fleets' episodes.
    for a in ["a1", "a2"] {
        assert!(eps.iter().any(|e| e["actor"] == a), "{a} ran nothing");
    }
    let (ia, ib) = (info(&la.grpc).await, info(&lb.grpc).await);
    assert_eq!((ia.fleet.as_str(), ib.fleet.as_str()), ("A", "B"));
    // 16 reported episodes; a few more may have been committed by one fleet's learner when
    // the other's refused them (stale) and the episode was re-run.
    assert!(
        ia.episodes_accepted >= 16 && ib.episodes_accepted >= 16,
        "{ia:?} {ib:?}"
    );
    assert_eq!(
        ia.version, ia.episodes_accepted,
        "one update per committed episode"
    );
    assert!(ia.transitions_accepted > 16 * 50);
    // Prometheus metrics tell the same story.
    let m = scrape(&la.metrics);
    let n = ia.episodes_accepted;
    for line in [
        format!("skysep_learner_episodes_accepted_total {n}"),
        format!("skysep_learner_weights_version {n}"),
        format!("skysep_learner_policy_lag_count {n}"),
        format!("skysep_learner_update_ms_count {n}"),
    ] {
        assert!(m.contains(&line), "no `{line}` in {m}");
    }
    // Versions rise during training, and evaluation uses the final weights.
    let va = versions(&eps, "train", 0);
    assert!(va.iter().max() > va.iter().min());
    assert!(versions(&eps, "eval", 0).iter().all(|&v| v == ia.version));
    assert!(versions(&eps, "eval", 1).iter().all(|&v| v == ib.version));
}

/// A valid chunked episode for fleet `fleet` with `n` transitions.
fn episode(fleet: &str, id: &str, version: u64, n: usize) -> Vec<v1::TrajectoryChunk> {
    let mut t = Transitions::default();
    for f in 0..4u32 {
        for k in 0..n / 4 {
            let own = [0.5, 0.1 * f as f32, 0.0, 0.0];
            t.push(
                f,
                &own,
                &vec![[0.3, 0.2, 0.1, 0.0]; k % 3],
                (k % 3) as u8,
                -1.1,
                0.0,
                -0.01,
            );
        }
    }
    convert::chunks(fleet, id, version, &t)
}

async fn push(
    addr: &str,
    chunks: Vec<v1::TrajectoryChunk>,
) -> Result<v1::PushEpisodeResponse, tonic::Status> {
    learner_client(addr)
        .await
        .push_episode(tokio_stream::iter(chunks))
        .await
        .map(|r| r.into_inner())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn learner_refuses_bad_input_with_precise_statuses_and_changes_nothing() {
    let dir = tmpdir("badinput");
    let l = learner(&dir, "la", "A", None, &["--max-policy-lag", "0"]);
    let a = l.grpc.clone();
    // One good episode: version 0 → 1.
    assert_eq!(
        push(&a, episode("A", "good-1", 0, 400))
            .await
            .unwrap()
            .transitions,
        400
    );
    until(T, "first update", || async { info(&a).await.version == 1 }).await;
    let before = info(&a).await;

    let mut nan = episode("A", "nan", 1, 40);
    nan[0].transitions.as_mut().unwrap().reward[3] = f32::NAN;
    let mut inf = episode("A", "inf", 1, 40);
    inf[0].transitions.as_mut().unwrap().own[0] = f32::INFINITY;
    let mut shape = episode("A", "shape", 1, 40);
    shape[0].transitions.as_mut().unwrap().own.pop();
    let mut feats = episode("A", "feats", 1, 40);
    feats[0].features = 5;
    let mut action = episode("A", "action", 1, 40);
    action[0].transitions.as_mut().unwrap().actions[0] = 7;
    let mut no_last = episode("A", "no-last", 1, 40);
    no_last[0].last = false;
    let mut order = episode("A", "order", 1, 1200);
    order.swap(0, 1);
    // One valid 40-transition episode with `edit` applied to its only chunk's columns.
    let edited = |id: &str, edit: &dyn Fn(&mut v1::Transitions)| {
        let mut e = episode("A", id, 1, 40);
        edit(e[0].transitions.as_mut().unwrap());
        e
    };
    let reward = edited("reward-range", &|t| t.reward[7] = 3e38);
    let own = edited("own-range", &|t| t.own[2] = 100.0);
    let intruders = edited("intruders-range", &|t| t.intruders[0] = -70.0);
    let logp = edited("logp-range", &|t| t.logp[1] = 0.5);
    let value = edited("value-range", &|t| t.value[2] = 2e4);
    let flight_back = edited("flight-back", &|t| t.flight[15] = 0);
    let crowded = edited("crowded", &|t| {
        t.intruder_counts[0] = 257;
        t.intruders.splice(0..0, vec![0.1; 257 * 4]);
    });
    // The second chunk starts again at flight 0, after the first ended in flight 3.
    let mut back_across = episode("A", "back-across", 1, 1200);
    for f in &mut back_across[1].transitions.as_mut().unwrap().flight {
        *f = 0;
    }
    let mut big = episode("A", "big", 1, 40);
    big[0].transitions.as_mut().unwrap().reward = vec![0.0; 3_000_000]; // ~12 MB
    let cases: Vec<(&str, Vec<v1::TrajectoryChunk>, Code, &str)> = vec![
        (
            "wrong fleet",
            episode("B", "b-1", 1, 40),
            Code::PermissionDenied,
            "fleet `A` only",
        ),
        ("NaN", nan, Code::InvalidArgument, "not finite"),
        ("Inf", inf, Code::InvalidArgument, "not finite"),
        (
            "wrong shape",
            shape,
            Code::InvalidArgument,
            "transitions.own",
        ),
        (
            "wrong feature count",
            feats,
            Code::InvalidArgument,
            "features: got 5",
        ),
        (
            "action out of range",
            action,
            Code::InvalidArgument,
            "actions",
        ),
        (
            "stale version",
            episode("A", "stale", 0, 40),
            Code::FailedPrecondition,
            "stale",
        ),
        (
            "future version",
            episode("A", "future", 9, 40),
            Code::InvalidArgument,
            "newer",
        ),
        (
            "duplicate episode id",
            episode("A", "good-1", 1, 40),
            Code::AlreadyExists,
            "already",
        ),
        (
            "reward out of range",
            reward,
            Code::InvalidArgument,
            "transitions.reward[7] = 3e38 is outside [-100, 100]",
        ),
        (
            "ownship feature out of range",
            own,
            Code::InvalidArgument,
            "transitions.own[2] = 100 is outside [-64, 64]",
        ),
        (
            "intruder feature out of range",
            intruders,
            Code::InvalidArgument,
            "transitions.intruders[0] = -70 is outside [-64, 64]",
        ),
        (
            "logp out of range",
            logp,
            Code::InvalidArgument,
            "transitions.logp[1] = 0.5 is outside [-80, 0]",
        ),
        (
            "value out of range",
            value,
            Code::InvalidArgument,
            "transitions.value[2] = 20000 is outside [-10000, 10000]",
        ),
        (
            "flight going back within a chunk",
            flight_back,
            Code::InvalidArgument,
            "transitions.flight[15] = 0 after flight 1: flights must be contiguous and in order",
        ),
        (
            "flight going back across chunks",
            back_across,
            Code::InvalidArgument,
            "flights must be contiguous and in order",
        ),
        (
            "more than 256 intruders",
            crowded,
            Code::InvalidArgument,
            "transitions.intruder_counts[0] = 257: at most 256",
        ),
        ("no last chunk", no_last, Code::InvalidArgument, "last"),
        ("chunks out of order", order, Code::InvalidArgument, "seq"),
        ("empty stream", vec![], Code::InvalidArgument, "no chunks"),
        (
            "oversized message",
            big,
            Code::OutOfRange,
            "message length too large",
        ),
    ];
    for (what, chunks, code, text) in cases {
        let e = push(&a, chunks).await.expect_err(what);
        assert_eq!(e.code(), code, "{what}: {:?}", e.message());
        assert!(
            e.message().contains(text),
            "{what}: message {:?} lacks {text:?}",
            e.message()
        );
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    let after = info(&a).await;
    assert_eq!(
        after.version, before.version,
        "bad input changed the policy"
    );
    assert_eq!(after.episodes_accepted, before.episodes_accepted);
    assert_eq!(after.transitions_accepted, before.transitions_accepted);
    assert_eq!(after.episodes_stale, 1);
    // The learner still takes good input.
    push(&a, episode("A", "good-2", 1, 40)).await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn coordinator_refuses_bad_registrations_and_sessions() {
    let dir = tmpdir("coordbad");
    let exp = campaign(&dir, 4, 0, "ppoa2c:X", "rule-based:Y");
    let c = coordinator(&dir, &exp, "127.0.0.1:0", &[]);
    let la = learner(&dir, "la", "A", None, &[]);
    let mut cc = coord_client(&c.grpc).await;
    let reg = |fleet: &str, address: &str| v1::RegisterLearnerRequest {
        fleet: fleet.into(),
        address: address.into(),
        started_unix_ms: 0,
        ..Default::default()
    };
    let e = cc.register_learner(reg("Z", &la.grpc)).await.unwrap_err();
    assert_eq!(e.code(), Code::NotFound, "{e:?}");
    let e = cc.register_learner(reg("B", &la.grpc)).await.unwrap_err();
    assert_eq!(e.code(), Code::FailedPrecondition, "{e:?}");
    assert!(e.message().contains("rule-based"));
    let e = cc
        .register_learner(reg("A", "not a url"))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
    // An Act socket that no actor could dial is refused, naming the field, before the
    // learner is dialled.
    for (socket, says) in [
        ("run/act.sock", "not an absolute path"),
        (&*format!("/{}", "s".repeat(120)), "over the 107"),
        ("/run/act\n.sock", "control character"),
    ] {
        let socket = socket.to_string();
        let e = cc
            .register_learner(v1::RegisterLearnerRequest {
                act_socket: socket.clone(),
                ..reg("A", &la.grpc)
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{socket:?}: {e:?}");
        assert!(
            e.message().starts_with("act_socket: ") && e.message().contains(says),
            "{e:?}"
        );
    }
    // Learner A cannot pose as another ppoa2c fleet: make B learnable to check.
    let exp2 = campaign(&dir, 4, 0, "ppoa2c:X", "ppoa2c:Y");
    let c2 = coordinator(&tmpdir("coordbad2"), &exp2, "127.0.0.1:0", &[]);
    let e = coord_client(&c2.grpc)
        .await
        .register_learner(reg("B", &la.grpc))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::FailedPrecondition, "{e:?}");
    assert!(e.message().contains("trains fleet `A`"), "{e:?}");
    // A session must start with hello.
    let first = v1::ActorMessage {
        msg: Some(v1::actor_message::Msg::Heartbeat(v1::Heartbeat {
            unix_ms: 0,
        })),
    };
    let e = cc
        .actor_session(tokio_stream::iter(vec![first]))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
    // A malformed report (no fleets, where the campaign has two) ends its session.
    let (tx, mut session) = fake_session(&c.grpc, "reporter").await;
    tx.send(v1::ActorMessage {
        msg: Some(v1::actor_message::Msg::Report(v1::EpisodeReport {
            episode_id: "made-up".into(),
            ..Default::default()
        })),
    })
    .await
    .unwrap();
    let e = tokio::time::timeout(T, async {
        loop {
            match session.message().await {
                Ok(Some(_)) => continue,
                Ok(None) => panic!("the session ended without a status"),
                Err(e) => break e,
            }
        }
    })
    .await
    .expect("the malformed report's session to end");
    assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
    // Nothing was registered.
    let st = status(&c.grpc).await.unwrap();
    assert!(st.learners.is_empty());
    assert_eq!(st.episodes_done, 0);
    // The good registration works.
    let g = cc
        .register_learner(reg("A", &la.grpc))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(g.generation, 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_actor_that_heartbeats_but_stops_reading_is_dropped_and_its_episodes_rerun() {
    let dir = tmpdir("noread");
    let exp = campaign(&dir, 12, 0, "rule-based:X", "rule-based:Y");
    let c = coordinator(
        &dir,
        &exp,
        "127.0.0.1:0",
        &["--session-timeout-s", "1", "--heartbeat-ms", "20"],
    );
    // A 1 KiB HTTP/2 window and a stream never read: what the coordinator sends piles up.
    let ch = tonic::transport::Endpoint::from_shared(c.grpc.clone())
        .unwrap()
        .initial_stream_window_size(Some(1024))
        .initial_connection_window_size(Some(1024))
        .connect()
        .await
        .unwrap();
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let hello = v1::ActorMessage {
        msg: Some(v1::actor_message::Msg::Hello(v1::ActorHello {
            actor_id: "stuck".into(),
            slots: 256,
        })),
    };
    tx.send(hello).await.unwrap();
    // It keeps heartbeating, so only the stalled sends can tell it is gone.
    let beating = tokio::spawn(async move {
        loop {
            let hb = v1::ActorMessage {
                msg: Some(v1::actor_message::Msg::Heartbeat(v1::Heartbeat {
                    unix_ms: 0,
                })),
            };
            if tx.send(hb).await.is_err() {
                return;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    });
    let _unread = v1::coordinator_client::CoordinatorClient::new(ch)
        .actor_session(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap();
    until(T, "the stuck actor holds the whole campaign", || async {
        status(&c.grpc)
            .await
            .is_some_and(|s| s.actors == 1 && s.episodes_done == 0)
    })
    .await;
    until(T, "the stuck actor is dropped", || async {
        status(&c.grpc).await.is_some_and(|s| s.actors == 0)
    })
    .await;
    assert!(
        !beating.is_finished(),
        "the stuck actor was still heartbeating"
    );
    assert!(c.log_text().contains("stopped reading"), "{}", c.log_text());
    // Its episodes go to the next actor; the campaign ends with exactly its target.
    let _a = actor(&dir, "a1", &c.grpc, 2);
    let (c, exit) = wait_exit_async(c).await;
    assert!(exit.is_some_and(|s| s.success()), "{}", c.log_text());
    assert_eq!(finished(&dir).len(), 12);
    beating.abort();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_learner_restarted_at_the_same_address_gets_a_new_generation() {
    let dir = tmpdir("samaddr");
    let exp = campaign(&dir, 4, 0, "ppoa2c:X", "rule-based:Y");
    let c = coordinator(&dir, &exp, "127.0.0.1:0", &[]);
    let la = learner(&dir, "la", "A", None, &[]);
    let mut cc = coord_client(&c.grpc).await;
    let reg = |started_unix_ms: u64| v1::RegisterLearnerRequest {
        fleet: "A".into(),
        address: la.grpc.clone(),
        started_unix_ms,
        ..Default::default()
    };
    let g = |r: tonic::Response<v1::RegisterLearnerResponse>| r.into_inner().generation;
    assert_eq!(g(cc.register_learner(reg(1_000)).await.unwrap()), 1);
    // The same process refreshing its registration keeps its generation...
    assert_eq!(g(cc.register_learner(reg(1_000)).await.unwrap()), 1);
    // ...a process started later at the same address is a new learner...
    assert_eq!(g(cc.register_learner(reg(2_000)).await.unwrap()), 2);
    assert_eq!(g(cc.register_learner(reg(2_000)).await.unwrap()), 2);
    // ...and an earlier start time at that address is not a restart.
    assert_eq!(g(cc.register_learner(reg(1_500)).await.unwrap()), 2);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn killed_actor_loses_only_its_episode() {
    let dir = tmpdir("kill");
    // Long enough that a1 always has an episode running when it is killed.
    let exp = campaign(&dir, 200, 0, "ppoa2c:X", "rule-based:Y");
    let c = coordinator(&dir, &exp, "127.0.0.1:0", &[]);
    let la = learner(&dir, "la", "A", Some(&c.grpc), &[]);
    until(T, "learner registered", || async {
        status(&c.grpc).await.is_some_and(|s| s.learners.len() == 1)
    })
    .await;
    let mut a1 = actor(&dir, "a1", &c.grpc, 1);
    until(T, "a1 working", || async {
        status(&c.grpc).await.is_some_and(|s| s.episodes_done >= 3)
    })
    .await;
    a1.kill9();
    until(T, "a1's episode counted lost", || async {
        status(&c.grpc)
            .await
            .is_some_and(|s| s.episodes_lost >= 1 && s.actors == 0)
    })
    .await;
    let _a2 = actor(&dir, "a2", &c.grpc, 2);
    let (c, exit) = wait_exit_async(c).await;
    assert!(exit.is_some_and(|s| s.success()), "{}", c.log_text());
    let eps = finished(&dir);
    let mut idx: Vec<u64> = eps
        .iter()
        .map(|e| e["record"]["episode"].as_u64().unwrap())
        .collect();
    idx.sort_unstable();
    assert_eq!(
        idx,
        (0..200).collect::<Vec<_>>(),
        "every episode index exactly once"
    );
    // The learner trained on whole episodes only: the 200 reported, plus at most the one a1
    // had pushed whole before it died; a1's broken stream, if any, was refused, not trained.
    let i = info(&la.grpc).await;
    assert!(
        i.episodes_accepted >= 200 && i.episodes_accepted <= 201,
        "{i:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn restarted_learner_resumes_at_its_version() {
    let dir = tmpdir("restart");
    let ck = dir.join("A.safetensors");
    let ck_s = ck.display().to_string();
    let mut l = learner(
        &dir,
        "l1",
        "A",
        None,
        &["--checkpoint", &ck_s, "--checkpoint-every", "1"],
    );
    for k in 0..3 {
        push(&l.grpc, episode("A", &format!("e{k}"), k, 200))
            .await
            .unwrap();
        let a = l.grpc.clone();
        until(T, "update", || async { info(&a).await.version == k + 1 }).await;
    }
    assert!(
        l.term().success(),
        "SIGTERM exits cleanly: {}",
        l.log_text()
    );
    let l2 = learner(&dir, "l2", "A", None, &["--checkpoint", &ck_s]);
    assert_eq!(info(&l2.grpc).await.version, 3);
    // Its weights are the checkpoint's.
    let w = learner_client(&l2.grpc)
        .await
        .get_weights(v1::GetWeightsRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(w.version, 3);
    skysep_sim::policy::Ppoa2cWeights::from_safetensors(&w.safetensors).unwrap();
    // A checkpoint of another fleet is refused with the field named.
    let out = std::process::Command::new(bin("skysep-learner"))
        .args([
            "--fleet",
            "B",
            "--listen",
            "127.0.0.1:0",
            "--device",
            "cpu",
            "--checkpoint",
            &ck_s,
            "--insecure",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("belongs to fleet A"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn swapping_fleet_b_leaves_fleet_a_training() {
    let dir = tmpdir("swap");
    // Long enough that episodes remain after the swap: B's new learner takes ~0.7 s to start
    // and register, and with the fused update ~30 episodes run meanwhile.
    const EPISODES: u64 = 200;
    let exp = campaign(&dir, EPISODES, 0, "ppoa2c:X", "ppoa2c:Y");
    let c = coordinator(&dir, &exp, "127.0.0.1:0", &[]);
    let la = learner(&dir, "la", "A", Some(&c.grpc), &[]);
    let mut lb1 = learner(&dir, "lb1", "B", Some(&c.grpc), &[]);
    let _a1 = actor(&dir, "a1", &c.grpc, 2);
    until(T, "some episodes", || async {
        status(&c.grpc).await.is_some_and(|s| s.episodes_done >= 8)
    })
    .await;
    let a_before = info(&la.grpc).await.version;
    let t0 = std::time::Instant::now();
    // B's new learner: another network size, fresh.
    let lb2 = learner(
        &dir,
        "lb2",
        "B",
        Some(&c.grpc),
        &["--hidden", "64", "--embed", "32"],
    );
    until(T, "B's new learner registered", || async {
        status(&c.grpc).await.is_some_and(|s| {
            s.learners
                .iter()
                .any(|l| l.fleet == "B" && l.generation == 2)
        })
    })
    .await;
    let registered = t0.elapsed();
    lb1.kill9();
    let done_at_swap = finished(&dir).len();
    until(T, "an episode on B's new learner", || async {
        info(&lb2.grpc).await.episodes_accepted >= 1
    })
    .await;
    let first_use = t0.elapsed();
    let (c, exit) = wait_exit_async(c).await;
    assert!(exit.is_some_and(|s| s.success()), "{}", c.log_text());
    // The learner may still be working through accepted episodes when the run ends.
    until(T, "A's learner caught up", || async {
        let i = info(&la.grpc).await;
        i.version == i.episodes_accepted
    })
    .await;
    let a_after = info(&la.grpc).await.version;
    println!(
        "swap timeline: B2 registered after {:.0} ms, first B2 episode committed after {:.0} ms; \
         A's version {a_before} at the swap, {a_after} at the end; {done_at_swap} episodes done at the swap",
        registered.as_secs_f64() * 1e3,
        first_use.as_secs_f64() * 1e3
    );
    assert!(
        first_use < Duration::from_secs(10),
        "new assignments use the new learner within seconds"
    );
    // A trained on every one of the episodes (and on any whose B half failed at the swap
    // and was re-run): none lost to the swap, one update per episode.
    assert!(
        a_after >= EPISODES && a_after > a_before,
        "{a_before} -> {a_after}"
    );
    assert!(
        (done_at_swap as u64) < EPISODES,
        "all {EPISODES} episodes ran before the swap; the test needs a longer run"
    );
    let eps = finished(&dir);
    let b2 = info(&lb2.grpc).await;
    assert!(b2.episodes_accepted >= 1);
    assert_eq!((b2.embed, b2.hidden), (32, 64));
    // Episodes after the swap carry B2's (small) versions.
    assert!(
        eps[done_at_swap..]
            .iter()
            .any(|e| e["versions"][1].as_u64().unwrap() <= b2.version)
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn actors_and_learners_survive_a_coordinator_restart() {
    let dir = tmpdir("coordrestart");
    // Long enough that the restart comes mid-run (episodes take ~20 ms each here).
    const EPISODES: u64 = 100;
    let exp = campaign(&dir, EPISODES, 0, "ppoa2c:X", "rule-based:Y");
    // Any free port first; the restart takes the same one, in place.
    let mut c = coordinator(&dir, &exp, "127.0.0.1:0", &[]);
    let addr = c.grpc.clone();
    let listen = addr.trim_start_matches("http://").to_string();
    let la = learner(&dir, "la", "A", Some(&addr), &[]);
    let _a1 = actor(&dir, "a1", &addr, 2);
    until(T, "some episodes", || async {
        status(&addr).await.is_some_and(|s| s.episodes_done >= 4)
    })
    .await;
    c.kill9();
    let before = finished(&dir).len();
    assert!(
        (before as u64) < EPISODES,
        "the run ended before the restart; the test needs a longer run"
    );
    tokio::time::sleep(Duration::from_millis(500)).await;
    let c2 = coordinator(&dir, &exp, &listen, &[]);
    let (c2, exit) = wait_exit_async(c2).await;
    assert!(exit.is_some_and(|s| s.success()), "{}", c2.log_text());
    assert!(c2.log_text().contains("resumed finished episodes"));
    let eps = finished(&dir);
    let mut idx: Vec<u64> = eps
        .iter()
        .map(|e| e["record"]["episode"].as_u64().unwrap())
        .collect();
    idx.sort_unstable();
    idx.dedup();
    assert_eq!(
        idx.len() as u64,
        EPISODES,
        "{before} done before the restart"
    );
    assert!(info(&la.grpc).await.episodes_accepted >= EPISODES);
}

#[test]
fn actor_and_coordinator_do_not_link_libtorch() {
    let needed = |name: &str| -> Vec<String> {
        let out = std::process::Command::new("readelf")
            .args(["-d"])
            .arg(bin(name))
            .output()
            .unwrap();
        String::from_utf8_lossy(&out.stdout)
            .lines()
            .filter(|l| l.contains("NEEDED"))
            .map(str::to_string)
            .collect()
    };
    for b in ["skysep-actor", "skysep-coordinator"] {
        let n = needed(b);
        assert!(!n.is_empty(), "readelf found no NEEDED entries for {b}");
        assert!(
            n.iter().all(|l| !l.contains("torch") && !l.contains("c10")),
            "{b}: {n:?}"
        );
    }
    assert!(
        needed("skysep-learner")
            .iter()
            .any(|l| l.contains("libtorch"))
    );
}

#[test]
fn campaign_pairs_map_onto_the_scenario() {
    // The built-in scenario has the two fleet slots the campaign files above fill.
    let sc = Scenario::frisco();
    let names: HashMap<&str, usize> = sc
        .fleets
        .iter()
        .enumerate()
        .map(|(i, f)| (f.name.as_str(), i))
        .collect();
    assert_eq!(names.get("A"), Some(&0));
    assert_eq!(names.get("B"), Some(&1));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn three_companies_in_random_pairs() {
    // More companies than the scenario has fleet slots: each episode draws two of them.
    let dir = tmpdir("pairs");
    let exp = dir.join("campaign.toml");
    std::fs::write(
        &exp,
        "episodes = 30\npairing = \"random-pairs\"\n\
         [[fleets]]\nname = \"A\"\npolicy = \"ppoa2c\"\nconfig = \"X\"\n\
         [[fleets]]\nname = \"B\"\npolicy = \"rule-based\"\nconfig = \"Y\"\n\
         [[fleets]]\nname = \"C\"\npolicy = \"random\"\nconfig = \"Y\"\n",
    )
    .unwrap();
    let c = coordinator(&dir, &exp, "127.0.0.1:0", &[]);
    let la = learner(&dir, "la", "A", Some(&c.grpc), &[]);
    let _a1 = actor(&dir, "a1", &c.grpc, 2);
    let (c, exit) = wait_exit_async(c).await;
    assert!(exit.is_some_and(|s| s.success()), "{}", c.log_text());
    let eps = finished(&dir);
    assert_eq!(eps.len(), 30);
    let mut pairs = std::collections::HashSet::new();
    for e in &eps {
        let f: Vec<&str> = e["fleets"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_str().unwrap())
            .collect();
        assert_eq!(f.len(), 2);
        assert_ne!(f[0], f[1]);
        pairs.insert((f[0].to_string(), f[1].to_string()));
    }
    assert!(pairs.len() >= 4, "pairings seen: {pairs:?}");
    // A's learner got exactly the episodes A flew in, in either slot.
    let with_a = eps
        .iter()
        .filter(|e| e["fleets"].as_array().unwrap().iter().any(|x| x == "A"))
        .count() as u64;
    assert!(with_a > 0);
    assert_eq!(info(&la.grpc).await.episodes_accepted, with_a);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn servers_answer_health_and_reflection() {
    use tonic_health::pb::{HealthCheckRequest, health_client::HealthClient};
    use tonic_reflection::pb::v1::{
        ServerReflectionRequest, server_reflection_client::ServerReflectionClient,
        server_reflection_request::MessageRequest, server_reflection_response::MessageResponse,
    };
    let dir = tmpdir("health");
    let exp = campaign(&dir, 0, 0, "ppoa2c:X", "rule-based:Y");
    let c = coordinator(&dir, &exp, "127.0.0.1:0", &["--stay"]);
    let l = learner(&dir, "la", "A", None, &[]);
    for (addr, service) in [
        (&c.grpc, "skysep.v1.Coordinator"),
        (&l.grpc, "skysep.v1.Learner"),
    ] {
        let ch = skysep_node::client::channel(addr).unwrap();
        let h = HealthClient::new(ch.clone())
            .check(HealthCheckRequest {
                service: service.into(),
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(h.status, 1, "{service} SERVING");
        let req = ServerReflectionRequest {
            host: String::new(),
            message_request: Some(MessageRequest::ListServices(String::new())),
        };
        let mut s = ServerReflectionClient::new(ch)
            .server_reflection_info(tokio_stream::iter(vec![req]))
            .await
            .unwrap()
            .into_inner();
        let Some(MessageResponse::ListServicesResponse(list)) =
            s.message().await.unwrap().unwrap().message_response
        else {
            panic!("no service list from {service}");
        };
        let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
        assert!(names.iter().any(|n| n == service), "{names:?}");
        assert!(
            names.iter().any(|n| n == "grpc.health.v1.Health"),
            "{names:?}"
        );
    }
}

/// Opens a session as `id` with one slot; the sender and the coordinator's messages.
async fn fake_session(
    addr: &str,
    id: &str,
) -> (
    tokio::sync::mpsc::Sender<v1::ActorMessage>,
    tonic::Streaming<v1::CoordinatorMessage>,
) {
    let (tx, rx) = tokio::sync::mpsc::channel(8);
    tx.send(v1::ActorMessage {
        msg: Some(v1::actor_message::Msg::Hello(v1::ActorHello {
            actor_id: id.into(),
            slots: 1,
        })),
    })
    .await
    .unwrap();
    let s = coord_client(addr)
        .await
        .actor_session(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    (tx, s)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_actor_cannot_fail_another_actors_episode() {
    let dir = tmpdir("foreignfail");
    let exp = campaign(&dir, 2, 0, "rule-based:X", "rule-based:Y");
    let c = coordinator(&dir, &exp, "127.0.0.1:0", &[]);
    let (_tx1, mut s1) = fake_session(&c.grpc, "holder").await;
    let assignment = loop {
        match s1.message().await.unwrap().unwrap().msg {
            Some(v1::coordinator_message::Msg::Assignment(a)) => break a,
            _ => continue,
        }
    };
    // Another actor names the holder's episode as failed.
    let (tx2, _s2) = fake_session(&c.grpc, "rogue").await;
    tx2.send(v1::ActorMessage {
        msg: Some(v1::actor_message::Msg::Failed(v1::EpisodeFailed {
            episode_id: assignment.episode_id.clone(),
            reason: "made up".into(),
        })),
    })
    .await
    .unwrap();
    until(T, "the foreign failure to be logged", || async {
        c.log_text().contains("does not hold")
    })
    .await;
    // Nothing was lost: the holder still holds it, and nobody else was given it.
    let st = status(&c.grpc).await.unwrap();
    assert_eq!((st.episodes_lost, st.episodes_done), (0, 0), "{st:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn actor_sessions_beyond_the_limit_are_refused() {
    let dir = tmpdir("maxsessions");
    let exp = campaign(&dir, 2, 0, "rule-based:X", "rule-based:Y");
    let c = coordinator(&dir, &exp, "127.0.0.1:0", &["--max-actor-sessions", "1"]);
    let (_tx1, mut s1) = fake_session(&c.grpc, "first").await;
    // The first session is up once its start message arrives.
    s1.message().await.unwrap().unwrap();
    until(T, "the first session to count", || async {
        status(&c.grpc).await.is_some_and(|s| s.actors == 1)
    })
    .await;
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    tx.send(v1::ActorMessage {
        msg: Some(v1::actor_message::Msg::Hello(v1::ActorHello {
            actor_id: "second".into(),
            slots: 1,
        })),
    })
    .await
    .unwrap();
    let e = coord_client(&c.grpc)
        .await
        .actor_session(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::ResourceExhausted, "{e:?}");
    assert!(
        e.message().contains("--max-actor-sessions"),
        "{}",
        e.message()
    );
}

#[test]
fn the_binaries_health_check_says_serving_and_fails_on_a_dead_address() {
    let dir = tmpdir("healthcheck");
    let exp = campaign(&dir, 1, 0, "rule-based:X", "rule-based:Y");
    let c = coordinator(&dir, &exp, "127.0.0.1:0", &["--stay"]);
    let l = learner(&dir, "la", "A", None, &[]);
    let dead = format!("http://127.0.0.1:{}", free_port());
    for (bin, addr, ok) in [
        ("skysep-coordinator", &c.grpc, true),
        ("skysep-learner", &l.grpc, true),
        ("skysep-learner", &dead, false),
    ] {
        let o = std::process::Command::new(common::bin(bin))
            .args(["--insecure", "--health-check", addr])
            .output()
            .unwrap();
        assert_eq!(o.status.success(), ok, "{bin} --health-check {addr}: {o:?}");
        if ok {
            assert_eq!(String::from_utf8_lossy(&o.stdout).trim(), "SERVING");
        }
    }
}

/// `scripts/component_costs.py` (docs/dense.md#memory-and-time-per-component): each case is a
/// campaign of separate processes over mutual TLS that finishes exactly, and its row measures
/// every component.
#[test]
fn the_component_cost_benchmark_runs_each_case_as_an_exact_tls_campaign_and_measures_every_component()
 {
    let dir = tmpdir("component-costs");
    let bins = bin("skysep-actor").parent().unwrap().to_path_buf();
    let o = std::process::Command::new("python3")
        .arg(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/scripts/component_costs.py"
        ))
        .args([
            "--cases",
            "2x2,4x2",
            "--episodes",
            "4",
            "--eval-episodes",
            "2",
        ])
        .arg("--out")
        .arg(&dir)
        .arg("--bin-dir")
        .arg(&bins)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let csv = std::fs::read_to_string(dir.join("costs.csv")).unwrap();
    let mut lines = csv.lines();
    let head: Vec<&str> = lines.next().unwrap().split(',').collect();
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len(), 2, "{csv}");
    let col = |row: &[&str], name: &str| -> f64 {
        let i = head.iter().position(|h| *h == name).unwrap();
        row[i].parse().unwrap()
    };
    for (row, companies) in rows.iter().zip([2.0, 4.0]) {
        assert_eq!(col(row, "companies"), companies);
        // 2 aircraft on each of the grid's 8 corridors.
        assert_eq!(col(row, "aircraft"), 16.0);
        assert_eq!(col(row, "episodes"), 6.0);
        for role in ["coordinator", "learner", "actor"] {
            assert!(col(row, &format!("{role}_cpu_s")) > 0.0, "{role}: {csv}");
            assert!(col(row, &format!("{role}_rss_mib")) > 1.0, "{role}: {csv}");
        }
    }
    let md = std::fs::read_to_string(dir.join("costs.md")).unwrap();
    assert!(md.contains("every journal exact"), "{md}");
}

/// The version a learner checkpoint holds and the `lr_anneal_updates` of its PPO settings.
fn checkpoint_version_and_anneal(path: &std::path::Path) -> (u64, u64) {
    let bytes = std::fs::read(path).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let meta = &header["__metadata__"];
    let ppo: serde_json::Value =
        serde_json::from_str(meta["ppo_config"].as_str().unwrap()).unwrap();
    (
        meta["skysep.version"].as_str().unwrap().parse().unwrap(),
        ppo["lr_anneal_updates"].as_u64().unwrap(),
    )
}

/// `scripts/tls_campaign.py` (docs/dense.md#one-policy-for-1x-and-5x): a campaign of separate
/// processes over mutual TLS that finishes exactly, whose learners, started again from its
/// checkpoints with `--init-from`, go on from the versions they reached, with the learning
/// rate the `--ppo` file gives there; a missing checkpoint is refused by its path before any
/// process starts.
#[test]
fn a_tls_campaign_finishes_exactly_and_one_started_from_its_checkpoints_goes_on_from_their_versions()
 {
    let dir = tmpdir("tls-campaign");
    let bins = bin("skysep-actor").parent().unwrap().to_path_buf();
    let scenario = dir.join("grid.toml");
    let o = std::process::Command::new(bin("skysep"))
        .args(["scenario", "generate", "--layout", "grid", "--rows", "4"])
        .args(["--cols", "4", "--spacing-m", "2000", "--companies", "2"])
        .args(["--aircraft-per-route", "2", "--max-intruders", "8", "--out"])
        .arg(&scenario)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let campaign = |out: &str, extra: &[&str]| {
        std::process::Command::new("python3")
            .arg(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/scripts/tls_campaign.py"
            ))
            .arg("--scenario")
            .arg(&scenario)
            .args(["--fleet", "A=X", "--fleet", "B=Y", "--episodes", "4"])
            .args(["--eval-episodes", "2", "--fairness", "8", "--out"])
            .arg(dir.join(out))
            .arg("--bin-dir")
            .arg(&bins)
            .args(extra)
            .env("RUST_LOG", "warn")
            .output()
            .unwrap()
    };
    let first = campaign("first", &[]);
    assert!(
        first.status.success(),
        "{}",
        String::from_utf8_lossy(&first.stderr)
    );
    let from = dir.join("first/checkpoints");
    let tune = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/docs/experiments/ppoa2c-steady-tune.toml"
    );
    let second = campaign(
        "second",
        &["--init-from", from.to_str().unwrap(), "--ppo", tune],
    );
    assert!(
        second.status.success(),
        "{}",
        String::from_utf8_lossy(&second.stderr)
    );
    for (run, version, anneal) in [("first", 4, 2500), ("second", 8, 3000)] {
        let summary: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(dir.join(run).join("campaign.json")).unwrap(),
        )
        .unwrap();
        assert_eq!(summary["exact"], true, "{run}: {summary}");
        let flown: u64 = summary["train_episodes_by_actor"]
            .as_object()
            .unwrap()
            .values()
            .map(|v| v.as_u64().unwrap())
            .sum();
        assert_eq!(flown, 4, "{run}: {summary}");
        for fleet in ["A", "B"] {
            let p = dir
                .join(run)
                .join(format!("checkpoints/{fleet}.safetensors"));
            assert_eq!(
                checkpoint_version_and_anneal(&p),
                (version, anneal),
                "{run} {fleet}"
            );
        }
    }
    let missing = campaign("third", &["--init-from", dir.to_str().unwrap()]);
    assert!(!missing.status.success());
    let why = String::from_utf8_lossy(&missing.stderr);
    assert!(
        why.contains("--init-from") && why.contains("A.safetensors"),
        "{why}"
    );
    // Refused before any process started: none is left running for the third campaign.
    let third = dir.join("third").display().to_string();
    let left: Vec<String> = std::fs::read_dir("/proc")
        .unwrap()
        .filter_map(|e| std::fs::read(e.ok()?.path().join("cmdline")).ok())
        .map(|c| String::from_utf8_lossy(&c).replace('\0', " "))
        .filter(|c| c.contains(&third))
        .collect();
    assert!(left.is_empty(), "{left:?}");
}
