//! Private inference on real processes (docs/privacy.md): a company whose weights are private
//! trains beside a shared one, and no Weights message of it leaves its learner; its
//! weights calls are refused to everyone but its operators; a private learner killed
//! mid-episode costs only the episodes it was deciding.

#![allow(clippy::unwrap_used)]

mod common;

use std::path::{Path, PathBuf};
use std::time::Duration;

use common::*;
use skysep_node::identity::Identity;
use skysep_node::tls::{TlsFiles, Transport};
use skysep_proto::v1;
use skysep_proto::v1::coordinator_client::CoordinatorClient;
use skysep_proto::v1::learner_client::LearnerClient;
use tonic::Code;

const T: Duration = Duration::from_secs(120);

fn tls(pki: &Path, who: &str) -> Transport {
    Transport::Tls(std::sync::Arc::new(TlsFiles::load(&pki.join(who)).unwrap()))
}

fn tls_dir(pki: &Path, who: &str) -> String {
    pki.join(who).display().to_string()
}

/// `campaign` with company A's weights private.
fn private_campaign(dir: &Path, episodes: u64, eval: u64, b: &str) -> PathBuf {
    let p = campaign(dir, episodes, eval, "ppoa2c:X", b);
    let text = std::fs::read_to_string(&p).unwrap().replacen(
        "config = \"X\"\n",
        "config = \"X\"\nweights = \"private\"\n",
        1,
    );
    std::fs::write(&p, text).unwrap();
    p
}

/// The value of the metric line starting `name` (`name{labels} value`), if there is one.
fn metric(text: &str, name: &str) -> Option<f64> {
    text.lines()
        .find(|l| l.starts_with(name) && !l.starts_with('#'))
        .and_then(|l| l.rsplit(' ').next())
        .and_then(|v| v.parse().ok())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_private_companys_weights_never_leave_its_learner() {
    let dir = tmpdir("privacy");
    let pki = pki_dev(&dir, "A,B", "a1");
    let exp = private_campaign(&dir, 12, 4, "ppoa2c:Y");
    let c = coordinator(
        &dir,
        &exp,
        "127.0.0.1:0",
        &[
            "--tls-dir",
            &tls_dir(&pki, "coordinator"),
            "--stay",
            "--metrics-listen",
            "127.0.0.1:0",
        ],
    );
    let ck = dir.join("A.safetensors");
    let la = learner(
        &dir,
        "la",
        "A",
        Some(&c.grpc),
        &[
            "--tls-dir",
            &tls_dir(&pki, "learner-a"),
            "--private",
            "--checkpoint",
            &ck.display().to_string(),
            "--checkpoint-every",
            "4",
            "--metrics-listen",
            "127.0.0.1:0",
        ],
    );
    let lb = learner(
        &dir,
        "lb",
        "B",
        Some(&c.grpc),
        &[
            "--tls-dir",
            &tls_dir(&pki, "learner-b"),
            "--config",
            "Y",
            "--metrics-listen",
            "127.0.0.1:0",
        ],
    );
    let a1 = Proc::start(
        "skysep-actor",
        &[
            s("--coordinator"),
            c.grpc.clone(),
            s("--slots"),
            s("2"),
            s("--tls-dir"),
            tls_dir(&pki, "actor-a1"),
            s("--metrics-listen"),
            s("127.0.0.1:0"),
            // Kept up after the campaign, for its metrics.
            s("--stay"),
        ],
        &dir,
        "a1",
        true,
    );
    let (cmetrics, ametrics) = (c.metrics.clone(), a1.metrics.clone());
    let ops = tls(&pki, "operator-ops");
    let ops_status = || {
        let ch = ops.channel(&c.grpc, &Identity::Coordinator).unwrap();
        async move {
            CoordinatorClient::new(ch)
                .status(v1::StatusRequest {})
                .await
                .map(|r| r.into_inner())
        }
    };
    until(
        Duration::from_secs(240),
        "the campaign with a private company to finish",
        || async { ops_status().await.is_ok_and(|s| s.finished) },
    )
    .await;
    let eps = finished(&dir);
    assert_eq!(eps.iter().filter(|e| e["phase"] == "train").count(), 12);
    assert_eq!(eps.iter().filter(|e| e["phase"] == "eval").count(), 4);
    // A trained, from episodes its own learner decided.
    let op_a = tls(&pki, "operator-a-ops");
    let la_as =
        |t: &Transport| LearnerClient::new(t.channel(&la.grpc, &Identity::learner("A")).unwrap());
    let i = la_as(&op_a)
        .info(v1::InfoRequest {})
        .await
        .unwrap()
        .into_inner();
    assert!(i.weights_private, "{i:?}");
    assert!(i.version >= 12 && i.episodes_accepted >= 12, "{i:?}");
    assert!(
        i.act_decisions > 0 && i.act_requests > 0 && i.act_forwards > 0,
        "{i:?}"
    );
    // The coordinator followed A's versions (lockstep and reports depend on them)...
    let st = ops_status().await.unwrap();
    let a_entry = st.learners.iter().find(|l| l.fleet == "A").unwrap();
    assert_eq!(a_entry.weights_version, i.version);
    // ...and no Weights message of A was ever sent: not by A's learner, not relayed by the
    // coordinator, not received by the actor. B's went all the way, as before.
    let la_m = scrape(&la.metrics);
    let lb_m = scrape(&lb.metrics);
    assert_eq!(
        metric(&la_m, "skysep_learner_weights_sent_total"),
        Some(0.0),
        "{la_m}"
    );
    assert!(metric(&lb_m, "skysep_learner_weights_sent_total").unwrap() > 0.0);
    let c_m = scrape(&cmetrics);
    assert!(
        metric(
            &c_m,
            "skysep_coordinator_weights_relayed_total{fleet=\"B\"}"
        )
        .unwrap()
            > 0.0,
        "{c_m}"
    );
    assert!(
        !c_m.contains("skysep_coordinator_weights_relayed_total{fleet=\"A\"}"),
        "{c_m}"
    );
    let a_m = scrape(&ametrics);
    assert!(
        metric(&a_m, "skysep_actor_weights_received_total{fleet=\"B\"}").unwrap() > 0.0,
        "{a_m}"
    );
    assert!(
        !a_m.contains("skysep_actor_weights_received_total{fleet=\"A\"}"),
        "{a_m}"
    );
    assert!(metric(&a_m, "skysep_actor_act_steps").unwrap() > 0.0);
    // 2 slots: at most one thread beyond the slots' own, however idle the host.
    let extra = metric(&a_m, "skysep_actor_act_extra_threads");
    assert!(extra.is_some_and(|x| x == 0.0 || x == 1.0), "{a_m}");
    drop(a1);
    // GetWeights and WatchWeights on A: refused with the trust layer's statuses to the
    // coordinator, the actor, B's operator and the platform operator...
    for who in ["coordinator", "actor-a1", "operator-b-ops", "operator-ops"] {
        let t = tls(&pki, who);
        let get = la_as(&t).get_weights(v1::GetWeightsRequest {}).await;
        let watch = la_as(&t).watch_weights(v1::WatchWeightsRequest {}).await;
        for (rpc, code) in [
            ("GetWeights", get.err().map(|e| e.code())),
            ("WatchWeights", watch.err().map(|e| e.code())),
        ] {
            assert_eq!(code, Some(Code::PermissionDenied), "{who} {rpc}");
        }
    }
    let e = la_as(&tls(&pki, "coordinator"))
        .get_weights(v1::GetWeightsRequest {})
        .await
        .unwrap_err();
    assert!(
        e.message().contains("weights are private"),
        "{}",
        e.message()
    );
    // An Act stream without a ticket is refused, and an operator may not act at all.
    let open = v1::ActRequest {
        open: vec![v1::ActOpen {
            handle: 7,
            fleet: "A".into(),
            episode_id: "forged".into(),
            ticket: None,
            seed: 0,
            sample: true,
            min_version: 0,
        }],
        ..Default::default()
    };
    let mut act = la_as(&tls(&pki, "actor-a1"))
        .act(tokio_stream::iter(vec![open.clone()]))
        .await
        .unwrap()
        .into_inner();
    let r = act.message().await.unwrap().unwrap();
    assert!(r.opened.is_empty() && r.decision.is_empty(), "{r:?}");
    assert_eq!(r.refused.len(), 1, "{r:?}");
    assert_eq!(r.refused[0].handle, 7);
    assert_eq!(Code::from(r.refused[0].code), Code::PermissionDenied);
    assert!(
        r.refused[0].message.starts_with("no ticket"),
        "{}",
        r.refused[0].message
    );
    let e = la_as(&op_a)
        .act(tokio_stream::iter(vec![open]))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::PermissionDenied);
    // Nothing was sent by any of those refusals.
    assert_eq!(
        metric(&scrape(&la.metrics), "skysep_learner_weights_sent_total"),
        Some(0.0)
    );
    // ...and served to A's own operator (the counter counts what it sends).
    let w = la_as(&op_a)
        .get_weights(v1::GetWeightsRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(w.version, i.version);
    assert_eq!(
        metric(&scrape(&la.metrics), "skysep_learner_weights_sent_total"),
        Some(1.0)
    );
    // The checkpoint stays on A's side.
    assert!(ck.exists());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_private_learner_killed_mid_episode_fails_its_episodes_and_the_campaign_stays_exact() {
    killed_mid_episode(false).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_private_learner_killed_mid_episode_on_the_act_socket_keeps_the_campaign_exact() {
    killed_mid_episode(true).await;
}

/// A's private learner kill -9ed while an actor of 2 slots is mid-`Act`, then restarted on its
/// checkpoint: every episode ends exactly once. Plaintext uses the `Act` stream; mutual TLS
/// the Act connection over the learner's Unix socket (docs/privacy.md#the-act-socket).
async fn killed_mid_episode(tls: bool) {
    let dir = tmpdir(if tls { "privkilltls" } else { "privkill" });
    const EPISODES: u64 = 120;
    let exp = private_campaign(&dir, EPISODES, 0, "rule-based:Y");
    let pki = tls.then(|| pki_dev(&dir, "A,B", "a1"));
    let flags = |who: &str| match &pki {
        Some(p) => vec![s("--tls-dir"), tls_dir(p, who)],
        None => vec![],
    };
    let cflags = flags("coordinator");
    let cflags: Vec<&str> = cflags.iter().map(String::as_str).collect();
    let c = coordinator(&dir, &exp, "127.0.0.1:0", &cflags);
    let ck = dir.join("A.safetensors").display().to_string();
    let sockets = dir.join("sockets");
    let socket_flags = match tls {
        true => vec![
            s("--act-socket-dir"),
            sockets.display().to_string(),
            s("--metrics-listen"),
            s("127.0.0.1:0"),
        ],
        false => vec![],
    };
    // The first learner binds any free port; its restart takes the same one, in place.
    let la_args = |tag: &str, listen: &str| {
        Proc::start(
            "skysep-learner",
            &[
                s("--fleet"),
                s("A"),
                s("--listen"),
                s(listen),
                s("--device"),
                s("cpu"),
                s("--threads"),
                s("1"),
                s("--coordinator"),
                c.grpc.clone(),
                s("--private"),
                s("--checkpoint"),
                ck.clone(),
                s("--checkpoint-every"),
                s("5"),
            ]
            .into_iter()
            .chain(flags("learner-a"))
            .chain(socket_flags.clone())
            .collect::<Vec<_>>(),
            &dir,
            tag,
            true,
        )
    };
    let mut la = la_args("la1", "127.0.0.1:0");
    let listen = la.grpc.trim_start_matches("http://").to_string();
    let _a1 = if tls {
        let mut args = vec![
            s("--coordinator"),
            c.grpc.clone(),
            s("--id"),
            s("a1"),
            s("--slots"),
            s("2"),
        ];
        args.extend(flags("actor-a1"));
        let a1 = Proc::start("skysep-actor", &args, &dir, "a1", false);
        until(T, "some episodes", || async { finished(&dir).len() >= 10 }).await;
        a1
    } else {
        // Under plaintext nobody is authenticated, so nobody gets a private learner's weights.
        let e = learner_client(&la.grpc)
            .await
            .get_weights(v1::GetWeightsRequest {})
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::PermissionDenied, "{}", e.message());
        let a1 = actor(&dir, "a1", &c.grpc, 2);
        until(T, "some episodes", || async {
            status(&c.grpc).await.is_some_and(|s| s.episodes_done >= 10)
        })
        .await;
        a1
    };
    // Two slots keep two Act streams open nearly all the time: the kill lands mid-episode.
    la.kill9();
    let before = finished(&dir).len() as u64;
    assert!(
        before < EPISODES,
        "the run ended before the kill; it needs more episodes"
    );
    tokio::time::sleep(Duration::from_millis(300)).await;
    let la2 = la_args("la2", &listen);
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
        (0..EPISODES).collect::<Vec<_>>(),
        "every episode index exactly once ({before} done before the kill)"
    );
    let log = std::fs::read_to_string(dir.join("a1.log")).unwrap();
    // The kill fails the episodes in flight at A's learner: those it was deciding (Act), or,
    // where the kill lands after their last step, their push, which the restarted learner
    // refuses (their tickets name the killed generation). Which one depends on where in the
    // episodes the kill lands.
    let failed: Vec<&str> = log
        .lines()
        .filter(|l| l.contains("episode failed"))
        .collect();
    assert!(
        failed
            .iter()
            .any(|l| l.contains("Act") || l.contains("learner A")),
        "the actor failed the episodes it had in flight through A's learner: {log}"
    );
    if tls {
        // Mid-episode, or within the half second a group with no episode keeps it, the
        // connection breaks; later between episodes the dial fails. Both are the Act
        // connection's, not the stream's.
        let dial = format!("connect {listen}: ");
        let act: Vec<&&str> = failed.iter().filter(|l| l.contains("Act")).collect();
        assert!(
            act.is_empty()
                || act
                    .iter()
                    .any(|l| l.contains("Act connection") || l.contains(&dial)),
            "under TLS the episodes were on the Act connection, or dialling it, when it broke: {log}"
        );
        // The killed learner's socket stays behind, never reused: the restart has its own,
        // and the actor's later episodes asked over it.
        let names = std::fs::read_dir(&sockets).unwrap().count();
        assert_eq!(names, 2, "one socket per learner process");
        let over_socket = metric(
            &scrape(&la2.metrics),
            "skysep_learner_act_socket_connections_total",
        );
        assert!(over_socket.is_some_and(|n| n >= 1.0), "{over_socket:?}");
    }
}

/// One Act request on `act` and its answer.
async fn act_once(
    tx: &tokio::sync::mpsc::Sender<v1::ActRequest>,
    act: &mut tonic::Streaming<v1::ActResponse>,
    req: v1::ActRequest,
) -> v1::ActResponse {
    tx.send(req).await.unwrap();
    tokio::time::timeout(T, act.message())
        .await
        .expect("an Act answer")
        .unwrap()
        .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_actor_gets_one_open_per_ticket_and_at_most_its_episodes_steps_aircraft_and_dynamics() {
    use prost::Message;
    let dir = tmpdir("actgrant");
    let pki = pki_dev(&dir, "A,B", "a1");
    let exp = private_campaign(&dir, 4, 0, "rule-based:Y");
    let c = coordinator(
        &dir,
        &exp,
        "127.0.0.1:0",
        &["--tls-dir", &tls_dir(&pki, "coordinator")],
    );
    let la = learner(
        &dir,
        "la",
        "A",
        Some(&c.grpc),
        &["--tls-dir", &tls_dir(&pki, "learner-a"), "--private"],
    );
    // The attacker holds a1's own certificate and opens a1's own session: two assignments.
    let a1 = tls(&pki, "actor-a1");
    let (stx, srx) = tokio::sync::mpsc::channel(4);
    stx.send(v1::ActorMessage {
        msg: Some(v1::actor_message::Msg::Hello(v1::ActorHello {
            actor_id: "a1".into(),
            slots: 3,
        })),
    })
    .await
    .unwrap();
    let mut session = CoordinatorClient::new(a1.channel(&c.grpc, &Identity::Coordinator).unwrap())
        .actor_session(tokio_stream::wrappers::ReceiverStream::new(srx))
        .await
        .unwrap()
        .into_inner();
    let mut grants = Vec::new();
    while grants.len() < 3 {
        let m = tokio::time::timeout(T, session.message())
            .await
            .expect("three assignments")
            .unwrap()
            .unwrap();
        if let Some(v1::coordinator_message::Msg::Assignment(a)) = m.msg {
            let fa = a.fleets.iter().find(|f| f.private_weights).unwrap();
            grants.push((a.episode_id.clone(), fa.ticket.clone().unwrap()));
        }
    }
    // Each ticket carries the scenario's budget for A's part of the episode.
    let sc = skysep_sim::Scenario::frisco();
    let a_aircraft = sc.fleets[sc.fleet_index("A").unwrap()].aircraft();
    let claims = v1::TicketClaims::decode(grants[0].1.claims.as_slice()).unwrap();
    assert_eq!(
        (claims.max_steps, claims.max_rows as usize),
        (sc.horizon_steps, a_aircraft)
    );
    let open = |handle: u32, (id, ticket): &(String, v1::Ticket)| v1::ActOpen {
        handle,
        fleet: "A".into(),
        episode_id: id.clone(),
        ticket: Some(ticket.clone()),
        seed: 1,
        sample: true,
        min_version: 0,
    };
    // ...and what the ownship check needs: X's a_f over one step in speed-feature units.
    let x = sc.config("X").unwrap();
    let m = (x.accel_mps2 * sc.timing.dt_s / sc.observation.speed_scale_mps) as f32;
    assert_eq!(
        (claims.max_speed_change, claims.command_delay_steps),
        (m, 0)
    );
    // Aircraft 0, 1, ... at these speeds.
    let step = |handle: u32, step: u32, speeds: &[f32]| v1::ActStep {
        handle,
        step,
        features: 4,
        own: speeds.iter().flat_map(|&v| [0.5, v, 0.2, 0.0]).collect(),
        intruder_counts: vec![0; speeds.len()],
        intruders: vec![],
        aircraft: (0..speeds.len() as u32).collect(),
    };
    // Speeds that follow the decided actions, as the simulator would fly them.
    let follow = |speeds: &mut [f32], d: &v1::ActDecision| {
        for (v, &a) in speeds.iter_mut().zip(&d.actions) {
            *v += (a as f32 - 1.0) * m * 0.5;
        }
    };
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let mut act = LearnerClient::new(a1.channel(&la.grpc, &Identity::learner("A")).unwrap())
        .act(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    let refusal = |r: &v1::ActResponse| {
        assert_eq!(r.refused.len(), 1, "{r:?}");
        (Code::from(r.refused[0].code), r.refused[0].message.clone())
    };
    // The first ticket: the whole budget of steps answered, one more refused.
    let r = act_once(
        &tx,
        &mut act,
        v1::ActRequest {
            open: vec![open(1, &grants[0])],
            ..Default::default()
        },
    )
    .await;
    assert_eq!(r.opened.len(), 1, "{r:?}");
    let mut speeds = vec![0.3; a_aircraft];
    for k in 0..sc.horizon_steps {
        let r = act_once(
            &tx,
            &mut act,
            v1::ActRequest {
                step: vec![step(1, k, &speeds)],
                ..Default::default()
            },
        )
        .await;
        assert_eq!(r.decision.len(), 1, "step {k}: {r:?}");
        follow(&mut speeds, &r.decision[0]);
    }
    let r = act_once(
        &tx,
        &mut act,
        v1::ActRequest {
            step: vec![step(1, sc.horizon_steps, &speeds[..1])],
            ..Default::default()
        },
    )
    .await;
    let (code, msg) = refusal(&r);
    assert_eq!(code, Code::ResourceExhausted, "{msg}");
    assert!(msg.contains("its ticket's budget"), "{msg}");
    // ...and the same ticket cannot open the episode again, on this stream or another.
    let r = act_once(
        &tx,
        &mut act,
        v1::ActRequest {
            open: vec![open(2, &grants[0])],
            ..Default::default()
        },
    )
    .await;
    let (code, msg) = refusal(&r);
    assert_eq!(code, Code::AlreadyExists, "{msg}");
    // The second ticket: a step with more aircraft than A flies ends that episode.
    let r = act_once(
        &tx,
        &mut act,
        v1::ActRequest {
            open: vec![open(3, &grants[1])],
            step: vec![],
            ..Default::default()
        },
    )
    .await;
    assert_eq!(r.opened.len(), 1, "{r:?}");
    let r = act_once(
        &tx,
        &mut act,
        v1::ActRequest {
            step: vec![step(3, 0, &vec![0.3; a_aircraft + 1])],
            ..Default::default()
        },
    )
    .await;
    let (code, msg) = refusal(&r);
    assert_eq!(code, Code::InvalidArgument, "{msg}");
    assert!(msg.contains("this episode's ticket allows"), "{msg}");
    // The third ticket: ownship rows that the dynamics cannot give after the learner's own
    // decision (a speed change the decided action does not allow) end that episode.
    let r = act_once(
        &tx,
        &mut act,
        v1::ActRequest {
            open: vec![open(4, &grants[2])],
            step: vec![step(4, 0, &[0.3, 0.3])],
            ..Default::default()
        },
    )
    .await;
    assert_eq!((r.opened.len(), r.decision.len()), (1, 1), "{r:?}");
    let mut speeds = vec![0.3, 0.3];
    follow(&mut speeds, &r.decision[0]);
    // Aircraft 0 one full a_f step the wrong way: against hold or either command.
    speeds[0] += if r.decision[0].actions[0] == 2 { -m } else { m };
    let r = act_once(
        &tx,
        &mut act,
        v1::ActRequest {
            step: vec![step(4, 1, &speeds)],
            ..Default::default()
        },
    )
    .await;
    let (code, msg) = refusal(&r);
    assert_eq!(code, Code::InvalidArgument, "{msg}");
    assert!(msg.contains("aircraft 0's speed went"), "{msg}");
    // Every refusal is audited, naming the actor.
    drop(tx);
    until(T, "the refusals in A's audit log", || async {
        la.log_text()
            .lines()
            .filter(|l| l.contains("Act open or step refused") && l.contains("actor/a1"))
            .count()
            >= 4
    })
    .await;
}

/// One frame of an Act connection sent, and the learner's answer to it.
async fn frame_answer(
    c: &mut (impl tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin),
    req: &v1::ActRequest,
) -> v1::ActFrame {
    use prost::Message;
    let mut buf = Vec::new();
    skysep_node::act_wire::write_frame(c, req, &mut buf)
        .await
        .unwrap();
    let read = skysep_node::act_wire::read_frame(c, 1 << 24, &mut buf);
    assert!(tokio::time::timeout(T, read).await.unwrap().unwrap());
    v1::ActFrame::decode(&buf[..]).unwrap()
}

/// The learner's last frame on `c`: the status that ended the connection.
async fn end_of(c: &mut (impl tokio::io::AsyncRead + Unpin)) -> (Code, String) {
    use prost::Message;
    let mut buf = Vec::new();
    let read = skysep_node::act_wire::read_frame(c, 1 << 24, &mut buf);
    assert!(tokio::time::timeout(T, read).await.unwrap().unwrap());
    let end = v1::ActFrame::decode(&buf[..])
        .unwrap()
        .end
        .expect("an end frame");
    (Code::from(end.code), end.message)
}

/// Step `k` of episode handle 1, one aircraft with no intruders.
fn one_aircraft_step(k: u32) -> v1::ActRequest {
    v1::ActRequest {
        step: vec![v1::ActStep {
            handle: 1,
            step: k,
            features: 4,
            own: vec![0.5, 0.3, 0.2, 0.0],
            intruder_counts: vec![0],
            intruders: vec![],
            aircraft: vec![0],
        }],
        ..Default::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_act_connection_answers_only_actors_and_ends_a_hostile_frame_with_its_status() {
    use rustls::pki_types::pem::PemObject;
    use skysep_node::act_wire;
    use tokio::io::AsyncWriteExt;
    let dir = tmpdir("actconn");
    let pki = pki_dev(&dir, "A,B", "a1");
    let la = learner(
        &dir,
        "la",
        "A",
        None,
        &["--tls-dir", &tls_dir(&pki, "learner-a"), "--private"],
    );
    let files = |who: &str| TlsFiles::load(&pki.join(who)).unwrap();
    let dial = |who: &str| {
        let f = files(who);
        let addr = la.grpc.clone();
        async move {
            act_wire::connect(&f, &addr, &Identity::learner("A"), None)
                .await
                .unwrap()
                .expect("the learner offers the Act connection")
        }
    };
    // No client certificate: the handshake passes (health needs none on this port), the
    // connection is ended UNAUTHENTICATED before anything is read.
    let mut roots = rustls::RootCertStore::empty();
    for c in rustls::pki_types::CertificateDer::pem_slice_iter(&files("actor-a1").ca_pem) {
        roots.add(c.unwrap()).unwrap();
    }
    #[allow(deprecated)]
    let provider = std::sync::Arc::new(rustls::crypto::ring::default_provider());
    let mut anon = rustls::ClientConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .unwrap()
        .with_root_certificates(roots)
        .with_no_client_auth();
    anon.alpn_protocols = vec![act_wire::ALPN.to_vec()];
    let tcp = tokio::net::TcpStream::connect(la.grpc.trim_start_matches("http://"))
        .await
        .unwrap();
    let name = rustls::pki_types::ServerName::try_from("learner.a.skysep").unwrap();
    let mut c = tokio_rustls::TlsConnector::from(std::sync::Arc::new(anon))
        .connect(name, tcp)
        .await
        .unwrap();
    let (code, msg) = end_of(&mut c).await;
    assert_eq!(code, Code::Unauthenticated, "{msg}");
    assert!(msg.contains("a client certificate is required"), "{msg}");
    // A verified identity the rule does not name (the coordinator's): PERMISSION_DENIED.
    let mut c = dial("coordinator").await;
    let (code, msg) = end_of(&mut c).await;
    assert_eq!(code, Code::PermissionDenied, "{msg}");
    assert!(msg.contains("may not call /skysep.v1.Learner/Act"), "{msg}");
    // An actor: answered, one request after another, as on the Act stream.
    let mut c = dial("actor-a1").await;
    let open = v1::ActRequest {
        open: vec![v1::ActOpen {
            handle: 1,
            fleet: "A".into(),
            episode_id: "conn-1".into(),
            ticket: None,
            seed: 1,
            sample: true,
            min_version: 0,
        }],
        ..Default::default()
    };
    let r = frame_answer(&mut c, &open).await.response.unwrap();
    assert_eq!(r.opened.len(), 1, "{r:?}");
    let step = one_aircraft_step;
    for k in 0..3 {
        let r = frame_answer(&mut c, &step(k)).await.response.unwrap();
        assert_eq!((r.decision.len(), r.decision[0].step), (1, k), "{r:?}");
    }
    // A value out of range refuses that episode only; the connection goes on.
    let mut bad = step(3);
    bad.step[0].own[0] = 65.0;
    let r = frame_answer(&mut c, &bad).await.response.unwrap();
    assert_eq!(r.refused.len(), 1, "{r:?}");
    assert!(r.refused[0].message.contains("outside"), "{r:?}");
    // The same episode id again: a ticket grants one open, on any transport.
    let r = frame_answer(&mut c, &open).await.response.unwrap();
    assert_eq!(Code::from(r.refused[0].code), Code::AlreadyExists, "{r:?}");
    // A frame announced over the message limit ends the connection before its body is read.
    c.write_all(&(64u32 << 20).to_be_bytes()).await.unwrap();
    c.flush().await.unwrap();
    let (code, msg) = end_of(&mut c).await;
    assert_eq!(code, Code::ResourceExhausted, "{msg}");
    assert!(msg.contains("67108864 bytes"), "{msg}");
    // Bytes that are not an ActRequest end it too.
    let mut c = dial("actor-a1").await;
    c.write_all(&[0, 0, 0, 3, 0xff, 0xff, 0xff]).await.unwrap();
    c.flush().await.unwrap();
    let (code, msg) = end_of(&mut c).await;
    assert_eq!(code, Code::InvalidArgument, "{msg}");
    assert!(msg.contains("not an ActRequest"), "{msg}");
    // A server that does not speak it (the coordinator's: gRPC only) refuses the protocol in
    // the handshake, which tells an actor to use the `Act` stream there.
    let exp = private_campaign(&dir, 4, 0, "rule-based:Y");
    let c = coordinator(
        &dir,
        &exp,
        "127.0.0.1:0",
        &["--tls-dir", &tls_dir(&pki, "coordinator")],
    );
    let none = act_wire::connect(&files("actor-a1"), &c.grpc, &Identity::Coordinator, None).await;
    assert!(matches!(none, Ok(None)), "{:?}", none.map(|c| c.is_some()));
    // gRPC on the learner's port is unchanged.
    let info = LearnerClient::new(
        tls(&pki, "coordinator")
            .channel(&la.grpc, &Identity::learner("A"))
            .unwrap(),
    )
    .info(v1::InfoRequest {})
    .await
    .unwrap()
    .into_inner();
    assert_eq!(info.fleet, "A");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_act_socket_serves_only_act_to_actors_under_the_same_tls_and_goes_with_its_learner() {
    use skysep_node::act_wire;
    use std::os::unix::fs::PermissionsExt;
    let dir = tmpdir("actsock");
    let pki = pki_dev(&dir, "A,B", "a1");
    let sockets = dir.join("sockets");
    let mut la = learner(
        &dir,
        "la",
        "A",
        None,
        &[
            "--tls-dir",
            &tls_dir(&pki, "learner-a"),
            "--private",
            "--act-socket-dir",
            sockets.to_str().unwrap(),
            "--metrics-listen",
            "127.0.0.1:0",
        ],
    );
    // The directory is made for this user alone; the socket is named per process.
    let mode = std::fs::metadata(&sockets).unwrap().permissions().mode();
    assert_eq!(mode & 0o777, 0o700, "{mode:o}");
    let found: Vec<PathBuf> = std::fs::read_dir(&sockets)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(found.len(), 1, "{found:?}");
    let socket = found[0].to_str().unwrap().to_string();
    let name = found[0].file_name().unwrap().to_str().unwrap();
    assert!(
        name.starts_with("act-A-") && name.ends_with(".sock"),
        "{name}"
    );
    let files = |who: &str| TlsFiles::load(&pki.join(who)).unwrap();
    // Nothing listens at this TCP address, so an answer can only come over the socket.
    let nowhere = "https://127.0.0.1:9";
    let dial = |who: &str, addr: &str, socket: Option<&str>| {
        let (f, addr, socket) = (files(who), addr.to_string(), socket.map(str::to_string));
        async move { act_wire::connect(&f, &addr, &Identity::learner("A"), socket.as_deref()).await }
    };
    let mut c = dial("actor-a1", nowhere, Some(&socket))
        .await
        .unwrap()
        .expect("the socket speaks the Act connection");
    let open = v1::ActRequest {
        open: vec![v1::ActOpen {
            handle: 1,
            fleet: "A".into(),
            episode_id: "sock-1".into(),
            seed: 1,
            sample: true,
            ..Default::default()
        }],
        ..Default::default()
    };
    let r = frame_answer(&mut c, &open).await.response.unwrap();
    assert_eq!(r.opened.len(), 1, "{r:?}");
    let r = frame_answer(&mut c, &one_aircraft_step(0))
        .await
        .response
        .unwrap();
    assert_eq!(r.decision.len(), 1, "{r:?}");
    let over_socket = |m: &str| metric(m, "skysep_learner_act_socket_connections_total");
    assert_eq!(over_socket(&scrape(&la.metrics)), Some(1.0));
    // The same rule as on the port: a verified identity it does not name is refused.
    let mut c = dial("coordinator", nowhere, Some(&socket))
        .await
        .unwrap()
        .unwrap();
    let (code, msg) = end_of(&mut c).await;
    assert_eq!(code, Code::PermissionDenied, "{msg}");
    // gRPC is not served there: a client asking for HTTP/2 alone is refused in the handshake.
    let mut h2 = skysep_node::act_wire::client_config(&files("actor-a1")).unwrap();
    h2.alpn_protocols = vec![b"h2".to_vec()];
    let unix = tokio::net::UnixStream::connect(&socket).await.unwrap();
    let server = rustls::pki_types::ServerName::try_from("learner.a.skysep").unwrap();
    let refused = tokio_rustls::TlsConnector::from(std::sync::Arc::new(h2))
        .connect(server, unix)
        .await;
    assert!(refused.is_err(), "HTTP/2 over the Act socket was accepted");
    // A socket this host does not have (the learner runs elsewhere): TCP is used.
    let missing = sockets.join("act-A-00000000.sock");
    let c = dial("actor-a1", &la.grpc, Some(missing.to_str().unwrap())).await;
    assert!(matches!(c, Ok(Some(_))), "no fallback to TCP");
    // Only the actor's connection over the socket counts: not the refused one, not TCP.
    assert_eq!(over_socket(&scrape(&la.metrics)), Some(1.0));
    // The socket goes with its learner.
    assert!(la.term().success());
    assert!(!found[0].exists(), "the socket outlived its learner");
}
