//! The chaos test's short form: `skysep chaos` with its defaults (a campaign of the real
//! binaries through kill -9s of actors, a learner and the coordinator, a learner swap and an
//! extreme episode), in plaintext and over mutual TLS with learners batching 4 episodes per
//! update, checked from its summaries.

#![allow(clippy::unwrap_used)]

mod common;

use common::tmpdir;

/// Runs the short form (with `extra` flags) and returns its summary.
fn chaos(name: &str, extra: &[&str]) -> serde_json::Value {
    let dir = tmpdir(name);
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_skysep"))
        .args(["chaos", "--seed", "7", "--out"])
        .arg(&dir)
        .args(extra)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "skysep chaos {extra:?} failed: {}\n(logs in {})",
        String::from_utf8_lossy(&out.stderr),
        dir.display()
    );
    serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap()
}

/// Every fault ran, the journal holds exactly the target (the command checks each record's
/// index and seed, and parses every learner's weights), and no update was skipped.
fn check_exact(s: &serde_json::Value) {
    for (k, n) in [
        ("actor_kills", 2),
        ("learner_kills", 1),
        ("coordinator_kills", 2),
        ("swaps", 1),
        ("extreme_pushes", 1),
    ] {
        assert_eq!(s[k], n, "{k} in {s}");
    }
    assert_eq!(
        (s["records_train"].clone(), s["records_eval"].clone()),
        (300.into(), 20.into())
    );
    let learners = s["learners"].as_array().unwrap();
    assert_eq!(learners.len(), 3, "A, B and B2 were still up: {s}");
    for l in learners {
        assert_eq!(l[3], 0, "no update was skipped: {l}");
    }
}

#[test]
fn a_campaign_through_kills_restarts_a_swap_and_an_extreme_episode_ends_with_exactly_its_target() {
    // Plaintext first: the extreme episode is refused by the range check, not as stale.
    let s = chaos("chaos", &[]);
    check_exact(&s);
    let st = s["extreme_push_status"].as_str().unwrap();
    assert!(
        st.starts_with("InvalidArgument") && st.contains("reward"),
        "{st}"
    );
    // Over mutual TLS, where each coordinator restart brings a new ticket key and each learner
    // restart a new generation, and with learners that update once per 4 episodes, so the
    // kill -9 lands mid-batch (held episodes are lost with the process, as a kill loses any
    // episode since the last checkpoint): still exactly the target; the ticketless episode
    // is refused.
    let dir = tmpdir("chaos-tls-ppo");
    std::fs::create_dir_all(&dir).unwrap();
    let ppo = dir.join("ppo.toml");
    std::fs::write(&ppo, "batch_episodes = 4\nepochs = 2\n").unwrap();
    let s = chaos("chaos-tls", &["--tls", "--ppo", ppo.to_str().unwrap()]);
    check_exact(&s);
    assert_eq!(
        s["batch_episodes_a"], 4,
        "--ppo did not reach the learner: {s}"
    );
    let st = s["extreme_push_status"].as_str().unwrap();
    assert!(
        st.starts_with("PermissionDenied") && st.contains("no ticket"),
        "{st}"
    );
}
