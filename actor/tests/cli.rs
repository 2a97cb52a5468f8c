//! `skysep-actor` as an operator starts it: configuration errors end it at once with the flag
//! named; an unreachable coordinator is waited for, and SIGTERM still ends it cleanly.

#![allow(clippy::unwrap_used)]

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Runs the actor and waits for it to exit; one still running after 10 s is killed and
/// fails the test (a configuration error must not turn into endless retries).
fn actor(args: &[&str]) -> std::process::Output {
    let mut child = Command::new(env!("CARGO_BIN_EXE_skysep-actor"))
        .args(args)
        .env("RUST_LOG", "warn")
        .env("SKYSEP_INSECURE", "true")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if t0.elapsed() > Duration::from_secs(10) {
            let _ = child.kill();
            panic!("skysep-actor {args:?} still running after 10 s");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.wait_with_output().unwrap()
}

#[test]
fn a_malformed_coordinator_address_is_refused_naming_the_flag() {
    for bad in ["127.0.0.1:50050", "http://bad host:1", "ftp://x:1"] {
        let o = actor(&["--coordinator", bad]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{bad} was accepted");
        assert!(err.contains("--coordinator"), "{bad}: {err}");
    }
}

#[test]
fn without_certificates_or_an_explicit_insecure_the_actor_refuses_to_start() {
    let o = Command::new(env!("CARGO_BIN_EXE_skysep-actor"))
        .args(["--coordinator", "http://127.0.0.1:1"])
        .env_remove("SKYSEP_INSECURE")
        .env_remove("SKYSEP_TLS_DIR")
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("--tls-dir") && err.contains("--insecure"),
        "{err}"
    );
    // A directory that is not one names the file.
    let o = Command::new(env!("CARGO_BIN_EXE_skysep-actor"))
        .args([
            "--coordinator",
            "http://127.0.0.1:1",
            "--tls-dir",
            "/nonexistent/tls",
        ])
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("/nonexistent/tls/ca.pem"), "{err}");
}

#[test]
fn zero_slots_are_refused_naming_the_flag() {
    let o = actor(&["--slots", "0"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--slots"));
}

#[test]
fn an_actor_waiting_for_an_unreachable_coordinator_stops_on_sigterm() {
    // Port 1 on loopback: nothing listens, so every connect is refused at once.
    let mut child = Command::new(env!("CARGO_BIN_EXE_skysep-actor"))
        .args(["--coordinator", "http://127.0.0.1:1", "--slots", "1"])
        .env("RUST_LOG", "warn")
        .env("SKYSEP_INSECURE", "true")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(800));
    assert!(
        child.try_wait().unwrap().is_none(),
        "it should keep retrying"
    );
    let killed = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(killed.success());
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "no exit 20 s after SIGTERM"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(status.success(), "{status}");
}
