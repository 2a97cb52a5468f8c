//! The chaos test's short form: `skysep chaos` with its defaults (a campaign of the real
//! binaries through kill -9s of actors, a learner and the coordinator, a learner swap and an
//! extreme episode), checked from its summary.

#![allow(clippy::unwrap_used)]

mod common;

use common::tmpdir;

#[test]
fn a_campaign_through_kills_restarts_a_swap_and_an_extreme_episode_ends_with_exactly_its_target() {
    let dir = tmpdir("chaos");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_skysep"))
        .args(["chaos", "--seed", "7", "--out"])
        .arg(&dir)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "skysep chaos failed: {}\n(logs in {})",
        String::from_utf8_lossy(&out.stderr),
        dir.display()
    );
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    // Every fault of the default schedule ran...
    for (k, n) in [
        ("actor_kills", 2),
        ("learner_kills", 1),
        ("coordinator_kills", 2),
        ("swaps", 1),
        ("extreme_pushes", 1),
    ] {
        assert_eq!(s[k], n, "{k} in {s}");
    }
    // ...the extreme episode was refused by the range check, not merely as stale...
    let st = s["extreme_push_status"].as_str().unwrap();
    assert!(
        st.starts_with("InvalidArgument") && st.contains("reward"),
        "{st}"
    );
    // ...and the journal holds exactly the target, every learner's weights finite (the
    // command checks each record's index and seed, and parses every learner's weights).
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
