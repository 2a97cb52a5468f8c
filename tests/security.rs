//! Trust between companies on real processes: a campaign over mutual TLS with tickets, then
//! every identity against every RPC (docs/security.md#authorization), refused ones changing
//! nothing.

#![allow(clippy::unwrap_used)]

mod common;

use std::path::Path;
use std::time::Duration;

use common::*;
use skysep_node::identity::Identity;
use skysep_node::tls::{TlsFiles, Transport};
use skysep_proto::v1;
use skysep_proto::v1::coordinator_client::CoordinatorClient;
use skysep_proto::v1::learner_client::LearnerClient;
use tonic::Code;
use tonic::transport::Channel;

fn tls(pki: &Path, who: &str) -> Transport {
    Transport::Tls(std::sync::Arc::new(TlsFiles::load(&pki.join(who)).unwrap()))
}

/// A TLS channel that trusts the CA but shows no client certificate.
fn no_cert(pki: &Path, addr: &str, server: &Identity) -> Channel {
    let ca = std::fs::read(pki.join("ca/ca.pem")).unwrap();
    let url = addr.replace("http://", "https://");
    skysep_node::client::endpoint(&url)
        .unwrap()
        .tls_config(
            tonic::transport::ClientTlsConfig::new()
                .ca_certificate(tonic::transport::Certificate::from_pem(ca))
                .domain_name(server.server_name().unwrap()),
        )
        .unwrap()
        .connect_lazy()
}

fn tls_dir_args(pki: &Path, who: &str) -> Vec<String> {
    vec![s("--tls-dir"), pki.join(who).display().to_string()]
}

/// What a call got: allowed (it was answered, or refused for a reason the authorized caller
/// expects, see [`calls`]), refused by authentication or authorization, or failed otherwise
/// (never what the matrix expects, so an unrelated failure cannot pass as "allowed").
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Got {
    Allowed,
    Unauthenticated,
    Denied,
    Failed(Code),
}

fn got<T>(r: &Result<T, tonic::Status>) -> Got {
    match r {
        Ok(_) => Got::Allowed,
        Err(s) if s.code() == Code::Unauthenticated => Got::Unauthenticated,
        Err(s) if s.code() == Code::PermissionDenied => Got::Denied,
        Err(s) => Got::Failed(s.code()),
    }
}

/// One episode chunk of fleet A with no ticket.
fn fabricated(id: &str) -> Vec<v1::TrajectoryChunk> {
    let mut t = skysep_sim::trajectory::Transitions::default();
    t.push(0, &[0.5, 0.1, 0.0, 0.0], &[], 1, -1.1, 0.0, -0.01);
    skysep_proto::convert::chunks("A", id, 0, &t)
}

/// Calls every RPC of the coordinator and of A's learner over `coord`/`la`; the outcomes in
/// the order of [`RPCS`].
async fn calls(coord: Channel, la: Channel, la_addr: &str, actor_id: &str) -> Vec<Got> {
    let mut c = CoordinatorClient::new(coord);
    let mut l = LearnerClient::new(la);
    let reg = c
        .register_learner(v1::RegisterLearnerRequest {
            fleet: "A".into(),
            address: la_addr.into(),
            started_unix_ms: 0,
            ..Default::default()
        })
        .await;
    let hello = v1::ActorMessage {
        msg: Some(v1::actor_message::Msg::Hello(v1::ActorHello {
            actor_id: actor_id.into(),
            slots: 1,
        })),
    };
    // A session is allowed once it starts (its first message comes back).
    let session = match c.actor_session(tokio_stream::iter(vec![hello])).await {
        Ok(r) => r.into_inner().message().await.map(|_| ()),
        Err(e) => Err(e),
    };
    let status = c.status(v1::StatusRequest {}).await;
    let push = l
        .push_episode(tokio_stream::iter(fabricated(&format!(
            "forged-{actor_id}"
        ))))
        .await;
    let get = l.get_weights(v1::GetWeightsRequest {}).await;
    let watch = l.watch_weights(v1::WatchWeightsRequest {}).await;
    let info = l.info(v1::InfoRequest {}).await;
    vec![
        got(&reg),
        got(&session),
        got(&status),
        // An actor passes the rule, then its ticketless push is refused by the ticket check.
        match &push {
            Err(s)
                if s.code() == Code::PermissionDenied && s.message().starts_with("no ticket") =>
            {
                Got::Allowed
            }
            r => got(r),
        },
        got(&get),
        got(&watch),
        got(&info),
    ]
}

const RPCS: [&str; 7] = [
    "RegisterLearner(A)",
    "ActorSession",
    "Status",
    "PushEpisode on A",
    "GetWeights on A",
    "WatchWeights on A",
    "Info on A",
];

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn companies_train_over_mutual_tls_and_every_identity_gets_exactly_its_rights() {
    let dir = tmpdir("security");
    let pki = pki_dev(&dir, "A,B", "a1,rogue");
    let exp = campaign(&dir, 12, 4, "ppoa2c:X", "ppoa2c:Y");
    let mut cargs = tls_dir_args(&pki, "coordinator");
    cargs.push(s("--stay"));
    let cargs: Vec<&str> = cargs.iter().map(String::as_str).collect();
    let c = coordinator(&dir, &exp, "127.0.0.1:0", &cargs);
    let la_tls = tls_dir_args(&pki, "learner-a");
    let lb_tls = tls_dir_args(&pki, "learner-b");
    let la = learner(
        &dir,
        "la",
        "A",
        Some(&c.grpc),
        &[
            &la_tls[0],
            &la_tls[1],
            "--config",
            "X",
            "--health-listen",
            "127.0.0.1:0",
        ],
    );
    let lb = learner(
        &dir,
        "lb",
        "B",
        Some(&c.grpc),
        &[&lb_tls[0], &lb_tls[1], "--config", "Y"],
    );
    let a1_tls = tls_dir_args(&pki, "actor-a1");
    let a1 = Proc::start(
        "skysep-actor",
        &[
            s("--coordinator"),
            c.grpc.clone(),
            s("--slots"),
            s("2"),
            a1_tls[0].clone(),
            a1_tls[1].clone(),
            // An instance of certificate a1, as a scaled deployment runs it.
            s("--instance"),
            s("w1"),
        ],
        &dir,
        "a1",
        false,
    );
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
    // The whole campaign runs over TLS with tickets: exactly its episodes.
    until(
        Duration::from_secs(240),
        "the TLS campaign to finish",
        || async { ops_status().await.is_ok_and(|s| s.finished) },
    )
    .await;
    drop(a1);
    let eps = finished(&dir);
    assert_eq!(eps.iter().filter(|e| e["phase"] == "train").count(), 12);
    assert_eq!(eps.iter().filter(|e| e["phase"] == "eval").count(), 4);
    // Every episode ran, tickets and all, under the instance session a1/w1.
    assert!(eps.iter().all(|e| e["actor"] == "a1/w1"));
    let op_a = tls(&pki, "operator-a-ops");
    let info_a = || {
        let ch = op_a.channel(&la.grpc, &Identity::learner("A")).unwrap();
        async move {
            LearnerClient::new(ch)
                .info(v1::InfoRequest {})
                .await
                .unwrap()
                .into_inner()
        }
    };
    let before = info_a().await;
    assert!(before.episodes_accepted >= 12, "{before:?}");
    let status_before = ops_status().await.unwrap();

    // Every identity against every RPC.
    let a = Identity::learner("A");
    let co = Identity::Coordinator;
    use Got::{Allowed as Y, Denied as N};
    let who: [(&str, [Got; 7]); 8] = [
        ("coordinator", [N, N, N, N, Y, Y, Y]),
        ("learner-a", [Y, N, N, N, N, N, Y]),
        ("learner-b", [N, N, N, N, N, N, N]),
        ("operator-a-ops", [N, N, Y, N, Y, Y, Y]),
        ("operator-b-ops", [N, N, Y, N, N, N, N]),
        ("operator-ops", [N, N, Y, N, N, N, Y]),
        ("actor-a1", [N, Y, N, Y, N, N, N]),
        ("actor-rogue", [N, N, N, Y, N, N, N]),
    ];
    for (name, want) in who {
        let t = tls(&pki, name);
        let actor_id = name.strip_prefix("actor-").unwrap_or("a1");
        let g = calls(
            t.channel(&c.grpc, &co).unwrap(),
            t.channel(&la.grpc, &a).unwrap(),
            &la.grpc.replace("http://", "https://"),
            // The rogue says hello as an instance of a1: refused, its certificate says rogue.
            if name == "actor-rogue" {
                "a1/w9"
            } else {
                actor_id
            },
        )
        .await;
        for (i, rpc) in RPCS.iter().enumerate() {
            assert_eq!(g[i], want[i], "{name} calling {rpc}");
        }
    }
    let anon = calls(
        no_cert(&pki, &c.grpc, &co),
        no_cert(&pki, &la.grpc, &a),
        &la.grpc,
        "a1",
    )
    .await;
    assert!(
        anon.iter().all(|g| *g == Got::Unauthenticated),
        "no certificate: {anon:?}"
    );
    let e = CoordinatorClient::new(no_cert(&pki, &c.grpc, &co))
        .status(v1::StatusRequest {})
        .await
        .unwrap_err();
    println!("no certificate, Status: {:?}: {}", e.code(), e.message());

    // Refusals name the identity and the rule.
    let e = LearnerClient::new(tls(&pki, "actor-a1").channel(&la.grpc, &a).unwrap())
        .get_weights(v1::GetWeightsRequest {})
        .await
        .unwrap_err();
    assert!(
        e.message().contains("spiffe://skysep/actor/a1") && e.message().contains("rule `"),
        "{}",
        e.message()
    );
    println!("actor a1, GetWeights on A: {:?}: {}", e.code(), e.message());
    let e = CoordinatorClient::new(tls(&pki, "learner-b").channel(&c.grpc, &co).unwrap())
        .register_learner(v1::RegisterLearnerRequest {
            fleet: "A".into(),
            address: lb.grpc.replace("http://", "https://"),
            started_unix_ms: u64::MAX / 2,
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::PermissionDenied, "{e:?}");
    assert!(e.message().contains("company/B/learner"), "{}", e.message());
    println!(
        "B's learner registering as A: {:?}: {}",
        e.code(),
        e.message()
    );

    // A client that dials A's learner but is answered by B's refuses the server.
    let wrong = tls(&pki, "operator-a-ops").channel(&lb.grpc, &a).unwrap();
    assert!(
        LearnerClient::new(wrong)
            .info(v1::InfoRequest {})
            .await
            .is_err()
    );
    // The container health check over TLS: a learner checks itself, with its own directory.
    let o = std::process::Command::new(bin("skysep-learner"))
        .args(["--health-check", &la.grpc])
        .args(&la_tls)
        .output()
        .unwrap();
    assert!(o.status.success(), "{o:?}");
    // The plaintext health port (for Kubernetes' gRPC probes) answers health and nothing else.
    assert!(
        !la.health.is_empty(),
        "the learner reported no health address"
    );
    let plain = skysep_node::client::channel(&format!("http://{}", la.health)).unwrap();
    let h = tonic_health::pb::health_client::HealthClient::new(plain.clone())
        .check(tonic_health::pb::HealthCheckRequest {
            service: String::new(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        h.status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );
    let e = LearnerClient::new(plain)
        .info(v1::InfoRequest {})
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::Unimplemented, "{e:?}");
    // Plaintext to a TLS server gets nowhere.
    assert!(status(&c.grpc).await.is_none());

    // Rotation: new keys and certificates of the same identities are the same peers.
    for (role, flag, value, dir) in [
        ("actor", "--id", "a1", "a1-rotated"),
        ("learner", "--company", "A", "learner-a-rotated"),
    ] {
        let o = skysep(&[
            "pki",
            "issue",
            role,
            flag,
            value,
            "--ca",
            &pki.join("ca").display().to_string(),
            "--out",
            &pki.join(dir).display().to_string(),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    let rotated = calls(
        tls(&pki, "a1-rotated").channel(&c.grpc, &co).unwrap(),
        tls(&pki, "a1-rotated").channel(&la.grpc, &a).unwrap(),
        &la.grpc,
        "a1",
    )
    .await;
    assert_eq!(rotated, [N, Y, N, Y, N, N, N], "a1 with a new certificate");
    let rotated = calls(
        tls(&pki, "learner-a-rotated")
            .channel(&c.grpc, &co)
            .unwrap(),
        tls(&pki, "learner-a-rotated")
            .channel(&la.grpc, &a)
            .unwrap(),
        &la.grpc.replace("http://", "https://"),
        "a1",
    )
    .await;
    assert_eq!(
        rotated,
        [Y, N, N, N, N, N, Y],
        "A's learner with a new certificate"
    );

    // Nothing changed: no registration, no generation, no episode, no version.
    let after = info_a().await;
    assert_eq!(
        (
            after.episodes_accepted,
            after.version,
            after.transitions_accepted
        ),
        (
            before.episodes_accepted,
            before.version,
            before.transitions_accepted
        )
    );
    let status_after = ops_status().await.unwrap();
    assert_eq!(status_after.learners, status_before.learners);
    assert_eq!(status_after.episodes_done, status_before.episodes_done);
    // Refusals are in the audit log.
    let log = la.log_text();
    assert!(
        log.contains("call refused") && log.contains("spiffe://skysep/actor/a1"),
        "no audit line in A's log"
    );
}

/// During `skysep train` another user of the machine reaches its loopback ports: plaintext
/// clients and clients holding certificates of another CA get nothing from the coordinator or
/// a learner, and the dashboard and metrics answer only with the run's token
/// (docs/security.md#the-embedded-run).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_all_in_one_run_answers_nobody_without_its_throwaway_credentials() {
    let dir = tmpdir("embedded-authn");
    let run = EmbeddedRun::start(&dir, &[]);
    assert_eq!(run.token.len(), 64, "a per-run token in the dashboard URL");
    let (_, la_addr) = run.learners.iter().find(|(f, _)| f == "A").unwrap().clone();
    let coord_addr = format!("http://{}", run.coordinator);
    let la_addr = format!("http://{la_addr}");

    // A stranger's own deployment: a CA of its own, certificates naming our identities.
    let pki = pki_dev(&dir, "A", "embedded-0");
    let strangers = [
        ("plaintext", Transport::Insecure),
        (
            "another CA's actor embedded-0",
            tls(&pki, "actor-embedded-0"),
        ),
        ("another CA's operator", tls(&pki, "operator-ops")),
        ("another CA's operator of A", tls(&pki, "operator-a-ops")),
    ];
    for (who, t) in &strangers {
        let coord = t.channel(&coord_addr, &Identity::Coordinator).unwrap();
        let la = t.channel(&la_addr, &Identity::learner("A")).unwrap();
        let status = CoordinatorClient::new(coord)
            .status(v1::StatusRequest {})
            .await;
        let mut l = LearnerClient::new(la);
        let get = l.get_weights(v1::GetWeightsRequest {}).await;
        let push = l
            .push_episode(tokio_stream::iter(fabricated("forged-by-a-local-user")))
            .await;
        for (rpc, r) in [
            ("Status", status.map(|_| ())),
            ("GetWeights on A", get.map(|_| ())),
            ("PushEpisode on A", push.map(|_| ())),
        ] {
            let e = r.expect_err(&format!("{who}: {rpc} answered during skysep train"));
            // Refused at the connection (no TLS handshake completes): the error is the
            // client's own transport's, not a status any server handler answered.
            use std::error::Error;
            assert!(
                e.source()
                    .is_some_and(|s| s.downcast_ref::<tonic::transport::Error>().is_some()),
                "{who}: {rpc}: {e:?}"
            );
        }
    }

    // The dashboard and metrics: the token, or nothing.
    for path in ["/", "/api/state", "/api/latest", "/metrics"] {
        let (code, body) = http_get(&run.dashboard, path);
        assert_eq!(code, 401, "{path} without the token: {body}");
        let (code, _) = http_get(&run.dashboard, &format!("{path}?token={}", "0".repeat(64)));
        assert_eq!(code, 401, "{path} with a wrong token");
    }
    // The run's own parties, authenticated by their throwaway certificates, are the ones
    // training: its actor holds a session and episodes finish.
    let deadline = std::time::Instant::now() + Duration::from_secs(120);
    loop {
        let (code, body) = http_get(&run.dashboard, &run.with_token("/api/state"));
        assert_eq!(code, 200, "{body}");
        let state: serde_json::Value = serde_json::from_str(&body).unwrap();
        if state["campaign"]["done"].as_u64().unwrap_or(0) >= 2 {
            assert_eq!(state["actors"][0]["id"], "embedded-0", "{state}");
            break;
        }
        assert!(std::time::Instant::now() < deadline, "no progress: {state}");
        tokio::time::sleep(Duration::from_millis(300)).await;
    }
    let (code, body) = http_get(&run.dashboard, &run.with_token("/metrics"));
    assert_eq!(code, 200);
    assert!(body.contains("skysep_"), "{body}");
    let _ = std::fs::remove_dir_all(&dir);
}
